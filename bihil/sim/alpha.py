"""The ALPHA-alpha arm (6 revolute joints + a gripper, assets/alpha.xml) as an `ArmModel`: forward
kinematics read from its MJCF file and a damped-least-squares 6-D inverse kinematics, vectorised over poses.

A TCP pose is (x, y, z, qw, qx, qy, qz) in the arm's BASE frame: the position of the `tcp` site and the
orientation of its frame (z along the fingers, the approach direction; y the direction the left finger
opens). `tool_quat` builds that quaternion from an approach and an opening direction; `AlphaArm.symmetric_grasp`
picks, of a grasp and its twin turned half round about the fingers (the same grasp for two symmetric fingers),
the one nearer to the arm's current joints: plan with it, or a wrist roll may run into its end stop.

The kinematic chain (body offsets, joint axes, the tcp site) is read from the compiled MJCF once, so the
numpy kinematics and the simulated arm cannot disagree (tests/test_alpha_arm.py checks them against
`mj_kinematics`). mujoco is imported inside the functions that need it (bihil.sim.gl picks the GL backend
before mujoco's first import).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from bihil.sim.kinematics import UnreachableError

if TYPE_CHECKING:
    import mujoco

ALPHA_XML = Path(__file__).parent / "assets" / "alpha.xml"
ARM_JOINTS = ("joint1", "joint2", "joint3", "joint4", "joint5", "joint6")
GRIPPER = "gripper"
TCP_SITE = "tcp"
HOME_KEY = "home"  # the MJCF keyframe both arms of a pair start in
# The gripper's "open" target as a fraction of its range: short of the end stop, so the hand does not push the
# finger into its limit (as for the 4-DOF arm).
GRIP_OPEN_FRACTION = 0.85


@dataclass(frozen=True)
class DlsSettings:
    """Damped least squares, dq = J^T (J J^T + lambda^2 I)^-1 e, on e = (position error [m], orientation error
    [rad] x `rot_weight` [m/rad]). Defaults checked on the workspace grid and the path of tests/test_alpha_arm.py
    (2026-12-16)."""

    damping: float = 0.01  # lambda [m]: bounds the step near singularities (wrist aligned, arm stretched)
    rot_weight: float = 0.1  # 0.01 rad of orientation weighs as 1 mm of position
    max_step: float = 0.3  # [rad] per iteration and joint: keeps the linearisation valid far from the target
    tol_pos: float = 1e-5  # [m] converged (100x tighter than the 1 mm the operator needs)
    tol_rot: float = 1e-4  # [rad]
    max_iter: int = 200  # from a cold seed; a warm start along a path needs 1-3
    # A sample whose weighted error has not shrunk by this fraction below its best for `patience` iterations is
    # given up on: converging samples shrink it by > 50 % an iteration, ones stuck on a limit or at the edge of
    # the reach hardly or not at all (or oscillate).
    stall: float = 1e-3
    patience: int = 10
    # A path is solved in sequence at knots this far apart along it (position + rot_weight x angle), each from the
    # previous knot's solution, then refined in one batch from the knots' interpolation: a 1500-sample move (0.3 m)
    # costs about 7 sequential solves instead of 1500 (tests/test_alpha_arm.py).
    knot_spacing: float = 0.05  # [m]
    # samples: refined first at every 10th, then all from their interpolation (on that path 102 of the 1500 samples
    # then need an iteration, the rest are within tolerance at once)
    refine_stride: int = 10
    max_knot_jump: float = 0.5  # [rad] between neighbouring knots: more is a branch switch, not a smooth path


# --- rotations (w, x, y, z), vectorised over leading axes -----------------------------------------------------


def quat_to_mat(q: np.ndarray) -> np.ndarray:
    """(..., 4) unit quaternions -> (..., 3, 3) rotation matrices."""
    q = np.asarray(q, dtype=float)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = np.moveaxis(q, -1, 0)
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


def mat_to_quat(r: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotation matrices -> (..., 4) unit quaternions with w >= 0 (Shepperd's method: each sample
    divides by its largest of the four candidate terms)."""
    r = np.asarray(r, dtype=float)
    m00, m11, m22 = r[..., 0, 0], r[..., 1, 1], r[..., 2, 2]
    cand = np.stack([1 + m00 + m11 + m22, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22], -1)
    k = np.argmax(cand, axis=-1)
    s = np.sqrt(np.maximum(np.take_along_axis(cand, k[..., None], -1)[..., 0], 1e-12)) * 2  # 4 x that component
    d21, d02, d10 = r[..., 2, 1] - r[..., 1, 2], r[..., 0, 2] - r[..., 2, 0], r[..., 1, 0] - r[..., 0, 1]
    s01, s02, s12 = r[..., 0, 1] + r[..., 1, 0], r[..., 0, 2] + r[..., 2, 0], r[..., 1, 2] + r[..., 2, 1]
    options = np.stack(
        [
            np.stack([s / 4, d21 / s, d02 / s, d10 / s], -1),
            np.stack([d21 / s, s / 4, s01 / s, s02 / s], -1),
            np.stack([d02 / s, s01 / s, s / 4, s12 / s], -1),
            np.stack([d10 / s, s02 / s, s12 / s, s / 4], -1),
        ],
        -2,
    )
    q = np.take_along_axis(options, k[..., None, None], -2)[..., 0, :]
    q = q * np.where(q[..., :1] < 0, -1.0, 1.0)
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def axis_angle_mat(axis: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """Rotation about a fixed unit `axis` (3,) by `angle` (...,) -> (..., 3, 3) (Rodrigues)."""
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    s, c = np.sin(angle)[..., None, None], np.cos(angle)[..., None, None]
    return np.eye(3) + s * k + (1 - c) * (k @ k)


def rotation_error(r_target: np.ndarray, r: np.ndarray) -> np.ndarray:
    """The rotation vector (..., 3) that turns `r` into `r_target`, in the base frame."""
    q = mat_to_quat(r_target @ np.swapaxes(r, -1, -2))
    v = q[..., 1:]
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    angle = 2 * np.arctan2(n, q[..., :1])
    return np.where(n > 1e-12, v / np.maximum(n, 1e-12) * angle, 2 * v)


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """np.cross over the last axis of (..., 3) arrays, without its per-call overhead (it runs every IK iteration)."""
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    return np.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], axis=-1)


