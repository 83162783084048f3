"""The bimanual base world: a table, two ALPHA-alpha leader/follower pairs and four cameras, as a `mujoco.MjSpec`.
The task modules (bihil.sim.cups, bihil.sim.pegs) add their objects to the returned spec.

World frame (assets/alpha_bimanual.xml): origin at the table centre, table top at z = 0, +z up; the operator's
side is -x, so "left" is +y. With the defaults of `BimanualWorld`:
- the left follower's base at (0, +0.30, 0), its forward (+x of its base) along -y; the right follower's at
  (0, -0.30, 0), facing +y: the two arms face each other across the table, 0.60 m apart, and both reach the
  centre (0.30 m from each base, the middle of a top-down grasp's reach of 0.12-0.38 m, tests/test_alpha_arm.py);
- the leaders: the same arms `leader_offset` (1.2 m towards the operator, behind the side camera) from their
  followers, with the same orientation (so a joint vector means the same pose on both), touching nothing, and in
  a geom group no camera draws;
- cameras: `top` straight down over the centre, `side` from the operator's side looking at the centre, and
  `left_gripper` / `right_gripper`: the followers' wrist cameras.

`ArmPair.base_pos` / `base_quat` are the attach frames of the followers (tests/test_alpha_arm.py checks the
compiled model's base bodies against them). Contact bits: objects and the table carry `OBJECT_CONTYPE` /
`OBJECT_CONAFFINITY`; each follower collides with the objects, the table and the other follower, not with
itself.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields
from typing import TYPE_CHECKING, Any

import numpy as np

from bihil.sim.alpha import AlphaArm, mat_to_quat
from bihil.sim.robot import ASSETS
from bihil.sim.task import ArmPair, Scene, pair_prefixes

if TYPE_CHECKING:
    import mujoco

WORLD_XML = ASSETS / "alpha_bimanual.xml"
PAIRS = ("left", "right")  # recording order
# recorded camera name -> MJCF camera name
CAMERAS = {
    "top": "top",
    "side": "side",
    "left_gripper": "left/follower/gripper_cam",
    "right_gripper": "right/follower/gripper_cam",
}
# Contact bits. Geoms collide when (contype_a & conaffinity_b) or (contype_b & conaffinity_a).
BIT_OBJECT, BIT_LEFT, BIT_RIGHT = 1, 2, 4
OBJECT_CONTYPE = BIT_OBJECT
OBJECT_CONAFFINITY = BIT_OBJECT | BIT_LEFT | BIT_RIGHT
ARM_BITS = {"left": (BIT_LEFT, BIT_OBJECT | BIT_RIGHT), "right": (BIT_RIGHT, BIT_OBJECT | BIT_LEFT)}
LEADER_GROUP = 5  # mjvOption shows geom groups 0-2 by default: a leader in group 5 is drawn by no camera


@dataclass(frozen=True)
class BimanualWorld:
    """Table, base and camera geometry [m, degrees for fovy]. Every field can be overridden from `task.scene`."""

    table_half_x: float = 0.40
    table_half_y: float = 0.55  # the bases stand on the table, 0.25 m in from its ends
    table_thickness: float = 0.02
    table_rgba: tuple[float, float, float, float] = (0.36, 0.38, 0.42, 1.0)  # the balls scene's dark mat
    base_x: float = 0.0
    base_y: float = 0.30  # each follower's distance from the centre line
    leader_offset: tuple[float, float, float] = (-1.2, 0.0, 0.0)
    # Top camera: at 0.65 m with fovy 60 the 4:3 image spans about x +-0.38 m, y +-0.50 m of the table: both
    # bases and the whole shared workspace.
    top_camera_height: float = 0.65
    top_camera_fovy: float = 60.0
    side_camera_pos: tuple[float, float, float] = (-0.60, 0.0, 0.40)
    side_camera_target: tuple[float, float, float] = (0.0, 0.0, 0.05)
    side_camera_fovy: float = 55.0

    @classmethod
    def take(cls, scene_cfg: dict[str, Any]) -> tuple[BimanualWorld, dict[str, Any]]:
        """This world from the keys of `task.scene` it knows; the rest (the task's own keys) is returned."""
        known = {f.name for f in fields(cls)}
        mine = {k: tuple(v) if isinstance(v, list) else v for k, v in scene_cfg.items() if k in known}
        return cls(**mine), {k: v for k, v in scene_cfg.items() if k not in known}

    def base_pose(self, pair: str) -> tuple[tuple[float, float, float], tuple[float, float, float, float]]:
        """(position, world-from-base quaternion) of a follower's base: facing the other arm across the table."""
        side = {"left": 1.0, "right": -1.0}[pair]
        yaw = -side * math.pi / 2  # left: base x along -y; right: along +y
        return (self.base_x, side * self.base_y, 0.0), (math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2))


