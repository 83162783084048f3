"""The arm as the simulator sees it: an `ArmModel` (joints, limits, kinematics, its MJCF file), and the
placing of one arm's copies into a world with `mujoco.MjSpec.attach`.

Poses are in the arm's BASE frame; `pose_dim` says what a pose holds (4 for the OpenMANIPULATOR-X: x, y, z
and the wrist pitch; 7 for a 6-DOF arm: x, y, z and a unit quaternion w, x, y, z). Joint vectors hold the
arm's joints and the gripper LAST. The TCP is a site named `tcp` in the arm's MJCF.

mujoco is imported inside the functions that need it: `bihil.sim.episode.SimWorld` picks the GL backend
before mujoco is first imported (bihil.sim.gl).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Protocol, runtime_checkable

import numpy as np

from bihil.sim.arm import ARM_JOINTS, ArmSpec
from bihil.sim.kinematics import forward_kinematics, inverse_kinematics

if TYPE_CHECKING:
    import mujoco

ASSETS = Path(__file__).parent / "assets"
# The gripper's "open" target, as a fraction of its range: a little short of the end stop, so the hand does not
# push the finger into its limit (the operator converges on it within 4 mm, ScriptedOperator).
GRIP_OPEN_FRACTION = 0.85


@runtime_checkable
class ArmModel(Protocol):
    """What the simulator, the operator and a task need of an arm."""

    name: str  # "omx" (OpenMANIPULATOR-X, 4-DOF) | "alpha" (ALPHA-alpha, 6-DOF)
    joints: tuple[str, ...]  # controlled joint names without prefix, gripper last
    pose_dim: int  # entries of a TCP pose in the base frame
    torque_limits: np.ndarray  # per controlled joint [N m] / gripper [N]
    grip_open: float  # gripper joint value "open" used by the operator
    q_home: np.ndarray  # the joint vector (gripper last) both arms of a pair start in and the hand returns to

    def ik(self, poses: np.ndarray, q_seed: np.ndarray | None = None) -> np.ndarray:
        """(..., pose_dim) -> (..., n_arm) joint angles (gripper excluded); raises ValueError if unreachable."""
        ...

    def fk(self, q: np.ndarray) -> np.ndarray:
        """(..., n_arm) -> (..., pose_dim)."""
        ...

    def interpolate(self, start: np.ndarray, goal: np.ndarray, s: np.ndarray) -> np.ndarray:
        """The hand's path between two poses at path parameters s in [0, 1], (N,) -> (N, pose_dim)."""
        ...

    def mjcf_spec(self) -> mujoco.MjSpec:
        """One arm, names without prefix, from its MJCF file (with default classes)."""
        ...


def _to_cyl(pose: np.ndarray) -> np.ndarray:
    x, y, z, p = pose
    return np.array([math.atan2(y, x), math.hypot(x, y), z, p])


def _from_cyl(c: np.ndarray) -> np.ndarray:
    yaw, r, z, p = np.moveaxis(c, -1, 0)
    return np.stack([r * np.cos(yaw), r * np.sin(yaw), z, p], axis=-1)


def _omx_home() -> tuple[float, float, float, float]:
    """The start pose of the OpenMANIPULATOR-X: TCP up and back, wrist level."""
    return (0.18, 0.0, 0.16, math.pi / 2)


@dataclass(frozen=True, eq=False)
class OmxArm:
    """The 4-DOF OpenMANIPULATOR-X (assets/omx.xml) with its closed-form kinematics (bihil.sim.kinematics).
    The hand moves it along straight lines in cylindrical coordinates (yaw, radius, height, pitch), the
    shorter way round in yaw: the base joint turns, the arm reaches, as a person steers this arm."""

    spec: ArmSpec = field(default_factory=ArmSpec)
    home_tcp: tuple[float, float, float, float] = field(default_factory=_omx_home)
    name: str = "omx"
    joints: tuple[str, ...] = ARM_JOINTS
    pose_dim: int = 4
    mjcf_file: Path = ASSETS / "omx.xml"

    @property
    def torque_limits(self) -> np.ndarray:
        return np.array(self.spec.torque_limits)

    @property
    def grip_open(self) -> float:
        return self.spec.ranges[-1][1] * GRIP_OPEN_FRACTION

    @property
    def q_home(self) -> np.ndarray:
        return np.append(self.ik(np.array(self.home_tcp)), self.grip_open)

    def ik(self, poses: np.ndarray, q_seed: np.ndarray | None = None) -> np.ndarray:
        return inverse_kinematics(self.spec, poses)  # closed form: no seed needed (elbow up)

    def fk(self, q: np.ndarray) -> np.ndarray:
        return forward_kinematics(self.spec, q)

    def interpolate(self, start: np.ndarray, goal: np.ndarray, s: np.ndarray) -> np.ndarray:
        a, b = _to_cyl(np.asarray(start, dtype=float)), _to_cyl(np.asarray(goal, dtype=float))
        b[0] = a[0] + (b[0] - a[0] + math.pi) % (2 * math.pi) - math.pi  # the shorter way round in yaw
        return _from_cyl(a + np.asarray(s, dtype=float)[:, None] * (b - a))

    def mjcf_spec(self) -> mujoco.MjSpec:
        import mujoco

        return mujoco.MjSpec.from_file(str(self.mjcf_file))


# --- placing arms into a world --------------------------------------------------------------------------


@dataclass(frozen=True)
class ArmContacts:
    """How an attached arm's geoms collide and show: MuJoCo contact bits and the visual group."""

    contype: int
    conaffinity: int
    group: int


def attach_arm(
    world: mujoco.MjSpec,
    arm: ArmModel,
    prefix: str,
    pos: tuple[float, float, float],
    quat: tuple[float, float, float, float],
    contacts: ArmContacts,
    *,
    keep_cameras: bool,
) -> None:
    """Attach one copy of `arm` to the world body at (pos, quat), every name prefixed (e.g. "left/leader/").
    Every geom of the copy gets `contacts`; `keep_cameras=False` removes the arm's cameras (a leader's)."""
    child = arm.mjcf_spec()
    for geom in child.geoms:
        geom.contype, geom.conaffinity, geom.group = contacts.contype, contacts.conaffinity, contacts.group
    if not keep_cameras:
        for cam in list(child.cameras):
            child.delete(cam)
    frame = world.worldbody.add_frame(pos=list(pos), quat=list(quat))
    world.attach(child, prefix=prefix, frame=frame)
