"""Read an episode MCAP back into an `EpisodeRecording`, checking it on the way.

Our own record walker (the `mcap` library's reader costs ~10 us a message in Python, and its decode
as much again): chunks are decompressed and CRC-checked, message records located with one
`struct.unpack_from` each, and the JointStates of an arm decoded in bulk (`JointStatesCodec`).
Anything wrong -- a file cut short (mid-chunk or before the footer), a bad CRC, an undecodable chunk, a
missing channel, a channel with the wrong schema, metadata that is not JSON -- raises `RecordingError`
naming the file and the problem.
"""

from __future__ import annotations

import json
import struct
import zlib
from io import BytesIO
from pathlib import Path
from typing import Any

import numpy as np
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from google.protobuf.message import DecodeError
from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.reader import make_reader
from mcap.records import Channel, Metadata, Schema
from mcap.writer import MCAP0_MAGIC

from bihil.record.schemas import (
    COMPRESSED_IMAGE_SCHEMA,
    IMAGE_FORMAT,
    JOINT_STATES_SCHEMA,
    MESSAGE_ENCODING,
    JointStatesCodec,
    camera_topic,
    decode_joint_states_slow,
    joint_names_of,
    joint_topic,
    parse_topic,
)
from bihil.record.writer import METADATA_NAME, EpisodeRecording

_MAGIC_LEN = len(MCAP0_MAGIC)
_REC_HEAD = struct.Struct("<BQ")  # opcode, content length
_MSG_HEAD = struct.Struct("<BQHIQQ")  # opcode, length, channel, sequence, log_time, publish_time
_CHUNK_HEAD = struct.Struct("<QQQI")  # start, end, uncompressed size, uncompressed crc
_OPCODE_NAMES = {int(op): op.name.lower() for op in Opcode}
_EXPECTED_SCHEMA = {"joints": JOINT_STATES_SCHEMA, "camera": COMPRESSED_IMAGE_SCHEMA}


class RecordingError(ValueError):
    """A recording that cannot be used; the message says which file and what is wrong."""

    def __init__(self, path: str | Path, problem: str):
        self.path, self.problem = Path(path), problem
        super().__init__(f"{path}: {problem}")


class McapWalk:
    """Schemas, channels, metadata and message locations found in one pass over the records."""

    def __init__(self) -> None:
        self.schemas: dict[int, Schema] = {}
        self.channels: dict[int, Channel] = {}
        self.metadata: dict[str, dict[str, str]] = {}
        # channel id -> (log times, buffers, data starts, data ends), buffers holding each message
        self.messages: dict[int, tuple[list[int], list[bytes], list[int], list[int]]] = {}


def _opname(op: int) -> str:
    return _OPCODE_NAMES.get(op, f"opcode 0x{op:02x}")


