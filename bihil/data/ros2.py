"""A ROS 2 bag (MCAP, CDR) of a leader-follower rig -> the `EpisodeRecording` our own recordings read into,
so convert writes the very tables it writes for them (docs/contracts.md).

The topic map is `convert.source.ros2` (`bihil/config/source.py`, `conf/source/ros2*.yaml`): which
`sensor_msgs/msg/JointState` topic is which arm, which `sensor_msgs/msg/CompressedImage` (JPEG) topic is which
camera, the joint order, the effort unit. Records are walked and CRC-checked by `bihil.record.reader`'s walker;
messages are decoded by the `mcap` library's ROS 2 decoder (`mcap_ros2`, no ROS install), the JointStates of
a topic in one layout in bulk (`bihil/data/cdr.py`, checked against that decoder). Each topic's
stamps must increase, run at its grid's rate and have no gap past the tolerance; then joint states are
interpolated onto the joint grid and frames taken onto the camera grid (rules: `bihil/data/resample.py`).
Every problem raises a named `Ros2BagError` (a `RecordingError`: convert reports it and writes nothing).
"""

from __future__ import annotations

import json
import struct
from dataclasses import dataclass, field
from importlib.metadata import version
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from mcap.records import Channel, Schema
from mcap_ros2.decoder import DecoderFactory

from bihil.config.source import Ros2ArmConfig, Ros2Config
from bihil.data.cdr import QUANTITIES, JointStates, decode_joint_states_bulk
from bihil.data.resample import NS_PER_S, StreamStats, grid, interpolate, nearest, stream_stats
from bihil.record.reader import RecordingError, walk_file
from bihil.record.writer import METADATA_NAME, EpisodeRecording

JOINT_STATE = "sensor_msgs/msg/JointState"
COMPRESSED_IMAGE = "sensor_msgs/msg/CompressedImage"
SCHEMA_ENCODING = "ros2msg"  # what mcap_ros2 decodes (not "ros2idl")
MESSAGE_ENCODING = "cdr"
SOURCE_KIND = "ros2"
# Facts an `episode` metadata record in the bag may give (the name and JSON values our recordings use).
EPISODE_FACTS = ("configuration", "success", "seed", "subtasks_completed")
_JPEG_SOI, _JPEG_EOI = b"\xff\xd8", b"\xff\xd9"
_CDR_HEADER = struct.Struct("<xBxxiI")  # encapsulation (0x00, kind, options), header.stamp sec, nanosec
_CDR_LE = 0x01


class Ros2BagError(RecordingError):
    """A ROS 2 bag that cannot be converted; subclasses name the kind of problem."""


class MissingTopicError(Ros2BagError):
    """A mapped topic is not in the bag, or has no messages."""


class MessageTypeError(Ros2BagError):
    """A mapped topic carries another message type (or encoding) than the map needs."""


class JointNamesError(Ros2BagError):
    """A JointState's names are not the configured joints (missing, extra or repeated)."""


class RateError(Ros2BagError):
    """A topic's rate is far from its grid's."""


class GapError(Ros2BagError):
    """A topic has a gap longer than the tolerance (or does not cover the episode)."""


class StampOrderError(Ros2BagError):
    """A topic's stamps do not strictly increase."""


class ImageDecodeError(Ros2BagError):
    """A frame that is not a JPEG, does not decode, or differs in size from the others."""


def dataset_arm(arm: str) -> str:
    """The dataset's spelling of a rig's arm: `left/leader` -> `left_leader` (columns `left_leader_position`)."""
    return arm.replace("/", "_")


# --- the bag's channels ------------------------------------------------------------------------------------


@dataclass
class _Topic:
    channel: Channel
    schema: Schema | None
    messages: list[bytes]  # message data in record order (the ROS 2 decoder takes bytes)
    log_ns: np.ndarray  # int64, record order


