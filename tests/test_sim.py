"""The simulator: kinematics, the bilateral controller, the scripted operator, subtask checks, and the
bilateral-control properties of a whole demonstration (tracking, force reflection, RFOB vs truth)."""

from __future__ import annotations

import math
from pathlib import Path

import mujoco
import numpy as np
import pytest

from bihil.sim import balls
from bihil.sim.arm import ArmSpec
from bihil.sim.controller import AutonomousController, BilateralController, Gains, JointObserver, saturate
from bihil.sim.episode import SimWorld, SubtaskTracker, episode_seed, run_episode
from bihil.sim.kinematics import UnreachableError, forward_kinematics, inverse_kinematics
from bihil.sim.operator import min_jerk
from bihil.sim.task import load_task_module

GAINS = Gains(kp=900.0, kd=60.0, kf=1.0, g_dob=200.0, g_vel=400.0)


# --- kinematics ----------------------------------------------------------------------------------
def test_ik_inverts_fk_over_the_workspace():
    arm = ArmSpec()
    rng = np.random.default_rng(0)
    poses = np.column_stack(
        [
            rng.uniform(0.12, 0.26, 200),
            rng.uniform(-0.15, 0.15, 200),
            rng.uniform(0.03, 0.15, 200),
            rng.uniform(math.pi / 2, math.pi, 200),
        ]
    )
    ok = []
    for p in poses:
        try:
            q = inverse_kinematics(arm, p)
        except UnreachableError:
            continue
        ok.append(np.abs(forward_kinematics(arm, q) - p).max())
    assert len(ok) > 100  # most of this box is reachable
    assert max(ok) < 1e-9


def test_ik_matches_the_mjcf_model():
    """The closed-form model and the MJCF arm agree on where the TCP is."""
    cfg_cam = {"width": 64, "height": 48}
    scene = balls.build_scene({}, "left", np.random.default_rng(0), cfg_cam)
    model = scene.spec.compile()
    data = mujoco.MjData(model)
    arm = ArmSpec()
    target = np.array([0.2, 0.05, 0.08, 2.5])
    q = inverse_kinematics(arm, target)
    for i, j in enumerate(("joint1", "joint2", "joint3", "joint4")):
        data.qpos[model.jnt_qposadr[model.joint(f"follower/{j}").id]] = q[i]
    mujoco.mj_kinematics(model, data)
    assert np.allclose(data.site("follower/tcp").xpos, target[:3], atol=1e-6)


def test_unreachable_pose_is_refused_with_the_joint_named():
    with pytest.raises(UnreachableError, match="out of reach"):
        inverse_kinematics(ArmSpec(), np.array([0.6, 0.0, 0.1, math.pi / 2]))


# --- controller ----------------------------------------------------------------------------------
def test_velocity_observer_converges_to_a_ramp_slope():
    obs = JointObserver(np.zeros(1), np.ones(1), GAINS, 1e-3)
    for k in range(1, 200):
        obs.update(np.array([0.5 * k * 1e-3]), np.zeros(1), np.zeros(1))
    assert obs.w[0] == pytest.approx(0.5, rel=1e-3)


def _double_integrator(j: float, tau_ext: float, steps: int, dt: float = 1e-3):
    """A unit joint J q'' = tau_motor + tau_ext, under the observer; returns the observer."""
    obs = JointObserver(np.zeros(1), np.array([j]), GAINS, dt)
    q = w = 0.0
    tau = np.zeros(1)
    for _ in range(steps):
        obs.update(np.array([q]), tau, np.zeros(1))
        tau = obs.tau_dis.copy()  # cancel the estimated disturbance (pure DOB compensation)
        acc = (tau[0] + tau_ext) / j
        w += acc * dt
        q += w * dt
    return obs, q


def test_dob_cancels_and_rfob_estimates_a_constant_external_torque():
    obs, q = _double_integrator(j=0.02, tau_ext=0.3, steps=300)
    # Reaction convention: the estimate is minus the external torque; the DOB cancels it.
    assert obs.tau_reac[0] == pytest.approx(-0.3, rel=0.02)
    assert obs.tau_dis[0] == pytest.approx(-0.3, rel=0.02)
    # Uncompensated, 0.3 N m on 0.02 kg m^2 for 0.3 s moves the joint 0.675 rad; with the DOB only the
    # observer's transient (~5 ms) gets through.
    assert abs(q) < 0.05


def test_bilateral_law_is_symmetric_and_saturates():
    ctl = BilateralController(np.zeros(2), np.zeros(2), np.array([0.01, 0.01]), GAINS, 1e-3, np.array([0.5, 0.5]))
    theta = np.array([0.01, 0.0, -0.01, 0.0])  # leader ahead on joint 0, follower behind
    tau = ctl.step(theta, np.zeros(4))
    assert tau[0] < 0 < tau[2]  # the position channel pulls them together
    assert tau[0] == pytest.approx(-tau[2])
    ctl2 = BilateralController(np.zeros(1), np.zeros(1), np.array([10.0]), GAINS, 1e-3, np.array([0.5]))
    assert np.abs(ctl2.step(np.array([1.0, -1.0]), np.zeros(2))).max() == pytest.approx(0.5)


def test_autonomous_controller_without_force_ignores_torque():
    a = AutonomousController(np.zeros(1), np.array([0.01]), GAINS, 1e-3, np.array([5.0]))
    b = AutonomousController(np.zeros(1), np.array([0.01]), GAINS, 1e-3, np.array([5.0]))
    cmd = np.array([0.02])
    ta = a.step(np.zeros(1), np.zeros(1), cmd, np.zeros(1), None)
    tb = b.step(np.zeros(1), np.zeros(1), cmd, np.zeros(1), np.array([0.4]))
    assert ta[0] > 0
    assert tb[0] == pytest.approx(ta[0] - 0.5 * GAINS.kf * 0.4)


# --- operator, plan and checks ------------------------------------------------------------------
def test_min_jerk_endpoints():
    s = min_jerk(np.array([0.0, 0.5, 1.0]))
    assert s.tolist() == [0.0, 0.5, 1.0]


