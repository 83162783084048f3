"""The ALPHA-alpha arm (bihil/sim/alpha.py, assets/alpha.xml) and the bimanual base world (bihil/sim/bimanual.py):
kinematics against MuJoCo, IK reach and accuracy over the workspace, the world's frames and cameras, and
4-channel bilateral control at 1 kHz on both pairs with the project's controller and gains."""

from __future__ import annotations

import math
import time

import mujoco
import numpy as np
import pytest

from bihil.sim.alpha import AlphaArm, quat_to_mat, rotation_error, slerp, tool_quat
from bihil.sim.bimanual import CAMERAS, LEADER_GROUP, PAIRS, BimanualWorld, build_world
from bihil.sim.controller import BilateralController, Gains
from bihil.sim.episode import ModelTorque, arm_index, contact_joint_torque, mirrored_dofs
from bihil.sim.kinematics import UnreachableError
from bihil.sim.operator import min_jerk
from bihil.sim.robot import ArmModel
from bihil.sim.task import base_to_world, world_to_base

CAMERA_CFG = {"width": 64, "height": 48}


@pytest.fixture(scope="module")
def arm() -> AlphaArm:
    return AlphaArm()


def _rot_angle(q_a: np.ndarray, q_b: np.ndarray) -> np.ndarray:
    return np.linalg.norm(rotation_error(quat_to_mat(q_a), quat_to_mat(q_b)), axis=-1)


# --- the arm file and its kinematics ---------------------------------------------------------------------------


def test_alpha_conforms_to_the_arm_model_protocol(arm):
    assert isinstance(arm, ArmModel)
    assert arm.joints == ("joint1", "joint2", "joint3", "joint4", "joint5", "joint6", "gripper")
    assert arm.pose_dim == 7 and len(arm.q_home) == 7
    # XM540 (10 N m) at the shoulder and elbow, XM430 (4.1 N m) at the wrist, 10 N at the fingers.
    assert arm.torque_limits.tolist() == [10.0, 10.0, 10.0, 4.1, 4.1, 4.1, 10.0]
    assert 0 < arm.grip_open < arm.joint_ranges[-1, 1]
    assert arm.pad_half_size.tolist() == [0.010, 0.003, 0.020]


def test_the_mjcf_uses_default_classes_and_torque_motors(arm):
    spec = arm.mjcf_spec()
    text = arm.mjcf_file.read_text()
    for cls in ("xm540", "xm430", "finger", "visual", "collision", "pad"):
        assert f'class="{cls}"' in text
    model = spec.compile()
    assert model.nu == 7 and all(model.actuator_trntype[i] == mujoco.mjtTrn.mjTRN_JOINT for i in range(model.nu))
    assert np.all(model.actuator_gainprm[:, 0] == 1) and np.all(model.actuator_biastype == 0)  # plain motors
    assert np.all(model.dof_armature > 0) and np.all(model.dof_damping > 0)
    pads = [model.geom(n) for n in ("pad_l", "pad_r")]
    assert all(int(p.condim[0]) == 4 and p.friction[0] >= 1.5 for p in pads)
    visual = model.geom_group == 2
    assert np.all(model.geom_contype[visual & (model.geom_condim != 4)] == 0)  # visual geoms touch nothing
    # Reach: shoulder axis to the tcp, stretched straight up.
    stretched = arm.fk(np.zeros(6))
    shoulder_z = sum(arm.chain.body_pos[i][2] for i in range(2))
    assert 0.45 <= stretched[2] - shoulder_z <= 0.55


