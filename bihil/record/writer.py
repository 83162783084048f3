"""Write one episode, buffered in memory by the simulator, to an MCAP file.

The file is what the `mcap` library's own writer would make (header, schemas and channels up front,
the `episode` metadata record, zstd chunks each followed by its message indexes, then a summary with
schemas, channels, statistics, chunk and metadata indexes, summary offsets and the footer), but the
message records are laid out in bulk: the library's writer costs ~4 us a message in Python, i.e. ~0.5 s
for the 120,000 JointStates of a 60 s episode before any protobuf work. Records come from
`mcap.records` wherever there are few of them.
"""

from __future__ import annotations

import json
import struct
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.JointStates_pb2 import JointStates
from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import (
    Channel,
    ChunkIndex,
    DataEnd,
    Footer,
    Header,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)
from mcap.writer import MCAP0_MAGIC

from bihil.atomic import atomic_path
from bihil.record.schemas import (
    COMPRESSED_IMAGE_SCHEMA,
    IMAGE_FORMAT,
    JOINT_STATES_SCHEMA,
    MESSAGE_ENCODING,
    NS_PER_S,
    QUANTITIES,
    SCHEMA_ENCODING,
    JointStatesCodec,
    camera_topic,
    joint_topic,
    schema_bytes,
)

METADATA_NAME = "episode"  # the MCAP metadata record holding the episode's facts
PROFILE = ""  # no ROS profile: plain protobuf channels
LIBRARY = "bihil"
DEFAULT_CHUNK_SIZE = 4 * 1024 * 1024  # bytes of records per chunk before compression
COMPRESSIONS = ("zstd", "lz4", "none")
# zstd level 1: measured ~2.5x faster than the default 3 on recordings (joints + JPEG), same ratio (~2)
ZSTD_LEVEL = 1

# Message record: opcode u8, length u64, channel u16, sequence u32, log_time u64, publish_time u64.
_MSG_HEADER = np.dtype([("op", "u1"), ("len", "<u8"), ("ch", "<u2"), ("seq", "<u4"), ("log", "<u8"), ("pub", "<u8")])
MESSAGE_HEADER_SIZE = _MSG_HEADER.itemsize  # 31
_MSG_FIXED = MESSAGE_HEADER_SIZE - 9  # record content before the data: 22 bytes


@dataclass
class EpisodeRecording:
    """One episode as the simulator buffers it (and as `read_episode_mcap` returns it)."""

    episode_id: str
    metadata: dict[str, Any]  # JSON-able; written as MCAP metadata "episode", each value json.dumps'd
    joint_names: dict[str, list[str]]  # arm -> joint names
    joint_t_ns: np.ndarray  # int64 (T,), ns from the episode start, shared by all arms
    joints: dict[str, dict[str, np.ndarray]]  # arm -> {"position","velocity","effort"} -> float64 (T, J)
    camera_t_ns: dict[str, np.ndarray]  # camera -> int64 (F,)
    camera_jpeg: dict[str, list[bytes]]  # camera -> F JPEG byte strings

    def validate(self) -> None:
        """Shapes agree; raises ValueError naming the arm or camera that does not."""
        t = np.asarray(self.joint_t_ns)
        if t.ndim != 1:
            raise ValueError(f"{self.episode_id}: joint_t_ns must be 1-D, got shape {t.shape}")
        if set(self.joints) != set(self.joint_names):
            raise ValueError(
                f"{self.episode_id}: arms in joints {sorted(self.joints)} != joint_names {sorted(self.joint_names)}"
            )
        listed = self.metadata.get("arms")
        if listed is not None and list(listed) != list(self.joint_names):
            raise ValueError(
                f"{self.episode_id}: the metadata lists arms {list(listed)}, the recording has {list(self.joint_names)}"
            )
        for arm, arrays in self.joints.items():
            want = (t.shape[0], len(self.joint_names[arm]))
            for q in QUANTITIES:
                if q not in arrays:
                    raise ValueError(f"{self.episode_id}: arm {arm!r} lacks {q!r}")
                if np.shape(arrays[q]) != want:
                    raise ValueError(f"{self.episode_id}: {arm}.{q} has shape {np.shape(arrays[q])}, expected {want}")
        if set(self.camera_t_ns) != set(self.camera_jpeg):
            raise ValueError(
                f"{self.episode_id}: cameras in camera_t_ns {sorted(self.camera_t_ns)} != "
                f"camera_jpeg {sorted(self.camera_jpeg)}"
            )
        for cam, ts in self.camera_t_ns.items():
            if np.shape(ts) != (len(self.camera_jpeg[cam]),):
                raise ValueError(
                    f"{self.episode_id}: camera {cam!r} has {np.shape(ts)} timestamps and "
                    f"{len(self.camera_jpeg[cam])} images"
                )
        for name, ts in [("joints", t), *self.camera_t_ns.items()]:
            ts = np.asarray(ts)
            if ts.size and (ts.min() < 0 or np.any(np.diff(ts) < 0)):
                raise ValueError(f"{self.episode_id}: {name} timestamps must be >= 0 and non-decreasing")