def _topics(path: Path, data: bytes) -> tuple[dict[str, _Topic], dict[str, dict[str, str]]]:
    walk = walk_file(path, data)
    out: dict[str, _Topic] = {}
    for cid, c in walk.channels.items():
        times, bufs, starts, ends = walk.messages.get(cid, ([], [], [], []))
        msgs = [b[s:e] for b, s, e in zip(bufs, starts, ends, strict=True)]
        out[c.topic] = _Topic(c, walk.schemas.get(c.schema_id), msgs, np.asarray(times, dtype=np.int64))
    for cid in walk.messages:
        if cid not in walk.channels:
            raise Ros2BagError(path, f"messages on channel id {cid}, which has no channel record")
    return out, walk.metadata


def _type_of(t: _Topic) -> str:
    s = t.schema
    return f"{s.name} ({s.encoding or 'no'} schema, {t.channel.message_encoding!r} messages)" if s else "no schema"


def _mapped(path: Path, topics: dict[str, _Topic], topic: str, role: str, want: str) -> _Topic:
    t = topics.get(topic)
    if t is None:
        have = ", ".join(sorted(topics)) or "none"
        raise MissingTopicError(path, f"{role}: topic {topic} is not in the bag (its topics: {have})")
    s = t.schema
    if s is None or s.name != want or s.encoding != SCHEMA_ENCODING or t.channel.message_encoding != MESSAGE_ENCODING:
        raise MessageTypeError(
            path, f"{role}: topic {topic} is {_type_of(t)}, expected {want} ({SCHEMA_ENCODING}, {MESSAGE_ENCODING})"
        )
    if not t.messages:
        raise MissingTopicError(path, f"{role}: topic {topic} has no messages")
    return t


def _decoder(path: Path, t: _Topic) -> Any:
    try:
        return DecoderFactory().decoder_for(MESSAGE_ENCODING, t.schema)
    except Exception as e:  # the ROS 2 message-definition parser raises several kinds
        raise MessageTypeError(
            path, f"topic {t.channel.topic}: its {t.schema.name} definition does not parse: {e}"
        ) from e


def _decode_one(path: Path, t: _Topic, decode: Any, i: int) -> Any:
    try:
        return decode(t.messages[i])
    except Exception as e:  # a short or corrupt CDR buffer: struct.error, IndexError, UnicodeDecodeError...
        raise Ros2BagError(
            path, f"topic {t.channel.topic}: message {i} does not decode as {t.schema.name}: {e!r}"
        ) from e


def _decode_all(path: Path, t: _Topic) -> list[Any]:
    decode = _decoder(path, t)
    return [_decode_one(path, t, decode, i) for i in range(len(t.messages))]


def _stamp_ns(msg: Any) -> int:
    return int(msg.header.stamp.sec) * NS_PER_S + int(msg.header.stamp.nanosec)


# --- checks ------------------------------------------------------------------------------------------------


def check_stream(
    path: Path, what: str, t_ns: np.ndarray, rate_hz: float, max_gap_periods: float, tol: float
) -> StreamStats:
    """Stamps strictly increasing, at `rate_hz` within `tol`, no period past `max_gap_periods`."""
    period = NS_PER_S / rate_hz
    st = stream_stats(t_ns, max_gap_periods * period)
    if st.n < 2:
        raise RateError(path, f"{what}: {st.n} message(s), too few to measure a rate")
    if st.n_backwards:
        dt = np.diff(np.asarray(t_ns, dtype=np.int64))
        i = int(np.argmax(dt <= 0))
        raise StampOrderError(
            path,
            f"{what}: stamps do not increase: message {i + 1} at {t_ns[i + 1]} ns follows {t_ns[i]} ns "
            f"({st.n_backwards} such step(s))",
        )
    if abs(st.rate_hz / rate_hz - 1.0) > tol:
        raise RateError(
            path, f"{what}: rate {st.rate_hz:.6g} Hz (median period), expected {rate_hz:.6g} Hz within {tol:.0%}"
        )
    if st.n_gaps:
        raise GapError(
            path,
            f"{what}: {st.n_gaps} gap(s) longer than {max_gap_periods:g} periods "
            f"({max_gap_periods * period / 1e6:.3f} ms); the longest {st.max_gap_ns / 1e6:.3f} ms at "
            f"{(st.max_gap_at_ns - int(t_ns[0])) / 1e9:.6f} s into the topic",
        )
    return st


