"""Topics, schemas and a vectorised protobuf codec for the recording's messages.

Channels carry the Foxglove protobuf schemas (`foxglove.JointStates`, `foxglove.CompressedImage`) so
Foxglove and the `mcap` library open the files as they are. A 60 s episode holds 120,000 JointStates
messages; encoding them one by one through protobuf costs ~0.25 s an arm in Python, so the codec here
lays the wire bytes of a whole arm out at once with numpy. The layout is protobuf's own
(tests compare it byte for byte with `SerializeToString`); decoding checks that layout and otherwise
falls back to protobuf's parser, so files from other writers still read.
"""

from __future__ import annotations

import numpy as np
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.JointStates_pb2 import JointStates
from mcap_protobuf.schema import build_file_descriptor_set

JOINT_STATES_SCHEMA = JointStates.DESCRIPTOR.full_name  # "foxglove.JointStates"
COMPRESSED_IMAGE_SCHEMA = CompressedImage.DESCRIPTOR.full_name  # "foxglove.CompressedImage"
SCHEMA_ENCODING = "protobuf"
MESSAGE_ENCODING = "protobuf"
IMAGE_FORMAT = "jpeg"
NS_PER_S = 1_000_000_000

_JOINT_PREFIX, _JOINT_SUFFIX = "/", "/joint_states"
_CAMERA_PREFIX, _CAMERA_SUFFIX = "/camera/", "/compressed"


def joint_topic(arm: str) -> str:
    return f"{_JOINT_PREFIX}{arm}{_JOINT_SUFFIX}"


def camera_topic(camera: str) -> str:
    return f"{_CAMERA_PREFIX}{camera}{_CAMERA_SUFFIX}"


def parse_topic(topic: str) -> tuple[str, str] | None:
    """`("camera", name)` or `("joints", arm)` for our topics, None for anything else."""
    if topic.startswith(_CAMERA_PREFIX) and topic.endswith(_CAMERA_SUFFIX):
        name = topic[len(_CAMERA_PREFIX) : -len(_CAMERA_SUFFIX)]
        return ("camera", name) if name and "/" not in name else None
    if topic.startswith(_JOINT_PREFIX) and topic.endswith(_JOINT_SUFFIX):
        arm = topic[len(_JOINT_PREFIX) : -len(_JOINT_SUFFIX)]
        parts = arm.split("/")
        # an arm ("leader", "follower" of a unimanual task) or a pair's arm ("left/leader", ...)
        return ("joints", arm) if 1 <= len(parts) <= 2 and all(parts) else None
    return None


def schema_bytes(message_class: type) -> bytes:
    """The schema data Foxglove expects: a FileDescriptorSet with the message's file and its imports."""
    return build_file_descriptor_set(message_class).SerializeToString()


# --- protobuf wire format helpers --------------------------------------------------------------------

_WT_VARINT, _WT_I64, _WT_LEN = 0, 1, 2


def _tag(field: int, wire_type: int) -> int:
    return (field << 3) | wire_type


def varint(value: int) -> bytes:
    out = bytearray()
    while True:
        byte = value & 0x7F
        value >>= 7
        if value:
            out.append(byte | 0x80)
        else:
            out.append(byte)
            return bytes(out)


def varint_matrix(values: np.ndarray, width: int) -> tuple[np.ndarray, np.ndarray]:
    """Varints of non-negative `values`, left-aligned in a (N, width) uint8 matrix, and their lengths."""
    v = values.astype(np.uint64)
    if v.size and int(v.max()) >= 1 << (7 * width):
        raise ValueError(f"value {int(v.max())} needs more than {width} varint bytes")
    groups = np.stack([(v >> np.uint64(7 * k)) & np.uint64(0x7F) for k in range(width)], axis=1)
    lengths = np.ones(v.shape[0], dtype=np.int64)
    for k in range(1, width):
        lengths += (v >= np.uint64(1 << (7 * k))).astype(np.int64)
    cont = np.arange(width)[None, :] < (lengths[:, None] - 1)  # continuation bit on all but the last
    out = (groups | (cont.astype(np.uint64) << np.uint64(7))).astype(np.uint8)
    return out, lengths


