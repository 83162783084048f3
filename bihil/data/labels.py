"""Per-step labels from subtask boundaries: subtask index, subtask-level progress rate (SPR), its
10-level bin, keyframe targets.

A step is one camera frame (100 Hz); its time is the frame's time. The paper's SPR (its Eq. progressRate):

    p = (t - t_start) / (t_end - t_start)   inside the active subtask, reset to 0 when a new one begins.

The active segment at time t is the last one that started at or before t. Times before the first segment
count as the first subtask at p = 0 and times after a segment's end (the tail, or a gap within the import
tolerance) hold p = 1: p is clipped to [0, 1], so it never leaves the paper's range.

A recording's failed tries (its `excluded_s` spans, e.g. the scripted operator's fumbles) cut the clock: with
`spr_restart_at_retry` the try inside a segment runs its own clock from the segment's start to the try's end,
and the retry that follows starts again at p = 0, as a first try would. Without it one clock spans the try and
the retry, so the retry's approach carries the SPR at which a clean try already shuts its fingers.

Bins are uniform: level = floor(p * n_bins), with p = 1 in the top level (n_bins - 1).

Keyframe targets: the step nearest each subtask's end, and the steps within +-`keyframe_tolerance_steps`
of it (config `data.labels`), are positives; the high-level policy's keyframe head learns them with a
weighted BCE (the positives are rare)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from bihil.atomic import atomic_path
from bihil.data.layout import CAMERA, FRAME_INDEX, DatasetLayout, T

LABEL_COLUMNS = ("segment", "subtask_index", "instruction", "spr", "spr_bin", "keyframe")


@dataclass(frozen=True)
class Segments:
    """One episode's annotated segments, in time order (columns of `annotations.parquet`)."""

    start_s: np.ndarray  # float64
    end_s: np.ndarray  # float64
    subtask_index: np.ndarray  # int
    instruction: list[str]

    def __post_init__(self) -> None:
        n = len(self.start_s)
        if n == 0:
            raise ValueError("an episode needs at least one segment")
        if not (len(self.end_s) == len(self.subtask_index) == len(self.instruction) == n):
            raise ValueError("segment columns differ in length")
        if np.any(np.diff(self.start_s) <= 0):
            raise ValueError("segments must be sorted by start time, without repeats")
        if np.any(self.end_s <= self.start_s):
            raise ValueError("every segment must end after it starts")

    @classmethod
    def from_rows(cls, rows: list[dict[str, Any]]) -> Segments:
        rows = sorted(rows, key=lambda r: r["start_s"])
        return cls(
            start_s=np.array([r["start_s"] for r in rows], dtype=np.float64),
            end_s=np.array([r["end_s"] for r in rows], dtype=np.float64),
            subtask_index=np.array([r["subtask_index"] for r in rows], dtype=np.int64),
            instruction=[r["instruction"] for r in rows],
        )


def active_segment(t: np.ndarray, segments: Segments) -> np.ndarray:
    """The active segment at each time: the last that started at or before t (the first, before it)."""
    idx = np.searchsorted(segments.start_s, np.asarray(t, dtype=np.float64), side="right") - 1
    return np.clip(idx, 0, len(segments.start_s) - 1)


def spr(t: np.ndarray, t_start: np.ndarray, t_end: np.ndarray) -> np.ndarray:
    """The paper's p = (t - t_start) / (t_end - t_start), clipped to [0, 1] outside the segment."""
    t, t_start, t_end = (np.asarray(a, dtype=np.float64) for a in (t, t_start, t_end))
    if np.any(t_end <= t_start):
        raise ValueError("SPR needs t_end > t_start")
    return np.clip((t - t_start) / (t_end - t_start), 0.0, 1.0)


def spr_bin(p: np.ndarray, n_bins: int) -> np.ndarray:
    """Uniform levels: floor(p * n_bins) in 0..n_bins-1; p = 1 falls in the top level."""
    p = np.asarray(p, dtype=np.float64)
    if np.any((p < 0) | (p > 1)) or np.any(np.isnan(p)):
        raise ValueError("SPR must lie in [0, 1]")
    return np.minimum(np.floor(p * n_bins), n_bins - 1).astype(np.int8)


def boundary_steps(t: np.ndarray, end_s: np.ndarray) -> np.ndarray:
    """The step nearest each time in `end_s` (ties go to the earlier step)."""
    t = np.asarray(t, dtype=np.float64)
    right = np.clip(np.searchsorted(t, end_s, side="left"), 0, len(t) - 1)
    left = np.clip(right - 1, 0, len(t) - 1)
    return np.where(np.abs(t[left] - end_s) <= np.abs(t[right] - end_s), left, right)


def keyframe_targets(n_steps: int, boundary: np.ndarray, tolerance_steps: int) -> np.ndarray:
    """True at each boundary step and the steps within +-tolerance_steps of it."""
    if tolerance_steps < 0:
        raise ValueError("keyframe tolerance must be >= 0")
    mask = np.zeros(n_steps, dtype=bool)
    for b in np.asarray(boundary, dtype=np.int64):
        mask[max(0, b - tolerance_steps) : min(n_steps, b + tolerance_steps + 1)] = True
    return mask


def clock_spans(t: np.ndarray, seg: np.ndarray, segments: Segments, restarts: np.ndarray) -> tuple[np.ndarray, ...]:
    """(start, end) of the SPR clock at each step: its segment's, cut at each restart time strictly inside it."""
    start, end = segments.start_s[seg].copy(), segments.end_s[seg].copy()
    for r in np.sort(np.asarray(restarts, dtype=np.float64)):
        inside = (start < r) & (r < end)
        before, after = inside & (t < r), inside & (t >= r)
        end[before], start[after] = r, r
    return start, end