def tool_quat(approach: np.ndarray, opening: np.ndarray) -> np.ndarray:
    """The TCP quaternion whose z (fingers) points along `approach` and whose y (the left finger's opening
    direction) is `opening` made orthogonal to it. Both (..., 3) in the base frame. A top-down grasp with the
    fingers closing along the base's y axis: tool_quat([0, 0, -1], [0, 1, 0])."""
    z = np.asarray(approach, dtype=float)
    z = z / np.linalg.norm(z, axis=-1, keepdims=True)
    y = np.asarray(opening, dtype=float)
    y = y - np.sum(y * z, axis=-1, keepdims=True) * z
    ny = np.linalg.norm(y, axis=-1, keepdims=True)
    if np.any(ny < 1e-9):
        raise ValueError("tool_quat: the opening direction is parallel to the approach direction")
    y = y / ny
    x = np.cross(y, z)
    return mat_to_quat(np.stack([x, y, z], axis=-1))


def quat_multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The Hamilton product a * b of quaternions (w, x, y, z), (..., 4)."""
    aw, ax, ay, az = np.moveaxis(np.asarray(a, dtype=float), -1, 0)
    bw, bx, by, bz = np.moveaxis(np.asarray(b, dtype=float), -1, 0)
    return np.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        axis=-1,
    )


def slerp(q0: np.ndarray, q1: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Spherical interpolation between unit quaternions q0, q1 (4,) at s (N,), the shorter way -> (N, 4)."""
    q0 = np.asarray(q0, dtype=float) / np.linalg.norm(q0)
    q1 = np.asarray(q1, dtype=float) / np.linalg.norm(q1)
    d = float(q0 @ q1)
    if d < 0:  # q and -q are the same rotation: go the short way
        q1, d = -q1, -d
    s = np.asarray(s, dtype=float)[:, None]
    if d > 1 - 1e-9:
        out = q0 + s * (q1 - q0)
    else:
        th = np.arccos(d)
        out = (np.sin((1 - s) * th) * q0 + np.sin(s * th) * q1) / np.sin(th)
    return out / np.linalg.norm(out, axis=-1, keepdims=True)


def _interp_rows(t: np.ndarray, t_known: np.ndarray, q_known: np.ndarray) -> np.ndarray:
    """Joint vectors at sample indices t, linearly interpolated between those known at t_known."""
    return np.stack([np.interp(t, t_known, q_known[:, j]) for j in range(q_known.shape[1])], axis=-1)