def _json_default(obj: Any) -> Any:
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    raise TypeError(f"metadata value of type {type(obj).__name__} is not JSON-able")


def encode_metadata(metadata: dict[str, Any]) -> dict[str, str]:
    return {str(k): json.dumps(v, default=_json_default) for k, v in metadata.items()}


def _headers(channel_id: int, t_ns: np.ndarray, data_sizes: np.ndarray) -> np.ndarray:
    """(N, 31) uint8: the message record headers of one channel (sequence = index in the channel)."""
    n = t_ns.shape[0]
    h = np.empty(n, dtype=_MSG_HEADER)
    h["op"] = Opcode.MESSAGE
    h["len"] = data_sizes + _MSG_FIXED
    h["ch"] = channel_id
    h["seq"] = np.arange(n, dtype=np.uint32)
    h["log"] = t_ns
    h["pub"] = t_ns
    return h.view(np.uint8).reshape(n, MESSAGE_HEADER_SIZE)


@dataclass
class _ChannelRecords:
    channel_id: int
    buf: bytes  # the channel's message records back to back (bytes: slicing is cheaper than memoryview)
    sizes: np.ndarray  # int64 (N,) record sizes
    t_ns: np.ndarray  # int64 (N,)


def _joint_records(
    channel_id: int, codec: JointStatesCodec, t_ns: np.ndarray, arrays: dict[str, np.ndarray]
) -> _ChannelRecords:
    headers = _headers(channel_id, t_ns, codec.message_sizes(t_ns))
    flat, sizes = codec.encode_flat(t_ns, arrays, prefix=headers)
    return _ChannelRecords(channel_id, flat.tobytes(), sizes, t_ns)


def _image_records(channel_id: int, camera: str, t_ns: np.ndarray, jpegs: list[bytes]) -> _ChannelRecords:
    msg = CompressedImage(frame_id=camera, format=IMAGE_FORMAT)
    datas = []
    for t, jpeg in zip(t_ns.tolist(), jpegs, strict=True):
        msg.timestamp.seconds, msg.timestamp.nanos = divmod(t, NS_PER_S)
        msg.data = jpeg
        datas.append(msg.SerializeToString())
    data_sizes = np.fromiter((len(d) for d in datas), dtype=np.int64, count=len(datas))
    headers = _headers(channel_id, t_ns, data_sizes).tobytes()
    hs = MESSAGE_HEADER_SIZE
    buf = b"".join(b for i, d in enumerate(datas) for b in (headers[i * hs : (i + 1) * hs], d))
    return _ChannelRecords(channel_id, buf, data_sizes + hs, t_ns)


def _compress(data: bytes, compression: str, level: int = ZSTD_LEVEL) -> bytes:
    if compression == "zstd":
        import zstandard

        return zstandard.ZstdCompressor(level=level).compress(data)
    if compression == "lz4":
        import lz4.frame

        return lz4.frame.compress(data)
    return data


