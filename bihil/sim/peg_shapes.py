"""Peg cross-sections and their holes as convex pieces, for MuJoCo (which collides a mesh as its convex hull).

A peg is the union of convex prisms (one body, so its pieces never collide with each other); its hole is a
square cell tiled by convex prisms around the peg's outline grown by the clearance. The tiling is radial: a
ray from the cell centre through every vertex of the hole outline cuts the cell into sectors, each bounded by
one outline edge, two rays and the cell's border. A sector is convex whenever the outline is star-shaped about
the centre with every edge seen from the centre (all four shapes here), which `is_convex` lets a test check.

Everything is 2-D polygons in metres, counter-clockwise, in the peg's (or hole's) own frame: the axis of
symmetry at the origin. Shapes follow FMB's peg set (rectangle, round, hexagon, 3-prong); FMB's CAD sizes are
not public text, so the nominal sizes here are chosen in its range (20-35 mm across) and scaled as the paper.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

SHAPES = ("rectangle", "round", "hexagon", "three_prong")


@dataclass(frozen=True)
class PegShape:
    """One peg's cross-section. `size` [m, before `scale`]: rectangle (length, width); round (diameter,);
    hexagon (across corners,); three_prong (arm length from the axis, arm width). `sides`: polygon sides
    of a round peg (its hole has as many)."""

    name: str
    shape: str
    size: tuple[float, ...]
    scale: float = 1.0
    sides: int = 24

    def __post_init__(self) -> None:
        want = {"rectangle": 2, "round": 1, "hexagon": 1, "three_prong": 2}
        if self.shape not in want:
            raise ValueError(f"peg {self.name!r}: unknown shape {self.shape!r}; known: {list(SHAPES)}")
        if len(self.size) != want[self.shape] or min(self.size) <= 0:
            raise ValueError(
                f"peg {self.name!r}: a {self.shape} needs {want[self.shape]} positive sizes, got {self.size}"
            )
        if self.shape == "three_prong" and self.size[0] <= self.size[1] / math.sqrt(3):
            raise ValueError(f"peg {self.name!r}: three_prong arms shorter than their notch ({self.size})")

    @property
    def dims(self) -> tuple[float, ...]:
        return tuple(v * self.scale for v in self.size)

    @property
    def symmetry(self) -> int:
        """Rotational symmetry order about the axis: a yaw of 2 pi / symmetry maps the peg onto itself."""
        return {"rectangle": 2, "round": self.sides, "hexagon": 6, "three_prong": 3}[self.shape]

    @property
    def grip_width(self) -> float:
        """The width across the faces the fingers close on (the peg's local y axis)."""
        d = self.dims
        if self.shape == "rectangle":
            return d[1]
        if self.shape == "round":
            return d[0] * math.cos(math.pi / self.sides)
        if self.shape == "hexagon":
            return d[0] * math.cos(math.pi / 6)
        return d[1]  # across one arm (the arm along +x)


def _rot(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s], [s, c]])


def _rectangle(length: float, width: float) -> np.ndarray:
    hx, hy = length / 2, width / 2
    return np.array([[-hx, -hy], [hx, -hy], [hx, hy], [-hx, hy]])


def _regular(n: int, circumradius: float, phase: float = 0.0) -> np.ndarray:
    a = phase + 2 * math.pi * np.arange(n) / n
    return circumradius * np.column_stack([np.cos(a), np.sin(a)])


def peg_outline(peg: PegShape) -> np.ndarray:
    """The cross-section's boundary, counter-clockwise (N, 2)."""
    d = peg.dims
    if peg.shape == "rectangle":
        return _rectangle(d[0], d[1])
    if peg.shape == "round":
        # Flats at +-y (phase pi / n), so the fingers close on two flats.
        return _regular(peg.sides, d[0] / 2, math.pi / peg.sides)
    if peg.shape == "hexagon":
        return _regular(6, d[0] / 2, math.pi / 6)  # corners at +-30 degrees: flats at +-y
    arm, width = d
    notch_r = width / math.sqrt(3)  # the inner corner between two arms 120 degrees apart
    pts = []
    for k in range(3):
        a = 2 * math.pi * k / 3
        r = _rot(a)
        pts.append(r @ [arm, -width / 2])
        pts.append(r @ [arm, width / 2])
        pts.append(notch_r * np.array([math.cos(a + math.pi / 3), math.sin(a + math.pi / 3)]))
    return np.array(pts)


def peg_parts(peg: PegShape) -> list[np.ndarray]:
    """Convex polygons whose union is the cross-section: the outline itself for a convex shape, one
    rectangle per arm (from the axis to the tip) for a 3-prong."""
    if peg.shape != "three_prong":
        return [peg_outline(peg)]
    arm, width = peg.dims
    arm_box = np.array([[0.0, -width / 2], [arm, -width / 2], [arm, width / 2], [0.0, width / 2]])
    return [arm_box @ _rot(2 * math.pi * k / 3).T for k in range(3)]


