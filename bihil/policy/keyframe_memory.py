"""Keyframe memory of the high-level policy (paper, "Keyframe memory update").

Each 1 Hz tick, window positions whose predicted keyframe probability exceeds O_th become candidate frame
indices; candidates accumulate over the episode, are clustered by 1-D single linkage with a fixed distance,
and each cluster's median index is a memory keyframe, at most K_max of them.

Pure and framework-free: the same object runs in training-time evaluation, the offline rollout and the
closed-loop runner. Indices are frame indices on the episode's camera timeline (any unit works as long as
`distance` uses the same one)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

KEEP_POLICIES = ("latest", "earliest")


def single_linkage_1d(values: Sequence[int], distance: float) -> list[list[int]]:
    """Clusters of sorted `values`: in 1-D, single linkage with cut-off `distance` is a split wherever two
    neighbours lie more than `distance` apart. Repeated values stay (they weigh in the median)."""
    if distance < 0:
        raise ValueError(f"keyframe_memory: cluster distance must be >= 0, got {distance}")
    ordered = sorted(int(v) for v in values)
    clusters: list[list[int]] = []
    for v in ordered:
        if clusters and v - clusters[-1][-1] <= distance:
            clusters[-1].append(v)
        else:
            clusters.append([v])
    return clusters


def cluster_median(cluster: Sequence[int]) -> int:
    """The median index of a sorted cluster; for an even count the lower middle one, so the keyframe is
    always a frame that was actually a candidate (its embedding exists)."""
    if not cluster:
        raise ValueError("keyframe_memory: median of an empty cluster")
    return int(cluster[(len(cluster) - 1) // 2])


class KeyframeMemory:
    """Stateful keyframe memory for one episode.

    Call order per tick t: read `keyframes()` (the memory K_t, built from ticks before t) as the policy's
    input, run the policy, then `update(t, window_frame_indices, keyframe_probs)` with its output."""

    def __init__(self, threshold: float, distance: float, k_max: int, keep: str = "latest"):
        if not 0.0 <= threshold <= 1.0:
            raise ValueError(f"keyframe_memory: threshold O_th must lie in [0, 1], got {threshold}")
        if k_max < 0:
            raise ValueError(f"keyframe_memory: k_max must be >= 0, got {k_max}")
        if keep not in KEEP_POLICIES:
            raise ValueError(f"keyframe_memory: keep must be one of {KEEP_POLICIES}, got {keep!r}")
        if distance < 0:
            raise ValueError(f"keyframe_memory: cluster distance must be >= 0, got {distance}")
        self.threshold = float(threshold)
        self.distance = float(distance)
        self.k_max = int(k_max)
        self.keep = keep
        self.reset()

    @classmethod
    def from_config(cls, high: Any, frame_rate_hz: float) -> KeyframeMemory:
        """From the `high` config section; indices are frames at `frame_rate_hz` (the camera rate)."""
        get = high.get if isinstance(high, dict) else lambda k: getattr(high, k)
        return cls(
            threshold=get("kf_threshold"),
            distance=get("cluster_distance_s") * frame_rate_hz,
            k_max=get("k_max"),
            keep=get("memory_keep"),
        )

    def reset(self) -> None:
        self._candidates: list[int] = []
        self._last_tick: int | None = None
        self._last_frame: int | None = None

    @property
    def candidates(self) -> list[int]:
        """Every candidate index accumulated so far (one entry per tick that flagged it)."""
        return list(self._candidates)

    def update(
        self, tick_index: int, window_frame_indices: Sequence[int], keyframe_probs: Sequence[float]
    ) -> list[int]:
        """Add this tick's candidates and return the memory after the update.

        A frame that appears twice in one window (the window is padded by repeating the first frame at the
        start of an episode) is one candidate at most, with its highest probability."""
        frames = np.asarray(window_frame_indices, dtype=np.int64).reshape(-1)
        probs = np.asarray(keyframe_probs, dtype=np.float64).reshape(-1)
        if frames.shape != probs.shape:
            raise ValueError(
                f"keyframe_memory: {frames.size} window frame indices but {probs.size} keyframe probabilities"
            )
        if not np.all(np.isfinite(probs)):
            raise ValueError(f"keyframe_memory: non-finite keyframe probabilities at tick {tick_index}")
        if self._last_tick is not None and tick_index <= self._last_tick:
            raise ValueError(f"keyframe_memory: ticks must increase, got {tick_index} after {self._last_tick}")
        if frames.size and self._last_frame is not None and frames.max() < self._last_frame:
            raise ValueError("keyframe_memory: the window moved back in time (a new episode needs reset())")
        best: dict[int, float] = {}
        for f, p in zip(frames.tolist(), probs.tolist(), strict=True):
            best[f] = max(p, best.get(f, -1.0))
        self._candidates.extend(f for f, p in sorted(best.items()) if p > self.threshold)
        self._last_tick = int(tick_index)
        if frames.size:
            self._last_frame = int(frames.max())
        return self.keyframes()

    def clusters(self) -> list[list[int]]:
        return single_linkage_1d(self._candidates, self.distance)

    def all_keyframes(self) -> list[int]:
        """One keyframe per cluster, ascending, before the K_max limit (for keyframe recall / precision)."""
        return [cluster_median(c) for c in self.clusters()]

    def keyframes(self) -> list[int]:
        """The memory: at most K_max cluster medians, ascending in time."""
        return limit_keyframes(self.all_keyframes(), self.k_max, self.keep)


def limit_keyframes(frames: Sequence[int], k_max: int, keep: str) -> list[int]:
    """The K_max rule of `KeyframeMemory.keyframes` applied to given (ascending) frames: the training-time
    memory input is limited exactly as the running memory is."""
    if keep not in KEEP_POLICIES:
        raise ValueError(f"keyframe_memory: keep must be one of {KEEP_POLICIES}, got {keep!r}")
    frames = sorted(int(f) for f in frames)
    if len(frames) <= k_max:
        return frames
    if k_max == 0:
        return []
    return frames[-k_max:] if keep == "latest" else frames[:k_max]