def test_fk_and_jacobian_match_mujoco(arm):
    model = arm.mjcf_spec().compile()
    data = mujoco.MjData(model)
    rng = np.random.default_rng(0)
    for _ in range(20):
        q = rng.uniform(arm.chain.lower, arm.chain.upper)
        data.qpos[:6] = q
        mujoco.mj_forward(model, data)
        pose = arm.fk(q)
        mq = np.zeros(4)
        mujoco.mju_mat2Quat(mq, data.site("tcp").xmat)
        assert np.allclose(pose[:3], data.site("tcp").xpos, atol=1e-12)
        assert _rot_angle(pose[3:], mq) < 1e-9
        jp, jr = np.zeros((3, model.nv)), np.zeros((3, model.nv))
        mujoco.mj_jacSite(model, data, jp, jr, model.site("tcp").id)
        assert np.allclose(arm.jacobian(q), np.vstack([jp, jr])[:, :6], atol=1e-12)


def _workspace_grid() -> tuple[np.ndarray, np.ndarray]:
    """Top-down grasps (four yaws) and 30-degree tilted approaches over the table in front of one base:
    forward 0.10-0.46 m, sideways +-0.24 m, TCP height 0.02-0.20 m. Returns the poses and their radius."""
    poses = []
    for x in np.linspace(0.10, 0.46, 7):
        for y in np.linspace(-0.24, 0.24, 5):
            for z in np.linspace(0.02, 0.20, 4):
                for yaw in np.linspace(-math.pi / 2, math.pi / 2, 4, endpoint=False):
                    opening = [math.cos(yaw), math.sin(yaw), 0.0]
                    poses.append([x, y, z, *tool_quat([0.0, 0.0, -1.0], opening)])
                tilt = [math.sin(math.radians(30)), 0.0, -math.cos(math.radians(30))]  # leaning forward
                poses.append([x, y, z, *tool_quat(tilt, [0.0, 1.0, 0.0])])
    poses = np.array(poses)
    return poses, np.hypot(poses[:, 0], poses[:, 1])


def test_ik_reaches_the_table_workspace_accurately(arm):
    """Every pose IK returns is within 1 mm and 0.01 rad (it converges to 1e-5 m / 1e-4 rad); the table's
    middle band (0.18-0.35 m from the base, TCP up to 0.15 m: where the tasks work) is reachable in every
    orientation of the grid. Closer in, the tilted approach needs the elbow past its 2.6 rad limit; farther out
    or higher, a top-down grasp puts the wrist centre beyond the 0.40 m of upper arm and forearm (at table height
    at about 0.38 m, at 0.20 m height already at 0.34 m)."""
    poses, radius = _workspace_grid()
    t0 = time.perf_counter()
    res = arm.solve(poses)
    cost = time.perf_counter() - t0
    reached = res.ok
    got = arm.fk(res.q[reached])
    assert np.linalg.norm(got[:, :3] - poses[reached, :3], axis=-1).max() < 1e-3
    assert _rot_angle(got[:, 3:], poses[reached, 3:]).max() < 0.01
    assert np.all(res.q >= arm.chain.lower) and np.all(res.q <= arm.chain.upper)
    middle = (radius >= 0.18) & (radius <= 0.35) & (poses[:, 2] <= 0.15)
    print(
        f"\nIK grid: {reached.mean():.1%} of {len(poses)} poses reachable, {reached[middle].mean():.1%} of the "
        f"{middle.sum()} at 0.18-0.35 m, z <= 0.15 m; {cost / len(poses) * 1e3:.2f} ms a pose (cold, batch)"
    )
    assert reached[middle].mean() == 1.0
    assert not reached[radius > 0.55].any()  # beyond the arm's reach
    with pytest.raises(UnreachableError, match="out of reach"):
        arm.ik(poses[~reached][:3])


