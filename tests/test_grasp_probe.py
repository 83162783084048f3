"""The grasp probe (bihil/eval/grasp_probe.py): the scripted hand's own closes land on its grasps, a hand that never
closes gives no event, and the pose error reads a finger opening turned half round as no error."""

from __future__ import annotations

import math

import numpy as np
import pytest

from bihil.eval.closed_loop import TrialSpec, run_rollouts
from bihil.eval.grasp_probe import GraspProbe, follow_slopes, pose_error
from bihil.eval.policies import HoldPolicy, OraclePolicy
from bihil.eval.schedule import HierarchySchedule

# balls' first subtask opens the top drawer: the hand closes on the knob about 2 s in (test profile).
FIRST_CLOSE_S = 6.0
# The scripted hand's follower at its grasp (the leader converges to 30 mrad, the follower tracks within a few):
# measured 1.2 mm on pegs (quick profile) and 3.8 mm on balls (test profile), 2 trials each, bench/grasp_miss.py.
ORACLE_MISS_MM = 10.0


def _quat(axis, angle):
    axis = np.asarray(axis, dtype=float) / np.linalg.norm(axis)
    return np.concatenate([[math.cos(angle / 2)], math.sin(angle / 2) * axis])


def test_pose_error_reads_positions_in_mm_and_the_opening_modulo_half_a_turn():
    grasp = np.concatenate([[0.1, 0.2, 0.05], _quat([1, 0, 0], math.pi)])  # fingers down
    flipped = np.concatenate([[0.103, 0.2, 0.049], _quat([0, 1, 0], math.pi)])  # the same, turned half round
    e = pose_error(flipped, grasp)
    assert e["dx_mm"] == pytest.approx(3.0) and e["dz_mm"] == pytest.approx(-1.0)
    assert e["dist_mm"] == pytest.approx(math.sqrt(10.0))
    assert e["axis_deg"] == pytest.approx(0.0, abs=1e-5) and e["opening_deg"] == pytest.approx(0.0, abs=1e-5)
    turned = np.concatenate([[0.1, 0.2, 0.05], _rotz_after(grasp, 20)])
    assert pose_error(turned, grasp)["opening_deg"] == pytest.approx(20.0, abs=1e-4)
    four_dof = pose_error(np.array([0.1, 0.0, 0.05, 0.3]), np.array([0.1, 0.0, 0.04, 0.3]))
    assert four_dof["dz_mm"] == pytest.approx(10.0) and four_dof["opening_deg"] is None


def _rotz_after(pose, deg):
    """The pose's quaternion turned `deg` about its own z (the finger axis)."""
    w, x, y, z = pose[3:]
    a = math.radians(deg) / 2
    c, s = math.cos(a), math.sin(a)
    # q * (c, 0, 0, s)
    return np.array([w * c - z * s, x * c + y * s, y * c - x * s, z * c + w * s])


def test_the_scripted_hands_closes_land_on_its_grasps_and_a_still_hand_gives_none(make_cfg):
    cfg = make_cfg()
    cfg["eval"]["time_limit_s"] = FIRST_CLOSE_S
    conf = cfg["task"]["configurations"][0]
    sched = HierarchySchedule.from_config(cfg)
    oracle = OraclePolicy(cfg, sched.low_every, 0)
    probes = [GraspProbe(cfg), GraspProbe(cfg)]
    trials = [TrialSpec("oracle", conf, 0, 11), TrialSpec("hold", conf, 0, 11)]
    run_rollouts(cfg, [oracle], trials[:1], watchers=probes[:1])
    run_rollouts(cfg, [HoldPolicy()], trials[1:], watchers=probes[1:])
    events = probes[0].summary()
    assert events, "the scripted hand closed on the first subtask's knob and the probe saw no close"
    first = events[0]
    assert first["subtask"] == cfg["task"]["subtasks"][0]["name"]
    assert first["dist_mm"] < ORACLE_MISS_MM and first["closest_mm"] <= first["dist_mm"] + 1e-9
    assert first["final_opening"] is not None
    assert probes[1].summary() == []


def test_the_probe_refuses_a_threshold_outside_the_opening(make_cfg):
    with pytest.raises(ValueError, match="close_fraction"):
        GraspProbe(make_cfg(), close_fraction=1.5)


def test_follow_slopes_tell_a_policy_that_follows_the_object_from_one_that_goes_to_one_spot():
    rng = np.random.default_rng(0)
    grasps = rng.normal(0.0, 5.0, (8, 3)) + [300.0, -50.0, 40.0]

    def events(tcp):
        return [{"grasp_mm": list(g), "dx_mm": t[0] - g[0], "dy_mm": t[1] - g[1], "dz_mm": t[2] - g[2]}
                for g, t in zip(grasps, tcp, strict=True)]  # fmt: skip

    follows = follow_slopes(events(grasps + [-10.0, 9.0, 0.0]))  # off by a constant, but following
    blind = follow_slopes(events(np.tile([290.0, -41.0, 40.0], (8, 1)) + rng.normal(0.0, 0.5, (8, 3))))
    for axis in "xy":
        assert follows[axis]["slope"] == pytest.approx(1.0)
        assert follows[axis]["tcp_std_mm"] == pytest.approx(follows[axis]["grasp_std_mm"])
        assert abs(blind[axis]["slope"]) < 0.2 and blind[axis]["tcp_std_mm"] < 1.0 < blind[axis]["grasp_std_mm"]
    assert follow_slopes(events(grasps)[:2]) is None  # too few to say
