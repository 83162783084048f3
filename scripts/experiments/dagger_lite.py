"""Experiment (not a pipeline stage yet): closed-loop data aggregation for the Bi-HIL high level.

Rolls the trained Bi-HIL system out on seeds no recording or evaluation uses, embeds the live frames the
high level would see (every `embed.frame_stride`-th camera frame, with the system's own image encoder), and
labels each frame with the simulator's subtask checks as `OracleHighLevel` reads them (the command moves on
a demonstration's lag after the check passes; the SPR is the clock over the demonstration's duration of
that subtask). Then trains the Bi-HIL high level on the demonstrations plus these rollouts. A rollout is cut
once the time in its current subtask passes `--stall` times the demonstration's duration of it: after that
the arm is stuck, and the frames would crowd out the rest. docs/results.md (2026-12-15, fourth session) has
what it gave.

    .venv/bin/python scripts/experiments/dagger_lite.py collect OUT.pkl --per-configuration 20 [--first 0]
    .venv/bin/python scripts/experiments/dagger_lite.py train RUN_DIR A.pkl B.pkl ... [--stall 1.5]

Overrides (`-o key=value`, repeatable) go to the Hydra config of both, e.g. `-o paths.runs_dir=/x/runs` to
roll out a system trained elsewhere. `train` writes a high-level run dir; point an evaluation at it with a
runs dir whose `<task>/high/bihil` is RUN_DIR and whose `<task>/low/bihil` is the low level used here.
"""

from __future__ import annotations

import argparse
import os
import pickle
import time
from concurrent.futures import ProcessPoolExecutor
from types import SimpleNamespace

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np

# The rollouts' seeds: the evaluation's seeds (`eval_seed`) on a stream of their own; the evaluation uses
# eval.seed_stream (7919), the recordings episode_seed(seed, i).
SEED_STREAM = 104729
VARIANT = "bihil"


def make_cfg(overrides: list[str]) -> dict:
    from bihil.config import compose_config, to_dict

    return to_dict(compose_config(["profile=quick", *overrides]))


def collect_one(job: tuple[list[str], str, int, int]) -> dict:
    """One rollout of the trained system, with the high level's frame embeddings and oracle labels."""
    overrides, configuration, ci, i = job
    import torch

    from bihil.eval.closed_loop import TrialSpec, eval_seed, run_rollout
    from bihil.eval.policies import OracleHighLevel, load_trained

    torch.set_num_threads(1)
    cfg = make_cfg(overrides)
    stride = int(cfg["embed"]["frame_stride"])
    policy = load_trained(cfg, VARIANT)
    encoder = policy.high.encoder
    seen: list[tuple[float, int, np.ndarray]] = []  # (t, subtasks completed, (cameras, D) embedding)
    low_tick = policy.low_tick

    def recording_low_tick(obs):
        # Rendering here changes nothing in the rollout: the frames are cached per step and the low
        # level's query at this step reuses them.
        if obs.frame_index % stride == 0:
            seen.append((obs.t, obs.n_completed, encoder.embed_jpegs(obs.frames.jpegs())))
        return low_tick(obs)

    policy.low_tick = recording_low_tick
    seed = eval_seed({**cfg, "eval": {**cfg["eval"], "seed_stream": SEED_STREAM}}, ci, i)
    t0 = time.perf_counter()
    rollout = run_rollout(cfg, policy, TrialSpec(VARIANT, configuration, i, seed))
    oracle = OracleHighLevel(cfg)
    oracle.reset(configuration, seed)  # replays the scripted demonstration of this seed for its timing
    subtask, spr, t_in = [], [], []
    start, current = 0.0, 0
    for t, n_completed, _ in seen:
        state = oracle.tick(SimpleNamespace(t=t, n_completed=n_completed))
        if state.subtask_index != current:
            start, current = t, state.subtask_index
        subtask.append(state.subtask_index)
        spr.append(state.spr)
        t_in.append((t - start) / oracle.duration[state.subtask_index])
    print(
        f"{configuration} {i} seed {seed}: {len(rollout.completed)}/{rollout.n_subtasks} {rollout.end}, "
        f"{rollout.sim_s:.0f} s simulated, {time.perf_counter() - t0:.0f} s wall",
        flush=True,
    )
    return {
        "configuration": configuration,
        "i": i,
        "seed": seed,
        "n_completed": len(rollout.completed),
        "end": rollout.end,
        "embeddings": np.stack([e for *_, e in seen]).astype(np.float32),
        "subtask": np.array(subtask, dtype=np.int64),
        "spr": np.array(spr, dtype=np.float32),
        "t_in": np.array(t_in, dtype=np.float32),
    }


def collect(out: str, per_configuration: int, first: int, overrides: list[str], workers: int) -> None:
    from bihil.atomic import atomic_path

    cfg = make_cfg(overrides)
    confs = list(cfg["task"]["configurations"])
    jobs = [(overrides, c, ci, i) for ci, c in enumerate(confs) for i in range(first, first + per_configuration)]
    with ProcessPoolExecutor(workers) as ex:
        rollouts = list(ex.map(collect_one, jobs))
    with atomic_path(out) as tmp, open(tmp, "wb") as f:
        pickle.dump(rollouts, f)
    print(f"{out}: {sum(r['end'] == 'success' for r in rollouts)} / {len(rollouts)} rollouts succeeded")


def train(run_dir: str, paths: list[str], stall: float, overrides: list[str]) -> None:
    from bihil.data.high_level_dataset import EpisodeSeries
    from bihil.train.high_level import load_dataset_episodes, train_high_level, with_variant

    cfg = with_variant(make_cfg(overrides), VARIANT)
    demos, val = load_dataset_episodes(cfg)
    rate = demos[0].frame_rate_hz
    window = int(cfg["high"]["window"])
    rollouts = []
    for path in paths:
        with open(path, "rb") as f:
            for r in pickle.load(f):
                over = np.flatnonzero(r["t_in"] > stall)
                n = int(over[0]) if len(over) else len(r["subtask"])
                if n < 2 * window:  # too short to hold a window's worth of context
                    continue
                rollouts.append(
                    EpisodeSeries(
                        f"rollout_{r['configuration']}_{r['seed']}", r["embeddings"][:n], r["subtask"][:n],
                        r["spr"][:n], rate, r["configuration"],
                    )
                )  # fmt: skip
    frames = sum(e.n_frames for e in rollouts)
    print(f"{len(demos)} demonstrations ({sum(e.n_frames for e in demos)} frames) + {len(rollouts)} rollouts "
          f"({frames} frames)", flush=True)  # fmt: skip
    t0 = time.perf_counter()
    res = train_high_level(cfg, demos + rollouts, val, run_dir=run_dir, track=False, plot=False)
    print(f"trained in {time.perf_counter() - t0:.0f} s; held-out: {res.metrics}")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="cmd", required=True)
    c = sub.add_parser("collect")
    c.add_argument("out")
    c.add_argument("--per-configuration", type=int, default=20)
    c.add_argument("--first", type=int, default=0, help="first rollout index (new seeds for a later round)")
    c.add_argument("--workers", type=int, default=2)
    t = sub.add_parser("train")
    t.add_argument("run_dir")
    t.add_argument("rollouts", nargs="+")
    t.add_argument("--stall", type=float, default=1.5)
    for q in (c, t):
        q.add_argument("-o", "--override", action="append", default=[])
    a = p.parse_args()
    if a.cmd == "collect":
        collect(a.out, a.per_configuration, a.first, a.override, a.workers)
    else:
        train(a.run_dir, a.rollouts, a.stall, a.override)


if __name__ == "__main__":
    main()
