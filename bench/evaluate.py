"""Closed-loop evaluation benchmark: a rollout's speed with a policy in the loop, rollouts per minute with
1 vs 2 worker processes and with trials in lockstep (bihil/eval/lockstep.py: N worlds stepped together in one
process, one batched forward a tick), the policy's share of the time, and the bare low-level forward at
batch 1 / 2 / 4 / 8.

    .venv/bin/python bench/evaluate.py [--sim-s 10] [--trials 8] [--workers 1,2] [--lockstep 1,2,4,8]
        [--policy auto|standin|oracle|hold] [overrides, e.g. task=pegs]

Policies: `auto` = the trained `bihil` hierarchy when its run dirs exist, else `standin`: an untrained
Bi-HIL hierarchy of the config's sizes (high level + seeded image encoder + low level, same inference path;
its actions are pinned to the start pose so the trial stays sane). `oracle` is the replayed scripted
operator (its demo recording in `reset` is left out of the speed figure), `hold` has no model at all (the
bare loop). Every (workers, lockstep) pair runs the same `--trials` trials; everything is measured in this
one run (the machine is noisy): figures are ratios, and CPU seconds per trial (all the pool's processes)
are printed beside them, since on a shared machine the wall clock also counts other people's work."""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
os.environ.setdefault("MUJOCO_GL", "egl")

_POLICY = None
_FORKS: list = []
WARMUP_S = 0.5  # simulated seconds of the untimed warm-up batch in each worker


def standin_policy(cfg):
    """An untrained Bi-HIL hierarchy at the config's sizes, wired as `load_trained` wires the real one."""
    import torch

    from bihil.embed.stage import image_encoder
    from bihil.eval.policies import HierarchicalPolicy
    from bihil.policy.high_level import HighLevelPolicy, HighLevelStepper
    from bihil.policy.low_level import QUANTITIES_FORCE, LowLevelPolicy, LowLevelRunner, NormStats, PolicySpec
    from bihil.sim.episode import SimWorld

    torch.set_num_threads(int(cfg["eval"]["torch_threads"]))
    torch.manual_seed(0)
    task, cam = cfg["task"], cfg["sim"]["camera"]
    instr = {s["instruction"]: np.random.default_rng(i).normal(size=64).astype(np.float32)
             for i, s in enumerate(task["subtasks"])}  # fmt: skip
    # Every arm pair's joints, in the world's pair order (pegs: two pairs, 14 joints, 42 state values).
    world = SimWorld(cfg, task["configurations"][0], 0, render=False)
    home = np.concatenate([p.q_home for p in world.pairs.values()])
    spec = PolicySpec(
        list(task["cameras"]), len(home), 64, int(cam["height"]), int(cam["width"]), list(QUANTITIES_FORCE)
    )
    low = LowLevelPolicy(dict(cfg["low"], variant="bihil"), spec)
    n = spec.state_dim
    a_mean = torch.tensor(np.concatenate([home, np.zeros(2 * len(home))]), dtype=torch.float32)
    low.set_normalization(NormStats(torch.zeros(n), torch.ones(n), a_mean, torch.full((n,), 1e-4)))
    enc = image_encoder(cfg)
    high = HighLevelPolicy.from_config(
        cfg["high"], emb_dim=enc.dim, n_cameras=len(task["cameras"]), n_subtasks=len(task["subtasks"])
    )
    stepper = HighLevelStepper(high, cfg["high"], float(cam["rate_hz"]))
    runner = LowLevelRunner(low.eval())
    return HierarchicalPolicy("standin", runner, stepper, enc, list(instr), instr, list(task["cameras"]))


def get_policy(cfg, kind: str):
    global _POLICY
    if _POLICY is None:
        from bihil.eval.policies import make_policy

        _POLICY = standin_policy(cfg) if kind == "standin" else make_policy(cfg, kind)
    return _POLICY


def policies(cfg, kind: str, n: int) -> list:
    """The worker's policy and forks of it for `n` trials in lockstep (shared models)."""
    from bihil.eval.lockstep import policy_forks

    global _FORKS
    if len(_FORKS) < n:
        _FORKS = policy_forks(get_policy(cfg, kind), n)
    return _FORKS[:n]


