"""ROS 2 bags (MCAP, CDR) into the dataset: bags written by the mcap ROS 2 writer with jittered stamps and
dropped messages convert into the tables our own recordings give (unimanual and bimanual), match the
Foxglove-schema recording of the same motion within the interpolation bound, and every bad input is refused
by name with nothing written."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from bihil.config.source import source_config
from bihil.data.convert import FAILURES_NAME, convert_dataset, read_failures
from bihil.data.episodes import read_episodes
from bihil.data.layout import DatasetLayout, joint_column
from bihil.data.resample import NS_PER_S, grid, nearest
from bihil.data.ros2 import (
    GapError,
    ImageDecodeError,
    JointNamesError,
    MessageTypeError,
    MissingTopicError,
    RateError,
    Ros2BagError,
    StampOrderError,
    dataset_arm,
    format_report,
)
from bihil.data.ros2_synthetic import (
    DEFAULT_T0_NS,
    BagPlan,
    bag_plan,
    distinct_jpegs,
    foxglove_twin,
    smooth_motion,
    write_bag,
)
from bihil.data.sources import read_source_episode, report_sources
from bihil.record.synthetic import synthetic_recording
from bihil.record.writer import write_episode_mcap

QUANTITIES = ("position", "velocity", "effort")
N_JOINTS = 5


def _make(make_cfg, source: str, *extra: str) -> dict:
    return make_cfg("task=balls", f"source={source}", "convert.frame_row_group_size=8", *extra)


@pytest.fixture
def uni(make_cfg) -> dict:
    return _make(make_cfg, "ros2")


@pytest.fixture
def bi(make_cfg) -> dict:
    return _make(make_cfg, "ros2_bimanual")


def _src(cfg: dict):
    return source_config(cfg["convert"]["source"]).ros2


def _motion(cfg: dict, seed: int = 0):
    return smooth_motion([dataset_arm(a) for a in _src(cfg).arms], N_JOINTS, seed=seed)


def _jpegs(cfg: dict, duration_s: float) -> dict[str, list[bytes]]:
    n = round(duration_s * _src(cfg).camera_rate_hz)
    return {cam: distinct_jpegs(n, seed=i + 1) for i, cam in enumerate(_src(cfg).cameras)}


def _bag(
    cfg: dict,
    index: int = 0,
    duration_s: float = 0.5,
    mutate: Callable[[BagPlan], None] | None = None,
    **kw,
) -> tuple[Path, BagPlan]:
    layout = DatasetLayout.from_config(cfg)
    plan = bag_plan(_motion(cfg), _src(cfg), duration_s=duration_s, jpegs=_jpegs(cfg, duration_s), seed=index, **kw)
    if mutate is not None:
        mutate(plan)
    path = layout.mcap_path(f"balls_{index:03d}")
    write_bag(path, plan, chunk_size=64 << 10)
    return path, plan


def _stamps(plan: BagPlan, topic: str) -> np.ndarray:
    return np.asarray(
        [
            m["header"]["stamp"]["sec"] * NS_PER_S + m["header"]["stamp"]["nanosec"]
            for _, m in plan.topics[topic].messages
        ]
    )


def _interp_bound(cfg: dict, plan: BagPlan, arm: str, q: str, motion) -> np.ndarray:
    """|x''| h^2 / 8 with h the arm's longest period, plus float32 rounding of the stored values."""
    topic = _src(cfg).arms[arm].topic
    h = np.diff(_stamps(plan, topic)).max() / NS_PER_S
    return motion.curvature_bound(dataset_arm(arm), q) * h**2 / 8 + 1e-6


