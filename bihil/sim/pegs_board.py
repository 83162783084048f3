"""The 4-Peg-in-Hole objects: the pegs (free bodies, unions of convex prisms) and the board with their holes
(a static body of convex prisms), added to a `mujoco.MjSpec`, and the scene parameters they are built from.

Frames. A peg's body frame has its origin at the centre of the peg's bottom face, z along its axis, x along
its cross-section's x (peg_shapes.py). A hole's site `hole_<peg>` sits at the centre of the hole's bottom (the
top of the board's base plate), z up, x along the hole outline's x: a peg is fully home when its frame
coincides with its hole's site up to a symmetry yaw.

Contact (one set for peg-peg, peg-board, peg-table; the finger pads bring their own friction and condim, and
MuJoCo takes the larger of each pair):
- margin 0 on every piece: multiccd (several contact points between two flat faces, so a peg standing on
  the base plate or on a rim does not rock on a single point; MuJoCo issue #1544, a peg "stuck and shaking")
  is skipped for geoms with a positive margin;
- condim 3 and friction 0.4 (printed PLA on PLA); the pads' condim 4 adds torsional friction in the grasp;
- solref (0.004 s, 1): 4 x the 1 ms step (MuJoCo raises time constants below 2 steps) and stiff enough
  that a peg pressed into a wall with the arms' forces sinks in by far less than the 0.75 mm clearance
  (measured in tests/test_pegs.py: the rig's penetration figure); solimp (0.95, 0.99, 0.001) as the balls
  scene, reaching full stiffness within 1 mm;
- walls of 20 mm sectors, not thin plates: nothing tunnels at 1 ms (a peg moves < 0.2 mm a step).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import Any

import mujoco
import numpy as np

from bihil.sim.peg_shapes import (
    PegShape,
    chamfered_sector_prisms,
    offset_polygon,
    peg_outline,
    peg_parts,
    prism_vertices,
)
from bihil.sim.task import scene_kwargs


@dataclass(frozen=True)
class PegSpec:
    """One peg as configured: shape and nominal size [m] (before `PegsScene.scale`), colour."""

    name: str
    shape: str
    size: tuple[float, ...]
    rgba: tuple[float, float, float, float]


def _default_pegs() -> tuple[PegSpec, ...]:
    return (
        PegSpec("rectangle", "rectangle", (0.030, 0.020), (0.85, 0.2, 0.15, 1.0)),
        PegSpec("round", "round", (0.025,), (0.95, 0.75, 0.1, 1.0)),
        PegSpec("hexagon", "hexagon", (0.028,), (0.2, 0.45, 0.9, 1.0)),
        PegSpec("three_prong", "three_prong", (0.018, 0.010), (0.2, 0.7, 0.3, 1.0)),
    )


@dataclass(frozen=True)
class PegsScene:
    """Scene geometry [m] and contact parameters. Every field can be overridden from `task.scene`.

    `scale` applies to the pegs' cross-sections, their height and the hole depth (the paper prints FMB's
    pegs and holes at 0.8 of their size); the clearance and the board's cells are as built."""

    pegs: tuple[PegSpec, ...] = field(default_factory=_default_pegs)
    scale: float = 0.8
    peg_height: float = 0.050  # nominal; 40 mm scaled
    hole_depth: float = 0.025  # nominal; 20 mm scaled
    clearance: float = 0.00075  # per side, between the peg's faces and its hole's walls
    chamfer: float = 0.002  # 45-degree bevel of the holes' rims [m] (0: square edges)
    round_sides: int = 24  # polygon sides of the round peg and its hole
    cell_half: float = 0.024  # each hole sits in a square cell of this half size
    base_thickness: float = 0.006  # the board's base plate under the cells (the holes' bottom)
    density: float = 1240.0  # printed PLA [kg/m^3]
    friction: tuple[float, float, float] = (0.4, 0.005, 0.0001)
    solref: tuple[float, float] = (0.004, 1.0)
    solimp: tuple[float, float, float] = (0.95, 0.99, 0.001)
    board_rgba: tuple[float, float, float, float] = (0.55, 0.42, 0.3, 1.0)
    # Predicates.
    inserted_fraction: float = 0.7  # a peg is in once this fraction of the hole's depth is filled
    aligned_deg: float = 8.0  # ... with its axis within this angle of the hole's
    lateral_tol: float = 0.003  # ... and its axis this close to the hole's centre
    fall_z: float = -0.02  # a peg below this height has fallen off the table

    @classmethod
    def from_cfg(cls, scene_cfg: dict[str, Any], known_extra: frozenset[str] = frozenset()) -> PegsScene:
        """From `task.scene`; keys in `known_extra` belong to the caller (the task layout) and are skipped."""
        kw = scene_kwargs(cls, scene_cfg, "pegs", known_extra)
        if "pegs" in kw:
            kw["pegs"] = tuple(_peg_spec(p) for p in scene_cfg["pegs"])
        s = cls(**kw)
        names = [p.name for p in s.pegs]
        if len(set(names)) != len(names):
            raise ValueError(f"task.scene.pegs: peg names must be distinct, got {names}")
        if not 0 < s.inserted_fraction <= 1:
            raise ValueError(f"task.scene.inserted_fraction must be in (0, 1], got {s.inserted_fraction}")
        return s

    def shape(self, peg: PegSpec) -> PegShape:
        return PegShape(peg.name, peg.shape, tuple(peg.size), self.scale, self.round_sides)

    @property
    def height(self) -> float:
        return self.peg_height * self.scale

    @property
    def depth(self) -> float:
        return self.hole_depth * self.scale

    def to_facts(self) -> dict[str, Any]:
        return asdict(self)