def _walk_records(raw: bytes, start: int, end: int, walk: McapWalk, where: str, path: Path) -> int | None:
    """Walk the records in raw[start:end]; the offset after the footer record if one ends the walk."""
    buf = memoryview(raw)
    pos = start
    unpack_head, unpack_msg = _REC_HEAD.unpack_from, _MSG_HEAD.unpack_from
    messages = walk.messages
    while pos < end:
        if pos + 9 > end:
            raise RecordingError(
                path,
                f"truncated: {where} ends inside the header of a {_opname(buf[pos])} record at byte {pos}",
            )
        op, length = unpack_head(buf, pos)
        body, nxt = pos + 9, pos + 9 + length
        if nxt > end:
            raise RecordingError(
                path,
                f"truncated: {where} ends inside a {_opname(op)} record (at byte {pos}, "
                f"{length} bytes announced, {end - body} present)",
            )
        if op == Opcode.MESSAGE:
            if length < 22:
                raise RecordingError(path, f"corrupt: message record of {length} bytes at byte {pos} ({where})")
            _, _, cid, _, log_time, _ = unpack_msg(buf, pos)
            entry = messages.get(cid)
            if entry is None:
                entry = messages[cid] = ([], [], [], [])
            entry[0].append(log_time)
            entry[1].append(raw)  # slicing bytes later is cheaper than slicing a memoryview
            entry[2].append(body + 22)
            entry[3].append(nxt)
        elif op == Opcode.CHUNK:
            _read_chunk(buf, body, nxt, walk, path)
        elif op in (Opcode.SCHEMA, Opcode.CHANNEL, Opcode.METADATA):
            stream = ReadDataStream(BytesIO(buf[body:nxt]))
            try:
                if op == Opcode.SCHEMA:
                    s = Schema.read(stream)
                    walk.schemas[s.id] = s
                elif op == Opcode.CHANNEL:
                    c = Channel.read(stream)
                    walk.channels[c.id] = c
                else:
                    m = Metadata.read(stream)
                    walk.metadata[m.name] = m.metadata
            except (McapError, struct.error, UnicodeDecodeError) as e:
                raise RecordingError(path, f"corrupt {_opname(op)} record at byte {pos}: {e}") from e
        elif op == Opcode.FOOTER:
            return nxt
        elif op == Opcode.HEADER and pos != _MAGIC_LEN:
            raise RecordingError(path, f"corrupt: a header record at byte {pos} ({where})")
        elif op not in _OPCODE_NAMES:
            raise RecordingError(path, f"corrupt: unknown record opcode 0x{op:02x} at byte {pos} ({where})")
        pos = nxt
    return None


def _read_chunk(buf: memoryview, body: int, end: int, walk: McapWalk, path: Path) -> None:
    try:
        _, _, usize, ucrc = _CHUNK_HEAD.unpack_from(buf, body)
        (clen,) = struct.unpack_from("<I", buf, body + 28)
        p = body + 32
        compression = bytes(buf[p : p + clen]).decode("utf-8")
        (dlen,) = struct.unpack_from("<Q", buf, p + clen)
    except (struct.error, UnicodeDecodeError) as e:
        raise RecordingError(path, f"corrupt chunk header at byte {body - 9}: {e}") from e
    dstart = p + clen + 8
    if dstart + dlen != end:
        raise RecordingError(path, f"corrupt chunk at byte {body - 9}: data length {dlen} does not fit the record")
    packed = buf[dstart:end]
    try:
        if compression == "zstd":
            import zstandard

            data = zstandard.ZstdDecompressor().decompress(packed, max_output_size=usize)
        elif compression == "lz4":
            import lz4.frame

            data = lz4.frame.decompress(packed)
        elif compression == "":
            data = bytes(packed)
        else:
            raise RecordingError(path, f"chunk at byte {body - 9} uses unsupported compression {compression!r}")
    except RecordingError:
        raise
    except Exception as e:  # zstd/lz4 raise their own error types
        raise RecordingError(path, f"corrupt chunk at byte {body - 9}: cannot {compression}-decompress: {e}") from e
    if len(data) != usize:
        raise RecordingError(
            path, f"corrupt chunk at byte {body - 9}: {len(data)} bytes decompressed, {usize} announced"
        )
    if ucrc and zlib.crc32(data) != ucrc:
        raise RecordingError(path, f"corrupt chunk at byte {body - 9}: CRC mismatch")
    if _walk_records(data, 0, len(data), walk, f"chunk at byte {body - 9}", path) is not None:
        raise RecordingError(path, f"corrupt chunk at byte {body - 9}: it holds a footer record")


