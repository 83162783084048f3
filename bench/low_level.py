"""Low-level policy benchmark: training samples/s through our data path, the ratio of our training step
to a bare torch loop on the same model (the data path's overhead), and the 100 Hz runner's latency.

    .venv/bin/python bench/low_level.py [--profiles quick paper] [--steps 6] [--threads 0] [--ticks 300]
        [--variants "" "low.chunk_size=50" ...]

`--variants`: each a set of space-separated Hydra overrides, timed in the same run on every profile (""
is the profile as it is); each line then ends with its training step's ratio to the first variant's.

Our step = `bihil.train.loop.fit` over a synthetic dataset in the contract's layout (JPEG frames decoded
per sample, DABI rows, chunk gathering, collation, the loop's bookkeeping). Bare step = the same model
on one batch of tensors already in memory. Inference = `LowLevelRunner.step` per 100 Hz tick with the
profile's execution horizon / ensembling (p50 / p99 over ticks) and the model query alone. Figures are
from one run on this machine; compare ratios, not absolute times, across machines."""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bihil.config import compose_config, to_dict  # noqa: E402
from bihil.data.low_level_synthetic import synthetic_instruction_embeddings, write_synthetic  # noqa: E402
from bihil.policy.low_level import LowLevelRunner, cvae_loss  # noqa: E402
from bihil.train.loop import fit  # noqa: E402
from bihil.train.low_level import build_policy, make_loss_fn  # noqa: E402
from bihil.train.low_level_dataset import load_split  # noqa: E402

# Instruction embedding size of each profile's text encoder: MiniLM-L6 (offline, quick) / SigLIP base (paper).
TEXT_DIM = {"test": 384, "quick": 384, "paper": 768}
WARMUP_STEPS = 2


def _pct(xs: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(xs), q))


