"""6-Cup Downstack: six tapered hollow cups that really nest, on the bimanual world.

The cups stand upright (mouth up), so a stack is carried by its outermost (lowest) cup and the cups
nested in it ride along on their walls; an upside-down stack, as in sport stacking, would drop its
inner cups when its outer cup is lifted. A cup is a ring of `wall_pieces` boxes tilted outward by the
taper angle (MuJoCo collides a mesh as its convex hull, which would fill the cup) plus a bottom disc.
Neighbouring pieces overlap (geoms of one body do not collide with each other), so nothing leaks
between them; see `cup_pieces` for the geometry.

Cup B nested in cup A rests on its wall: B's outer wall meets A's inner wall at a height `pitch`
(= wall / sin(taper)) above A's base, so a nested stack of six is `height + 5 * pitch` tall.

Start: a 3-2-1 pyramid (three base cups in a row, two on their rims, one on top) in the middle of the
table, the row running between the two arms. End: one nested stack of six in the centre cup's place.
"""

from __future__ import annotations

import functools
import math
from dataclasses import asdict, dataclass
from typing import Any

import mujoco
import numpy as np

from bihil.sim.alpha import tool_quat
from bihil.sim.bimanual import BIT_LEFT, BIT_OBJECT, BIT_RIGHT, BimanualWorld, build_world
from bihil.sim.task import (
    GRIP_CLOSE,
    GRIP_OPEN,
    Scene,
    SubtaskPlan,
    Waypoint,
    angle_between,
    jitter,
    scene_kwargs,
    world_to_base,
)

# Cup names, base row from the left arm's side (+y) to the right arm's side (-y), then the upper tiers.
BASE = ("base_left", "base_centre", "base_right")
MIDDLE = ("middle_left", "middle_right")
TOP = "top"
CUPS = (*BASE, *MIDDLE, TOP)
# Which two cups each upper cup rests on in the pyramid.
RESTS_ON = {
    "middle_left": ("base_left", "base_centre"),
    "middle_right": ("base_centre", "base_right"),
    "top": ("middle_left", "middle_right"),
}
# Contact bits (bihil.sim.bimanual: the table is BIT_OBJECT, the followers BIT_LEFT / BIT_RIGHT). Walls touch
# walls (a cup bumping another, a tilted cup in a cup), feet, bottoms and the followers; the feet touch walls,
# bottoms and the table; a bottom touches walls (an upper tier standing on the rims below) and feet, not the
# table (the feet stand it there: a cylinder on a box is one contact point). Two nested cups touch by the inner
# cup's feet on the outer cup's wall only.
BIT_WALL, BIT_FOOT, BIT_BOTTOM = 16, 32, 64
WALL_BITS = (BIT_WALL, BIT_WALL | BIT_FOOT | BIT_BOTTOM | BIT_LEFT | BIT_RIGHT)
FOOT_BITS = (BIT_FOOT, BIT_WALL | BIT_BOTTOM | BIT_OBJECT)
BOTTOM_BITS = (BIT_BOTTOM, BIT_FOOT | BIT_WALL)
CUP_RGBA = {
    "base_left": (0.85, 0.15, 0.15, 1.0),
    "base_centre": (0.95, 0.55, 0.1, 1.0),
    "base_right": (0.9, 0.8, 0.15, 1.0),
    "middle_left": (0.2, 0.6, 0.25, 1.0),
    "middle_right": (0.15, 0.4, 0.85, 1.0),
    "top": (0.55, 0.25, 0.75, 1.0),
}


