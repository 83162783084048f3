"""Put-Three-Balls-in-Drawer: a cabinet with three drawers, three balls, one arm pair, two cameras.

World frame: the follower's base at the origin, the table top at z = 0, the cabinet in front (+x) with
its drawers sliding out towards the robot. Green goes into the top drawer, red into the middle,
white into the bottom, in that order. Configuration `left`: green on the left (+y), white on the right;
`right`: the two swap, so which side to reach for first is only visible in the images.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, replace
from typing import Any

import mujoco
import numpy as np

from bihil.sim.robot import ASSETS, ArmContacts, OmxArm, attach_arm
from bihil.sim.task import (
    GRIP_CLOSE,
    GRIP_OPEN,
    UNIMANUAL,
    ArmPair,
    Scene,
    SubtaskPlan,
    Waypoint,
    jitter,
    pair_prefixes,
    scene_kwargs,
    world_to_base,
)

DRAWERS = ("top", "middle", "bottom")
CAMERAS = {"top": "top", "gripper": "follower/gripper_cam"}  # recorded name -> MJCF camera
BALL_FOR_DRAWER = {"top": "green", "middle": "red", "bottom": "white"}
BALL_RGBA = {"green": "0.1 0.75 0.2 1", "red": "0.85 0.1 0.1 1", "white": "0.95 0.95 0.95 1"}

# Contact bits: cabinet and drawers never touch each other (the slide joint guides the drawer), while
# balls, the table and the follower arm touch everything; the arm does not collide with itself.
BIT_BALL, BIT_CABINET, BIT_DRAWER, BIT_ARM = 1, 2, 4, 8
# The follower in the scene (visual group 1); the leader off-scene, touching nothing, in a group no camera shows.
FOLLOWER_CONTACTS = ArmContacts(contype=BIT_ARM, conaffinity=BIT_BALL | BIT_CABINET | BIT_DRAWER, group=1)
LEADER_CONTACTS = ArmContacts(contype=0, conaffinity=0, group=3)
FOLLOWER_BASE = (0.0, 0.0, 0.0)
IDENTITY_QUAT = (1.0, 0.0, 0.0, 0.0)
LEADER_OFFSET = (0.0, -0.9, 0.0)  # the leader's base from the follower's: out of the cameras' view


@dataclass(frozen=True)
class BallsScene:
    """Scene geometry [m]. Every field can be overridden from `task.scene` in the config."""

    cabinet_front_x: float = 0.32
    drawer_width: float = 0.13
    drawer_depth: float = 0.11
    drawer_height: float = 0.038
    plate: float = 0.006  # cabinet wall / shelf thickness
    tray_wall: float = 0.026  # height of the drawer tray's walls
    drawer_travel: float = 0.065  # slide range: the open end stop
    drawer_damping: float = 0.6  # [N s/m]
    # [N] slide friction, a real drawer's 0.5-2 N. At 0.05 N a shut drawer crept open again in 3 of 18 scripted
    # demonstrations (strict final-state check); at 1 N 18 / 18 (docs/simulation.md).
    drawer_friction: float = 1.0
    drawer_mass: float = 0.15
    knob_out: float = 0.035  # knob axis ahead of the drawer front
    knob_radius: float = 0.007
    ball_radius: float = 0.014
    ball_mass: float = 0.02
    # MuJoCo's (sliding, torsional [m], rolling [m]) friction of a ball; a real ball rolls with ~1e-4 m (1e-3
    # stopped a bumped ball within 4 cm).
    ball_friction: tuple[float, float, float] = (1.0, 0.01, 1e-4)
    side_ball_x: float = 0.14  # the two swappable balls at (x, +-y)
    side_ball_y: float = 0.15
    red_ball_xy: tuple[float, float] = (0.0, 0.2)
    # Low enough that the workspace (drawer fronts to the arm's base, the balls at +-0.2 m) fills the frame:
    # at 0.62 m a ball was ~2 px across in the low level's 48x64 input and the white one barely showed.
    top_camera_height: float = 0.42
    table_rgba: str = "0.36 0.38 0.42 1"  # a dark mat: the white ball stands out from it
    # Operator geometry.
    hover_z: float = 0.08  # TCP height above a ball before descending
    lift_z: float = 0.09
    grasp_z: float = 0.024  # TCP height when grasping a ball on the table (pads clear the table)
    drop_pitch: float = 2.1  # wrist pitch when releasing over a drawer (pi = straight down)
    drop_y: float = 0.04  # release beside the drawer's centre line, clear of the knob of the drawer above
    drop_clearance: float = 0.012  # ball bottom above the drawer front at release
    approach_back: float = 0.05  # pre-grasp distance in front of a knob
    retreat_back: float = 0.03  # after letting go of a knob, back off this far ...
    retreat_up: float = 0.04  # ... and up this far
    push_clearance: float = 0.013  # closed fingertips stop this far in front of a knob before pushing
    pull_past: float = 0.006  # the hand pulls this far past the open end stop (it feels the stop)
    push_past: float = 0.008  # ... and pushes this far past the closed position
    # Predicates.
    open_fraction: float = 0.8  # a drawer counts as open beyond this fraction of its travel
    closed_tol: float = 0.008  # ... and as closed within this distance of fully in
    lifted_z: float = 0.035  # ball centre above the table for "picked up" (held, and off the table)
    fall_z: float = -0.02  # a ball below this height has fallen off the table

    @classmethod
    def from_cfg(cls, scene_cfg: dict[str, Any]) -> BallsScene:
        kw = scene_kwargs(cls, scene_cfg, "balls")
        return cls(**kw)

    def drawer_z0(self, drawer: str) -> float:
        """Height of a drawer's bottom."""
        level = {"bottom": 0, "middle": 1, "top": 2}[drawer]
        return self.plate + level * (self.drawer_height + self.plate)

    @property
    def cabinet_height(self) -> float:
        return self.drawer_z0("top") + self.drawer_height + self.plate


