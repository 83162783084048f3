"""One simulated bilateral demonstration: scene, one controller per arm pair at 1 kHz, the operator's hands,
cameras, subtask checks.

`run_episode` returns everything in memory (every arm's joint states at the control rate, JPEG frames at the
camera rate, subtask spans and completions); writing the MCAP file is the recorder's job.
"""

from __future__ import annotations

import os
import threading
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from bihil.seeds import episode_seed  # noqa: F401 (recorder and tests read it here)
from bihil.sim.controller import BilateralController, Gains
from bihil.sim.gl import select_gl_backend
from bihil.sim.operator import ScriptedOperator, SubtaskSpan
from bihil.sim.task import ArmPair, Scene, load_task_module

# Velocity scale of the smoothed Coulomb friction in the identified model [rad/s].
FRICTION_SMOOTHING = 1e-3


@dataclass
class ArmIndex:
    """Where one arm's controlled joints (gripper last) live in the model."""

    qpos: np.ndarray
    dof: np.ndarray
    act: np.ndarray


def arm_index(model, prefix: str, joints: tuple[str, ...]) -> ArmIndex:
    import mujoco

    jids = [model.joint(prefix + j).id for j in joints]
    acts = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_ACTUATOR, prefix + j) for j in joints]
    missing = [prefix + j for j, a in zip(joints, acts, strict=True) if a < 0]
    if missing:
        raise ValueError(f"the scene has no actuator for joints {missing}")
    return ArmIndex(
        qpos=np.array([model.jnt_qposadr[j] for j in jids]),
        dof=np.array([model.jnt_dofadr[j] for j in jids]),
        act=np.array(acts),
    )


class ModelTorque:
    """The identified model that the observers subtract (the RFOB's tau_gravity + tau_friction): MuJoCo's
    bias force (gravity, Coriolis) plus the joints' friction, c * tanh(w / FRICTION_SMOOTHING) + v * w, with
    the MJCF's frictionloss and damping times `sim.controller.friction_model_scale`. The recording's loop and
    the evaluation's closed loop both use this one."""

    def __init__(self, model, dofs: np.ndarray, scale: float):
        self.dofs = np.asarray(dofs)
        self.coulomb = model.dof_frictionloss[self.dofs] * scale
        self.viscous = model.dof_damping[self.dofs] * scale

    def __call__(self, qfrc_bias: np.ndarray, w: np.ndarray) -> np.ndarray:
        return qfrc_bias[self.dofs] + self.coulomb * np.tanh(w / FRICTION_SMOOTHING) + self.viscous * w


@dataclass
class PairState:
    """One leader/follower pair in the compiled world: indices, start pose, nominal inertia, torque limits and
    the identified model of both arms [leader | follower]."""

    pair: ArmPair
    leader: ArmIndex
    follower: ArmIndex
    q_home: np.ndarray
    j_n: np.ndarray  # nominal inertia: the follower's mass-matrix diagonal at the start pose
    tau_limit: np.ndarray
    model_torque: ModelTorque  # over [leader | follower] DOFs
    follower_model_torque: ModelTorque

    @property
    def names(self) -> tuple[str, str]:
        """(leader, follower) as recordings name them."""
        return self.pair.arm_names()


@dataclass
class EpisodeResult:
    episode_id: str
    configuration: str
    seed: int
    dt: float
    t: np.ndarray  # (T,) seconds
    joints: dict[str, dict[str, np.ndarray]]  # arm ("leader", "left/follower", ...) -> position/velocity/effort (T, J)
    joint_names: dict[str, list[str]]  # arm -> its joints' MJCF names ("left/follower/joint1", ...)
    frame_t: np.ndarray  # (F,) seconds
    frames: dict[str, list[bytes]]  # camera -> F JPEGs
    spans: list[SubtaskSpan]
    completed: list[str]  # subtasks whose check passed, in task order (stops at the first missing one)
    completed_at: list[float]
    failure: str | None
    scene_facts: dict[str, Any]
    wall_s: float
    # Diagnostics for tests and benches (not recorded), per pair: the follower's true external joint torque
    # from contacts, and the operator's hand torque on the leader, at the control rate (T, J).
    true_contact_torque: dict[str, np.ndarray] | None = None
    hand_torque: dict[str, np.ndarray] | None = None
    retried: list[tuple[str, float]] = field(default_factory=list)  # (subtask, time) of each retry by the operator
    fumbled: list[tuple[str, float]] = field(default_factory=list)  # (subtask, time) of each fumbled first try
    excluded_s: list[tuple[float, float]] = field(default_factory=list)  # (start, end) of each fumbled try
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