@dataclass(frozen=True)
class CupsScene:
    """Cup and layout geometry [m, kg, rad]. Every field can be overridden from `task.scene`."""

    # Cup shape (outer surface: radius base_radius at the bottom, rim_radius at the top).
    rim_radius: float = 0.019
    base_radius: float = 0.011
    height: float = 0.040
    wall: float = 0.002  # normal to the wall; at 0.5 m/s a cup moves 0.5 mm a 1 ms step, a quarter of it
    bottom: float = 0.002
    # The foot: a ring of small spheres at the base that stands `foot_out` proud of the wall. It is what a
    # nested cup sits on (on the inner wall of the cup below), what stands on the table and on the rims of
    # the pyramid; the walls of two nested cups then stay `~0.5 mm` apart instead of touching along their
    # whole height, which cut the contacts of a stack of six from ~240 to ~50 (measured 2026-12-16).
    foot_count: int = 8
    foot_radius: float = 0.0015
    foot_out: float = 0.001
    # 20 pieces: the pieces' corners poke out of the cone (a box is as wide at the base as at the rim), which
    # sets a nested cup higher than the round cup's pitch: +1.3 mm at 20 pieces, +2.7 mm at 16, +0.7 mm at 24
    # (measured 2026-12-16, a cup dropped into another at five relative turns); 20 keeps the contacts few.
    wall_pieces: int = 20
    piece_overlap: float = 1.05  # tangential half-width over the half-chord at the rim: neighbours overlap
    cup_mass: float = 0.012  # a small polypropylene cup
    # Plastic on plastic; the finger pads' own friction (rubber) governs the grasp (MuJoCo takes the max).
    friction: tuple[float, float, float] = (0.5, 0.005, 0.0001)
    condim: int = 3
    # The stiffest MuJoCo allows at the 1 ms step (2 x timestep): a nested stack of six crept 0.34 mm in 4 s
    # at 0.005 s and 0.04 mm at 0.002 s (soft friction slips in proportion to its regularisation; measured
    # 2026-12-16, `tests/test_cups.py::test_stack_of_six_stays_put`).
    solref: tuple[float, float] = (0.002, 1.0)
    solimp: tuple[float, float, float, float, float] = (0.95, 0.99, 0.001, 0.5, 2.0)
    # Layout: the pyramid's centre cup on the table, the row along `row_dir` (unit, world xy).
    pyramid_xy: tuple[float, float] = (0.0, 0.0)
    row_dir: tuple[float, float] = (0.0, 1.0)
    # Between neighbouring base rims: a cup going into a base cup passes the neighbour's rim this close (a
    # carried cup hangs a few mm off the hand's axis: at 2 mm it knocked the next cup, measured 2026-12-16).
    pyramid_gap: float = 0.010
    drop_clearance: float = 0.0005  # upper tiers start this far above their resting height
    yaw_jitter: float = 0.08  # seeded turn of the whole pyramid about its centre [rad]
    # The pyramid's own place jitter [m] (None: the task's, sim.position_jitter_m): cups set out at a mark. The
    # same seeded draws, so the turn and the cups' rings stay those of the seed.
    pyramid_jitter: float | None = None
    # The scripted hands. Every grasp is from the arm's side (fingers level, pointing from the arm's base at
    # the cup, closing across): a top-down hand would sit over the stack that another cup comes down into.
    grasp_below_rim: float = 0.011  # TCP below the grasped (outermost) cup's rim: the pads end just under it
    # Seeded offset [m] of each grasp along the cup (lo, hi; + is nearer the rim), drawn per pick; the hand then
    # carries and lets go by where the cup is, not by where the hand is. (0, 0): every grasp at grasp_below_rim,
    # no draw.
    grasp_height_jitter: tuple[float, float] = (0.0, 0.0)
    # The open hand waits this long at a single cup's grasp height before it squeezes (0: it squeezes on arrival).
    # Not for the two stacks picked up together: with it there, 13 of 14 scripted recordings stopped at align_stacks
    # (bench/demos.py 0:12 and 0:2, 2026-12-25).
    t_settle: float = 0.0
    approach_up: float = 0.05  # the open hand comes down onto a cup from this far above its grasp height
    lift_up: float = 0.02  # a picked cup rises this far before it moves sideways
    carry_clear: float = 0.015  # ... and travels with its base this far above the rim it goes into
    insert_depth: float = 0.014  # its base this far below that rim when the hand lets go (the taper centres it)
    pad_clearance: float = 0.004  # the pads' lower edge at least this far above that rim at release
    retreat_up: float = 0.05  # after letting go, the hand rises this far
    merge_base_z: float = 0.035  # the centre stack's base height while the right stack goes into it in the air
    merge_gap: float = 0.02  # the right stack's base above the centre stack's top rim before it goes down
    place_press: float = 0.003  # the hand sets the final stack down this far into the table (feels it land)
    centre_xy: tuple[float, float] = (0.0, 0.0)  # where the final stack goes: the middle of the table
    grasp_jitter: float = 0.0015  # [m] a hand never hits the same spot twice
    # Each hand's first move: from the arm's home (fingers forward-down) to a level hand this far ahead of its
    # base and this high, always the same path: it passes the wrist's straight (singular) pose, where the IK's
    # path following is fragile; every later move stays on the level hand's side of it.
    # It is also where a hand waits, out of the other's way, after its part of a subtask.
    ready_reach: float = 0.27
    ready_z: float = 0.20
    # Segment durations [s] at operator speed 1.
    t_reach: float = 1.4
    t_descend: float = 0.8
    t_grip: float = 0.5
    t_lift: float = 0.7
    t_carry: float = 1.3
    t_lower: float = 0.9
    t_release: float = 0.4
    t_retreat: float = 0.6
    t_hold: float = 0.3  # a hand that holds a stack while the other works
    t_park: float = 0.8  # back to the waiting pose
    t_steady: float = 0.3  # a carried cup hangs from the pads by its rim and swings: the hand waits before letting go
    # Predicates.
    lifted_z: float = 0.01  # a held stack counts as picked up with its base this high
    align_tol: float = 0.006  # the right stack over the centre stack: axes this close
    centre_tol: float = 0.015  # the final stack this close to centre_xy
    axis_tol: float = 0.004  # nested: cup axes this close in the horizontal plane
    pitch_tol: float = 0.004  # ... and the height above the outer cup this close to the nesting pitch
    tilt_tol: float = 0.12  # ... and the axes this parallel [rad]
    rest_speed: float = 0.02  # a resting cup moves slower than this [m/s] ...
    # ... for this long, untouched: a stack let go of rocks upright for ~0.7 s (its cups leant in the grip) at
    # up to 0.09 m/s, though it was slow at the moment the fingers opened (measured 2026-12-16, cups_001).
    rest_hold_s: float = 0.5
    fall_z: float = -0.03  # a cup whose base is below this has left the table

    @classmethod
    def from_cfg(cls, scene_cfg: dict[str, Any]) -> CupsScene:
        kw = scene_kwargs(cls, scene_cfg, "cups")
        s = cls(**kw)
        s.validate()
        return s

    def validate(self) -> None:
        lo, hi = self.grasp_height_jitter
        if not lo <= hi < self.grasp_below_rim:
            raise ValueError(
                f"cups scene: grasp_height_jitter {self.grasp_height_jitter} needs lo <= hi < grasp_below_rim"
                f" ({self.grasp_below_rim}: a grasp above the rim holds nothing)"
            )
        if self.t_settle < 0:
            raise ValueError(f"cups scene: t_settle must be >= 0 [s], got {self.t_settle}")
        if self.pyramid_jitter is not None and self.pyramid_jitter < 0:
            raise ValueError(f"cups scene: pyramid_jitter must be >= 0 [m] or null, got {self.pyramid_jitter}")
        if not 0 < self.base_radius < self.rim_radius:
            raise ValueError(f"cups scene: need 0 < base_radius ({self.base_radius}) < rim_radius ({self.rim_radius})")
        if self.wall_pieces < 8 or self.piece_overlap <= 1.0:
            raise ValueError(
                f"cups scene: wall_pieces {self.wall_pieces} must be >= 8 and piece_overlap {self.piece_overlap} > 1"
                " (neighbouring wall pieces must overlap, or the cup leaks)"
            )
        if self.round_pitch <= self.bottom:
            raise ValueError(
                f"cups scene: nesting pitch {self.round_pitch:.4f} m must exceed the bottom {self.bottom} m"
                " (a nested cup would stand on the bottom of the one below, not on its wall)"
            )
        if self.round_pitch >= self.height / 2:
            raise ValueError(
                f"cups scene: nesting pitch {self.round_pitch:.4f} m is over half the height: taper too small"
            )

    @property
    def taper(self) -> float:
        """Wall angle from the vertical."""
        return math.atan2(self.rim_radius - self.base_radius, self.height)

    @property
    def round_pitch(self) -> float:
        """Where a nested cup's base would sit above the outer cup's base if the cups were round:
        the outer wall of the inner cup meets the inner wall of the outer one. The ring of boxes sits a
        little higher; `nesting_pitch` measures that on the geoms themselves."""
        return self.wall / math.sin(self.taper)

    @property
    def rim_inner_z(self) -> float:
        """Height of the rim's highest line above the cup's base (its inner edge: the pieces tilt outward)."""
        return self.foot_radius + self.height + self.wall * math.sin(self.taper)

    @property
    def com_z(self) -> float:
        """Approximate centre of mass above the base (walls only; the bottom is light)."""
        return self.height / 2


