"""DABI: data augmentation by phase-offset downsampling of the 1 kHz joint stream against 100 Hz images.

Joints are logged at 1 kHz, images at 100 Hz: each image period holds r = joint_rate / camera_rate joint
samples. For every image, the N (= 10) joint samples around its timestamp are paired with it, one per
augmented copy: copy k takes the sample at offset o_k = (k - N // 2) * (r // N) samples from the one
nearest the image time. With N = r = 10 the offsets are -5..+4 ms: the samples of the image's own period
[t - 5 ms, t + 5 ms). No integer placement of an even N is exactly symmetric; this one is centred to half
a sample and makes the copies partition the joint stream (every sample is used by exactly one copy), which
is what DABI's downsampling does. With an odd N the offsets are exactly symmetric.

At the first and last frames an offset can fall outside the recording; the index is clamped to the first
or last sample and the row records the sample it really took (`joint_index`, `joint_t_ns`).

Images are never copied: a row references frame (`parent_episode`, camera, `frame_index`) of
`frames/<parent_episode>.parquet` for every camera in `dabi/meta.json`. One file per parent episode,
`dabi/<parent_episode>.parquet`, holds its N copies (rows ordered by offset, then step); columns:
`DABI_COLUMNS` then one `<arm>_<quantity>` column per arm and quantity (followers: the policy's input,
leaders: its target). Labels (subtask, SPR, bin, keyframe) are those of the image time, the same in every
copy. `excluded` marks the steps inside the episode's `excluded_s` spans (a recording's failed tries, e.g. the
scripted operator's fumbles): the low level does not learn those moves (`bihil/train/low_level_dataset.py`),
the high level still sees them."""

from __future__ import annotations

import hashlib
import json
from collections.abc import Collection
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
from rich.progress import track

from bihil.atomic import atomic_path, atomic_write_text
from bihil.data.episodes import read_episodes
from bihil.data.labels import Segments, read_segments, reference_camera, step_labels
from bihil.data.layout import CAMERA, FRAME_INDEX, JOINT_QUANTITIES, T_NS, DatasetLayout, T, joint_column

NS_PER_S = 1_000_000_000
DABI_COLUMNS = (
    "copy_id", "parent_episode", "configuration", "offset_index", "offset_samples",
    "step", "frame_index", "t", "frame_t_ns", "joint_index", "joint_t_ns",
    "segment", "subtask_index", "instruction", "spr", "spr_bin", "keyframe", "excluded",
)  # fmt: skip
META_NAME = "meta.json"


class DabiError(ValueError):
    """Input that DABI cannot align (the message names the file)."""


