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
from dataclasses import asdict, dataclass, fields
from typing import Any

import mujoco
import numpy as np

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
# Contact bits. Walls touch walls (a cup bumping another, a tilted cup in a cup), feet, bottoms and the
# arms; the feet touch walls, bottoms and the table; a bottom touches walls (an upper tier standing on the
# rims below) and feet, not the table (the feet stand it there: a cylinder on a box is one contact point).
# MuJoCo's default bit 1 is the table's and the arms'. Two nested cups touch by the inner cup's feet on
# the outer cup's wall only.
BIT_DEFAULT, BIT_WALL, BIT_FOOT, BIT_BOTTOM = 1, 16, 32, 64
WALL_BITS = (BIT_WALL, BIT_WALL | BIT_FOOT | BIT_BOTTOM | BIT_DEFAULT)
FOOT_BITS = (BIT_FOOT, BIT_WALL | BIT_BOTTOM | BIT_DEFAULT)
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
    pyramid_gap: float = 0.002  # between neighbouring base rims
    drop_clearance: float = 0.0005  # upper tiers start this far above their resting height
    yaw_jitter: float = 0.08  # seeded turn of the whole pyramid about its centre [rad]
    # Predicates.
    axis_tol: float = 0.004  # nested: cup axes this close in the horizontal plane
    pitch_tol: float = 0.004  # ... and the height above the outer cup this close to the nesting pitch
    tilt_tol: float = 0.12  # ... and the axes this parallel [rad]
    rest_speed: float = 0.02  # a resting cup moves slower than this [m/s]
    fall_z: float = -0.03  # a cup whose base is below this has left the table

    @classmethod
    def from_cfg(cls, scene_cfg: dict[str, Any]) -> CupsScene:
        known = {f.name for f in fields(cls)}
        unknown = set(scene_cfg) - known
        if unknown:
            raise ValueError(
                f"task.scene has unknown keys {sorted(unknown)} for the cups scene; known: {sorted(known)}"
            )
        kw = {k: tuple(v) if isinstance(v, list) else v for k, v in scene_cfg.items()}
        s = cls(**kw)
        s.validate()
        return s

    def validate(self) -> None:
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

    `gripper_bodies`: ids of the bodies whose contact with a cup means the cup is held (the followers'
    fingers and hands); a cup touched by one of them is not resting.
    """

    def __init__(self, model: mujoco.MjModel, s: CupsScene, gripper_bodies: set[int], cups: tuple[str, ...] = CUPS):
        self.model = model
        self.s = s
        self.cups = tuple(cups)
        self.body = {n: model.body(n).id for n in self.cups}
        self.qvel = {n: int(model.jnt_dofadr[model.joint(n).id]) for n in self.cups}
        self.pitch = nesting_pitch(s)
        self.gripper_bodies = set(gripper_bodies)
        self._cup_of_body = {b: n for n, b in self.body.items()}

    def base(self, data: mujoco.MjData, cup: str) -> np.ndarray:
        return data.xpos[self.body[cup]]

    def axis(self, data: mujoco.MjData, cup: str) -> np.ndarray:
        return data.xmat[self.body[cup]].reshape(3, 3)[:, 2]

    def speed(self, data: mujoco.MjData, cup: str) -> float:
        a = self.qvel[cup]
        return float(np.linalg.norm(data.qvel[a : a + 3]))

    def touched_by_gripper(self, data: mujoco.MjData) -> set[str]:
        """Cups in contact with a gripper body now."""
        out = set()
        body_of = self.model.geom_bodyid
        for i in range(data.ncon):
            c = data.contact[i]
            b1, b2 = int(body_of[c.geom1]), int(body_of[c.geom2])
            if b1 in self.gripper_bodies and b2 in self._cup_of_body:
                out.add(self._cup_of_body[b2])
            elif b2 in self.gripper_bodies and b1 in self._cup_of_body:
                out.add(self._cup_of_body[b1])
        return out

    def nested_in(self, data: mujoco.MjData, inner: str, outer: str) -> bool:
        """`inner` sits in `outer` at the nesting pitch: axes within axis_tol and parallel, base height above
        the outer's base within pitch_tol of the pitch (a cup perched on the rim is a whole height up)."""
        s = self.s
        d = self.base(data, inner) - self.base(data, outer)
        a_out = self.axis(data, outer)
        along = float(d @ a_out)
        across = float(np.linalg.norm(d - along * a_out))
        tilt = math.acos(min(1.0, float(self.axis(data, inner) @ a_out)))
        return across <= s.axis_tol and abs(along - self.pitch) <= s.pitch_tol and tilt <= s.tilt_tol

    def upright_on_table(self, data: mujoco.MjData, cup: str) -> bool:
        s = self.s
        return abs(float(self.base(data, cup)[2])) <= s.pitch_tol and self.axis(data, cup)[2] >= math.cos(s.tilt_tol)

    def resting(self, data: mujoco.MjData, cups: tuple[str, ...] | list[str], touched: set[str] | None = None) -> bool:
        """Every one of `cups` slow and touched by no gripper."""
        touched = self.touched_by_gripper(data) if touched is None else touched
        return all(self.speed(data, c) <= self.s.rest_speed and c not in touched for c in cups)

    def stack(self, data: mujoco.MjData, cups: tuple[str, ...] | list[str]) -> bool:
        """`cups[0]` upright on the table and each next cup nested in the one before."""
        return self.upright_on_table(data, cups[0]) and all(
            self.nested_in(data, b, a) for a, b in zip(cups[:-1], cups[1:], strict=False)
        )

    def lifted(self, data: mujoco.MjData, cup: str, min_z: float) -> bool:
        """The cup's base above `min_z` and the cup touched by a gripper."""
        return float(self.base(data, cup)[2]) >= min_z and cup in self.touched_by_gripper(data)

    def fallen(self, data: mujoco.MjData) -> str | None:
        for c in self.cups:
            if float(self.base(data, c)[2]) < self.s.fall_z:
                return c
        return None


def scene_facts(s: CupsScene, positions: dict[str, tuple[float, float, float]], yaw: float) -> dict[str, Any]:
    return {
        "cups_start": {n: [round(v, 5) for v in p] for n, p in positions.items()},
        "pyramid_yaw": round(yaw, 5),
        "pitch": round(nesting_pitch(s), 6),
        "scene": asdict(s),
    }