@pytest.mark.parametrize("configuration", ["left", "right"])
def test_plan_covers_every_subtask_and_every_waypoint_is_reachable(make_cfg, configuration):
    cfg = make_cfg()
    rng = np.random.default_rng(1)
    scene = balls.build_scene({}, configuration, rng, cfg["sim"]["camera"])
    plan = balls.make_plan(scene, cfg["task"]["subtasks"], cfg["sim"]["operator"], rng)
    assert [p.name for p in plan] == [s["name"] for s in cfg["task"]["subtasks"]]
    arm = ArmSpec()
    for sub in plan:
        assert list(sub.waypoints) == [""]  # the one pair's hand acts in every subtask
        for wp in sub.waypoints[""]:
            inverse_kinematics(arm, np.array(wp.pose))  # raises if not
    # Green is where the configuration says.
    green_y = scene.facts["balls_xy"]["green"][1]
    assert (green_y > 0) == (configuration == "left")


def test_scene_rejects_bad_configuration_and_unknown_scene_keys():
    with pytest.raises(ValueError, match="configuration"):
        balls.build_scene({}, "middle", np.random.default_rng(0), {"width": 8, "height": 8})
    with pytest.raises(ValueError, match="unknown keys"):
        balls.build_scene({"drawer_widht": 0.1}, "left", np.random.default_rng(0), {"width": 8, "height": 8})


TASK_FILES = sorted((Path(__file__).resolve().parents[1] / "conf" / "task").glob("*.yaml"))


def test_the_conformance_test_finds_the_task_files():
    assert "balls" in [p.stem for p in TASK_FILES]


@pytest.mark.parametrize("task_file", TASK_FILES, ids=lambda p: p.stem)
def test_every_task_module_satisfies_the_task_protocol(make_cfg, task_file):
    """Every `conf/task/*.yaml`: its `sim_module` has the `Task` functions with the Protocol's parameters, builds
    a scene per configuration whose pairs are `ArmPair`s of `ArmModel`s with their joints, actuators and TCP in
    the compiled model and the recorded cameras in it, makes a plan of reachable waypoints for named pairs, one
    subtask per config entry, and has a check per subtask and a failure check, none of them true at the start."""
    import inspect

    from bihil.sim.operator import hand_gains
    from bihil.sim.robot import ArmModel
    from bihil.sim.task import TASK_FUNCTIONS, ArmPair, Scene, Task, pair_prefixes

    cfg = make_cfg(f"task={task_file.stem}")
    task, sim = cfg["task"], cfg["sim"]
    mod = load_task_module(task["sim_module"])
    assert isinstance(mod, Task)
    for fn in TASK_FUNCTIONS:
        wanted = [p for p in inspect.signature(getattr(Task, fn)).parameters if p != "self"]
        sig = inspect.signature(getattr(mod, fn))
        try:  # the simulator calls them positionally, with the Protocol's arguments
            sig.bind(*wanted)
        except TypeError as err:
            pytest.fail(f"{task['sim_module']}.{fn}{sig} does not take the Task arguments {wanted}: {err}")
    names = [sub["name"] for sub in task["subtasks"]]
    assert names and len(set(names)) == len(names)
    for conf in task["configurations"]:
        rng = np.random.default_rng(0)
        scene = mod.build_scene(task["scene"], conf, rng, sim["camera"], sim["position_jitter_m"])
        assert isinstance(scene, Scene) and scene.pairs
        assert set(scene.pairs) in ({""}, {"left", "right"})  # one unimanual pair, or a bimanual left/right
        model = scene.spec.compile()
        data = mujoco.MjData(model)
        for name, pair in scene.pairs.items():
            assert isinstance(pair, ArmPair) and pair.name == name
            assert isinstance(pair.arm, ArmModel)
            assert (pair.leader, pair.follower) == pair_prefixes(name)
            assert len(pair.base_pos) == 3 and np.linalg.norm(pair.base_quat) == pytest.approx(1.0)
            for prefix in (pair.leader, pair.follower):
                for j in pair.arm.joints:
                    model.joint(prefix + j)
                    model.actuator(prefix + j)
            model.site(pair.follower + "tcp")
            assert len(pair.arm.q_home) == len(pair.arm.joints) == len(pair.arm.torque_limits)
            hand_gains(sim["operator"], pair.arm)  # the hand has gains for this arm model
        assert set(task["cameras"]) <= set(scene.cameras)
        for cam in task["cameras"]:
            model.camera(scene.cameras[cam])
        plan = mod.make_plan(scene, task["subtasks"], sim["operator"], rng)
        assert [p.name for p in plan] == names
        for sub in plan:
            assert sub.instruction and sub.waypoints and set(sub.waypoints) <= set(scene.pairs), sub.name
            for pair_name, wps in sub.waypoints.items():
                arm = scene.pairs[pair_name].arm
                assert wps, f"{sub.name}: an empty hand plan for {pair_name!r}"
                for wp in wps:
                    assert len(wp.pose) == arm.pose_dim and wp.duration > 0 and wp.grip in ("open", "close")
                    arm.ik(np.array([wp.pose]), arm.q_home[:-1])  # reachable, or ValueError
        checks = mod.subtask_checks(model, scene)
        assert set(names) <= set(checks)
        mujoco.mj_forward(model, data)
        assert not checks[names[0]](data)
        assert mod.failure_check(model, scene)(data) is None


def test_task_module_interface_is_checked():
    with pytest.raises(ValueError, match="cannot be imported"):
        load_task_module("bihil.sim.no_such_task")
    with pytest.raises(ValueError, match="lacks"):
        load_task_module("bihil.sim.kinematics")


