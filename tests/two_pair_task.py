"""A test-only task module (not under conf/task/): two 4-DOF arm pairs, `left` at the world origin and `right`
0.5 m away, turned half round to face it, over an empty table. The hands reach for world points: first the
left hand alone (the right one holds), then both at once. It exercises what a bimanual task needs of the
simulator (named pairs, one controller and one hand each, base poses, per-pair recording) without the
ALPHA arm or any objects."""

from __future__ import annotations

import math
from typing import Any

import mujoco
import numpy as np

from bihil.sim.robot import ArmContacts, OmxArm, attach_arm
from bihil.sim.task import GRIP_OPEN, ArmPair, Scene, SubtaskPlan, Waypoint, pair_prefixes, world_to_base

BASES = {"left": ((0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0)), "right": ((0.5, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0))}
# World targets of the TCPs, reached with the wrist pointing down (pitch pi in the base frame).
TARGETS = {
    "reach_left": {"left": (0.2, 0.08, 0.06)},
    "reach_both": {"left": (0.22, -0.05, 0.08), "right": (0.28, 0.06, 0.07)},
}
REACHED_M = 0.01


def build_scene(scene_cfg: dict[str, Any], configuration: str, rng: np.random.Generator, camera_cfg, jitter_m):
    world = mujoco.MjSpec()
    world.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    # the followers touch the floor, not each other or themselves (contype 2 & conaffinity 1 = 0)
    world.worldbody.add_geom(type=mujoco.mjtGeom.mjGEOM_PLANE, size=[1, 1, 0.1], contype=1, conaffinity=2)
    pairs = {}
    arm = OmxArm()
    for name, (pos, quat) in BASES.items():
        pair = ArmPair(name, *pair_prefixes(name), arm, pos, quat)
        attach_arm(world, arm, pair.follower, pos, quat, ArmContacts(2, 1, 1), keep_cameras=True)
        attach_arm(
            world, arm, pair.leader, (pos[0], pos[1] - 0.9, pos[2]), quat, ArmContacts(0, 0, 3), keep_cameras=False
        )
        pairs[name] = pair
    return Scene(spec=world, pairs=pairs, cameras={}, facts={"targets": TARGETS})


def make_plan(scene: Scene, subtasks, operator_cfg, rng) -> list[SubtaskPlan]:
    plan = []
    for sub in subtasks:
        hands = {}
        for p, xyz in TARGETS[sub["name"]].items():
            base = world_to_base(scene.pairs[p], xyz).tolist()
            hands[p] = [Waypoint((*base, math.pi), GRIP_OPEN, 1.5)]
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
