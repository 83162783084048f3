"""A test rig for the peg fits, without arms: the board and one peg, the peg a free body pushed along a path by
an applied wrench (a saturating pose PD with gravity compensation, standing in for a compliant hand). The
task itself never does this: there everything moves by motor torque. The rig answers, for each shape, whether
an aligned peg goes in, whether a misaligned one jams on the rim, whether an inserted peg stays put once
let go, and how deep contacts sink into each other (tests/test_pegs.py, bench/pegs_fit.py).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import mujoco
import numpy as np

from bihil.sim.pegs_board import PegsScene, PegState, add_board, add_peg
from bihil.sim.task import angle_between


@dataclass(frozen=True)
class RigPush:
    """How the rig's 'hand' moves the peg: start `start_gap` above the rim, descend at `speed` to `overshoot`
    below the hole's bottom (so it ends pressing), force and torque capped, then let go for `hold_s`."""

    offset_xy: tuple[float, float] = (0.0, 0.0)  # lateral error of the path [m]
    tilt_deg: float = 0.0  # about the peg's x axis
    yaw_deg: float = 0.0
    start_gap: float = 0.004
    speed: float = 0.02  # [m/s]
    overshoot: float = 0.004
    # Gains for a ~15 g peg with a few 1e-6 kg m^2 of inertia, applied explicitly once a 1 ms step: natural
    # frequencies near 150 rad/s (0.15 rad a step) and damping below m / dt keep the rig itself stable.
    k_lin: float = 300.0  # [N/m]
    d_lin: float = 2.0  # [N s/m]
    f_max: float = 6.0  # [N]: about what a hand presses a printed peg in with
    k_rot: float = 0.02  # [N m/rad]
    d_rot: float = 1e-4  # [N m s/rad]
    t_max: float = 0.05  # [N m]
    press_s: float = 0.5  # pressing at the end of the path before letting go
    hold_s: float = 5.0


@dataclass(frozen=True)
class RigResult:
    depth: float  # the peg's depth in the hole after the push [m]
    drift: float  # how far the peg's bottom centre moved over the hold once let go [m]
    tilt_change_deg: float  # how much its axis turned over the hold
    max_penetration: float  # deepest contact over the whole run [m]
    peak_force: float  # largest total normal force between peg and board [N]


def rig_model(s: PegsScene, peg_name: str, timestep: float = 0.001) -> tuple[mujoco.MjModel, PegState]:
    spec = mujoco.MjSpec()
    spec.option.timestep = timestep
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    spec.option.cone = mujoco.mjtCone.mjCONE_ELLIPTIC
    spec.option.impratio = 10.0
    # multiccd is on by default in MuJoCo 4 (a disable flag, mjDSBL_MULTICCD): left on.
    table = spec.worldbody.add_geom(name="table", type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.3, 0.3, 0.01])
    table.pos = [0.0, 0.0, -0.01]
    add_board(spec, s, (0.0, 0.0, 0.0), 0.0)
    peg = next(p for p in s.pegs if p.name == peg_name)
    add_peg(spec, s, peg, (0.0, 0.1, 0.0), 0.0)
    model = spec.compile()
    return model, PegState(model, s, only=[peg_name])


def _quat_from(tilt: float, yaw: float) -> np.ndarray:
    qy = np.array([math.cos(yaw / 2), 0, 0, math.sin(yaw / 2)])
    qt = np.array([math.cos(tilt / 2), math.sin(tilt / 2), 0, 0])
    out = np.zeros(4)
    mujoco.mju_mulQuat(out, qy, qt)
    return out


def run_push(s: PegsScene, peg_name: str, push: RigPush) -> RigResult:
    """Push one peg into its hole along `push`, let go, hold; measure."""
    model, state = rig_model(s, peg_name)
    data = mujoco.MjData(model)
    body = state.body[peg_name]
    jnt = model.body_jntadr[body]
    qa, da = model.jnt_qposadr[jnt], model.jnt_dofadr[jnt]
    mujoco.mj_forward(model, data)
    hole = data.site_xpos[state.site[peg_name]].copy()
    top = hole[2] + s.depth
    q_goal = _quat_from(math.radians(push.tilt_deg), math.radians(push.yaw_deg))
    start = np.array([hole[0] + push.offset_xy[0], hole[1] + push.offset_xy[1], top + push.start_gap])
    end_z = hole[2] - push.overshoot
    data.qpos[qa : qa + 3] = start
    data.qpos[qa + 3 : qa + 7] = q_goal
    mujoco.mj_forward(model, data)
    mass = model.body_subtreemass[body]
    g = -model.opt.gravity * mass
    t_path = (start[2] - end_z) / push.speed
    n_push = int((t_path + push.press_s) / model.opt.timestep)
    n_hold = int(push.hold_s / model.opt.timestep)
    is_peg = state.geom_peg >= 0
    board = model.body("board").id
    max_pen, peak_f = 0.0, 0.0
    err = np.zeros(3)
    force6 = np.zeros(6)
    for k in range(n_push + n_hold):
        pushing = k < n_push
        if pushing:
            t = k * model.opt.timestep
            target = start.copy()
            target[2] = max(end_z, start[2] - push.speed * t)
            # The wrench about the body frame's origin acts at the centre of mass: a hand holding the peg
            # there; the PD's reference point is the bottom centre (the frame origin).
            f = push.k_lin * (target - data.qpos[qa : qa + 3]) - push.d_lin * data.qvel[da : da + 3]
            f = np.clip(f, -push.f_max, push.f_max) + g
            mujoco.mju_subQuat(err, q_goal, data.qpos[qa + 3 : qa + 7])  # body-frame rotation error
            r = data.xmat[body].reshape(3, 3)
            tq = push.k_rot * (r @ err) - push.d_rot * (r @ data.qvel[da + 3 : da + 6])
            data.xfrc_applied[body, :3] = f
            data.xfrc_applied[body, 3:] = np.clip(tq, -push.t_max, push.t_max)
        else:
            data.xfrc_applied[body] = 0.0
        if k == n_push:
            depth = state.depth(peg_name, data)
            p0 = data.xpos[body].copy()
            z0 = data.xmat[body].reshape(3, 3)[:, 2].copy()
        mujoco.mj_step(model, data)
        total = 0.0
        for i in range(data.ncon):
            c = data.contact[i]
            a, b = c.geom
            if is_peg[a] != is_peg[b]:
                max_pen = max(max_pen, -c.dist)
                if board in (model.geom_bodyid[a], model.geom_bodyid[b]):
                    mujoco.mj_contactForce(model, data, i, force6)
                    total += force6[0]
        peak_f = max(peak_f, total)
    drift = float(np.linalg.norm(data.xpos[body] - p0))
    z1 = data.xmat[body].reshape(3, 3)[:, 2]
    tilt = math.degrees(angle_between(z0, z1))
    return RigResult(depth, drift, tilt, max_pen, peak_f)