def _peg_spec(p: Any) -> PegSpec:
    if isinstance(p, PegSpec):
        return p
    try:
        return PegSpec(str(p["name"]), str(p["shape"]), tuple(float(v) for v in p["size"]), tuple(p["rgba"]))
    except (KeyError, TypeError) as err:
        raise ValueError(f"task.scene.pegs: each peg needs name, shape, size and rgba; got {p!r} ({err})") from err


def _contact(geom, s: PegsScene) -> None:
    geom.condim = 3
    geom.friction = list(s.friction)
    geom.solref = list(s.solref)
    geom.solimp = list(s.solimp) + [0.5, 2.0]
    geom.margin = 0.0


def add_peg(spec: mujoco.MjSpec, s: PegsScene, peg: PegSpec, pos, yaw: float) -> mujoco.MjsBody:
    """A free peg standing upright at `pos` (bottom centre) with yaw `yaw` [rad]."""
    shape = s.shape(peg)
    body = spec.worldbody.add_body(name=f"peg_{peg.name}", pos=list(pos), quat=_yaw_quat(yaw))
    body.add_freejoint(name=f"peg_{peg.name}")
    for i, part in enumerate(peg_parts(shape)):
        mesh = spec.add_mesh(name=f"peg_{peg.name}_{i}", uservert=prism_vertices(part, 0.0, s.height).ravel().tolist())
        mesh.inertia = mujoco.mjtMeshInertia.mjMESH_INERTIA_CONVEX
        g = body.add_geom(name=f"peg_{peg.name}_{i}", type=mujoco.mjtGeom.mjGEOM_MESH, meshname=mesh.name)
        g.density = s.density
        g.rgba = list(peg.rgba)
        _contact(g, s)
    return body


def hole_layout(s: PegsScene) -> dict[str, float]:
    """Each hole's centre along the board's x axis (cells side by side, in the order of `pegs`)."""
    n = len(s.pegs)
    return {p.name: (i - (n - 1) / 2) * 2 * s.cell_half for i, p in enumerate(s.pegs)}


def add_board(spec: mujoco.MjSpec, s: PegsScene, pos, yaw: float) -> mujoco.MjsBody:
    """The static board: a base plate and, per hole, its cell of convex sectors; a site per hole bottom."""
    body = spec.worldbody.add_body(name="board", pos=list(pos), quat=_yaw_quat(yaw))
    layout = hole_layout(s)
    half_len = len(s.pegs) * s.cell_half
    plate = body.add_geom(name="board_plate", type=mujoco.mjtGeom.mjGEOM_BOX)
    plate.size = [half_len, s.cell_half, s.base_thickness / 2]
    plate.pos = [0.0, 0.0, s.base_thickness / 2]
    plate.rgba = list(s.board_rgba)
    _contact(plate, s)
    z0, z1 = s.base_thickness, s.base_thickness + s.depth
    for peg in s.pegs:
        cx = layout[peg.name]
        outline = offset_polygon(peg_outline(s.shape(peg)), s.clearance)
        for j, verts in enumerate(chamfered_sector_prisms(outline, s.cell_half, z0, z1, s.chamfer)):
            verts = verts + [cx, 0.0, 0.0]
            mesh = spec.add_mesh(name=f"board_{peg.name}_{j}", uservert=verts.ravel().tolist())
            g = body.add_geom(name=f"board_{peg.name}_{j}", type=mujoco.mjtGeom.mjGEOM_MESH, meshname=mesh.name)
            g.rgba = list(s.board_rgba)
            _contact(g, s)
        site = body.add_site(name=f"hole_{peg.name}", pos=[cx, 0.0, z0])
        site.size = [0.002, 0.002, 0.002]
        site.group = 4
    return body