def _rgba(text: str) -> list[float]:
    return [float(v) for v in text.split()]


CABINET_RGBA, DRAWER_RGBA, KNOB_RGBA, STEM_RGBA = (
    "0.55 0.4 0.28 1",
    "0.8 0.65 0.45 1",
    "0.25 0.25 0.25 1",
    "0.3 0.3 0.3 1",
)
DRAWER_WALL = 0.004  # the tray's wall thickness [m]
STEM_HALF = (0.003, 0.004)  # knob stem half-sizes across and up [m]
STEM_MASS = KNOB_MASS = 0.005  # [kg]
KNOB_HALF_LENGTH = 0.012  # [m]
KNOB_FRICTION = (1.5, 0.01, 0.001)
SITE_SIZE = 0.002


def _add_cabinet(world, s: BallsScene) -> None:
    x0, w, dpt, p = s.cabinet_front_x, s.drawer_width, s.drawer_depth, s.plate
    half_w = w / 2 + p
    cx = x0 + (dpt + p) / 2
    h = s.cabinet_height
    body = world.worldbody.add_body(name="cabinet")
    boxes = [
        ([(dpt + p) / 2, p / 2, h / 2], [cx, half_w - p / 2, h / 2]),
        ([(dpt + p) / 2, p / 2, h / 2], [cx, -half_w + p / 2, h / 2]),
        ([p / 2, half_w, h / 2], [x0 + dpt + p / 2, 0, h / 2]),
    ]
    for level in range(4):  # bottom plate, two shelves, top plate
        z = level * (s.drawer_height + p) + p / 2
        boxes.append(([(dpt + p) / 2, half_w, p / 2], [cx, 0, z]))
    for size, pos in boxes:
        body.add_geom(
            type=mujoco.mjtGeom.mjGEOM_BOX,
            size=size,
            pos=pos,
            contype=BIT_CABINET,
            conaffinity=BIT_BALL | BIT_ARM,
            rgba=_rgba(CABINET_RGBA),
        )


