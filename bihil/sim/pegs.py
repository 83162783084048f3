"""4-Peg-in-Hole (bimanual): four FMB-style pegs (rectangle, round, hexagon, 3-prong; bihil.sim.peg_shapes) stand
on the table, two on each arm's side; each arm picks its pegs and inserts them into the matching holes of the
board between the arms (bihil.sim.pegs_board), alternating arms: 8 subtasks, pick and insert per peg.

Layout (on the bimanual base world, bihil.sim.bimanual: origin at the table centre, left arm at +y): the board
lies across the table centre with its holes along the world y axis, so the two holes on the +y half are the left
arm's and the two on the -y half the right arm's; each arm's pegs stand on its side of the board, nearer the
arm. Every position gets seeded jitter (`jitter_m`), every peg a seeded yaw; the plan reads them from the facts.

Grasps are top-down, the fingers closing on two parallel faces of the peg (its local y faces; across one arm, off
the axis, for the 3-prong), the TCP a little below the peg's top so that the pads stay clear of the board when the
peg is home. An insertion: carry above the hole, turn the peg to the hole's yaw (the symmetric yaw nearest the
grasp's, so the wrist turns least), come down to just above the rim and settle, then press down to beyond the
hole's bottom (a contact move: the hand pushes and feels the peg stop), let go and retreat. With
`sim.operator.realign` the insertion is planned when it starts, from where the peg actually sits in the fingers
(as a person lines up what they hold); otherwise from where it stood, and the only alignment is the follower's
tracking and what the contact forces do to the peg in the compliant grasp.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import Any

import mujoco
import numpy as np

from bihil.sim.alpha import mat_to_quat
from bihil.sim.bimanual import OBJECT_CONAFFINITY, OBJECT_CONTYPE, BimanualWorld, build_world
from bihil.sim.pegs_board import PegsScene, PegState, add_board, add_peg, hole_layout
from bihil.sim.task import (
    GRIP_CLOSE,
    GRIP_OPEN,
    ArmPair,
    Scene,
    SubtaskPlan,
    Waypoint,
    jitter,
    world_to_base,
    world_to_base_quat,
)

CONFIGURATIONS = ("default",)  # the paper's task has one arrangement


@dataclass(frozen=True)
class PegsLayout:
    """Where things stand and how the hands move [m, rad]. Every field can be overridden from `task.scene`."""

    board_xy: tuple[float, float] = (0.06, 0.0)
    board_yaw: float = math.pi / 2  # the board's x (its row of holes) along world +y
    # The board's own jitter [m] (None: the task's, sim.position_jitter_m, as every peg's; also in the recording,
    # which sim.demo_position_jitter_m does not widen). 0 is a board fixed to the table, as FMB's is.
    board_jitter: float | None = None
    # Which pair works on which peg, and the order of the subtasks' pegs is the task config's.
    peg_pair: tuple[tuple[str, str], ...] = (
        ("rectangle", "right"),
        ("round", "right"),
        ("hexagon", "left"),
        ("three_prong", "left"),
    )
    peg_xy: tuple[tuple[float, float], ...] = ((-0.09, -0.17), (0.13, -0.17), (-0.09, 0.17), (0.13, 0.17))
    # The pegs' own place jitter [m] (None: the task's, as board_jitter): a tray or marks that set each peg down
    # about where the demonstrations had it.
    peg_jitter: float | None = None
    peg_yaw_jitter: float = 0.35  # [rad] each peg's start yaw, uniform around the arm's natural grasp yaw
    # The hand closes where the peg's mark is (`peg_xy`), not where the peg stands, as a trained hand does (it
    # reaches for the demonstrations' mean grasp): the peg sits off-centre in the fingers by its place jitter, and
    # the realign over the hole (sim.operator.realign) lines it up from there, which the demonstrations then show.
    grasp_at_mark: bool = False
    grasp_below_top: float = 0.004  # the TCP this far below a peg's top when grasping
    pad_margin: float = 0.001  # the 3-prong's pads stay this far clear of the notch beside the gripped arm
    hover: float = 0.05  # above a peg before grasping it (TCP height over the grasp)
    carry_gap: float = 0.02  # a carried peg's bottom above the board's top
    above_rim: float = 0.012  # the peg's bottom over the rim before the final approach
    # There the hand waits (at most `converge_timeout_s`) until the peg turns slower than this in the fingers.
    still_rad_s: float = 0.05
    rim_gap: float = 0.003  # ... and where it settles right before pressing in
    press_past: float = 0.004  # the press aims this far below the hole's bottom (the hand feels the stop)
    # Search by touch (off at (0, 0)): the hand aims the peg this far [min, max] beside its hole, in a seeded
    # direction, sets it down on the board, and slides it over the hole pressing down, as a person on a bilateral
    # leader feels for a hole. The demonstrations then show a peg resting on the board beside its hole and what
    # to do there: the state a trained low level stopped in (docs/results.md, 2026-12-21).
    search_miss: tuple[float, float] = (0.0, 0.0)
    search_press: float = 0.002  # the touch and the slide aim the peg's bottom this far below the board's top
    # The miss's direction: any (None), or within this half-angle [rad] of the direction from the hole to the
    # arm's base: the hand comes up short and slides on the way it was going. A trained low level that stopped
    # beside the hole had slid the same way whichever side it stood on (docs/results.md, 2026-12-23 night).
    search_cone: float | None = None
    touch_s: float = 0.6
    slide_s: float = 1.2
    # The slide ends on the clock (a contact move) or once the hand has reached the hole (converged, at most
    # `converge_timeout_s`): pressing 2 mm, the round peg of recorder episode 27 lagged 3.5 mm behind the hand
    # when the clock ran out, and the press from there tipped it over.
    slide_converges: bool = False
    # Instead of the slide (which goes to where the hole is), a spiral (pitch [m], 0: off): from where it set the
    # peg down the hand traces an Archimedean spiral outwards, pressing lightly, in steps of `spiral_step` at
    # `spiral_speed` [m/s, before sim.operator.speed], and feels at the end of each step whether the peg dropped
    # `spiral_drop` into the board; then it presses in. It needs no knowledge of which way the hole lies, only
    # that it is within the spiral (`search_miss`'s max + one pitch): what a person does on a bilateral leader,
    # and what a trained low level that sets the peg down a few mm off could repeat.
    spiral_pitch: float = 0.0
    spiral_step: float = 0.002
    spiral_speed: float = 0.012
    # Pressing 1 mm (the touch too) and resting 0.1 s at each step's end: with 2 mm and no rest the round peg of
    # recorder episode 15 crossed its hole 2.5 mm off centre without dropping, caught the chamfer's edge and tipped
    # 8 deg, and the three-prong of episode 10 passed its hole three times; at half the speed instead of the rest
    # the round peg of episode 5 crossed 0.4 mm off centre without dropping (bench/pegs.py, docs/results.md
    # 2026-12-25).
    spiral_press: float = 0.001
    spiral_dwell_s: float = 0.1
    # A peg tipped this much more [deg] than at the touch has caught the hole's edge: press in there too (0: off).
    # Recorder seeds 0-41 (bench/pegs.py, search_miss [0.004, 0.010], pitch 3 mm): 39 of 42 complete with 1 deg, 36
    # without; the round peg of episode 6 caught 2.3 mm off centre three times and tipped 3-7 deg without it.
    spiral_catch_deg: float = 1.0
    # At 1 mm the hexagon of recorder episode 0 caught 0.6 mm deep on the chamfer, was dragged on and tipped 16 deg
    # (bench/pegs.py, docs/results.md 2026-12-25). A spiral that ends without a drop presses in at the hole.
    spiral_drop: float = 0.0004
    retreat: float = 0.05  # up after letting go
    # ... then out of the other arm's way: a hand parked over the board blocks the other arm at the next hole
    # (measured: seed 0's round peg missed its hole by 5 mm with the left hand parked over the hexagon's).
    park_ahead: float = 0.14  # [m] in front of the arm's base, on its own side of the board
    park_z: float = 0.16
    approach_s: float = 2.0  # base durations [s] (divided by sim.operator.speed, jittered)
    descend_s: float = 1.0
    grip_s: float = 0.6
    lift_s: float = 0.8
    carry_s: float = 2.0
    align_s: float = 1.0
    press_s: float = 1.4
    press_dwell_s: float = 0.4
    release_s: float = 0.5
    retreat_s: float = 0.8
    park_s: float = 1.2
    waypoint_noise: float = 0.001  # a hand never aims at quite the same spot (free moves only)

    @classmethod
    def take(cls, scene_cfg: dict[str, Any]) -> tuple[PegsLayout, dict[str, Any]]:
        known = {f.name for f in fields(cls)}
        mine = {}
        for k, v in scene_cfg.items():
            if k in known:
                mine[k] = (
                    tuple(tuple(x) if isinstance(x, list | tuple) else x for x in v)
                    if isinstance(v, list | tuple)
                    else v
                )
        return cls(**mine), {k: v for k, v in scene_cfg.items() if k not in known}


def _split_cfg(scene_cfg: dict[str, Any]) -> tuple[BimanualWorld, PegsLayout, PegsScene]:
    world, rest = BimanualWorld.take(dict(scene_cfg))
    layout, rest = PegsLayout.take(rest)
    return world, layout, PegsScene.from_cfg(rest)


def _yaw_mat(yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _quat_rotate(q, v) -> np.ndarray:
    out = np.zeros(3)
    mujoco.mju_rotVecQuat(out, np.asarray(v, dtype=float), np.asarray(q, dtype=float))
    return out


def _wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


def _natural_opening(pair: ArmPair, xy: np.ndarray) -> float:
    """The world yaw of the TCP's y (finger opening) axis for a top-down grasp at `xy` with the wrist roll at its
    middle: across the line from the arm's base to the point."""
    radial = math.atan2(xy[1] - pair.base_pos[1], xy[0] - pair.base_pos[0])
    return radial + math.pi / 2


