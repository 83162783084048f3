"""Put-Three-Balls-in-Drawer: a cabinet with three drawers, three balls, one arm pair, two cameras.

World frame: the follower's base at the origin, the table top at z = 0, the cabinet in front (+x) with
its drawers sliding out towards the robot. Green goes into the top drawer, red into the middle,
white into the bottom, in that order. Configuration `left`: green on the left (+y), white on the right;
`right`: the two swap, so which side to reach for first is only visible in the images.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields
from typing import Any

import mujoco
import numpy as np

from bihil.sim.arm import ArmSpec, arm_actuator_xml, arm_body_xml, arm_equality_xml
from bihil.sim.task import GRIP_CLOSE, GRIP_OPEN, ArmPair, Scene, SubtaskPlan, Waypoint, jitter

DRAWERS = ("top", "middle", "bottom")
CAMERAS = {"top": "top", "gripper": "follower/gripper_cam"}  # recorded name -> MJCF camera
BALL_FOR_DRAWER = {"top": "green", "middle": "red", "bottom": "white"}
BALL_RGBA = {"green": "0.1 0.75 0.2 1", "red": "0.85 0.1 0.1 1", "white": "0.95 0.95 0.95 1"}

# Contact bits: cabinet and drawers never touch each other (the slide joint guides the drawer), while
# balls, the table and the follower arm touch everything; the arm does not collide with itself.
BIT_BALL, BIT_CABINET, BIT_DRAWER, BIT_ARM = 1, 2, 4, 8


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
    drawer_friction: float = 0.05  # [N]
    drawer_mass: float = 0.15
    knob_out: float = 0.035  # knob axis ahead of the drawer front
    knob_radius: float = 0.007
    ball_radius: float = 0.014
    ball_mass: float = 0.02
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
    held_dist: float = 0.03  # ball centre to TCP for "in the gripper"
    lifted_z: float = 0.035  # ball centre above the table for "lifted"
    fall_z: float = -0.02  # a ball below this height has fallen off the table

    @classmethod
    def from_cfg(cls, scene_cfg: dict[str, Any]) -> BallsScene:
        known = {f.name for f in fields(cls)}
        unknown = set(scene_cfg) - known
        if unknown:
            raise ValueError(
                f"task.scene has unknown keys {sorted(unknown)} for the balls scene; known: {sorted(known)}"
            )
        kw = {k: tuple(v) if isinstance(v, list) else v for k, v in scene_cfg.items()}
        return cls(**kw)

    def drawer_z0(self, drawer: str) -> float:
        """Height of a drawer's bottom."""
        level = {"bottom": 0, "middle": 1, "top": 2}[drawer]
        return self.plate + level * (self.drawer_height + self.plate)

    @property
    def cabinet_height(self) -> float:
        return self.drawer_z0("top") + self.drawer_height + self.plate


def _cabinet_xml(s: BallsScene) -> str:
    x0, w, dpt, p = s.cabinet_front_x, s.drawer_width, s.drawer_depth, s.plate
    half_w = w / 2 + p
    cx = x0 + (dpt + p) / 2
    h = s.cabinet_height
    col = f'contype="{BIT_CABINET}" conaffinity="{BIT_BALL | BIT_ARM}" rgba="0.55 0.4 0.28 1"'
    geoms = [
        f'<geom type="box" size="{(dpt + p) / 2} {p / 2} {h / 2}" pos="{cx} {half_w - p / 2} {h / 2}" {col}/>',
        f'<geom type="box" size="{(dpt + p) / 2} {p / 2} {h / 2}" pos="{cx} {-half_w + p / 2} {h / 2}" {col}/>',
        f'<geom type="box" size="{p / 2} {half_w} {h / 2}" pos="{x0 + dpt + p / 2} 0 {h / 2}" {col}/>',
    ]
    for level in range(4):  # bottom plate, two shelves, top plate
        z = level * (s.drawer_height + p) + p / 2
        geoms.append(f'<geom type="box" size="{(dpt + p) / 2} {half_w} {p / 2}" pos="{cx} 0 {z}" {col}/>')
    return '<body name="cabinet">\n' + "\n".join(geoms) + "\n</body>"


