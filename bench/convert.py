"""Conversion throughput against a bare read of the same MCAP messages, measured in one run.

    .venv/bin/python bench/convert.py [--duration 60] [--repeats 3] [--width 128 --height 96]

A synthetic episode at the quick profile's rates and image size (1 kHz joints for two arms, two 100 Hz
cameras, every frame a distinct JPEG) is written with our writer; then, alternately and `--repeats` times
(best of each is reported, the machine is shared and noisy):
  bare read: `mcap.reader.make_reader` + `mcap_protobuf.decoder.DecoderFactory`, every message decoded;
  convert:   `bihil.data.convert.convert_dataset` (hash, read, check, both Parquet tables, episode table).
Target (issue 3): conversion at least half the speed of the bare read, i.e. ratio >= 0.5.
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from mcap.reader import make_reader  # noqa: E402
from mcap_protobuf.decoder import DecoderFactory  # noqa: E402

from bihil.config import compose_config, to_dict  # noqa: E402
from bihil.data.convert import convert_dataset  # noqa: E402
from bihil.data.layout import DatasetLayout  # noqa: E402
from bihil.record.reader import read_episode_mcap  # noqa: E402
from bihil.record.synthetic import synthetic_recording  # noqa: E402
from bihil.record.writer import write_episode_mcap  # noqa: E402


def bare_read(path: Path) -> int:
    n = 0
    with open(path, "rb") as f:
        for _, _, _, decoded in make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages():
            n += decoded is not None
    return n


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--duration", type=float, default=60.0, help="episode length [s]")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--width", type=int, default=128)
    ap.add_argument("--height", type=int, default=96)
    args = ap.parse_args()

    root = Path(tempfile.mkdtemp(prefix="bihil-bench-convert-"))
    try:
        cfg = to_dict(
            compose_config(
                [
                    "task=balls",
                    f"paths.raw_dir={root / 'raw'}",
                    f"paths.processed_dir={root / 'processed'}",
                    "convert.force=true",
                ]
            )
        )
        layout = DatasetLayout.from_config(cfg)
        n_frames = round(args.duration * 100.0)
        t0 = time.perf_counter()
        rec = synthetic_recording(
            "balls_000",
            duration_s=args.duration,
            width=args.width,
            height=args.height,
            distinct_images=n_frames,
        )
        print(f"synthetic episode: {args.duration:g} s, {time.perf_counter() - t0:.1f} s to make")
        path = layout.mcap_path("balls_000")
        writes = []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            size = write_episode_mcap(path, rec)
            writes.append(time.perf_counter() - t0)
        n_msgs = sum(len(rec.joint_t_ns) for _ in rec.joints) + sum(len(v) for v in rec.camera_jpeg.values())
        frames = sum(len(v) for v in rec.camera_jpeg.values())
        del rec

        bare, ours, conv = [], [], []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            assert bare_read(path) == n_msgs
            bare.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            read_episode_mcap(path)
            ours.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            report = convert_dataset(cfg)
            conv.append(time.perf_counter() - t0)
            assert report.converted == ["balls_000"], report
        mb = size / 1e6
        tb, tr, tc, tw = min(bare), min(ours), min(conv), min(writes)
        print(f"file: {mb:.1f} MB, {n_msgs} messages ({frames} frames), best of {args.repeats}")
        print(f"write (ours)           {tw:7.3f} s  {mb / tw:7.1f} MB/s")
        print(f"bare read (mcap lib)   {tb:7.3f} s  {mb / tb:7.1f} MB/s  {frames / tb:8.0f} frames/s")
        print(f"read (ours)            {tr:7.3f} s  {mb / tr:7.1f} MB/s  {frames / tr:8.0f} frames/s")
        print(f"convert (to Parquet)   {tc:7.3f} s  {mb / tc:7.1f} MB/s  {frames / tc:8.0f} frames/s")
        ratio = tb / tc
        verdict = "met" if ratio >= 0.5 else "NOT met"
        print(f"conversion speed / bare-read speed: {ratio:.2f}  (target >= 0.5: {verdict})")
    finally:
        shutil.rmtree(root, ignore_errors=True)


if __name__ == "__main__":
    main()