def _yaw_quat(yaw: float) -> list[float]:
    return [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)]


class PegState:
    """Reads the pegs' state from MjData: each peg's depth in its hole, alignment, contacts with given pads.

    `pads`: pair name -> (pad geom name, pad geom name) of that pair's follower fingers; `only`: the pegs the
    model holds, when not all of the scene's (the test rig's single peg)."""

    def __init__(
        self,
        model: mujoco.MjModel,
        s: PegsScene,
        pads: dict[str, tuple[str, str]] | None = None,
        only: list[str] | None = None,
    ):
        self.s = s
        self.names = [p.name for p in s.pegs if only is None or p.name in only]
        self.body = {n: model.body(f"peg_{n}").id for n in self.names}
        self.site = {n: model.site(f"hole_{n}").id for n in self.names}
        # geom id -> peg index (or -1), for the contact scan.
        self.geom_peg = np.full(model.ngeom, -1, dtype=int)
        for i, n in enumerate(self.names):
            self.geom_peg[model.geom_bodyid == self.body[n]] = i
        self.pad_ids: dict[str, tuple[int, int]] = {}
        for pair, (a, b) in (pads or {}).items():
            self.pad_ids[pair] = (model.geom(a).id, model.geom(b).id)
        self.cos_aligned = math.cos(math.radians(s.aligned_deg))

    def in_hole_frame(self, name: str, data: mujoco.MjData) -> np.ndarray:
        """The peg's bottom centre in its hole's frame [m]."""
        r = data.site_xmat[self.site[name]].reshape(3, 3)
        return r.T @ (data.xpos[self.body[name]] - data.site_xpos[self.site[name]])

    def depth(self, name: str, data: mujoco.MjData) -> float:
        """How far the peg's bottom is below the hole's top [m] (0 at the rim, `s.depth` fully home)."""
        return self.s.depth - float(self.in_hole_frame(name, data)[2])

    def axis_cos(self, name: str, data: mujoco.MjData) -> float:
        """Cosine of the angle between the peg's axis and its hole's."""
        peg_z = data.xmat[self.body[name]].reshape(3, 3)[:, 2]
        hole_z = data.site_xmat[self.site[name]].reshape(3, 3)[:, 2]
        return float(peg_z @ hole_z)

    def _touching(self, name: str, data: mujoco.MjData) -> np.ndarray:
        """The geoms in contact with a peg (vectorised over the contact list: the checks run at the camera rate)."""
        if data.ncon == 0:
            return np.zeros(0, dtype=int)
        g = data.contact.geom[: data.ncon]
        i = self.names.index(name)
        return np.concatenate([g[self.geom_peg[g[:, 0]] == i, 1], g[self.geom_peg[g[:, 1]] == i, 0]])

    def held_by(self, name: str, data: mujoco.MjData) -> str | None:
        """The pair whose two finger pads both touch the peg, if any."""
        touch = self._touching(name, data)
        for pair, (a, b) in self.pad_ids.items():
            if np.any(touch == a) and np.any(touch == b):
                return pair
        return None

    def inserted(self, name: str, data: mujoco.MjData) -> bool:
        """At least `inserted_fraction` of the hole's depth filled, axis aligned and centred, released."""
        rel = self.in_hole_frame(name, data)
        return (
            self.s.depth - rel[2] >= self.s.inserted_fraction * self.s.depth
            and math.hypot(rel[0], rel[1]) <= self.s.lateral_tol
            and self.axis_cos(name, data) >= self.cos_aligned
            and self.held_by(name, data) is None
        )

    def fallen(self, data: mujoco.MjData) -> str | None:
        for n in self.names:
            if data.xpos[self.body[n]][2] < self.s.fall_z:
                return f"the {n} peg fell off the table"
        return None