def _record(opcode: int, content: bytes) -> bytes:
    return struct.pack("<BQ", opcode, len(content)) + content


def _built(record: Any) -> bytes:
    rb = RecordBuilder()
    record.write(rb)
    return rb.end()


class _Out:
    """The output stream plus its position (tell() on a buffered file is not free)."""

    def __init__(self, f: BinaryIO):
        self.f, self.pos = f, 0

    def write(self, data: bytes | memoryview) -> int:
        start = self.pos
        self.f.write(data)
        self.pos += len(data)
        return start


def write_episode_mcap(
    path: str | Path,
    rec: EpisodeRecording,
    *,
    compression: str = "zstd",
    chunk_size: int = DEFAULT_CHUNK_SIZE,
    zstd_level: int = ZSTD_LEVEL,
) -> int:
    """Write `rec` to `path` (atomically: a temporary sibling renamed when complete). Returns its size."""
    if compression not in COMPRESSIONS:
        raise ValueError(f"compression {compression!r}: expected one of {COMPRESSIONS}")
    if chunk_size <= 0:
        raise ValueError(f"chunk_size must be positive, got {chunk_size}")
    rec.validate()
    path = Path(path)
    joint_t = np.asarray(rec.joint_t_ns, dtype=np.int64)

    # channels: arms first, then cameras (ties in log time keep this order)
    schemas = [
        Schema(1, schema_bytes(JointStates), SCHEMA_ENCODING, JOINT_STATES_SCHEMA),
        Schema(2, schema_bytes(CompressedImage), SCHEMA_ENCODING, COMPRESSED_IMAGE_SCHEMA),
    ]
    channels: list[Channel] = []
    records: list[_ChannelRecords] = []
    for arm, names in rec.joint_names.items():
        cid = len(channels) + 1
        channels.append(Channel(cid, joint_topic(arm), MESSAGE_ENCODING, {}, 1))
        records.append(_joint_records(cid, JointStatesCodec(names), joint_t, rec.joints[arm]))
    for cam, ts in rec.camera_t_ns.items():
        cid = len(channels) + 1
        channels.append(Channel(cid, camera_topic(cam), MESSAGE_ENCODING, {}, 2))
        records.append(_image_records(cid, cam, np.asarray(ts, dtype=np.int64), rec.camera_jpeg[cam]))

    # one global log-time order over all channels
    t_all = np.concatenate([r.t_ns for r in records])
    ch_all = np.concatenate([np.full(r.t_ns.shape[0], r.channel_id, np.int64) for r in records])
    sizes_all = np.concatenate([r.sizes for r in records])
    pieces: list[bytes] = []
    for r in records:
        ends = np.cumsum(r.sizes)
        pieces.extend(map(r.buf.__getitem__, map(slice, (ends - r.sizes).tolist(), ends.tolist())))
    order = np.lexsort((ch_all, t_all))  # by log time, then channel; stable within a channel
    t_sorted, ch_sorted, sizes_sorted = t_all[order], ch_all[order], sizes_all[order]
    pieces = [pieces[i] for i in order.tolist()]
    cum = np.cumsum(sizes_sorted)

    metadata = Metadata(METADATA_NAME, encode_metadata(rec.metadata))
    counts = {c.id: 0 for c in channels}
    for cid, n in zip(*np.unique(ch_sorted, return_counts=True), strict=True):
        counts[int(cid)] = int(n)

    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        out = _Out(f)
        out.write(MCAP0_MAGIC)
        out.write(_built(Header(PROFILE, LIBRARY)))
        for s in schemas:
            out.write(_built(s))
        for c in channels:
            out.write(_built(c))
        meta_bytes = _built(metadata)
        meta_index = MetadataIndex(out.write(meta_bytes), len(meta_bytes), METADATA_NAME)

        chunk_indexes: list[ChunkIndex] = []
        start, n = 0, len(pieces)
        while start < n:
            base = int(cum[start - 1]) if start else 0
            # like mcap's writer: a chunk closes once it holds more than chunk_size bytes
            end = min(int(np.searchsorted(cum, base + chunk_size, side="right")) + 1, n)
            chunk_indexes.append(
                _write_chunk(
                    out,
                    pieces[start:end],
                    t_sorted[start:end],
                    ch_sorted[start:end],
                    cum[start:end] - sizes_sorted[start:end] - base,
                    compression,
                    zstd_level,
                )
            )
            start = end

        out.write(_built(DataEnd(0)))  # 0: no data-section CRC (each chunk carries its own)
        summary_start = out.pos
        summary = RecordBuilder()
        offsets: list[SummaryOffset] = []

        def group(opcode: int, items: list[Any]) -> None:
            if items:
                g0 = summary.count
                for item in items:
                    item.write(summary)
                offsets.append(SummaryOffset(opcode, summary_start + g0, summary.count - g0))

        group(Opcode.SCHEMA, schemas)
        group(Opcode.CHANNEL, channels)
        group(
            Opcode.STATISTICS,
            [
                Statistics(
                    attachment_count=0,
                    channel_count=len(channels),
                    channel_message_counts=counts,
                    chunk_count=len(chunk_indexes),
                    message_count=n,
                    message_end_time=int(t_sorted[-1]) if n else 0,
                    message_start_time=int(t_sorted[0]) if n else 0,
                    metadata_count=1,
                    schema_count=len(schemas),
                )
            ],
        )
        group(Opcode.CHUNK_INDEX, chunk_indexes)
        group(Opcode.METADATA_INDEX, [meta_index])
        summary_offset_start = summary_start + summary.count
        for o in offsets:
            o.write(summary)
        summary_data = summary.end()
        crc = zlib.crc32(summary_data)
        crc = zlib.crc32(struct.pack("<BQQQ", Opcode.FOOTER, 20, summary_start, summary_offset_start), crc)
        out.write(summary_data)
        out.write(_built(Footer(summary_start, summary_offset_start, crc)))
        out.write(MCAP0_MAGIC)
        size = out.pos
    return size