_GL_CURRENT = threading.local()  # .cameras: whose GL context is current in this thread (only Cameras makes any)


class Cameras:
    """Offscreen rendering of the scene's cameras into JPEG.

    All cameras render side by side into one offscreen buffer (one viewport each) and are read back
    with a single glReadPixels: on a software GL (CPU machines) per-call overhead dominates at these
    small sizes. Shadows, reflections, skybox and haze are off, and the scene is coarsely tessellated
    (see the scene's <visual>), which keeps a 96x128 frame well under a millisecond."""

    def __init__(self, model, scene: Scene, camera_names: list[str], cam_cfg: dict):
        import mujoco
        from mujoco import gl_context

        self.names = camera_names
        self.w, self.h = int(cam_cfg["width"]), int(cam_cfg["height"])
        n = len(camera_names)
        if model.vis.global_.offwidth < n * self.w or model.vis.global_.offheight < self.h:
            raise ValueError(
                f"scene's offscreen buffer {model.vis.global_.offwidth}x{model.vis.global_.offheight} is smaller "
                f"than {n} cameras of {self.w}x{self.h} side by side"
            )
        try:
            self._gl = gl_context.GLContext(n * self.w, self.h)
            self._gl.make_current()
            _GL_CURRENT.cameras = self
            self._mjr = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_100)
        except Exception as err:  # GLFW without a display, a missing EGL / OSMesa library, ...
            raise RuntimeError(
                f"offscreen rendering failed with MUJOCO_GL={os.environ.get('MUJOCO_GL')!r}: {err}. Without a "
                "display, set MUJOCO_GL=egl or osmesa before mujoco is first imported (sim.render_backend "
                "does it when bihil imports mujoco first)"
            ) from err
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, self._mjr)
        self._scn = mujoco.MjvScene(model, maxgeom=max(100, 2 * model.ngeom))
        for flag in ("mjRND_SHADOW", "mjRND_REFLECTION", "mjRND_SKYBOX", "mjRND_HAZE"):
            self._scn.flags[getattr(mujoco.mjtRndFlag, flag)] = 0
        self._opt = mujoco.MjvOption()
        self._pert = mujoco.MjvPerturb()
        self._cams = []
        for c in camera_names:
            cam = mujoco.MjvCamera()
            cam.type = mujoco.mjtCamera.mjCAMERA_FIXED
            cam.fixedcamid = model.camera(scene.cameras[c]).id
            self._cams.append(cam)
        self._rects = [mujoco.MjrRect(i * self.w, 0, self.w, self.h) for i in range(n)]
        self._all = mujoco.MjrRect(0, 0, n * self.w, self.h)
        self._buf = np.zeros((self.h, n * self.w, 3), dtype=np.uint8)
        self.quality = int(cam_cfg["jpeg_quality"])
        self._model = model

    def render(self, data) -> np.ndarray:
        """All cameras side by side, RGB, top row first: (h, n*w, 3). In this world's own GL context: several
        worlds in one process (a lockstep batch, bihil/eval/lockstep.py) each have one, and rendering uses
        whichever is current (without this every world would draw with the last-built world's GL objects)."""
        import mujoco

        self._make_current()
        for cam, rect in zip(self._cams, self._rects, strict=True):
            mujoco.mjv_updateScene(self._model, data, self._opt, self._pert, cam, mujoco.mjtCatBit.mjCAT_ALL, self._scn)
            mujoco.mjr_render(rect, self._scn, self._mjr)
        mujoco.mjr_readPixels(self._buf, None, self._all, self._mjr)
        return self._buf[::-1]  # OpenGL's rows start at the bottom

    def capture(self, data) -> list[bytes]:
        import cv2

        img = self.render(data)
        out = []
        for i in range(len(self._cams)):
            bgr = np.ascontiguousarray(img[:, i * self.w : (i + 1) * self.w, ::-1])
            ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, self.quality])
            if not ok:
                raise RuntimeError(f"JPEG encoding failed for camera {self.names[i]}")
            out.append(buf.tobytes())
        return out

    def close(self) -> None:
        self._make_current()  # its GL objects are freed in its own context
        self._mjr.free()
        self._gl.free()
        if getattr(_GL_CURRENT, "cameras", None) is self:
            _GL_CURRENT.cameras = None

    def _make_current(self) -> None:
        if getattr(_GL_CURRENT, "cameras", None) is not self:  # eglMakeCurrent ~12 us; 2 cameras' frame ~0.7 ms
            self._gl.make_current()
            _GL_CURRENT.cameras = self


