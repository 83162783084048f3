"""What each evaluated system may see: a trained system only what a real robot has (`RobotObservation`, reset
without the trial's seed), an oracle the simulator's view (`PrivilegedObservation`, `TrialSetup`). A trained
policy handed privileged state fails loudly."""

from __future__ import annotations

import dataclasses
from types import SimpleNamespace

import numpy as np
import pytest

from bihil.eval.closed_loop import TrialSpec, run_rollout
from bihil.eval.policies import (
    EvalPolicy,
    HierarchicalPolicy,
    HighState,
    HoldPolicy,
    LeaderCommand,
    OracleHighLevel,
    OraclePolicy,
    PrivilegedObservation,
    RobotObservation,
    TrainedHighLevel,
    TrialSetup,
)
from bihil.variants import LOW_VARIANTS, ORACLE_HIGH, SYSTEMS

ROBOT_FIELDS = {"t", "step", "low_tick", "frame_index", "follower", "frames"}


class SpyPolicy(EvalPolicy):
    """A trained-kind policy that keeps what it is handed and holds its first pose."""

    name = "spy"
    needs_images = True

    def __init__(self):
        self.setups: list[object] = []
        self.seen: list[object] = []
        self.q = None

    def reset(self, setup):
        self.setups.append(setup)

    def high_tick(self, obs):
        self.seen.append(obs)
        return HighState(0)

    def low_tick(self, obs):
        self.seen.append(obs)
        obs.frames.jpegs()  # the cameras are reachable ...
        if self.q is None:
            self.q = obs.follower["position"].copy()
        z = np.zeros_like(self.q)
        return LeaderCommand(self.q, z, z)


def test_a_trained_system_is_handed_only_what_a_real_robot_has(make_cfg):
    import mujoco

    from bihil.sim.episode import SimWorld

    cfg = make_cfg("task.time_limit_s=0.3")
    spy = SpyPolicy()
    run_rollout(cfg, spy, TrialSpec("spy", "left", 0, 123))
    assert spy.setups == [None]  # reset blind: no seed, no configuration
    assert len(spy.seen) == 31 and all(type(o) is RobotObservation for o in spy.seen)
    assert {f.name for f in dataclasses.fields(RobotObservation)} == ROBOT_FIELDS
    o = spy.seen[-1]
    assert set(o.follower) == {"position", "velocity", "effort"} and o.t == pytest.approx(0.29)  # the last low tick
    # ... but nothing the frames hold leads to the simulator's state.
    sim_types = (SimWorld, mujoco.MjData, mujoco.MjModel)
    assert not any(isinstance(v, sim_types) for v in vars(o.frames).values())
    with pytest.raises(dataclasses.FrozenInstanceError):
        o.t = 0.0  # type: ignore[misc]


def _fake_low(variant: str):
    """A low-level runner with the interface HierarchicalPolicy uses; it records what it is handed."""
    seen = []

    def step(images, follower, instruction=None, spr=None):
        seen.append((images, follower))
        return {"position": np.zeros(5), "velocity": np.zeros(5), "effort": np.zeros(5)}

    low = SimpleNamespace(
        policy=SimpleNamespace(variant=LOW_VARIANTS[variant]),
        spec=SimpleNamespace(cameras=["top", "gripper"]),
        reset=lambda: None,
        step=step,
    )
    return low, seen


def _fake_high():
    stepper = SimpleNamespace(
        model=SimpleNamespace(use_spr=True),
        reset=lambda: None,
        state_of=lambda follower: None,  # an images-only high level
        step=lambda frame, emb, state=None: SimpleNamespace(
            subtask_index=0, spr=0.5, keyframe_probs=None, window_frames=[], memory_out=[]
        ),
    )
    encoder = SimpleNamespace(embed_jpegs=lambda jpegs: np.zeros((2, 4), np.float32))
    return stepper, encoder


def _robot(t=1.0):
    frames = SimpleNamespace(jpegs=lambda: [b"", b""])
    follower = {q: np.zeros(5) for q in ("position", "velocity", "effort")}
    return RobotObservation(t, 1000, 100, 100, follower, frames)