def test_predicates_follow_the_simulator_state(make_cfg):
    world = SimWorld(make_cfg(), "left", 3, render=False)
    m, d = world.model, world.data
    checks = balls.subtask_checks(m, world.scene)
    assert not checks["open_top_drawer"](d) and not checks["pick_green_ball"](d)
    # Open the top drawer by hand: open, but the others are not.
    d.qpos[m.jnt_qposadr[m.joint("drawer_top").id]] = 0.06
    mujoco.mj_forward(m, d)
    assert checks["open_top_drawer"](d) and not checks["open_middle_drawer"](d)
    # Put the green ball into the open top drawer: placed, not yet closed with it inside.
    ball = m.jnt_qposadr[m.joint("ball_green").id]
    drawer_pos = d.body("drawer_top").xpos
    d.qpos[ball : ball + 3] = drawer_pos + np.array([0.05, 0.0, 0.02])
    mujoco.mj_forward(m, d)
    assert checks["place_green_ball"](d) and not checks["close_top_drawer"](d)
    d.qpos[m.jnt_qposadr[m.joint("drawer_top").id]] = 0.0
    d.qpos[ball : ball + 3] = d.qpos[ball : ball + 3] + np.array([0.06, 0.0, 0.0])
    mujoco.mj_forward(m, d)
    assert checks["close_top_drawer"](d)
    # A ball under the table is a failure.
    d.qpos[ball : ball + 3] = [0.0, 0.0, -0.5]
    mujoco.mj_forward(m, d)
    assert "green" in world.failed(d)


def test_tracker_completes_subtasks_in_order_only():
    state = {"a": False, "b": True}
    tr = SubtaskTracker(["a", "b"], {"a": lambda d: state["a"], "b": lambda d: state["b"]})
    tr.update(0.0, None)
    assert tr.completed == []  # b holds, but a comes first
    state["a"] = True
    tr.update(1.0, None)
    tr.update(2.0, None)
    assert tr.completed == ["a", "b"] and tr.completed_at == [1.0, 2.0] and tr.all_done
    with pytest.raises(ValueError, match="no check"):
        SubtaskTracker(["a", "zzz"], {"a": lambda d: True})


def test_episode_seeds_are_distinct_and_reproducible():
    seeds = [episode_seed(0, i) for i in range(50)]
    assert len(set(seeds)) == 50 and seeds == [episode_seed(0, i) for i in range(50)]


# --- whole demonstrations ------------------------------------------------------------------------
@pytest.fixture(scope="module")
def demo():
    """One teleoperated demonstration with ground-truth diagnostics (no cameras: physics only). The
    controller's properties are measured with the steady hand: the wobble (sim.operator.wobble_rad) adds
    hand transients at contact onsets (with 0.03 rad, |tau_l + tau_f| measured 0.30 of each side's mean
    instead of 0.17). The recordings' own success with it is tested below."""
    from bihil.config import compose_config, to_dict

    cfg = to_dict(compose_config(["profile=test", "sim.operator.wobble_rad=0"]))
    return run_episode(cfg, "t", "left", episode_seed(0, 0), render=False, diagnostics=True)


def test_scripted_demonstration_completes_all_subtasks(demo):
    assert demo.failure is None
    assert len(demo.completed) == 12
    assert all(b > a for a, b in zip(demo.completed_at, demo.completed_at[1:], strict=False))
    # Annotation spans: contiguous, covering the recording, one per subtask.
    assert [s.name for s in demo.spans] == demo.completed
    assert demo.spans[0].start_s == 0.0 and demo.spans[-1].end_s == pytest.approx(demo.t[-1])
    assert all(a.end_s == b.start_s for a, b in zip(demo.spans, demo.spans[1:], strict=False))
    # Each subtask's check passes inside (or at the end of) its own annotated span.
    for span, t_done in zip(demo.spans, demo.completed_at, strict=True):
        assert span.start_s <= t_done <= span.end_s + 0.05


def test_follower_tracks_leader_in_free_motion(demo):
    free = np.abs(demo.true_contact_torque[""]).max(axis=1) < 1e-9
    err = demo.joints["leader"]["position"][free, :4] - demo.joints["follower"]["position"][free, :4]
    assert free.mean() > 0.3
    # 2 mrad RMS is ~0.5 mm at the TCP; measured ~0.3 mrad.
    assert np.sqrt(np.mean(err**2)) < 2e-3


def _contact_steps(demo) -> np.ndarray:
    """Steps where the follower's arm joints feel contact (pushing/pulling a drawer, gripping, the table)."""
    return np.abs(demo.true_contact_torque[""][:, :4]).max(axis=1) > 0.05


def test_leader_feels_what_the_follower_feels(demo):
    contact = _contact_steps(demo)
    assert contact.sum() > 1000  # > 1 s of contact in a demonstration
    tau_l = demo.joints["leader"]["effort"][contact, :4]
    tau_f = demo.joints["follower"]["effort"][contact, :4]
    each = min(np.abs(tau_l).mean(), np.abs(tau_f).mean())
    # Each side clearly non-zero (tens of mN m), their sum small: the action-reaction goal tau_l + tau_f = 0.
    # The residual is the force loop's transient at contact onsets (observer bandwidth 200 rad/s): measured
    # ~0.17 of each side's mean with a 0.05 N drawer slide friction, 0.34 (0.026 against 0.077 N m) with the
    # real drawer's 1 N (the default since 2026-12-18).
    assert each > 0.05
    assert np.abs(tau_l + tau_f).mean() < 0.4 * each


def test_rfob_follows_the_true_external_torque(demo):
    contact = _contact_steps(demo)
    est = demo.joints["follower"]["effort"][:, 1:4]  # pitch joints: the ones loaded by pushes and pulls
    true = -demo.true_contact_torque[""][:, 1:4]  # reaction convention
    # 20 ms moving average on both: the contact solver's force chatters at 1 kHz, the RFOB is low-passed
    # at 200 rad/s (5 ms). After it the error is ~10% of the signal and the correlation > 0.99 (measured on
    # this seeded demo: 0.08-0.10 relative RMS; raw, unsmoothed correlation only 0.88-0.98).
    kernel = np.ones(20) / 20
    smooth = lambda x: np.apply_along_axis(lambda c: np.convolve(c, kernel, mode="same"), 0, x)  # noqa: E731
    e, t = smooth(est)[contact], smooth(true)[contact]
    assert np.sqrt(np.mean((e - t) ** 2)) < 0.15 * np.sqrt(np.mean(t**2))
    for j in range(3):
        assert np.corrcoef(e[:, j], t[:, j])[0, 1] > 0.95


