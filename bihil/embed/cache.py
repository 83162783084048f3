"""The embedding cache: frame and instruction embeddings per encoder, reused whenever nothing changed.

Layout, under `data/processed/<task>/embeddings/<encoder_id>/` (`encoder_id` from `image_encoder_id` /
`text_encoder_id` in `bihil.embed.encoders`, computed from the config alone):

    encoder.json                 the encoder's spec (name, weights fingerprint, preprocessing, pooling,
                                 dtype) and its hash, the cache key
    frames/<episode_id>.parquet  one row per embedded frame: camera (string), frame_index (int32),
                                 t_ns (int64), content (binary, blake2b-128 of the JPEG bytes),
                                 emb (fixed-size list<float32>[D]); rows in frames-file order
    instructions.parquet         instruction (string), emb (fixed-size list<float32>[D])

Every file carries the key in its Arrow schema metadata (`bihil.embed`). A row is reused when the file's
key equals the encoder's key and its content hash equals the frame's: a re-run decodes and embeds
nothing, a changed encoder (weights, revision, preprocessing, pooling, dtype) recomputes everything, a new
or re-converted episode computes only the frames whose bytes are new. Identical frames (a still scene)
are embedded once. Files are written to a temporary name and renamed (`bihil.atomic`); an episode with an
undecodable frame raises `FrameDecodeError` naming the file and every bad (camera, frame_index), and
writes nothing.

Readers (what the policies call):

    load_frame_embeddings(processed_task_dir, encoder_id, episode_id)
        -> {camera: (frame_indices int64 (n,), embeddings float32 (n, D))}, frame_indices ascending
    load_instruction_embeddings(processed_task_dir, encoder_id) -> {instruction: float32 (D,)}

At inference time, embed live frames with the same encoder and preprocessing through
`ImageEncoder.embed_jpegs` / `embed_images` and instructions with `TextEncoder.embed`."""

from __future__ import annotations

import hashlib
import json
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from bihil.atomic import atomic_path, atomic_write_text
from bihil.data.images import FrameDecodeError, decode_jpeg
from bihil.data.layout import CAMERA, FRAME_INDEX, JPEG, T_NS
from bihil.embed.encoders import ImageEncoder, TextEncoder

META_KEY = b"bihil.embed"
CONTENT = "content"
EMB = "emb"
INSTRUCTION = "instruction"
_HASH_BYTES = 16
# Bad frames listed in an error message before "... and N more".
_MAX_LISTED = 20


def embeddings_dir(processed_task_dir: str | Path, encoder_id: str) -> Path:
    return Path(processed_task_dir) / "embeddings" / encoder_id


def frame_cache_path(processed_task_dir: str | Path, encoder_id: str, episode_id: str) -> Path:
    return embeddings_dir(processed_task_dir, encoder_id) / "frames" / f"{episode_id}.parquet"


def instruction_cache_path(processed_task_dir: str | Path, encoder_id: str) -> Path:
    return embeddings_dir(processed_task_dir, encoder_id) / "instructions.parquet"


def content_hash(data: bytes) -> bytes:
    return hashlib.blake2b(data, digest_size=_HASH_BYTES).digest()


def _read_meta(path: Path) -> dict[str, Any]:
    meta = pq.read_schema(path).metadata or {}
    if META_KEY not in meta:
        raise ValueError(f"{path}: not an embedding cache file (no {META_KEY.decode()} metadata)")
    return json.loads(meta[META_KEY])


def _emb_table(columns: dict[str, pa.Array], emb: np.ndarray, meta: dict[str, Any]) -> pa.Table:
    flat = pa.array(np.ascontiguousarray(emb, np.float32).reshape(-1), pa.float32())
    cols = dict(columns)
    cols[EMB] = pa.FixedSizeListArray.from_arrays(flat, emb.shape[1])
    table = pa.table(cols)
    return table.replace_schema_metadata({META_KEY: json.dumps(meta, sort_keys=True).encode()})


def _emb_array(table: pa.Table, path: Path) -> np.ndarray:
    col = table.column(EMB).combine_chunks()
    if not pa.types.is_fixed_size_list(col.type):
        raise ValueError(f"{path}: column {EMB!r} is {col.type}, expected a fixed-size list of float32")
    dim = col.type.list_size
    values = col.flatten().to_numpy(zero_copy_only=False).astype(np.float32, copy=False)
    return values.reshape(len(col), dim)