def test_ik_follows_a_path_smoothly_and_refuses_the_unreachable(arm):
    start = arm.fk(arm.q_home)
    goal = np.array([0.30, 0.12, 0.03, *tool_quat([0, 0, -1], [0.3, 1.0, 0.0])])
    s = min_jerk(np.linspace(0.0, 1.0, 1500))
    path = arm.interpolate(start, goal, s)
    t0 = time.perf_counter()
    q = arm.ik(path, arm.q_home)
    cost = time.perf_counter() - t0
    got = arm.fk(q)
    print(f"\nIK path of 1500 poses: {cost * 1e3:.0f} ms ({cost / len(path) * 1e6:.0f} us a pose)")
    assert np.linalg.norm(got[:, :3] - path[:, :3], axis=-1).max() < 1e-4
    assert _rot_angle(got[:, 3:], path[:, 3:]).max() < 1e-3
    assert np.abs(np.diff(q, axis=0)).max() < 0.01  # no branch switch: at most 10 mrad per 1 ms sample
    assert np.allclose(q[0], arm.q_home[:6], atol=1e-3)
    with pytest.raises(UnreachableError, match="out of reach"):
        arm.ik(np.array([0.7, 0.0, 0.1, 1.0, 0.0, 0.0, 0.0]))
    with pytest.raises(ValueError, match="7 entries"):
        arm.ik(np.zeros(4))


def test_symmetric_grasp_keeps_the_wrist_roll_within_a_quarter_turn(arm):
    """Whatever the fingers' closing direction, the chosen grasp (the pose or its half-turned twin) is reachable
    from home with the wrist roll at most a quarter turn (and the arm's own yaw) from home's."""
    home = arm.q_home[:6]
    for yaw in np.linspace(-math.pi, math.pi, 13):
        pose = _down(0.25, 0.05, 0.08, yaw)
        chosen = arm.symmetric_grasp(pose)
        assert np.allclose(chosen[:3], pose[:3])
        # The same grasp: the fingers' axis (tool z) is the same, the closing line (tool y) the same up to sign.
        r_p, r_c = quat_to_mat(pose[3:]), quat_to_mat(chosen[3:])
        assert np.allclose(r_p[:, 2], r_c[:, 2]) and abs(r_p[:, 1] @ r_c[:, 1]) == pytest.approx(1.0)
        q = arm.ik(chosen, home)
        assert abs(q[5] - home[5]) <= math.pi / 2 + abs(q[0] - home[0]) + 1e-6


def test_interpolate_is_a_line_and_a_slerp(arm):
    a = np.array([0.2, 0.0, 0.1, *tool_quat([0, 0, -1], [0, 1, 0])])
    b = np.array([0.3, 0.1, 0.2, *tool_quat([0, 0, -1], [1, 0, 0])])
    out = arm.interpolate(a, b, np.array([0.0, 0.5, 1.0]))
    assert np.allclose(out[0], a) and np.allclose(out[2, :3], b[:3])
    assert _rot_angle(out[2, 3:], b[3:]) < 1e-9
    assert np.allclose(out[1, :3], (a[:3] + b[:3]) / 2)
    # Halfway in angle: 45 degrees of the 90-degree turn about the vertical.
    assert _rot_angle(out[1, 3:], a[3:]) == pytest.approx(math.pi / 4, abs=1e-9)
    q = slerp(a[3:], -b[3:], np.array([1.0]))[0]  # -q is the same rotation: the short way
    assert _rot_angle(q, b[3:]) < 1e-9


# --- the bimanual world ------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def world():
    scene = build_world(BimanualWorld(), CAMERA_CFG)
    model = scene.spec.compile()
    return scene, model


def _at_home(scene, model) -> mujoco.MjData:
    data = mujoco.MjData(model)
    for pair in scene.pairs.values():
        for prefix in (pair.leader, pair.follower):
            data.qpos[arm_index(model, prefix, pair.arm.joints).qpos] = pair.arm.q_home
    mujoco.mj_forward(model, data)
    return data