def _drawer_xml(s: BallsScene, drawer: str) -> str:
    """A tray on a slide joint: q = 0 closed, q = drawer_travel at the open end stop."""
    z0, w, dpt, hh = s.drawer_z0(drawer), s.drawer_width, s.drawer_depth, s.drawer_height
    t = 0.004
    col = f'contype="{BIT_DRAWER}" conaffinity="{BIT_BALL | BIT_ARM}" rgba="0.8 0.65 0.45 1"'
    inner = w / 2 - t
    m = s.drawer_mass / 5
    return f"""
<body name="drawer_{drawer}" pos="{s.cabinet_front_x} 0 {z0}">
  <joint name="drawer_{drawer}" type="slide" axis="-1 0 0" range="0 {s.drawer_travel}" limited="true"
         damping="{s.drawer_damping}" frictionloss="{s.drawer_friction}"/>
  <geom type="box" size="{t / 2} {w / 2} {hh / 2}" pos="{-t / 2} 0 {hh / 2}" mass="{m}" {col}/>
  <geom type="box" size="{dpt / 2} {inner} {t / 2}" pos="{dpt / 2} 0 {t / 2}" mass="{m}" {col}/>
  <geom type="box" size="{dpt / 2} {t / 2} {s.tray_wall / 2}" pos="{dpt / 2} {inner + t / 2} {s.tray_wall / 2}" mass="{m}" {col}/>
  <geom type="box" size="{dpt / 2} {t / 2} {s.tray_wall / 2}" pos="{dpt / 2} {-inner - t / 2} {s.tray_wall / 2}" mass="{m}" {col}/>
  <geom type="box" size="{t / 2} {inner} {s.tray_wall / 2}" pos="{dpt - t / 2} 0 {s.tray_wall / 2}" mass="{m}" {col}/>
  <geom type="box" size="{(s.knob_out - t) / 2} 0.003 0.004" pos="{-(s.knob_out + t) / 2} 0 {hh / 2}" mass="0.005"
        contype="{BIT_DRAWER}" conaffinity="{BIT_BALL}" rgba="0.3 0.3 0.3 1"/>
  <geom name="knob_{drawer}" type="cylinder" size="{s.knob_radius} 0.012" pos="{-s.knob_out} 0 {hh / 2}" mass="0.005"
        friction="1.5 0.01 0.001" condim="4" {col.replace("0.8 0.65 0.45 1", "0.25 0.25 0.25 1")}/>
  <site name="drawer_{drawer}_origin" pos="0 0 0" size="0.002" group="4"/>
</body>"""


def _ball_xml(s: BallsScene, color: str, xy: np.ndarray) -> str:
    return f"""
<body name="ball_{color}" pos="{xy[0]} {xy[1]} {s.ball_radius}">
  <freejoint name="ball_{color}"/>
  <geom name="ball_{color}" type="sphere" size="{s.ball_radius}" mass="{s.ball_mass}" rgba="{BALL_RGBA[color]}"
        condim="6" friction="1.0 0.01 0.001" contype="{BIT_BALL}" conaffinity="{BIT_BALL | BIT_CABINET | BIT_DRAWER | BIT_ARM}"/>
</body>"""