def write_manifest(processed_task_dir: str | Path, encoder: ImageEncoder | TextEncoder) -> Path:
    """`encoder.json`: what the cached embeddings were made with (rewritten only when it changes)."""
    path = embeddings_dir(processed_task_dir, encoder.encoder_id) / "encoder.json"
    text = json.dumps(
        {"encoder_id": encoder.encoder_id, "key": encoder.key, "spec": encoder.spec},
        indent=1,
        sort_keys=True,
        default=list,
    )
    if not path.is_file() or path.read_text() != text:
        atomic_write_text(path, text)
    return path


# --- frames ---


@dataclass
class EpisodeEmbedResult:
    episode_id: str
    n_frames: int  # rows in the cache file (frames at the configured stride)
    computed: int  # frames run through the model this time (distinct contents)
    reused: int  # frames taken from the existing cache file
    path: str


def _cached_rows(path: Path, key: str) -> dict[bytes, np.ndarray]:
    """content hash -> embedding of an existing cache file made with the same key ({} otherwise)."""
    if not path.is_file():
        return {}
    try:
        if _read_meta(path).get("key") != key:
            return {}  # another encoder, preprocessing or dtype: nothing in it is valid now
        table = pq.read_table(path, columns=[CONTENT, EMB])
    except (OSError, ValueError, pa.ArrowException):
        return {}  # an unreadable cache file is recomputed, never trusted
    emb = _emb_array(table, path)
    return dict(zip(table.column(CONTENT).to_pylist(), emb, strict=True))


def _read_frames(frames_path: Path, stride: int, read_chunk: int):
    """(camera, frame_index, t_ns, jpeg) chunks at the stride, from the frames table."""
    try:
        pf = pq.ParquetFile(frames_path)
    except (OSError, pa.ArrowException) as err:
        raise ValueError(f"{frames_path}: cannot read the frames table ({err})") from err
    missing = {CAMERA, FRAME_INDEX, T_NS, JPEG} - set(pf.schema_arrow.names)
    if missing:
        raise ValueError(f"{frames_path}: frames table lacks column(s) {sorted(missing)} (docs/contracts.md)")
    for batch in pf.iter_batches(batch_size=read_chunk, columns=[CAMERA, FRAME_INDEX, T_NS, JPEG]):
        if stride > 1:
            fidx = batch.column(FRAME_INDEX).to_numpy(zero_copy_only=False)
            batch = batch.filter(pa.array(fidx % stride == 0))
        yield batch


def embed_episode(
    frames_path: str | Path,
    out_path: str | Path,
    encoder: ImageEncoder,
    stride: int = 1,
    read_chunk: int = 1024,
    progress: Callable[[int], None] | None = None,
) -> EpisodeEmbedResult:
    """Embed one episode's frames (every `stride`-th per camera) into `out_path`, reusing what is cached."""
    frames_path, out_path = Path(frames_path), Path(out_path)
    if stride < 1:
        raise ValueError(f"embed.frame_stride={stride}: must be >= 1")
    episode_id = frames_path.stem
    cached = _cached_rows(out_path, encoder.key)
    fresh: dict[bytes, np.ndarray] = {}
    cams, idxs, tns, hashes = [], [], [], []
    bad: list[tuple[str, int, str]] = []
    for batch in _read_frames(frames_path, stride, read_chunk):
        cam = batch.column(CAMERA).to_pylist()
        fidx = batch.column(FRAME_INDEX).to_numpy(zero_copy_only=False)
        jpegs = batch.column(JPEG).to_pylist()
        todo_hash, todo_img = [], []
        for c, i, data in zip(cam, fidx, jpegs, strict=True):
            h = content_hash(data or b"")
            hashes.append(h)
            if h in cached or h in fresh or h in todo_hash:
                continue
            img, why = decode_jpeg(data or b"")
            if img is None:
                bad.append((c, int(i), why))
                continue
            todo_hash.append(h)
            todo_img.append(img)
        cams.extend(cam)
        idxs.append(fidx)
        tns.append(batch.column(T_NS).to_numpy(zero_copy_only=False))
        if todo_img and not bad:  # once a frame is bad, only keep checking: nothing will be written
            for h, e in zip(todo_hash, encoder.embed_images(todo_img), strict=True):
                fresh[h] = e
        if progress is not None:
            progress(len(cam))
    if bad:
        listed = ", ".join(f"{c}#{i} ({why})" for c, i, why in bad[:_MAX_LISTED])
        more = f" ... and {len(bad) - _MAX_LISTED} more" if len(bad) > _MAX_LISTED else ""
        raise FrameDecodeError(
            f"{frames_path}: episode {episode_id}: {len(bad)} frame(s) cannot be decoded: {listed}{more}; "
            f"nothing was cached for this episode (re-convert it)",
            bad,
        )
    if not hashes:
        raise ValueError(f"{frames_path}: episode {episode_id} has no frames at stride {stride}")
    lookup = {**cached, **fresh}
    emb = np.stack([lookup[h] for h in hashes])
    reused = sum(1 for h in hashes if h in cached)
    columns = {
        CAMERA: pa.array(cams, pa.string()),
        FRAME_INDEX: pa.array(np.concatenate(idxs).astype(np.int32)),
        T_NS: pa.array(np.concatenate(tns).astype(np.int64)),
        CONTENT: pa.array(hashes, pa.binary(_HASH_BYTES)),
    }
    meta = {
        "key": encoder.key,
        "encoder_id": encoder.encoder_id,
        "episode_id": episode_id,
        "stride": stride,
        "dim": int(emb.shape[1]),
    }
    table = _emb_table(columns, emb, meta)
    with atomic_path(out_path) as tmp:
        pq.write_table(table, tmp)
    return EpisodeEmbedResult(episode_id, len(hashes), len(fresh), reused, str(out_path))