@pytest.mark.parametrize("configuration", ["left", "right"])
def test_a_demo_with_the_default_wobbling_hand_succeeds(make_cfg, configuration):
    r = run_episode(make_cfg(), "t", configuration, episode_seed(0, 1), render=False)
    assert r.success and len(r.completed) == 12


def _two_move_operator(
    make_cfg, wobble_rad: float, seed: int = 3, retries: int = 0, missed=None, steady: bool = False, **op
):
    """An operator whose plan is one 4 s free move with the gripper open, then one with it closed (`steady`: the
    closed-grip move is a careful one, Waypoint.steady)."""
    from bihil.sim.operator import ScriptedOperator
    from bihil.sim.robot import OmxArm
    from bihil.sim.task import GRIP_CLOSE, GRIP_OPEN, SubtaskPlan, Waypoint

    arm = OmxArm()
    q0 = arm.q_home
    x, y, z, p = arm.home_tcp
    plan = [
        SubtaskPlan("a", "a", {"": [Waypoint((x + 0.05, y, z, p), GRIP_OPEN, 4.0)]}),
        SubtaskPlan("b", "b", {"": [Waypoint((x, y, z, p), GRIP_CLOSE, 4.0, steady=steady)]}),
    ]
    op_cfg = dict(make_cfg()["sim"]["operator"], wobble_rad=wobble_rad, pause_s=[0.1, 0.1], retries=retries)
    op_cfg.update(op)
    rng = np.random.default_rng(seed)
    return ScriptedOperator(plan, {"": arm}, op_cfg, rng, {"": q0}, 0.001, missed=missed), q0


def _offsets_from(make_cfg, op, plain, q0, steps: int, pair: str = ""):
    """Per 1 ms step, the largest joint-target offset of `op`'s hand on `pair` from `plain`'s (the hand is a joint
    impedance: tau = k (q_ref + wobble - theta) + ..., so the torque difference over k), at a frozen leader
    state, and `op`'s (subtask index, that hand's phase)."""
    k = np.asarray(make_cfg()["sim"]["operator"]["stiffness"]["omx"][:4])
    offsets, phases = [], []
    for i in range(steps):
        t = i * 0.001
        theta = {p: q0.copy() for p in op.hands}
        w = {p: np.zeros(5) for p in op.hands}
        offsets.append((op.torque(t, theta, w)[pair][:4] - plain.torque(t, theta, w)[pair][:4]) / k)
        phases.append((op.subtask_index, op.hands[pair]._phase))
    return np.abs(np.stack(offsets)).max(1), phases


def test_operator_wobble_drives_free_open_moves_only_and_fades(make_cfg):
    """The wobble is the difference of the hand's torque from that of the same operator without it (the hand
    is a joint impedance: tau = k (q_ref + wobble - theta) + ...), at a frozen leader state."""
    plain, q0 = _two_move_operator(make_cfg, 0.0)
    wobbly, _ = _two_move_operator(make_cfg, 0.03)
    off, phases = _offsets_from(make_cfg, wobbly, plain, q0, 10_000)
    t = np.arange(len(off)) * 0.001
    first_move = np.array([s == 0 and ph == "move" for s, ph in phases])
    start = t[first_move][0]
    early = first_move & (t < start + 0.6 * 4.0)  # driven for the first 60 % of the move
    assert off[early].max() > 0.02  # a real wobble, of the configured spread
    assert off[early].max() < 0.2
    # It fades over the rest of the move (tau 0.3 s: 1.6 s is > 5 tau) and stays out of the closed-grip move.
    end_of_first = t[first_move][-1]
    assert off[(t > end_of_first - 0.05) & (t <= end_of_first)].max() < 0.01
    second = np.array([s == 1 for s, _ in phases]) & (t > end_of_first + 0.5)
    assert second.any() and off[second].max() < 0.005


def test_operator_carry_wobble_drives_only_the_closed_grip_move_and_fades(make_cfg):
    """sim.operator.wobble_carry_rad: the carry (the closed-grip move) wobbles, the open move does not (wobble_rad
    0); the offset fades before the carry's end; a negative spread is refused by name."""
    plain, q0 = _two_move_operator(make_cfg, 0.0)
    carry, _ = _two_move_operator(make_cfg, 0.0, wobble_carry_rad=0.02)
    off, phases = _offsets_from(make_cfg, carry, plain, q0, 10_000)
    t = np.arange(len(off)) * 0.001
    first = np.array([s == 0 for s, _ in phases])
    second = np.array([s == 1 and ph == "move" for s, ph in phases])
    assert off[first].max() < 1e-12
    start, end = t[second][0], t[second][-1]
    assert 0.01 < off[second & (t < start + 0.6 * 4.0)].max() < 0.15
    assert off[second & (t > end - 0.05)].max() < 0.01
    with pytest.raises(ValueError, match="wobble_carry_rad"):
        _two_move_operator(make_cfg, 0.0, wobble_carry_rad=-0.01)


def test_operator_steady_move_drives_no_wobble(make_cfg):
    """Waypoint.steady: the careful closed-grip move drives no carry wobble (the hand's offset stays the plain
    operator's), while the same move without the flag wobbles at the configured spread."""
    plain, q0 = _two_move_operator(make_cfg, 0.0)
    wobbly, _ = _two_move_operator(make_cfg, 0.0, wobble_carry_rad=0.02)
    steady, _ = _two_move_operator(make_cfg, 0.0, wobble_carry_rad=0.02, steady=True)
    off_wobbly, phases = _offsets_from(make_cfg, wobbly, plain, q0, 10_000)
    off_steady, _ = _offsets_from(make_cfg, steady, _two_move_operator(make_cfg, 0.0)[0], q0, 10_000)
    carry = np.array([s == 1 and ph == "move" for s, ph in phases])
    assert carry.any() and off_wobbly[carry].max() > 0.01
    assert off_steady.max() < 1e-12


