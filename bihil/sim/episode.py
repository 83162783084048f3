"""One simulated bilateral demonstration: scene, controller at 1 kHz, operator, cameras, subtask checks.

`run_episode` returns everything in memory (joint states at the control rate, JPEG frames at the
camera rate, subtask spans and completions); writing the MCAP file is the recorder's job.
"""

from __future__ import annotations

import math
import os
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from bihil.sim.arm import ARM_JOINTS, ArmSpec
from bihil.sim.controller import BilateralController, Gains
from bihil.sim.operator import ScriptedOperator, SubtaskSpan
from bihil.sim.task import Scene, load_task_module

# The pose both arms start in (and the operator returns to): TCP up and back, wrist level.
HOME_TCP = (0.18, 0.0, 0.16, math.pi / 2)


@dataclass
class ArmIndex:
    """Where one arm's five controlled joints live in the model."""

    qpos: np.ndarray
    dof: np.ndarray
    act: np.ndarray


def arm_index(model, prefix: str) -> ArmIndex:
    import mujoco

    jids = [model.joint(prefix + j).id for j in ARM_JOINTS]
    acts = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_ACTUATOR, prefix + j) for j in ARM_JOINTS]
    return ArmIndex(
        qpos=np.array([model.jnt_qposadr[j] for j in jids]),
        dof=np.array([model.jnt_dofadr[j] for j in jids]),
        act=np.array(acts),
    )


@dataclass
class EpisodeResult:
    episode_id: str
    configuration: str
    seed: int
    dt: float
    t: np.ndarray  # (T,) seconds
    joints: dict[str, dict[str, np.ndarray]]  # arm -> position/velocity/effort (T, 5)
    frame_t: np.ndarray  # (F,) seconds
    frames: dict[str, list[bytes]]  # camera -> F JPEGs
    spans: list[SubtaskSpan]
    completed: list[str]  # subtasks whose check passed, in task order (stops at the first missing one)
    completed_at: list[float]
    failure: str | None
    scene_facts: dict[str, Any]
    wall_s: float
    # Diagnostics for tests and benches (not recorded): the follower's true external joint torque from
    # contacts, and the operator's hand torque, at the control rate.
    true_contact_torque: np.ndarray | None = None
    hand_torque: np.ndarray | None = None
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def success(self) -> bool:
        return self.failure is None and len(self.completed) == len(self.spans) and len(self.spans) > 0


class SubtaskTracker:
    """Subtasks complete in order: subtask k counts once its check passes after subtask k-1 did."""

    def __init__(self, names: list[str], checks: dict[str, Any]):
        missing = [n for n in names if n not in checks]
        if missing:
            raise ValueError(f"the task module has no check for subtasks {missing}")
        self.names = names
        self.checks = [checks[n] for n in names]
        self.completed: list[str] = []
        self.completed_at: list[float] = []

    def update(self, t: float, data) -> None:
        k = len(self.completed)
        if k < len(self.names) and self.checks[k](data):
            self.completed.append(self.names[k])
            self.completed_at.append(t)

    @property
    def all_done(self) -> bool:
        return len(self.completed) == len(self.names)


def contact_joint_torque(model, data, dofs: np.ndarray) -> np.ndarray:
    """The joint torque that contacts exert on the given DOFs (excluding joint friction, limits and
    equality constraints, which qfrc_constraint also holds). Needs a dense constraint Jacobian."""
    import mujoco

    if data.nefc == 0:
        return np.zeros(len(dofs))
    kinds = data.efc_type[: data.nefc]
    contact = (
        (kinds == mujoco.mjtConstraint.mjCNSTR_CONTACT_FRICTIONLESS)
        | (kinds == mujoco.mjtConstraint.mjCNSTR_CONTACT_PYRAMIDAL)
        | (kinds == mujoco.mjtConstraint.mjCNSTR_CONTACT_ELLIPTIC)
    )
    jac = data.efc_J.reshape(-1, model.nv)[: data.nefc]
    return jac[contact][:, dofs].T @ data.efc_force[: data.nefc][contact]