def _add_drawer(world, s: BallsScene, drawer: str) -> None:
    """A tray on a slide joint: q = 0 closed, q = drawer_travel at the open end stop."""
    z0, w, dpt, hh = s.drawer_z0(drawer), s.drawer_width, s.drawer_depth, s.drawer_height
    t = DRAWER_WALL
    bits = {"contype": BIT_DRAWER, "conaffinity": BIT_BALL | BIT_ARM}
    inner = w / 2 - t
    m = s.drawer_mass / 5
    body = world.worldbody.add_body(name=f"drawer_{drawer}", pos=[s.cabinet_front_x, 0, z0])
    body.add_joint(
        name=f"drawer_{drawer}",
        type=mujoco.mjtJoint.mjJNT_SLIDE,
        axis=[-1, 0, 0],
        range=[0, s.drawer_travel],
        limited=mujoco.mjtLimited.mjLIMITED_TRUE,
        damping=s.drawer_damping,
        frictionloss=s.drawer_friction,
    )
    tray = [
        ([t / 2, w / 2, hh / 2], [-t / 2, 0, hh / 2]),  # the front
        ([dpt / 2, inner, t / 2], [dpt / 2, 0, t / 2]),  # the bottom
        ([dpt / 2, t / 2, s.tray_wall / 2], [dpt / 2, inner + t / 2, s.tray_wall / 2]),
        ([dpt / 2, t / 2, s.tray_wall / 2], [dpt / 2, -inner - t / 2, s.tray_wall / 2]),
        ([t / 2, inner, s.tray_wall / 2], [dpt - t / 2, 0, s.tray_wall / 2]),
    ]
    for size, pos in tray:
        body.add_geom(type=mujoco.mjtGeom.mjGEOM_BOX, size=size, pos=pos, mass=m, rgba=_rgba(DRAWER_RGBA), **bits)
    body.add_geom(
        type=mujoco.mjtGeom.mjGEOM_BOX,
        size=[(s.knob_out - t) / 2, *STEM_HALF],
        pos=[-(s.knob_out + t) / 2, 0, hh / 2],
        mass=STEM_MASS,
        contype=BIT_DRAWER,
        conaffinity=BIT_BALL,
        rgba=_rgba(STEM_RGBA),
    )
    body.add_geom(
        name=f"knob_{drawer}",
        type=mujoco.mjtGeom.mjGEOM_CYLINDER,
        size=[s.knob_radius, KNOB_HALF_LENGTH, 0],
        pos=[-s.knob_out, 0, hh / 2],
        mass=KNOB_MASS,
        friction=list(KNOB_FRICTION),
        condim=4,
        rgba=_rgba(KNOB_RGBA),
        **bits,
    )
    site = body.add_site(name=f"drawer_{drawer}_origin", pos=[0, 0, 0], group=4)
    site.size = [SITE_SIZE, *site.size[1:]]  # a sphere: the radius only


def _add_ball(world, s: BallsScene, color: str, xy: np.ndarray) -> None:
    body = world.worldbody.add_body(name=f"ball_{color}", pos=[float(xy[0]), float(xy[1]), s.ball_radius])
    body.add_freejoint(name=f"ball_{color}")
    body.add_geom(
        name=f"ball_{color}",
        type=mujoco.mjtGeom.mjGEOM_SPHERE,
        size=[s.ball_radius, 0, 0],
        mass=s.ball_mass,
        rgba=_rgba(BALL_RGBA[color]),
        condim=6,
        friction=list(s.ball_friction),
        contype=BIT_BALL,
        conaffinity=BIT_BALL | BIT_CABINET | BIT_DRAWER | BIT_ARM,
    )