def test_world_has_two_pairs_four_cameras_and_real_base_frames(world, arm):
    scene, model = world
    assert list(scene.pairs) == list(PAIRS) and scene.cameras == CAMERAS
    for cam in CAMERAS.values():
        model.camera(cam)  # raises if missing
    assert model.ncam == 4  # the leaders' wrist cameras are gone
    data = _at_home(scene, model)
    rng = np.random.default_rng(2)
    for pair in scene.pairs.values():
        base = data.body(pair.follower + "base")
        assert np.allclose(base.xpos, pair.base_pos) and np.allclose(base.xquat, pair.base_quat)
        # The arm's base-frame FK, mapped to the world with the pair's base pose, is where MuJoCo puts the tcp.
        q = rng.uniform(arm.chain.lower, arm.chain.upper)
        data.qpos[arm_index(model, pair.follower, arm.joints).qpos[:6]] = q
        mujoco.mj_kinematics(model, data)
        tcp = data.site(pair.follower + "tcp").xpos
        assert np.allclose(base_to_world(pair, arm.fk(q)[:3]), tcp, atol=1e-9)
        assert np.allclose(world_to_base(pair, tcp), arm.fk(q)[:3], atol=1e-9)
    # Facing each other: each base's forward axis points at the other base; the centre is 0.30 m ahead of both.
    for pair in scene.pairs.values():
        assert np.allclose(world_to_base(pair, [0.0, 0.0, 0.0]), [BimanualWorld().base_y, 0.0, 0.0], atol=1e-12)


def test_leaders_touch_nothing_and_no_camera_draws_them(world):
    scene, model = world
    for pair in scene.pairs.values():
        geoms = [g for g in range(model.ngeom) if model.body(model.geom_bodyid[g]).name.startswith(pair.leader)]
        assert geoms
        assert all(model.geom_contype[g] == 0 and model.geom_conaffinity[g] == 0 for g in geoms)
        assert all(model.geom_group[g] == LEADER_GROUP for g in geoms)
    assert not mujoco.MjvOption().geomgroup[LEADER_GROUP]
    data = _at_home(scene, model)
    assert data.ncon == 0  # at home nothing touches: arms above the table


def test_followers_touch_objects_and_each_other_but_not_themselves(world):
    scene, model = world

    def collide(a: int, b: int) -> bool:
        return bool(
            (model.geom_contype[a] & model.geom_conaffinity[b]) or (model.geom_contype[b] & model.geom_conaffinity[a])
        )

    def geoms(prefix: str) -> list[int]:
        bodies = [g for g in range(model.ngeom) if model.body(model.geom_bodyid[g]).name.startswith(prefix)]
        return [g for g in bodies if model.geom_contype[g] or model.geom_conaffinity[g]]

    left, right, table = geoms("left/follower/"), geoms("right/follower/"), model.geom("table").id
    assert left and right
    assert all(collide(g, table) for g in left + right)
    assert all(collide(a, b) for a in left for b in right)
    assert not any(collide(a, b) for a in left for b in left)
    pads = [model.geom(f"left/follower/pad_{s}").id for s in "lr"]
    assert set(pads) <= set(left)  # the pads are collision geoms ...
    assert all(model.geom_group[g] == 2 for g in pads)  # ... that the cameras show


def test_a_missing_or_broken_arm_file_is_named(tmp_path):
    with pytest.raises(FileNotFoundError, match="missing.xml"):
        AlphaArm(mjcf_file=tmp_path / "missing.xml").mjcf_spec()
    bad = tmp_path / "bad.xml"
    text = AlphaArm().mjcf_file.read_text().replace('<site name="tcp"', '<site name="tool"')
    bad.write_text(text)
    with pytest.raises(ValueError, match="bad.xml: the arm has no site named 'tcp'"):
        AlphaArm(mjcf_file=bad).fk(np.zeros(6))


def test_world_fields_come_from_the_scene_config_and_unknown_ones_pass_through():
    w, rest = BimanualWorld.take({"base_y": 0.32, "side_camera_pos": [-0.5, 0.0, 0.3], "cup_height": 0.07})
    assert w.base_y == 0.32 and w.side_camera_pos == (-0.5, 0.0, 0.3) and rest == {"cup_height": 0.07}
    scene = build_world(w, CAMERA_CFG)
    assert scene.pairs["left"].base_pos == (0.0, 0.32, 0.0)
    assert scene.facts["world"]["base_y"] == 0.32