class Cameras:
    """Offscreen rendering of the scene's cameras into JPEG, one small renderer shared by all."""

    def __init__(self, model, scene: Scene, camera_names: list[str], cam_cfg: dict):
        import mujoco

        self.names = camera_names
        self.mj_names = [scene.cameras[c] for c in camera_names]
        self.renderer = mujoco.Renderer(model, int(cam_cfg["height"]), int(cam_cfg["width"]))
        self.quality = int(cam_cfg["jpeg_quality"])

    def capture(self, data) -> list[bytes]:
        import cv2

        out = []
        for cam in self.mj_names:
            self.renderer.update_scene(data, camera=cam)
            rgb = self.renderer.render()
            ok, buf = cv2.imencode(".jpg", rgb[:, :, ::-1], [cv2.IMWRITE_JPEG_QUALITY, self.quality])
            if not ok:
                raise RuntimeError(f"JPEG encoding failed for camera {cam}")
            out.append(buf.tobytes())
        return out

    def close(self) -> None:
        self.renderer.close()


def episode_seed(base_seed: int, index: int) -> int:
    """Distinct, reproducible seed per episode index."""
    return int(np.random.SeedSequence([base_seed, index]).generate_state(1)[0])


def run_episode(
    cfg: dict[str, Any],
    episode_id: str,
    configuration: str,
    seed: int,
    *,
    render: bool = True,
    diagnostics: bool = False,
) -> EpisodeResult:
    """Simulate one demonstration. `cfg` is the plain-dict project config."""
    os.environ.setdefault("MUJOCO_GL", cfg["sim"]["render_backend"])
    import mujoco

    wall0 = time.perf_counter()
    task, sim = cfg["task"], cfg["sim"]
    mod = load_task_module(task["sim_module"])
    rng = np.random.default_rng(seed)
    arm = ArmSpec()
    scene = mod.build_scene(task["scene"], configuration, rng, sim["camera"], sim["position_jitter_m"], arm)
    model = mujoco.MjModel.from_xml_string(scene.xml)
    model.opt.timestep = float(sim["timestep"])
    model.opt.integrator = getattr(mujoco.mjtIntegrator, f"mjINT_{sim['integrator'].upper()}")
    data = mujoco.MjData(model)
    pair = scene.pairs[""]
    li, fi = arm_index(model, pair.leader), arm_index(model, pair.follower)

    from bihil.sim.kinematics import inverse_kinematics

    q_home = np.append(inverse_kinematics(arm, np.array(HOME_TCP)), arm.ranges[4][1] * 0.85)
    for idx in (li, fi):
        data.qpos[idx.qpos] = q_home
    mujoco.mj_forward(model, data)
    # Nominal inertia: the mass-matrix diagonal at the start pose (the follower's, identical to the leader's).
    full_m = np.zeros((model.nv, model.nv))
    mujoco.mj_fullM(model, data, full_m)
    j_n = np.diag(full_m)[fi.dof].copy()
    ctl_cfg = sim["controller"]
    gains = Gains(ctl_cfg["kp"], ctl_cfg["kd"], ctl_cfg["kf"], ctl_cfg["g_dob"], ctl_cfg["g_vel"])
    dt = float(sim["timestep"])
    ctrl = BilateralController(q_home, q_home, j_n, gains, dt, np.array(arm.torque_limits))
    # The identified friction model the RFOB subtracts: viscous + smoothed Coulomb.
    fscale = float(ctl_cfg["friction_model_scale"])
    both_dof = np.concatenate([li.dof, fi.dof])
    fric_c = model.dof_frictionloss[both_dof] * fscale
    fric_v = model.dof_damping[both_dof] * fscale
    fric_eps = 1e-3
    both_q = np.concatenate([li.qpos, fi.qpos])
    act = np.concatenate([li.act, fi.act])

    plan = mod.make_plan(scene, task["subtasks"], sim["operator"], rng)
    op = ScriptedOperator(plan, arm, sim["operator"], rng, q_home, dt)
    tracker = SubtaskTracker([s["name"] for s in task["subtasks"]], mod.subtask_checks(model, scene))
    failed = mod.failure_check(model, scene)

    cams = Cameras(model, scene, list(task["cameras"]), sim["camera"]) if render else None
    cam_every = max(1, int(round(1.0 / (float(sim["camera"]["rate_hz"]) * dt))))
    n_max = int(float(task["time_limit_s"]) / dt)
    n_j = len(ARM_JOINTS)
    log = np.zeros((n_max, 3, 2 * n_j))  # position, velocity, effort of [leader | follower]
    diag_contact = np.zeros((n_max, n_j)) if diagnostics else None
    diag_hand = np.zeros((n_max, n_j)) if diagnostics else None
    frame_t: list[float] = []
    frames: dict[str, list[bytes]] = {c: [] for c in task["cameras"]}
    settle_steps = int(float(sim["operator"]["settle_s"]) / dt)
    failure = None
    done_at = None
    obs = ctrl.obs
    qpos, qfrc_bias, ctrl_arr, qfrc_applied = data.qpos, data.qfrc_bias, data.ctrl, data.qfrc_applied
    k = 0
    for k in range(n_max):  # noqa: B007 (k is the episode length afterwards)
        t = k * dt
        theta = qpos[both_q]
        tau_model = qfrc_bias[both_dof] + fric_c * np.tanh(obs.w / fric_eps) + fric_v * obs.w
        tau = ctrl.step(theta, tau_model)
        hand = op.torque(t, theta[:n_j], obs.w[:n_j])
        ctrl_arr[act] = tau
        qfrc_applied[li.dof] = hand
        row = log[k]
        row[0] = obs.theta
        row[1] = obs.w
        row[2] = obs.tau_reac
        if k % cam_every == 0:
            if cams is not None:
                for c, jpg in zip(task["cameras"], cams.capture(data), strict=True):
                    frames[c].append(jpg)
            frame_t.append(t)
            tracker.update(t, data)
            failure = failed(data)
            if failure:
                break
            if op.done and done_at is None:
                done_at = k
            if done_at is not None and k - done_at >= settle_steps:
                break
        mujoco.mj_step(model, data)
        if diagnostics:
            diag_contact[k] = contact_joint_torque(model, data, fi.dof)
            diag_hand[k] = hand
    n = k + 1
    if cams is not None:
        cams.close()
    log = log[:n]
    joints = {
        "leader": {"position": log[:, 0, :n_j], "velocity": log[:, 1, :n_j], "effort": log[:, 2, :n_j]},
        "follower": {"position": log[:, 0, n_j:], "velocity": log[:, 1, n_j:], "effort": log[:, 2, n_j:]},
    }
    spans = list(op.spans)
    if not op.done:  # cut off mid-plan: the unfinished subtask ends with the recording
        sub = plan[op.subtask_index]
        start = spans[-1].end_s if spans else 0.0
        spans.append(SubtaskSpan(sub.name, sub.instruction, start, (n - 1) * dt))
    elif spans:  # the last segment runs to the end of the recording, as an annotator would mark it
        spans[-1] = SubtaskSpan(spans[-1].name, spans[-1].instruction, spans[-1].start_s, (n - 1) * dt)
    return EpisodeResult(
        episode_id=episode_id,
        configuration=configuration,
        seed=seed,
        dt=dt,
        t=np.arange(n) * dt,
        joints=joints,
        frame_t=np.array(frame_t),
        frames=frames,
        spans=spans,
        completed=list(tracker.completed),
        completed_at=list(tracker.completed_at),
        failure=failure,
        scene_facts=scene.facts,
        wall_s=time.perf_counter() - wall0,
        true_contact_torque=diag_contact[:n] if diagnostics else None,
        hand_torque=diag_hand[:n] if diagnostics else None,
    )