def retry_starts(excluded_s: Any, where: str = "") -> np.ndarray:
    """The end of each failed try (`excluded_s` spans [start_s, end_s]): where its retry's clock starts. A
    malformed list is an error naming `where` (the episode table and episode)."""
    spans = [s for s in excluded_s or [] if isinstance(s, list | tuple) and len(s) == 2]
    if len(spans) != len(excluded_s or []):
        raise ValueError(f"{where or 'labels'}: excluded_s = {excluded_s!r}: expected a list of [start_s, end_s] pairs")
    return np.array([float(b) for _, b in spans], dtype=np.float64)


def step_labels(
    t: np.ndarray, segments: Segments, labels_cfg: dict[str, Any], excluded_s: Any = None, where: str = ""
) -> dict[str, np.ndarray]:
    """Labels of the steps at times `t` (s, increasing): the columns in LABEL_COLUMNS. `excluded_s`: the
    episode's failed tries (None: none), which restart the SPR clock when `spr_restart_at_retry` is on; `where`
    names the episode in errors."""
    t = np.asarray(t, dtype=np.float64)
    if t.ndim != 1 or len(t) == 0 or np.any(np.diff(t) <= 0):
        raise ValueError("step times must be a non-empty increasing 1-D array")
    seg = active_segment(t, segments)
    restarts = retry_starts(excluded_s, where) if labels_cfg["spr_restart_at_retry"] else np.zeros(0)
    p = spr(t, *clock_spans(t, seg, segments, restarts))
    ends = segments.end_s if labels_cfg["keyframe_at_final_end"] else segments.end_s[:-1]
    kf = keyframe_targets(len(t), boundary_steps(t, ends), int(labels_cfg["keyframe_tolerance_steps"]))
    return {
        "segment": seg.astype(np.int16),
        "subtask_index": segments.subtask_index[seg].astype(np.int16),
        "instruction": np.array(segments.instruction, dtype=object)[seg],
        "spr": p.astype(np.float32),
        "spr_bin": spr_bin(p, int(labels_cfg["n_spr_bins"])),
        "keyframe": kf,
    }


# --- the per-episode label table (labels.parquet) ----------------------------------------------------


def labels_path(layout: DatasetLayout) -> Path:
    return layout.processed_dir / "labels.parquet"


def read_segments(annotations_path: str | Path) -> dict[str, Segments]:
    """`episode_id -> Segments` from `annotations.parquet`."""
    path = Path(annotations_path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: annotations not found; run the annotate stage first")
    by_episode: dict[str, list[dict[str, Any]]] = {}
    for row in pq.read_table(path).to_pylist():
        by_episode.setdefault(row["episode_id"], []).append(row)
    return {ep: Segments.from_rows(rows) for ep, rows in by_episode.items()}


def frame_times(frames_path: str | Path, camera: str) -> tuple[np.ndarray, np.ndarray]:
    """(frame_index, t) of one camera's frames, sorted by frame index; reads no JPEG bytes."""
    path = Path(frames_path)
    table = pq.read_table(path, columns=[CAMERA, FRAME_INDEX, T], filters=[(CAMERA, "=", camera)])
    if table.num_rows == 0:
        raise ValueError(f"{path}: no frames of camera {camera!r}")
    order = np.argsort(table[FRAME_INDEX].to_numpy())
    return table[FRAME_INDEX].to_numpy()[order], table[T].to_numpy()[order]


def label_table(episode_id: str, step: np.ndarray, t: np.ndarray, labels: dict[str, np.ndarray]) -> pa.Table:
    return pa.table(
        {
            "episode_id": pa.array([episode_id] * len(step), pa.string()).dictionary_encode(),
            "step": pa.array(step, pa.int32()),
            "t": pa.array(t, pa.float64()),
            "segment": pa.array(labels["segment"], pa.int16()),
            "subtask_index": pa.array(labels["subtask_index"], pa.int16()),
            "instruction": pa.array(labels["instruction"].tolist(), pa.string()).dictionary_encode(),
            "spr": pa.array(labels["spr"], pa.float32()),
            "spr_bin": pa.array(labels["spr_bin"], pa.int8()),
            "keyframe": pa.array(labels["keyframe"], pa.bool_()),
        }
    )


def write_labels(cfg: dict[str, Any]) -> Path:
    """Label every step of every annotated episode into `labels.parquet` (atomically)."""
    from bihil.data.episodes import read_episodes

    layout = DatasetLayout.from_config(cfg)
    episodes = read_episodes(layout.episodes_path)
    segments = read_segments(layout.annotations_path)
    tables = []
    for ep, info in episodes.items():
        if ep not in segments:
            raise ValueError(f"{layout.annotations_path}: episode {ep} has no annotations")
        step, t = frame_times(layout.frames_path(ep), reference_camera(info, layout.frames_path(ep)))
        where = f"{layout.episodes_path} (episode {ep})"
        labels = step_labels(t, segments[ep], cfg["data"]["labels"], info.get("excluded_s"), where)
        tables.append(label_table(ep, step, t, labels))
    out = labels_path(layout)
    table = pa.concat_tables(tables, promote_options="permissive").combine_chunks()
    with atomic_path(out) as tmp:
        pq.write_table(table, tmp)
    return out


def reference_camera(info: dict[str, Any], where: Path) -> str:
    """The camera whose frame times define the steps (the first of the episode's cameras)."""
    cameras = info.get("cameras") or []
    if not cameras:
        raise ValueError(f"{where}: episode {info.get('episode_id')} lists no cameras")
    return cameras[0]