def batch_of_trials(cfg, kind: str, first: int, n: int) -> dict:
    """Trials first .. first+n-1 in lockstep in this worker: their outcomes, the wall span and the CPU time."""
    from bihil.eval.closed_loop import TrialSpec, run_rollouts
    from bihil.seeds import eval_seed

    confs = cfg["task"]["configurations"]
    trials = [TrialSpec(kind, confs[i % len(confs)], i, eval_seed(cfg, 0, i)) for i in range(first, first + n)]
    start, cpu0 = time.time(), time.process_time()  # wall clock comparable across processes
    rs = run_rollouts(cfg, policies(cfg, kind, n), trials)
    return {"rows": [r.summary() for r in rs], "start": start, "stop": time.time(), "cpu_s": time.process_time() - cpu0}


def _warm(cfg, kind: str, n: int, barrier) -> None:
    """Worker initializer: load the policy and run a short batch (first forwards at this batch size, GL
    contexts, kernels warm up), then wait for every worker, so no timed trial shares the CPU with another's
    start-up."""
    from bihil.eval.closed_loop import TrialSpec, run_rollouts

    short = dict(cfg, eval=dict(cfg["eval"], time_limit_s=WARMUP_S))
    conf = cfg["task"]["configurations"][0]
    run_rollouts(short, policies(cfg, kind, n), [TrialSpec(kind, conf, i, i) for i in range(n)])
    barrier.wait()


def rollouts_per_minute(cfg, kind: str, workers: int, lockstep: int, trials: int) -> tuple[float, list[dict]]:
    """Trials per minute from the first batch's start to the last one's end (model loads excluded: each
    worker loads its policy once, in its initializer), `lockstep` trials a batch, `workers` processes."""
    ctx = get_context("spawn")
    barrier = ctx.Barrier(workers)
    init = (cfg, kind, lockstep, barrier)
    firsts = list(range(0, trials, lockstep))
    sizes = [min(lockstep, trials - f) for f in firsts]
    with ProcessPoolExecutor(max_workers=workers, mp_context=ctx, initializer=_warm, initargs=init) as pool:
        batches = list(pool.map(batch_of_trials, [cfg] * len(firsts), [kind] * len(firsts), firsts, sizes))
    span = max(b["stop"] for b in batches) - min(b["start"] for b in batches)
    return 60.0 * trials / span, batches


def batched_inference(cfg, kind: str, repeats: int, sizes=(1, 2, 4, 8)) -> dict[int, float]:
    """Low-level forward (one thread) at each batch size: what lockstep batching can save at most."""
    import torch

    pol = get_policy(cfg, kind).low.policy
    s = pol.spec
    out = {}
    for b in sizes:
        img = torch.zeros(b, len(s.cameras), 3, s.camera_height, s.camera_width, dtype=torch.uint8)
        instr = torch.zeros(b, max(s.instruction_dim, 1))
        args = (img, torch.zeros(b, s.state_dim), instr, torch.zeros(b, dtype=torch.long))
        with torch.inference_mode():
            for _ in range(3):
                pol(*args)
            t0 = time.perf_counter()
            for _ in range(repeats):
                pol(*args)
        out[b] = (time.perf_counter() - t0) / repeats
    return out


