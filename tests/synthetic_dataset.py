"""A tiny processed dataset written straight in the docs/contracts.md layout, so the data stages after
conversion test without the simulator.

Joint values encode their sample: `<arm>_position[:, 0]` is the sample index (plus ARM_CODE[arm]), so a
test reads which 1 kHz sample a DABI row took from its values. Frames are flat colours whose brightness
encodes the frame index, so a decoded video frame says which frame it is (`textured` adds noise so the
JPEGs are about as large as a rendered scene's, for benchmarks)."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

ARM_CODE = {"leader": 100_000.0, "follower": 0.0}  # exact in float32 up to 2**24
JOINT_NAMES = ["joint1", "joint2", "joint3", "joint4", "gripper"]


@dataclass
class Synthetic:
    processed_dir: Path
    raw_dir: Path
    episodes: list[str]
    duration_s: float
    joint_rate_hz: float
    camera_rate_hz: float
    cameras: list[str]
    boundaries: dict[str, np.ndarray] = field(default_factory=dict)  # episode -> K + 1 boundary times [s]


def frame_brightness(frame_index: int) -> int:
    return int(16 + (frame_index * 8) % 224)


def write_synthetic_dataset(
    processed_dir: Path,
    raw_dir: Path,
    subtasks: list[dict],
    n_episodes: int = 6,
    duration_s: float = 3.0,
    joint_rate_hz: float = 1000.0,
    camera_rate_hz: float = 100.0,
    cameras: tuple[str, ...] = ("top", "gripper"),
    configurations: tuple[str, ...] = ("left", "right"),
    size: tuple[int, int] = (64, 48),
    task: str = "balls",
    seed: int = 0,
    write_csv: bool = True,
    textured: bool = False,
) -> Synthetic:
    rng = np.random.default_rng(seed)
    processed_dir.mkdir(parents=True, exist_ok=True)
    (processed_dir / "joints").mkdir(exist_ok=True)
    (processed_dir / "frames").mkdir(exist_ok=True)
    raw_dir.mkdir(parents=True, exist_ok=True)
    n_joint = int(round(duration_s * joint_rate_hz))
    n_frames = int(round(duration_s * camera_rate_hz))
    j_ns = (np.arange(n_joint) * (1e9 / joint_rate_hz)).astype(np.int64)
    f_ns = (np.arange(n_frames) * (1e9 / camera_rate_hz)).astype(np.int64)
    w, h = size
    jpegs = {}
    texture = rng.integers(0, 48, (h, w, 3), dtype=np.uint8) if textured else None
    for i in range(n_frames):
        img = np.full((h, w, 3), frame_brightness(i), np.uint8)
        if texture is not None:  # a JPEG about as large as a rendered scene's (benchmarks)
            img = img + np.roll(texture, i, axis=1)
        jpegs[i] = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 90])[1].tobytes()
    rows, ids = [], []
    out = Synthetic(processed_dir, raw_dir, [], duration_s, joint_rate_hz, camera_rate_hz, list(cameras))
    for e in range(n_episodes):
        ep = f"{task}_{e:03d}"
        ids.append(ep)
        cols = {"t_ns": pa.array(j_ns), "t": pa.array(j_ns / 1e9)}
        for arm in ("leader", "follower"):
            for q, scale in (("position", 1.0), ("velocity", 2.0), ("effort", 3.0)):
                v = np.zeros((n_joint, len(JOINT_NAMES)), np.float32)
                v[:, 0] = np.arange(n_joint) * scale + ARM_CODE[arm]
                v[:, 1:] = np.sin(np.arange(n_joint) / 100.0)[:, None] * np.arange(1, len(JOINT_NAMES))
                flat = pa.array(v.reshape(-1), pa.float32())
                cols[f"{arm}_{q}"] = pa.FixedSizeListArray.from_arrays(flat, len(JOINT_NAMES))
        pq.write_table(pa.table(cols), processed_dir / "joints" / f"{ep}.parquet")
        frame_rows = {"camera": [], "frame_index": [], "t_ns": [], "t": [], "jpeg": []}
        for i in range(n_frames):
            for cam in cameras:
                frame_rows["camera"].append(cam)
                frame_rows["frame_index"].append(i)
                frame_rows["t_ns"].append(int(f_ns[i]))
                frame_rows["t"].append(f_ns[i] / 1e9)
                frame_rows["jpeg"].append(jpegs[i])
        schema = pa.schema(
            [
                ("camera", pa.string()),
                ("frame_index", pa.int32()),
                ("t_ns", pa.int64()),
                ("t", pa.float64()),
                ("jpeg", pa.binary()),
            ]
        )
        pq.write_table(
            pa.Table.from_pydict(frame_rows, schema=schema),
            processed_dir / "frames" / f"{ep}.parquet",
            row_group_size=64,
        )
        # Contiguous segments of jittered length covering the episode.
        k = len(subtasks)
        lengths = 1.0 + 0.3 * rng.uniform(-1, 1, k)
        bounds = np.concatenate([[0.0], np.cumsum(lengths) / lengths.sum() * duration_s])
        bounds = np.round(bounds, 3)
        out.boundaries[ep] = bounds
        if write_csv:
            lines = ["episode,start_s,end_s,instruction"]
            lines += [f"{ep},{bounds[i]:.3f},{bounds[i + 1]:.3f},{s['instruction']}" for i, s in enumerate(subtasks)]
            (raw_dir / f"{ep}.annotations.csv").write_text("\n".join(lines) + "\n")
        rows.append({
            "episode_id": ep, "task": task, "configuration": configurations[e % len(configurations)],
            "seed": e, "joint_rate_hz": joint_rate_hz, "camera_rate_hz": camera_rate_hz,
            "cameras": list(cameras), "arms": ["leader", "follower"], "joint_names": JOINT_NAMES,
            "duration_s": n_joint / joint_rate_hz, "n_joint_samples": n_joint, "n_frames": n_frames,
            "subtasks_completed": json.dumps([s["name"] for s in subtasks]), "success": True,
            "profile": "test", "software_version": "0.1.0", "image_width": w, "image_height": h,
            "source_file": f"{ep}.mcap", "source_sha256": f"{e:064x}", "schema_version": 1,
        })  # fmt: skip
    pq.write_table(pa.Table.from_pylist(rows), processed_dir / "episodes.parquet")
    out.episodes = ids
    return out