# --- the arm ----------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Chain:
    """The serial chain from the MJCF: per joint, its body's offset and rotation in the parent body, and the
    joint axis in its body; the tcp site's offset and rotation in the last body."""

    body_pos: np.ndarray  # (6, 3)
    body_rot: np.ndarray  # (6, 3, 3)
    axis: np.ndarray  # (6, 3)
    lower: np.ndarray  # (6,)
    upper: np.ndarray  # (6,)
    tcp_pos: np.ndarray  # (3,)
    tcp_rot: np.ndarray  # (3, 3)


def chain_from_model(model: mujoco.MjModel, path: Path) -> Chain:
    """Read the arm's chain: the bodies of ARM_JOINTS must be one serial chain under the base body, each joint
    on its body's origin."""
    import mujoco

    def quat_mat(q) -> np.ndarray:
        return quat_to_mat(np.asarray(q, dtype=float))

    def named(kind: str, name: str):
        try:
            return getattr(model, kind)(name)
        except KeyError as err:
            raise ValueError(f"{path}: the arm has no {kind} named {name!r}") from err

    pos, rot, axes, lo, hi = [], [], [], [], []
    prev = named("body", "base").id
    for name in ARM_JOINTS:
        j = named("joint", name)
        b = int(j.bodyid[0])
        if int(model.body_parentid[b]) != prev:
            raise ValueError(f"{path}: joint {name}'s body is not a child of the previous joint's body")
        if np.abs(j.pos).max() > 0 or j.type[0] != mujoco.mjtJoint.mjJNT_HINGE:
            raise ValueError(f"{path}: joint {name} must be a hinge on its body's origin")
        pos.append(model.body_pos[b].copy())
        rot.append(quat_mat(model.body_quat[b]))
        axes.append(j.axis.copy())
        lo.append(float(j.range[0]))
        hi.append(float(j.range[1]))
        prev = b
    site = named("site", TCP_SITE)
    if int(site.bodyid[0]) != prev:
        raise ValueError(f"{path}: site {TCP_SITE!r} must be on the body of {ARM_JOINTS[-1]}")
    return Chain(
        np.array(pos), np.array(rot), np.array(axes), np.array(lo), np.array(hi), site.pos.copy(), quat_mat(site.quat)
    )


@dataclass(frozen=True)
class IkResult:
    q: np.ndarray  # (..., 6) the best joint angles found, within the limits
    pos_err: np.ndarray  # (...,) [m]
    rot_err: np.ndarray  # (...,) [rad]
    ok: np.ndarray  # (...,) within DlsSettings' tolerance


