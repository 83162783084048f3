"""DABI benchmark: time to augment 6 demos into 60 copies, and the disk ratio of the augmented table to
its source (joint + frame tables), measured in one run.

    .venv/bin/python bench/dabi.py [--seconds 60] [--episodes 6] [hydra overrides...]

Runs on a synthetic processed dataset (the tests' generator, textured JPEGs at the quick profile's
camera size) in a temporary folder, so it touches no real data."""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import pyarrow.parquet as pq

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from synthetic_dataset import write_synthetic_dataset  # noqa: E402

from bihil.config import compose_config, to_dict  # noqa: E402
from bihil.data.annotations import import_for_config  # noqa: E402
from bihil.data.dabi import build_dabi, read_dabi, read_meta  # noqa: E402
from bihil.data.layout import DatasetLayout  # noqa: E402


def size(paths) -> int:
    return sum(p.stat().st_size for p in paths)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=60.0, help="length of each demo (the paper's ~60 s)")
    ap.add_argument("--episodes", type=int, default=6)
    args, overrides = ap.parse_known_args()
    with tempfile.TemporaryDirectory() as tmp:
        cfg = to_dict(compose_config([f"paths.raw_dir={tmp}/raw", f"paths.processed_dir={tmp}/processed", *overrides]))
        layout = DatasetLayout.from_config(cfg)
        cam = cfg["sim"]["camera"]
        t0 = time.perf_counter()
        write_synthetic_dataset(
            layout.processed_dir, layout.raw_dir, cfg["task"]["subtasks"], n_episodes=args.episodes,
            duration_s=args.seconds, size=(cam["width"], cam["height"]), textured=True,
        )  # fmt: skip
        import_for_config(cfg)
        t_make = time.perf_counter() - t0
        # bare read of what DABI reads: the joint tables and the frame times (no JPEG bytes)
        t0 = time.perf_counter()
        for p in layout.joints_dir.glob("*.parquet"):
            pq.read_table(p)
        for p in layout.frames_dir.glob("*.parquet"):
            pq.read_table(p, columns=["camera", "frame_index", "t_ns", "t"])
        t_read = time.perf_counter() - t0
        t0 = time.perf_counter()
        build_dabi(cfg)
        t_dabi = time.perf_counter() - t0
        meta = read_meta(layout)
        n_copies = sum(len(e["copies"]) for e in meta["episodes"].values())
        rows = read_dabi(layout, columns=["step"]).num_rows
        joints = size(layout.joints_dir.glob("*.parquet"))
        frames = size(layout.frames_dir.glob("*.parquet"))
        dabi = size(layout.dabi_dir.glob("*.parquet"))
        mb = 1 / 2**20
        print(
            f"dataset: {args.episodes} demos x {args.seconds:.0f} s, {cam['width']}x{cam['height']}, "
            f"cameras {cfg['task']['cameras']} (made in {t_make:.1f} s)"
        )
        print(
            f"DABI {args.episodes} -> {n_copies} copies, {rows} rows: {t_dabi:.2f} s "
            f"({t_dabi / t_read:.1f}x a bare read of its inputs, {t_read:.2f} s)"
        )
        print(
            f"disk: source {(joints + frames) * mb:.1f} MB (joints {joints * mb:.1f}, "
            f"frames {frames * mb:.1f}), DABI {dabi * mb:.1f} MB"
        )
        print(f"ratio augmented / source = {dabi / (joints + frames):.3f} (augmented / joints = {dabi / joints:.2f})")


if __name__ == "__main__":
    main()