@functools.lru_cache(maxsize=8)
def nesting_pitch(s: CupsScene) -> float:
    """Height of a nested cup's base above the base of the cup it is nested in, found with MuJoCo's own
    collision on the cups' geoms: the lowest height at which one cup, lowered into another, touches it
    nowhere (bisection to 0.01 mm), averaged over the inner cup turned by 0 and by half a piece."""
    spec = mujoco.MjSpec()
    add_cup(spec.worldbody, s, "outer", (0.0, 0.0, 0.0))
    add_cup(spec.worldbody, s, "inner", (0.0, 0.0, 0.0))
    model = spec.compile()
    data = mujoco.MjData(model)
    adr = int(model.jnt_qposadr[model.joint("inner").id])
    outer, inner = model.body("outer").id, model.body("inner").id

    def touching(h: float, yaw: float) -> bool:
        data.qpos[adr : adr + 7] = [0.0, 0.0, h, math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)]
        mujoco.mj_forward(model, data)
        bodies = model.geom_bodyid
        return any(
            {int(bodies[c.geom1]), int(bodies[c.geom2])} == {outer, inner} and c.dist < 0
            for c in data.contact[: data.ncon]
        )

    found = []
    for yaw in (0.0, math.pi / s.wall_pieces):
        lo, hi = 0.0, s.height
        if not touching(lo, yaw) or touching(hi, yaw):
            raise ValueError(f"cups scene {s}: the cups do not nest (no wall contact to find the pitch at)")
        while hi - lo > 1e-5:
            mid = (lo + hi) / 2
            lo, hi = (mid, hi) if touching(mid, yaw) else (lo, mid)
        found.append(hi)
    return float(np.mean(found))


def _quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b
    return np.array(
        [
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
        ]
    )


def cup_pieces(s: CupsScene) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """(half sizes, position, quaternion) of each wall box in the cup's frame (origin at the base centre,
    where the feet touch the table).

    In the (radial, z) plane the outer wall runs from (base_radius, f) to (rim_radius, f + height), f the
    foot radius (the walls stand on the feet and never touch the table). Each box
    is `wall` thick along the wall's normal and spans the slant length, turned about z to its place in
    the ring and tilted about its tangential axis by the taper, so its outer face lies on that line.
    """
    a = s.taper
    slant = s.height / math.cos(a)
    half_w = s.rim_radius * math.tan(math.pi / s.wall_pieces) * s.piece_overlap
    r_c = (s.base_radius + s.rim_radius) / 2 - (s.wall / 2) * math.cos(a)
    z_c = s.foot_radius + s.height / 2 + (s.wall / 2) * math.sin(a)
    tilt = np.array([math.cos(a / 2), 0.0, math.sin(a / 2), 0.0])  # about local y: local z leans to +x
    size = np.array([s.wall / 2, half_w, slant / 2])
    out = []
    for i in range(s.wall_pieces):
        phi = 2 * math.pi * i / s.wall_pieces
        turn = np.array([math.cos(phi / 2), 0.0, 0.0, math.sin(phi / 2)])
        pos = np.array([r_c * math.cos(phi), r_c * math.sin(phi), z_c])
        out.append((size, pos, _quat_mul(turn, tilt)))
    return out


