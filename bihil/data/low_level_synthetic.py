"""A small synthetic processed dataset in the contract's layout (frames, DABI through `dabi.augment_episode`,
meta.json, splits.json) for the low-level tests and benchmark; no simulator needed.

The signal is learnable: the leader leads the follower along smooth per-joint sinusoids, and the top
camera shows a bright square whose position follows joint 0, so images, state and target agree."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from bihil.data.dabi import META_NAME, augment_episode, copy_id, dabi_offsets, dabi_path
from bihil.data.labels import Segments, step_labels
from bihil.data.layout import DatasetLayout, joint_column
from bihil.data.splits import splits_path

INSTRUCTIONS = ("open the top drawer", "pick up the green ball", "put the green ball in the top drawer")
JPEG_QUALITY = 90
LEAD_S = 0.05  # how far the leader runs ahead of the follower


def _frame(joint0: float, cam: int, h: int, w: int) -> bytes:
    img = np.full((h, w, 3), 40 + 60 * cam, np.uint8)
    cx = int((0.5 + 0.4 * np.tanh(joint0)) * (w - 1))
    cv2.rectangle(img, (max(cx - 3, 0), h // 3), (min(cx + 3, w - 1), h // 3 + 6), (255, 255, 255), -1)
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
    assert ok
    return buf.tobytes()


def write_synthetic(
    processed_dir: Path,
    n_episodes: int = 3,
    duration_s: float = 1.0,
    cameras: tuple[str, ...] = ("top", "gripper"),
    n_joints: int = 5,
    image_hw: tuple[int, int] = (48, 64),
    n_copies: int = 2,
    joint_rate_hz: float = 1000.0,
    camera_rate_hz: float = 100.0,
    n_spr_bins: int = 10,
    seed: int = 0,
    arms: tuple[str, ...] = ("leader", "follower"),
) -> DatasetLayout:
    """Episodes `syn_000...`; the last one is the validation split. `arms` as a recording's metadata names
    them (e.g. `("left/leader", "left/follower", "right/leader", "right/follower")`): each pair moves on its
    own sines, its leader `LEAD_S` ahead of its follower."""
    pair_of = {a: a.rpartition("/")[0] for a in arms}
    pairs = list(dict.fromkeys(pair_of.values()))
    layout = DatasetLayout("syn", Path(processed_dir) / "raw", Path(processed_dir))
    rng = np.random.default_rng(seed)
    entries = {}
    for e in range(n_episodes):
        ep = f"syn_{e:03d}"
        n_j = int(round(duration_s * joint_rate_hz))
        t_ns = (np.arange(n_j) * (1e9 / joint_rate_hz)).astype(np.int64)
        t = t_ns / 1e9
        waves = {p: (rng.uniform(0, 2 * np.pi, n_joints), rng.uniform(0.5, 1.5, n_joints)) for p in pairs}

        def q(tt: np.ndarray, pair: str = pairs[0], waves=waves) -> np.ndarray:
            phase, freq = waves[pair]
            return np.sin(2 * np.pi * freq * tt[:, None] + phase).astype(np.float32)

        cols: dict[str, pa.Array] = {"t_ns": pa.array(t_ns), "t": pa.array(t)}
        for arm in arms:
            pos = q(t + LEAD_S if arm.endswith("leader") else t, pair_of[arm])
            vel = np.gradient(pos, axis=0) * joint_rate_hz
            eff = 0.1 * np.cos(pos) + (0.05 if arm.endswith("leader") else -0.05)
            for name, m in (("position", pos), ("velocity", vel), ("effort", eff)):
                cols[joint_column(arm, name)] = pa.FixedSizeListArray.from_arrays(
                    pa.array(m.astype(np.float32).reshape(-1)), n_joints
                )
        joints = pa.table(cols)

        n_f = int(round(duration_s * camera_rate_hz))
        f_t_ns = (np.arange(n_f) * (1e9 / camera_rate_hz)).astype(np.int64)
        follower0 = q(f_t_ns / 1e9)[:, 0]
        rows = {"camera": [], "frame_index": [], "t_ns": [], "t": [], "jpeg": []}
        for c, cam in enumerate(cameras):
            for i in range(n_f):
                rows["camera"].append(cam)
                rows["frame_index"].append(i)
                rows["t_ns"].append(int(f_t_ns[i]))
                rows["t"].append(f_t_ns[i] / 1e9)
                rows["jpeg"].append(_frame(float(follower0[i]) if c == 0 else 0.0, c, *image_hw))
        frames = pa.table(
            {
                "camera": pa.array(rows["camera"], pa.string()),
                "frame_index": pa.array(rows["frame_index"], pa.int32()),
                "t_ns": pa.array(rows["t_ns"], pa.int64()),
                "t": pa.array(rows["t"], pa.float64()),
                "jpeg": pa.array(rows["jpeg"], pa.binary()),
            }
        )
        layout.frames_dir.mkdir(parents=True, exist_ok=True)
        pq.write_table(frames, layout.frames_path(ep), row_group_size=64)

        k = len(INSTRUCTIONS)
        bounds = np.linspace(0, duration_s, k + 1)
        segments = Segments(bounds[:-1], bounds[1:], np.arange(k), list(INSTRUCTIONS))
        labels_cfg = {
            "n_spr_bins": n_spr_bins, "keyframe_tolerance_steps": 1, "keyframe_at_final_end": True,
            "spr_restart_at_retry": False,
        }
        labels = step_labels(f_t_ns / 1e9, segments, labels_cfg)
        info = {
            "episode_id": ep,
            "joint_rate_hz": joint_rate_hz,
            "camera_rate_hz": camera_rate_hz,
            "configuration": "left" if e % 2 == 0 else "right",
            "arms": list(arms),
        }
        table = augment_episode(info, joints, np.arange(n_f), f_t_ns, f_t_ns / 1e9, labels, n_copies)
        layout.dabi_dir.mkdir(parents=True, exist_ok=True)
        pq.write_table(table, dabi_path(layout, ep))
        entries[ep] = {
            "file": f"{ep}.parquet",
            "n_steps": n_f,
            "copies": [copy_id(ep, i) for i in range(n_copies)],
        }
    meta = {
        "n_copies": n_copies,
        "offsets_samples": dabi_offsets(joint_rate_hz, camera_rate_hz, n_copies).tolist(),
        "joint_rate_hz": joint_rate_hz,
        "camera_rate_hz": camera_rate_hz,
        "cameras": list(cameras),
        "arms": list(arms),
        "episodes": entries,
    }
    (layout.dabi_dir / META_NAME).write_text(json.dumps(meta))
    eps = sorted(entries)
    split = {"train": eps[:-1], "val": eps[-1:]} if len(eps) > 1 else {"train": eps, "val": []}
    splits_path(layout).write_text(json.dumps({"by": "parent_episode", "episodes": split}))
    return layout


def synthetic_instruction_embeddings(dim: int, seed: int = 0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    return {s: rng.standard_normal(dim).astype(np.float32) for s in INSTRUCTIONS}
