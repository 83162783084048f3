"""MCAP recordings -> the Parquet dataset of a task (docs/contracts.md, "Processed dataset").

Per episode: `joints/<id>.parquet` (1 kHz, fixed-size float32 lists per arm and quantity) and
`frames/<id>.parquet` (JPEG bytes, small row groups), both written under temporary names and renamed
together once both are complete. Then `episodes.parquet`, one row per converted episode with the source's
sha256 and the schema version, replaced atomically: it is the dataset's index, so a half-finished run
never shows. A re-run converts only files whose hash or schema version changed. A bad recording
(truncated, corrupt, missing channel, rates or counts disagreeing with its metadata, NaNs) is reported by
name and skipped; its earlier conversion, if any, stays as it was; the failures are listed in
`convert_failures.json` beside the table, so a later stage can say why an episode is missing.

A run refuses (ConvertError, nothing changed) when the raw folder is missing or holds no recording, or when
it would prune every episode of the table: a mistyped `paths.raw_dir` must not delete the dataset.
`convert.allow_prune_all=true` lets such a run empty the dataset on purpose.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import logging
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from bihil.atomic import atomic_path, atomic_write_text, remove_stale_temporaries
from bihil.config.convert import ConvertConfig
from bihil.data.layout import (
    CAMERA,
    EPISODE_ID,
    EPISODE_METADATA_KEYS,
    FRAME_INDEX,
    JOINT_QUANTITIES,
    JPEG,
    SCHEMA_VERSION,
    SCHEMA_VERSION_COL,
    SOURCE_FILE,
    SOURCE_SHA256,
    T_NS,
    DatasetLayout,
    T,
    episode_id_from_mcap,
    joint_column,
)
from bihil.data.sources import read_source_episode
from bihil.record.reader import RecordingError
from bihil.record.writer import EpisodeRecording

log = logging.getLogger(__name__)

# What the later stages read from the episode table (bihil/data/episodes.py) must be in the metadata.
REQUIRED_METADATA = (
    "episode_id",
    "task",
    "configuration",
    "duration_s",
    "joint_rate_hz",
    "camera_rate_hz",
    "cameras",
    "arms",
)
_JPEG_SOI, _JPEG_EOI = b"\xff\xd8", b"\xff\xd9"
_ROW_KEY = "bihil.episode_row"  # joint-table footer key: the episode's row, for a stopped run's successor
_FRAME_SCHEMA = pa.schema(
    [
        (CAMERA, pa.string()),
        (FRAME_INDEX, pa.int32()),
        (T_NS, pa.int64()),
        (T, pa.float64()),
        (JPEG, pa.binary()),
    ]
)


FAILURES_NAME = "convert_failures.json"  # beside episodes.parquet: the last run's failed recordings


class ConvertError(ValueError):
    """A conversion run that would do harm (or nothing useful); the message names the folder and the fix."""


def failures_path(layout: DatasetLayout) -> Path:
    return layout.processed_dir / FAILURES_NAME


def read_failures(layout: DatasetLayout) -> dict[str, str]:
    """The recordings (file name -> error) the last conversion run could not convert; {} if none or unknown."""
    try:
        doc = json.loads(failures_path(layout).read_text())
    except (OSError, ValueError):
        return {}
    return {str(k): str(v) for k, v in doc.items()} if isinstance(doc, dict) else {}


def convert_config(cfg: dict[str, Any] | ConvertConfig) -> ConvertConfig:
    return cfg if isinstance(cfg, ConvertConfig) else ConvertConfig(**cfg)


# --- checks ------------------------------------------------------------------------------------------------


def _check_stream(path: Path, what: str, t_ns: np.ndarray, rate_hz: float, expected_n: Any, cfg: ConvertConfig) -> None:
    n = int(t_ns.shape[0])
    if expected_n is not None and int(expected_n) != n:
        raise RecordingError(path, f"{what}: {n} samples, the metadata says {int(expected_n)}")
    if n < 2:
        raise RecordingError(path, f"{what}: {n} sample(s), too few to measure a rate")
    dt = np.diff(t_ns)
    measured = 1e9 / float(np.median(dt))
    if abs(measured / rate_hz - 1.0) > cfg.rate_tolerance:
        raise RecordingError(
            path,
            f"{what}: measured rate {measured:.6g} Hz disagrees with the metadata's "
            f"{rate_hz:.6g} Hz (tolerance {cfg.rate_tolerance:.0%})",
        )
    worst = int(np.argmax(dt))
    if dt[worst] > cfg.max_gap_periods * 1e9 / rate_hz:
        raise RecordingError(
            path,
            f"{what}: a gap of {dt[worst] / 1e6:.3f} ms after t = {t_ns[worst] / 1e9:.6f} s "
            f"(period {1e3 / rate_hz:.3f} ms): samples were dropped",
        )


def check_episode(path: Path, rec: EpisodeRecording, task: str, cfg: ConvertConfig) -> None:
    """Metadata, rates, counts and values agree with what the file holds; RecordingError otherwise."""
    meta = rec.metadata
    missing = [k for k in REQUIRED_METADATA if k not in meta]
    if missing:
        raise RecordingError(path, f"metadata lacks {missing}")
    if str(meta["episode_id"]) != episode_id_from_mcap(path):
        raise RecordingError(path, f"metadata episode_id {meta['episode_id']!r} does not match the file name")
    if meta["task"] != task:
        raise RecordingError(path, f"recording of task {meta['task']!r} in the folder of task {task!r}")
    for key in ("joint_rate_hz", "camera_rate_hz"):
        if not isinstance(meta[key], int | float) or not meta[key] > 0:
            raise RecordingError(path, f"metadata {key} = {meta[key]!r} is not a positive number")
    _check_stream(path, "joint states", rec.joint_t_ns, float(meta["joint_rate_hz"]), meta.get("n_joint_samples"), cfg)
    n_frames = meta.get("n_frames")
    for cam, t in rec.camera_t_ns.items():
        expected = n_frames.get(cam) if isinstance(n_frames, dict) else n_frames
        _check_stream(path, f"camera {cam}", t, float(meta["camera_rate_hz"]), expected, cfg)
        for i, jpeg in enumerate(rec.camera_jpeg[cam]):
            if not (jpeg.startswith(_JPEG_SOI) and jpeg.endswith(_JPEG_EOI)):
                raise RecordingError(path, f"camera {cam} frame {i} is not a complete JPEG")
    for arm, arrays in rec.joints.items():
        for q in JOINT_QUANTITIES:
            bad = ~np.isfinite(arrays[q])
            if bad.any():
                i, j = np.argwhere(bad)[0]
                raise RecordingError(
                    path,
                    f"{arm} {q} of joint {rec.joint_names[arm][j]!r} is {arrays[q][i, j]} "
                    f"at sample {i} (t = {rec.joint_t_ns[i] / 1e9:.6f} s)",
                )


# --- tables ------------------------------------------------------------------------------------------------


def joint_table(rec: EpisodeRecording) -> pa.Table:
    t_ns = np.asarray(rec.joint_t_ns, dtype=np.int64)
    cols: dict[str, pa.Array] = {T_NS: pa.array(t_ns), T: pa.array(t_ns / 1e9)}
    for arm, arrays in rec.joints.items():
        nj = len(rec.joint_names[arm])
        for q in JOINT_QUANTITIES:
            flat = pa.array(np.ascontiguousarray(arrays[q], dtype=np.float32).reshape(-1))
            cols[joint_column(arm, q)] = pa.FixedSizeListArray.from_arrays(flat, nj)
    meta = {
        "episode_id": rec.episode_id,
        "joint_names": json.dumps(rec.joint_names),
        "schema_version": str(SCHEMA_VERSION),
    }
    return pa.table(cols).replace_schema_metadata(meta)


def frame_table(rec: EpisodeRecording) -> pa.Table:
    """Rows in time order, cameras in the metadata's order at equal times: a training step's images
    (one per camera) sit next to each other, usually in one row group."""
    cams = list(rec.camera_t_ns)
    names, index, t_ns, jpegs = [], [], [], []
    for cam in cams:
        n = len(rec.camera_jpeg[cam])
        names.append(np.full(n, cams.index(cam)))
        index.append(np.arange(n, dtype=np.int32))
        t_ns.append(np.asarray(rec.camera_t_ns[cam], dtype=np.int64))
        jpegs.extend(rec.camera_jpeg[cam])
    if not cams:
        return _FRAME_SCHEMA.empty_table()
    cam_i, fi, ts = np.concatenate(names), np.concatenate(index), np.concatenate(t_ns)
    order = np.lexsort((cam_i, ts))
    order_l = order.tolist()
    table = pa.table(
        {
            CAMERA: pa.array(np.asarray(cams, dtype=object)[cam_i[order]], pa.string()),
            FRAME_INDEX: pa.array(fi[order]),
            T_NS: pa.array(ts[order]),
            T: pa.array(ts[order] / 1e9),
            JPEG: pa.array([jpegs[i] for i in order_l], pa.binary()),
        },
        schema=_FRAME_SCHEMA,
    )
    return table.replace_schema_metadata({"episode_id": rec.episode_id})


def read_frame(path: str | Path, camera: str, frame_index: int) -> bytes:
    """One frame's JPEG, reading only the row groups whose statistics can hold it."""
    table = pq.read_table(path, columns=[JPEG], filters=[(CAMERA, "=", camera), (FRAME_INDEX, "=", int(frame_index))])
    if table.num_rows != 1:
        raise KeyError(f"{path}: {table.num_rows} rows for camera {camera!r} frame {frame_index}")
    return table[JPEG][0].as_py()