def walk_file(path: Path, data: bytes) -> McapWalk:
    """One pass over a whole MCAP file's bytes (the episode reader's and the ROS 2 bag reader's): its schemas,
    channels, metadata and where every message is; a file without the magic, the footer or the closing magic is
    refused with a `RecordingError` naming it."""
    if len(data) < _MAGIC_LEN or data[:_MAGIC_LEN] != MCAP0_MAGIC:
        raise RecordingError(path, "not an MCAP file (no MCAP magic at the start)")
    walk = McapWalk()
    footer_end = _walk_records(data, _MAGIC_LEN, len(data), walk, "the file", path)
    if footer_end is None:
        raise RecordingError(path, f"truncated: no footer record in {len(data)} bytes; the recording was not finished")
    rest = data[footer_end:]
    if rest != MCAP0_MAGIC:
        if MCAP0_MAGIC.startswith(rest):
            raise RecordingError(path, "truncated: the closing MCAP magic after the footer is missing")
        raise RecordingError(path, f"corrupt: {len(rest)} bytes after the footer are not the closing magic")
    return walk


def _decode_metadata(path: Path, raw: dict[str, str]) -> dict[str, Any]:
    out = {}
    for k, v in raw.items():
        try:
            out[k] = json.loads(v)
        except json.JSONDecodeError as e:
            raise RecordingError(path, f"metadata {METADATA_NAME!r} key {k!r} is not JSON ({e.msg}): {v[:60]!r}") from e
    return out


def read_metadata(path: str | Path) -> dict[str, Any]:
    """The episode's metadata record, JSON-decoded, read through the summary's index (cheap)."""
    path = Path(path)
    try:
        with open(path, "rb") as f:
            records = [m for m in make_reader(f).iter_metadata() if m.name == METADATA_NAME]
    except OSError as e:
        raise RecordingError(path, f"cannot open: {e}") from e
    except Exception as e:  # the mcap reader raises many kinds on a bad file
        raise RecordingError(path, f"cannot read metadata ({type(e).__name__}: {e})") from e
    if not records:
        raise RecordingError(path, f"no {METADATA_NAME!r} metadata record")
    return _decode_metadata(path, records[-1].metadata)


def _joined(entry: tuple[list[int], list[Any], list[int], list[int]]) -> tuple[np.ndarray, np.ndarray, bytes]:
    """(log times, data ends in the joined buffer, joined message data) of one channel, in log-time order."""
    times, bufs, starts, ends = entry
    t = np.asarray(times, dtype=np.int64)
    order = np.argsort(t, kind="stable")
    if np.any(order != np.arange(len(order))):
        bufs = [bufs[i] for i in order]
        starts = [starts[i] for i in order]
        ends = [ends[i] for i in order]
        t = t[order]
    joined = b"".join(map(bytes.__getitem__, bufs, map(slice, starts, ends)))
    return t, np.cumsum(np.asarray(ends) - np.asarray(starts)), joined


