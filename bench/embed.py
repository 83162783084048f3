"""Embedding benchmark: images/s, the cached pipeline's overhead over a bare model forward, warm vs cold.

    .venv/bin/python bench/embed.py [--episodes 2] [--frames 200] [--rounds 3] [hydra overrides, e.g. encoder=clip]

Writes a synthetic frames table (frames of the configured camera size, random coloured discs, JPEG at
the configured quality) into a temporary processed dir, then measures in one run (this machine is noisy):

- pipeline: `embed_episode` over every episode with a loaded model (read parquet, hash, decode,
  preprocess, forward, write) vs the bare `forward` over the same frames already preprocessed to
  tensors, batch for batch: the overhead ratio (target < 1.3);
- cold vs warm: the whole stage (`embed_frames_for_config`, encoder construction and model load
  included) on an empty cache vs again on the filled one (target: warm >= 50x faster)."""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from bihil.config import compose_config, to_dict


def write_frames(path: Path, cameras: list[str], n: int, h: int, w: int, quality: int, seed: int) -> None:
    rng = np.random.default_rng(seed)
    cams, idx, jpegs = [], [], []
    for cam in cameras:
        for i in range(n):
            img = np.full((h, w, 3), rng.integers(60, 200, 3), np.uint8)
            for _ in range(4):
                c = (int(rng.integers(0, w)), int(rng.integers(0, h)))
                cv2.circle(img, c, int(rng.integers(2, 10)), tuple(int(v) for v in rng.integers(0, 255, 3)), -1)
            jpegs.append(cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, quality])[1].tobytes())
            cams.append(cam)
            idx.append(i)
    t_ns = np.asarray(idx, np.int64) * 10_000_000
    table = pa.table(
        {
            "camera": pa.array(cams, pa.string()),
            "frame_index": pa.array(idx, pa.int32()),
            "t_ns": pa.array(t_ns),
            "t": pa.array(t_ns / 1e9),
            "jpeg": pa.array(jpegs, pa.binary()),
        }
    )
    path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(table, path, row_group_size=64)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--episodes", type=int, default=2)
    ap.add_argument("--frames", type=int, default=200, help="frames per camera per episode")
    ap.add_argument("--rounds", type=int, default=3, help="repeats of the interleaved comparison")
    args, overrides = ap.parse_known_args()

    from bihil.data.images import decode_jpeg
    from bihil.embed.cache import embed_episode, frame_cache_path
    from bihil.embed.stage import embed_frames_for_config, image_encoder

    with tempfile.TemporaryDirectory(prefix="bihil-bench-embed-") as tmp:
        cfg = to_dict(compose_config([f"paths.processed_dir={tmp}/processed", *overrides]))
        cam = cfg["sim"]["camera"]
        task_dir = Path(tmp) / "processed" / cfg["task"]["name"]
        episodes = [f"{cfg['task']['name']}_{i:03d}" for i in range(args.episodes)]
        for i, ep in enumerate(episodes):
            write_frames(
                task_dir / "frames" / f"{ep}.parquet",
                cfg["task"]["cameras"],
                args.frames,
                cam["height"],
                cam["width"],
                cam["jpeg_quality"],
                seed=i,
            )
        n_total = args.episodes * len(cfg["task"]["cameras"]) * args.frames
        emb = cfg["embed"]

        # Cold vs warm, the whole stage: a fresh process would also pay the imports, which both share.
        t0 = time.perf_counter()
        cold = embed_frames_for_config(cfg, show_progress=False)
        t_cold = time.perf_counter() - t0
        t_warms = []
        for _ in range(args.rounds):
            t0 = time.perf_counter()
            warm = embed_frames_for_config(cfg, show_progress=False)
            t_warms.append(time.perf_counter() - t0)
            assert warm["computed"] == 0, warm
        t_warm = float(np.median(t_warms))

        # Pipeline vs bare forward over the same frames, model loaded and warmed up for both. Interleaved
        # episode by episode and repeated, so the load of a shared machine hits both alike.
        enc = image_encoder(cfg)
        _ = enc.model
        pixels = {}
        for ep in episodes:
            jpegs = pq.read_table(task_dir / "frames" / f"{ep}.parquet")["jpeg"].to_pylist()
            pixels[ep] = [
                enc.pixel_values(np.stack([decode_jpeg(j)[0] for j in jpegs[s : s + enc.batch_size]]))
                for s in range(0, len(jpegs), enc.batch_size)
            ]
        enc.forward(pixels[episodes[0]][0])  # warm-up (allocator, kernels)
        ratios, t_bare, t_pipe = [], 0.0, 0.0
        for r in range(args.rounds):
            bare = pipe = 0.0
            for ep in episodes:
                t0 = time.perf_counter()
                for px in pixels[ep]:
                    enc.forward(px)
                bare += time.perf_counter() - t0
                t0 = time.perf_counter()
                embed_episode(
                    task_dir / "frames" / f"{ep}.parquet",
                    Path(tmp) / "pipe" / f"{r}_{ep}.parquet",
                    enc,
                    stride=1,
                    read_chunk=int(emb["read_chunk"]),
                )
                pipe += time.perf_counter() - t0
            ratios.append(pipe / bare)
            t_bare, t_pipe = t_bare + bare, t_pipe + pipe
        assert frame_cache_path(task_dir, enc.encoder_id, episodes[0]).is_file()

    n_all = n_total * args.rounds
    print(
        f"encoder {enc.encoder_id} ({emb['image']['source']} {emb['image']['name']}), device {enc.device}, "
        f"dtype {enc.dtype}, batch {enc.batch_size}, frames {cam['width']}x{cam['height']} -> "
        f"{enc.preprocess.size}, D = {enc.dim}"
    )
    print(
        f"frames: {n_total} ({args.episodes} episodes x {len(cfg['task']['cameras'])} cameras "
        f"x {args.frames}), {args.rounds} rounds"
    )
    print(f"bare forward:    {t_bare:7.2f} s  {n_all / t_bare:8.1f} images/s")
    print(f"cached pipeline: {t_pipe:7.2f} s  {n_all / t_pipe:8.1f} images/s")
    print(
        f"overhead ratio pipeline / bare: median {np.median(ratios):.3f} over rounds "
        f"{' '.join(f'{x:.3f}' for x in ratios)} (target < 1.3)"
    )
    print(f"stage cold:      {t_cold:7.2f} s  ({cold['computed']} computed, model load included)")
    print(
        f"stage warm:      {t_warm:7.3f} s  median of {args.rounds} ({warm['reused']} reused); "
        f"cold/warm {t_cold / t_warm:.1f}x (target >= 50x)"
    )


if __name__ == "__main__":
    sys.exit(main())
