"""All `sensor_msgs/msg/JointState` messages of one topic decoded at once, when they share one CDR layout.

The ROS 2 decoder (`mcap_ros2`) costs ~0.16 ms a JointState in Python (20,000 in 3.2 s on the loaded 2-core
development machine, 2026-12-16), i.e. ~10 s per arm for a minute at 1 kHz. A rig's joint-state publisher
sends the same frame_id and joint names in every message, so every message has the same size and the same
bytes except the stamp and the doubles: this module finds that layout in the first message and reads the
stamps and doubles of all of them with numpy. It returns None whenever the messages are not all in that one
layout (the caller then decodes each with the ROS 2 decoder); the caller also compares a few messages
against the ROS 2 decoder before trusting it.

CDR (XCDR1, little-endian, the encapsulation ROS 2 writes): a 4-byte encapsulation header, then fields
aligned to their size counted from the end of that header; strings and sequences are a uint32 count first.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

import numpy as np

_ENCAPSULATION = 4
_CDR_LE = b"\x00\x01"
_U32 = struct.Struct("<I")
QUANTITIES = ("position", "velocity", "effort")


@dataclass(frozen=True)
class JointStateLayout:
    size: int  # bytes of every message
    n_joints: int
    offsets: dict[str, int]  # quantity -> byte offset of its first double


def _align(off: int, n: int) -> int:
    return off + (-(off - _ENCAPSULATION)) % n


def joint_state_layout(msg: bytes) -> JointStateLayout | None:
    """The layout of one JointState message (None: big-endian, short, or arrays not one per joint)."""
    try:
        if msg[:2] != _CDR_LE:
            return None
        off = _ENCAPSULATION + 8  # header.stamp: int32 sec, uint32 nanosec
        (flen,) = _U32.unpack_from(msg, off)
        off += 4 + flen
        off = _align(off, 4)
        (n,) = _U32.unpack_from(msg, off)
        off += 4
        for _ in range(n):
            off = _align(off, 4)
            (slen,) = _U32.unpack_from(msg, off)
            off += 4 + slen
        offsets = {}
        for q in QUANTITIES:
            off = _align(off, 4)
            (count,) = _U32.unpack_from(msg, off)
            off += 4
            if count != n or n == 0:
                return None
            off = _align(off, 8)
            offsets[q] = off
            off += 8 * n
    except struct.error:
        return None
    return JointStateLayout(len(msg), n, offsets) if off == len(msg) else None


@dataclass
class JointStates:
    stamps_ns: np.ndarray  # int64 (N,) header.stamp
    values: dict[str, np.ndarray]  # quantity -> float64 (N, J), in the messages' joint order


def decode_joint_states_bulk(messages: list[bytes]) -> JointStates | None:
    """Stamps and arrays of every message, or None unless all share the first message's layout and bytes
    (frame_id, names, counts)."""
    if not messages:
        return None
    layout = joint_state_layout(messages[0])
    if layout is None or any(len(m) != layout.size for m in messages):
        return None
    n, size, nj = len(messages), layout.size, layout.n_joints
    buf = np.frombuffer(b"".join(messages), dtype=np.uint8).reshape(n, size)
    fixed = np.ones(size, dtype=bool)
    fixed[_ENCAPSULATION : _ENCAPSULATION + 8] = False
    for off in layout.offsets.values():
        fixed[off : off + 8 * nj] = False
    if not np.array_equal(buf[:, fixed], np.broadcast_to(buf[0, fixed], (n, int(fixed.sum())))):
        return None
    stamp = np.ascontiguousarray(buf[:, _ENCAPSULATION : _ENCAPSULATION + 8])
    sec = stamp[:, :4].copy().view("<i4").reshape(n).astype(np.int64)
    nsec = stamp[:, 4:].copy().view("<u4").reshape(n).astype(np.int64)
    values = {
        q: np.ascontiguousarray(buf[:, off : off + 8 * nj]).view("<f8").reshape(n, nj).astype(np.float64)
        for q, off in layout.offsets.items()
    }
    return JointStates(sec * 1_000_000_000 + nsec, values)
