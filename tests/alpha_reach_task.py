"""A test-only task module (not under conf/task/): the bimanual base world of bihil.sim.bimanual with its two
ALPHA-alpha pairs and one box on the table. Both hands reach for world points above the table with the fingers
pointing straight down, then the left one alone picks the box up. It runs the ALPHA arm through the simulator's
own operator, controllers and recording (tests/test_alpha_arm.py)."""

from __future__ import annotations

from typing import Any

import mujoco
import numpy as np

from bihil.sim.alpha import tool_quat
from bihil.sim.bimanual import OBJECT_CONAFFINITY, OBJECT_CONTYPE, BimanualWorld, build_world
from bihil.sim.task import GRIP_CLOSE, GRIP_OPEN, Scene, SubtaskPlan, Waypoint, world_to_base, world_to_base_quat

# World targets of the TCPs, fingers down and closing along the world's x axis.
TARGETS = {"reach_both": {"left": (0.08, 0.08, 0.08), "right": (-0.08, -0.06, 0.10)}}
DOWN = tool_quat([0.0, 0.0, -1.0], [1.0, 0.0, 0.0])
REACHED_M = 0.01
SECONDS = 1.0
# A 30 mm, 50 g box in front of the left arm; grasped with the tcp 25 mm up (the pads, 40 mm long, clear the
# table by 5 mm and hold the box's upper 25 mm), lifted to 0.10 m.
BOX_XY, BOX_HALF, BOX_MASS = (-0.06, 0.06), 0.015, 0.05
GRASP_Z, HOVER_Z, LIFT_Z = 0.025, 0.08, 0.10
LIFTED_Z = 0.05  # box centre above the table for "picked"


def build_scene(scene_cfg: dict[str, Any], configuration: str, rng: np.random.Generator, camera_cfg, jitter_m):
    world, rest = BimanualWorld.take(scene_cfg)
    if rest:
        raise ValueError(f"alpha_reach_task: task.scene has unknown keys {sorted(rest)}")
    scene = build_world(world, camera_cfg)
    box = scene.spec.worldbody.add_body(name="box", pos=[*BOX_XY, BOX_HALF])
    box.add_freejoint(name="box")
    box.add_geom(
        name="box",
        type=mujoco.mjtGeom.mjGEOM_BOX,
        size=[BOX_HALF] * 3,
        mass=BOX_MASS,
        rgba=[0.9, 0.3, 0.1, 1],
        condim=4,
        friction=[1.0, 0.01, 0.001],
        contype=OBJECT_CONTYPE,
        conaffinity=OBJECT_CONAFFINITY,
    )
    scene.facts["targets"] = TARGETS
    return scene


def _down(scene: Scene, p: str, xyz) -> tuple[float, ...]:
    pair = scene.pairs[p]
    pose = np.concatenate([world_to_base(pair, xyz), world_to_base_quat(pair, DOWN)])
    return tuple(pair.arm.symmetric_grasp(pose).tolist())


def make_plan(scene: Scene, subtasks, operator_cfg, rng) -> list[SubtaskPlan]:
    steps = {
        "reach_both": {
            p: [Waypoint(_down(scene, p, xyz), GRIP_OPEN, SECONDS)] for p, xyz in TARGETS["reach_both"].items()
        },
        "pick_box": {
            "left": [
                Waypoint(_down(scene, "left", (*BOX_XY, HOVER_Z)), GRIP_OPEN, SECONDS),
                Waypoint(_down(scene, "left", (*BOX_XY, GRASP_Z)), GRIP_OPEN, 1.0),
                Waypoint(_down(scene, "left", (*BOX_XY, GRASP_Z)), GRIP_CLOSE, 0.6, contact=True, dwell=0.2),
                Waypoint(_down(scene, "left", (*BOX_XY, LIFT_Z)), GRIP_CLOSE, 1.0),
            ]
        },
    }
    return [SubtaskPlan(sub["name"], sub["instruction"], steps[sub["name"]]) for sub in subtasks]


def subtask_checks(model, scene: Scene):
    tcp = {p: model.site(pair.follower + "tcp").id for p, pair in scene.pairs.items()}

    def reached(name):
        return lambda data: all(
            np.linalg.norm(data.site_xpos[tcp[p]] - np.array(xyz)) < REACHED_M for p, xyz in TARGETS[name].items()
        )

    box = model.body("box").id
    return {"reach_both": reached("reach_both"), "pick_box": lambda data: data.xpos[box][2] > LIFTED_Z}


def failure_check(model, scene: Scene):
    return lambda data: None