def offset_polygon(poly: np.ndarray, d: float) -> np.ndarray:
    """Every edge moved outward by `d` (counter-clockwise input), corners mitred: the clearance outline."""
    n = len(poly)
    out = []
    for i in range(n):
        p0, p1, p2 = poly[i - 1], poly[i], poly[(i + 1) % n]
        e0, e1 = p1 - p0, p2 - p1
        n0 = np.array([e0[1], -e0[0]]) / np.linalg.norm(e0)  # outward normal of a CCW edge
        n1 = np.array([e1[1], -e1[0]]) / np.linalg.norm(e1)
        # Intersection of the two offset lines: p1 + d * (n0 + n1) / (1 + n0 . n1).
        out.append(p1 + d * (n0 + n1) / (1.0 + float(n0 @ n1)))
    return np.array(out)


def _ray_square_hit(direction: np.ndarray, half: float) -> np.ndarray:
    """Where a ray from the centre leaves the square [-half, half]^2."""
    t = half / np.max(np.abs(direction))
    return direction * t


def hole_sectors(outline: np.ndarray, half: float) -> list[np.ndarray]:
    """Convex polygons tiling the square [-half, half]^2 minus `outline` (CCW, star-shaped about the
    origin): one per outline edge."""
    if np.max(np.abs(outline)) >= half:
        raise ValueError(f"hole outline reaches {np.max(np.abs(outline)):.4f} m, beyond its cell's half size {half}")
    corners = np.array([[half, half], [-half, half], [-half, -half], [half, -half]])
    corner_ang = np.arctan2(corners[:, 1], corners[:, 0])
    ang = np.arctan2(outline[:, 1], outline[:, 0])
    sectors = []
    n = len(outline)
    for i in range(n):
        a0, a1 = ang[i], ang[(i + 1) % n]
        span = (a1 - a0) % (2 * math.pi)
        inside = [c for c, ca in zip(corners, corner_ang, strict=True) if 0 < (ca - a0) % (2 * math.pi) < span]
        pts = [outline[i], outline[(i + 1) % n], _ray_square_hit(outline[(i + 1) % n], half)]
        pts += sorted(inside, key=lambda c: -((math.atan2(c[1], c[0]) - a0) % (2 * math.pi)))
        pts.append(_ray_square_hit(outline[i], half))
        sectors.append(np.array(pts))
    return sectors


def chamfered_sector_prisms(outline: np.ndarray, half: float, z0: float, z1: float, chamfer: float) -> list[np.ndarray]:
    """The 3-D vertices of each sector of `hole_sectors`, extruded from z0 to z1, with the rim bevelled at
    45 degrees by `chamfer` (0: square edges): at z1 the sector's inner edge lies on the outline grown by
    `chamfer` (mitred), below z1 - chamfer on the outline itself. Neighbouring sectors share the vertices of
    their common side at every level, so the bevel has no gaps; each sector stays on the outer side of its
    outline edge, so none reaches into the hole."""
    sectors = hole_sectors(outline, half)
    if chamfer <= 0:
        return [prism_vertices(sec, z0, z1) for sec in sectors]
    if chamfer >= z1 - z0:
        raise ValueError(f"chamfer {chamfer} m is not smaller than the hole depth {z1 - z0} m")
    grown = offset_polygon(outline, chamfer)
    n = len(outline)
    out = []
    for i, sec in enumerate(sectors):
        top = sec.copy()
        top[0], top[1] = grown[i], grown[(i + 1) % n]  # the sector's inner edge: outline[i] -> outline[i + 1]
        out.append(np.vstack([prism_vertices(sec, z0, z1 - chamfer), np.column_stack([top, np.full(len(top), z1)])]))
    return out


def polygon_area(poly: np.ndarray) -> float:
    """Signed area (positive counter-clockwise)."""
    x, y = poly[:, 0], poly[:, 1]
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))


def is_convex(poly: np.ndarray, tol: float = 1e-12) -> bool:
    """Every turn has the same sign (collinear points allowed)."""
    e = np.roll(poly, -1, axis=0) - poly
    cross = e[:, 0] * np.roll(e[:, 1], -1) - e[:, 1] * np.roll(e[:, 0], -1)
    return bool(np.all(cross >= -tol) or np.all(cross <= tol))


def prism_vertices(poly: np.ndarray, z0: float, z1: float) -> np.ndarray:
    """The 3-D vertices of `poly` extruded from z0 to z1 (MuJoCo takes their convex hull)."""
    n = len(poly)
    return np.vstack([np.column_stack([poly, np.full(n, z0)]), np.column_stack([poly, np.full(n, z1)])])