def test_cameras_see_the_table_centre(world):
    """A red marker at the table centre shows in the top and side cameras; the wrist cameras render."""
    scene, _ = world
    spec = build_world(BimanualWorld(), {"width": 128, "height": 96}).spec
    spec.worldbody.add_geom(
        type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.03, 0.03, 0.03], pos=[0, 0, 0.03], rgba=[1, 0, 0, 1]
    )
    model = spec.compile()
    data = _at_home(scene, model)
    renderer = mujoco.Renderer(model, 96, 128)
    for rec, cam in CAMERAS.items():
        renderer.update_scene(data, camera=cam)
        img = renderer.render().astype(int)
        red = (img[..., 0] > img[..., 1] + 60) & (img[..., 0] > img[..., 2] + 60)
        assert img.max() > 0
        if rec in ("top", "side"):
            assert red.sum() > 20, rec
    renderer.close()


# --- bilateral control on both pairs -----------------------------------------------------------------------------

# The test's hand: a joint impedance on each leader toward IK targets (the scripted operator's hand, without its
# state machine), with the config's gains for this arm (sim.operator.stiffness/damping.alpha); the gripper
# squeezed shut with GRIP_SQUEEZE [N].
GRIP_SQUEEZE = 3.0
FREE_S = 2.4  # both arms move freely, then each presses its closed fingertips onto the table


def _down(x: float, y: float, z: float, yaw: float = 0.0) -> np.ndarray:
    return np.array([x, y, z, *tool_quat([0.0, 0.0, -1.0], [math.cos(yaw), math.sin(yaw), 0.0])])


def _plan(x: float, y: float) -> list[tuple[np.ndarray, float]]:
    """(base-frame target, seconds): two free moves, then down onto the table at (x, y) and a varying press
    (the fingertips are 0.02 m below the tcp: they touch at tcp z = 0.02). The hand slows down before the table,
    as a person does: coming down at 0.1 m/s instead, the impact's 10 ms spike (3 N m at the shoulder) is what
    the RFOB, low-passed at 200 rad/s, misses, and its relative error over the press doubles (0.16-0.19)."""
    return [
        (_down(0.28, 0.10, 0.10), 1.2),
        (_down(0.22, -0.08, 0.16, 0.6), 1.2),
        (_down(x, y, 0.05), 0.8),
        (_down(x, y, 0.024), 0.5),
        (_down(x, y, 0.005), 0.5),
        (_down(x, y, -0.01), 0.5),
        (_down(x, y, 0.012), 0.5),
        (_down(x, y, -0.005), 0.5),
    ]