def _write_chunk(
    out: _Out,
    pieces: list[bytes],
    t_ns: np.ndarray,
    ch: np.ndarray,
    offsets: np.ndarray,
    compression: str,
    zstd_level: int,
) -> ChunkIndex:
    """A chunk record and its message index records; returns the chunk's index entry."""
    data = b"".join(pieces)
    packed = _compress(data, compression, zstd_level)
    comp = b"" if compression == "none" else compression.encode()
    t0, t1 = int(t_ns.min()), int(t_ns.max())
    head = struct.pack("<QQQI", t0, t1, len(data), zlib.crc32(data)) + struct.pack("<I", len(comp)) + comp
    chunk_start = out.write(
        struct.pack("<BQ", Opcode.CHUNK, len(head) + 8 + len(packed)) + head + struct.pack("<Q", len(packed))
    )
    out.write(packed)
    chunk_length = out.pos - chunk_start

    index_start = out.pos
    index_offsets: dict[int, int] = {}
    for cid in np.unique(ch).tolist():
        sel = ch == cid
        pairs = np.empty((int(sel.sum()), 2), dtype="<u8")
        pairs[:, 0], pairs[:, 1] = t_ns[sel], offsets[sel]
        body = struct.pack("<HI", cid, pairs.nbytes) + pairs.tobytes()
        index_offsets[cid] = out.write(_record(Opcode.MESSAGE_INDEX, body))
    return ChunkIndex(
        chunk_length=chunk_length,
        chunk_start_offset=chunk_start,
        compression=comp.decode(),
        compressed_size=len(packed),
        message_end_time=t1,
        message_index_length=out.pos - index_start,
        message_index_offsets=index_offsets,
        message_start_time=t0,
        uncompressed_size=len(data),
    )