def add_cup(
    parent: mujoco.MjsBody, s: CupsScene, name: str, pos: tuple[float, float, float], yaw: float = 0.0
) -> mujoco.MjsBody:
    """A free cup body `name` (geoms `name/wall<i>`, `name/bottom`) with its base centre at `pos`."""
    body = parent.add_body(name=name, pos=list(pos), quat=[math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)])
    body.add_freejoint(name=name)
    pieces = cup_pieces(s)
    bottom_r = s.base_radius - 0.5 * s.wall * math.cos(s.taper)  # reaches into the wall: no gap at the base
    # Mass: walls by their share of the surface, the bottom by its area (same sheet thickness).
    wall_area = math.pi * (s.base_radius + s.rim_radius) * s.height / math.cos(s.taper)
    bottom_area = math.pi * bottom_r**2
    m_wall = s.cup_mass * wall_area / (wall_area + bottom_area) / len(pieces)
    m_bottom = s.cup_mass * bottom_area / (wall_area + bottom_area)
    rgba = list(CUP_RGBA.get(name, (0.7, 0.7, 0.7, 1.0)))
    common = dict(friction=list(s.friction), condim=s.condim, solref=list(s.solref), solimp=list(s.solimp), rgba=rgba)
    for i, (size, p, q) in enumerate(pieces):
        body.add_geom(
            name=f"{name}/wall{i}",
            type=mujoco.mjtGeom.mjGEOM_BOX,
            size=size,
            pos=p,
            quat=q,
            mass=m_wall,
            contype=WALL_BITS[0],
            conaffinity=WALL_BITS[1],
            **common,
        )
    body.add_geom(
        name=f"{name}/bottom",
        type=mujoco.mjtGeom.mjGEOM_CYLINDER,
        size=[bottom_r, s.bottom / 2, 0.0],
        pos=[0.0, 0.0, s.bottom / 2],  # flush with the feet: both stand on a rim, whatever the cup's turn
        mass=m_bottom,
        contype=BOTTOM_BITS[0],
        conaffinity=BOTTOM_BITS[1],
        **common,
    )
    r_foot = s.base_radius + s.foot_out - s.foot_radius
    for i in range(s.foot_count):
        phi = 2 * math.pi * (i + 0.5) / s.foot_count
        body.add_geom(
            name=f"{name}/foot{i}",
            type=mujoco.mjtGeom.mjGEOM_SPHERE,
            size=[s.foot_radius, 0.0, 0.0],
            pos=[r_foot * math.cos(phi), r_foot * math.sin(phi), s.foot_radius],
            mass=0.0,
            contype=FOOT_BITS[0],
            conaffinity=FOOT_BITS[1],
            **common,
        )
    body.add_site(name=f"{name}/rim", pos=[0.0, 0.0, s.foot_radius + s.height], size=[0.002, 0.0, 0.0], group=4)
    return body


def pyramid_positions(
    s: CupsScene, centre: tuple[float, float], row_dir: tuple[float, float]
) -> dict[str, tuple[float, float, float]]:
    """Base-centre positions of the six cups in the 3-2-1 pyramid (the table top at z = 0)."""
    u = np.asarray(row_dir, dtype=float)
    u = u / np.linalg.norm(u)
    c = np.asarray(centre, dtype=float)
    step = 2 * s.rim_radius + s.pyramid_gap
    tier_z = s.rim_inner_z + s.drop_clearance
    xy = {
        "base_left": c + step * u,
        "base_centre": c,
        "base_right": c - step * u,
        "middle_left": c + step / 2 * u,
        "middle_right": c - step / 2 * u,
        "top": c,
    }
    z = {"base_left": 0.0, "base_centre": 0.0, "base_right": 0.0, "middle_left": tier_z, "middle_right": tier_z}
    z["top"] = 2 * tier_z
    return {n: (float(xy[n][0]), float(xy[n][1]), float(z[n])) for n in CUPS}