@pytest.fixture(scope="module")
def bilateral(arm):
    """Both pairs under the project's BilateralController at 1 kHz with the config's gains (sim.controller of
    the test profile), each leader moved by the hand, the two arms at different spots. Per pair: the observers'
    position and reaction torque of [leader | follower] and the follower's true contact torque, per step."""
    from bihil.config import compose_config, to_dict

    sim = to_dict(compose_config(["profile=test"]))["sim"]
    c = sim["controller"]
    hand_k = np.array(sim["operator"]["stiffness"]["alpha"])
    hand_d = np.array(sim["operator"]["damping"]["alpha"])
    gains = Gains(c["kp"], c["kd"], c["kf"], c["g_dob"], c["g_vel"])
    dt = float(sim["timestep"])
    scene = build_world(BimanualWorld(), CAMERA_CFG)
    model = scene.spec.compile()
    model.opt.timestep = dt
    data = _at_home(scene, model)
    full_m = np.zeros((model.nv, model.nv))
    mujoco.mj_fullM(model, data, full_m)
    spots = {"left": (0.25, 0.0), "right": (0.22, 0.06)}
    n = int(sum(d for _, d in _plan(0, 0)) / dt)
    pairs = {}
    for name, pair in scene.pairs.items():
        li, fi = arm_index(model, pair.leader, arm.joints), arm_index(model, pair.follower, arm.joints)
        refs, pose, q = [], arm.fk(arm.q_home), arm.q_home
        for goal, seconds in _plan(*spots[name]):
            path = arm.interpolate(pose, goal, min_jerk(np.linspace(0.0, 1.0, int(round(seconds / dt)))))
            refs.append(arm.ik(path, q))
            q, pose = refs[-1][-1], goal
        q_ref = np.vstack(refs)
        mirror = mirrored_dofs(model, int(fi.dof[-1]))
        pairs[name] = {
            "qpos": np.concatenate([li.qpos, fi.qpos]),
            "act": np.concatenate([li.act, fi.act]),
            "leader_dof": li.dof,
            "ctrl": BilateralController(
                arm.q_home, arm.q_home, np.diag(full_m)[fi.dof].copy(), gains, dt, arm.torque_limits
            ),
            "model": ModelTorque(model, np.concatenate([li.dof, fi.dof]), float(c["friction_model_scale"])),
            "q_ref": q_ref,
            "dq_ref": np.gradient(q_ref, dt, axis=0),
            "truth": (np.append(fi.dof, mirror), np.vstack([np.eye(7), np.eye(7)[[-1] * len(mirror)]])),
            "theta": np.zeros((n, 14)),
            "tau": np.zeros((n, 14)),
            "sat": np.zeros((n, 14), bool),
            "true": np.zeros((n, 7)),
        }
    for k in range(n):
        for p in pairs.values():
            ctrl = p["ctrl"]
            theta = data.qpos[p["qpos"]]
            data.ctrl[p["act"]] = tau = ctrl.step(theta, p["model"](data.qfrc_bias, ctrl.obs.w))
            w = ctrl.obs.w
            hand = np.empty(7)
            hand[:6] = hand_k[:6] * (p["q_ref"][k] - theta[:6]) + hand_d[:6] * (p["dq_ref"][k] - w[:6])
            hand[6] = -GRIP_SQUEEZE - hand_d[6] * w[6]
            data.qfrc_applied[p["leader_dof"]] = hand
            p["theta"][k], p["tau"][k] = ctrl.obs.theta, ctrl.obs.tau_reac
            p["sat"][k] = np.abs(tau) >= ctrl.tau_limit
        mujoco.mj_step(model, data)
        for p in pairs.values():
            dofs, fold = p["truth"]
            p["true"][k] = contact_joint_torque(model, data, dofs) @ fold
    return pairs, dt


@pytest.mark.parametrize("pair", PAIRS)
def test_follower_tracks_its_leader_in_free_motion(bilateral, pair):
    p, dt = bilateral[0][pair], bilateral[1]
    free = np.abs(p["true"]).max(axis=1) < 1e-9
    assert free[: int(FREE_S / dt)].all()  # the free moves touch nothing (the arms stay apart)
    err = p["theta"][free, :6] - p["theta"][free, 7:13]
    rms = np.sqrt(np.mean(err**2))
    print(f"\n{pair}: free-motion tracking RMS {rms * 1e3:.3f} mrad over {free.sum()} steps")
    # As for balls: 2 mrad RMS (~1 mm at the tcp with this arm's 0.5 m reach); measured ~0.1 mrad.
    assert rms < 2e-3
    assert not p["sat"].any()  # no motor ran into its torque limit


@pytest.mark.parametrize("pair", PAIRS)
def test_leader_feels_what_its_follower_feels_on_the_table(bilateral, pair):
    p = bilateral[0][pair]
    contact = np.abs(p["true"][:, :6]).max(axis=1) > 0.05
    assert contact.sum() > 1000  # > 1 s of pressing
    tau_l, tau_f = p["tau"][contact, :6], p["tau"][contact, 7:13]
    each = min(np.abs(tau_l).mean(), np.abs(tau_f).mean())
    ratio = np.abs(tau_l + tau_f).mean() / each
    print(f"\n{pair}: |tau_l| {np.abs(tau_l).mean():.3f} N m, |tau_l + tau_f| / each {ratio:.3f}")
    # Each side clearly non-zero, their sum small (balls: < 0.3 of each; measured here ~0.05).
    assert each > 0.05
    assert ratio < 0.3