def test_unimanual_bag_converts_onto_the_grids(uni):
    path, plan = _bag(uni, duration_s=1.0)
    src, layout, motion = _src(uni), DatasetLayout.from_config(uni), _motion(uni)
    # the bag is what a rig gives: jittered stamps, dropped messages (a run of 3), names in another order
    st = _stamps(plan, src.arms["leader"].topic)
    assert len(st) < 1000 and np.diff(st).max() >= 4_000_000 and np.std(np.diff(st)) > 10_000
    assert plan.topics[src.arms["leader"].topic].messages[0][1]["name"] != list(src.arms["leader"].joint_names)

    report = convert_dataset(uni)
    assert report.converted == ["balls_000"] and not report.failed, report
    joints = pq.read_table(layout.joints_path("balls_000"))
    t_ns = joints["t_ns"].to_numpy()
    assert np.array_equal(t_ns, np.arange(1000) * 1_000_000)
    truth = motion.at(t_ns / NS_PER_S)
    for arm in ("leader", "follower"):
        for q in QUANTITIES:
            got = np.asarray(joints[joint_column(arm, q)].to_pylist())
            err = np.abs(got - truth[arm][q]).max(axis=0)
            assert np.all(err <= _interp_bound(uni, plan, arm, q, motion)), (arm, q, err)
    frames = pq.read_table(layout.frames_path("balls_000"))
    assert frames.num_rows == 2 * 100
    top = frames.filter(frames["camera"].to_numpy(zero_copy_only=False) == "top")
    assert top["frame_index"].to_pylist() == list(range(100))
    assert np.array_equal(top["t_ns"].to_numpy(), np.arange(100) * 10_000_000)
    # camera jitter (0.5 ms) is far below half a period: grid k takes frame k
    assert top["jpeg"].to_pylist() == _jpegs(uni, 1.0)["top"]

    row = read_episodes(layout.episodes_path)["balls_000"]
    assert row["configuration"] == "left" and row["source_kind"] == "ros2"
    assert row["arms"] == ["leader", "follower"] and row["cameras"] == ["top", "gripper"]
    assert row["n_joint_samples"] == 1000 and row["n_frames"] == 100 and row["duration_s"] == pytest.approx(0.999)
    assert row["source_start_ns"] == DEFAULT_T0_NS
    assert (row["image_width"], row["image_height"]) == (32, 24)


def test_bimanual_bag_converts_with_current_times_torque_constant(bi):
    path, plan = _bag(bi, duration_s=0.5)
    src, layout, motion = _src(bi), DatasetLayout.from_config(bi), _motion(bi)
    assert list(src.arms) == ["left/leader", "left/follower", "right/leader", "right/follower"]
    # the bag holds motor current: effort / torque constant
    m0 = plan.topics["/left/leader/joint_states"].messages[0][1]
    assert all(e != 0 for e in m0["effort"])

    report = convert_dataset(bi)
    assert report.converted == ["balls_000"] and not report.failed, report
    joints = pq.read_table(layout.joints_path("balls_000"))
    want = ["t_ns", "t"] + [
        f"{a}_{q}" for a in ("left_leader", "left_follower", "right_leader", "right_follower") for q in QUANTITIES
    ]
    assert joints.column_names == want
    truth = motion.at(joints["t_ns"].to_numpy() / NS_PER_S)
    for arm in src.arms:
        got = np.asarray(joints[f"{dataset_arm(arm)}_effort"].to_pylist())
        assert np.all(
            np.abs(got - truth[dataset_arm(arm)]["effort"]).max(axis=0)
            <= _interp_bound(bi, plan, arm, "effort", motion)
        )
    row = read_episodes(layout.episodes_path)["balls_000"]
    assert row["arms"] == ["left_leader", "left_follower", "right_leader", "right_follower"]


