"""What a task module under `bihil.sim` provides, so adding a task is a `conf/task/` file plus one module.

The task interface is the `Task` Protocol below (tests/test_sim.py checks every `conf/task/*.yaml`'s module
against it). The world holds named leader/follower arm pairs (`ArmPair`): `""` for a unimanual task,
`"left"` / `"right"` for a bimanual one. Each pair has its own arm model, base pose, bilateral controller,
scripted hand and recorded topics; the plan of each subtask says which pair's hand acts.
"""

from __future__ import annotations

import dataclasses
import importlib
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from types import ModuleType
from typing import TYPE_CHECKING, Any, Protocol, runtime_checkable

import numpy as np

from bihil.sim.alpha import quat_multiply, quat_to_mat

if TYPE_CHECKING:
    import mujoco

    from bihil.sim.robot import ArmModel

GRIP_OPEN = "open"
GRIP_CLOSE = "close"
UNIMANUAL = ""  # the name of the one pair of a unimanual task
LEADER, FOLLOWER = "leader", "follower"


@dataclass(frozen=True)
class Waypoint:
    """A TCP target of a follower's arm in its BASE frame (the arm model's `pose_dim` entries: x, y, z, pitch
    for the 4-DOF arm; x, y, z, qw, qx, qy, qz for a 6-DOF one), reached over `duration` seconds along a
    minimum-jerk path, with the hand opening or squeezing the gripper meanwhile. `contact`: the target lies
    beyond an obstacle (pushing or pulling against it), so the hand does not wait to converge; it holds for
    `dwell` seconds instead."""

    pose: tuple[float, ...]
    grip: str
    duration: float
    contact: bool = False
    dwell: float = 0.0
    # The person looks again as this waypoint starts: the subtask's `refine` plans it and the rest from the
    # state then (a subtask without `refine` ignores it).
    look: bool = False
    # A careful move: the hand drives no wobble during it (`sim.operator.wobble_*`), as a person steadies the
    # last centimetres of a fine approach; an offset from the moves before still fades.
    steady: bool = False


@dataclass
class SubtaskPlan:
    """One annotated subtask. `waypoints`: pair name -> that pair's hand's waypoints, in order. The named hands
    run concurrently on the shared clock; the subtask ends when every named hand has finished (and passed the
    retry check). A pair not named holds its last pose and grip."""

    name: str
    instruction: str
    waypoints: dict[str, list[Waypoint]]
    # What the person sees, planned from: (the simulator's state, the index of the waypoint about to start: 0 as
    # the subtask starts, then each `look` waypoint's; whether to plan now, not wait) -> pair name -> the waypoints
    # from that index on, replacing the plan's, or None at a look: wait, the hand holding still (asked again each
    # step until the operator's `converge_timeout_s` says now). None here: the plan made at the start stands.
    refine: Callable[[Any, int, bool], dict[str, list[Waypoint]] | None] | None = None
    # A first try that misses (the hand closes where the object is not), pair name -> waypoints, run instead of
    # `waypoints` with probability `sim.operator.fumble_prob` the first time the subtask starts; the retry that
    # follows runs the plan. None: this subtask is never fumbled.
    fumble: dict[str, list[Waypoint]] | None = None


@dataclass(frozen=True)
class ArmPair:
    """One leader/follower pair: MJCF name prefixes, the arm model both copies are, and the follower's base
    pose in the world (the leader's copy stands off-scene; targets are in the base frame either way)."""

    name: str  # "" | "left" | "right"
    leader: str  # MJCF prefix, e.g. "leader/" or "left/leader/"
    follower: str  # e.g. "follower/" or "left/follower/"
    arm: ArmModel
    base_pos: tuple[float, float, float]  # world position of the follower's base
    base_quat: tuple[float, float, float, float]  # world-from-base rotation (w, x, y, z)

    def arm_names(self) -> tuple[str, str]:
        """(leader, follower) as recordings name them: "leader"/"follower", or "left/leader"/... ."""
        return arm_name(self.name, LEADER), arm_name(self.name, FOLLOWER)


def arm_name(pair: str, role: str) -> str:
    """A recorded arm's name: its role, under its pair's name for a bimanual task ("left/follower")."""
    return f"{pair}/{role}" if pair else role


def pair_prefixes(pair: str) -> tuple[str, str]:
    """The MJCF prefixes of a pair's (leader, follower) copies: "leader/", or "left/leader/" ..."""
    return arm_name(pair, LEADER) + "/", arm_name(pair, FOLLOWER) + "/"


@dataclass
class Scene:
    """One episode's world. `spec`: the whole world as a `mujoco.MjSpec` (arms attached, objects, cameras),
    compiled once by the simulator."""

    spec: mujoco.MjSpec
    pairs: dict[str, ArmPair]  # "" for a unimanual task; "left"/"right" for bimanual ones, in recording order
    cameras: dict[str, str]  # recorded camera name -> MJCF camera name
    facts: dict[str, Any] = field(default_factory=dict)  # randomised object positions etc. (JSON-able)


