"""MCAP writer/reader: protobuf-exact encoding, round trip, the `mcap` library's view of our files, and
clear errors for truncated, corrupt and incomplete recordings."""

from __future__ import annotations

from collections import Counter
from pathlib import Path

import numpy as np
import pytest
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.JointState_pb2 import JointState
from foxglove_schemas_protobuf.JointStates_pb2 import JointStates
from foxglove_schemas_protobuf.Log_pb2 import Log
from google.protobuf.timestamp_pb2 import Timestamp
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory
from mcap_protobuf.writer import Writer as ProtobufWriter

import bihil.record.writer as writer_mod
from bihil.record.reader import RecordingError, read_episode_mcap, read_metadata
from bihil.record.schemas import JointStatesCodec
from bihil.record.synthetic import synthetic_recording
from bihil.record.writer import EpisodeRecording, write_episode_mcap

NAMES = ["base_yaw", "shoulder", "elbow", "wrist_pitch", "gripper"]


def _reference(t: int, arrays: dict[str, np.ndarray], i: int, names: list[str]) -> bytes:
    s, n = divmod(t, 1_000_000_000)
    return JointStates(
        timestamp=Timestamp(seconds=s, nanos=n),
        joints=[
            JointState(
                name=nm,
                position=arrays["position"][i, j],
                velocity=arrays["velocity"][i, j],
                effort=arrays["effort"][i, j],
            )
            for j, nm in enumerate(names)
        ],
    ).SerializeToString()


def test_joint_states_codec_is_byte_identical_to_protobuf():
    rng = np.random.default_rng(1)
    names = NAMES + ["ünïcode_" + "x" * 120]  # a long multi-byte name: two-byte length varints
    # timestamps that exercise every varint length, zero seconds/nanos (left out by proto3), big seconds
    t = np.array(
        [
            0,
            5,
            127,
            128,
            1_000_000,
            268_435_456,
            999_999_999,
            1_000_000_000,
            3_000_000_001,
            200 * 1_000_000_000 + 7,
        ],
        dtype=np.int64,
    )
    arrays = {q: rng.standard_normal((len(t), len(names))) for q in ("position", "velocity", "effort")}
    arrays["position"][0, 0] = 0.0  # explicit presence: zeros are still written
    arrays["velocity"][1, 1] = -0.0
    arrays["effort"][2, 2] = np.nan
    codec = JointStatesCodec(names)
    msgs = codec.encode(t, arrays)
    for i in range(len(t)):
        assert msgs[i] == _reference(int(t[i]), arrays, i, names), f"message {i}"
    flat = np.frombuffer(b"".join(msgs), np.uint8)
    back = codec.decode_fast(flat, np.cumsum([len(m) for m in msgs]))
    assert back is not None
    for q in arrays:
        assert np.array_equal(back[q], arrays[q], equal_nan=True)
    # a message in another layout (acceleration set) is refused by the fast path, not misread
    other = JointStates(
        joints=[JointState(name=n, position=1.0, velocity=2.0, acceleration=3.0, effort=4.0) for n in names]
    ).SerializeToString()
    assert codec.decode_fast(np.frombuffer(other, np.uint8), np.array([len(other)])) is None


def _assert_same(a: EpisodeRecording, b: EpisodeRecording) -> None:
    assert a.episode_id == b.episode_id
    assert a.metadata == b.metadata
    assert a.joint_names == b.joint_names
    assert np.array_equal(a.joint_t_ns, b.joint_t_ns) and a.joint_t_ns.dtype == np.int64
    for arm in b.joints:
        for q in ("position", "velocity", "effort"):
            assert np.array_equal(a.joints[arm][q], b.joints[arm][q]), (arm, q)
    assert a.camera_t_ns.keys() == b.camera_t_ns.keys()
    for cam in b.camera_t_ns:
        assert np.array_equal(a.camera_t_ns[cam], b.camera_t_ns[cam])
        assert a.camera_jpeg[cam] == b.camera_jpeg[cam]


@pytest.mark.parametrize(("compression", "chunk_size"), [("zstd", 4 << 20), ("lz4", 8 << 10), ("none", 1000)])
def test_round_trip(tmp_path: Path, compression: str, chunk_size: int):
    rec = synthetic_recording(duration_s=0.3)
    path = tmp_path / "balls_000.mcap"
    size = write_episode_mcap(path, rec, compression=compression, chunk_size=chunk_size)
    assert size == path.stat().st_size
    _assert_same(read_episode_mcap(path), rec)
    assert read_metadata(path) == rec.metadata
    with open(path, "rb") as f:
        stats = make_reader(f).get_summary().statistics
    assert (stats.chunk_count > 5) == (chunk_size < 10_000)  # small chunks really split the data