def build_scene(
    scene_cfg: dict[str, Any],
    configuration: str,
    rng: np.random.Generator,
    camera_cfg: dict[str, Any],
    position_jitter: float = 0.01,
    arm: ArmSpec | None = None,
) -> Scene:
    """The MJCF world for one episode; `configuration` is "left" or "right"."""
    if configuration not in ("left", "right"):
        raise ValueError(f"balls task: configuration must be 'left' or 'right', got {configuration!r}")
    s = BallsScene.from_cfg(scene_cfg)
    arm = arm or ArmSpec()
    left = np.array([s.side_ball_x, s.side_ball_y]) + jitter(rng, position_jitter, 2)
    right = np.array([s.side_ball_x, -s.side_ball_y]) + jitter(rng, position_jitter, 2)
    red = np.array(s.red_ball_xy) + jitter(rng, position_jitter, 2)
    balls = {"green": left, "white": right} if configuration == "left" else {"green": right, "white": left}
    balls["red"] = red
    w, h = int(camera_cfg["width"]), int(camera_cfg["height"])
    arm_bits = f'contype="{BIT_ARM}" conaffinity="{BIT_BALL | BIT_CABINET | BIT_DRAWER}"'
    follower = arm_body_xml(arm, "follower/", (0.0, 0.0, 0.0), collide=True, group=1)
    follower = follower.replace('contype="0" conaffinity="0"', "")  # (collide=True emits none)
    follower = follower.replace("<geom ", f"<geom {arm_bits} ")
    leader = arm_body_xml(arm, "leader/", (0.0, -0.9, 0.0), collide=False, group=3)
    top_cam_x = s.cabinet_front_x / 2
    xml = f"""
<mujoco model="balls">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.001" integrator="implicitfast" cone="elliptic" impratio="10" jacobian="dense"/>
  <visual>
    <global offwidth="{w * len(CAMERAS)}" offheight="{h}"/>
    <quality shadowsize="0" offsamples="0" numslices="8" numstacks="4" numquads="1"/>
    <headlight ambient="0.45 0.45 0.45" diffuse="0.5 0.5 0.5"/>
  </visual>
  <default>
    <geom solref="0.004 1" solimp="0.95 0.99 0.001"/>
  </default>
  <worldbody>
    <light pos="0.1 0 1.2" dir="0 0 -1" diffuse="0.4 0.4 0.4" castshadow="false"/>
    <geom name="table" type="box" size="0.45 0.45 0.01" pos="0.1 0 -0.01" rgba="{s.table_rgba}"
          contype="{BIT_BALL}" conaffinity="{BIT_BALL | BIT_ARM}"/>
    <camera name="top" pos="{top_cam_x} 0 {s.top_camera_height}" xyaxes="0 -1 0 1 0 0" fovy="55"/>
    {_cabinet_xml(s)}
    {"".join(_drawer_xml(s, d) for d in DRAWERS)}
    {"".join(_ball_xml(s, c, xy) for c, xy in balls.items())}
    {follower}
    {leader}
  </worldbody>
  <equality>
    {arm_equality_xml("follower/")}
    {arm_equality_xml("leader/")}
  </equality>
  <actuator>
    {arm_actuator_xml(arm, "leader/")}
    {arm_actuator_xml(arm, "follower/")}
  </actuator>
</mujoco>"""
    facts = {
        "configuration": configuration,
        "balls_xy": {c: [round(float(v), 5) for v in xy] for c, xy in balls.items()},
        "scene": asdict(s),
    }
    return Scene(
        xml=xml,
        pairs={"": ArmPair(leader="leader/", follower="follower/", follower_base=(0.0, 0.0, 0.0))},
        cameras=dict(CAMERAS),
        facts=facts,
    )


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
    pad_half = ArmSpec().pad_length / 2

    def dur(base: float) -> float:
        return base / speed * float(rng.uniform(1 - spread, 1 + spread))

    def wp(x, y, z, pitch, grip, base_s, **kw) -> Waypoint:
        n = jitter(rng, 0.0015, 2)  # a hand never hits the same spot twice
        return Waypoint((x + n[0], y + n[1], z, pitch), grip, dur(base_s), **kw)

    steps: dict[str, list[Waypoint]] = {}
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
        steps[f"pick_{ball}_ball"] = [
            wp(bx, by, s.hover_z, down, GRIP_OPEN, 2.0),
            Waypoint((bx, by, s.grasp_z, down), GRIP_OPEN, dur(1.0)),
            Waypoint((bx, by, s.grasp_z, down), GRIP_CLOSE, dur(0.6), contact=True, dwell=0.2),
            Waypoint((bx, by, s.lift_z, down), GRIP_CLOSE, dur(1.0)),
        ]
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
    plan = []
    for sub in subtasks:
        if sub["name"] not in steps:
            raise ValueError(f"balls task: no operator plan for subtask {sub['name']!r}; known: {sorted(steps)}")
        plan.append(SubtaskPlan(sub["name"], sub["instruction"], steps[sub["name"]]))
    return plan


class _Handles:
    """Indices into MjData for the objects the predicates look at."""

    def __init__(self, model: mujoco.MjModel, scene: Scene):
        self.s = BallsScene.from_cfg(scene.facts["scene"])
        jid = lambda n: model.joint(n).id  # noqa: E731
        self.drawer_q = {d: int(model.jnt_qposadr[jid(f"drawer_{d}")]) for d in DRAWERS}
        self.drawer_body = {d: model.body(f"drawer_{d}").id for d in DRAWERS}
        self.ball_body = {c: model.body(f"ball_{c}").id for c in BALL_RGBA}
        self.tcp = model.site("follower/tcp").id

    def drawer_open(self, d, data) -> bool:
        return data.qpos[self.drawer_q[d]] >= self.s.open_fraction * self.s.drawer_travel

    def drawer_closed(self, d, data) -> bool:
        return data.qpos[self.drawer_q[d]] <= self.s.closed_tol

    def ball_held(self, c, data) -> bool:
        p = data.xpos[self.ball_body[c]]
        return p[2] >= self.s.lifted_z and np.linalg.norm(p - data.site_xpos[self.tcp]) <= self.s.held_dist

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
        checks[f"pick_{c}_ball"] = lambda data, c=c: h.ball_held(c, data)
        checks[f"place_{c}_ball"] = lambda data, c=c, d=d: h.ball_in_drawer(c, d, data) and not h.ball_held(c, data)
        checks[f"close_{d}_drawer"] = lambda data, c=c, d=d: h.drawer_closed(d, data) and h.ball_in_drawer(c, d, data)
    return checks


def failure_check(model: mujoco.MjModel, scene: Scene):
    """A ball that fell off the table cannot be recovered."""
    h = _Handles(model, scene)

    def failed(data) -> str | None:
        for c, b in h.ball_body.items():
            if data.xpos[b][2] < h.s.fall_z:
                return f"{c} ball fell off the table"
        return None

    return failed