def _row_value(v: Any) -> Any:
    """Episode-table cell: scalars and lists of scalars as they are, anything nested as a JSON string (as in
    the MCAP metadata record), so every run writes the same column types."""
    if isinstance(v, dict) or (isinstance(v, list) and any(isinstance(x, dict | list) for x in v)):
        return json.dumps(v)
    return v


def episode_row(rec: EpisodeRecording, source_file: str, sha256: str) -> dict[str, Any]:
    row = {k: _row_value(v) for k, v in rec.metadata.items()}
    row.update(
        {
            EPISODE_ID: rec.episode_id,
            SOURCE_FILE: source_file,
            SOURCE_SHA256: sha256,
            SCHEMA_VERSION_COL: SCHEMA_VERSION,
        }
    )
    return row


def _column(name: str, values: list[Any]) -> pa.Array:
    try:
        return pa.array(values)
    except (pa.ArrowInvalid, pa.ArrowTypeError, TypeError):
        # types differ between episodes (e.g. a list in one, a string in another): keep them all as JSON
        log.warning("episode table column %r has mixed types; stored as JSON strings", name)
        return pa.array([None if v is None else v if isinstance(v, str) else json.dumps(v) for v in values])


def write_episode_table(path: Path, rows: list[dict[str, Any]]) -> None:
    """Replace the episode table atomically; rows sorted by episode id, contract columns first."""
    rows = sorted(rows, key=lambda r: str(r[EPISODE_ID]))
    keys: list[str] = [k for k in EPISODE_METADATA_KEYS if any(k in r for r in rows)]
    extra = sorted({k for r in rows for k in r} - set(keys) - {SOURCE_FILE, SOURCE_SHA256, SCHEMA_VERSION_COL})
    keys += extra + [SOURCE_FILE, SOURCE_SHA256, SCHEMA_VERSION_COL]
    table = (
        pa.table({k: _column(k, [r.get(k) for r in rows]) for k in keys})
        if rows
        else pa.table(
            {
                EPISODE_ID: pa.array([], pa.string()),
                SOURCE_FILE: pa.array([], pa.string()),
                SOURCE_SHA256: pa.array([], pa.string()),
                SCHEMA_VERSION_COL: pa.array([], pa.int64()),
            }
        )
    )
    with atomic_path(path) as tmp:
        pq.write_table(table, tmp)


