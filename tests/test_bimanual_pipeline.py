"""Every stage on a bimanual task: the `bihil` flow on `task=pegs` (two ALPHA arm pairs, four cameras), `test`
profile, on a tiny dataset: two 8 s recordings (the right arm picks the rectangle by ~5 s), every 10th frame
embedded, Bi-HIL trained and evaluated with the scripted oracle, closed loop driving both followers.

No code here knows the task: what is bimanual comes from the recordings' metadata (`arms`, `cameras`)."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import pytest
from test_pipeline import _flow_module, _status

ARMS = ["left/leader", "left/follower", "right/leader", "right/follower"]
CAMERAS = ["top", "side", "left_gripper", "right_gripper"]
# Short but complete: 8 s demos (pick_rectangle done, tests/test_pegs.py), short closed-loop trials; the oracle's
# trial runs long enough for the right pair to pick the rectangle through the autonomous path.
PEGS_OVERRIDES = [
    "task=pegs",
    "task.time_limit_s=8.0",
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
                            "aggregate.bihil": "disabled"}  # fmt: skip
    print("pegs, wall s per stage:", {s["id"]: round(s["wall_s"], 1) for s in doc["stages"]})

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