def _sizes(text: str, what: str) -> list[int]:
    try:
        sizes = [int(x) for x in text.split(",")]
    except ValueError:
        sizes = []
    if not sizes or min(sizes) < 1:
        raise SystemExit(f"--{what} {text!r}: comma-separated whole numbers >= 1, e.g. 1,2,4,8")
    return sizes


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sim-s", type=float, default=10.0, help="simulated seconds per trial")
    ap.add_argument("--trials", type=int, default=8, help="trials per (workers, lockstep) measurement")
    ap.add_argument("--workers", default="1,2", help="worker process counts to measure (at lockstep 1)")
    ap.add_argument("--lockstep", default="1,2,4,8", help="lockstep batch sizes to measure (in 1 worker)")
    ap.add_argument("--grid", default="", help="WxN,...: (workers, lockstep) pairs to measure instead, e.g. 1x1,2x4")
    ap.add_argument("--policy", default="auto", choices=["auto", "standin", "oracle", "hold", "bihil"])
    ap.add_argument("--repeats", type=int, default=20, help="forward passes per batch size")
    args, overrides = ap.parse_known_args()
    workers, locksteps = _sizes(args.workers, "workers"), _sizes(args.lockstep, "lockstep")

    from bihil.config import compose_config, to_dict
    from bihil.eval.policies import high_run_dir, low_policy_path

    tmp = tempfile.mkdtemp(prefix="bench_eval_")
    base = [f"task.time_limit_s={args.sim_s}", "eval.video.enabled=false", f"paths.runs_dir={tmp}/runs"]
    cfg = to_dict(compose_config(overrides + base))
    kind = args.policy
    if kind == "auto":
        real = to_dict(compose_config(overrides))
        trained = low_policy_path(real, "bihil").exists() and (high_run_dir(real, "bihil") / "checkpoints").exists()
        kind = "bihil" if trained else "standin"
        if trained:
            cfg = to_dict(compose_config(overrides + base[:2]))
    if kind == "standin":  # the seeded encoder is built into a scratch dir, not the project's data tree
        cfg = to_dict(compose_config(overrides + base + [f"paths.processed_dir={tmp}/processed"]))
    print(f"policy: {kind}; task {cfg['task']['name']}; profile {cfg['profile']}; {args.sim_s:g} s simulated per "
          f"trial, {args.trials} trials per measurement; camera {cfg['sim']['camera']['width']}x"
          f"{cfg['sim']['camera']['height']} x {len(cfg['task']['cameras'])}; low chunk {cfg['low']['chunk_size']}, "
          f"execute_horizon {cfg['low']['execute_horizon']}")  # fmt: skip

    grid = [(w, 1) for w in workers] + [(1, n) for n in locksteps if n > 1 or 1 not in workers]
    if args.grid:
        try:
            grid = [(int(w), int(n)) for w, n in (p.split("x") for p in args.grid.split(","))]
        except ValueError:
            ap.error(f"--grid {args.grid!r}: pairs WORKERSxLOCKSTEP separated by commas, e.g. 1x1,1x4,2x4")
    if min(w * n for w, n in grid) < 1 or args.trials < max(w * n for w, n in grid):
        ap.error(f"--trials must be >= workers x lockstep of every measurement ({grid}): each slot gets a trial")
    measured: dict[tuple[int, int], tuple[float, list[dict]]] = {}
    for w, n in grid:
        measured[(w, n)] = rollouts_per_minute(cfg, kind, w, n, args.trials)
        print(f"  measured {w} worker(s) x lockstep {n}: {measured[(w, n)][0]:.2f} rollouts/min", flush=True)

    ref = (1, 1) if (1, 1) in measured else grid[0]
    rows = [r for b in measured[ref][1] for r in b["rows"]]
    sim = sum(r["sim_s"] for r in rows)
    loop = sum(r["wall_s"] - r["reset_s"] for r in rows)
    pol = sum(r["policy_s"] for r in rows)
    ren = sum(r["render_s"] for r in rows)
    print(f"rollout ({ref[0]} worker, lockstep {ref[1]}): {sim / loop:.2f} simulated s per wall s "
          f"(x real time; reset excluded: {sum(r['reset_s'] for r in rows) / len(rows):.2f} s per trial)")  # fmt: skip
    print(f"time share in the loop: policy {100 * pol / loop:.0f}%, rendering for the policy {100 * ren / loop:.0f}%, "
          f"simulation + controller {100 * (loop - pol - ren) / loop:.0f}%")  # fmt: skip
    r0 = measured[ref][0]
    print(
        f"rollouts per minute ({args.trials} trials of {args.sim_s:g} s), against {ref[0]} worker x lockstep {ref[1]}:"
    )
    for (w, n), (rpm, batches) in measured.items():
        cpu = sum(b["cpu_s"] for b in batches) / args.trials
        wall = sum(b["stop"] - b["start"] for b in batches) / args.trials
        ends = sorted({r["end"] for b in batches for r in b["rows"]})
        print(f"  {w} worker(s) x lockstep {n}: {rpm:6.2f} per min (x{rpm / r0:.2f}); {cpu:6.2f} s CPU per trial "
              f"(x{cpu / (sum(b['cpu_s'] for b in measured[ref][1]) / args.trials):.2f}), batch wall / trial "
              f"{wall:.2f} s; ends {ends}")  # fmt: skip
    print(f"  load average during the run: {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
    if kind in ("standin", "bihil"):
        t = batched_inference(cfg, kind, args.repeats)
        per = ", ".join(
            f"batch {b} {1e3 * v:.1f} ms ({1e3 * v / b:.1f} per env, x{v / (b * t[1]):.2f})" for b, v in t.items()
        )
        print(f"low-level forward, 1 thread: {per}")


if __name__ == "__main__":
    main()