def _own_jitter(own: float | None, name: str, rng: np.random.Generator, jitter_m: float) -> np.ndarray:
    """A seeded xy offset: the task's jitter, or the object's own (`task.scene.<name>`). Either takes two draws
    from `rng`, so every other place and yaw stays that of the seed."""
    if own is None:
        return jitter(rng, jitter_m, 2)
    if own < 0:
        raise ValueError(f"task.scene.{name} must be >= 0 [m] or null, got {own}")
    return jitter(rng, own, 2)


def build_scene(
    scene_cfg: dict[str, Any],
    configuration: str,
    rng: np.random.Generator,
    camera_cfg: dict[str, Any],
    jitter_m: float,
) -> Scene:
    """The bimanual base world with the board and the four pegs at their seeded poses."""
    if configuration not in CONFIGURATIONS:
        raise ValueError(f"pegs task: configuration must be one of {list(CONFIGURATIONS)}, got {configuration!r}")
    world, layout, s = _split_cfg(scene_cfg)
    names = [p.name for p in s.pegs]
    pair_of = dict(layout.peg_pair)
    if sorted(pair_of) != sorted(names) or len(layout.peg_xy) != len(names):
        raise ValueError(
            f"task.scene: peg_pair {sorted(pair_of)} and peg_xy ({len(layout.peg_xy)} positions) must cover the "
            f"pegs {names}"
        )
    scene = build_world(world, camera_cfg)
    bad = sorted(set(pair_of.values()) - set(scene.pairs))
    if bad:
        raise ValueError(f"task.scene.peg_pair names pairs {bad}; the world has {sorted(scene.pairs)}")
    spec = scene.spec
    board_xy = np.asarray(layout.board_xy, dtype=float) + _own_jitter(
        layout.board_jitter, "board_jitter", rng, jitter_m
    )
    add_board(spec, s, (board_xy[0], board_xy[1], 0.0), layout.board_yaw)
    pegs = {}
    for peg, xy0 in zip(s.pegs, layout.peg_xy, strict=True):
        xy = np.asarray(xy0, dtype=float) + _own_jitter(layout.peg_jitter, "peg_jitter", rng, jitter_m)
        pair = scene.pairs[pair_of[peg.name]]
        # The peg's y faces across the natural opening, give or take the seeded yaw.
        yaw = _wrap(_natural_opening(pair, xy) - math.pi / 2 + float(jitter(rng, layout.peg_yaw_jitter)[0]))
        add_peg(spec, s, peg, (xy[0], xy[1], 0.0), yaw)
        pegs[peg.name] = {"xy": [round(float(v), 6) for v in xy], "yaw": round(yaw, 6), "pair": pair.name}
    for g in spec.geoms:
        if g.name.startswith(("peg_", "board_")):
            g.contype, g.conaffinity = OBJECT_CONTYPE, OBJECT_CONAFFINITY
    pad = scene.pairs[next(iter(scene.pairs))].arm.mjcf_spec().geom("pad_l")
    if pad is None:
        raise ValueError("pegs task: the arm's MJCF has no geom 'pad_l' (the finger pad the grasps are sized by)")
    scene.facts.update(
        {
            "configuration": configuration,
            "board": {"xy": [round(float(v), 6) for v in board_xy], "yaw": layout.board_yaw},
            "pegs": pegs,
            "pad_half_width": float(pad.size[0]),
            "layout": {f.name: getattr(layout, f.name) for f in fields(layout)},
            "scene": s.to_facts(),
        }
    )
    return scene