def dabi_offsets(joint_rate_hz: float, camera_rate_hz: float, n_copies: int) -> np.ndarray:
    """Joint-sample offsets of the N copies from the sample nearest each image: (k - N // 2) * (r // N)."""
    ratio = joint_rate_hz / camera_rate_hz
    r = round(ratio)
    if r < 1 or abs(ratio - r) > 1e-9:
        raise DabiError(f"joint rate {joint_rate_hz} Hz is not a whole multiple of camera rate {camera_rate_hz} Hz")
    if n_copies < 1 or r % n_copies:
        raise DabiError(f"n_copies {n_copies} must divide the {r} joint samples of an image period")
    stride = r // n_copies
    return (np.arange(n_copies) - n_copies // 2) * stride


def copy_id(parent_episode: str, offset_index: int) -> str:
    return f"{parent_episode}_dabi{offset_index:02d}"


def nearest_joint_index(frame_t_ns: np.ndarray, joint_t_ns: np.ndarray, where: str) -> np.ndarray:
    """The joint sample nearest each frame time; a frame with none within half a joint period is an error."""
    if len(joint_t_ns) < 2 or np.any(np.diff(joint_t_ns) <= 0):
        raise DabiError(f"{where}: joint times must increase and hold at least two samples")
    half_period = np.median(np.diff(joint_t_ns)) / 2
    right = np.clip(np.searchsorted(joint_t_ns, frame_t_ns), 0, len(joint_t_ns) - 1)
    left = np.clip(right - 1, 0, len(joint_t_ns) - 1)
    idx = np.where(np.abs(joint_t_ns[left] - frame_t_ns) <= np.abs(joint_t_ns[right] - frame_t_ns), left, right)
    off = np.abs(joint_t_ns[idx] - frame_t_ns)
    if np.any(off > half_period):
        i = int(np.argmax(off))
        raise DabiError(
            f"{where}: frame at {frame_t_ns[i] / NS_PER_S:.4f} s has no joint sample within "
            f"{half_period / 1e6:.2f} ms (nearest {off[i] / 1e6:.2f} ms away)"
        )
    return idx


def read_frame_refs(
    frames_path: Path, cameras: list[str], max_drift_ns: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(frame_index, t_ns, t) of the steps: frames every camera has, timed by the first camera. Cameras
    render on the same control step: a pair more than `max_drift_ns` apart would misalign the copies."""
    table = pq.read_table(frames_path, columns=[CAMERA, FRAME_INDEX, T_NS, T])
    ref = None
    for cam in cameras:
        sub = table.filter(pc.equal(table[CAMERA], cam))
        if sub.num_rows == 0:
            raise DabiError(f"{frames_path}: no frames of camera {cam!r}")
        order = np.argsort(sub[FRAME_INDEX].to_numpy())
        fi, tns, t = (sub[c].to_numpy()[order] for c in (FRAME_INDEX, T_NS, T))
        if ref is None:
            ref = (fi, tns, t)
            continue
        common, a, b = np.intersect1d(ref[0], fi, return_indices=True)
        drift = np.abs(ref[1][a] - tns[b])
        if len(drift) and drift.max() > max_drift_ns:
            raise DabiError(
                f"{frames_path}: camera {cam!r} frame {int(common[np.argmax(drift)])} is "
                f"{drift.max() / 1e6:.3f} ms off camera {cameras[0]!r}"
            )
        ref = tuple(x[a] for x in ref)
    assert ref is not None
    return ref


def excluded_steps(t: np.ndarray, spans: Any, duration_s: float, where: str) -> np.ndarray:
    """Which steps (times `t`, s) lie in one of the episode's `excluded_s` spans [start, end) (None or []: none).
    A span that is not two finite times start < end within the episode is an error naming `where`."""
    out = np.zeros(len(t), dtype=bool)
    for i, span in enumerate(spans or []):
        ok = isinstance(span, list | tuple) and len(span) == 2 and all(isinstance(x, int | float) for x in span)
        a, b = (float(span[0]), float(span[1])) if ok else (np.nan, np.nan)
        if not (np.isfinite(a) and np.isfinite(b) and 0.0 <= a < b <= duration_s + 1e-6):
            raise DabiError(
                f"{where}: excluded_s[{i}] = {span!r}: expected [start_s, end_s] with 0 <= start < end <= the "
                f"episode's {duration_s:.3f} s"
            )
        out |= (t >= a) & (t < b)
    return out


def episode_labels(
    frame_t: np.ndarray, segments: Segments, labels_cfg: dict[str, Any], info: dict[str, Any], episodes_path: Path
) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """One episode's step labels and its `excluded` steps (its failed tries), errors naming the episode table."""
    where = f"{episodes_path} (episode {info['episode_id']})"
    spans = info.get("excluded_s")
    labels = step_labels(frame_t, segments, labels_cfg, spans, where)
    return labels, excluded_steps(frame_t, spans, float(info["duration_s"]), where)


def augment_episode(
    episode: dict[str, Any],
    joints: pa.Table,
    frame_index: np.ndarray,
    frame_t_ns: np.ndarray,
    frame_t: np.ndarray,
    labels: dict[str, np.ndarray],
    n_copies: int,
    where: str = "",
    excluded: np.ndarray | None = None,
) -> pa.Table:
    """The N aligned copies of one episode: one row per (copy, step). `excluded`: per step (`excluded_steps`);
    None: no step is."""
    ep = str(episode["episode_id"])
    offsets = dabi_offsets(float(episode["joint_rate_hz"]), float(episode["camera_rate_hz"]), n_copies)
    joint_t_ns = joints[T_NS].to_numpy()
    base = nearest_joint_index(frame_t_ns, joint_t_ns, where or ep)
    n_steps, n_joint = len(base), len(joint_t_ns)
    jidx = np.clip(base[None, :] + offsets[:, None], 0, n_joint - 1).reshape(-1)
    k = np.repeat(np.arange(n_copies), n_steps)

    def tile(a: np.ndarray) -> np.ndarray:
        return np.tile(a, n_copies)

    def const(value: str, n: int) -> pa.DictionaryArray:
        return pa.DictionaryArray.from_arrays(np.zeros(n, np.int32), pa.array([value], pa.string()))

    n = n_copies * n_steps
    instr = pa.array(labels["instruction"].tolist(), pa.string()).dictionary_encode()
    cols: dict[str, pa.Array] = {
        "copy_id": pa.DictionaryArray.from_arrays(
            k.astype(np.int32), pa.array([copy_id(ep, i) for i in range(n_copies)])
        ),
        "parent_episode": const(ep, n),
        "configuration": const(str(episode["configuration"]), n),
        "offset_index": pa.array(k, pa.int8()),
        "offset_samples": pa.array(offsets[k], pa.int16()),
        "step": pa.array(tile(np.arange(n_steps)), pa.int32()),
        "frame_index": pa.array(tile(frame_index), pa.int32()),
        "t": pa.array(tile(frame_t), pa.float64()),
        "frame_t_ns": pa.array(tile(frame_t_ns), pa.int64()),
        "joint_index": pa.array(jidx, pa.int32()),
        "joint_t_ns": pa.array(joint_t_ns[jidx], pa.int64()),
        "segment": pa.array(tile(labels["segment"]), pa.int16()),
        "subtask_index": pa.array(tile(labels["subtask_index"]), pa.int16()),
        "instruction": pa.DictionaryArray.from_arrays(pa.array(tile(instr.indices.to_numpy())), instr.dictionary),
        "spr": pa.array(tile(labels["spr"]), pa.float32()),
        "spr_bin": pa.array(tile(labels["spr_bin"]), pa.int8()),
        "keyframe": pa.array(tile(labels["keyframe"]), pa.bool_()),
        "excluded": pa.array(tile(np.zeros(n_steps, bool) if excluded is None else excluded), pa.bool_()),
    }
    take = pa.array(jidx, pa.int32())
    for arm in episode["arms"]:
        for q in JOINT_QUANTITIES:
            name = joint_column(arm, q)
            if name not in joints.column_names:
                raise DabiError(f"{where or ep}: joint table has no column {name!r}")
            cols[name] = joints[name].combine_chunks().take(take)
    assert tuple(cols)[: len(DABI_COLUMNS)] == DABI_COLUMNS
    return pa.table(cols)


# --- the stage ---------------------------------------------------------------------------------------


def dabi_path(layout: DatasetLayout, episode_id: str) -> Path:
    return layout.dabi_dir / f"{episode_id}.parquet"


def _stat(path: Path) -> list[int]:
    st = path.stat()
    return [st.st_size, st.st_mtime_ns]


def _fingerprint(episode: dict[str, Any], layout: DatasetLayout, segments: Segments, cfg: dict[str, Any]) -> str:
    ep = str(episode["episode_id"])
    facts = {
        "source": episode.get("source_sha256"),
        "joints": _stat(layout.joints_path(ep)),
        "frames": _stat(layout.frames_path(ep)),
        "segments": [segments.start_s.tolist(), segments.end_s.tolist(), segments.subtask_index.tolist()],
        "labels": cfg["data"]["labels"],
        "dabi": cfg["data"]["dabi"],
        "excluded_s": episode.get("excluded_s"),
        "columns": DABI_COLUMNS,  # a table of another layout is rebuilt
    }
    return hashlib.sha256(json.dumps(facts, sort_keys=True, default=str).encode()).hexdigest()


def read_meta(layout: DatasetLayout) -> dict[str, Any]:
    path = layout.dabi_dir / META_NAME
    return json.loads(path.read_text()) if path.is_file() else {}


def build_dabi(cfg: dict[str, Any]) -> Path:
    """The augment stage: `dabi/<episode>.parquet` per episode (unchanged ones kept), `dabi/meta.json`."""
    layout = DatasetLayout.from_config(cfg)
    episodes = read_episodes(layout.episodes_path)
    segments = read_segments(layout.annotations_path)
    dcfg = cfg["data"]["dabi"]
    n_copies = int(dcfg["n_copies"])
    old = read_meta(layout).get("episodes", {})
    entries: dict[str, Any] = {}
    first: dict[str, Any] | None = None
    for ep, info in track(list(episodes.items()), description="DABI", transient=True):
        if ep not in segments:
            raise DabiError(f"{layout.annotations_path}: episode {ep} has no annotations")
        first = first or info
        fp = _fingerprint(info, layout, segments[ep], cfg)
        out = dabi_path(layout, ep)
        success = info.get("success") is not False  # what the split leaves out (bihil/data/splits.py)
        if old.get(ep, {}).get("fingerprint") == fp and out.is_file():
            entries[ep] = {**old[ep], "success": success}
            continue
        cameras = list(info["cameras"])
        half_period_ns = NS_PER_S / float(info["joint_rate_hz"]) / 2
        frame_index, frame_t_ns, frame_t = read_frame_refs(layout.frames_path(ep), cameras, half_period_ns)
        labels, excluded = episode_labels(frame_t, segments[ep], cfg["data"]["labels"], info, layout.episodes_path)
        joints = pq.read_table(layout.joints_path(ep))
        table = augment_episode(
            info,
            joints,
            frame_index,
            frame_t_ns,
            frame_t,
            labels,
            n_copies,
            where=str(layout.joints_path(ep)),
            excluded=excluded,
        )
        with atomic_path(out) as tmp:
            pq.write_table(table, tmp, compression=dcfg["compression"], row_group_size=int(dcfg["row_group_size"]))
        entries[ep] = {
            "file": out.name,
            "fingerprint": fp,
            "n_steps": int(len(frame_index)),
            "configuration": str(info["configuration"]),
            "success": success,
            "copies": [copy_id(ep, k) for k in range(n_copies)],
        }
    for ep in set(old) - set(entries):  # episodes no longer in the table
        dabi_path(layout, ep).unlink(missing_ok=True)
    if first is None:
        raise DabiError(f"{layout.episodes_path}: no episodes")
    meta = {
        "n_copies": n_copies,
        "offsets_samples": dabi_offsets(
            float(first["joint_rate_hz"]), float(first["camera_rate_hz"]), n_copies
        ).tolist(),
        "joint_rate_hz": float(first["joint_rate_hz"]),
        "camera_rate_hz": float(first["camera_rate_hz"]),
        "cameras": list(first["cameras"]),
        "reference_camera": reference_camera(first, layout.episodes_path),
        "arms": list(first["arms"]),
        "joint_names": first.get("joint_names"),
        "columns": list(DABI_COLUMNS),
        "episodes": entries,
    }
    atomic_write_text(layout.dabi_dir / META_NAME, json.dumps(meta, indent=2))
    return layout.dabi_dir


def read_dabi(
    layout: DatasetLayout, episodes: Collection[str] | None = None, columns: list[str] | None = None
) -> pa.Table:
    """The DABI table of all parent episodes, or of those in `episodes` (a split's: `bihil.data.splits`), in
    the table's order."""
    meta = read_meta(layout)
    if not meta:
        raise FileNotFoundError(f"{layout.dabi_dir / META_NAME}: no DABI table; run the augment stage first")
    parents = list(meta["episodes"])
    if episodes is not None:
        parents = [p for p in parents if p in set(episodes)]
    tables = [pq.read_table(dabi_path(layout, p), columns=columns) for p in parents]
    return pa.concat_tables(tables, promote_options="permissive") if tables else pa.table({})
