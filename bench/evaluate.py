"""Closed-loop evaluation benchmark: a rollout's speed with a policy in the loop, rollouts per minute with
1 vs 2 worker processes, the policy's share of the time, and whether batching the low level's inference
across simultaneous environments would pay.

    .venv/bin/python bench/evaluate.py [--sim-s 10] [--trials 4] [--policy auto|standin|oracle|hold] [overrides]

Policies: `auto` = the trained `bihil` hierarchy when its run dirs exist, else `standin`: an untrained
Bi-HIL hierarchy of the config's sizes (high level + seeded image encoder + low level, same inference path;
its actions are pinned to the start pose so the trial stays sane). `oracle` is the replayed scripted
operator (its demo recording in `reset` is left out of the speed figure), `hold` has no model at all (the
bare loop). Everything is measured in this one run (the machine is noisy); figures are ratios."""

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
WARMUP_S = 0.5  # simulated seconds of the untimed warm-up trial in each worker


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
    spec = PolicySpec(list(task["cameras"]), 5, 64, int(cam["height"]), int(cam["width"]), list(QUANTITIES_FORCE))
    low = LowLevelPolicy(dict(cfg["low"], variant="bihil"), spec)
    home = SimWorld(cfg, task["configurations"][0], 0, render=False).q_home
    n = spec.state_dim
    a_mean = torch.tensor(np.concatenate([home, np.zeros(10)]), dtype=torch.float32)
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


def one_trial(cfg, kind: str, index: int) -> dict:
    from bihil.eval.closed_loop import TrialSpec, run_rollout
    from bihil.seeds import eval_seed

    policy = get_policy(cfg, kind)
    conf = cfg["task"]["configurations"][index % len(cfg["task"]["configurations"])]
    start, cpu0 = time.time(), time.process_time()  # wall clock comparable across processes
    r = run_rollout(cfg, policy, TrialSpec(kind, conf, index, eval_seed(cfg, 0, index)))
    return dict(r.summary(), start=start, stop=time.time(), cpu_s=time.process_time() - cpu0)


def _warm(cfg, kind: str, barrier) -> None:
    """Worker initializer: load the policy and run a short trial (first forwards, GL context, kernels
    warm up), then wait for every worker, so no timed trial shares the CPU with another's start-up."""
    from bihil.eval.closed_loop import TrialSpec, run_rollout

    short = dict(cfg, eval=dict(cfg["eval"], time_limit_s=WARMUP_S))
    run_rollout(short, get_policy(cfg, kind), TrialSpec(kind, cfg["task"]["configurations"][0], 0, 0))
    barrier.wait()


def rollouts_per_minute(cfg, kind: str, workers: int, trials: int) -> tuple[float, list[dict]]:
    """Trials per minute from the first trial's start to the last one's end (model loads excluded: each
    worker loads its policy once, in its initializer)."""
    ctx = get_context("spawn")
    barrier = ctx.Barrier(workers)
    init = (cfg, kind, barrier)
    with ProcessPoolExecutor(max_workers=workers, mp_context=ctx, initializer=_warm, initargs=init) as pool:
        rows = list(pool.map(one_trial, [cfg] * trials, [kind] * trials, range(trials)))
    span = max(r["stop"] for r in rows) - min(r["start"] for r in rows)
    return 60.0 * trials / span, rows


def batched_inference(cfg, kind: str, repeats: int) -> dict[int, float]:
    """Low-level forward (one thread) at batch 1 and 2: the saving a lockstep, batched runner could get."""
    import torch

    pol = get_policy(cfg, kind).low.policy
    s = pol.spec
    out = {}
    for b in (1, 2):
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


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sim-s", type=float, default=10.0, help="simulated seconds per trial")
    ap.add_argument("--trials", type=int, default=4, help="trials per worker-count measurement")
    ap.add_argument("--policy", default="auto", choices=["auto", "standin", "oracle", "hold", "bihil"])
    ap.add_argument("--repeats", type=int, default=20, help="forward passes per batch size")
    args, overrides = ap.parse_known_args()
    if args.trials < 2:
        ap.error("--trials must be >= 2 (the 2-worker pool starts both workers before timing)")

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
    print(f"policy: {kind}; profile {cfg['profile']}; {args.sim_s:g} s simulated per trial; "
          f"camera {cfg['sim']['camera']['width']}x{cfg['sim']['camera']['height']}; "
          f"low chunk {cfg['low']['chunk_size']}, execute_horizon {cfg['low']['execute_horizon']}")  # fmt: skip

    per_worker: dict[int, tuple[float, list[dict]]] = {}
    for w in (1, 2):
        per_worker[w] = rollouts_per_minute(cfg, kind, w, args.trials)
    rows = per_worker[1][1]
    sim = sum(r["sim_s"] for r in rows)
    loop = sum(r["wall_s"] - r["reset_s"] for r in rows)
    pol = sum(r["policy_s"] for r in rows)
    ren = sum(r["render_s"] for r in rows)
    print(f"rollout (1 worker): {sim / loop:.2f} simulated s per wall s "
          f"(x real time; reset excluded: {sum(r['reset_s'] for r in rows) / len(rows):.2f} s per trial)")  # fmt: skip
    print(f"time share in the loop: policy {100 * pol / loop:.0f}%, rendering for the policy {100 * ren / loop:.0f}%, "
          f"simulation + controller {100 * (loop - pol - ren) / loop:.0f}%")  # fmt: skip
    r1, r2 = per_worker[1][0], per_worker[2][0]
    print(f"rollouts per minute ({args.trials} trials of {args.sim_s:g} s): 1 worker {r1:.2f}, 2 workers {r2:.2f} "
          f"(x{r2 / r1:.2f})")  # fmt: skip
    for w, (_, rs) in per_worker.items():  # CPU time / wall per trial: below 1 = the process waited for a core
        wall, cpu = sum(r["wall_s"] for r in rs), sum(r["cpu_s"] for r in rs)
        n = len(rs)
        print(f"  {w} worker(s): {wall / n:.1f} s wall, {cpu / n:.1f} s CPU per trial (CPU/wall {cpu / wall:.2f})")
    print(f"  load average during the run: {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
    if kind in ("standin", "bihil"):
        t = batched_inference(cfg, kind, args.repeats)
        saving = 1 - t[2] / (2 * t[1])
        print(f"low-level forward, 1 thread: batch 1 {1e3 * t[1]:.1f} ms, batch 2 {1e3 * t[2]:.1f} ms "
              f"({1e3 * t[2] / 2:.1f} ms per env): batching two environments saves {100 * saving:.0f}% of the "
              f"inference, i.e. ~{100 * saving * pol / loop:.0f}% of a rollout's time")  # fmt: skip


if __name__ == "__main__":
    main()