class CupState:
    """Reads the cups' poses and contacts from MjData; the predicates of the task's checks.

    `hands`: pair name -> ids of that follower's finger bodies (a cup they touch is held by that pair);
    `arm_bodies`: ids of every follower body (a cup any of them touches is not resting).
    """

    def __init__(
        self,
        model: mujoco.MjModel,
        s: CupsScene,
        hands: dict[str, set[int]],
        arm_bodies: set[int],
        cups: tuple[str, ...] = CUPS,
    ):
        self.model = model
        self.s = s
        self.cups = tuple(cups)
        self.body = {n: model.body(n).id for n in self.cups}
        self.qvel = {n: int(model.jnt_dofadr[model.joint(n).id]) for n in self.cups}
        self.pitch = nesting_pitch(s)
        self.hand_of_body = {b: p for p, bodies in hands.items() for b in bodies}
        self.arm_bodies = set(arm_bodies) | set(self.hand_of_body)
        self._cup_of_body = {b: n for n, b in self.body.items()}

    def base(self, data: mujoco.MjData, cup: str) -> np.ndarray:
        return data.xpos[self.body[cup]]

    def axis(self, data: mujoco.MjData, cup: str) -> np.ndarray:
        return data.xmat[self.body[cup]].reshape(3, 3)[:, 2]

    def speed(self, data: mujoco.MjData, cup: str) -> float:
        a = self.qvel[cup]
        return float(np.linalg.norm(data.qvel[a : a + 3]))

    def contacts(self, data: mujoco.MjData) -> tuple[set[str], dict[str, set[str]]]:
        """(cups an arm touches, cup -> pairs whose fingers touch it) now."""
        touched: set[str] = set()
        held: dict[str, set[str]] = {}
        body_of = self.model.geom_bodyid
        for c in data.contact[: data.ncon]:
            b1, b2 = int(body_of[c.geom1]), int(body_of[c.geom2])
            for arm_b, cup_b in ((b1, b2), (b2, b1)):
                if arm_b in self.arm_bodies and cup_b in self._cup_of_body:
                    cup = self._cup_of_body[cup_b]
                    touched.add(cup)
                    if arm_b in self.hand_of_body:
                        held.setdefault(cup, set()).add(self.hand_of_body[arm_b])
        return touched, held

    def touched(self, data: mujoco.MjData) -> set[str]:
        return self.contacts(data)[0]

    def held_by(self, data: mujoco.MjData, cup: str, pair: str) -> bool:
        return pair in self.contacts(data)[1].get(cup, set())

    def nested_in(self, data: mujoco.MjData, inner: str, outer: str) -> bool:
        """`inner` sits in `outer` at the nesting pitch: axes within axis_tol and parallel, base height above
        the outer's base within pitch_tol of the pitch (a cup perched on the rim is a whole height up)."""
        s = self.s
        d = self.base(data, inner) - self.base(data, outer)
        a_out = self.axis(data, outer)
        along = float(d @ a_out)
        across = float(np.linalg.norm(d - along * a_out))
        tilt = angle_between(self.axis(data, inner), a_out)
        return across <= s.axis_tol and abs(along - self.pitch) <= s.pitch_tol and tilt <= s.tilt_tol

    def nested_chain(self, data: mujoco.MjData, cups: tuple[str, ...] | list[str]) -> bool:
        """Each of `cups` nested in the one before it."""
        return all(self.nested_in(data, b, a) for a, b in zip(cups[:-1], cups[1:], strict=False))

    def upright_on_table(self, data: mujoco.MjData, cup: str) -> bool:
        s = self.s
        return abs(float(self.base(data, cup)[2])) <= s.pitch_tol and self.axis(data, cup)[2] >= math.cos(s.tilt_tol)

    def resting(self, data: mujoco.MjData, cups: tuple[str, ...] | list[str]) -> bool:
        """Every one of `cups` slow and touched by no arm."""
        touched = self.touched(data)
        return all(self.speed(data, c) <= self.s.rest_speed and c not in touched for c in cups)

    def stack(self, data: mujoco.MjData, cups: tuple[str, ...] | list[str]) -> bool:
        """`cups[0]` upright on the table and each next cup nested in the one before."""
        return self.upright_on_table(data, cups[0]) and self.nested_chain(data, cups)

    def lifted(self, data: mujoco.MjData, cup: str, pair: str, min_z: float) -> bool:
        """The cup's base above `min_z`, held by `pair`'s fingers."""
        return float(self.base(data, cup)[2]) >= min_z and self.held_by(data, cup, pair)

    def fallen(self, data: mujoco.MjData) -> str | None:
        """A cup that has left the table (its base below the table top by more than fall_z)."""
        for c in self.cups:
            if float(self.base(data, c)[2]) < self.s.fall_z:
                return c
        return None


def scene_facts(s: CupsScene, positions: dict[str, tuple[float, float, float]], yaw: float) -> dict[str, Any]:
    return {
        "cups_start": {n: [round(v, 6) for v in p] for n, p in positions.items()},
        "pyramid_yaw": round(yaw, 6),
        "pitch": round(nesting_pitch(s), 6),
        "scene": asdict(s),
    }


# --- the task: scene, plan, checks (bihil.sim.task.Task) -------------------------------------------------

CONFIGURATIONS = ("default",)  # the paper's task has one start layout
CENTRE_STACK = ("base_centre", "base_left", "middle_left")
RIGHT_STACK = ("base_right", "middle_right", "top")
FINAL_STACK = CENTRE_STACK + RIGHT_STACK
FINGER_BODIES = ("finger_l", "finger_r")  # bihil/sim/assets/alpha.xml
PAD_GEOM = "pad_l"