def bench_profile(
    profile: str, steps: int, threads: int, ticks: int, batch: int | None, overrides: list[str] | None = None
) -> dict[str, float]:
    cfg = to_dict(compose_config([f"profile={profile}", *(overrides or [])]))
    low = dict(cfg["low"], variant="bihil")
    bs = batch or int(low["schedule"]["batch_size"])
    cam = cfg["sim"]["camera"]
    cameras = tuple(cfg["task"]["cameras"])
    with tempfile.TemporaryDirectory() as tmp:
        # Enough rows for a few batches: 1 training episode x 2 copies x the steps of `duration_s`.
        duration = max(2.0, 2 * bs / (2 * cam["rate_hz"]) + low["chunk_size"] / cam["rate_hz"])
        layout = write_synthetic(
            Path(tmp) / "syn",
            n_episodes=2,
            duration_s=duration,
            cameras=cameras,
            image_hw=(cam["height"], cam["width"]),
        )
        emb = synthetic_instruction_embeddings(TEXT_DIM[profile])
        data = load_split(layout, "train", low, emb, 1)

        torch.manual_seed(0)
        policy = build_policy(low, data)
        policy.set_normalization(data.norm_stats(low["norm_std_floor"], low["relative_position"]))
        opt = torch.optim.Adam(policy.parameters(), lr=low["lr"])
        sched = {"steps": WARMUP_STEPS + steps, "batch_size": bs, "log_interval": 1, "val_interval": 0}
        sched["checkpoint_interval"] = 0
        train_cfg = {"device": "cpu", "progress": False, "log_model": False, "keep_checkpoints": 0}
        train_cfg.update({"num_threads": threads, "resume": False, "seed": 0})
        res = fit(policy, make_loss_fn(low["beta"]), data, opt, sched, train_cfg, Path(tmp) / "run")
        ours = statistics.median(1.0 / h["train/steps_per_s"] for h in res.history[WARMUP_STEPS:])

        # Bare torch: the same model and batch, tensors in memory, forward / backward / step only.
        batch_t = {k: torch.stack([data[i][k] for i in range(bs)]) for k in data[0]}
        times = []
        policy.train()
        for i in range(WARMUP_STEPS + steps):
            t0 = time.perf_counter()
            out = policy(
                batch_t["images"], batch_t["state"], batch_t["instruction"], batch_t["spr_level"],
                batch_t["actions"], batch_t["is_pad"],
            )  # fmt: skip
            loss, _ = cvae_loss(out, batch_t["is_pad"], low["beta"])
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            if i >= WARMUP_STEPS:
                times.append(time.perf_counter() - t0)
        bare = statistics.median(times)

        # 100 Hz: the runner per tick, and the model query alone (batch 1).
        runner = LowLevelRunner(policy)
        item = data[0]
        imgs = [item["images"][c].permute(1, 2, 0).numpy() for c in range(len(cameras))]
        j = policy.spec.n_joints
        follower = {q: item["state"][k * j : (k + 1) * j].numpy() for k, q in enumerate(policy.spec.quantities)}
        instr = item["instruction"].numpy()
        tick_ms, query_ms, query_cpu_ms = [], [], []
        for _ in range(ticks):
            n0 = runner.chunker.queries
            t0, c0 = time.perf_counter(), time.process_time()
            runner.step(imgs, follower, instr, 0.5)
            dt, dc = (time.perf_counter() - t0) * 1e3, (time.process_time() - c0) * 1e3
            tick_ms.append(dt)
            if runner.chunker.queries > n0:
                query_ms.append(dt)
                query_cpu_ms.append(dc)
    n_params = sum(p.numel() for p in policy.parameters())
    return {
        "params_M": n_params / 1e6,
        "batch": bs,
        "image": f"{policy.image_hw[0]}x{policy.image_hw[1]}",
        "ours_s_per_step": ours,
        "bare_s_per_step": bare,
        "samples_per_s": bs / ours,
        "overhead_ratio": ours / bare,
        "tick_p50_ms": _pct(tick_ms[1:], 50),
        "tick_p99_ms": _pct(tick_ms[1:], 99),
        "query_p50_ms": _pct(query_ms[1:] or query_ms, 50),
        "query_p99_ms": _pct(query_ms[1:] or query_ms, 99),
        # CPU seconds of this process per query: with 1 thread, close to the wall time on an idle machine
        # (wall time on a shared one includes waiting for a core).
        "query_cpu_p50_ms": _pct(query_cpu_ms[1:] or query_cpu_ms, 50),
        "horizon": low["execute_horizon"],
        "ensemble": low["temporal_ensemble"],
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--profiles", nargs="+", default=["quick", "paper"])
    ap.add_argument("--steps", type=int, default=6, help="timed training steps per profile (after 2 warm-up)")
    ap.add_argument("--paper-steps", type=int, default=2, help="timed steps at the paper's size (slow on CPU)")
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    ap.add_argument("--ticks", type=int, default=300, help="100 Hz ticks timed for inference")
    ap.add_argument("--batch", type=int, default=0, help="override the profile's batch size")
    ap.add_argument("--variants", nargs="+", default=[""], help="override sets timed side by side")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads")
    for profile in args.profiles:
        steps = args.paper_steps if profile == "paper" else args.steps
        first = None
        for variant in args.variants:
            r = bench_profile(profile, steps, args.threads, args.ticks, args.batch or None, variant.split())
            first = first or r["ours_s_per_step"]
            print(
                f"[{profile}{' ' + variant if variant else ''}] {r['params_M']:.2f}M params, image {r['image']}, "
                f"batch {r['batch']}: "
                f"train {r['samples_per_s']:.1f} samples/s ({r['ours_s_per_step']:.3f} s/step ours, "
                f"{r['bare_s_per_step']:.3f} s/step bare torch, ours/bare = {r['overhead_ratio']:.2f}); "
                f"100 Hz tick p50 {r['tick_p50_ms']:.3f} ms p99 {r['tick_p99_ms']:.2f} ms "
                f"(horizon {r['horizon']}, ensembling {r['ensemble']}); "
                f"model query p50 {r['query_p50_ms']:.2f} ms p99 {r['query_p99_ms']:.2f} ms "
                f"(CPU time p50 {r['query_cpu_p50_ms']:.2f} ms); step / first variant's "
                f"{r['ours_s_per_step'] / first:.2f}; load average {os.getloadavg()[0]:.1f}",
                flush=True,
            )


if __name__ == "__main__":
    main()