def _hand_by_hand_operator(make_cfg, **op):
    """Two hands, "l" and "r": subtask a names only "l" (one 2 s move), subtask b only "r"; 1 s pauses."""
    from bihil.sim.operator import ScriptedOperator
    from bihil.sim.robot import OmxArm
    from bihil.sim.task import GRIP_OPEN, SubtaskPlan, Waypoint

    arm = OmxArm()
    x, y, z, p = arm.home_tcp
    move = [Waypoint((x + 0.05, y, z, p), GRIP_OPEN, 2.0)]
    plan = [SubtaskPlan("a", "a", {"l": move}), SubtaskPlan("b", "b", {"r": move})]
    op_cfg = dict(make_cfg()["sim"]["operator"], wobble_rad=0.0, pause_s=[1.0, 1.0], **op)
    arms, q0 = {"l": arm, "r": arm}, {"l": arm.q_home, "r": arm.q_home}
    return ScriptedOperator(plan, arms, op_cfg, np.random.default_rng(3), q0, 0.001), arm.q_home


def test_operator_idle_wobble_drives_only_the_hand_the_subtask_leaves_out(make_cfg):
    """sim.operator.wobble_idle_rad: a hand drifts while it holds its leader still with the gripper open and the
    coming subtask does not name it; the hand that is about to move holds still in the pause, and neither
    drifts while it moves (wobble_rad 0)."""
    steps = 10_000  # the frozen leader never converges: each move ends by the 3 s patience
    q0 = _hand_by_hand_operator(make_cfg)[1]
    off, phase = {}, {}
    for pair in ("l", "r"):
        idle, _ = _hand_by_hand_operator(make_cfg, wobble_idle_rad=0.02)
        off[pair], phase[pair] = _offsets_from(make_cfg, idle, _hand_by_hand_operator(make_cfg)[0], q0, steps, pair)
    sub = np.array([s for s, _ in phase["l"]])
    moving_l = np.flatnonzero([ph == "move" for _, ph in phase["l"]])
    moving_r = np.flatnonzero([ph == "move" for _, ph in phase["r"]])
    assert moving_l.size and moving_r.size and moving_l[-1] < moving_r[0] < steps - 500
    # "l" waits 1 s, then moves: still in the pause (named next), then its move.
    assert off["l"][: moving_l[0]].max() < 1e-9
    # "r" has no part in subtask a: it drifts through a's pause and a's move, at the configured spread ...
    assert 0.01 < off["r"][500 : moving_l[-1]].max() < 0.1
    # ... then holds still in b's pause (named next) and its drift fades (tau 0.3 s) before it moves.
    b_pause = np.flatnonzero((sub == 1) & (np.arange(steps) < moving_r[0]))
    assert b_pause.size > 900 and off["r"][b_pause[-100:]].max() < 0.005
    # "l", with no part in b, drifts from b's pause on.
    assert 0.01 < off["l"][b_pause[0] + 300 :].max() < 0.1
    with pytest.raises(ValueError, match="wobble_idle_rad"):
        _two_move_operator(make_cfg, 0.0, wobble_idle_rad=-0.01)


def test_operator_without_wobble_draws_nothing_extra(make_cfg):
    """wobble_rad = 0 leaves the operator's random stream alone: demonstrations stay what they were."""
    op, q0 = _two_move_operator(make_cfg, 0.0, seed=11)
    for i in range(12_000):  # pause, move a, 3 s patience at its waypoint, pause, move b
        op.torque(i * 0.001, {"": q0}, {"": np.zeros(5)})
    assert op.subtask_index == 1 and not op._pausing
    expected = np.random.default_rng(11)
    expected.uniform(0.1, 0.1, size=None), expected.uniform(0.1, 0.1, size=None)  # the two pauses, nothing else
    assert op.rng.bit_generator.state == expected.bit_generator.state


def test_saturate_is_np_clip_on_finite_torques():
    rng = np.random.default_rng(0)
    x = rng.normal(0.0, 3.0, size=(200, 10))
    hi = rng.uniform(0.5, 2.0, size=10)
    got = np.stack([saturate(row, -hi, hi) for row in x])
    assert np.array_equal(got, np.clip(x, -hi, hi))
    assert (got == hi).any() and (got == -hi).any()  # both limits were hit


def test_the_gl_backend_comes_from_the_config_when_the_environment_has_none():
    """MuJoCo picks its GL platform at first import: without MUJOCO_GL a headless run (`python flows/record.py`)
    used to get GLFW and fail. A fresh interpreter, so that mujoco is not imported yet."""
    import os
    import subprocess
    import sys

    code = (
        "import os, sys\n"
        "from bihil.sim.gl import select_gl_backend\n"
        "assert 'mujoco' not in sys.modules\n"
        "select_gl_backend({'render_backend': 'osmesa', 'software_gl_threads': 0})\n"
        "first = os.environ['MUJOCO_GL']\n"
        "import mujoco\n"
        "os.environ.pop('MUJOCO_GL')\n"
        "select_gl_backend({'render_backend': 'egl', 'software_gl_threads': 0})\n"
        "print(first, os.environ.get('MUJOCO_GL'), os.environ['LP_NUM_THREADS'])\n"
    )
    env = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "LP_NUM_THREADS")}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    # The config's backend before the import; once mujoco is imported, nothing is changed behind its back.
    assert out.stdout.split() == ["osmesa", "None", "0"]