def build_scene(
    scene_cfg: dict[str, Any],
    configuration: str,
    rng: np.random.Generator,
    camera_cfg: dict[str, Any],
    jitter_m: float = 0.01,
) -> Scene:
    """The bimanual base world (bihil.sim.bimanual) with the six cups in the 3-2-1 pyramid; the pyramid's
    place (jitter_m in x and y, or pyramid_jitter) and turn (yaw_jitter) are seeded, and so is each cup's ring
    (nothing depends on it, but no two episodes look alike)."""
    if configuration not in CONFIGURATIONS:
        raise ValueError(f"cups task: configuration must be one of {list(CONFIGURATIONS)}, got {configuration!r}")
    world_cfg, own = BimanualWorld.take(scene_cfg)
    s = CupsScene.from_cfg(own)
    scene = build_world(world_cfg, camera_cfg)
    spread = jitter_m if s.pyramid_jitter is None else s.pyramid_jitter
    centre = np.asarray(s.pyramid_xy, dtype=float) + jitter(rng, spread, 2)
    yaw = float(rng.uniform(-s.yaw_jitter, s.yaw_jitter))
    u = np.asarray(s.row_dir, dtype=float)
    row = (math.cos(yaw) * u[0] - math.sin(yaw) * u[1], math.sin(yaw) * u[0] + math.cos(yaw) * u[1])
    positions = pyramid_positions(s, (float(centre[0]), float(centre[1])), row)
    turns = rng.uniform(0.0, 2 * math.pi / s.wall_pieces, len(CUPS))
    for name, turn in zip(CUPS, turns, strict=True):
        add_cup(scene.spec.worldbody, s, name, positions[name], float(turn))
    scene.facts.update(scene_facts(s, positions, yaw))
    scene.facts["configuration"] = configuration
    return scene


def _pad_half_height(arm) -> float:
    """Half the finger pad's extent across the fingers (its height in a side grasp), from the arm's MJCF."""
    model = arm.mjcf_spec().compile()
    return float(model.geom_size[model.geom(PAD_GEOM).id][0])


class _Planner:
    """Waypoints of the scripted hands (world targets mapped into each arm's base frame)."""

    def __init__(self, scene: Scene, op: dict[str, Any], rng: np.random.Generator):
        self.scene = scene
        self.s = CupsScene.from_cfg(scene.facts["scene"])
        self.pitch = float(scene.facts["pitch"])
        self.rim = self.s.foot_radius + self.s.height  # a cup's rim above its base
        self.start = {n: np.asarray(p, dtype=float) for n, p in scene.facts["cups_start"].items()}
        self.speed = float(op["speed"])
        self.spread = float(op["speed_jitter"])
        self.rng = rng
        self.quat = {}
        self.pad_half = {}
        # The hand level, pointing along its base's forward axis (at the other arm, across the pyramid), the
        # fingers closing across it: the same orientation for every grasp, in the base frame.
        level = tool_quat(np.array([1.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0]))
        for name, pair in scene.pairs.items():
            self.quat[name] = level
            self.pad_half[name] = _pad_half_height(pair.arm)
        self.held_dz = dict.fromkeys(scene.pairs, 0.0)  # each hand's grasp offset along the cup it holds

    def dur(self, base: float) -> float:
        return base / self.speed * float(self.rng.uniform(1 - self.spread, 1 + self.spread))

    def wp(self, pair: str, xy, z: float, grip: str, base_s: float, noise: bool = True, **kw) -> Waypoint:
        n = jitter(self.rng, self.s.grasp_jitter, 2) if noise else np.zeros(2)
        p = world_to_base(self.scene.pairs[pair], [xy[0] + n[0], xy[1] + n[1], z])
        pose = tuple(float(v) for v in np.concatenate([p, self.quat[pair]]))
        return Waypoint(pose, grip, self.dur(base_s), **kw)

    def ready(self, pair: str, base_s: float | None = None) -> Waypoint:
        """The hand's first move and its waiting pose, straight ahead of the base (no variation: the same path
        from home every time; off the base's forward plane the IK loses the path where the wrist passes
        straight)."""
        pose = (self.s.ready_reach, 0.0, self.s.ready_z, *(float(v) for v in self.quat[pair]))
        return Waypoint(pose, GRIP_OPEN, self.dur(self.s.t_reach if base_s is None else base_s))

    def tcp_z(self, base_z: float) -> float:
        """The TCP height that grasps a cup whose base is at base_z."""
        return base_z + self.rim - self.s.grasp_below_rim

    def held_z(self, pair: str, base_z: float) -> float:
        """The TCP height of `pair`'s hand that puts the base of the cup it holds at base_z."""
        return self.tcp_z(base_z) + self.held_dz[pair]

    def pick(self, pair: str, xy, base_z: float, lift_to: float, settle: bool = False) -> list[Waypoint]:
        """Come down onto the cup at (xy, base_z) with the hand open, (`settle`: wait there `t_settle`,) squeeze,
        lift its base to `lift_to`."""
        s = self.s
        lo, hi = s.grasp_height_jitter
        self.held_dz[pair] = float(self.rng.uniform(lo, hi)) if hi > lo else lo
        z = self.held_z(pair, base_z)
        at = self.wp(pair, xy, z, GRIP_OPEN, s.t_descend)
        wait = [Waypoint(at.pose, GRIP_OPEN, self.dur(s.t_settle))] if settle and s.t_settle > 0 else []
        return [
            self.wp(pair, xy, z + s.approach_up, GRIP_OPEN, s.t_reach),
            at,
            *wait,
            self.wp(pair, xy, z, GRIP_CLOSE, s.t_grip, noise=False, contact=True, dwell=0.2),
            self.wp(pair, xy, self.held_z(pair, lift_to), GRIP_CLOSE, s.t_lift, noise=False, steady=True),
        ]

    def release_base(self, pair: str, into_rim: float) -> float:
        """The carried cup's base height at release into a cup whose rim is at `into_rim`; refuses a setting
        whose pads would come down onto that rim."""
        s = self.s
        base = into_rim - s.insert_depth
        pad_low = self.held_z(pair, base) - self.pad_half[pair]
        if pad_low < into_rim + s.pad_clearance:
            raise ValueError(
                f"cups scene: grasp_below_rim {s.grasp_below_rim} / insert_depth {s.insert_depth} (this grasp"
                f" {self.held_dz[pair]:+.4f} m along the cup, grasp_height_jitter {s.grasp_height_jitter}) put the "
                f"{pair} pads' lower edge {into_rim - pad_low:.4f} m below the rim it releases into"
            )
        return base

    def place(self, pair: str, from_xy, xy, carry_base: float, into_rim: float) -> list[Waypoint]:
        """Carry the held cup to over (xy) with its base at carry_base, lower it into the cup whose rim is at
        into_rim, let go and rise."""
        s = self.s
        rel = self.held_z(pair, self.release_base(pair, into_rim))
        return [
            self.wp(pair, xy, self.held_z(pair, carry_base), GRIP_CLOSE, s.t_carry),
            self.wp(pair, xy, rel, GRIP_CLOSE, s.t_lower, steady=True),
            self.wp(pair, xy, rel, GRIP_CLOSE, s.t_steady, noise=False, contact=True, dwell=s.t_steady),
            self.wp(pair, xy, rel, GRIP_OPEN, s.t_release, noise=False, contact=True, dwell=0.15),
            self.wp(pair, xy, rel + s.retreat_up, GRIP_OPEN, s.t_retreat, noise=False),
            self.ready(pair, s.t_park),
        ]

    def pick_and_nest(self, pair: str, cup: str, cup_base: np.ndarray, into_xy, into_rim: float) -> list[Waypoint]:
        lift = max(cup_base[2] + self.s.lift_up, into_rim + self.s.carry_clear)
        return self.pick(pair, cup_base[:2], cup_base[2], lift, settle=True) + self.place(
            pair, cup_base[:2], into_xy, lift, into_rim
        )