@pytest.mark.parametrize("source", ["ros2", "ros2_bimanual"])
def test_same_parquet_as_the_foxglove_recording_of_the_same_motion(make_cfg, tmp_path, source):
    ros = _make(make_cfg, source)
    sim = _make(
        make_cfg, "sim", f"paths.raw_dir={tmp_path / 'sim_raw'}", f"paths.processed_dir={tmp_path / 'sim_proc'}"
    )
    duration = 0.5
    _, plan = _bag(ros, duration_s=duration)
    twin = foxglove_twin("balls_000", _motion(ros), _src(ros), duration_s=duration, jpegs=_jpegs(ros, duration))
    write_episode_mcap(DatasetLayout.from_config(sim).mcap_path("balls_000"), twin)
    for cfg in (ros, sim):
        report = convert_dataset(cfg)
        assert report.converted == ["balls_000"] and not report.failed, report
    a, b = DatasetLayout.from_config(ros), DatasetLayout.from_config(sim)

    ja, jb = pq.read_table(a.joints_path("balls_000")), pq.read_table(b.joints_path("balls_000"))
    # The schema and its metadata match, except the footer's copy of the episode row: its source file, hash
    # and recording metadata are the provenance of each file (bihil.data.convert._ROW_KEY).
    meta_a, meta_b = ({k: v for k, v in t.schema.metadata.items() if k != b"bihil.episode_row"} for t in (ja, jb))
    assert ja.schema.equals(jb.schema) and meta_a == meta_b
    assert ja["t_ns"].equals(jb["t_ns"]) and ja["t"].equals(jb["t"])
    motion = _motion(ros)
    for arm in _src(ros).arms:
        for q in QUANTITIES:
            col = joint_column(dataset_arm(arm), q)
            diff = np.abs(np.asarray(ja[col].to_pylist()) - np.asarray(jb[col].to_pylist())).max(axis=0)
            assert np.all(diff <= _interp_bound(ros, plan, arm, q, motion)), (col, diff)
    fa, fb = pq.read_table(a.frames_path("balls_000")), pq.read_table(b.frames_path("balls_000"))
    assert fa.equals(fb, check_metadata=True)

    ea, eb = read_episodes(a.episodes_path)["balls_000"], read_episodes(b.episodes_path)["balls_000"]
    for key in (
        "task", "configuration", "duration_s", "joint_rate_hz", "camera_rate_hz", "cameras", "arms",
        "joint_names", "n_joint_samples", "n_frames", "success", "image_width", "image_height",
    ):  # fmt: skip
        assert ea[key] == eb[key], key


def test_a_dropped_frame_is_stood_in_for_by_its_neighbour(uni):
    _bag(uni, duration_s=0.5, camera_drops={"top": [20]})
    report = convert_dataset(uni)
    assert report.converted == ["balls_000"], report
    frames = pq.read_table(DatasetLayout.from_config(uni).frames_path("balls_000"))
    top = [r["jpeg"] for r in frames.to_pylist() if r["camera"] == "top"]
    sent = _jpegs(uni, 0.5)["top"]
    assert len(top) == 50 and top[20] in (sent[19], sent[21]) and top[:20] == sent[:20] and top[21:] == sent[21:]


def test_nearest_rule_prefers_the_earlier_frame_on_a_tie():
    src = np.array([0, 10, 20, 40])
    assert nearest(src, np.array([0, 5, 14, 30, 31, 50])).tolist() == [0, 0, 1, 2, 3, 3]
    assert grid(100, 100 + 2_000_000, 1000.0).tolist() == [0, 1_000_000, 2_000_000]


def test_log_stamps_convert_too(make_cfg):
    cfg = _make(make_cfg, "ros2", "convert.source.ros2.stamp=log")
    _bag(cfg, duration_s=0.5)
    report = convert_dataset(cfg)
    assert report.converted == ["balls_000"] and not report.failed, report


# --- bad input: a named error, nothing written --------------------------------------------------------------


def _drop_topic(topic: str) -> Callable[[BagPlan], None]:
    return lambda plan: plan.topics.pop(topic)


def _as_images(topic: str, camera_topic: str) -> Callable[[BagPlan], None]:
    def f(plan: BagPlan) -> None:
        plan.topics[topic] = plan.topics[camera_topic].__class__(
            plan.topics[camera_topic].datatype,
            plan.topics[camera_topic].msgdef,
            list(plan.topics[camera_topic].messages),
        )

    return f