# --- the plan --------------------------------------------------------------------------------------------------


def _tcp_quat_world(opening_yaw: float) -> np.ndarray:
    """Top-down TCP orientation (fingers along world -z) with the left finger opening along `opening_yaw`."""
    y = np.array([math.cos(opening_yaw), math.sin(opening_yaw), 0.0])
    z = np.array([0.0, 0.0, -1.0])
    return mat_to_quat(np.stack([np.cross(y, z), y, z], axis=-1))


def _base_pose(pair: ArmPair, pos_world: np.ndarray, opening_yaw: float) -> np.ndarray:
    q = world_to_base_quat(pair, _tcp_quat_world(opening_yaw))
    return np.concatenate([world_to_base(pair, pos_world), q / np.linalg.norm(q)])


@dataclass(frozen=True)
class Grasp:
    """How a peg sits in the hand: the grasp point in the peg's frame and which way the fingers open."""

    point: np.ndarray  # (3,) in the peg frame
    flip: float  # 0 or pi: the TCP's y along the peg's +y or -y


def peg_grasp(s: PegsScene, layout: PegsLayout, peg_name: str, pad_half: float, yaw: float, natural: float) -> Grasp:
    shape = s.shape(next(p for p in s.pegs if p.name == peg_name))
    gx = 0.0
    if shape.shape == "three_prong":
        arm, width = shape.dims
        notch_x = width / 2 / math.tan(math.pi / 3)
        gx = notch_x + pad_half + layout.pad_margin
        if gx > arm:
            raise ValueError(f"pegs task: the {peg_name} peg's arm ({arm} m) is too short for the pads ({pad_half} m)")
    point = np.array([gx, 0.0, s.height - layout.grasp_below_top])
    flip = min((0.0, math.pi), key=lambda f: abs(_wrap(yaw + math.pi / 2 + f - natural)))
    return Grasp(point, flip)