def make_plan(
    scene: Scene, subtasks: list[dict[str, Any]], op: dict[str, Any], rng: np.random.Generator
) -> list[SubtaskPlan]:
    """The scripted operator's plan, from the start layout (the taper centres each cup it drops, so the
    planned places hold to a millimetre). The right hand works the right half of the pyramid, the left hand the
    left half; then both pick up a stack, bring them together over the middle of the table, nest the right one
    into the left one in the air, and the left hand sets the stack of six down."""
    pl = _Planner(scene, op, rng)
    s, p, rim = pl.s, pl.pitch, pl.rim
    st = pl.start
    xy = {n: st[n][:2] for n in CUPS}
    base_r, base_l, base_c = st["base_right"], st["base_left"], st["base_centre"]
    mid_r = st["middle_right"]
    steps: dict[str, dict[str, list[Waypoint]]] = {}
    # 1-3: the upper tiers into the base layer. The top cup goes into the right middle cup (still on the rims).
    steps["nest_top_cup"] = {"right": pl.pick_and_nest("right", "top", st["top"], xy["middle_right"], mid_r[2] + rim)}
    steps["nest_middle_left"] = {
        "left": pl.pick_and_nest("left", "middle_left", st["middle_left"], xy["base_left"], base_l[2] + rim)
    }
    steps["nest_middle_right"] = {
        "right": pl.pick_and_nest("right", "middle_right", mid_r, xy["base_right"], base_r[2] + rim)
    }
    # 4: the left stack (two cups) into the centre cup.
    steps["nest_left_stack"] = {
        "left": pl.pick_and_nest("left", "base_left", base_l, xy["base_centre"], base_c[2] + rim)
    }
    # 5-8: both hands. The centre stack (3 cups) is held low, the right stack (3) above it.
    centre_top_rim = s.merge_base_z + 2 * p + rim
    right_base = centre_top_rim + s.merge_gap
    goal = np.asarray(s.centre_xy, dtype=float)
    steps["lift_both_stacks"] = {
        "left": pl.pick("left", xy["base_centre"], 0.0, s.merge_base_z),
        "right": pl.pick("right", xy["base_right"], 0.0, right_base),
    }
    steps["align_stacks"] = {
        "left": [pl.wp("left", goal, pl.held_z("left", s.merge_base_z), GRIP_CLOSE, s.t_carry, noise=False)],
        "right": [pl.wp("right", goal, pl.held_z("right", right_base), GRIP_CLOSE, s.t_carry, noise=False)],
    }
    rel = pl.held_z("right", pl.release_base("right", centre_top_rim))
    hold_left = pl.wp(
        "left", goal, pl.held_z("left", s.merge_base_z), GRIP_CLOSE, s.t_hold, noise=False, contact=True, dwell=0.1
    )
    steps["merge_stacks"] = {
        "left": [hold_left],
        "right": [
            pl.wp("right", goal, rel, GRIP_CLOSE, s.t_lower, noise=False, steady=True),
            pl.wp("right", goal, rel, GRIP_OPEN, s.t_release, noise=False, contact=True, dwell=0.3),
            pl.wp("right", goal, rel + s.retreat_up, GRIP_OPEN, s.t_retreat, noise=False),
            pl.ready("right", s.t_park),
        ],
    }
    down = pl.held_z("left", -s.place_press)
    steps["place_stack"] = {
        "left": [
            pl.wp("left", goal, down, GRIP_CLOSE, s.t_lower, noise=False, contact=True, dwell=0.2),
            pl.wp("left", goal, down, GRIP_OPEN, s.t_release, noise=False, contact=True, dwell=0.15),
            pl.wp("left", goal, down + s.retreat_up, GRIP_OPEN, s.t_retreat, noise=False),
        ],
        "right": [
            pl.wp("right", goal + (pl.start["base_right"][:2] - goal), rel + s.retreat_up, GRIP_OPEN, s.t_retreat)
        ],
    }
    plan = []
    started: set[str] = set()
    for sub in subtasks:
        if sub["name"] not in steps:
            raise ValueError(f"cups task: no operator plan for subtask {sub['name']!r}; known: {sorted(steps)}")
        hands = dict(steps[sub["name"]])
        for pair in hands:
            if pair not in started:
                hands[pair] = [pl.ready(pair), *hands[pair]]
                started.add(pair)
        plan.append(SubtaskPlan(sub["name"], sub["instruction"], hands))
    return plan