def look_at_quat(pos: np.ndarray, target: np.ndarray) -> np.ndarray:
    """A camera quaternion looking from `pos` at `target` with the image upright (world +z up in the image).
    MuJoCo cameras look along their -z, image right = +x, image up = +y."""
    f = np.asarray(target, dtype=float) - np.asarray(pos, dtype=float)
    f /= np.linalg.norm(f)
    x = np.cross(f, [0.0, 0.0, 1.0])
    if np.linalg.norm(x) < 1e-9:
        raise ValueError(f"camera at {list(pos)} looks straight down at {list(target)}: no upright image")
    x /= np.linalg.norm(x)
    z = -f
    return mat_to_quat(np.stack([x, np.cross(z, x), z], axis=-1))


def attach_alpha(
    world: mujoco.MjSpec,
    arm: AlphaArm,
    prefix: str,
    pos: tuple[float, float, float],
    quat: tuple[float, float, float, float],
    *,
    bits: tuple[int, int] | None,
) -> None:
    """Attach one copy of the arm at (pos, quat) with every name prefixed. `bits` (contype, conaffinity) go on the
    collision geoms of a follower (its visual geoms stay contact-free); `bits=None` makes a leader: no contact,
    every geom in LEADER_GROUP, no camera. The arm file's keyframe is dropped (the simulator sets the start)."""
    child = arm.mjcf_spec()
    for geom in child.geoms:
        collides = geom.contype != 0 or geom.conaffinity != 0
        if bits is None:
            geom.contype, geom.conaffinity, geom.group = 0, 0, LEADER_GROUP
        elif collides:
            geom.contype, geom.conaffinity = bits
    for key in list(child.keys):
        child.delete(key)
    if bits is None:
        for cam in list(child.cameras):
            child.delete(cam)
    frame = world.worldbody.add_frame(pos=list(pos), quat=list(quat))
    world.attach(child, prefix=prefix, frame=frame)


def build_world(world: BimanualWorld, camera_cfg: dict[str, Any], arm: AlphaArm | None = None) -> Scene:
    """The base world as a Scene: spec (table, four arms, four cameras), the two pairs, the camera map and
    `facts["world"]` (this world's geometry). The task adds its objects to `scene.spec` and its facts."""
    import mujoco

    arm = arm or AlphaArm()
    spec = mujoco.MjSpec.from_file(str(WORLD_XML))
    w, h = int(camera_cfg["width"]), int(camera_cfg["height"])
    spec.visual.global_.offwidth, spec.visual.global_.offheight = w * len(CAMERAS), h
    table = spec.geom("table")
    table.size = [world.table_half_x, world.table_half_y, world.table_thickness / 2]
    table.pos = [0.0, 0.0, -world.table_thickness / 2]
    table.rgba = list(world.table_rgba)
    table.contype, table.conaffinity = OBJECT_CONTYPE, OBJECT_CONAFFINITY
    top = spec.camera("top")
    top.pos, top.fovy = [0.0, 0.0, world.top_camera_height], world.top_camera_fovy
    side = spec.camera("side")
    side.pos, side.fovy = list(world.side_camera_pos), world.side_camera_fovy
    side.quat = look_at_quat(np.array(world.side_camera_pos), np.array(world.side_camera_target)).tolist()
    pairs = {}
    for name in PAIRS:
        pos, quat = world.base_pose(name)
        leader, follower = pair_prefixes(name)
        pairs[name] = ArmPair(name, leader, follower, arm, pos, quat)
        attach_alpha(spec, arm, follower, pos, quat, bits=ARM_BITS[name])
        leader_pos = tuple(float(a + b) for a, b in zip(pos, world.leader_offset, strict=True))
        attach_alpha(spec, arm, leader, leader_pos, quat, bits=None)
    facts = {"world": {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(world).items()}}
    return Scene(spec=spec, pairs=pairs, cameras=dict(CAMERAS), facts=facts)
