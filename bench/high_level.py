"""High-level policy benchmark: training steps/s (data loading + forward + backward + Adam) and inference
latency per 1 Hz tick (`HighLevelStepper.step`: window, memory, forward, memory update), p50 / p99, for the
profiles' model sizes, on synthetic episodes at the camera rate (100 Hz) with CLIP-sized embeddings.

    .venv/bin/python bench/high_level.py [--profiles quick paper] [--steps 30] [--ticks 200] [--dim 512] [--threads 1]

Prints the measured figures and, measured in the same run, the ratio of each profile to the first."""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch
from torch.utils.data import DataLoader

from bihil.config import compose_config, to_dict
from bihil.policy.high_level import HighLevelPolicy, HighLevelStepper, LossWeights
from bihil.train.high_level import make_loss_fn
from bihil.train.high_level_dataset import HighLevelWindowDataset, SyntheticSpec, synthetic_episodes


def bench_profile(profile: str, steps: int, ticks: int, dim: int, device: str) -> dict[str, float]:
    cfg = to_dict(compose_config([f"profile={profile}"]))
    high = cfg["high"]
    spec = SyntheticSpec(dim=dim, frame_rate_hz=100.0, seed=0)
    episodes = synthetic_episodes(2, spec)
    data = HighLevelWindowDataset(episodes, high, noise=True)
    torch.manual_seed(0)
    model = HighLevelPolicy.from_config(high, emb_dim=dim, n_cameras=spec.n_cameras, n_subtasks=spec.n_subtasks)
    model.to(device).train()
    opt = torch.optim.Adam(model.parameters(), lr=high["lr"])
    loss_fn = make_loss_fn(LossWeights.from_config(high, 3.0))
    batch_size = high["schedule"]["batch_size"]
    loader = iter(DataLoader(data, batch_size=batch_size, shuffle=True, generator=torch.Generator().manual_seed(0)))
    warmup = 3

    def one_step() -> None:
        batch = {k: v.to(device) for k, v in next(loader).items()}
        loss, _ = loss_fn(model, batch)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    for _ in range(warmup):
        one_step()
    if device.startswith("cuda"):
        torch.cuda.synchronize()
    t0 = time.perf_counter()
    for _ in range(steps):
        one_step()
    if device.startswith("cuda"):
        torch.cuda.synchronize()
    train_s = time.perf_counter() - t0

    model.eval()
    ep = episodes[0]
    stride = int(ep.frame_rate_hz / high["rate_hz"])
    frames = list(range(0, ep.n_frames, stride))
    stepper = HighLevelStepper(model, high, ep.frame_rate_hz, device)
    lat = []
    done = 0
    while done < ticks + warmup:
        stepper.reset()
        for f in frames:
            t = time.perf_counter()
            stepper.step(f, ep.embeddings[f])
            if device.startswith("cuda"):
                torch.cuda.synchronize()
            if done >= warmup:
                lat.append(time.perf_counter() - t)
            done += 1
            if done >= ticks + warmup:
                break
    lat_ms = np.asarray(lat) * 1e3
    return {
        "params_M": sum(p.numel() for p in model.parameters()) / 1e6,
        "batch": batch_size,
        "tokens": model.n_queries + (high["window"] + model.k_max) * spec.n_cameras,
        "steps_per_s": steps / train_s,
        "samples_per_s": steps * batch_size / train_s,
        "tick_p50_ms": float(np.percentile(lat_ms, 50)),
        "tick_p99_ms": float(np.percentile(lat_ms, 99)),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--profiles", nargs="+", default=["quick", "paper"])
    ap.add_argument("--steps", type=int, default=30)
    ap.add_argument("--ticks", type=int, default=200)
    ap.add_argument("--dim", type=int, default=512, help="embedding size (CLIP ViT-B/32: 512)")
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    # One intra-op thread by default: on a shared 2-core machine two OpenMP threads per process
    # oversubscribe the cores and a training step got ~9x slower (measured), which says nothing of the model.
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    print(f"device {args.device}, torch {torch.__version__}, threads {torch.get_num_threads()}, dim {args.dim}")
    rows = {p: bench_profile(p, args.steps, args.ticks, args.dim, args.device) for p in args.profiles}
    base = rows[args.profiles[0]]
    head = f"{'profile':8} {'params M':>9} {'batch':>6} {'tokens':>6} {'steps/s':>8} {'samples/s':>10} {'tick p50 ms':>12} {'tick p99 ms':>12}"  # noqa: E501
    print(head)
    for p, r in rows.items():
        print(
            f"{p:8} {r['params_M']:9.2f} {r['batch']:6d} {r['tokens']:6d} {r['steps_per_s']:8.2f} "
            f"{r['samples_per_s']:10.0f} {r['tick_p50_ms']:12.2f} {r['tick_p99_ms']:12.2f}"
        )
    for p, r in rows.items():
        if p != args.profiles[0]:
            print(
                f"{p} / {args.profiles[0]}: steps/s x{r['steps_per_s'] / base['steps_per_s']:.2f}, "
                f"tick p50 x{r['tick_p50_ms'] / base['tick_p50_ms']:.2f}"
            )


if __name__ == "__main__":
    main()