def _state(model: mujoco.MjModel, scene: Scene) -> CupState:
    s = CupsScene.from_cfg(scene.facts["scene"])
    hands, arm_bodies = {}, set()
    for name, pair in scene.pairs.items():
        hands[name] = {model.body(pair.follower + b).id for b in FINGER_BODIES}
        arm_bodies |= {b for b in range(model.nbody) if model.body(b).name.startswith(pair.follower)}
    return CupState(model, s, hands, arm_bodies)


def held_for(pred, seconds: float):
    """A predicate on MjData that is true once `pred` has been true without a break for `seconds` of
    simulated time (data.time)."""
    since = [None]

    def check(data) -> bool:
        if not pred(data):
            since[0] = None
            return False
        if since[0] is None or data.time < since[0]:  # a new episode's data starts at t = 0 again
            since[0] = data.time
        return data.time - since[0] >= seconds

    return check


def subtask_checks(model: mujoco.MjModel, scene: Scene) -> dict[str, Any]:
    """One predicate per subtask on the simulator state. A cup let go of counts once it has rested
    (slow, untouched) for rest_hold_s."""
    st = _state(model, scene)
    s = st.s
    goal = np.asarray(s.centre_xy, dtype=float)

    def settled(pred):
        return held_for(pred, s.rest_hold_s)

    def nested_resting(inner: str, outer: str):
        return settled(lambda data: st.nested_in(data, inner, outer) and st.resting(data, [inner]))

    def aligned(data) -> bool:
        d = st.base(data, "base_right") - st.base(data, "base_centre")
        return (
            st.lifted(data, "base_centre", "left", s.lifted_z)
            and st.lifted(data, "base_right", "right", s.lifted_z)
            and float(np.hypot(d[0], d[1])) <= s.align_tol
            and float(d[2]) > 2 * st.pitch + s.foot_radius + s.height
        )

    def final(data) -> bool:
        xy = st.base(data, "base_centre")[:2]
        return (
            st.stack(data, FINAL_STACK)
            and st.resting(data, FINAL_STACK)
            and float(np.linalg.norm(xy - goal)) <= s.centre_tol
        )

    return {
        "nest_top_cup": nested_resting("top", "middle_right"),
        "nest_middle_left": nested_resting("middle_left", "base_left"),
        "nest_middle_right": settled(
            lambda data: (
                st.nested_in(data, "middle_right", "base_right")
                and st.nested_in(data, "top", "middle_right")
                and st.resting(data, RIGHT_STACK[1:])
            )
        ),
        "nest_left_stack": settled(lambda data: st.stack(data, CENTRE_STACK) and st.resting(data, CENTRE_STACK)),
        "lift_both_stacks": lambda data: (
            st.lifted(data, "base_centre", "left", s.lifted_z)
            and st.lifted(data, "base_right", "right", s.lifted_z)
            and st.nested_chain(data, CENTRE_STACK)
            and st.nested_chain(data, RIGHT_STACK)
        ),
        "align_stacks": aligned,
        "merge_stacks": lambda data: (
            st.nested_chain(data, FINAL_STACK)
            and st.held_by(data, "base_centre", "left")
            and not st.held_by(data, "base_right", "right")
        ),
        "place_stack": settled(final),
    }


def failure_check(model: mujoco.MjModel, scene: Scene):
    """A cup knocked off the table cannot be recovered."""
    st = _state(model, scene)

    def failed(data) -> str | None:
        cup = st.fallen(data)
        return None if cup is None else f"the {cup.replace('_', ' ')} cup fell off the table"

    return failed