def ragged_concat(parts: list[tuple[np.ndarray, np.ndarray]]) -> np.ndarray:
    """Row i of the result is the concatenation of part_k[i, :len_k[i]] over k, rows back to back.

    Each part is a (N, w) uint8 matrix with its per-row lengths (N,); boolean indexing keeps row-major
    order, so one mask over the stacked parts yields the whole flat buffer without a Python loop."""
    matrix = np.concatenate([m for m, _ in parts], axis=1)
    mask = np.concatenate([np.arange(m.shape[1])[None, :] < lens[:, None] for m, lens in parts], axis=1)
    return matrix[mask]


# --- JointStates ----------------------------------------------------------------------------------------

# JointStates: 1 timestamp (Timestamp: 1 seconds, 2 nanos), 2 joints (repeated JointState).
# JointState: 1 name, 2 position, 3 velocity, 4 acceleration, 5 effort (doubles, explicit presence).
_FIELD_BY_QUANTITY = {"position": 2, "velocity": 3, "effort": 5}
QUANTITIES = tuple(_FIELD_BY_QUANTITY)
_SECONDS_WIDTH = 5  # varint bytes: seconds below 2^35
_NANOS_WIDTH = 5  # nanos below 1e9 < 2^35


class JointStatesCodec:
    """Encode/decode all JointStates messages of one arm (fixed joint names) at once."""

    def __init__(self, names: list[str]):
        self.names = list(names)
        template = bytearray()
        self._double_offsets: dict[str, list[int]] = {q: [] for q in QUANTITIES}
        for name in self.names:
            name_b = name.encode("utf-8")
            body = bytearray([_tag(1, _WT_LEN)]) + varint(len(name_b)) + name_b
            offsets = {}
            for q, field in _FIELD_BY_QUANTITY.items():
                body.append(_tag(field, _WT_I64))
                offsets[q] = len(body)
                body += bytes(8)
            head = bytes([_tag(2, _WT_LEN)]) + varint(len(body))
            for q in QUANTITIES:
                self._double_offsets[q].append(len(template) + len(head) + offsets[q])
            template += head + body
        self.joints_template = np.frombuffer(bytes(template), dtype=np.uint8)
        # Every byte that is not part of a double: what decoding checks a message's tail against.
        fixed = np.ones(len(template), dtype=bool)
        for offs in self._double_offsets.values():
            for o in offs:
                fixed[o : o + 8] = False
        self._fixed_mask = fixed

    @property
    def joints_size(self) -> int:
        return len(self.joints_template)

    def _timestamp_parts(self, t_ns: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
        n = t_ns.shape[0]
        if np.any(t_ns < 0):
            raise ValueError("joint timestamps must be >= 0 ns")
        secs, nanos = np.divmod(t_ns.astype(np.int64), NS_PER_S)
        sec_v, sec_len = varint_matrix(secs, _SECONDS_WIDTH)
        nan_v, nan_len = varint_matrix(nanos, _NANOS_WIDTH)
        # proto3 leaves zero scalars out of the wire format
        sec_len = np.where(secs == 0, 0, sec_len + 1)
        nan_len = np.where(nanos == 0, 0, nan_len + 1)
        sec_part = np.concatenate([np.full((n, 1), _tag(1, _WT_VARINT), np.uint8), sec_v], axis=1)
        nan_part = np.concatenate([np.full((n, 1), _tag(2, _WT_VARINT), np.uint8), nan_v], axis=1)
        ts_head = np.empty((n, 2), dtype=np.uint8)
        ts_head[:, 0] = _tag(1, _WT_LEN)
        ts_head[:, 1] = sec_len + nan_len  # at most 12 < 128: one varint byte
        return [(ts_head, np.full(n, 2, dtype=np.int64)), (sec_part, sec_len), (nan_part, nan_len)]

    def message_sizes(self, t_ns: np.ndarray) -> np.ndarray:
        """Serialised size of each message (only the timestamp varints vary)."""
        return sum(lens for _, lens in self._timestamp_parts(t_ns)) + self.joints_size

    def encode_flat(
        self, t_ns: np.ndarray, arrays: dict[str, np.ndarray], prefix: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """All messages back to back as one uint8 buffer, and each row's size.

        `prefix` (N, P) uint8, if given, is put before each message (the MCAP record header), so the
        writer gets whole records in one pass. Rows are laid out right-aligned in one matrix (the
        variable head before the fixed joints part) and read out with one boolean mask: ~10x faster
        than serialising message by message."""
        n, nj, size = t_ns.shape[0], len(self.names), self.joints_size
        heads = self._timestamp_parts(t_ns)
        if prefix is not None:
            heads = [(prefix, np.full(n, prefix.shape[1], dtype=np.int64)), *heads]
        head_flat = ragged_concat(heads)
        head_len = sum(lens for _, lens in heads)
        hw = int(sum(m.shape[1] for m, _ in heads))
        matrix = np.empty((n, hw + size), dtype=np.uint8)
        right = np.arange(hw)[None, :] >= (hw - head_len)[:, None]
        head_block = matrix[:, :hw]
        head_block[right] = head_flat
        matrix[:, hw:] = self.joints_template
        for q in QUANTITIES:
            values = np.ascontiguousarray(arrays[q], dtype="<f8")
            if values.shape != (n, nj):
                raise ValueError(f"{q}: shape {values.shape}, expected {(n, nj)}")
            as_bytes = values.view(np.uint8).reshape(n, nj, 8)
            for j, off in enumerate(self._double_offsets[q]):
                matrix[:, hw + off : hw + off + 8] = as_bytes[:, j, :]
        keep = np.ones((n, hw + size), dtype=bool)
        keep[:, :hw] = right
        return matrix[keep], head_len + size

    def encode(self, t_ns: np.ndarray, arrays: dict[str, np.ndarray]) -> list[bytes]:
        """One serialised JointStates per sample (for tests and small writes)."""
        flat, sizes = self.encode_flat(t_ns, arrays)
        buf, ends = flat.tobytes(), np.cumsum(sizes)
        return [buf[e - s : e] for s, e in zip(sizes.tolist(), ends.tolist(), strict=True)]

    def decode_fast(self, flat: np.ndarray, ends: np.ndarray) -> dict[str, np.ndarray] | None:
        """Decode messages laid back to back in `flat` (uint8), message i ending at `ends[i]`.

        Returns None unless every message is exactly [timestamp field][our joints layout], in which
        case the caller falls back to protobuf parsing."""
        n = ends.shape[0]
        size = self.joints_size
        starts = np.concatenate([[0], ends[:-1]]).astype(np.int64)
        lens = ends - starts
        if n == 0:
            return {q: np.zeros((0, len(self.names))) for q in QUANTITIES}
        head_len = lens - size
        if np.any(head_len < 2):
            return None
        # the head must be exactly one length-delimited field 1 (the timestamp) spanning it
        if np.any(flat[starts] != _tag(1, _WT_LEN)) or np.any(flat[starts + 1].astype(np.int64) != head_len - 2):
            return None
        # a strided view of every `size`-byte window: gathering rows needs no (N, size) index matrix
        tails = np.lib.stride_tricks.sliding_window_view(flat, size)[ends - size]
        if not np.array_equal(
            tails[:, self._fixed_mask],
            np.broadcast_to(self.joints_template[self._fixed_mask], (n, int(self._fixed_mask.sum()))),
        ):
            return None
        out = {}
        for q in QUANTITIES:
            cols = [tails[:, o : o + 8] for o in self._double_offsets[q]]
            out[q] = np.ascontiguousarray(np.stack(cols, axis=1)).view("<f8").reshape(n, len(self.names))
        return out


def decode_joint_states_slow(datas: list[bytes], names: list[str], where: str) -> dict[str, np.ndarray]:
    """Protobuf's parser, for messages not in our layout; the joint names must match in every message."""
    n, nj = len(datas), len(names)
    out = {q: np.empty((n, nj)) for q in QUANTITIES}
    msg = JointStates()
    for i, data in enumerate(datas):
        msg.ParseFromString(data)
        got = [j.name for j in msg.joints]
        if got != names:
            raise ValueError(f"{where}: message {i} has joints {got}, the first had {names}")
        for j, js in enumerate(msg.joints):
            out["position"][i, j] = js.position
            out["velocity"][i, j] = js.velocity
            out["effort"][i, j] = js.effort
    return out


def joint_names_of(data: bytes) -> list[str]:
    msg = JointStates()
    msg.ParseFromString(data)
    return [j.name for j in msg.joints]