def _nothing_wrong(data) -> None:
    """The final-state check of a task module that has none: the latched subtasks decide."""
    return None


class SimWorld:
    """One episode's world: the task scene in MuJoCo, its arm pairs (`pairs`, by name), the identified model
    the observers use, the subtask tracker, the failure check and the cameras. Shared by teleoperated
    recording and closed-loop evaluation, so both see exactly the same physics, sensors and success criteria."""

    def __init__(self, cfg: dict[str, Any], configuration: str, seed: int, *, render: bool = True):
        select_gl_backend(cfg["sim"])
        import mujoco

        task, sim = cfg["task"], cfg["sim"]
        self.cfg = cfg
        self.module = load_task_module(task["sim_module"])
        self.rng = np.random.default_rng(seed)
        self.scene: Scene = self.module.build_scene(
            task["scene"], configuration, self.rng, sim["camera"], sim["position_jitter_m"]
        )
        if not self.scene.pairs:
            raise ValueError(f"task module {task['sim_module']}: the scene has no arm pair")
        model = self.scene.spec.compile()
        model.opt.timestep = float(sim["timestep"])
        model.opt.integrator = getattr(mujoco.mjtIntegrator, f"mjINT_{sim['integrator'].upper()}")
        self.model, self.data = model, mujoco.MjData(model)
        c = sim["controller"]
        self.gains = Gains(c["kp"], c["kd"], c["kf"], c["g_dob"], c["g_vel"])
        self.dt = float(sim["timestep"])
        self.friction_scale = float(c["friction_model_scale"])
        indices = {}
        for name, pair in self.scene.pairs.items():
            joints = tuple(pair.arm.joints)
            li, fi = arm_index(model, pair.leader, joints), arm_index(model, pair.follower, joints)
            q_home = np.asarray(pair.arm.q_home, dtype=float)
            for idx in (li, fi):
                self.data.qpos[idx.qpos] = q_home
            indices[name] = (li, fi, q_home)
        mujoco.mj_forward(model, self.data)
        # Nominal inertia: the mass-matrix diagonal at the start pose (the follower's = the leader's).
        full_m = np.zeros((model.nv, model.nv))
        mujoco.mj_fullM(model, self.data, full_m)
        self.pairs: dict[str, PairState] = {}
        for name, (li, fi, q_home) in indices.items():
            self.pairs[name] = PairState(
                pair=self.scene.pairs[name],
                leader=li,
                follower=fi,
                q_home=q_home,
                j_n=np.diag(full_m)[fi.dof].copy(),
                tau_limit=np.asarray(self.scene.pairs[name].arm.torque_limits, dtype=float),
                model_torque=ModelTorque(model, np.concatenate([li.dof, fi.dof]), self.friction_scale),
                follower_model_torque=ModelTorque(model, fi.dof, self.friction_scale),
            )
        names = [s["name"] for s in task["subtasks"]]
        self.tracker = SubtaskTracker(names, self.module.subtask_checks(model, self.scene))
        self.failed = self.module.failure_check(model, self.scene)
        # Optional in a task module: what success means on the state itself (data -> what is wrong, or None),
        # re-checked once every subtask latched instead of trusting the latched completions.
        final = getattr(self.module, "final_state_check", None)
        self.final_state = final(model, self.scene) if final is not None else _nothing_wrong
        self.cameras = Cameras(model, self.scene, list(task["cameras"]), sim["camera"]) if render else None
        self.camera_every = max(1, int(round(1.0 / (float(sim["camera"]["rate_hz"]) * self.dt))))
        self.max_steps = int(float(task["time_limit_s"]) / self.dt)

    def single_pair(self) -> PairState:
        """The one pair of a unimanual world (what the closed-loop evaluation drives today)."""
        if len(self.pairs) != 1:
            raise ValueError(
                f"task {self.cfg['task']['name']}: {len(self.pairs)} arm pairs {sorted(self.pairs)}, not one"
            )
        return next(iter(self.pairs.values()))

    @property
    def q_home(self) -> np.ndarray:
        """The start joints of the unimanual pair's arms."""
        return self.single_pair().q_home

    def close(self) -> None:
        if self.cameras is not None:
            self.cameras.close()


