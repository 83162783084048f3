"""Synthetic ROS 2 bags of a leader-follower rig, for tests and `bench/convert.py`: no real bag is in the
repository, so these stand in for one, written by the `mcap` library's ROS 2 writer (`mcap_ros2.writer`).

A `Motion` is smooth (sums of sines), so it can be sampled anywhere: the bag samples it at jittered stamps
with dropped messages (`bag_plan`), its Foxglove twin (`foxglove_twin`) at the exact grid, and a converted
bag must match the twin within the interpolation bound `Motion.curvature_bound` * h^2 / 8. A `BagPlan`
holds the messages before they are written, so a test can break one thing (drop a topic, reorder stamps,
corrupt a frame) and write it."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from mcap_ros2.writer import Writer

from bihil.atomic import atomic_path
from bihil.config.source import Ros2Config
from bihil.data.resample import NS_PER_S
from bihil.data.ros2 import COMPRESSED_IMAGE, JOINT_STATE, dataset_arm
from bihil.record.writer import METADATA_NAME, EpisodeRecording, encode_metadata

# Message definitions as rosbag2 stores them (the type's text, then each dependency after a separator).
_SEP = "=" * 80
_HEADER_DEFS = (
    f"{_SEP}\nMSG: std_msgs/Header\nbuiltin_interfaces/Time stamp\nstring frame_id\n"
    f"{_SEP}\nMSG: builtin_interfaces/Time\nint32 sec\nuint32 nanosec\n"
)
JOINT_STATE_DEF = (
    "std_msgs/Header header\n\nstring[] name\nfloat64[] position\nfloat64[] velocity\nfloat64[] effort\n" + _HEADER_DEFS
)
COMPRESSED_IMAGE_DEF = "std_msgs/Header header\nstring format\nuint8[] data\n" + _HEADER_DEFS
IMAGE_FORMAT = "rgb8; jpeg compressed bgr8"  # what ROS 2 image_transport's compressed plugin writes
# A bag's stamps are wall-clock time: 2026-12-16 00:00:00 UTC.
DEFAULT_T0_NS = 1_797_379_200 * NS_PER_S
QUANTITIES = ("position", "velocity", "effort")


@dataclass
class Motion:
    """Per arm and quantity, (J,) sums of `amp * sin(2 pi freq t + phase)` over K terms ((K, J) arrays)."""

    terms: dict[str, dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]]]

    def at(self, t_s: np.ndarray) -> dict[str, dict[str, np.ndarray]]:
        t = np.asarray(t_s, dtype=np.float64)[:, None, None]
        out: dict[str, dict[str, np.ndarray]] = {}
        for arm, qs in self.terms.items():
            out[arm] = {q: (a * np.sin(2 * np.pi * f * t + p)).sum(axis=1) for q, (a, f, p) in qs.items()}
        return out

    def curvature_bound(self, arm: str, quantity: str) -> np.ndarray:
        """(J,) bound on |x''|: sum of amp * (2 pi freq)^2."""
        a, f, _ = self.terms[arm][quantity]
        return (np.abs(a) * (2 * np.pi * f) ** 2).sum(axis=0)


def smooth_motion(arms: list[str], n_joints: int, seed: int = 0, n_terms: int = 3) -> Motion:
    """Joint-like signals: ~0.5 rad strokes at 0.1-1 Hz; effort ~0.3 N m (a hand on the leader)."""
    rng = np.random.default_rng(seed)
    scale = {"position": 0.5, "velocity": 1.0, "effort": 0.3}
    terms = {}
    for arm in arms:
        terms[arm] = {
            q: (
                scale[q] * rng.uniform(0.2, 1.0, (n_terms, n_joints)) / n_terms,
                rng.uniform(0.1, 1.0, (n_terms, n_joints)),
                rng.uniform(0, 2 * np.pi, (n_terms, n_joints)),
            )
            for q in QUANTITIES
        }
    return Motion(terms)


def distinct_jpegs(n: int, width: int = 32, height: int = 24, seed: int = 0, quality: int = 90) -> list[bytes]:
    """n JPEGs that all differ (so a test can tell which frame was picked)."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:height, 0:width]
    out = []
    for k in range(n):
        img = np.empty((height, width, 3), np.uint8)
        img[..., 0] = (xx * 7 + 13 * k) % 256
        img[..., 1] = (yy * 11 + 29 * k) % 256
        img[..., 2] = rng.integers(0, 256, (height, width), dtype=np.uint8)
        ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, quality])
        if not ok:
            raise RuntimeError("cv2.imencode failed")
        out.append(buf.tobytes())
    return out


@dataclass
class BagTopic:
    datatype: str
    msgdef: str
    messages: list[tuple[int, dict[str, Any]]]  # (log time ns, the message as a dict)