def test_file_opens_with_the_mcap_library(tmp_path: Path):
    rec = synthetic_recording(duration_s=0.5, joint_rate_hz=1000.0, camera_rate_hz=100.0)
    path = tmp_path / "balls_000.mcap"
    write_episode_mcap(path, rec, chunk_size=16 << 10)
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        topics = {c.topic: summary.schemas[c.schema_id].name for c in summary.channels.values()}
        assert topics == {
            "/leader/joint_states": "foxglove.JointStates",
            "/follower/joint_states": "foxglove.JointStates",
            "/camera/top/compressed": "foxglove.CompressedImage",
            "/camera/gripper/compressed": "foxglove.CompressedImage",
        }
        assert all(c.message_encoding == "protobuf" for c in summary.channels.values())
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
        assert meta["episode"]["n_joint_samples"] == "500" and meta["episode"]["cameras"] == '["top", "gripper"]'

        counts: Counter[str] = Counter()
        times: dict[str, list[int]] = {}
        first: dict[str, object] = {}
        for _, channel, message, decoded in reader.iter_decoded_messages(log_time_order=False):
            counts[channel.topic] += 1
            times.setdefault(channel.topic, []).append(message.log_time)
            first.setdefault(channel.topic, decoded)
    assert counts == {
        "/leader/joint_states": 500,
        "/follower/joint_states": 500,
        "/camera/top/compressed": 50,
        "/camera/gripper/compressed": 50,
    }
    assert dict(summary.statistics.channel_message_counts) == {c.id: counts[c.topic] for c in summary.channels.values()}
    for topic, ts in times.items():
        rate = 1e9 / np.median(np.diff(ts))
        assert rate == pytest.approx(1000.0 if "joint" in topic else 100.0, rel=1e-6), topic
    # the file itself is in log-time order (read in file order above)
    with open(path, "rb") as f:
        file_order = [m.log_time for _, _, m in make_reader(f).iter_messages(log_time_order=False)]
    assert file_order == sorted(file_order)
    with open(path, "rb") as f:  # the indexed path (summary, chunk indexes, seeking), time-windowed
        window = list(
            make_reader(f).iter_messages(
                topics=["/camera/top/compressed"], starting_at=100_000_000, ending_before=200_000_000
            )
        )
    assert [m.log_time for _, _, m in window] == [int(t) for t in rec.camera_t_ns["top"][10:20]]
    leader = first["/leader/joint_states"]
    assert [j.name for j in leader.joints] == NAMES
    assert [j.position for j in leader.joints] == rec.joints["leader"]["position"][0].tolist()
    assert [j.effort for j in leader.joints] == rec.joints["leader"]["effort"][0].tolist()
    top = first["/camera/top/compressed"]
    assert top.DESCRIPTOR.full_name == "foxglove.CompressedImage"  # a class built from the schema in the file
    assert (top.format, top.frame_id, top.data) == ("jpeg", "top", rec.camera_jpeg["top"][0])


def test_interrupted_write_leaves_no_file_under_the_final_name(tmp_path: Path, monkeypatch):
    rec = synthetic_recording(duration_s=0.3)
    path = tmp_path / "balls_000.mcap"
    calls = []

    def dying_compress(data: bytes, *args) -> bytes:
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt  # a kill mid-file (BaseException, not Exception)
        return data

    monkeypatch.setattr(writer_mod, "_compress", dying_compress)
    with pytest.raises(KeyboardInterrupt):
        write_episode_mcap(path, rec, compression="none", chunk_size=4096)
    assert len(calls) == 2
    assert list(tmp_path.iterdir()) == []  # neither the final name nor the temporary

    # over an earlier, finished file: that file stays as it was
    monkeypatch.undo()
    write_episode_mcap(path, rec)
    before = path.read_bytes()
    calls.clear()
    monkeypatch.setattr(writer_mod, "_compress", dying_compress)
    with pytest.raises(KeyboardInterrupt):
        write_episode_mcap(path, synthetic_recording(duration_s=0.3, seed=5), compression="none", chunk_size=4096)
    assert path.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == [path.name]


@pytest.fixture
def good_file(tmp_path: Path) -> tuple[Path, bytes]:
    path = tmp_path / "balls_000.mcap"
    write_episode_mcap(path, synthetic_recording(duration_s=0.3), chunk_size=16 << 10)
    return path, path.read_bytes()


def _chunk_offsets(path: Path) -> list[tuple[int, int]]:
    with open(path, "rb") as f:
        return [(c.chunk_start_offset, c.chunk_length) for c in make_reader(f).get_summary().chunk_indexes]