def test_a_rendering_world_needs_no_mujoco_gl_in_the_environment(make_cfg):
    """`SimWorld` is the one place that picks the GL backend (recording and evaluation build one before they
    import mujoco): in a fresh interpreter without MUJOCO_GL it gets the config's backend and renders."""
    import json
    import os
    import subprocess
    import sys

    cfg = make_cfg()
    code = (
        "import json, os, sys\n"
        "from bihil.sim.episode import SimWorld\n"
        "assert 'mujoco' not in sys.modules\n"
        "cfg = json.loads(sys.stdin.read())\n"
        "w = SimWorld(cfg, cfg['task']['configurations'][0], 0, render=True)\n"
        "img = w.cameras.render(w.data)\n"
        "print(os.environ['MUJOCO_GL'], img.shape[0], img.shape[1], int(img.max()))\n"
        "w.close()\n"
    )
    env = {k: v for k, v in os.environ.items() if k != "MUJOCO_GL"}
    out = subprocess.run(
        [sys.executable, "-c", code], input=json.dumps(cfg), env=env, capture_output=True, text=True, timeout=300
    )
    assert out.returncode == 0, out.stderr
    backend, h, w, peak = out.stdout.split()[-4:]
    cam = cfg["sim"]["camera"]
    assert backend == cfg["sim"]["render_backend"]
    assert (int(h), int(w)) == (cam["height"], cam["width"] * len(cfg["task"]["cameras"]))
    assert int(peak) > 0  # something was drawn


def test_frames_rendered_after_the_loop_are_the_ones_rendered_in_it(make_cfg):
    """The recording renders its frames after the control loop, from the positions saved at each camera
    step. They must be the bytes the cameras gave inside the loop, frame for frame: one step late or early
    would show the moving arm elsewhere."""
    cfg = make_cfg("task.time_limit_s=3")
    seed = episode_seed(0, 0)
    after = run_episode(cfg, "t", "left", seed)
    inline = run_episode(cfg, "t", "left", seed, render_inline=True)
    np.testing.assert_array_equal(after.frame_t, inline.frame_t)
    for arm in ("leader", "follower"):
        np.testing.assert_array_equal(after.joints[arm]["position"], inline.joints[arm]["position"])
    for cam in cfg["task"]["cameras"]:
        frames, ref = after.frames[cam], inline.frames[cam]
        assert len(frames) == len(after.frame_t) == 300
        assert frames == ref
        # The check can fail: the pictures change from one camera step to the next while the arm moves.
        assert sum(a != b for a, b in zip(ref, ref[1:], strict=False)) >= 50


def _spans_of(op, q0, seconds: float = 40.0) -> list[tuple[str, float, float]]:
    """Drive the operator with the leader frozen at q0 (each move then ends at the patience timeout)."""
    for i in range(int(seconds / 0.001)):
        op.torque(i * 0.001, {"": q0}, {"": np.zeros(5)})
        if op.done:
            break
    return [(sp.name, sp.start_s, sp.end_s) for sp in op.spans]


def test_the_operator_tries_a_missed_subtask_again_and_only_that(make_cfg):
    asked: list[int] = []

    def missed_a_once(k: int) -> bool:
        asked.append(k)
        return k == 0 and asked.count(0) == 1

    plain, q0 = _two_move_operator(make_cfg, 0.0)
    once, _ = _two_move_operator(make_cfg, 0.0, retries=2, missed=missed_a_once)
    (a0, b0), (a1, b1) = _spans_of(plain, q0), _spans_of(once, q0)
    assert [a1[0], b1[0]] == ["a", "b"] and once.done
    # Subtask a's moves ran twice (one annotated segment covers both attempts), b's once: a second "missed"
    # answer of False ends the retries although one more was allowed.
    assert [name for name, _ in once.retried] == ["a"]
    attempt = a0[2] - a0[1] - 0.1  # a's moves without the pause before them
    assert a1[2] - a1[1] == pytest.approx(a0[2] - a0[1] + attempt, abs=0.01)
    assert b1[2] - b1[1] == pytest.approx(b0[2] - b0[1], abs=0.01)
    assert asked == [0, 0, 1]
    # Without retries the checks are never asked, and retries need them.
    never, _ = _two_move_operator(make_cfg, 0.0, missed=lambda k: pytest.fail("asked"))
    assert _spans_of(never, q0) == [(a0[0], a0[1], a0[2]), (b0[0], b0[1], b0[2])]
    with pytest.raises(ValueError, match="needs the subtask checks"):
        _two_move_operator(make_cfg, 0.0, retries=1)


def test_a_fumbled_first_try_is_followed_by_the_planned_retry(make_cfg):
    """sim.operator.fumble_prob: the first try of a subtask with a fumble plan runs that plan (here a 1 s move
    instead of a's 4 s one), the check then sees a miss and the retry runs the subtask's own plan; subtasks
    without a fumble plan and the retry itself are never fumbled."""
    from bihil.sim.robot import OmxArm
    from bihil.sim.task import GRIP_OPEN, Waypoint

    x, y, z, p = OmxArm().home_tcp
    asked: list[int] = []

    def missed_first(k: int) -> bool:  # what the check sees: a's first try missed, everything else worked
        asked.append(k)
        return k == 0 and asked.count(0) == 1

    plain, q0 = _two_move_operator(make_cfg, 0.0)
    fumbler, _ = _two_move_operator(make_cfg, 0.0, retries=1, missed=missed_first, fumble_prob=1.0)
    fumbler.plan[0].fumble = {"": [Waypoint((x + 0.02, y, z, p), GRIP_OPEN, 1.0)]}
    (a0, b0), (a1, b1) = _spans_of(plain, q0), _spans_of(fumbler, q0)
    assert [name for name, _ in fumbler.fumbled] == ["a"] and [name for name, _ in fumbler.retried] == ["a"]
    # One segment over both tries: the fumble's 1 s move + the 3 s patience, then a's own moves as planned.
    assert a1[2] - a1[1] == pytest.approx(a0[2] - a0[1] + 1.0 + 3.0, abs=0.01)
    assert b1[2] - b1[1] == pytest.approx(b0[2] - b0[1], abs=0.01)
    # The fumbled try, from its start to the retry's, is the span the low level must not learn.
    ((fumble_t, retry_t),) = [(fumbler.fumbled[0][1], fumbler.retried[0][1])]
    assert fumbler.excluded_spans(100.0) == [(fumble_t, retry_t)]
    assert retry_t - fumble_t == pytest.approx(1.0 + 3.0, abs=0.01)
    assert plain.excluded_spans(100.0) == []
    with pytest.raises(ValueError, match="needs sim.operator.retries >= 1"):
        _two_move_operator(make_cfg, 0.0, fumble_prob=0.5)
    with pytest.raises(ValueError, match="a probability"):
        _two_move_operator(make_cfg, 0.0, retries=1, missed=missed_first, fumble_prob=1.5)