def build_scene(
    scene_cfg: dict[str, Any],
    configuration: str,
    rng: np.random.Generator,
    camera_cfg: dict[str, Any],
    jitter_m: float = 0.01,
) -> Scene:
    """The world for one episode (assets/balls.xml, the cabinet, drawers and balls, one arm pair);
    `configuration` is "left" or "right"."""
    if configuration not in ("left", "right"):
        raise ValueError(f"balls task: configuration must be 'left' or 'right', got {configuration!r}")
    s = BallsScene.from_cfg(scene_cfg)
    left = np.array([s.side_ball_x, s.side_ball_y]) + jitter(rng, jitter_m, 2)
    right = np.array([s.side_ball_x, -s.side_ball_y]) + jitter(rng, jitter_m, 2)
    red = np.array(s.red_ball_xy) + jitter(rng, jitter_m, 2)
    balls = {"green": left, "white": right} if configuration == "left" else {"green": right, "white": left}
    balls["red"] = red
    w, h = int(camera_cfg["width"]), int(camera_cfg["height"])
    world = mujoco.MjSpec.from_file(str(ASSETS / "balls.xml"))
    world.visual.global_.offwidth, world.visual.global_.offheight = w * len(CAMERAS), h
    table = world.geom("table")
    table.rgba = _rgba(s.table_rgba)
    table.contype, table.conaffinity = BIT_BALL, BIT_BALL | BIT_ARM
    world.camera("top").pos = [s.cabinet_front_x / 2, 0, s.top_camera_height]
    _add_cabinet(world, s)
    for d in DRAWERS:
        _add_drawer(world, s, d)
    for c, xy in balls.items():
        _add_ball(world, s, c, xy)
    arm = OmxArm()
    pair = ArmPair(UNIMANUAL, *pair_prefixes(UNIMANUAL), arm, FOLLOWER_BASE, IDENTITY_QUAT)
    attach_arm(world, arm, pair.follower, pair.base_pos, pair.base_quat, FOLLOWER_CONTACTS, keep_cameras=True)
    leader_pos = tuple(float(a + b) for a, b in zip(pair.base_pos, LEADER_OFFSET, strict=True))
    attach_arm(world, arm, pair.leader, leader_pos, pair.base_quat, LEADER_CONTACTS, keep_cameras=False)
    facts = {
        "configuration": configuration,
        "balls_xy": {c: [round(float(v), 5) for v in xy] for c, xy in balls.items()},
        "scene": asdict(s),
    }
    return Scene(spec=world, pairs={UNIMANUAL: pair}, cameras=dict(CAMERAS), facts=facts)


def _knob(s: BallsScene, drawer: str) -> tuple[float, float]:
    """(x, z) of a closed drawer's knob axis."""
    return s.cabinet_front_x - s.knob_out, s.drawer_z0(drawer) + s.drawer_height / 2