def mirrored_dofs(model, dof: int) -> list[int]:
    """DOFs that follow `dof` through a joint equality (a gripper's second finger): contacts on them load it."""
    import mujoco

    jnt = int(model.dof_jntid[dof])
    out = []
    for e in range(model.neq):
        if model.eq_type[e] == mujoco.mjtEq.mjEQ_JOINT and int(model.eq_obj2id[e]) == jnt:
            out.append(int(model.jnt_dofadr[model.eq_obj1id[e]]))
    return out


def render_frames(world: SimWorld, shown_q: list[np.ndarray]) -> list[list[bytes]]:
    """Each camera's JPEGs of the scene at these positions, camera by camera. The kinematics are
    recomputed in a scratch MjData (mj_kinematics, mj_comPos, mj_camlight are what mj_step's forward pass
    computes from qpos for the scene's bodies, geoms, cameras and lights), so the pictures are those the
    simulation showed."""
    import mujoco

    model, scratch = world.model, mujoco.MjData(world.model)
    out: list[list[bytes]] = [[] for _ in world.cameras.names]
    for q in shown_q:
        scratch.qpos[:] = q
        mujoco.mj_kinematics(model, scratch)
        mujoco.mj_comPos(model, scratch)
        mujoco.mj_camlight(model, scratch)
        for jpgs, jpg in zip(out, world.cameras.capture(scratch), strict=True):
            jpgs.append(jpg)
    return out