# --- joint states ------------------------------------------------------------------------------------------


@dataclass
class _Arm:
    t_ns: np.ndarray  # int64 stamps
    position: np.ndarray  # (T, J) float64, configured joint order
    velocity: np.ndarray
    effort: np.ndarray  # N m (N), after the unit conversion


def _perm(path: Path, arm: str, topic: str, i: int, names: tuple[str, ...], want: list[str]) -> list[int]:
    """Indices that put a message's joints into the configured order; JointNamesError if they are others."""
    if sorted(names) != sorted(want):
        missing = [j for j in want if j not in names]
        extra = [j for j in names if j not in want]
        repeated = sorted({j for j in names if names.count(j) > 1})
        raise JointNamesError(
            path,
            f"arm {arm}: topic {topic} message {i} names joints {list(names)}; configured "
            f"{want} (missing {missing}, extra {extra}, repeated {repeated})",
        )
    return [names.index(j) for j in want]


def _bulk(path: Path, t: _Topic, decode: Any) -> JointStates | None:
    """The bulk decode (`bihil/data/cdr.py`), if it applies and agrees with the ROS 2 decoder on the first,
    middle and last messages; None otherwise (the caller decodes message by message)."""
    bulk = decode_joint_states_bulk(t.messages)
    if bulk is None:
        return None
    n = len(t.messages)
    for i in sorted({0, n // 2, n - 1}):
        m = _decode_one(path, t, decode, i)
        if _stamp_ns(m) != int(bulk.stamps_ns[i]) or any(
            list(getattr(m, q)) != bulk.values[q][i].tolist() for q in QUANTITIES
        ):
            return None
    return bulk


def _arm_states(path: Path, t: _Topic, arm: str, acfg: Ros2ArmConfig, stamp: str) -> _Arm:
    topic = t.channel.topic
    want = list(acfg.joint_names)
    decode = _decoder(path, t)
    bulk = _bulk(path, t, decode)
    if bulk is not None:  # one layout: the names are the first message's in every message
        perm = _perm(path, arm, topic, 0, tuple(_decode_one(path, t, decode, 0).name), want)
        pos, vel, eff = (bulk.values[q][:, perm] for q in QUANTITIES)
        stamps = bulk.stamps_ns
    else:
        msgs = [_decode_one(path, t, decode, i) for i in range(len(t.messages))]
        n, nj = len(msgs), len(want)
        pos, vel, eff = np.empty((n, nj)), np.empty((n, nj)), np.empty((n, nj))
        stamps = np.empty(n, dtype=np.int64)
        last_names: tuple[str, ...] | None = None
        perm: list[int] = []
        for i, m in enumerate(msgs):
            names = tuple(m.name)
            if names != last_names:
                perm, last_names = _perm(path, arm, topic, i, names, want), names
            for q in QUANTITIES:
                if len(getattr(m, q)) != len(names):
                    raise Ros2BagError(
                        path,
                        f"arm {arm}: topic {topic} message {i} has {len(getattr(m, q))} {q} values for "
                        f"{len(names)} joints",
                    )
            pos[i] = [m.position[k] for k in perm]
            vel[i] = [m.velocity[k] for k in perm]
            eff[i] = [m.effort[k] for k in perm]
            stamps[i] = _stamp_ns(m)
    if stamp == "log":
        stamps = t.log_ns.copy()
    if acfg.effort_unit == "current":
        eff = eff * np.asarray(acfg.torque_constant, dtype=np.float64)[None, :]
    return _Arm(stamps, pos, vel, eff)


# --- images ------------------------------------------------------------------------------------------------


def _camera_frames(path: Path, t: _Topic, cam: str, stamp: str) -> tuple[np.ndarray, list[bytes]]:
    msgs = _decode_all(path, t)
    topic = t.channel.topic
    jpegs = []
    for i, m in enumerate(msgs):
        fmt = str(m.format).lower()
        if "jpeg" not in fmt and "jpg" not in fmt:
            raise ImageDecodeError(path, f"camera {cam}: topic {topic} message {i} has format {m.format!r}, not JPEG")
        jpegs.append(bytes(m.data))
    stamps = np.asarray([_stamp_ns(m) for m in msgs], dtype=np.int64) if stamp == "header" else t.log_ns.copy()
    return stamps, jpegs


def _check_images(path: Path, cam: str, jpegs: list[bytes], picked: np.ndarray, every: int) -> tuple[int, int]:
    """JPEG markers on every picked frame, a full decode of every `every`-th; returns (width, height)."""
    size: tuple[int, int] | None = None
    unique = np.unique(picked)
    for k, i in enumerate(unique.tolist()):
        jpeg = jpegs[i]
        if not (jpeg.startswith(_JPEG_SOI) and jpeg.endswith(_JPEG_EOI)):
            raise ImageDecodeError(path, f"camera {cam}: message {i} is not a complete JPEG ({len(jpeg)} bytes)")
        if k % every and k != len(unique) - 1:
            continue
        img = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)
        if img is None:
            raise ImageDecodeError(path, f"camera {cam}: message {i} does not decode as an image")
        hw = (int(img.shape[1]), int(img.shape[0]))
        if size is None:
            size = hw
        elif hw != size:
            raise ImageDecodeError(
                path, f"camera {cam}: message {i} is {hw[0]}x{hw[1]}, earlier ones {size[0]}x{size[1]}"
            )
    assert size is not None
    return size


# --- the episode -------------------------------------------------------------------------------------------


def _episode_facts(path: Path, records: dict[str, dict[str, str]], cfg: Ros2Config) -> dict[str, Any]:
    facts: dict[str, Any] = {"configuration": cfg.configuration, "success": cfg.success}
    raw = records.get(METADATA_NAME)
    if raw is not None:
        unknown = sorted(set(raw) - set(EPISODE_FACTS))
        if unknown:
            raise Ros2BagError(
                path, f"metadata {METADATA_NAME!r} has key(s) {unknown}; a bag may give {list(EPISODE_FACTS)}"
            )
        for k, v in raw.items():
            try:
                facts[k] = json.loads(v)
            except json.JSONDecodeError as e:
                raise Ros2BagError(
                    path, f"metadata {METADATA_NAME!r} key {k!r} is not JSON ({e.msg}): {v[:60]!r}"
                ) from e
    if not facts["configuration"]:
        raise Ros2BagError(
            path,
            f"no configuration: give the bag an {METADATA_NAME!r} metadata record with one, or set "
            "convert.source.ros2.configuration",
        )
    return facts


def read_ros2_episode(path: str | Path, data: bytes, cfg: Ros2Config, task: str) -> EpisodeRecording:
    """Read, check and resample one bag; `Ros2BagError` (nothing returned) on any problem."""
    path = Path(path)
    topics, records = _topics(path, data)
    jr, cr = cfg.joint_rate_hz, cfg.camera_rate_hz

    arms: dict[str, _Arm] = {}
    for arm, acfg in cfg.arms.items():
        t = _mapped(path, topics, acfg.topic, f"arm {arm}", JOINT_STATE)
        a = _arm_states(path, t, arm, acfg, cfg.stamp)
        check_stream(path, f"arm {arm} ({acfg.topic})", a.t_ns, jr, cfg.joint_max_gap_periods, cfg.rate_tolerance)
        arms[arm] = a
    cams: dict[str, tuple[np.ndarray, list[bytes]]] = {}
    for cam, topic in cfg.cameras.items():
        t = _mapped(path, topics, topic, f"camera {cam}", COMPRESSED_IMAGE)
        stamps, jpegs = _camera_frames(path, t, cam, cfg.stamp)
        check_stream(path, f"camera {cam} ({topic})", stamps, cr, cfg.camera_max_gap_periods, cfg.rate_tolerance)
        cams[cam] = (stamps, jpegs)

    start = max(int(a.t_ns[0]) for a in arms.values())
    end = min(int(a.t_ns[-1]) for a in arms.values())
    if end <= start:
        raise GapError(
            path, f"the arms' joint states do not overlap in time (latest start {start}, earliest end {end} ns)"
        )
    jgrid = grid(start, end, jr)
    joints = {
        dataset_arm(arm): {
            "position": interpolate(a.t_ns, a.position, start + jgrid),
            "velocity": interpolate(a.t_ns, a.velocity, start + jgrid),
            "effort": interpolate(a.t_ns, a.effort, start + jgrid),
        }
        for arm, a in arms.items()
    }
    cgrid = grid(start, end, cr)
    half_gap = cfg.camera_max_gap_periods * NS_PER_S / cr / 2
    camera_t, camera_jpeg, size = {}, {}, None
    for cam, (stamps, jpegs) in cams.items():
        picked = nearest(stamps, start + cgrid)
        off = np.abs(stamps[picked] - (start + cgrid))
        if off.max() > half_gap:
            k = int(np.argmax(off))
            raise GapError(
                path,
                f"camera {cam}: no frame within {half_gap / 1e6:.3f} ms of t = {cgrid[k] / 1e9:.6f} s "
                f"(its frames span {(stamps[0] - start) / 1e9:.6f} .. {(stamps[-1] - start) / 1e9:.6f} s)",
            )
        wh = _check_images(path, cam, jpegs, picked, cfg.decode_every)
        if size is not None and wh != size:
            raise ImageDecodeError(
                path, f"camera {cam}: frames are {wh[0]}x{wh[1]}, another camera's {size[0]}x{size[1]}"
            )
        size = wh
        camera_t[cam], camera_jpeg[cam] = cgrid.copy(), [jpegs[i] for i in picked.tolist()]

    facts = _episode_facts(path, records, cfg)
    episode_id = path.name.removesuffix(".mcap")
    arm_names = [dataset_arm(a) for a in cfg.arms]
    assert size is not None
    metadata: dict[str, Any] = {
        "episode_id": episode_id,
        "task": task,
        **facts,
        "joint_rate_hz": float(jr),
        "camera_rate_hz": float(cr),
        "cameras": list(cfg.cameras),
        "arms": arm_names,
        "joint_names": {dataset_arm(a): list(c.joint_names) for a, c in cfg.arms.items()},
        "duration_s": float(jgrid[-1]) / NS_PER_S,
        "n_joint_samples": int(jgrid.shape[0]),
        "n_frames": int(cgrid.shape[0]),
        "software_version": version("bihil"),
        "image_width": size[0],
        "image_height": size[1],
        "source_kind": SOURCE_KIND,
        "source_start_ns": start,  # the bag's stamp of t = 0
    }
    return EpisodeRecording(
        episode_id=episode_id,
        metadata=metadata,
        joint_names=metadata["joint_names"],
        joint_t_ns=jgrid,
        joints=joints,
        camera_t_ns=camera_t,
        camera_jpeg=camera_jpeg,
    )


# --- the report --------------------------------------------------------------------------------------------


@dataclass
class TopicReport:
    topic: str
    type: str
    role: str  # "arm <name>", "camera <name>" or "" (not mapped)
    messages: int
    stamp: str  # which stamps the figures are of: header | log
    rate_hz: float
    max_gap_ms: float
    gaps: int  # periods past the mapped role's gap limit (0 for unmapped topics)
    first_s: float  # from the earliest stamp of any topic in the bag
    last_s: float


@dataclass
class BagReport:
    file: str
    topics: list[TopicReport] = field(default_factory=list)
    error: str | None = None  # what conversion would refuse the bag for (None: it converts)
    checked: bool = True  # false: only listed (a source other than ros2 is checked by the conversion)


def _header_stamps(t: _Topic) -> np.ndarray | None:
    """header.stamp of every message, read straight from the CDR bytes (both types start with a Header);
    None where that cannot be done (no messages, big-endian CDR, a short buffer)."""
    out = np.empty(len(t.messages), dtype=np.int64)
    try:
        for i, m in enumerate(t.messages):
            kind, sec, nsec = _CDR_HEADER.unpack_from(m, 0)
            if kind != _CDR_LE:
                return None
            out[i] = sec * NS_PER_S + nsec
    except struct.error:
        return None
    return out if len(out) else None


def report_bag(path: str | Path, cfg: Ros2Config, task: str, check: bool = True) -> BagReport:
    """Each topic's type, rate, gaps and time span; with `check`, whether (and why not) it converts."""
    path = Path(path)
    try:
        data = path.read_bytes()
        topics, _ = _topics(path, data)
    except (OSError, RecordingError) as e:
        return BagReport(path.name, error=str(e))
    roles = {a.topic: (f"arm {n}", cfg.joint_rate_hz, cfg.joint_max_gap_periods) for n, a in cfg.arms.items()}
    roles.update({tp: (f"camera {c}", cfg.camera_rate_hz, cfg.camera_max_gap_periods) for c, tp in cfg.cameras.items()})
    rows = []
    for name, t in sorted(topics.items()):
        role, rate, gap = roles.get(name, ("", 0.0, 0.0))
        header = (
            _header_stamps(t) if cfg.stamp == "header" and t.schema and t.schema.encoding == SCHEMA_ENCODING else None
        )
        stamps, which = (header, "header") if header is not None else (t.log_ns, "log")
        st = stream_stats(stamps, gap * NS_PER_S / rate if rate else np.inf)
        rows.append((name, t, role, st, which))
    t0 = min((st.first_ns for *_, st, _ in rows if st.n), default=0)
    report = BagReport(path.name, checked=check)
    for name, t, role, st, which in rows:
        report.topics.append(
            TopicReport(
                name, _type_of(t), role, st.n, which, st.rate_hz, st.max_gap_ns / 1e6, st.n_gaps,
                (st.first_ns - t0) / NS_PER_S, (st.last_ns - t0) / NS_PER_S,
            )
        )  # fmt: skip
    if check:
        try:
            read_ros2_episode(path, data, cfg, task)
        except RecordingError as e:
            report.error = e.problem
    return report


def format_report(reports: list[BagReport]) -> str:
    lines = []
    for r in reports:
        verdict = "REFUSED: " + r.error if r.error else "converts" if r.checked else "listed only"
        lines.append(f"{r.file}: {verdict}")
        if r.topics:
            lines.append(
                f"  {'topic':<40} {'type':<32} {'role':<18} {'msgs':>7} {'stamp':>6} {'rate Hz':>9} "
                f"{'max gap ms':>10} {'gaps':>5} {'first s':>9} {'last s':>9}"
            )
        for t in r.topics:
            typ = t.type.split(" (")[0]
            lines.append(
                f"  {t.topic:<40} {typ:<32} {t.role or '-':<18} {t.messages:>7} {t.stamp:>6} {t.rate_hz:>9.2f} "
                f"{t.max_gap_ms:>10.3f} {t.gaps:>5} {t.first_s:>9.3f} {t.last_s:>9.3f}"
            )
    return "\n".join(lines)