def make_plan(
    scene: Scene, subtasks: list[dict[str, Any]], operator_cfg: dict[str, Any], rng: np.random.Generator
) -> list[SubtaskPlan]:
    """Per peg: `pick_<peg>` (over it, down, squeeze, lift) and `insert_<peg>` (carry over its hole, turn, settle
    above the rim, press in, let go, retreat), by the peg's pair, in the order of the task config."""
    facts = scene.facts
    layout = PegsLayout(**{k: facts["layout"][k] for k in facts["layout"]})
    s = PegsScene.from_cfg(facts["scene"])
    pad_half = float(facts["pad_half_width"])
    speed, spread = float(operator_cfg["speed"]), float(operator_cfg["speed_jitter"])
    realign_on = bool(operator_cfg["realign"])
    board_xy, board_yaw = np.asarray(facts["board"]["xy"]), float(facts["board"]["yaw"])
    holes_x = hole_layout(s)
    board_top = s.base_thickness + s.depth

    def dur(base: float) -> float:
        return base / speed * float(rng.uniform(1 - spread, 1 + spread))

    steps: dict[str, tuple[str, list[Waypoint]]] = {}
    for peg, mark in zip(s.pegs, layout.peg_xy, strict=True):
        info = facts["pegs"][peg.name]
        pair = scene.pairs[info["pair"]]
        xy, yaw = np.asarray(info["xy"]), float(info["yaw"])
        grasp = peg_grasp(s, layout, peg.name, pad_half, yaw, _natural_opening(pair, xy))
        open_yaw = yaw + math.pi / 2 + grasp.flip
        at = np.asarray(mark, dtype=float) if layout.grasp_at_mark else xy
        g_world = np.array([at[0], at[1], 0.0]) + _yaw_mat(yaw) @ grasp.point
        noise = lambda: np.append(jitter(rng, layout.waypoint_noise, 2), 0.0)  # noqa: E731

        def wp(pos, oyaw, grip, base_s, pair=pair, **kw) -> Waypoint:
            return Waypoint(tuple(float(v) for v in _base_pose(pair, pos, oyaw)), grip, dur(base_s), **kw)

        lift_z = board_top + layout.carry_gap + grasp.point[2]
        pick = [
            wp(g_world + [0, 0, layout.hover] + noise(), open_yaw, GRIP_OPEN, layout.approach_s),
            wp(g_world, open_yaw, GRIP_OPEN, layout.descend_s),
            wp(g_world, open_yaw, GRIP_CLOSE, layout.grip_s, contact=True, dwell=0.2),
            wp(np.array([g_world[0], g_world[1], lift_z]), open_yaw, GRIP_CLOSE, layout.lift_s),
        ]
        # The hole: its centre and yaw in the world; the peg's yaw there is the symmetric one nearest its grasp's.
        hole = np.array([board_xy[0], board_xy[1], s.base_thickness]) + _yaw_mat(board_yaw) @ [holes_x[peg.name], 0, 0]
        period = 2 * math.pi / s.shape(peg).symmetry
        ins_yaw = _nearest_symmetric(yaw, board_yaw, period)
        base_rot = np.array(pair.base_quat)
        park = np.asarray(pair.base_pos) + _quat_rotate(base_rot, [layout.park_ahead, 0.0, 0.0])
        park[2] = layout.park_z
        # (height of the peg's bottom or a fixed point, noise, grip, duration, keywords) per waypoint; the draws in
        # the order the plan always made them, so a realigned insertion keeps its timing and noise.
        # Over the hole, before the last move down to the rim, the hand looks again (realign): the peg swings in
        # the fingers while it is carried. Looking only as the insertion started, the round peg of episode 9 sat
        # 3 mm off the axis, tipped 2.3 deg, on the rim; looking there, at the press, was too late: moved over,
        # the hand tipped the peg further (15 deg) instead of sliding it (bench/pegs.py, 2026-12-18).
        moves, press, first_step = [], {"dwell": layout.press_dwell_s}, -1
        short = np.asarray(pair.base_pos)[:2] - hole[:2]  # the way back to the arm's base
        miss = _search_miss(layout, rng, math.atan2(short[1], short[0]))  # added to the targets marked `aside` below
        searching = bool(miss.any())
        spiral = _spiral(layout)  # checked even with the search off
        spiral = spiral if searching else []
        touch = board_top - (layout.spiral_press if spiral else layout.search_press)
        on_board = {"contact": True, "dwell": 0.2}
        if spiral:
            step_s, feel = (
                layout.spiral_step / layout.spiral_speed / speed,
                {"contact": True, "look": True, "dwell": layout.spiral_dwell_s},
            )
            tail = [(touch, ("spiral", k), GRIP_CLOSE, step_s, feel) for k in range(len(spiral))]
        else:
            tail = [(touch, False, GRIP_CLOSE, layout.slide_s, {} if layout.slide_converges else on_board)]
        search = [(touch, "aside", GRIP_CLOSE, layout.touch_s, on_board), *tail] if searching else []
        aside = "aside" if searching else False
        for z, noisy, grip, base_s, kw in (
            (board_top + layout.carry_gap, True, GRIP_CLOSE, layout.carry_s, {}),
            (board_top + layout.above_rim, aside, GRIP_CLOSE, layout.descend_s, {"steady": True}),
            (board_top + layout.rim_gap, aside, GRIP_CLOSE, layout.align_s, {"look": realign_on, "steady": True}),
            *search,
            (hole[2] - layout.press_past, False, GRIP_CLOSE, layout.press_s, {"contact": True, **press}),
            (hole[2] - layout.press_past, False, GRIP_OPEN, layout.release_s, {"contact": True, "dwell": 0.2}),
            (board_top + layout.retreat, True, GRIP_OPEN, layout.retreat_s, {}),
            (None, True, GRIP_OPEN, layout.park_s, {}),
        ):
            if isinstance(noisy, tuple):  # a spiral step: around where the peg was set down, on the clock
                first_step = len(moves) if noisy[1] == 0 else first_step
                moves.append((z, miss + spiral[noisy[1]], grip, base_s, kw))
                continue
            n = miss if noisy == "aside" else noise() if noisy else np.zeros(3)
            moves.append((z, n, grip, dur(base_s), kw))

        def insertion(offset, ins_open, pair=pair, hole=hole, park=park, moves=moves) -> list[tuple[np.ndarray, float]]:
            """The insertion's TCP targets (world position, opening yaw) for the grasp point at `offset` from the
            peg's bottom centre (world axes, the peg at its insertion yaw) and the fingers opening along
            `ins_open`."""
            return [
                (park + n, _natural_opening(pair, park[:2]))
                if z is None
                else (np.array([hole[0], hole[1], z]) + offset + n, ins_open)
                for z, n, _, _, _ in moves
            ]

        def waypoints(targets, first=0, pair=pair, moves=moves) -> list[Waypoint]:
            return [
                Waypoint(tuple(float(v) for v in _base_pose(pair, pos, oyaw)), grip, d, **kw)
                for (pos, oyaw), (_, _, grip, d, kw) in list(zip(targets, moves, strict=True))[first:]
            ]

        planned_at_start = insertion(_yaw_mat(ins_yaw) @ grasp.point, ins_yaw + math.pi / 2 + grasp.flip)
        nominal = waypoints(planned_at_start)
        lifted = (np.array([g_world[0], g_world[1], lift_z]), open_yaw)  # where the pick left the hand
        planned: dict[str, list] = {"targets": []}

        def realign(data, first, now, name=peg.name, lifted=lifted, planned=planned, board_yaw=board_yaw,
                    period=period, insertion=insertion, waypoints=waypoints):  # fmt: skip
            """What a person does over the hole: line up the peg as it actually sits in the fingers (shifted or
            turned while they closed, swung while it was carried), not as it stood on the table. The hand is
            where the last move put it: the pick's lift as the insertion starts, then the waypoint before."""
            hand_pos, hand_yaw = lifted if first == 0 else planned["targets"][first - 1]
            body = data.body(f"peg_{name}")
            if not now and np.linalg.norm(body.cvel[:3]) > layout.still_rad_s:
                return None  # it still swings in the fingers: wait
            bottom, rot = np.asarray(body.xpos), np.asarray(body.xmat).reshape(3, 3)
            peg_yaw = math.atan2(rot[1, 0], rot[0, 0])
            turn = _nearest_symmetric(peg_yaw, board_yaw, period) - peg_yaw
            targets = insertion(_yaw_mat(turn) @ (hand_pos - bottom), hand_yaw + turn)
            planned["targets"] = planned["targets"][:first] + targets[first:]
            return waypoints(targets, first)

        refine = realign if realign_on else None
        if spiral:
            press_at = first_step + len(spiral)

            def refine(data, first, now, name=peg.name, realign=refine, first_step=first_step, press_at=press_at,
                       planned=planned, start=planned_at_start, waypoints=waypoints):  # fmt: skip
                """Over the hole as before (realign); at each spiral step: has the peg dropped into the board, or
                tipped in the fingers since the touch (caught on the hole's edge)? Then press in, else go on round
                (along the realigned targets, or the plan's without realign)."""
                if first < first_step:
                    return realign(data, first, now) if realign is not None else waypoints(start, first)
                body = data.body(f"peg_{name}")
                tilt = math.degrees(math.acos(min(1.0, abs(float(body.xmat[8])))))
                if first == first_step:
                    planned["tilt"] = tilt
                caught = 0 < layout.spiral_catch_deg < tilt - planned.get("tilt", tilt)
                dropped = board_top - float(body.xpos[2]) > layout.spiral_drop
                return waypoints(planned["targets"] or start, press_at if dropped or caught else first)

        steps[f"pick_{peg.name}"] = (pair.name, pick, None)
        steps[f"insert_{peg.name}"] = (pair.name, nominal, refine)
    plan = []
    for sub in subtasks:
        if sub["name"] not in steps:
            raise ValueError(f"pegs task: no operator plan for subtask {sub['name']!r}; known: {sorted(steps)}")
        pair_name, wps, refine = steps[sub["name"]]
        again = None if refine is None else (lambda data, k, now, p=pair_name, f=refine: _one(p, f(data, k, now)))
        plan.append(SubtaskPlan(sub["name"], sub["instruction"], {pair_name: wps}, refine=again))
    return plan


