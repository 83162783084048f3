"""Conversion throughput against a bare read of the same MCAP messages, measured in one run.

    .venv/bin/python bench/convert.py [--duration 60] [--repeats 3] [--width 128 --height 96]
                                      [--ros2-duration 10] [--only sim|ros2|both]

A synthetic episode at the quick profile's rates and image size (1 kHz joints for two arms, two 100 Hz
cameras, every frame a distinct JPEG) is written with our writer; then, alternately and `--repeats` times
(best of each is reported, the machine is shared and noisy):
  bare read: `mcap.reader.make_reader` + `mcap_protobuf.decoder.DecoderFactory`, every message decoded;
  convert:   `bihil.data.convert.convert_dataset` (hash, read, check, both Parquet tables, episode table).
Target (issue 3): conversion at least half the speed of the bare read, i.e. ratio >= 0.5.

ROS 2 (issue 25): a synthetic bag of the same rates and image size (`bihil.data.ros2_synthetic`: two
JointState topics at 1 kHz with jittered stamps and dropped messages, two CompressedImage topics at 100 Hz),
written by the mcap ROS 2 writer; bare read = `make_reader` + `mcap_ros2.decoder.DecoderFactory`, every
message decoded; convert = `convert_dataset` with `source=ros2` (read, decode, check, resample, tables).
Same target.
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
from bihil.data.ros2_synthetic import bag_plan, distinct_jpegs, smooth_motion, write_bag  # noqa: E402
from bihil.record.reader import read_episode_mcap  # noqa: E402
from bihil.record.synthetic import synthetic_recording  # noqa: E402
from bihil.record.writer import write_episode_mcap  # noqa: E402


def bare_read(path: Path) -> int:
    n = 0
    with open(path, "rb") as f:
        for _, _, _, decoded in make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages():
            n += decoded is not None
    return n


def bare_read_ros2(path: Path) -> int:
    from mcap_ros2.decoder import DecoderFactory as Ros2DecoderFactory

    n = 0
    with open(path, "rb") as f:
        for _, _, _, decoded in make_reader(f, decoder_factories=[Ros2DecoderFactory()]).iter_decoded_messages():
            n += decoded is not None
    return n


def bench_ros2(root: Path, args: argparse.Namespace) -> None:
    from bihil.config.source import source_config
    from bihil.data.ros2 import dataset_arm

    cfg = to_dict(
        compose_config(
            [
                "task=balls",
                "source=ros2",
                f"paths.raw_dir={root / 'raw_ros2'}",
                f"paths.processed_dir={root / 'processed_ros2'}",
                "convert.force=true",
            ]
        )
    )
    src = source_config(cfg["convert"]["source"]).ros2
    layout = DatasetLayout.from_config(cfg)
    n_frames = round(args.ros2_duration * src.camera_rate_hz)
    t0 = time.perf_counter()
    motion = smooth_motion([dataset_arm(a) for a in src.arms], len(next(iter(src.arms.values())).joint_names))
    jpegs = {c: distinct_jpegs(n_frames, args.width, args.height, seed=i) for i, c in enumerate(src.cameras)}
    plan = bag_plan(motion, src, duration_s=args.ros2_duration, jpegs=jpegs)
    print(f"synthetic ROS 2 bag: {args.ros2_duration:g} s, {time.perf_counter() - t0:.1f} s to make")
    path = layout.mcap_path("balls_000")
    t0 = time.perf_counter()
    size = write_bag(path, plan)
    tw = time.perf_counter() - t0
    n_msgs = sum(len(t.messages) for t in plan.topics.values())
    frames = sum(len(plan.topics[t].messages) for t in src.cameras.values())
    del plan
    bare, conv = [], []
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        assert bare_read_ros2(path) == n_msgs
        bare.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        report = convert_dataset(cfg)
        conv.append(time.perf_counter() - t0)
        assert report.converted == ["balls_000"], report
    mb = size / 1e6
    tb, tc = min(bare), min(conv)
    print(f"file: {mb:.1f} MB, {n_msgs} messages ({frames} frames), best of {args.repeats}")
    print(f"write (mcap_ros2)      {tw:7.3f} s  {mb / tw:7.1f} MB/s  (once)")
    print(f"bare read (mcap_ros2)  {tb:7.3f} s  {mb / tb:7.1f} MB/s  {n_msgs / tb:8.0f} msgs/s")
    print(f"convert (to Parquet)   {tc:7.3f} s  {mb / tc:7.1f} MB/s  {n_msgs / tc:8.0f} msgs/s")
    ratio = tb / tc
    verdict = "met" if ratio >= 0.5 else "NOT met"
    print(f"ROS 2 conversion speed / bare-read speed: {ratio:.2f}  (target >= 0.5: {verdict})")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--duration", type=float, default=60.0, help="episode length [s]")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--width", type=int, default=128)
    ap.add_argument("--height", type=int, default=96)
    ap.add_argument("--ros2-duration", type=float, default=10.0, help="ROS 2 bag length [s]")
    ap.add_argument("--only", choices=("sim", "ros2", "both"), default="both")
    args = ap.parse_args()

    root = Path(tempfile.mkdtemp(prefix="bihil-bench-convert-"))
    try:
        if args.only in ("ros2", "both"):
            bench_ros2(root, args)
        if args.only == "ros2":
            return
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
