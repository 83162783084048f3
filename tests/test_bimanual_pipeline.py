"""Every stage on a bimanual task: the `bihil` flow on `task=pegs` (two ALPHA arm pairs, four cameras), `test`
profile, on a tiny dataset: two 8 s recordings (the right arm picks the rectangle by ~5 s), every 10th frame
embedded, Bi-HIL trained and evaluated with the scripted oracle, closed loop driving both followers.

No code here knows the task: what is bimanual comes from the recordings' metadata (`arms`, `cameras`)."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import pytest
from lerobot_doctor import assert_structurally_sound
from test_pipeline import _flow_module, _status

ARMS = ["left/leader", "left/follower", "right/leader", "right/follower"]
CAMERAS = ["top", "side", "left_gripper", "right_gripper"]
# Short but complete: 8 s demos (pick_rectangle done, tests/test_pegs.py), short closed-loop trials; the oracle's
# trial runs long enough for the right pair to pick the rectangle through the autonomous path.
PEGS_OVERRIDES = [
    "task=pegs",
    "task.time_limit_s=8.0",
    "data.split.exclude_failed=false",  # the 8 s recordings stop mid-task, so each is marked unsuccessful
    "embed.frame_stride=10",
    "eval.variants=[bihil,oracle]",
    "eval.time_limit_s=7.0",
]


@pytest.mark.slow
def test_pegs_runs_every_stage_and_drives_both_followers(prefect_harness, tmp_path):
    import torch

    dirs = [f"paths.{k}_dir={tmp_path / k}" for k in ("raw", "processed", "runs")]
    dirs.append(f"mlflow.tracking_uri=sqlite:///{tmp_path / 'mlflow.db'}")
    doc = _flow_module("pipeline").bihil(["profile=test", *dirs, *PEGS_OVERRIDES])
    assert doc["status"] == "completed"
    assert _status(doc) == {**{s: "ran" for s in ("record", "convert", "annotate", "augment", "embed",
                                                   "train_high.bihil", "train_low.bihil", "evaluate")},
                            "select_low.bihil": "disabled", "aggregate.bihil": "disabled"}  # fmt: skip
    print("pegs, wall s per stage:", {s["id"]: round(s["wall_s"], 1) for s in doc["stages"]})

    # A recording opens with the mcap library in Foxglove's schemas: every arm's joint states, four cameras.
    from mcap.reader import make_reader
    from mcap_protobuf.decoder import DecoderFactory

    schemas, first = {}, {}
    with (tmp_path / "raw" / "pegs" / "pegs_000.mcap").open("rb") as f:
        for schema, channel, _, decoded in make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages():
            schemas[channel.topic] = schema.name
            first.setdefault(channel.topic, decoded)
    assert schemas == {**{f"/{a}/joint_states": "foxglove.JointStates" for a in ARMS},
                       **{f"/camera/{c}/compressed": "foxglove.CompressedImage" for c in CAMERAS}}  # fmt: skip
    assert all(len(first[f"/{a}/joint_states"].joints) == 7 for a in ARMS)
    assert all(first[f"/camera/{c}/compressed"].data[:2] == b"\xff\xd8" for c in CAMERAS)  # JPEG

    # The data layer kept every arm and camera of the recordings.
    dabi = json.loads((tmp_path / "processed" / "pegs" / "dabi" / "meta.json").read_text())
    assert dabi["arms"] == ARMS and dabi["cameras"] == CAMERAS
    assert all(len(dabi["joint_names"][a]) == 7 for a in ARMS)
    # The low level reads both followers and predicts both leaders (2 x 7 joints), from four cameras.
    policy = torch.load(tmp_path / "runs" / "pegs" / "low" / "bihil" / "policy.pt", weights_only=True)
    spec = policy["spec"]
    assert spec["n_joints"] == 14 and spec["cameras"] == CAMERAS

    # Evaluation: both systems rolled out, the per-subtask table over pegs' eight subtasks.
    ev = tmp_path / "runs" / "pegs" / "eval"
    with (ev / "oracle" / "outcomes.csv").open() as f:
        oracle = list(csv.DictReader(f))
    # The oracle replays both pairs' leaders: the right follower (the second slice of the command) picks the
    # rectangle in the trial's 7 s, as it did in its demonstration.
    assert oracle and all(int(r["n_completed"]) >= 1 for r in oracle), oracle
    table = (ev / "comparison.md").read_text()
    assert "pick_rectangle" in table and "insert_three_prong" in table
    assert Path(ev / "bihil" / "report.md").is_file()

    # The LeRobot v3 export of the bimanual dataset: our checker and LeRobot's dataset doctor find it sound, as
    # for balls (tests/test_export.py); four videos, the 2 x 7 joints' angle, velocity and torque.
    from bihil.config import compose_config, to_dict
    from bihil.data.lerobot_export import check_lerobot_v3, export_for_config

    root = export_for_config(to_dict(compose_config(["profile=test", *dirs, *PEGS_OVERRIDES])))
    assert check_lerobot_v3(root) == []
    info = json.loads((root / "meta" / "info.json").read_text())
    assert info["features"]["observation.state"]["shape"] == [42] and info["features"]["action"]["shape"] == [42]
    names = info["features"]["observation.state"]["names"]
    assert (
        names[:2] == ["left/follower.joint1.pos", "left/follower.joint2.pos"]
        and names[-1] == "right/follower.gripper.effort"
    )
    assert info["features"]["action"]["names"][0] == "left/leader.joint1.pos"
    assert sorted(k for k in info["features"] if k.startswith("observation.images.")) == sorted(
        f"observation.images.{c}" for c in CAMERAS
    )
    assert_structurally_sound(root)
