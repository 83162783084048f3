"""A test-only task module (not under conf/task/): the bimanual base world of bihil.sim.bimanual with its two
ALPHA-alpha pairs, over an empty table. Both hands reach for world points above the table with the fingers
pointing straight down, then the left one alone moves on. It runs the ALPHA arm through the simulator's own
operator, controllers and recording (tests/test_alpha_arm.py)."""

from __future__ import annotations

from typing import Any

import numpy as np

from bihil.sim.alpha import tool_quat
from bihil.sim.bimanual import BimanualWorld, build_world
from bihil.sim.task import GRIP_OPEN, Scene, SubtaskPlan, Waypoint, world_to_base, world_to_base_quat

# World targets of the TCPs, fingers down and closing along the world's x axis.
TARGETS = {
    "reach_both": {"left": (0.08, 0.08, 0.08), "right": (-0.08, -0.06, 0.10)},
    "reach_left": {"left": (-0.05, 0.12, 0.06)},
}
DOWN = tool_quat([0.0, 0.0, -1.0], [1.0, 0.0, 0.0])
REACHED_M = 0.01
SECONDS = 1.5


def build_scene(scene_cfg: dict[str, Any], configuration: str, rng: np.random.Generator, camera_cfg, jitter_m):
    world, rest = BimanualWorld.take(scene_cfg)
    if rest:
        raise ValueError(f"alpha_reach_task: task.scene has unknown keys {sorted(rest)}")
    scene = build_world(world, camera_cfg)
    scene.facts["targets"] = TARGETS
    return scene


def make_plan(scene: Scene, subtasks, operator_cfg, rng) -> list[SubtaskPlan]:
    plan = []
    for sub in subtasks:
        hands = {}
        for p, xyz in TARGETS[sub["name"]].items():
            pair = scene.pairs[p]
            pose = np.concatenate([world_to_base(pair, xyz), world_to_base_quat(pair, DOWN)])
            hands[p] = [Waypoint(tuple(pair.arm.symmetric_grasp(pose).tolist()), GRIP_OPEN, SECONDS)]
        plan.append(SubtaskPlan(sub["name"], sub["instruction"], hands))
    return plan


def subtask_checks(model, scene: Scene):
    tcp = {p: model.site(pair.follower + "tcp").id for p, pair in scene.pairs.items()}

    def reached(name):
        return lambda data: all(
            np.linalg.norm(data.site_xpos[tcp[p]] - np.array(xyz)) < REACHED_M for p, xyz in TARGETS[name].items()
        )

    return {name: reached(name) for name in TARGETS}


def failure_check(model, scene: Scene):
    return lambda data: None