def test_truncated_files_are_reported_by_name(good_file):
    path, data = good_file
    (start, length), *_ = _chunk_offsets(path)
    bad = path.with_name("cut.mcap")
    for cut, what in [
        (start + length // 2, "the file ends inside a chunk record"),
        (start + 4, "ends inside the header of a chunk record"),
        (start, "no footer record"),
        (len(data) - 30, "ends inside the header of a footer record"),
        (len(data) - 3, "closing MCAP magic after the footer is missing"),
    ]:
        bad.write_bytes(data[:cut])
        with pytest.raises(RecordingError, match="truncated") as err:
            read_episode_mcap(bad)
        assert str(bad) in str(err.value) and what in str(err.value), (cut, str(err.value))
    bad.write_bytes(b"not an mcap file at all")
    with pytest.raises(RecordingError, match="not an MCAP file"):
        read_episode_mcap(bad)


def test_corrupt_chunk_is_reported(good_file):
    path, data = good_file
    start, length = _chunk_offsets(path)[1]
    for pos in (start + length // 2, start + length - 5):
        corrupt = bytearray(data)
        corrupt[pos] ^= 0xFF
        bad = path.with_name("corrupt.mcap")
        bad.write_bytes(bytes(corrupt))
        with pytest.raises(RecordingError, match=r"corrupt chunk at byte \d+") as err:
            read_episode_mcap(bad)
        assert str(bad) in str(err.value)
    # uncompressed: the CRC catches a flipped JPEG byte that no decoder would notice
    write_episode_mcap(path, synthetic_recording(duration_s=0.3), compression="none")
    raw = bytearray(path.read_bytes())
    jpeg = synthetic_recording(duration_s=0.3).camera_jpeg["top"][3]
    at = raw.find(jpeg[100:140])
    raw[at] ^= 0x01
    path.write_bytes(bytes(raw))
    with pytest.raises(RecordingError, match="CRC mismatch"):
        read_episode_mcap(path)


def test_missing_channel_is_reported(tmp_path: Path):
    rec = synthetic_recording(duration_s=0.2)
    del rec.camera_t_ns["gripper"], rec.camera_jpeg["gripper"]  # metadata still lists it
    path = tmp_path / "balls_000.mcap"
    write_episode_mcap(path, rec)
    with pytest.raises(RecordingError, match="missing channel /camera/gripper/compressed"):
        read_episode_mcap(path)
    rec = synthetic_recording(duration_s=0.2)
    rec.camera_t_ns["gripper"], rec.camera_jpeg["gripper"] = np.zeros(0, np.int64), []
    write_episode_mcap(path, rec)
    with pytest.raises(RecordingError, match="channel /camera/gripper/compressed has no messages"):
        read_episode_mcap(path)


def _library_file(path: Path, leader_message, *, metadata: bool = True) -> None:
    """A file written message by message through mcap-protobuf-support's writer."""
    rec = synthetic_recording(duration_s=0.02, cameras=("top",))
    with open(path, "wb") as f, ProtobufWriter(f) as w:
        for i, t in enumerate(rec.joint_t_ns.tolist()):
            w.write_message("/leader/joint_states", leader_message(rec, i, t), log_time=t, publish_time=t)
            w.write_message(
                "/follower/joint_states",
                JointStates(
                    joints=[
                        JointState(
                            name=n,
                            position=rec.joints["follower"]["position"][i, j],
                            velocity=0.0,
                            effort=0.0,
                        )
                        for j, n in enumerate(NAMES)
                    ]
                ),
                log_time=t,
                publish_time=t,
            )
        for t, jpeg in zip(rec.camera_t_ns["top"].tolist(), rec.camera_jpeg["top"], strict=True):
            w.write_message(
                "/camera/top/compressed",
                CompressedImage(data=jpeg, format="jpeg"),
                log_time=t,
                publish_time=t,
            )
        if metadata:
            w.add_metadata("episode", writer_mod.encode_metadata(rec.metadata))


def test_reads_files_from_the_library_writer_and_refuses_wrong_schemas(tmp_path: Path):
    rec = synthetic_recording(duration_s=0.02, cameras=("top",))
    path = tmp_path / "lib.mcap"

    def with_acceleration(rec, i, t):  # another layout than ours: decoded through protobuf
        return JointStates(
            timestamp=Timestamp(nanos=t),
            joints=[
                JointState(
                    name=n,
                    position=rec.joints["leader"]["position"][i, j],
                    acceleration=9.0,
                    velocity=rec.joints["leader"]["velocity"][i, j],
                    effort=rec.joints["leader"]["effort"][i, j],
                )
                for j, n in enumerate(NAMES)
            ],
        )

    _library_file(path, with_acceleration)
    back = read_episode_mcap(path)
    for q in ("position", "velocity", "effort"):
        assert np.array_equal(back.joints["leader"][q], rec.joints["leader"][q])
    assert np.array_equal(back.joint_t_ns, rec.joint_t_ns)
    assert back.camera_jpeg["top"] == rec.camera_jpeg["top"]

    _library_file(path, lambda rec, i, t: Log(message="not joints"))
    with pytest.raises(
        RecordingError,
        match=r"/leader/joint_states has schema 'foxglove.Log'.*expected "
        r"'foxglove.JointStates'",
    ):
        read_episode_mcap(path)

    _library_file(path, with_acceleration, metadata=False)
    with pytest.raises(RecordingError, match="no 'episode' metadata record"):
        read_episode_mcap(path)
    with pytest.raises(RecordingError, match="no 'episode' metadata record"):
        read_metadata(path)


def test_arms_must_share_timestamps(tmp_path: Path):
    path = tmp_path / "lib.mcap"
    rec = synthetic_recording(duration_s=0.02, cameras=())
    with open(path, "wb") as f, ProtobufWriter(f) as w:
        for i, t in enumerate(rec.joint_t_ns.tolist()):
            for arm, shift in (("leader", 0), ("follower", 500)):
                w.write_message(
                    f"/{arm}/joint_states",
                    JointStates(
                        joints=[JointState(name=n, position=float(i), velocity=0.0, effort=0.0) for n in NAMES]
                    ),
                    log_time=t + shift,
                    publish_time=t,
                )
        w.add_metadata("episode", writer_mod.encode_metadata(rec.metadata))
    with pytest.raises(RecordingError, match="arms must be sampled together"):
        read_episode_mcap(path)


def test_metadata_must_be_json_and_recording_shapes_are_checked(tmp_path: Path):
    rec = synthetic_recording(duration_s=0.02)
    rec.metadata["seed"] = np.int64(3)  # numpy scalars are accepted and come back as plain values
    path = tmp_path / "balls_000.mcap"
    write_episode_mcap(path, rec)
    assert read_metadata(path)["seed"] == 3

    rec.metadata["bad"] = object()
    with pytest.raises(TypeError, match="not JSON-able"):
        write_episode_mcap(path, rec)
    bad = synthetic_recording(duration_s=0.02)
    bad.joints["follower"]["effort"] = bad.joints["follower"]["effort"][:-1]
    with pytest.raises(ValueError, match=r"follower.effort has shape"):
        write_episode_mcap(tmp_path / "x.mcap", bad)
    bad = synthetic_recording(duration_s=0.02)
    bad.camera_jpeg["top"].pop()
    with pytest.raises(ValueError, match="camera 'top' has"):
        write_episode_mcap(tmp_path / "x.mcap", bad)
    assert not (tmp_path / "x.mcap").exists()


BIMANUAL_ARMS = ("left/leader", "left/follower", "right/leader", "right/follower")


def test_bimanual_arms_get_their_pairs_topics_and_the_reader_takes_the_arm_list_from_the_file(tmp_path: Path):
    """Four arms under two pairs: `/left/leader/joint_states` ..., read back by the `mcap` library and by ours
    with the arms (and their order) the file's metadata lists, and spelled `left_leader_position` ... in the
    converted tables."""
    from bihil.data.layout import joint_column

    names = [f"joint{i}" for i in range(1, 7)] + ["gripper"]
    rec = synthetic_recording(
        "cups_000", duration_s=0.2, arms=BIMANUAL_ARMS, joint_names=names, task="cups",
        cameras=("top", "side", "left_gripper", "right_gripper"),
    )  # fmt: skip
    path = tmp_path / "cups_000.mcap"
    write_episode_mcap(path, rec)
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        topics = {c.topic for c in reader.get_summary().channels.values()}
        first = {}
        for _, channel, _, decoded in reader.iter_decoded_messages():
            first.setdefault(channel.topic, decoded)
    assert {f"/{a}/joint_states" for a in BIMANUAL_ARMS} <= topics
    assert [j.name for j in first["/right/follower/joint_states"].joints] == names
    back = read_episode_mcap(path)
    assert list(back.joints) == list(BIMANUAL_ARMS)
    np.testing.assert_array_equal(back.joints["right/leader"]["effort"], rec.joints["right/leader"]["effort"])
    # The metadata's list is the file's arm list: the writer refuses one that is not the recording's.
    rec.metadata["arms"] = [*BIMANUAL_ARMS, "middle/follower"]
    with pytest.raises(ValueError, match=r"metadata lists arms .*middle/follower"):
        write_episode_mcap(tmp_path / "cups_001.mcap", rec)
    assert not (tmp_path / "cups_001.mcap").exists()
    assert joint_column("left/follower", "position") == "left_follower_position"
    assert joint_column("leader", "effort") == "leader_effort"
    with pytest.raises(ValueError, match="arm name"):
        joint_column("/leader", "effort")