def read_episode_mcap(path: str | Path, *, data: bytes | None = None) -> EpisodeRecording:
    """Read and check a recording written by `write_episode_mcap` (or any writer of the same topics).

    `data`: the file's bytes if the caller already has them (convert hashes the same bytes)."""
    path = Path(path)
    if data is None:
        try:
            data = path.read_bytes()
        except OSError as e:
            raise RecordingError(path, f"cannot read: {e}") from e
    walk = walk_file(path, data)

    if METADATA_NAME not in walk.metadata:
        raise RecordingError(path, f"no {METADATA_NAME!r} metadata record")
    metadata = _decode_metadata(path, walk.metadata[METADATA_NAME])

    by_topic: dict[str, Channel] = {}
    for c in walk.channels.values():
        kind = parse_topic(c.topic)
        if kind is None:
            continue  # not one of ours: ignored (a recording may carry more)
        schema = walk.schemas.get(c.schema_id)
        want = _EXPECTED_SCHEMA[kind[0]]
        if schema is None:
            raise RecordingError(path, f"channel {c.topic} refers to schema id {c.schema_id}, which the file lacks")
        if schema.name != want or schema.encoding != "protobuf" or c.message_encoding != MESSAGE_ENCODING:
            raise RecordingError(
                path,
                f"channel {c.topic} has schema {schema.name!r} ({schema.encoding or 'no'} encoding, "
                f"{c.message_encoding!r} messages), expected {want!r} (protobuf)",
            )
        by_topic[c.topic] = c
    for cid in walk.messages:
        if cid not in walk.channels:
            raise RecordingError(path, f"messages on channel id {cid}, which has no channel record")

    arms = metadata.get("arms") or sorted(k[1] for t in by_topic if (k := parse_topic(t)) and k[0] == "joints")
    cameras = metadata.get("cameras")
    if cameras is None:
        cameras = sorted(k[1] for t in by_topic if (k := parse_topic(t)) and k[0] == "camera")
    if not arms:
        raise RecordingError(path, "no joint_states channel")
    for topic in [joint_topic(a) for a in arms] + [camera_topic(c) for c in cameras]:
        if topic not in by_topic:
            raise RecordingError(path, f"missing channel {topic} (metadata lists it)")
        if by_topic[topic].id not in walk.messages:
            raise RecordingError(path, f"channel {topic} has no messages")

    joint_names: dict[str, list[str]] = {}
    joints: dict[str, dict[str, np.ndarray]] = {}
    joint_t: np.ndarray | None = None
    meta_names = metadata.get("joint_names") if isinstance(metadata.get("joint_names"), dict) else None
    for arm in arms:
        topic = joint_topic(arm)
        t, ends, joined = _joined(walk.messages[by_topic[topic].id])
        try:
            names = joint_names_of(joined[: int(ends[0])])
            arrays = JointStatesCodec(names).decode_fast(np.frombuffer(joined, np.uint8), ends)
            if arrays is None:
                starts = np.concatenate([[0], ends[:-1]]).tolist()
                datas = [joined[s:e] for s, e in zip(starts, ends.tolist(), strict=True)]
                arrays = decode_joint_states_slow(datas, names, topic)
        except (DecodeError, ValueError) as e:
            raise RecordingError(path, f"{topic}: cannot decode foxglove.JointStates: {e}") from e
        if meta_names is not None and meta_names.get(arm) is not None and list(meta_names[arm]) != names:
            raise RecordingError(path, f"{topic}: joints {names} differ from the metadata's {meta_names[arm]}")
        if joint_t is None:
            joint_t = t
        elif not np.array_equal(t, joint_t):
            raise RecordingError(
                path,
                f"{topic}: {len(t)} samples whose times differ from {joint_topic(arms[0])}'s "
                f"{len(joint_t)}: arms must be sampled together",
            )
        joint_names[arm], joints[arm] = names, arrays

    camera_t: dict[str, np.ndarray] = {}
    camera_jpeg: dict[str, list[bytes]] = {}
    for cam in cameras:
        topic = camera_topic(cam)
        times, bufs, starts, ends = walk.messages[by_topic[topic].id]
        t = np.asarray(times, dtype=np.int64)
        order = np.argsort(t, kind="stable").tolist()
        images = []
        msg = CompressedImage()
        try:
            # parsed straight from the chunk buffers: joining ~40 MB of JPEGs first would double the copying
            for i, k in enumerate(order):
                msg.ParseFromString(memoryview(bufs[k])[starts[k] : ends[k]])
                if msg.format != IMAGE_FORMAT:
                    raise RecordingError(
                        path, f"{topic}: message {i} has format {msg.format!r}, expected {IMAGE_FORMAT!r}"
                    )
                images.append(msg.data)
        except DecodeError as e:
            raise RecordingError(path, f"{topic}: cannot decode foxglove.CompressedImage: {e}") from e
        camera_t[cam], camera_jpeg[cam] = t[order], images

    assert joint_t is not None
    return EpisodeRecording(
        episode_id=str(metadata.get("episode_id", path.name.removesuffix(".mcap"))),
        metadata=metadata,
        joint_names=joint_names,
        joint_t_ns=joint_t,
        joints=joints,
        camera_t_ns=camera_t,
        camera_jpeg=camera_jpeg,
    )