def test_a_balls_demonstration_that_fumbles_every_pick_recovers_each(make_cfg):
    """Each pick's first try shuts the fingers above the ball (on nothing), the check sees the ball still on
    the table, and the retry picks it: the demonstration still succeeds, one segment per subtask."""
    cfg = make_cfg("sim.operator.retries=1", "sim.operator.fumble_prob=1.0")
    r = run_episode(cfg, "t", "left", episode_seed(0, 1), render=False)
    picks = [s["name"] for s in cfg["task"]["subtasks"] if s["name"].startswith("pick_")]
    assert [name for name, _ in r.fumbled] == picks
    assert [name for name, _ in r.retried] == picks  # every fumble missed, and only the fumbles were retried
    assert r.success and [s.name for s in r.spans] == [s["name"] for s in cfg["task"]["subtasks"]]
    # Each fumbled try is an excluded span, from its start to its retry's, inside its pick's segment; the
    # recording carries them (`excluded_s`) for the low level's targets.
    assert r.excluded_s == [(t0, t1) for (_, t0), (_, t1) in zip(r.fumbled, r.retried, strict=True)]
    seg = {s.name: (s.start_s, s.end_s) for s in r.spans}
    for (name, _), (a, b) in zip(r.fumbled, r.excluded_s, strict=True):
        assert seg[name][0] <= a < b < seg[name][1]
    from bihil.record.recorder import to_recording

    meta = to_recording(cfg, r, "key").metadata
    assert meta["excluded_s"] == [[round(a, 3), round(b, 3)] for a, b in r.excluded_s]
    with pytest.raises(ValueError, match="fumble_rise_m"):
        run_episode(
            make_cfg("sim.operator.retries=1", "sim.operator.fumble_prob=1.0", "sim.operator.fumble_rise_m=0.2"),
            "t",
            "left",
            episode_seed(0, 1),
            render=False,
        )


def test_retries_leave_a_demonstration_without_a_miss_as_it_was(make_cfg):
    seed = episode_seed(0, 1)
    plain = run_episode(make_cfg(), "t", "left", seed, render=False)
    ready = run_episode(make_cfg("sim.operator.retries=1"), "t", "left", seed, render=False)
    assert plain.success and ready.retried == []
    for arm in ("leader", "follower"):
        for q in ("position", "velocity", "effort"):
            np.testing.assert_array_equal(plain.joints[arm][q], ready.joints[arm][q])
    assert [(s.name, s.end_s) for s in plain.spans] == [(s.name, s.end_s) for s in ready.spans]


# --- two pairs ---------------------------------------------------------------------------------------
def _two_pair_cfg(make_cfg) -> dict:
    """The test-only task of tests/two_pair_task.py: two arm pairs, one hand each."""
    cfg = make_cfg()
    cfg["task"] = dict(
        cfg["task"],
        name="two_pairs",
        sim_module="two_pair_task",
        cameras=[],
        configurations=["one"],
        scene={},
        time_limit_s=15.0,
        subtasks=[
            {"name": "reach_left", "instruction": "reach with the left arm"},
            {"name": "reach_both", "instruction": "reach with both arms"},
        ],
    )
    return cfg


@pytest.fixture(scope="module")
def two_pair_demo(tmp_path_factory):
    from bihil.config import compose_config, to_dict

    cfg = to_dict(compose_config(["profile=test", f"paths.raw_dir={tmp_path_factory.mktemp('raw')}"]))
    cfg = _two_pair_cfg(lambda: cfg)
    return cfg, run_episode(cfg, "two_pairs_000", "one", 5, render=False, diagnostics=True)


def test_two_pairs_each_have_a_controller_a_hand_and_a_base_pose(two_pair_demo):
    """Each pair's follower follows its own leader; the right pair's base is turned half round, so its world
    targets (the checks look at the TCP in the world) are reached only through world_to_base; the right hand
    holds while only the left one is named."""
    _, r = two_pair_demo
    assert r.success, (r.completed, r.failure)
    assert list(r.joints) == ["left/leader", "left/follower", "right/leader", "right/follower"]
    assert r.joint_names["right/follower"] == [
        f"right/follower/{j}" for j in ("joint1", "joint2", "joint3", "joint4", "gripper")
    ]
    left_span, both_span = r.spans
    in_left = (r.t >= left_span.start_s) & (r.t < left_span.end_s)
    right_q = r.joints["right/follower"]["position"][:, :4]
    left_q = r.joints["left/follower"]["position"][:, :4]
    assert np.ptp(left_q[in_left], axis=0).max() > 0.2  # the left arm moved ...
    # ... the right one held (measured 4.5 mrad: the start, as its hand's impedance takes the arm's weight)
    assert np.ptp(right_q[in_left], axis=0).max() < 0.01
    in_both = (r.t >= both_span.start_s) & (r.t <= both_span.end_s)
    assert np.ptp(right_q[in_both], axis=0).max() > 0.2 and np.ptp(left_q[in_both], axis=0).max() > 0.05
    for p in ("left", "right"):
        err = r.joints[f"{p}/leader"]["position"][:, :4] - r.joints[f"{p}/follower"]["position"][:, :4]
        assert np.sqrt(np.mean(err**2)) < 2e-3  # each pair's own bilateral controller
        assert np.abs(r.true_contact_torque[p]).max() < 1e-9  # nothing touched (the floor is out of reach)