SubtaskCheck = Callable[[Any], bool]  # MjData -> done?
FailureCheck = Callable[[Any], "str | None"]  # MjData -> what went wrong, or None


@runtime_checkable
class Task(Protocol):
    """What a task module (bihil.sim.balls, bihil.sim.cups, bihil.sim.pegs) provides."""

    def build_scene(
        self,
        scene_cfg: dict[str, Any],
        configuration: str,
        rng: np.random.Generator,
        camera_cfg: dict[str, Any],
        jitter_m: float,
    ) -> Scene:
        """The world of one episode (`task.scene` parameters, a configuration, seeded variation of jitter_m)."""
        ...

    def make_plan(
        self, scene: Scene, subtasks: list[dict[str, Any]], operator_cfg: dict[str, Any], rng: np.random.Generator
    ) -> list[SubtaskPlan]:
        """What the scripted operator does: one SubtaskPlan per subtask of the config, in its order."""
        ...

    def subtask_checks(self, model: mujoco.MjModel, scene: Scene) -> dict[str, SubtaskCheck]:
        """One predicate on the simulator state per subtask name."""
        ...

    def failure_check(self, model: mujoco.MjModel, scene: Scene) -> FailureCheck:
        """An unrecoverable failure, described."""
        ...


TASK_FUNCTIONS = ("build_scene", "make_plan", "subtask_checks", "failure_check")


def scene_kwargs(cls: type, scene_cfg: dict[str, Any], task: str, known_extra: frozenset[str] = frozenset()) -> dict:
    """`task.scene` as keyword arguments of a scene dataclass (lists as tuples); an unknown key is refused by
    name. Keys in `known_extra` belong to the caller and are left out."""
    known = {f.name for f in dataclasses.fields(cls)}
    unknown = set(scene_cfg) - known - known_extra
    if unknown:
        raise ValueError(f"task.scene has unknown keys {sorted(unknown)} for the {task} scene; known: {sorted(known)}")
    return {k: tuple(v) if isinstance(v, list | tuple) else v for k, v in scene_cfg.items() if k in known}


def load_task_module(module_name: str) -> ModuleType:
    """Import a task module and check it provides the `Task` interface."""
    try:
        mod = importlib.import_module(module_name)
    except ModuleNotFoundError as err:
        raise ValueError(f"task.sim_module '{module_name}' cannot be imported: {err}") from err
    missing = [f for f in TASK_FUNCTIONS if not callable(getattr(mod, f, None))]
    if missing:
        raise ValueError(f"task module '{module_name}' lacks {missing} (see bihil/sim/task.py)")
    return mod


def jitter(rng: np.random.Generator, scale: float, n: int = 1) -> np.ndarray:
    """Uniform noise in [-scale, scale]: small seeded variation of positions."""
    return rng.uniform(-scale, scale, size=n)


def angle_between(u: np.ndarray, v: np.ndarray) -> float:
    """The angle [rad] between unit vectors: their dot product clipped to [-1, 1] first (rounding takes it past
    -1 for opposite axes, a cup knocked upside down, and acos refuses that)."""
    return math.acos(max(-1.0, min(1.0, float(np.dot(u, v)))))


# --- world <-> base frames -------------------------------------------------------------------------------


def world_to_base(pair: ArmPair, xyz_world: Sequence[float] | np.ndarray) -> np.ndarray:
    """A world point (..., 3) in the pair's base frame: R^T (p - base_pos). The identity pose returns the very
    same floats (balls' follower stands at the world origin)."""
    p = np.asarray(xyz_world, dtype=float)
    if tuple(pair.base_quat) == (1.0, 0.0, 0.0, 0.0) and not any(pair.base_pos):
        return p.copy()
    return (p - np.asarray(pair.base_pos, dtype=float)) @ quat_to_mat(pair.base_quat)


def base_to_world(pair: ArmPair, xyz_base: Sequence[float] | np.ndarray) -> np.ndarray:
    """The inverse of `world_to_base`: R p + base_pos."""
    p = np.asarray(xyz_base, dtype=float)
    return p @ quat_to_mat(pair.base_quat).T + np.asarray(pair.base_pos, dtype=float)


def world_to_base_quat(pair: ArmPair, quat_world: Sequence[float]) -> np.ndarray:
    """A world orientation (w, x, y, z) in the pair's base frame: conj(base_quat) * quat_world."""
    w, x, y, z = np.asarray(pair.base_quat, dtype=float) / np.linalg.norm(pair.base_quat)
    return quat_multiply((w, -x, -y, -z), np.asarray(quat_world, dtype=float))