@dataclass
class BagPlan:
    topics: dict[str, BagTopic]
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)  # name -> string map


def _stamp(ns: int) -> dict[str, int]:
    sec, nsec = divmod(int(ns), NS_PER_S)
    return {"sec": sec, "nanosec": nsec}


def _jittered(n: int, period_ns: float, sigma_ns: float, rng: np.random.Generator) -> np.ndarray:
    """Offsets of n stamps: k * period + N(0, sigma) clipped at 3 sigma; first and last exact."""
    e = np.clip(rng.normal(0.0, sigma_ns, n), -3 * sigma_ns, 3 * sigma_ns) if sigma_ns > 0 else np.zeros(n)
    e[0] = e[-1] = 0.0
    return np.round(np.arange(n) * period_ns + e).astype(np.int64)


def _drops(n: int, fraction: float, burst: int, rng: np.random.Generator) -> np.ndarray:
    """Indices to drop: a `fraction` of single interior messages, plus one run of `burst` at 40 %."""
    keep = np.ones(n, dtype=bool)
    if burst:
        b0 = int(0.4 * n)
        keep[b0 : b0 + burst] = False
    k = int(round(fraction * n))
    if k:
        candidates = np.flatnonzero(keep[2:-2]) + 2
        if burst:  # singles next to the run would lengthen it past what the test means
            candidates = candidates[np.abs(candidates - int(0.4 * n) - burst / 2) > burst + 2]
        keep[rng.choice(candidates, size=min(k, len(candidates)), replace=False)] = False
    return keep


def bag_plan(
    motion: Motion,
    src: Ros2Config,
    *,
    duration_s: float,
    jpegs: dict[str, list[bytes]],
    seed: int = 0,
    t0_ns: int = DEFAULT_T0_NS,
    joint_jitter_ns: float = 20_000.0,  # header stamps of a 1 kHz loop: tens of us
    latency_ns: tuple[float, float] = (50_000.0, 400_000.0),  # stamp -> log time (transport)
    joint_drop_fraction: float = 0.01,
    joint_drop_burst: int = 3,
    camera_jitter_ns: float = 500_000.0,
    camera_drops: dict[str, list[int]] | None = None,
    configuration: str | None = "left",
) -> BagPlan:
    """The messages of a bag of `motion` as the topic map `src` reads it (effort in its unit, names in
    alphabetical order, as ROS 2's joint_state_broadcaster publishes them). Motion keys: dataset arm names."""
    rng = np.random.default_rng(seed)
    topics: dict[str, BagTopic] = {}
    n_j = round(duration_s * src.joint_rate_hz)
    period = NS_PER_S / src.joint_rate_hz
    for arm, acfg in src.arms.items():
        off = _jittered(n_j, period, joint_jitter_ns, rng)
        keep = _drops(n_j, joint_drop_fraction, joint_drop_burst, rng)
        off = off[keep]
        values = motion.at(off / NS_PER_S)[dataset_arm(arm)]
        eff = values["effort"]
        if acfg.effort_unit == "current":
            eff = eff / np.asarray(acfg.torque_constant)[None, :]
        names = sorted(acfg.joint_names)
        perm = [list(acfg.joint_names).index(j) for j in names]
        lat = rng.uniform(*latency_ns, len(off))
        msgs = []
        for i, o in enumerate(off.tolist()):
            msgs.append(
                (
                    t0_ns + o + int(lat[i]),
                    {
                        "header": {"stamp": _stamp(t0_ns + o), "frame_id": ""},
                        "name": names,
                        "position": values["position"][i, perm].tolist(),
                        "velocity": values["velocity"][i, perm].tolist(),
                        "effort": eff[i, perm].tolist(),
                    },
                )
            )
        topics[acfg.topic] = BagTopic(JOINT_STATE, JOINT_STATE_DEF, msgs)
    n_f = round(duration_s * src.camera_rate_hz)
    cperiod = NS_PER_S / src.camera_rate_hz
    for cam, topic in src.cameras.items():
        off = _jittered(n_f, cperiod, camera_jitter_ns, rng)
        dropped = set((camera_drops or {}).get(cam, []))
        msgs = []
        for k, o in enumerate(off.tolist()):
            if k in dropped:
                continue
            lat = int(rng.uniform(*latency_ns))
            msg = {
                "header": {"stamp": _stamp(t0_ns + o), "frame_id": f"{cam}_optical_frame"},
                "format": IMAGE_FORMAT,
                "data": jpegs[cam][k],
            }
            msgs.append((t0_ns + o + lat, msg))
        topics[topic] = BagTopic(COMPRESSED_IMAGE, COMPRESSED_IMAGE_DEF, msgs)
    meta = {METADATA_NAME: encode_metadata({"configuration": configuration})} if configuration else {}
    return BagPlan(topics, meta)