@dataclass(frozen=True, eq=False)
class AlphaArm:
    """ALPHA-alpha: 6 revolute joints + a one-DOF gripper (assets/alpha.xml)."""

    mjcf_file: Path = ALPHA_XML
    dls: DlsSettings = field(default_factory=DlsSettings)
    name: str = "alpha"
    joints: tuple[str, ...] = (*ARM_JOINTS, GRIPPER)
    pose_dim: int = 7
    n_arm: int = len(ARM_JOINTS)

    # --- what the MJCF file says -----------------------------------------------------------------------------
    def mjcf_spec(self) -> mujoco.MjSpec:
        import mujoco

        if not self.mjcf_file.is_file():
            raise FileNotFoundError(f"ALPHA-alpha MJCF file {self.mjcf_file} does not exist")
        return mujoco.MjSpec.from_file(str(self.mjcf_file))

    @cached_property
    def _model(self) -> mujoco.MjModel:
        return self.mjcf_spec().compile()

    @cached_property
    def chain(self) -> Chain:
        return chain_from_model(self._model, self.mjcf_file)

    @cached_property
    def torque_limits(self) -> np.ndarray:
        """Per controlled joint [N m], gripper [N]: the motors' ctrlrange in the MJCF."""
        m = self._model
        return np.array([float(m.actuator(j).ctrlrange[1]) for j in self.joints])

    @cached_property
    def joint_ranges(self) -> np.ndarray:
        """(7, 2): the joint limits, gripper last [rad] / [m]."""
        return np.array([self._model.joint(j).range.copy() for j in self.joints])

    @cached_property
    def pad_half_size(self) -> np.ndarray:
        """(3,) half-extents of a finger pad [m], in the tcp frame's axes: the pads are centred on the tcp along z
        (the fingertips are pad_half_size[2] beyond it), their inner faces at +-gripper along y."""
        return self._model.geom("pad_l").size.copy()

    @property
    def grip_open(self) -> float:
        return float(self.joint_ranges[-1, 1] * GRIP_OPEN_FRACTION)

    @cached_property
    def q_home(self) -> np.ndarray:
        """The MJCF keyframe `home` (TCP forward and up, fingers pointing down), gripper open."""
        m = self._model
        key = m.key(HOME_KEY)
        q = np.array([key.qpos[m.jnt_qposadr[m.joint(j).id]] for j in ARM_JOINTS])
        return np.append(q, self.grip_open)

    # --- kinematics -------------------------------------------------------------------------------------------
    def _arm_q(self, q: np.ndarray) -> np.ndarray:
        q = np.asarray(q, dtype=float)
        if q.shape[-1] == len(self.joints):
            q = q[..., : self.n_arm]  # a full joint vector: the gripper does not move the TCP
        if q.shape[-1] != self.n_arm:
            raise ValueError(
                f"alpha arm: joint vectors need {self.n_arm} (or {len(self.joints)}) entries, got {q.shape}"
            )
        return q

    def _frames(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Joint origins (..., 6, 3), joint axes in the base frame (..., 6, 3), TCP position (..., 3) and
        rotation (..., 3, 3)."""
        c = self.chain
        lead = q.shape[:-1]
        p = np.zeros((*lead, 3))
        r = np.broadcast_to(np.eye(3), (*lead, 3, 3))
        origins, axes = [], []
        for i in range(self.n_arm):
            p = p + r @ c.body_pos[i]
            r = r @ c.body_rot[i]
            origins.append(p)
            axes.append(r @ c.axis[i])
            r = r @ axis_angle_mat(c.axis[i], q[..., i])
        tcp = p + r @ c.tcp_pos
        return np.stack(origins, -2), np.stack(axes, -2), tcp, r @ c.tcp_rot

    def fk(self, q: np.ndarray) -> np.ndarray:
        """(..., 6) joint angles (or the full 7 with the gripper) -> (..., 7) TCP poses (x, y, z, qw, qx, qy, qz)."""
        _, _, p, r = self._frames(self._arm_q(q))
        return np.concatenate([p, mat_to_quat(r)], axis=-1)

    def jacobian(self, q: np.ndarray) -> np.ndarray:
        """(..., 6, 6) geometric Jacobian of the TCP: rows (linear velocity, angular velocity) in the base frame."""
        o, z, p, _ = self._frames(self._arm_q(q))
        lin = _cross(z, p[..., None, :] - o)
        return np.concatenate([np.swapaxes(lin, -1, -2), np.swapaxes(z, -1, -2)], axis=-2)

    def _errors(self, q: np.ndarray, p_t: np.ndarray, r_t: np.ndarray):
        o, z, p, r = self._frames(q)
        e_p = p_t - p
        e_r = rotation_error(r_t, r)
        lin = _cross(z, p[..., None, :] - o)
        jac = np.concatenate([np.swapaxes(lin, -1, -2), np.swapaxes(z, -1, -2)], axis=-2)
        return e_p, e_r, jac

    def _solve(self, poses: np.ndarray, q0: np.ndarray, max_iter: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """DLS iterations on a flat batch (N, 7) from q0 (N, 6). Returns q, position and orientation error norms;
        only the samples not yet converged are iterated."""
        s, c = self.dls, self.chain
        p_t = poses[:, :3]
        r_t = quat_to_mat(poses[:, 3:])
        q = np.clip(q0.copy(), c.lower, c.upper)
        ep = np.full(len(q), np.inf)
        er = np.full(len(q), np.inf)
        active = np.arange(len(q))
        w = np.array([1.0, 1.0, 1.0, s.rot_weight, s.rot_weight, s.rot_weight])
        lam2 = s.damping**2 * np.eye(6)
        best = np.full(len(q), np.inf)
        since_best = np.zeros(len(q), dtype=int)
        for it in range(max_iter + 1):
            e_p, e_r, jac = self._errors(q[active], p_t[active], r_t[active])
            ep[active] = np.linalg.norm(e_p, axis=-1)
            er[active] = np.linalg.norm(e_r, axis=-1)
            new_cost = ep[active] + s.rot_weight * er[active]
            improved = new_cost < best[active] * (1 - s.stall)
            best[active] = np.minimum(best[active], new_cost)
            since_best[active] = np.where(improved, 0, since_best[active] + 1)
            stalled = since_best[active] >= s.patience
            done = ((ep[active] < s.tol_pos) & (er[active] < s.tol_rot)) | stalled
            active = active[~done]
            if len(active) == 0 or it == max_iter:
                break
            keep = ~done
            e = np.concatenate([e_p[keep], e_r[keep] * s.rot_weight], axis=-1)
            jw = jac[keep] * w[:, None]
            jjt = jw @ np.swapaxes(jw, -1, -2) + lam2
            dq = (np.swapaxes(jw, -1, -2) @ np.linalg.solve(jjt, e[..., None]))[..., 0]
            big = np.abs(dq).max(axis=-1, keepdims=True)
            dq = dq * np.minimum(1.0, s.max_step / np.maximum(big, 1e-12))
            q[active] = np.clip(q[active] + dq, c.lower, c.upper)
        return q, ep, er

    def _restart_seeds(self) -> np.ndarray:
        """Cold seeds tried in turn for poses the first seed does not reach: home, and home with the base
        turned a quarter and a half round each way (a target beside or behind the base)."""
        home = self.q_home[: self.n_arm]
        seeds = []
        for yaw in (0.0, np.pi / 2, -np.pi / 2, np.pi * 0.9, -np.pi * 0.9):
            q = home.copy()
            q[0] = yaw
            seeds.append(q)
        return np.clip(np.array(seeds), self.chain.lower, self.chain.upper)

    def _raise_unreachable(self, poses: np.ndarray, q: np.ndarray, ep: np.ndarray, er: np.ndarray, bad) -> None:
        i = int(np.flatnonzero(bad)[0])
        c = self.chain
        at_limit = [
            ARM_JOINTS[j] for j in range(self.n_arm) if q[i, j] <= c.lower[j] + 1e-6 or q[i, j] >= c.upper[j] - 1e-6
        ]
        limits = f"; at their limits: {', '.join(at_limit)}" if at_limit else ""
        raise UnreachableError(
            f"alpha arm: TCP pose {np.round(poses[i], 4).tolist()} is out of reach "
            f"(best: {ep[i] * 1000:.2f} mm, {er[i]:.4f} rad off{limits}; {int(bad.sum())} of {len(bad)} poses)"
        )

    def solve(self, poses: np.ndarray, q_seed: np.ndarray | None = None) -> IkResult:
        """`ik` without raising: the best joint angles found for each pose and how far they are from it.

        `q_seed` None: each pose independently, from home and then the restart seeds. `q_seed` of the poses'
        shape (..., 6): one seed per pose. `q_seed` (6,) with a path of poses (N, 7): the path is followed from
        the seed (sequentially at knots `knot_spacing` apart, then refined in one batch), so the solution
        stays on the seed's branch and moves smoothly."""
        poses = np.asarray(poses, dtype=float)
        if poses.shape[-1] != self.pose_dim:
            raise ValueError(
                f"alpha arm: poses need {self.pose_dim} entries (x, y, z, qw, qx, qy, qz), got {poses.shape}"
            )
        lead = poses.shape[:-1]
        flat = poses.reshape(-1, self.pose_dim)
        n = len(flat)
        if q_seed is not None:
            q_seed = self._arm_q(q_seed)
        if q_seed is not None and q_seed.ndim == 1 and poses.ndim == 2 and n > 1:
            q, ep, er = self._follow_path(flat, q_seed)
        elif q_seed is not None:
            seeds = np.broadcast_to(q_seed, (*lead, self.n_arm)).reshape(-1, self.n_arm)
            q, ep, er = self._solve(flat, seeds, self.dls.max_iter)
        else:
            q, ep, er = self._cold(flat)
        ok = (ep < self.dls.tol_pos) & (er < self.dls.tol_rot)
        return IkResult(q.reshape(*lead, self.n_arm), ep.reshape(lead), er.reshape(lead), ok.reshape(lead))

    def ik(self, poses: np.ndarray, q_seed: np.ndarray | None = None) -> np.ndarray:
        """(..., 7) TCP poses -> (..., 6) joint angles within the limits, to DlsSettings' tolerance (seeds as
        `solve`). Raises UnreachableError naming the first pose missed."""
        res = self.solve(poses, q_seed)
        if not res.ok.all():
            flat = np.asarray(poses, dtype=float).reshape(-1, self.pose_dim)
            self._raise_unreachable(
                flat,
                res.q.reshape(-1, self.n_arm),
                res.pos_err.reshape(-1),
                res.rot_err.reshape(-1),
                ~res.ok.reshape(-1),
            )
        return res.q

    def _cold(self, flat: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        s = self.dls
        q = np.empty((len(flat), self.n_arm))
        ep = np.full(len(flat), np.inf)
        er = np.full(len(flat), np.inf)
        todo = np.arange(len(flat))
        for seed in self._restart_seeds():
            qi, epi, eri = self._solve(flat[todo], np.broadcast_to(seed, (len(todo), self.n_arm)), s.max_iter)
            better = epi + s.rot_weight * eri < ep[todo] + s.rot_weight * er[todo]
            q[todo[better]], ep[todo[better]], er[todo[better]] = qi[better], epi[better], eri[better]
            todo = todo[(ep[todo] >= s.tol_pos) | (er[todo] >= s.tol_rot)]
            if len(todo) == 0:
                break
        return q, ep, er

    def _follow_path(self, flat: np.ndarray, q_seed: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        s = self.dls
        n = len(flat)
        dot = np.abs(np.sum(flat[1:, 3:] * flat[:-1, 3:], axis=-1)).clip(max=1.0)
        step = np.linalg.norm(np.diff(flat[:, :3], axis=0), axis=-1) + s.rot_weight * 2 * np.arccos(dot)
        along = np.concatenate([[0.0], np.cumsum(step)])
        n_knots = max(2, int(np.ceil(along[-1] / s.knot_spacing)) + 1)
        knots = np.unique(np.searchsorted(along, np.linspace(0.0, along[-1], n_knots)).clip(0, n - 1))
        knots = np.unique(np.concatenate([[0], knots, [n - 1]]))
        q_k = np.empty((len(knots), self.n_arm))
        q = q_seed
        for i, k in enumerate(knots):
            q = self._solve(flat[k : k + 1], q[None], s.max_iter)[0][0]
            q_k[i] = q
        jumps = np.abs(np.diff(np.vstack([q_seed, q_k]), axis=0)).max(axis=-1)
        if jumps.max(initial=0.0) > s.max_knot_jump:
            i = int(np.argmax(jumps))
            raise UnreachableError(
                f"alpha arm: the path jumps {jumps[i]:.2f} rad in joint space near pose "
                f"{np.round(flat[knots[i]], 4).tolist()} (a singularity or a joint limit on the way)"
            )
        # Refine at every refine_stride-th sample from the knots' interpolation, then at every sample from that:
        # the samples the interpolation already puts within tolerance drop out after one error evaluation.
        mid = np.unique(np.concatenate([np.arange(0, n, s.refine_stride), knots]))
        q_mid = self._solve(flat[mid], _interp_rows(mid, knots, q_k), s.max_iter)[0]
        return self._solve(flat, _interp_rows(np.arange(n), mid, q_mid), s.max_iter)

    def symmetric_grasp(self, pose: np.ndarray, q_ref: np.ndarray | None = None) -> np.ndarray:
        """The two-finger gripper grasps the same with its tcp frame turned half round about the fingers' axis:
        of `pose` (7,) and that twin, the one whose IK solution (seeded at `q_ref`, default home) lies nearer to
        `q_ref` in joint space (the wrist roll turns the short way, and away from its end stops). Raises
        UnreachableError if neither is reachable."""
        pose = np.asarray(pose, dtype=float)
        q_ref = self.q_home[: self.n_arm] if q_ref is None else self._arm_q(q_ref)
        twin = np.concatenate([pose[:3], quat_multiply(pose[3:], np.array([0.0, 0.0, 0.0, 1.0]))])
        res = self.solve(np.stack([pose, twin]), np.stack([q_ref, q_ref]))
        if not res.ok.any():
            self.ik(pose, q_ref)  # raises, naming the pose
        cost = np.where(res.ok, np.abs(res.q - q_ref).sum(axis=-1), np.inf)
        return (pose, twin)[int(np.argmin(cost))]

    def interpolate(self, start: np.ndarray, goal: np.ndarray, s: np.ndarray) -> np.ndarray:
        """Straight line in position, slerp in orientation, at path parameters s (N,) -> (N, 7). The caller
        applies the time scaling (minimum jerk) to s."""
        start, goal = np.asarray(start, dtype=float), np.asarray(goal, dtype=float)
        s = np.asarray(s, dtype=float)
        pos = start[:3] + s[:, None] * (goal[:3] - start[:3])
        return np.concatenate([pos, slerp(start[3:], goal[3:], s)], axis=-1)