@pytest.mark.parametrize("pair", PAIRS)
def test_rfob_follows_the_true_contact_torque(bilateral, pair):
    p = bilateral[0][pair]
    contact = np.abs(p["true"][:, :6]).max(axis=1) > 0.05
    kernel = np.ones(20) / 20  # 20 ms moving average on both, as for balls (the solver's force chatters at 1 kHz)
    smooth = lambda x: np.apply_along_axis(lambda c: np.convolve(c, kernel, mode="same"), 0, x)  # noqa: E731
    est, true = smooth(p["tau"][:, 7:13])[contact], smooth(-p["true"][:, :6])[contact]  # reaction convention
    rel = np.sqrt(np.mean((est - true) ** 2)) / np.sqrt(np.mean(true**2))
    corr = [np.corrcoef(est[:, j], true[:, j])[0, 1] for j in range(6)]
    print(f"\n{pair}: RFOB relative RMS error {rel:.3f}, correlation per joint {np.round(corr, 3).tolist()}")
    assert rel < 0.15
    # The shoulder and wrist pitches carry the press (~0.9 and ~0.3 N m RMS): correlation > 0.95 as for balls.
    for j in (1, 4):
        assert corr[j] > 0.95


# --- the simulator's own operator and recording with the ALPHA arms ----------------------------------------------


@pytest.fixture(scope="module")
def alpha_demo(tmp_path_factory):
    from bihil.config import compose_config, to_dict
    from bihil.sim.episode import run_episode

    cfg = to_dict(compose_config(["profile=test", f"paths.raw_dir={tmp_path_factory.mktemp('raw')}"]))
    cfg["sim"]["operator"]["wobble_rad"] = 0.0
    cfg["task"] = dict(
        cfg["task"],
        name="alpha_reach",
        sim_module="alpha_reach_task",
        bimanual=True,
        cameras=list(CAMERAS),
        configurations=["one"],
        scene={},
        time_limit_s=12.0,
        subtasks=[
            {"name": "reach_both", "instruction": "reach with both arms"},
            {"name": "pick_box", "instruction": "pick up the box with the left arm"},
        ],
    )
    return cfg, run_episode(cfg, "alpha_reach_000", "one", 3, render=True, diagnostics=True)


def test_the_simulators_operator_drives_both_alpha_pairs(alpha_demo):
    cfg, r = alpha_demo
    assert r.success, (r.completed, r.failure)
    assert list(r.joints) == ["left/leader", "left/follower", "right/leader", "right/follower"]
    assert r.joint_names["left/follower"] == [f"left/follower/{j}" for j in AlphaArm().joints]
    for p in PAIRS:
        err = r.joints[f"{p}/leader"]["position"][:, :6] - r.joints[f"{p}/follower"]["position"][:, :6]
        rms = np.sqrt(np.mean(err**2))
        print(f"\n{p}: tracking RMS over the episode {rms * 1e3:.3f} mrad")
        assert rms < 2e-3
    # The right arm touched nothing; the left one held the box between its pads (its gripper felt it).
    assert np.abs(r.true_contact_torque["right"]).max() < 1e-9
    pick = r.spans[1]
    holding = (r.t > pick.end_s - 0.5) & (r.t <= pick.end_s)
    grip = r.joints["left/follower"]["position"][holding, 6]
    assert np.all(grip > 0.013) and np.all(grip < 0.017)  # the fingers stopped on the 30 mm box: 15 mm each
    assert set(r.frames) == set(CAMERAS) and all(len(f) == len(r.frame_t) > 0 for f in r.frames.values())
