"""The balls task's referee: "held" is both finger pads touching the ball (wherever it is, a ball pinched in
the bottom drawer included), and success is the final state (every ball in its drawer, every drawer shut),
re-checked in the closed loop and at the end of a recording instead of trusting the latched subtasks."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from bihil.sim import balls
from bihil.sim.episode import SimWorld


def _joint(m, d, name: str, value) -> None:
    a = m.jnt_qposadr[m.joint(name).id]
    d.qpos[a : a + np.size(value)] = value


def _pinch(world, ball: str, tcp: tuple[float, float, float, float], gap: float, shift: float = 0.0) -> None:
    """The follower's TCP at `tcp` (base frame: x, y, z, pitch), the fingers `gap` apart (between the pad
    faces), the ball at the TCP shifted `shift` along the fingers' axis (towards the left pad)."""
    m, d = world.model, world.data
    pair = world.single_pair()
    q = pair.pair.arm.ik(np.array([tcp]))[0]
    for j, v in zip(pair.pair.arm.joints[:-1], q, strict=True):
        _joint(m, d, f"follower/{j}", v)
    _joint(m, d, "follower/gripper", gap / 2)
    _joint(m, d, "follower/finger_r", gap / 2)
    mujoco.mj_forward(m, d)
    axis = d.geom("follower/pad_l").xpos - d.geom("follower/pad_r").xpos
    centre = d.site("follower/tcp").xpos + shift * axis / np.linalg.norm(axis)
    _joint(m, d, f"ball_{ball}", np.concatenate([centre, [1.0, 0.0, 0.0, 0.0]]))
    mujoco.mj_forward(m, d)


def test_held_is_both_pads_on_the_ball_not_a_height(make_cfg):
    world = SimWorld(make_cfg(), "left", 3, render=False)
    m, d, s = world.model, world.data, balls.BallsScene()
    h = balls._Handles(m, world.scene)
    checks = balls.subtask_checks(m, world.scene)
    r = s.ball_radius
    _pinch(world, "green", (0.15, 0.0, 0.12, np.pi), gap=2 * r - 0.002)  # 1 mm into each pad, in the air
    assert h.ball_held("green", d) and checks["pick_green_ball"](d)
    _pinch(world, "green", (0.15, 0.0, 0.12, np.pi), gap=2 * r + 0.006)  # at the TCP, the fingers apart
    assert not h.ball_held("green", d) and not checks["pick_green_ball"](d)
    _pinch(world, "green", (0.15, 0.0, 0.12, np.pi), gap=2 * r - 0.002, shift=0.003)  # one pad only
    assert not h.ball_held("green", d)
    # The white ball in the open bottom drawer, still pinched: below `lifted_z`, yet held, so not placed.
    _joint(m, d, "drawer_bottom", s.drawer_travel)
    mujoco.mj_forward(m, d)
    x = d.body("drawer_bottom").xpos[0] + s.drawer_depth / 2
    z = s.drawer_z0("bottom") + balls.DRAWER_WALL + r + 0.002
    _pinch(world, "white", (x, 0.0, z, 2.1), gap=2 * r - 0.002)
    assert d.body("ball_white").xpos[2] < s.lifted_z and h.ball_in_drawer("white", "bottom", d)
    assert h.ball_held("white", d) and not checks["place_white_ball"](d)
    _pinch(world, "white", (x, 0.0, z, 2.1), gap=2 * r + 0.006)  # let go: placed
    assert checks["place_white_ball"](d)


def _all_in_place(world) -> None:
    m, d, s = world.model, world.data, balls.BallsScene()
    for drawer in balls.DRAWERS:
        _joint(m, d, f"drawer_{drawer}", 0.0)
    mujoco.mj_forward(m, d)
    for drawer, ball in balls.BALL_FOR_DRAWER.items():
        p = d.body(f"drawer_{drawer}").xpos + np.array([s.drawer_depth / 2, 0.0, balls.DRAWER_WALL + s.ball_radius])
        _joint(m, d, f"ball_{ball}", np.concatenate([p, [1.0, 0.0, 0.0, 0.0]]))
    mujoco.mj_forward(m, d)


def test_the_final_state_is_every_ball_in_its_drawer_and_every_drawer_shut(make_cfg):
    world = SimWorld(make_cfg(), "left", 3, render=False)
    m, d = world.model, world.data
    wrong = world.final_state(d)  # the start: three balls on the table
    assert wrong.count("not in the") == 3 and "drawer not shut" not in wrong
    _all_in_place(world)
    assert world.final_state(d) is None
    _joint(m, d, "drawer_middle", 0.03)  # the middle drawer half out again (its ball still inside)
    mujoco.mj_forward(m, d)
    assert world.final_state(d) == "middle drawer not shut"


def test_latched_subtasks_are_not_success_while_the_final_state_is_wrong(make_cfg, monkeypatch):
    """Every subtask check latches at once (patched to pass), the balls still lie on the table: the trial is
    not a success; it stalls, and the failure says what the final state lacks."""
    from bihil.eval.closed_loop import TrialSpec, run_rollout
    from bihil.eval.policies import HoldPolicy

    monkeypatch.setattr(balls, "subtask_checks", lambda model, scene: dict.fromkeys(balls_names(make_cfg), _yes))
    cfg = make_cfg("task.time_limit_s=3", "eval.stall_s=1")
    r = run_rollout(cfg, HoldPolicy(), TrialSpec("hold", "left", 0, 123))
    assert r.n_completed == 12 and not r.success and r.end == "failure"
    assert r.failure.startswith("stalled: final state: green ball not in the top drawer")
    assert r.sim_s == pytest.approx(1.12)  # one completion per camera step (the last at 0.11 s), then 1 s


def _yes(data) -> bool:
    return True


def balls_names(make_cfg) -> list[str]:
    return [s["name"] for s in make_cfg()["task"]["subtasks"]]