def run_episode(
    cfg: dict[str, Any],
    episode_id: str,
    configuration: str,
    seed: int,
    *,
    render: bool = True,
    render_inline: bool = False,
    diagnostics: bool = False,
) -> EpisodeResult:
    """Simulate one teleoperated demonstration. `cfg` is the plain-dict project config.

    The cameras render after the control loop, from the positions saved at each camera step: nothing in
    the loop reads an image, and rendering in one pass is cheaper than interleaving it with the physics
    (bench/record.py). The frames are the same bytes as rendering inside the loop (`render_inline=True`),
    because the scene is drawn from the same kinematics (tests/test_sim.py)."""
    wall0 = time.perf_counter()
    task, sim = cfg["task"], cfg["sim"]
    world = SimWorld(cfg, configuration, seed, render=render)  # picks the GL backend before mujoco loads
    import mujoco

    model, data, dt, rng = world.model, world.data, world.dt, world.rng
    mod, scene = world.module, world.scene
    names = list(world.pairs)
    plan = mod.make_plan(scene, task["subtasks"], sim["operator"], rng)
    tracker, failed, cams = world.tracker, world.failed, world.cameras
    op = ScriptedOperator(
        plan,
        {p: ps.pair.arm for p, ps in world.pairs.items()},
        sim["operator"],
        rng,
        {p: ps.q_home for p, ps in world.pairs.items()},
        dt,
        missed=lambda k: len(tracker.completed) == k,
        sees=data,
    )
    cam_every, n_max = world.camera_every, world.max_steps
    # Per pair, what the loop touches: (controller, model torque, [leader | follower] qpos, actuators, leader
    # DOFs, joints per arm, log); one controller per pair.
    loops = []
    for p, ps in world.pairs.items():
        n_j = len(ps.q_home)
        ctrl = BilateralController(ps.q_home, ps.q_home, ps.j_n, world.gains, dt, ps.tau_limit)
        both_q = np.concatenate([ps.leader.qpos, ps.follower.qpos])
        act = np.concatenate([ps.leader.act, ps.follower.act])
        log = np.zeros((n_max, 3, 2 * n_j))  # position, velocity, effort of [leader | follower]
        loops.append((p, ctrl, ps.model_torque, both_q, act, ps.leader.dof, n_j, log))
    if diagnostics:
        diag_contact, diag_hand, truth = {}, {}, {}
        for p, ps in world.pairs.items():
            n_j = len(ps.q_home)
            # The gripper DOF also feels the contacts on the mirrored finger, through the equality (q_r = q_l).
            mirror = mirrored_dofs(model, int(ps.follower.dof[-1]))
            dofs = np.append(ps.follower.dof, mirror).astype(int)
            fold = np.vstack([np.eye(n_j)] + [np.eye(n_j)[-1:]] * len(mirror))
            truth[p] = (dofs, fold)
            diag_contact[p], diag_hand[p] = np.zeros((n_max, n_j)), np.zeros((n_max, n_j))
    frame_t: list[float] = []
    frames: dict[str, list[bytes]] = {c: [] for c in task["cameras"]}
    settle_steps = int(float(sim["operator"]["settle_s"]) / dt)
    failure = None
    done_at = None
    # After SimWorld's mj_forward, the data's kinematics are those of the start qpos; after each mj_step,
    # those of the qpos it started from. `kin_q` tracks that qpos at camera steps.
    kin_q = data.qpos.copy()
    shown_q: list[np.ndarray] = []
    deferred = cams is not None and not render_inline  # the cameras render after the loop, from shown_q
    qpos, qfrc_bias, ctrl_arr, qfrc_applied = data.qpos, data.qfrc_bias, data.ctrl, data.qfrc_applied
    theta_l: dict[str, np.ndarray] = {}
    w_l: dict[str, np.ndarray] = {}
    k = 0
    for k in range(n_max):  # noqa: B007 (k is the episode length afterwards)
        t = k * dt
        for p, ctrl, model_torque, both_q, act, _, n_j, log in loops:
            obs = ctrl.obs
            ctrl_arr[act] = ctrl.step(qpos[both_q], model_torque(qfrc_bias, obs.w))
            theta_l[p], w_l[p] = obs.theta[:n_j], obs.w[:n_j]
            row = log[k]
            row[0] = obs.theta
            row[1] = obs.w
            row[2] = obs.tau_reac
        hands = op.torque(t, theta_l, w_l)
        for p, _, _, _, _, leader_dof, _, _ in loops:
            qfrc_applied[leader_dof] = hands[p]
        if k % cam_every == 0:
            if deferred:
                shown_q.append(kin_q.copy())
            elif cams is not None:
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
        if deferred and (k + 1) % cam_every == 0:
            kin_q[:] = qpos  # mj_step computes the kinematics of this qpos: what the next camera step shows
        mujoco.mj_step(model, data)
        if diagnostics:
            for p in names:
                dofs, fold = truth[p]
                diag_contact[p][k] = contact_joint_torque(model, data, dofs) @ fold
                diag_hand[p][k] = hands[p]
    n = k + 1
    if failure is None and tracker.all_done:  # success is the state at the end, not only the latched checks
        wrong = world.final_state(data)
        failure = f"final state: {wrong}" if wrong else None
    if shown_q:
        for c, jpgs in zip(task["cameras"], render_frames(world, shown_q), strict=True):
            frames[c].extend(jpgs)
    world.close()
    joints: dict[str, dict[str, np.ndarray]] = {}
    joint_names: dict[str, list[str]] = {}
    for p, _, _, _, _, _, n_j, log in loops:
        ps = world.pairs[p]
        for arm, prefix, cols in (
            (ps.names[0], ps.pair.leader, slice(0, n_j)),
            (ps.names[1], ps.pair.follower, slice(n_j, 2 * n_j)),
        ):
            joints[arm] = {"position": log[:n, 0, cols], "velocity": log[:n, 1, cols], "effort": log[:n, 2, cols]}
            joint_names[arm] = [prefix + j for j in ps.pair.arm.joints]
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
        joint_names=joint_names,
        frame_t=np.array(frame_t),
        frames=frames,
        spans=spans,
        completed=list(tracker.completed),
        completed_at=list(tracker.completed_at),
        failure=failure,
        scene_facts=scene.facts,
        wall_s=time.perf_counter() - wall0,
        true_contact_torque={p: v[:n] for p, v in diag_contact.items()} if diagnostics else None,
        hand_torque={p: v[:n] for p, v in diag_hand.items()} if diagnostics else None,
        retried=list(op.retried),
        fumbled=list(op.fumbled),
        excluded_s=op.excluded_spans((n - 1) * dt),
    )