def make_plan(
    scene: Scene, subtasks: list[dict[str, Any]], op: dict[str, Any], rng: np.random.Generator
) -> list[SubtaskPlan]:
    """The scripted operator's plan: four subtasks per drawer, in the order of the task config."""
    s = BallsScene.from_cfg(scene.facts["scene"])
    balls_xy = scene.facts["balls_xy"]
    speed = float(op["speed"])
    spread = float(op["speed_jitter"])
    fwd, down = math.pi / 2, math.pi
    pair = scene.pairs[UNIMANUAL]
    pad_half = pair.arm.spec.pad_length / 2

    def dur(base: float) -> float:
        return base / speed * float(rng.uniform(1 - spread, 1 + spread))

    def wp(x, y, z, pitch, grip, base_s, **kw) -> Waypoint:
        n = jitter(rng, 0.0015, 2)  # a hand never hits the same spot twice
        return Waypoint((x + n[0], y + n[1], z, pitch), grip, dur(base_s), **kw)

    def pick(bx: float, by: float, close_z: float) -> list[Waypoint]:
        """Over the ball, down, shut the fingers at `close_z`, lift."""
        return [
            wp(bx, by, s.hover_z, down, GRIP_OPEN, 2.0),
            Waypoint((bx, by, close_z, down), GRIP_OPEN, dur(1.0)),
            Waypoint((bx, by, close_z, down), GRIP_CLOSE, dur(0.6), contact=True, dwell=0.2),
            Waypoint((bx, by, s.lift_z, down), GRIP_CLOSE, dur(1.0)),
        ]

    steps: dict[str, list[Waypoint]] = {}
    fumbles: dict[str, list[Waypoint]] = {}
    fumbling = float(op.get("fumble_prob", 0.0)) > 0  # plan (and draw for) the fumbles only when they can happen
    rise = float(op.get("fumble_rise_m", 0.0))
    if fumbling and not 0 < rise < s.hover_z - s.grasp_z:
        raise ValueError(
            f"sim.operator.fumble_rise_m={rise}: the fingers shut this far above the grasp height, so it must be in "
            f"(0, {s.hover_z - s.grasp_z:.3f}) m (below the hover height)"
        )
    for drawer in DRAWERS:
        ball = BALL_FOR_DRAWER[drawer]
        kx, kz = _knob(s, drawer)
        kx_open = kx - s.drawer_travel
        bx, by = balls_xy[ball]
        drop_x = s.cabinet_front_x - s.drawer_travel / 2
        drop_y = math.copysign(s.drop_y, by)  # on the side the ball comes from
        # Release with the ball's bottom clear of the drawer front (the tallest part of the tray).
        drop_z = s.drawer_z0(drawer) + s.drawer_height + s.drop_clearance + s.ball_radius
        # Closed fingertips (pad_half ahead of the TCP) on the knob's near side, a little past closed.
        push_x = kx - s.knob_radius - pad_half + s.push_past
        pre_push_x = kx - s.drawer_travel - s.knob_radius - pad_half - s.push_clearance
        steps[f"open_{drawer}_drawer"] = [
            wp(kx - s.approach_back, 0, kz, fwd, GRIP_OPEN, 1.6),
            Waypoint((kx, 0.0, kz, fwd), GRIP_OPEN, dur(1.0)),
            Waypoint((kx, 0.0, kz, fwd), GRIP_CLOSE, dur(0.6)),
            Waypoint((kx_open - s.pull_past, 0.0, kz, fwd), GRIP_CLOSE, dur(2.0), contact=True, dwell=0.3),
            Waypoint((kx_open - s.pull_past, 0.0, kz, fwd), GRIP_OPEN, dur(0.5), contact=True),
            wp(kx_open - s.pull_past - s.retreat_back, 0, kz + s.retreat_up, fwd, GRIP_OPEN, 1.0),
        ]
        steps[f"pick_{ball}_ball"] = pick(bx, by, s.grasp_z)
        if fumbling:  # the same moves, but the hand shuts its fingers too high, on nothing, and lifts
            fumbles[f"pick_{ball}_ball"] = pick(bx, by, s.grasp_z + rise)
        steps[f"place_{ball}_ball"] = [
            # Up first, then across: the ball must pass above the open drawer's front.
            Waypoint((bx, by, drop_z, s.drop_pitch), GRIP_CLOSE, dur(0.8)),
            wp(drop_x, drop_y, drop_z, s.drop_pitch, GRIP_CLOSE, 1.6),
            Waypoint((drop_x, drop_y, drop_z, s.drop_pitch), GRIP_OPEN, dur(0.6), contact=True, dwell=0.2),
            wp(drop_x - s.retreat_back, drop_y, drop_z + s.retreat_up, s.drop_pitch, GRIP_OPEN, 0.8),
        ]
        steps[f"close_{drawer}_drawer"] = [
            # From above, so the fingertips come down in front of the open drawer's knob.
            wp(pre_push_x, 0, kz + s.retreat_up, fwd, GRIP_CLOSE, 1.2),
            Waypoint((pre_push_x, 0.0, kz, fwd), GRIP_CLOSE, dur(0.8)),
            Waypoint((push_x, 0.0, kz, fwd), GRIP_CLOSE, dur(2.0), contact=True, dwell=0.3),
            wp(push_x - s.retreat_back, 0, kz + s.retreat_up, fwd, GRIP_OPEN, 1.0),
        ]

    def in_base(w: Waypoint) -> Waypoint:
        """The plan is laid out in the world frame; the hand takes base-frame targets (the wrist pitch is
        about the base's own horizontal axes, so it carries over from an upright base unchanged)."""
        return replace(w, pose=(*world_to_base(pair, w.pose[:3]).tolist(), w.pose[3]))

    plan = []
    for sub in subtasks:
        if sub["name"] not in steps:
            raise ValueError(f"balls task: no operator plan for subtask {sub['name']!r}; known: {sorted(steps)}")
        fumble = fumbles.get(sub["name"])
        plan.append(
            SubtaskPlan(
                sub["name"],
                sub["instruction"],
                {UNIMANUAL: [in_base(w) for w in steps[sub["name"]]]},
                fumble=None if fumble is None else {UNIMANUAL: [in_base(w) for w in fumble]},
            )
        )
    return plan


