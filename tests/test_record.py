"""The record stage: MCAP files that a reader which is not ours opens, annotation files beside them,
re-runs that record nothing, and the flow through Prefect's test harness."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

from bihil.record.recorder import ANNOTATION_SUFFIX, episode_plan, record_episode


def _short(make_cfg, *extra: str) -> dict:
    """A recording cut off after 2 s: enough for every channel and rate, cheap to simulate."""
    return make_cfg("task.time_limit_s=2.0", "runner.kind=thread", *extra)


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    from bihil.config import compose_config, to_dict

    root = tmp_path_factory.mktemp("rec")
    cfg = to_dict(compose_config(["profile=test", f"paths.raw_dir={root}", "task.time_limit_s=2.0"]))
    summary = record_episode(cfg, 0)
    return cfg, summary


def test_recording_opens_with_the_mcap_library_and_foxglove_schemas(recorded):
    cfg, summary = recorded
    path = Path(summary.path)
    counts: dict[str, int] = {}
    times: dict[str, list[int]] = {}
    schemas: dict[str, str] = {}
    first: dict[str, object] = {}
    with path.open("rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
        for schema, channel, message, decoded in reader.iter_decoded_messages():
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
            times.setdefault(channel.topic, []).append(message.log_time)
            schemas[channel.topic] = schema.name
            first.setdefault(channel.topic, decoded)
    assert schemas == {
        "/leader/joint_states": "foxglove.JointStates",
        "/follower/joint_states": "foxglove.JointStates",
        "/camera/top/compressed": "foxglove.CompressedImage",
        "/camera/gripper/compressed": "foxglove.CompressedImage",
    }
    facts = {k: json.loads(v) for k, v in meta["episode"].items()}
    n_joint = facts["n_joint_samples"]
    assert counts["/leader/joint_states"] == counts["/follower/joint_states"] == n_joint
    assert n_joint == pytest.approx(2.0 * facts["joint_rate_hz"], abs=2)
    for cam in ("top", "gripper"):
        assert counts[f"/camera/{cam}/compressed"] == facts["n_frames"][cam]
    # Rates from the log times: 1 kHz joints, 100 Hz cameras.
    assert np.median(np.diff(times["/follower/joint_states"])) == pytest.approx(1e6)
    assert np.median(np.diff(times["/camera/top/compressed"])) == pytest.approx(1e7)
    js = first["/follower/joint_states"]
    assert [j.name for j in js.joints] == [f"follower/{j}" for j in ("joint1", "joint2", "joint3", "joint4", "gripper")]
    img = first["/camera/gripper/compressed"]
    assert img.format == "jpeg" and img.data[:2] == b"\xff\xd8"
    assert facts["task"] == "balls" and facts["configuration"] in ("left", "right")
    assert facts["image_width"] == cfg["sim"]["camera"]["width"]


def test_annotation_file_beside_the_recording(recorded):
    _, summary = recorded
    path = Path(summary.path)
    ann = path.with_name(path.stem + ANNOTATION_SUFFIX)
    rows = list(csv.DictReader(ann.open()))
    assert rows and set(rows[0]) == {"episode", "start_s", "end_s", "instruction"}
    assert rows[0]["episode"] == summary.episode_id and float(rows[0]["start_s"]) == 0.0
    assert float(rows[-1]["end_s"]) == pytest.approx(summary.duration_s, abs=1e-3)


def test_rerun_records_nothing_and_a_changed_config_records_again(recorded, tmp_path):
    cfg, summary = recorded
    again = record_episode(cfg, 0)
    assert again.skipped and again.path == summary.path
    changed = json.loads(json.dumps(cfg))
    changed["sim"]["controller"]["kp"] = 800.0
    assert not record_episode(changed, 0).skipped


def test_the_metadata_names_retried_subtasks_only_where_there_were_any(recorded, tmp_path):
    from bihil.record.reader import read_metadata
    from bihil.record.recorder import to_recording
    from bihil.sim.episode import run_episode

    cfg, summary = recorded
    assert "operator_retried" not in read_metadata(summary.path)
    ready = json.loads(json.dumps(cfg))
    ready["sim"]["operator"]["retries"] = 1
    ready["paths"]["raw_dir"] = str(tmp_path)
    rec = record_episode(ready, 0)  # 2 s: nothing to try again yet, so the recording is as without retries
    assert "operator_retried" not in read_metadata(rec.path) and rec.retried == 0
    result = run_episode(ready, "t", "left", 0, render=False)
    result.retried = [("open_top_drawer", 1.5)]
    assert to_recording(ready, result, "key").metadata["operator_retried"] == ["open_top_drawer"]


def test_a_killed_recording_leaves_no_file_under_its_final_name(make_cfg, monkeypatch):
    import bihil.record.writer as writer

    cfg = _short(make_cfg)
    real = writer.JointStatesCodec.encode_flat

    def boom(*a, **k):
        raise KeyboardInterrupt("killed mid-write")

    monkeypatch.setattr(writer.JointStatesCodec, "encode_flat", boom)
    with pytest.raises(KeyboardInterrupt):
        record_episode(cfg, 0)
    monkeypatch.setattr(writer.JointStatesCodec, "encode_flat", real)
    out = Path(cfg["paths"]["raw_dir"]) / "balls"
    assert not (out / "balls_000.mcap").exists()
    assert not [p for p in out.iterdir() if p.suffix == ".tmp"]


def test_demonstrations_take_their_own_jitter_and_the_closed_loop_the_tasks(make_cfg):
    """`sim.demo_position_jitter_m` spreads the recorded objects wider (the same draws, scaled); the closed loop's
    world keeps the task's `sim.position_jitter_m`; the recording key moves with the option and only with it."""
    from bihil.record.reader import read_metadata
    from bihil.record.recorder import demo_config, recording_key
    from bihil.sim.episode import SimWorld

    def balls(cfg: dict) -> np.ndarray:
        facts = SimWorld(cfg, "left", 7, render=False).scene.facts["balls_xy"]
        return np.array([facts[c] for c in sorted(facts)])

    task = _short(make_cfg)
    wide = _short(make_cfg, "sim.demo_position_jitter_m=0.03")
    assert demo_config(task) is task
    with pytest.raises(ValueError, match="sim.demo_position_jitter_m=-0.01"):
        demo_config(_short(make_cfg, "sim.demo_position_jitter_m=-0.01"))
    without_option = {**task, "sim": {k: v for k, v in task["sim"].items() if k != "demo_position_jitter_m"}}
    assert recording_key(task, "left", 7) == recording_key(without_option, "left", 7)
    assert recording_key(wide, "left", 7) != recording_key(task, "left", 7)
    assert recording_key(wide, "left", 7) == recording_key(_short(make_cfg, "sim.position_jitter_m=0.03"), "left", 7)

    nominal = balls(make_cfg("sim.position_jitter_m=0"))
    offset = balls(task) - nominal
    assert np.abs(offset).max() > 1e-3  # the task's own jitter moves the balls
    np.testing.assert_allclose(balls(demo_config(wide)) - nominal, 3 * offset, atol=2e-5)  # 0.03 / 0.01
    np.testing.assert_array_equal(balls(wide), balls(task))  # the closed loop's world: the task's jitter

    wide = {**wide, "seed": 0}
    summary = record_episode(wide, 0)
    recorded = read_metadata(Path(summary.path))["scene"]["balls_xy"]
    _, configuration, seed = episode_plan(wide, 0)
    expected = SimWorld(demo_config(wide), configuration, seed, render=False).scene.facts["balls_xy"]
    assert (
        recorded == expected and recorded != SimWorld(wide, configuration, seed, render=False).scene.facts["balls_xy"]
    )