def test_a_trained_policy_handed_privileged_state_fails():
    robot = _robot()
    privileged = PrivilegedObservation(robot, n_completed=3)
    low, seen = _fake_low("bi_act")
    flat = HierarchicalPolicy("bi_act", low)
    stepper, encoder = _fake_high()
    instr = {"a": np.zeros(4, np.float32)}
    blv, _ = _fake_low("bihil")
    hier = HierarchicalPolicy("bihil", blv, stepper, encoder, ["a"], instr, ["top", "gripper"])
    for policy in (flat, hier, HoldPolicy()):
        assert not policy.privileged
        with pytest.raises(TypeError, match="trained system is handed the trial's setup"):
            policy.reset(TrialSetup("left", 7))
        policy.reset(None)
        with pytest.raises(TypeError, match="handed a PrivilegedObservation"):
            policy.high_tick(privileged)
            policy.low_tick(privileged)  # the flat ones have no high level: the low tick must refuse
        assert isinstance(policy.high_tick(robot), HighState | type(None))
        assert isinstance(policy.low_tick(robot), LeaderCommand)
    with pytest.raises(TypeError, match="handed a PrivilegedObservation"):
        flat.low_tick(privileged)
    with pytest.raises(TypeError, match="handed a PrivilegedObservation"):
        TrainedHighLevel(stepper, encoder).tick(privileged)
    assert seen and all(f is robot.follower for _, f in seen)


def test_oracles_keep_the_privileged_view_and_the_registry_says_which(make_cfg):
    cfg = make_cfg()
    assert (
        {n for n, s in SYSTEMS.items() if s.privileged}
        == {n for n, s in SYSTEMS.items() if s.kind == "oracle" or s.high == ORACLE_HIGH}
        == {"oracle", "oracle_high_bihil", "oracle_high_command"}
    )
    oracle = OraclePolicy(cfg, 10, 0)
    assert oracle.privileged
    with pytest.raises(TypeError, match="needs the trial's TrialSetup"):
        oracle.reset(None)
    high = OracleHighLevel(cfg)
    with pytest.raises(TypeError, match="needs a PrivilegedObservation"):
        high.tick(_robot())
    assert high.tick(PrivilegedObservation(_robot(0.0), 0)).subtask_index == 0
    # A trained low level under the oracle high level: the system is privileged, its low level sees the robot.
    low, seen = _fake_low("command_only")
    mixed = HierarchicalPolicy("oracle_high_command", low, high, None, ["a"], {"a": np.zeros(4)}, ["top"])
    assert mixed.privileged
    robot = _robot(0.0)
    mixed.high_tick(PrivilegedObservation(robot, 0))
    mixed.low_tick(PrivilegedObservation(robot, 0))
    assert seen[-1][1] is robot.follower
    with pytest.raises(TypeError, match="needs a PrivilegedObservation"):
        mixed.low_tick(robot)


def test_the_scripted_oracles_never_fumble_on_purpose(make_cfg, monkeypatch):
    """A recording config with deliberate fumbles (recovery demonstrations) still gives the evaluation a clean
    scripted operator: the oracle's demonstration and the oracle high level's timing demo fumble nothing."""
    import bihil.sim.episode as episode

    cfg = make_cfg("sim.operator.retries=1", "sim.operator.fumble_prob=1.0")
    oracle = OraclePolicy(cfg, 10, 0)
    oracle.reset(TrialSetup("left", 7))
    assert oracle.demo.fumbled == [] and oracle.demo.retried == [] and oracle.demo.success
    assert cfg["sim"]["operator"]["fumble_prob"] == 1.0  # the caller's config is left as it was
    asked, real = [], episode.run_episode
    monkeypatch.setattr(episode, "run_episode", lambda c, *a, **k: asked.append(c) or real(c, *a, **k))
    OracleHighLevel(cfg).reset(TrialSetup("left", 7))
    assert [c["sim"]["operator"]["fumble_prob"] for c in asked] == [0.0]