def _search_miss(layout: PegsLayout, rng: np.random.Generator, toward_base: float) -> np.ndarray:
    """Where the hand sets a peg down beside its hole (world x, y, 0), or zeros with the search off (no draw, so
    the plan's other draws are those of a plan without it). `toward_base`: the world yaw from the hole to the
    arm's base, the cone's axis with `search_cone` set (the same two draws either way)."""
    lo, hi = (float(v) for v in layout.search_miss)
    if not 0.0 <= lo <= hi:
        raise ValueError(f"task.scene.search_miss must be [min, max] with 0 <= min <= max [m], got {[lo, hi]}")
    cone = layout.search_cone
    if cone is not None and not 0.0 <= float(cone) <= math.pi:
        raise ValueError(f"task.scene.search_cone must be a half-angle in [0, pi] rad or null, got {cone}")
    if hi == 0.0:
        return np.zeros(3)
    r, a = float(rng.uniform(lo, hi)), float(rng.uniform(-math.pi, math.pi))
    if cone is not None:
        a = toward_base + a / math.pi * float(cone)
    return np.array([r * math.cos(a), r * math.sin(a), 0.0])


def _spiral(layout: PegsLayout) -> list[np.ndarray]:
    """The spiral search's steps (world x, y, 0 offsets from where the peg was set down), out to the largest miss
    plus one pitch; empty with `spiral_pitch` 0."""
    pitch, step = float(layout.spiral_pitch), float(layout.spiral_step)
    if pitch == 0.0:
        return []
    positive = (step, layout.spiral_speed, layout.spiral_drop, layout.spiral_press)
    if pitch < 0 or min(positive) <= 0 or min(layout.spiral_dwell_s, layout.spiral_catch_deg) < 0:
        raise ValueError(
            f"task.scene: spiral_pitch {pitch}, spiral_dwell_s {layout.spiral_dwell_s} and spiral_catch_deg "
            f"{layout.spiral_catch_deg} must be >= 0, and spiral_step {step}, spiral_speed {layout.spiral_speed}, "
            f"spiral_drop {layout.spiral_drop} and spiral_press {layout.spiral_press} > 0"
        )
    r_max, b = float(layout.search_miss[1]) + pitch, pitch / (2 * math.pi)
    out, phi = [], 0.0
    while b * phi <= r_max:
        phi += step / math.hypot(b * phi, b) if phi else math.sqrt(2 * step / b)  # arc length ~ step per step
        out.append(np.array([b * phi * math.cos(phi), b * phi * math.sin(phi), 0.0]))
    return out