def test_configurations_alternate_and_seeds_differ(make_cfg):
    cfg = make_cfg()
    plans = [episode_plan(cfg, i) for i in range(4)]
    assert [p[1] for p in plans] == ["left", "right", "left", "right"]
    assert len({p[2] for p in plans}) == 4 and plans[0][0] == "balls_000"


def test_record_flow_through_prefect(prefect_harness, make_cfg):
    import importlib.util

    from bihil.paths import PROJECT_ROOT

    spec = importlib.util.spec_from_file_location("flows_record", PROJECT_ROOT / "flows" / "record.py")
    flows = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(flows)
    cfg = _short(make_cfg, "n_episodes=2")
    report = flows.run(cfg)
    assert report["episodes"] == 2 and report["recorded"] == 2
    assert sorted(p.name for p in (Path(cfg["paths"]["raw_dir"]) / "balls").glob("*.mcap")) == [
        "balls_000.mcap",
        "balls_001.mcap",
    ]
    assert report["bytes"] > 0 and report["duration_s"] == pytest.approx(4.0, abs=0.05)
    again = flows.run(cfg)
    assert again["skipped"] == 2 and again["recorded"] == 0


def test_an_edited_mjcf_file_makes_a_new_recording_key(tmp_path, monkeypatch):
    """The recording key hashes the simulator's MJCF files as well as its code: an arm edited in
    assets/omx.xml must not leave an old recording looking current."""
    import shutil

    import bihil.sim as bihil_sim
    from bihil.record import recorder

    tree = tmp_path / "sim"
    shutil.copytree(Path(bihil_sim.__file__).parent, tree, ignore=shutil.ignore_patterns("__pycache__"))
    monkeypatch.setattr(bihil_sim, "__file__", str(tree / "__init__.py"))
    before = recorder._sim_source_digest()
    assert recorder._sim_source_digest() == before
    xml = tree / "assets" / "omx.xml"
    xml.write_text(xml.read_text().replace('armature="0.008"', 'armature="0.009"', 1))
    assert recorder._sim_source_digest() != before