def write_bag(path: str | Path, plan: BagPlan, chunk_size: int = 1 << 20) -> int:
    """Write `plan` with the mcap ROS 2 writer, messages in log-time order as rosbag2 records them
    (atomically). Returns the file's size."""
    order = sorted(
        ((log, topic, i) for topic, bt in plan.topics.items() for i, (log, _) in enumerate(bt.messages)),
        key=lambda x: x[0],
    )
    path = Path(path)
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        w = Writer(f, chunk_size=chunk_size)
        schemas = {}
        for bt in plan.topics.values():
            key = (bt.datatype, bt.msgdef)
            if key not in schemas:
                schemas[key] = w.register_msgdef(bt.datatype, bt.msgdef)
        for name, values in plan.metadata.items():
            w.add_metadata(name, values)
        seq: dict[str, int] = {}
        for log, topic, i in order:
            bt = plan.topics[topic]
            seq[topic] = seq.get(topic, -1) + 1
            w.write_message(
                topic, schemas[(bt.datatype, bt.msgdef)], bt.messages[i][1], log_time=log, sequence=seq[topic]
            )
        w.finish()
    return path.stat().st_size


def foxglove_twin(
    episode_id: str,
    motion: Motion,
    src: Ros2Config,
    *,
    duration_s: float,
    jpegs: dict[str, list[bytes]],
    task: str = "balls",
    configuration: str = "left",
    width: int = 32,
    height: int = 24,
) -> EpisodeRecording:
    """The same motion and frames as our own recording (exact grid), to write with `write_episode_mcap`."""
    n_j = round(duration_s * src.joint_rate_hz)
    n_f = round(duration_s * src.camera_rate_hz)
    jt = np.round(np.arange(n_j) * (NS_PER_S / src.joint_rate_hz)).astype(np.int64)
    ct = np.round(np.arange(n_f) * (NS_PER_S / src.camera_rate_hz)).astype(np.int64)
    values = motion.at(jt / NS_PER_S)
    arms = [dataset_arm(a) for a in src.arms]
    names = {dataset_arm(a): list(c.joint_names) for a, c in src.arms.items()}
    metadata = {
        "episode_id": episode_id,
        "task": task,
        "configuration": configuration,
        "joint_rate_hz": float(src.joint_rate_hz),
        "camera_rate_hz": float(src.camera_rate_hz),
        "cameras": list(src.cameras),
        "arms": arms,
        "joint_names": names,
        "duration_s": float(jt[-1]) / NS_PER_S,
        "n_joint_samples": n_j,
        "n_frames": n_f,
        "success": True,
        "image_width": width,
        "image_height": height,
    }
    return EpisodeRecording(
        episode_id=episode_id,
        metadata=metadata,
        joint_names=names,
        joint_t_ns=jt,
        joints={a: values[a] for a in arms},
        camera_t_ns={c: ct.copy() for c in src.cameras},
        camera_jpeg={c: list(jpegs[c][:n_f]) for c in src.cameras},
    )


def main(argv: list[str] | None = None) -> None:
    """Write stand-in bags for the README's worked example: `python -m bihil.data.ros2_synthetic OUT.mcap ...`."""
    import argparse

    from bihil.config import compose_config, to_dict
    from bihil.config.source import source_config

    ap = argparse.ArgumentParser(
        description="Write a synthetic ROS 2 bag of a leader-follower rig (mcap ROS 2 writer)."
    )
    ap.add_argument("out", nargs="+", type=Path, help="bag file(s) to write, e.g. data/raw/balls/balls_002.mcap")
    ap.add_argument("--source", default="ros2", help="the conf/source/ topic map to write (ros2 | ros2_bimanual)")
    ap.add_argument("--duration", type=float, default=3.0, help="seconds")
    ap.add_argument("--width", type=int, default=64)
    ap.add_argument("--height", type=int, default=48)
    ap.add_argument("--configurations", default="left,right", help="given to the bags in turn")
    args = ap.parse_args(argv)
    src = source_config(to_dict(compose_config([f"source={args.source}"]))["convert"]["source"]).ros2
    confs = args.configurations.split(",")
    n_frames = round(args.duration * src.camera_rate_hz)
    for i, out in enumerate(args.out):
        motion = smooth_motion(
            [dataset_arm(a) for a in src.arms], len(next(iter(src.arms.values())).joint_names), seed=i
        )
        jpegs = {
            c: distinct_jpegs(n_frames, args.width, args.height, seed=10 * i + k) for k, c in enumerate(src.cameras)
        }
        plan = bag_plan(motion, src, duration_s=args.duration, jpegs=jpegs, seed=i, configuration=confs[i % len(confs)])
        out.parent.mkdir(parents=True, exist_ok=True)
        print(f"{out}: {write_bag(out, plan) / 1e6:.1f} MB")


if __name__ == "__main__":
    main()