def read_episode_rows(path: Path) -> list[dict[str, Any]]:
    """The current episode table's rows (empty if there is none yet)."""
    if not path.is_file():
        return []
    try:
        return pq.read_table(path).to_pylist()
    except (pa.ArrowInvalid, OSError) as e:
        raise RecordingError(path, f"episode table unreadable ({e}); delete it to convert from scratch") from e


# --- one episode -------------------------------------------------------------------------------------------


def sha256_of(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def file_sha256(path: Path, block: int = 1 << 22) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while chunk := f.read(block):
            h.update(chunk)
    return h.hexdigest()


def convert_episode(mcap_path: str | Path, layout: DatasetLayout, cfg: ConvertConfig) -> dict[str, Any]:
    """Convert one recording; returns its episode-table row. RecordingError (nothing written) if bad."""
    return _convert(Path(mcap_path), layout, cfg)[0]


def _convert(path: Path, layout: DatasetLayout, cfg: ConvertConfig) -> tuple[dict[str, Any], int]:
    try:
        data = path.read_bytes()
    except OSError as e:
        raise RecordingError(path, f"cannot read: {e}") from e
    sha = sha256_of(data)  # of the very bytes converted, so the row cannot describe another version
    rec = read_source_episode(path, data, cfg.source, layout.task)  # conf/source/: sim or ros2
    del data
    check_episode(path, rec, layout.task, cfg)
    joints, frames = joint_table(rec), frame_table(rec)
    ep = rec.episode_id
    # relative to data/raw/<task>/, so the table stays valid when the project moves
    source = path.relative_to(layout.raw_dir).as_posix() if path.is_relative_to(layout.raw_dir) else str(path)
    row = episode_row(rec, source, sha)
    # The row rides in the joint table's footer: a run killed before it wrote the episode table leaves
    # episodes that the next run takes over as they are (`recovered_row`) instead of converting them again.
    joints = joints.replace_schema_metadata({**joints.schema.metadata, _ROW_KEY: json.dumps(row, default=str)})
    # both files reach their final names only once both are written
    with contextlib.ExitStack() as stack:
        j_tmp = stack.enter_context(atomic_path(layout.joints_path(ep)))
        f_tmp = stack.enter_context(atomic_path(layout.frames_path(ep)))
        pq.write_table(joints, j_tmp, compression=cfg.joint_compression)
        pq.write_table(
            frames,
            f_tmp,
            compression=cfg.frame_compression,
            row_group_size=cfg.frame_row_group_size,
            use_dictionary=[CAMERA],
        )
    return row, frames.num_rows


def recovered_row(layout: DatasetLayout, mcap: Path, sha256: str) -> dict[str, Any] | None:
    """The episode-table row of a conversion of exactly this recording (same sha256, same schema version)
    whose joint and frame files are in place but which is not in the table (its run was stopped before it
    wrote the table); None otherwise. The joint file is renamed last, so a current one means both are."""
    ep = episode_id_from_mcap(mcap)
    joints, frames = layout.joints_path(ep), layout.frames_path(ep)
    if not (joints.is_file() and frames.is_file()):
        return None
    try:
        meta = pq.read_schema(joints).metadata or {}
        row = json.loads(meta[_ROW_KEY.encode()])
    except (OSError, ValueError, KeyError, pa.ArrowInvalid):
        return None
    current = (
        isinstance(row, dict)
        and row.get(SOURCE_SHA256) == sha256
        and row.get(SCHEMA_VERSION_COL) == SCHEMA_VERSION
        and str(row.get(EPISODE_ID)) == ep
    )
    return row if current else None


@dataclass
class EpisodeResult:
    source_file: str
    ok: bool
    row: dict[str, Any] | None = None
    error: str | None = None
    seconds: float = 0.0
    source_bytes: int = 0
    frames: int = 0


def try_convert_episode(mcap_path: str | Path, layout: DatasetLayout, cfg: ConvertConfig) -> EpisodeResult:
    """`convert_episode`, with a bad recording turned into a failed result (the run goes on)."""
    path = Path(mcap_path)
    t0 = time.perf_counter()
    size = path.stat().st_size if path.exists() else 0
    try:
        row, n_frames = _convert(path, layout, cfg)
    except RecordingError as e:
        log.error("%s", e)
        return EpisodeResult(path.name, False, error=str(e), seconds=time.perf_counter() - t0, source_bytes=size)
    return EpisodeResult(path.name, True, row=row, seconds=time.perf_counter() - t0, source_bytes=size, frames=n_frames)


# --- the dataset -------------------------------------------------------------------------------------------


@dataclass
class ConvertPlan:
    todo: list[str]  # MCAP files to convert (absolute paths)
    unchanged: list[str]  # episode ids whose row is current
    missing: list[str]  # episode ids in the table whose source file is gone
    # episode id -> row: converted by an earlier run that was stopped before it wrote the episode table
    recovered: dict[str, dict[str, Any]] = field(default_factory=dict)


def plan_conversion(layout: DatasetLayout, cfg: ConvertConfig) -> ConvertPlan:
    """Which recordings need converting: new ones, changed ones (sha256), older schema versions."""
    rows = {str(r[EPISODE_ID]): r for r in read_episode_rows(layout.episodes_path)}
    files = layout.mcap_files()
    check_sources(layout, cfg, files, set(rows))
    for folder in (layout.joints_dir, layout.frames_dir, layout.processed_dir):
        remove_stale_temporaries(folder)  # what a killed earlier run left under temporary names
    todo, unchanged, recovered = [], [], {}
    for f in files:
        ep = episode_id_from_mcap(f)
        row = rows.get(ep)
        current = (
            row is not None
            and not cfg.force
            and row.get(SCHEMA_VERSION_COL) == SCHEMA_VERSION
            and layout.joints_path(row[EPISODE_ID]).is_file()
            and layout.frames_path(row[EPISODE_ID]).is_file()
            and row.get(SOURCE_SHA256) == file_sha256(f)
        )
        if current:
            unchanged.append(str(row[EPISODE_ID]))  # type: ignore[index]
            continue
        again = None if cfg.force or not layout.joints_path(ep).is_file() else recovered_row(layout, f, file_sha256(f))
        if again is not None:
            recovered[ep] = again
        else:
            todo.append(str(f))
    present = {episode_id_from_mcap(f) for f in files}
    return ConvertPlan(todo, unchanged, sorted(set(rows) - present), recovered)


def check_sources(layout: DatasetLayout, cfg: ConvertConfig, files: list[Path], converted: set[str]) -> None:
    """Refuse a run whose raw folder is missing or empty, or that would prune every converted episode
    (unless `convert.allow_prune_all`): most likely a mistyped `paths.raw_dir` or task, not a wish to
    delete the dataset."""
    if cfg.allow_prune_all:
        return
    fix = "check paths.raw_dir and task (or set convert.allow_prune_all=true to empty the dataset on purpose)"
    if not layout.raw_dir.is_dir():
        raise ConvertError(f"{layout.raw_dir}: the raw folder does not exist; nothing was converted or pruned; {fix}")
    if not files:
        raise ConvertError(
            f"{layout.raw_dir}: no recordings (*.mcap) in the raw folder; nothing was converted or pruned; {fix}"
        )
    present = {episode_id_from_mcap(f) for f in files}
    if cfg.prune_missing and converted and not converted & present:
        raise ConvertError(
            f"{layout.raw_dir}: none of the {len(converted)} converted episodes of {layout.episodes_path} has its "
            f"recording there, so this run would prune them all; nothing was converted or pruned; {fix}"
        )


@dataclass
class ConvertReport:
    episodes_path: str
    converted: list[str] = field(default_factory=list)  # episode ids
    unchanged: list[str] = field(default_factory=list)
    failed: dict[str, str] = field(default_factory=dict)  # source file name -> error
    pruned: list[str] = field(default_factory=list)
    recovered: list[str] = field(default_factory=list)  # converted by a stopped earlier run, taken over
    seconds: float = 0.0
    source_bytes: int = 0
    frames: int = 0

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def finish_conversion(
    layout: DatasetLayout, cfg: ConvertConfig, plan: ConvertPlan, results: list[EpisodeResult]
) -> ConvertReport:
    """Merge the results into the episode table (one atomic replace) and prune vanished episodes."""
    rows = {str(r[EPISODE_ID]): r for r in read_episode_rows(layout.episodes_path)}
    report = ConvertReport(str(layout.episodes_path), unchanged=list(plan.unchanged))
    for ep, row in plan.recovered.items():
        rows[ep] = row
        report.recovered.append(ep)
    for res in results:
        report.seconds += res.seconds
        report.source_bytes += res.source_bytes
        if res.ok and res.row is not None:
            rows[str(res.row[EPISODE_ID])] = res.row
            report.converted.append(str(res.row[EPISODE_ID]))
            report.frames += res.frames
        else:
            report.failed[res.source_file] = res.error or "failed"  # an earlier row, if any, stays
    if cfg.prune_missing:
        if plan.missing and not cfg.allow_prune_all and not set(rows) - set(plan.missing):
            raise ConvertError(
                f"{layout.episodes_path}: this run would prune all {len(rows)} episodes; nothing was pruned "
                "(set convert.allow_prune_all=true to empty the dataset on purpose)"
            )
        for ep in plan.missing:
            rows.pop(ep, None)
            report.pruned.append(ep)
    write_episode_table(layout.episodes_path, list(rows.values()))
    atomic_write_text(failures_path(layout), json.dumps(report.failed, indent=1))
    if cfg.prune_missing:
        for ep in plan.missing:
            layout.joints_path(ep).unlink(missing_ok=True)
            layout.frames_path(ep).unlink(missing_ok=True)
    return report


def convert_dataset(cfg: dict[str, Any]) -> ConvertReport:
    """The whole stage in one process (the flow spreads `try_convert_episode` over a task runner)."""
    layout, ccfg = DatasetLayout.from_config(cfg), convert_config(cfg["convert"])
    plan = plan_conversion(layout, ccfg)
    results = [try_convert_episode(f, layout, ccfg) for f in plan.todo]
    return finish_conversion(layout, ccfg, plan, results)