def _one(pair: str, waypoints: list[Waypoint] | None) -> dict[str, list[Waypoint]] | None:
    return None if waypoints is None else {pair: waypoints}


def _nearest_symmetric(yaw: float, board_yaw: float, period: float) -> float:
    """The hole's yaw (board yaw plus a multiple of the peg's symmetry period) nearest `yaw`."""
    return board_yaw + round(_wrap(yaw - board_yaw) / period) * period


# --- checks ----------------------------------------------------------------------------------------------------


def peg_state(model: mujoco.MjModel, scene: Scene) -> PegState:
    s = PegsScene.from_cfg(scene.facts["scene"])
    pads = {name: (pair.follower + "pad_l", pair.follower + "pad_r") for name, pair in scene.pairs.items()}
    return PegState(model, s, pads)


def subtask_checks(model: mujoco.MjModel, scene: Scene) -> dict[str, Any]:
    """`pick_<peg>`: both finger pads of the peg's pair touch it; `insert_<peg>`: it fills at least
    `inserted_fraction` of its hole's depth, axis aligned and centred, and no hand holds it."""
    st = peg_state(model, scene)
    pair_of = {n: v["pair"] for n, v in scene.facts["pegs"].items()}
    checks = {}
    for n in st.names:
        checks[f"pick_{n}"] = lambda data, n=n: st.held_by(n, data) == pair_of[n]
        checks[f"insert_{n}"] = lambda data, n=n: st.inserted(n, data)
    return checks


def failure_check(model: mujoco.MjModel, scene: Scene):
    """A peg off the table cannot be recovered."""
    st = peg_state(model, scene)
    return st.fallen
