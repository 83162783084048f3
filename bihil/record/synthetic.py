"""Synthetic episodes (smooth joint signals, small real JPEGs) for tests and benchmarks of the I/O path:
no simulator needed, same shapes and metadata keys as a recording (docs/contracts.md)."""

from __future__ import annotations

from typing import Any

import cv2
import numpy as np

from bihil.record.writer import EpisodeRecording

DEFAULT_JOINTS = ["base_yaw", "shoulder", "elbow", "wrist_pitch", "gripper"]


def _jpegs(n_distinct: int, width: int, height: int, quality: int, rng: np.random.Generator) -> list[bytes]:
    out = []
    yy, xx = np.mgrid[0:height, 0:width]
    for k in range(n_distinct):
        img = np.empty((height, width, 3), np.uint8)
        img[..., 0] = (xx * 255 // max(width - 1, 1) + 17 * k) % 256
        img[..., 1] = (yy * 255 // max(height - 1, 1) + 29 * k) % 256
        img[..., 2] = rng.integers(0, 256, (height, width), dtype=np.uint8) // 4  # some texture
        ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, quality])
        if not ok:
            raise RuntimeError("cv2.imencode failed")
        out.append(buf.tobytes())
    return out


def synthetic_recording(
    episode_id: str = "balls_000",
    *,
    duration_s: float = 0.3,
    joint_rate_hz: float = 1000.0,
    camera_rate_hz: float = 100.0,
    cameras: tuple[str, ...] = ("top", "gripper"),
    arms: tuple[str, ...] = ("leader", "follower"),
    joint_names: list[str] | None = None,
    width: int = 32,
    height: int = 24,
    jpeg_quality: int = 90,
    distinct_images: int = 8,
    seed: int = 0,
    task: str = "balls",
) -> EpisodeRecording:
    """An episode of `duration_s` at the given rates; images cycle through `distinct_images` JPEGs."""
    rng = np.random.default_rng(seed)
    names = list(joint_names or DEFAULT_JOINTS)
    n_j = round(duration_s * joint_rate_hz)
    n_f = round(duration_s * camera_rate_hz)
    joint_t = np.round(np.arange(n_j) * (1e9 / joint_rate_hz)).astype(np.int64)
    cam_t = np.round(np.arange(n_f) * (1e9 / camera_rate_hz)).astype(np.int64)
    t = joint_t / 1e9
    joints = {}
    for a, arm in enumerate(arms):
        phase = rng.uniform(0, 2 * np.pi, len(names))
        freq = rng.uniform(0.2, 1.0, len(names))
        pos = 0.5 * np.sin(2 * np.pi * freq * t[:, None] + phase) + 0.001 * a
        vel = np.pi * freq * np.cos(2 * np.pi * freq * t[:, None] + phase)
        eff = 0.05 * rng.standard_normal((n_j, len(names))) * (-1) ** a
        joints[arm] = {"position": pos, "velocity": vel, "effort": eff}
    pool = _jpegs(distinct_images, width, height, jpeg_quality, rng)
    jpeg = {cam: [pool[(i + c) % len(pool)] for i in range(n_f)] for c, cam in enumerate(cameras)}
    metadata: dict[str, Any] = {
        "episode_id": episode_id,
        "task": task,
        "configuration": "left" if seed % 2 == 0 else "right",
        "seed": seed,
        "joint_rate_hz": joint_rate_hz,
        "camera_rate_hz": camera_rate_hz,
        "cameras": list(cameras),
        "arms": list(arms),
        "joint_names": {arm: names for arm in arms},
        "duration_s": duration_s,
        "n_joint_samples": n_j,
        "n_frames": n_f,
        "subtasks_completed": [],
        "success": False,
        "profile": "test",
        "software_version": "synthetic",
        "image_width": width,
        "image_height": height,
    }
    return EpisodeRecording(
        episode_id=episode_id,
        metadata=metadata,
        joint_names={arm: names for arm in arms},
        joint_t_ns=joint_t,
        joints=joints,
        camera_t_ns={cam: cam_t.copy() for cam in cameras},
        camera_jpeg=jpeg,
    )