def _rename_joint(topic: str, old: str, new: str) -> Callable[[BagPlan], None]:
    def f(plan: BagPlan) -> None:
        for _, m in plan.topics[topic].messages[10:]:
            m["name"] = [new if n == old else n for n in m["name"]]

    return f


def _restamp(topic: str, fn: Callable[[np.ndarray], np.ndarray]) -> Callable[[BagPlan], None]:
    def f(plan: BagPlan) -> None:
        st = fn(_stamps(plan, topic))
        for (_, m), s in zip(plan.topics[topic].messages, st.tolist(), strict=True):
            m["header"]["stamp"] = {"sec": s // NS_PER_S, "nanosec": s % NS_PER_S}

    return f


def _swap(i: int) -> Callable[[np.ndarray], np.ndarray]:
    def f(st: np.ndarray) -> np.ndarray:
        st = st.copy()
        st[i], st[i + 1] = st[i + 1], st[i]
        return st

    return f


def _cut(topic: str, start: int, n: int) -> Callable[[BagPlan], None]:
    def f(plan: BagPlan) -> None:
        del plan.topics[topic].messages[start : start + n]

    return f


def _image(topic: str, i: int, data: bytes) -> Callable[[BagPlan], None]:
    def f(plan: BagPlan) -> None:
        plan.topics[topic].messages[i][1]["data"] = data

    return f


def _format(topic: str, fmt: str) -> Callable[[BagPlan], None]:
    def f(plan: BagPlan) -> None:
        for _, m in plan.topics[topic].messages:
            m["format"] = fmt

    return f


LEADER, FOLLOWER, TOP = "/leader/joint_states", "/follower/joint_states", "/camera/top/image_raw/compressed"
GARBAGE = b"\xff\xd8" + bytes(range(256)) * 4 + b"\xff\xd9"  # JPEG markers around what is no image
BAD = {
    "missing_topic": (_drop_topic(FOLLOWER), MissingTopicError, "arm follower: topic /follower/joint_states is not in"),
    "missing_camera": (_drop_topic(TOP), MissingTopicError, "camera top: topic /camera/top/image_raw/compressed is"),
    "wrong_type": (_as_images(LEADER, TOP), MessageTypeError, "is sensor_msgs/msg/CompressedImage"),
    "joint_names": (_rename_joint(LEADER, "joint3", "elbow"), JointNamesError, "missing ['joint3'], extra ['elbow']"),
    "rate": (_restamp(LEADER, lambda st: st[0] + (st - st[0]) * 2), RateError, "rate 500"),
    "gap": (_cut(FOLLOWER, 200, 8), GapError, "gap(s) longer than 5 periods"),
    "non_monotonic": (_restamp(LEADER, _swap(100)), StampOrderError, "stamps do not increase"),
    "camera_gap": (_cut(TOP, 20, 3), GapError, "camera top"),
    "camera_late": (_cut(TOP, 0, 5), GapError, "camera top: no frame within 12.500 ms of t = 0.000000 s"),
    "image_garbage": (_image(TOP, 7, GARBAGE), ImageDecodeError, "message 7 does not decode"),
    "image_truncated": (_image(TOP, 7, distinct_jpegs(1)[0][:100]), ImageDecodeError, "message 7 is not a complete"),
    "image_format": (_format(TOP, "png"), ImageDecodeError, "format 'png', not JPEG"),
}  # fmt: skip


@pytest.mark.parametrize("case", list(BAD))
def test_bad_bag_is_refused_by_name_and_nothing_is_written(uni, case):
    mutate, error, words = BAD[case]
    path, _ = _bag(uni, mutate=mutate)
    layout = DatasetLayout.from_config(uni)
    with pytest.raises(error) as exc:
        read_source_episode(path, path.read_bytes(), uni["convert"]["source"], "balls")
    assert words in str(exc.value) and str(path) in str(exc.value)
    report = convert_dataset(uni)
    assert report.converted == [] and words in report.failed["balls_000.mcap"]
    assert not layout.joints_path("balls_000").exists() and not layout.frames_path("balls_000").exists()
    assert pq.read_table(layout.episodes_path).num_rows == 0
    # Nothing but the (empty) table and the record of why the episode is missing, for the later stages.
    written = {p.name for p in layout.processed_dir.rglob("*") if p.is_file()}
    assert written == {"episodes.parquet", FAILURES_NAME}
    assert words in read_failures(layout)["balls_000.mcap"]


def test_our_own_recording_read_as_a_ros2_bag_is_the_wrong_type(uni):
    layout = DatasetLayout.from_config(uni)
    write_episode_mcap(layout.mcap_path("balls_000"), synthetic_recording("balls_000", duration_s=0.2))
    with pytest.raises(MessageTypeError, match=r"arm leader: topic /leader/joint_states is foxglove.JointStates"):
        read_source_episode(
            layout.mcap_path("balls_000"), layout.mcap_path("balls_000").read_bytes(), uni["convert"]["source"], "balls"
        )


def test_a_bag_without_a_configuration_is_refused_unless_the_config_gives_one(make_cfg):
    cfg = _make(make_cfg, "ros2")
    path, _ = _bag(cfg, configuration=None)
    with pytest.raises(Ros2BagError, match="no configuration"):
        read_source_episode(path, path.read_bytes(), cfg["convert"]["source"], "balls")
    cfg = _make(make_cfg, "ros2", "convert.source.ros2.configuration=right")
    rec = read_source_episode(path, path.read_bytes(), cfg["convert"]["source"], "balls")
    assert rec.metadata["configuration"] == "right"


def test_source_config_refuses_unknown_keys_and_bad_values(uni):
    src = uni["convert"]["source"]
    with pytest.raises(ValueError, match=r"convert.source.ros2: unknown key\(s\) \['topics'\]"):
        source_config({**src, "ros2": {**src["ros2"], "topics": {}}})
    arms = {**src["ros2"]["arms"], "leader": {**src["ros2"]["arms"]["leader"], "unit": "A"}}
    with pytest.raises(ValueError, match=r"arms.leader: unknown key\(s\) \['unit'\]"):
        source_config({**src, "ros2": {**src["ros2"], "arms": arms}})
    arms = {**src["ros2"]["arms"], "leader": {**src["ros2"]["arms"]["leader"], "effort_unit": "current"}}
    with pytest.raises(ValueError, match="torque_constant has 0 values for 5 joints"):
        source_config({**src, "ros2": {**src["ros2"], "arms": arms}})
    arms = {"middle": src["ros2"]["arms"]["leader"]}
    with pytest.raises(ValueError, match="arm 'middle'"):
        source_config({**src, "ros2": {**src["ros2"], "arms": arms}})
    with pytest.raises(ValueError, match="kind = 'rosbag'"):
        source_config({**src, "kind": "rosbag"})


def test_report_lists_each_topic_and_what_would_refuse_a_bag(uni):
    _bag(uni, 0)
    _bag(uni, 1, mutate=_cut(FOLLOWER, 200, 8))
    reports = report_sources(uni)
    assert [r.file for r in reports] == ["balls_000.mcap", "balls_001.mcap"]
    good, bad = reports
    assert good.error is None and "gap(s) longer than 5 periods" in bad.error
    rows = {t.topic: t for t in good.topics}
    assert set(rows) == {LEADER, FOLLOWER, TOP, "/camera/gripper/image_raw/compressed"}
    assert rows[LEADER].type.startswith("sensor_msgs/msg/JointState") and rows[LEADER].role == "arm leader"
    assert rows[LEADER].rate_hz == pytest.approx(1000, rel=0.01) and rows[TOP].rate_hz == pytest.approx(100, rel=0.05)
    assert rows[LEADER].stamp == "header" and rows[LEADER].first_s == 0 and rows[LEADER].last_s == pytest.approx(0.499)
    assert 4.0 <= rows[LEADER].max_gap_ms < 5.0  # the run of 3 dropped messages
    assert {t.topic: t.gaps for t in bad.topics}[FOLLOWER] == 1
    text = format_report(reports)
    assert "balls_000.mcap: converts" in text and "balls_001.mcap: REFUSED" in text and LEADER in text
    assert not DatasetLayout.from_config(uni).processed_dir.exists()  # a report writes nothing


# --- the bulk JointState decode ------------------------------------------------------------------------------


def test_bulk_joint_state_decode_matches_the_ros2_decoder(uni):
    from mcap_ros2.decoder import DecoderFactory

    from bihil.data.cdr import decode_joint_states_bulk
    from bihil.data.ros2 import _topics

    path, plan = _bag(uni, duration_s=0.3)
    topics, _ = _topics(path, path.read_bytes())
    t = topics[LEADER]
    bulk = decode_joint_states_bulk(t.messages)
    assert bulk is not None and bulk.values["position"].shape == (len(t.messages), N_JOINTS)
    decode = DecoderFactory().decoder_for("cdr", t.schema)
    for i, m in enumerate(t.messages):
        msg = decode(m)
        assert bulk.stamps_ns[i] == msg.header.stamp.sec * NS_PER_S + msg.header.stamp.nanosec
        for q in QUANTITIES:
            assert bulk.values[q][i].tolist() == list(getattr(msg, q))
    # one message of another size (not the common layout): no bulk decode, the caller decodes one by one
    assert decode_joint_states_bulk(t.messages[:5] + [t.messages[5][:-8]]) is None


def test_bulk_and_message_by_message_decodes_give_the_same_episode(uni, monkeypatch):
    import bihil.data.ros2 as ros2_mod

    def frame_id_in_one(plan: BagPlan) -> None:  # breaks the common layout of the follower's topic only
        plan.topics[FOLLOWER].messages[50][1]["header"]["frame_id"] = "base_link"

    path, _ = _bag(uni, duration_s=0.3, mutate=frame_id_in_one)
    data, src = path.read_bytes(), uni["convert"]["source"]
    calls = []
    real = ros2_mod.decode_joint_states_bulk
    monkeypatch.setattr(ros2_mod, "decode_joint_states_bulk", lambda m: calls.append(r := real(m)) or r)
    fast = read_source_episode(path, data, src, "balls")
    assert [c is not None for c in calls] == [True, False]  # leader in bulk, follower message by message
    monkeypatch.setattr(ros2_mod, "decode_joint_states_bulk", lambda m: None)
    slow = read_source_episode(path, data, src, "balls")
    assert np.array_equal(fast.joint_t_ns, slow.joint_t_ns)
    for arm in fast.joints:
        for q in QUANTITIES:
            assert np.array_equal(fast.joints[arm][q], slow.joints[arm][q]), (arm, q)


def test_the_source_group_composes(make_cfg):
    sim = make_cfg("task=balls")
    assert sim["convert"]["source"]["kind"] == "sim" and sim["pipeline"]["stages"]["record"]
    ros = _make(make_cfg, "ros2", "sim.camera.rate_hz=50")
    src = _src(ros)
    assert src.camera_rate_hz == 50.0 and list(src.arms) == ["leader", "follower"]  # the task's camera grid
    stages = ros["pipeline"]["stages"]
    assert not stages["record"] and not stages["aggregate"] and not stages["evaluate"] and stages["convert"]
    assert "annotations/*.json" in ros["data"]["annotate"]["sources"]
    with pytest.raises(Exception, match="topics"):
        make_cfg("source=ros2", "convert.source.ros2.topics=x")
