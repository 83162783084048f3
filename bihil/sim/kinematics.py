"""Closed-form kinematics of the 4-DOF arm (yaw + three pitches), vectorised over samples.

A TCP pose is (x, y, z, pitch) in the arm's base frame: `pitch` is the wrist link's angle from vertical
(0 up, pi/2 pointing forward and level, pi pointing straight down). The elbow is always "up" (q3 >= 0).
"""

from __future__ import annotations

import numpy as np

from bihil.sim.arm import ArmSpec


class UnreachableError(ValueError):
    """A TCP pose the arm cannot reach (out of the workspace or outside a joint's limits)."""


def inverse_kinematics(spec: ArmSpec, pose: np.ndarray) -> np.ndarray:
    """Joint angles (..., 4) for TCP poses (..., 4) = (x, y, z, pitch)."""
    pose = np.asarray(pose, dtype=float)
    x, y, z, pitch = np.moveaxis(pose, -1, 0)
    q1 = np.arctan2(y, x)
    r = np.hypot(x, y)
    # Wrist centre in the arm's vertical plane (r forward, h up from the shoulder axis).
    wr = r - spec.tcp_offset * np.sin(pitch)
    wh = z - spec.base_height - spec.tcp_offset * np.cos(pitch)
    l2, l3 = spec.upper_arm, spec.forearm
    c3 = (wr**2 + wh**2 - l2**2 - l3**2) / (2 * l2 * l3)
    if np.any(np.abs(c3) > 1.0):
        bad = pose.reshape(-1, 4)[np.abs(c3).reshape(-1) > 1.0]
        raise UnreachableError(
            f"TCP pose out of reach of the arm: {np.round(bad[0], 4).tolist()} ({len(bad)} samples of the path)"
        )
    q3 = np.arccos(c3)
    q2 = np.arctan2(wr, wh) - np.arctan2(l3 * np.sin(q3), l2 + l3 * np.cos(q3))
    q4 = pitch - q2 - q3
    q = np.stack([q1, q2, q3, q4], axis=-1)
    lo = np.array([rg[0] for rg in spec.ranges[:4]])
    hi = np.array([rg[1] for rg in spec.ranges[:4]])
    outside = (q < lo) | (q > hi)
    if np.any(outside):
        i = np.argwhere(outside)[0]
        raise UnreachableError(
            f"TCP pose {np.round(pose.reshape(-1, 4)[i[0] if pose.ndim > 1 else 0], 4).tolist()} needs "
            f"joint{i[-1] + 1} = {q.reshape(-1, 4)[i[0] if pose.ndim > 1 else 0, i[-1]]:.3f} rad, "
            f"outside its limits [{lo[i[-1]]}, {hi[i[-1]]}]"
        )
    return q


def forward_kinematics(spec: ArmSpec, q: np.ndarray) -> np.ndarray:
    """TCP poses (..., 4) = (x, y, z, pitch) for joint angles (..., 4)."""
    q = np.asarray(q, dtype=float)
    q1, q2, q3, q4 = np.moveaxis(q, -1, 0)
    a3 = q2 + q3
    pitch = a3 + q4
    r = spec.upper_arm * np.sin(q2) + spec.forearm * np.sin(a3) + spec.tcp_offset * np.sin(pitch)
    h = spec.upper_arm * np.cos(q2) + spec.forearm * np.cos(a3) + spec.tcp_offset * np.cos(pitch)
    return np.stack([r * np.cos(q1), r * np.sin(q1), spec.base_height + h, pitch], axis=-1)