def test_two_pairs_record_one_topic_per_arm(two_pair_demo, tmp_path):
    from mcap.reader import make_reader

    from bihil.record.reader import read_episode_mcap
    from bihil.record.recorder import to_recording
    from bihil.record.writer import write_episode_mcap

    cfg, r = two_pair_demo
    path = tmp_path / "two_pairs_000.mcap"
    write_episode_mcap(path, to_recording(cfg, r, "0" * 16))
    with open(path, "rb") as f:
        topics = sorted(c.topic for c in make_reader(f).get_summary().channels.values())
    assert topics == [f"/{a}/joint_states" for a in ("left/follower", "left/leader", "right/follower", "right/leader")]
    back = read_episode_mcap(path)
    assert back.metadata["arms"] == list(r.joints) == list(back.joints)
    assert back.metadata["joint_names"] == r.joint_names
    np.testing.assert_array_equal(back.joints["right/follower"]["effort"], r.joints["right/follower"]["effort"])


def test_world_to_base_inverts_base_to_world():
    from bihil.sim.robot import OmxArm
    from bihil.sim.task import ArmPair, base_to_world, quat_multiply, world_to_base, world_to_base_quat

    half = math.sqrt(0.5)
    pair = ArmPair("right", "right/leader/", "right/follower/", OmxArm(), (0.1, -0.3, 0.05), (half, 0.0, 0.0, half))
    p = np.array([[0.4, 0.2, 0.1], [0.0, 0.0, 0.0]])
    b = world_to_base(pair, p)
    np.testing.assert_allclose(base_to_world(pair, b), p, atol=1e-12)
    # 90 degrees about z: the world's +x is the base's -y
    np.testing.assert_allclose(world_to_base(pair, np.array([1.1, -0.3, 0.05])), [0.0, -1.0, 0.0], atol=1e-12)
    q = world_to_base_quat(pair, pair.base_quat)  # the base's own orientation is the identity in its frame
    np.testing.assert_allclose(q, [1.0, 0.0, 0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(quat_multiply(pair.base_quat, q), pair.base_quat, atol=1e-12)


def test_the_operator_refuses_a_plan_for_a_pair_the_world_lacks(make_cfg):
    from bihil.sim.operator import ScriptedOperator
    from bihil.sim.robot import OmxArm
    from bihil.sim.task import GRIP_OPEN, SubtaskPlan, Waypoint

    arm = OmxArm()
    plan = [SubtaskPlan("a", "a", {"middle": [Waypoint(arm.home_tcp, GRIP_OPEN, 1.0)]})]
    with pytest.raises(ValueError, match="names hands \\['middle'\\]"):
        ScriptedOperator(
            plan, {"": arm}, make_cfg()["sim"]["operator"], np.random.default_rng(0), {"": arm.q_home}, 1e-3
        )


def test_the_omx_file_and_the_kinematics_model_agree_on_limits():
    """assets/omx.xml is the arm; ArmSpec holds the closed-form kinematics' copy of its limits."""
    from bihil.sim.robot import OmxArm

    arm = OmxArm()
    model = arm.mjcf_spec().compile()
    for j, name in enumerate(arm.joints):
        np.testing.assert_array_equal(model.joint(name).range, arm.spec.ranges[j])
        np.testing.assert_array_equal(model.actuator(name).ctrlrange, [-arm.torque_limits[j], arm.torque_limits[j]])
    np.testing.assert_allclose(model.site("tcp").pos, [0, 0, arm.spec.tcp_offset])
    assert 2 * model.geom("pad_l").size[2] == pytest.approx(arm.spec.pad_length)


def test_hands_named_together_start_together_and_the_subtask_waits_for_the_slower(make_cfg):
    """Two hands on one clock, leaders frozen: in subtask `a` only the left hand moves (1 s); in `b` both start at
    the same step, the left for 1 s and the right for 3 s, and `b` ends only once the right one is through."""
    from bihil.sim.operator import ScriptedOperator
    from bihil.sim.robot import OmxArm
    from bihil.sim.task import GRIP_OPEN, SubtaskPlan, Waypoint

    arm = OmxArm()
    x, y, z, p = arm.home_tcp
    plan = [
        SubtaskPlan("a", "a", {"left": [Waypoint((x + 0.04, y, z, p), GRIP_OPEN, 1.0)]}),
        SubtaskPlan(
            "b",
            "b",
            {
                "left": [Waypoint((x, y, z, p), GRIP_OPEN, 1.0)],
                "right": [Waypoint((x, y + 0.05, z, p), GRIP_OPEN, 3.0)],
            },
        ),
    ]
    op_cfg = dict(make_cfg()["sim"]["operator"], wobble_rad=0.0, pause_s=[0.2, 0.2], converge_timeout_s=0.5)
    q0 = {"left": arm.q_home, "right": arm.q_home}
    op = ScriptedOperator(plan, {"left": arm, "right": arm}, op_cfg, np.random.default_rng(0), q0, 1e-3)
    zero = {"left": np.zeros(5), "right": np.zeros(5)}
    moving: dict[str, list[float]] = {"left": [], "right": []}
    right_tau = []
    for i in range(12_000):
        t = i * 1e-3
        tau = op.torque(t, q0, zero)
        right_tau.append(tau["right"])
        for side, hand in op.hands.items():
            if hand._phase == "move":
                moving[side].append(t)
        if op.done:
            break
    assert op.done and [s.name for s in op.spans] == ["a", "b"]
    a, b = op.spans
    right_in_a = np.array(right_tau)[: int(a.end_s / 1e-3)]
    assert np.ptp(right_in_a, axis=0).max() == 0.0  # the right hand held still: it is not named in `a`
    left_b = [t for t in moving["left"] if t > a.end_s]
    assert moving["right"][0] == pytest.approx(left_b[0])  # together, after the one pause
    assert left_b[-1] < moving["right"][-1] - 1.5  # the left was through long before the right ...
    assert b.end_s >= moving["right"][-1]  # ... and the subtask waited for the right