def load_frame_embeddings(
    processed_task_dir: str | Path, encoder_id: str, episode_id: str
) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """{camera: (frame_indices int64 (n,) ascending, embeddings float32 (n, D))} of one episode."""
    path = frame_cache_path(processed_task_dir, encoder_id, episode_id)
    if not path.is_file():
        raise FileNotFoundError(
            f"{path}: no cached embeddings of episode {episode_id!r} with encoder "
            f"{encoder_id!r}; run the embed stage (flows/embed.py) first"
        )
    _read_meta(path)
    table = pq.read_table(path, columns=[CAMERA, FRAME_INDEX, EMB])
    emb = _emb_array(table, path)
    cams = np.asarray(table.column(CAMERA).to_pylist(), dtype=object)
    fidx = table.column(FRAME_INDEX).to_numpy().astype(np.int64)
    out = {}
    for cam in dict.fromkeys(cams.tolist()):  # first-seen order
        sel = np.flatnonzero(cams == cam)
        order = sel[np.argsort(fidx[sel], kind="stable")]
        out[cam] = (fidx[order], emb[order])
    return out


# --- instructions ---


@dataclass
class InstructionEmbedResult:
    n: int
    computed: int
    path: str


def embed_instructions(
    processed_task_dir: str | Path, encoder: TextEncoder, instructions: list[str]
) -> InstructionEmbedResult:
    """Embed the task's instructions (cached ones with the same key are kept, new ones added)."""
    if not instructions:
        raise ValueError("embed_instructions: the task lists no subtask instructions (task.subtasks)")
    path = instruction_cache_path(processed_task_dir, encoder.encoder_id)
    have: dict[str, np.ndarray] = {}
    if path.is_file():
        try:
            if _read_meta(path).get("key") == encoder.key:
                have = load_instruction_embeddings(processed_task_dir, encoder.encoder_id)
        except (OSError, ValueError, pa.ArrowException):
            have = {}
    todo = [s for s in dict.fromkeys(instructions) if s not in have]
    if todo:
        have.update(zip(todo, encoder.embed(todo), strict=True))
        names = sorted(have)
        meta = {"key": encoder.key, "encoder_id": encoder.encoder_id, "dim": int(len(have[names[0]]))}
        table = _emb_table({INSTRUCTION: pa.array(names, pa.string())}, np.stack([have[n] for n in names]), meta)
        with atomic_path(path) as tmp:
            pq.write_table(table, tmp)
    return InstructionEmbedResult(len(have), len(todo), str(path))


def load_instruction_embeddings(processed_task_dir: str | Path, encoder_id: str) -> dict[str, np.ndarray]:
    """{instruction: float32 (D,)} for every cached instruction."""
    path = instruction_cache_path(processed_task_dir, encoder_id)
    if not path.is_file():
        raise FileNotFoundError(
            f"{path}: no cached instruction embeddings with encoder {encoder_id!r}; "
            f"run the embed stage (flows/embed.py) first"
        )
    _read_meta(path)
    table = pq.read_table(path)
    emb = _emb_array(table, path)
    return dict(zip(table.column(INSTRUCTION).to_pylist(), emb, strict=True))