PADS = ("follower/pad_l", "follower/pad_r")  # the follower's finger pads (bihil/sim/assets/omx.xml)


class _Handles:
    """Indices into MjData for the objects the predicates look at."""

    def __init__(self, model: mujoco.MjModel, scene: Scene):
        self.s = BallsScene.from_cfg(scene.facts["scene"])
        jid = lambda n: model.joint(n).id  # noqa: E731
        self.drawer_q = {d: int(model.jnt_qposadr[jid(f"drawer_{d}")]) for d in DRAWERS}
        self.drawer_body = {d: model.body(f"drawer_{d}").id for d in DRAWERS}
        self.ball_body = {c: model.body(f"ball_{c}").id for c in BALL_RGBA}
        self.ball_geom = {c: model.geom(f"ball_{c}").id for c in BALL_RGBA}
        self.pads = tuple(model.geom(n).id for n in PADS)

    def drawer_open(self, d, data) -> bool:
        return data.qpos[self.drawer_q[d]] >= self.s.open_fraction * self.s.drawer_travel

    def drawer_closed(self, d, data) -> bool:
        return data.qpos[self.drawer_q[d]] <= self.s.closed_tol

    def ball_held(self, c, data) -> bool:
        """Both finger pads touch the ball (a contact in this step's contact list), wherever it is: a ball
        pinched in the bottom drawer is still held although it sits below `lifted_z`."""
        if data.ncon == 0:
            return False
        pairs = data.contact.geom[: data.ncon]
        ball = self.ball_geom[c]
        on_ball = pairs[(pairs == ball).any(axis=1)]
        return all((on_ball == pad).any() for pad in self.pads)

    def ball_picked(self, c, data) -> bool:
        """Held and off the table."""
        return data.xpos[self.ball_body[c]][2] >= self.s.lifted_z and self.ball_held(c, data)

    def ball_in_drawer(self, c, d, data) -> bool:
        rel = data.xpos[self.ball_body[c]] - data.xpos[self.drawer_body[d]]
        s = self.s
        return (
            0.0 <= rel[0] <= s.drawer_depth and abs(rel[1]) <= s.drawer_width / 2 and 0.0 <= rel[2] <= s.drawer_height
        )


def subtask_checks(model: mujoco.MjModel, scene: Scene) -> dict[str, Any]:
    """One predicate per subtask on the simulator state."""
    h = _Handles(model, scene)
    checks = {}
    for d in DRAWERS:
        c = BALL_FOR_DRAWER[d]
        checks[f"open_{d}_drawer"] = lambda data, d=d: h.drawer_open(d, data)
        checks[f"pick_{c}_ball"] = lambda data, c=c: h.ball_picked(c, data)
        checks[f"place_{c}_ball"] = lambda data, c=c, d=d: h.ball_in_drawer(c, d, data) and not h.ball_held(c, data)
        checks[f"close_{d}_drawer"] = lambda data, c=c, d=d: h.drawer_closed(d, data) and h.ball_in_drawer(c, d, data)
    return checks


def final_state_check(model: mujoco.MjModel, scene: Scene):
    """What success means, on the state now, whatever the subtask checks latched before: every ball in its
    drawer, out of the gripper, and every drawer shut. Returns what is wrong, or None."""
    h = _Handles(model, scene)

    def wrong(data) -> str | None:
        out = []
        for d in DRAWERS:
            c = BALL_FOR_DRAWER[d]
            if not h.ball_in_drawer(c, d, data):
                out.append(f"{c} ball not in the {d} drawer")
            elif h.ball_held(c, data):
                out.append(f"{c} ball still in the gripper")
            if not h.drawer_closed(d, data):
                out.append(f"{d} drawer not shut")
        return "; ".join(out) or None

    return wrong


def failure_check(model: mujoco.MjModel, scene: Scene):
    """A ball that fell off the table cannot be recovered."""
    h = _Handles(model, scene)

    def failed(data) -> str | None:
        for c, b in h.ball_body.items():
            if data.xpos[b][2] < h.s.fall_z:
                return f"{c} ball fell off the table"
        return None

    return failed
