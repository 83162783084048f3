"""Training samples of the high-level policy: 1 Hz windows over cached frame embeddings, with labels.

One `EpisodeSeries` per parent episode (the high-level policy sees images only, and DABI copies share their
parent's images, so copies would only repeat samples). Every camera frame serves as the current frame of a
sample: the window ending at frame s holds frames s, s - stride, ..., s - (N - 1) stride (stride = camera
rate / policy rate), so all phases of the 1 Hz grid are used. Before N ticks have passed the earliest frame
of that phase repeats, exactly as `HighLevelStepper` pads at the start of an episode.

The memory input is what the running memory would hold at that moment: the grid frame nearest the end of
each completed subtask, once a tick has passed after it, with the running memory's errors simulated
(missed, late, off-by-a-tick and spurious keyframes) and the K_max limit applied."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch.utils.data import Dataset

from bihil.policy.high_level import memory_tensor, uses_state
from bihil.policy.keyframe_memory import limit_keyframes


@dataclass
class EpisodeSeries:
    """One episode as the high-level policy sees it, every array indexed by camera frame."""

    episode_id: str
    embeddings: np.ndarray  # (n_frames, C, D) float32, cameras in config order
    subtask: np.ndarray  # (n_frames,) int64, 0-based into the task's subtasks
    spr: np.ndarray  # (n_frames,) float32 in [0, 1]
    frame_rate_hz: float
    configuration: str = ""
    # (n_frames, S) float32: the follower's state at each frame as `follower_state` lays it out (None: not
    # loaded; a policy with `high.state_quantities` needs it).
    state: np.ndarray | None = None

    def __post_init__(self) -> None:
        n = len(self.embeddings)
        where = f"episode {self.episode_id}"
        if self.embeddings.ndim != 3 or n == 0:
            raise ValueError(f"{where}: embeddings must be (n_frames > 0, cameras, dim), got {self.embeddings.shape}")
        if self.subtask.shape != (n,) or self.spr.shape != (n,):
            raise ValueError(
                f"{where}: {n} embedded frames but labels of shape {self.subtask.shape} / {self.spr.shape}"
            )
        if not np.all(np.isfinite(self.embeddings)):
            raise ValueError(f"{where}: non-finite values in the frame embeddings")
        if not np.all(np.isfinite(self.spr)) or self.spr.min() < 0 or self.spr.max() > 1:
            raise ValueError(f"{where}: SPR labels must be finite and lie in [0, 1]")
        if self.state is not None:
            self.state = np.asarray(self.state, dtype=np.float32)
            if self.state.ndim != 2 or len(self.state) != n or not np.all(np.isfinite(self.state)):
                raise ValueError(f"{where}: state must be finite (n_frames={n}, S), got {self.state.shape}")
        if np.any(np.diff(self.subtask) < 0):
            raise ValueError(f"{where}: subtask index goes backwards (labels must follow the task's order)")

    @property
    def n_frames(self) -> int:
        return len(self.embeddings)

    @property
    def subtask_ends(self) -> np.ndarray:
        """Frame indices of the last frame of every completed subtask (the final subtask never completes
        inside the episode's frames, so it has no keyframe)."""
        return np.flatnonzero(np.diff(self.subtask) != 0).astype(np.int64)


def stride_frames(frame_rate_hz: float, rate_hz: float) -> int:
    stride = frame_rate_hz / rate_hz
    if stride < 1 or abs(stride - round(stride)) > 1e-6:
        raise ValueError(
            f"high_level: camera rate {frame_rate_hz} Hz is not a multiple of the policy rate {rate_hz} Hz"
        )
    return int(round(stride))


def window_frames(s: int, window: int, stride: int) -> list[int]:
    """Frames of the window ending at frame s, oldest first, padded with the phase's first frame."""
    first = s % stride
    return [max(s - k * stride, first) for k in range(window - 1, -1, -1)]


def keyframe_targets(n_frames: int, ends: np.ndarray, radius: int) -> np.ndarray:
    """(n_frames,) float32: 1 on the frames e - radius < f <= e + radius around each subtask end e.

    Half-open, 2 * radius frames: with radius = half a tick, every phase of the 1 Hz grid has exactly one
    positive window frame per end (a closed band would give some phases two)."""
    target = np.zeros(n_frames, dtype=np.float32)
    for e in ends:
        target[max(0, e - radius + 1) : e + radius + 1] = 1.0
    return target


@dataclass
class MemoryNoise:
    """How the training-time memory input departs from the labels (see `HighLevelConfig`)."""

    drop_prob: float = 0.0
    spurious_prob: float = 0.0
    jitter_ticks: int = 0
    max_delay_ticks: int = 0

    @classmethod
    def from_config(cls, high: Mapping[str, Any]) -> MemoryNoise:
        return cls(
            high["mem_drop_prob"],
            high["mem_spurious_prob"],
            high["mem_jitter_ticks"],
            high["mem_max_delay_ticks"],
        )


def label_memory(
    ends: np.ndarray, s: int, stride: int, k_max: int, keep: str, noise: MemoryNoise, rng: np.random.Generator
) -> list[int]:
    """Keyframes the running memory would hold as input at the tick whose current frame is s.

    A subtask end e is seen as the grid frame g nearest it (the one `keyframe_targets` marks when the
    label radius is half a tick); the memory takes g in at the tick after g was the current frame (K_t
    holds frames before t), so g enters when g + stride <= s."""
    phase = s % stride
    mem: set[int] = set()
    latest = s - stride  # the newest frame the memory can hold
    for e in ends:
        g = phase + int(np.floor((e - phase) / stride + 0.5)) * stride  # ties up, as keyframe_targets
        if noise.jitter_ticks:
            g += int(rng.integers(-noise.jitter_ticks, noise.jitter_ticks + 1)) * stride
        delay = int(rng.integers(0, noise.max_delay_ticks + 1)) if noise.max_delay_ticks else 0
        if g + delay * stride > latest or g < phase:
            continue
        if noise.drop_prob and rng.random() < noise.drop_prob:
            continue
        mem.add(g)
    if noise.spurious_prob and latest >= phase and rng.random() < noise.spurious_prob:
        mem.add(phase + int(rng.integers(0, (latest - phase) // stride + 1)) * stride)
    return limit_keyframes(sorted(mem), k_max, keep)


class HighLevelWindowDataset(Dataset):
    """(episode, current frame) samples for every frame of every episode given.

    Each item: `window` (N, C, D), `memory` (K_max, C, D) + `memory_mask` (K_max,), `subtask` (), `spr` (),
    `kf_target` (N,), and `state` (N, S) with `high.state_quantities`. With `noise` the memory input is
    perturbed (training); without, it is the labelled one (for teacher-forced evaluation). Random draws use
    torch's RNG, which the training loop seeds."""

    def __init__(self, episodes: Sequence[EpisodeSeries], high: Mapping[str, Any], noise: bool = True):
        if not episodes:
            raise ValueError("high_level dataset: no episodes")
        rates = {ep.frame_rate_hz for ep in episodes}
        shapes = {ep.embeddings.shape[1:] for ep in episodes}
        if len(rates) != 1 or len(shapes) != 1:
            raise ValueError(f"high_level dataset: episodes differ in frame rate {rates} or embedding shape {shapes}")
        self.episodes = list(episodes)
        self.use_state = uses_state(high)
        if self.use_state:
            lacking = [ep.episode_id for ep in self.episodes if ep.state is None]
            dims = {ep.state.shape[1] for ep in self.episodes if ep.state is not None}
            if lacking or len(dims) != 1:
                raise ValueError(
                    f"high_level dataset: high.state_quantities needs every episode's follower state of one size; "
                    f"episodes {lacking[:3]} have none, sizes {sorted(dims)}"
                )
        self.frame_shape: tuple[int, int] = tuple(shapes.pop())  # type: ignore[assignment]
        self.frame_rate_hz = rates.pop()
        self.window = int(high["window"])
        self.stride = stride_frames(self.frame_rate_hz, high["rate_hz"])
        self.use_keyframes = bool(high["use_keyframes"])
        self.k_max = int(high["k_max"]) if self.use_keyframes else 0
        self.keep = high["memory_keep"]
        self.noise = MemoryNoise.from_config(high) if noise else MemoryNoise()
        radius = int(round(high["kf_label_radius_s"] * self.frame_rate_hz))
        self._ends = [ep.subtask_ends for ep in self.episodes]
        self._kf = [keyframe_targets(ep.n_frames, ep.subtask_ends, radius) for ep in self.episodes]
        self._offsets = np.cumsum([0] + [ep.n_frames for ep in self.episodes])

    def __len__(self) -> int:
        return int(self._offsets[-1])

    def locate(self, index: int) -> tuple[int, int]:
        if not 0 <= index < len(self):
            raise IndexError(index)
        e = int(np.searchsorted(self._offsets, index, side="right") - 1)
        return e, int(index - self._offsets[e])

    def kf_pos_weight(self) -> float:
        """n_negative / n_positive over every window frame of every sample (the BCE's class balance)."""
        pos = total = 0
        for kf, ep in zip(self._kf, self.episodes, strict=True):
            idx = np.array([window_frames(s, self.window, self.stride) for s in range(ep.n_frames)])
            pos += int(kf[idx].sum())
            total += idx.size
        return float((total - pos) / pos) if pos else 1.0

    def __getitem__(self, index: int) -> dict[str, torch.Tensor]:
        e, s = self.locate(index)
        ep = self.episodes[e]
        frames = window_frames(s, self.window, self.stride)
        item = {
            "window": torch.from_numpy(ep.embeddings[frames]),
            "subtask": torch.tensor(int(ep.subtask[s]), dtype=torch.long),
            "spr": torch.tensor(float(ep.spr[s]), dtype=torch.float32),
            "kf_target": torch.from_numpy(self._kf[e][frames]),
        }
        if self.use_state:
            item["state"] = torch.from_numpy(ep.state[frames])
        if self.use_keyframes:
            rng = np.random.default_rng(int(torch.randint(0, 2**62, ()).item()))
            kfs = label_memory(self._ends[e], s, self.stride, self.k_max, self.keep, self.noise, rng)
            mem, mask = memory_tensor(ep.embeddings, kfs, self.k_max, self.frame_shape)
            item["memory"], item["memory_mask"] = torch.from_numpy(mem), torch.from_numpy(mask)
        return item


# --- synthetic episodes (tests, benchmarks, and a check of the method before real recordings exist) ---


@dataclass
class SyntheticSpec:
    """Episodes whose embeddings are noisy functions of subtask and progress, built so that the current
    window alone is ambiguous: subtasks repeat in groups of `kinds` that look alike (open / pick / place /
    close of each drawer) and differ only by a faint per-group cue; in the `right` configuration the
    balls of the first and last group swap sides, so "pick the first ball" there looks like "pick the
    last ball" in `left`. What resolves it is memory of how many subtasks have ended."""

    n_subtasks: int = 12
    kinds: int = 4
    n_cameras: int = 2
    dim: int = 32
    frame_rate_hz: float = 10.0
    subtask_s: tuple[float, float] = (3.0, 6.0)
    noise: float = 0.15  # per-dimension frame noise
    group_cue: float = 0.05  # strength of the per-group appearance difference
    side_cue: float = 0.5  # strength of the ball's side (left / right) in the appearance
    progress_scale: float = 1.5  # how far the appearance moves over a subtask
    episode_offset: float = 0.1  # per-episode appearance shift (lighting, placement)
    configurations: tuple[str, ...] = ("left", "right")
    seed: int = 0


def synthetic_episodes(n_episodes: int, spec: SyntheticSpec | None = None) -> list[EpisodeSeries]:
    spec = spec or SyntheticSpec()
    rng = np.random.default_rng(spec.seed)
    n_groups = -(-spec.n_subtasks // spec.kinds)

    def unit(*shape: int) -> np.ndarray:
        v = rng.normal(size=(*shape, spec.dim))
        return (v / np.linalg.norm(v, axis=-1, keepdims=True)).astype(np.float32)

    kind_look, progress_dir = unit(spec.kinds, spec.n_cameras), unit(spec.kinds, spec.n_cameras)
    group_look, side_look = (
        unit(n_groups, spec.n_cameras),
        unit(3, spec.n_cameras),
    )  # sides: left, middle, right
    episodes = []
    for i in range(n_episodes):
        config = spec.configurations[i % len(spec.configurations)]
        swap = config != spec.configurations[0]
        durations = rng.uniform(*spec.subtask_s, size=spec.n_subtasks)
        bounds = np.concatenate([[0], np.cumsum(np.round(durations * spec.frame_rate_hz).astype(int))])
        n = int(bounds[-1])
        subtask = np.repeat(np.arange(spec.n_subtasks), np.diff(bounds))
        start, length = bounds[subtask], np.diff(bounds)[subtask]
        spr = ((np.arange(n) - start) / np.maximum(length - 1, 1)).astype(np.float32)
        kind, group = subtask % spec.kinds, subtask // spec.kinds
        side = np.where(group == 0, 0, np.where(group == n_groups - 1, 2, 1))
        side = np.where(swap & (side != 1), 2 - side, side)
        emb = (
            kind_look[kind]
            + spec.group_cue * group_look[group]
            + spec.side_cue * side_look[side]
            + spec.progress_scale * spr[:, None, None] * progress_dir[kind]
            + spec.episode_offset * unit(1, spec.n_cameras)
            + spec.noise * rng.normal(size=(n, spec.n_cameras, spec.dim))
        ).astype(np.float32)
        episodes.append(
            EpisodeSeries(f"synthetic_{i:03d}", emb, subtask.astype(np.int64), spr, spec.frame_rate_hz, config)
        )
    return episodes
