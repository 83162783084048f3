"""What a task module under `bihil.sim` provides, so adding a task is a `conf/task/` file plus one module.

A task module exposes:
- `build_scene(scene_cfg, configuration, rng, camera_cfg) -> Scene`: the MJCF of the whole world (leader
  and follower arm pairs, objects, cameras) with its randomised facts;
- `make_plan(scene, subtasks, operator_cfg, rng) -> list[SubtaskPlan]`: what the scripted operator does;
- `subtask_checks(model, scene) -> dict[subtask name, Callable[[MjData], bool]]`: one predicate on the
  simulator state per subtask;
- `failure_check(model, scene) -> Callable[[MjData], str | None]`: an unrecoverable failure, described.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from dataclasses import dataclass, field
from types import ModuleType
from typing import Any

import numpy as np

GRIP_OPEN = "open"
GRIP_CLOSE = "close"


@dataclass(frozen=True)
class Waypoint:
    """A TCP target (x, y, z, pitch) of the follower's arm in its base frame, reached over `duration`
    seconds along a minimum-jerk path, with the hand opening or squeezing the gripper meanwhile.
    `contact`: the target lies beyond an obstacle (pushing or pulling against it), so the hand does
    not wait to converge; it holds for `dwell` seconds instead."""

    pose: tuple[float, float, float, float]
    grip: str
    duration: float
    contact: bool = False
    dwell: float = 0.0


@dataclass
class SubtaskPlan:
    name: str
    instruction: str
    waypoints: list[Waypoint]


@dataclass
class ArmPair:
    """MJCF name prefixes of one leader/follower pair and the follower base pose (x, y, z, yaw)."""

    leader: str
    follower: str
    follower_base: tuple[float, float, float]


@dataclass
class Scene:
    xml: str
    pairs: dict[str, ArmPair]  # "" for a unimanual task; "left"/"right" for bimanual ones
    cameras: dict[str, str]  # recorded camera name -> MJCF camera name
    facts: dict[str, Any] = field(default_factory=dict)  # randomised object positions etc. (JSON-able)


SubtaskCheck = Callable[[Any], bool]


def load_task_module(module_name: str) -> ModuleType:
    """Import a task module and check it provides the task interface."""
    try:
        mod = importlib.import_module(module_name)
    except ModuleNotFoundError as err:
        raise ValueError(f"task.sim_module '{module_name}' cannot be imported: {err}") from err
    missing = [f for f in ("build_scene", "make_plan", "subtask_checks", "failure_check") if not hasattr(mod, f)]
    if missing:
        raise ValueError(f"task module '{module_name}' lacks {missing} (see bihil/sim/task.py)")
    return mod


def jitter(rng: np.random.Generator, scale: float, n: int = 1) -> np.ndarray:
    """Uniform noise in [-scale, scale]: small seeded variation of positions."""
    return rng.uniform(-scale, scale, size=n)
