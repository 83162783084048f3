"""Irregular message streams onto the dataset's fixed grids (pure functions; the rules `bihil/data/ros2.py`
applies to a ROS 2 bag).

Rules:
- The episode starts at the latest first stamp of the joint-state streams and ends at their earliest last
  stamp: every arm has data over the whole episode. Grid k is at start + round(k * 1e9 / rate) ns.
- Joint states: each quantity of each joint is linearly interpolated at the joint grid (`interpolate`).
  Between samples h apart, a signal with |x''| <= M is off by at most M h^2 / 8; gaps are bounded by the
  source's `joint_max_gap_periods`, so so is the error.
- Images: grid k takes the frame whose stamp is nearest to it, the earlier one on a tie (`nearest`); the
  frame is stored at the grid time. A dropped frame is stood in for by a neighbour.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

NS_PER_S = 1_000_000_000


@dataclass(frozen=True)
class StreamStats:
    """What one stream's stamps say: count, rate, gaps, span (ns)."""

    n: int
    rate_hz: float  # 1 / median period (0 with fewer than 2 stamps)
    max_gap_ns: int  # the longest period (0 with fewer than 2 stamps)
    max_gap_at_ns: int  # the stamp the longest period starts at
    n_gaps: int  # periods longer than the gap limit the caller gives
    first_ns: int
    last_ns: int
    n_backwards: int  # periods <= 0: stamps that do not increase

    @property
    def span_s(self) -> float:
        return (self.last_ns - self.first_ns) / NS_PER_S


def stream_stats(t_ns: np.ndarray, max_gap_ns: float = np.inf) -> StreamStats:
    """Statistics of stamps in message order (int64 ns)."""
    t = np.asarray(t_ns, dtype=np.int64)
    if t.size < 2:
        first = int(t[0]) if t.size else 0
        return StreamStats(int(t.size), 0.0, 0, first, 0, first, first, 0)
    dt = np.diff(t)
    worst = int(np.argmax(dt))
    med = float(np.median(dt))
    return StreamStats(
        n=int(t.size),
        rate_hz=NS_PER_S / med if med > 0 else 0.0,
        max_gap_ns=int(dt[worst]),
        max_gap_at_ns=int(t[worst]),
        n_gaps=int(np.count_nonzero(dt > max_gap_ns)),
        first_ns=int(t[0]),
        last_ns=int(t[-1]),
        n_backwards=int(np.count_nonzero(dt <= 0)),
    )


def grid(start_ns: int, end_ns: int, rate_hz: float) -> np.ndarray:
    """Offsets (int64 ns from `start_ns`) of every grid point in [start_ns, end_ns]."""
    period = NS_PER_S / rate_hz
    n = int(np.floor((end_ns - start_ns) / period + 1e-9)) + 1 if end_ns >= start_ns else 0
    return np.round(np.arange(n) * period).astype(np.int64)


def interpolate(t_src_ns: np.ndarray, values: np.ndarray, t_grid_ns: np.ndarray) -> np.ndarray:
    """(T, J) values at strictly increasing stamps -> (G, J) at the grid, linearly (float64).

    Stamps are shifted to the grid's first point before going to float64, so ns survive the conversion."""
    t_src = np.asarray(t_src_ns, dtype=np.int64)
    origin = int(t_grid_ns[0]) if len(t_grid_ns) else 0
    x = (t_src - origin).astype(np.float64)
    xg = (np.asarray(t_grid_ns, dtype=np.int64) - origin).astype(np.float64)
    v = np.asarray(values, dtype=np.float64)
    out = np.empty((xg.shape[0], v.shape[1]), dtype=np.float64)
    for j in range(v.shape[1]):
        out[:, j] = np.interp(xg, x, v[:, j])
    return out


def nearest(t_src_ns: np.ndarray, t_grid_ns: np.ndarray) -> np.ndarray:
    """Index of the stamp nearest each grid time (the earlier on a tie); stamps strictly increasing."""
    t_src = np.asarray(t_src_ns, dtype=np.int64)
    tg = np.asarray(t_grid_ns, dtype=np.int64)
    right = np.clip(np.searchsorted(t_src, tg, side="left"), 0, len(t_src) - 1)
    left = np.clip(right - 1, 0, len(t_src) - 1)
    take_left = np.abs(tg - t_src[left]) <= np.abs(t_src[right] - tg)
    return np.where(take_left, left, right)
