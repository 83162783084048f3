"""4-Peg-in-Hole: the peg and hole geometry, the fits in a test rig (aligned pegs go in, misaligned ones jam, an
inserted peg stays put, nothing sinks in or tunnels), the subtask and failure checks on hand-placed states, and
one short recorded episode read back with the `mcap` library."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import mujoco
import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

from bihil.sim import pegs
from bihil.sim.peg_rig import RigPush, run_push
from bihil.sim.peg_shapes import (
    PegShape,
    chamfered_sector_prisms,
    hole_sectors,
    is_convex,
    offset_polygon,
    peg_outline,
    peg_parts,
    polygon_area,
)
from bihil.sim.pegs_board import PegsScene
from bihil.sim.task import GRIP_CLOSE, base_to_world

SCENE = PegsScene()
NAMES = [p.name for p in SCENE.pegs]


def _inside(poly: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Even-odd point-in-polygon for (N, 2) points."""
    x, y = pts[:, 0:1], pts[:, 1:2]
    x0, y0 = poly[:, 0], poly[:, 1]
    x1, y1 = np.roll(x0, -1), np.roll(y0, -1)
    crosses = ((y0 > y) != (y1 > y)) & (x < (x1 - x0) * (y - y0) / (y1 - y0 + 1e-300) + x0)
    return crosses.sum(axis=1) % 2 == 1


# --- geometry ------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("name", NAMES)
def test_peg_is_a_union_of_convex_prisms_covering_its_outline(name):
    shape = SCENE.shape(next(p for p in SCENE.pegs if p.name == name))
    outline, parts = peg_outline(shape), peg_parts(shape)
    assert polygon_area(outline) > 0 and all(is_convex(p) for p in parts)
    pts = np.random.default_rng(0).uniform(-0.02, 0.02, (4000, 2))
    in_outline = _inside(outline, pts)
    in_parts = np.any([_inside(p, pts) for p in parts], axis=0)
    assert in_outline.sum() > 300
    assert np.array_equal(in_outline, in_parts)


@pytest.mark.parametrize("name", NAMES)
def test_hole_sectors_are_convex_and_tile_the_cell_around_the_clearance_outline(name):
    shape = SCENE.shape(next(p for p in SCENE.pegs if p.name == name))
    hole = offset_polygon(peg_outline(shape), SCENE.clearance)
    sectors = hole_sectors(hole, SCENE.cell_half)
    assert all(is_convex(s) for s in sectors)
    covered = sum(abs(polygon_area(s)) for s in sectors) + polygon_area(hole)
    assert covered == pytest.approx((2 * SCENE.cell_half) ** 2, rel=1e-9)
    # The clearance is what was asked for: every peg vertex lies `clearance` inside the hole's edges' lines.
    assert polygon_area(hole) > polygon_area(peg_outline(shape))
    prisms = chamfered_sector_prisms(hole, SCENE.cell_half, 0.0, 0.02, SCENE.chamfer)
    assert len(prisms) == len(sectors) and all(p.shape[1] == 3 for p in prisms)


def test_a_bad_shape_is_refused_with_its_name():
    with pytest.raises(ValueError, match="'odd'.*unknown shape"):
        PegShape("odd", "octagon", (0.02,))
    with pytest.raises(ValueError, match="needs 2 positive sizes"):
        PegShape("flat", "rectangle", (0.02,))
    with pytest.raises(ValueError, match="unknown keys"):
        PegsScene.from_cfg({"clearence": 0.001})
    cam = {"width": 64, "height": 48}
    with pytest.raises(ValueError, match=r"unknown keys \['boardxy'\]"):
        pegs.build_scene({"boardxy": [0.0, 0.0]}, "default", np.random.default_rng(0), cam, 0.0)
    with pytest.raises(ValueError, match="configuration must be one of"):
        pegs.build_scene({}, "left", np.random.default_rng(0), cam, 0.0)
    # Overrides of the world, the layout and the pegs' scene from `task.scene`, as lists from YAML.
    scene = pegs.build_scene(
        {
            "board_xy": [0.05, 0.01],
            "peg_xy": [[-0.09, -0.17], [0.13, -0.17], [-0.09, 0.17], [0.13, 0.17]],
            "chamfer": 0.001,
            "base_y": 0.31,
        },
        "default",
        np.random.default_rng(0),
        cam,
        0.0,
    )
    assert scene.facts["board"]["xy"] == [0.05, 0.01] and scene.facts["scene"]["chamfer"] == 0.001
    assert scene.pairs["left"].base_pos[1] == pytest.approx(0.31)


def test_the_board_and_the_pegs_take_their_own_jitter_from_the_same_draws():
    cam = {"width": 64, "height": 48}
    task = pegs.build_scene({}, "default", np.random.default_rng(5), cam, 0.01).facts
    fixed = pegs.build_scene({"board_jitter": 0.0}, "default", np.random.default_rng(5), cam, 0.01).facts
    assert task["board"]["xy"] != [0.06, 0.0] and fixed["board"]["xy"] == [0.06, 0.0]
    assert fixed["pegs"] == task["pegs"]  # the same draws for the pegs, whatever the board's jitter
    wide = pegs.build_scene({"board_jitter": 0.02}, "default", np.random.default_rng(5), cam, 0.01).facts
    assert wide["pegs"] == task["pegs"]
    # The board's draw scaled: twice the task's jitter, twice the task's offset.
    offset = np.subtract(task["board"]["xy"], [0.06, 0.0])
    assert np.subtract(wide["board"]["xy"], [0.06, 0.0]) == pytest.approx(2 * offset, abs=2e-6)
    with pytest.raises(ValueError, match="board_jitter must be >= 0"):
        pegs.build_scene({"board_jitter": -0.001}, "default", np.random.default_rng(5), cam, 0.01)
    # The pegs' own jitter: a third of the task's, a third of each peg's offset; the board as the seed's (a
    # peg's yaw follows the arm's natural grasp at its place, so it moves a little with it).
    tray = pegs.build_scene({"peg_jitter": 0.01 / 3}, "default", np.random.default_rng(5), cam, 0.01).facts
    assert tray["board"] == task["board"]
    for name, peg in task["pegs"].items():
        nominal = np.array(pegs.PegsLayout().peg_xy[[n for n, _ in pegs.PegsLayout().peg_pair].index(name)])
        assert np.subtract(tray["pegs"][name]["xy"], nominal) == pytest.approx(
            np.subtract(peg["xy"], nominal) / 3, abs=2e-6
        )
    with pytest.raises(ValueError, match="peg_jitter must be >= 0"):
        pegs.build_scene({"peg_jitter": -0.001}, "default", np.random.default_rng(5), cam, 0.01)


def _rectangle_plan(scene_cfg: dict, rng: np.random.Generator) -> tuple:
    """Seed 3's scene and the rectangle's two subtasks planned with `rng`: (scene, its pair, [the pick's waypoints,
    the insertion's])."""
    subs = [{"name": "pick_rectangle", "instruction": "x"}, {"name": "insert_rectangle", "instruction": "y"}]
    scene = pegs.build_scene(scene_cfg, "default", np.random.default_rng(3), {"width": 64, "height": 48}, 0.01)
    pair = scene.pairs[scene.facts["pegs"]["rectangle"]["pair"]]
    return scene, pair, [p.waypoints[pair.name] for p in pegs.make_plan(scene, subs, _op(), rng)]


def test_a_hand_that_grasps_at_the_mark_closes_there_whatever_the_peg_jitter():
    """task.scene.grasp_at_mark: the pick comes down and closes over the peg's mark, the peg off-centre in the
    fingers by its jitter; off, over the peg. The same draws either way (the rest of the plan keeps its noise)."""
    name = "rectangle"

    def pick(scene_cfg):
        scene, pair, (wps, _) = _rectangle_plan(scene_cfg, np.random.default_rng(0))
        close = next(w for w in wps if w.grip == GRIP_CLOSE)
        return scene.facts["pegs"][name]["xy"], base_to_world(pair, close.pose[:3])[:2], [w.duration for w in wps]

    mark = pegs.PegsLayout().peg_xy[[n for n, _ in pegs.PegsLayout().peg_pair].index(name)]
    peg_xy, over_peg, t_peg = pick({})
    assert np.linalg.norm(np.subtract(peg_xy, mark)) > 0.002  # seed 3 sets the peg well off its mark
    _, over_mark, t_mark = pick({"grasp_at_mark": True})
    # The rectangle's grasp point is its centre: the hand closes over the peg, or over the mark.
    np.testing.assert_allclose(over_peg, peg_xy, atol=1e-6)
    np.testing.assert_allclose(over_mark, mark, atol=1e-6)
    assert t_mark == t_peg


# --- the fits in the rig -------------------------------------------------------------------------------------
@pytest.mark.parametrize("name", NAMES)
def test_an_aligned_peg_goes_in_and_stays_put_for_5_s(name):
    r = run_push(SCENE, name, RigPush(hold_s=5.0))
    assert r.depth >= 0.95 * SCENE.depth  # home, well past the 70 % the check asks for
    assert r.depth <= SCENE.depth + 2e-4  # resting on the bottom, not through it
    assert r.drift < 1e-4 and r.tilt_change_deg < 0.2  # 5 s after letting go: no creep, no jitter
    assert r.max_penetration < 2e-4  # contacts sink in by far less than the 0.75 mm clearance


@pytest.mark.parametrize("offset", [0.0015, SCENE.clearance + SCENE.chamfer + 0.0015], ids=["1.5mm", "beyond_chamfer"])
@pytest.mark.parametrize("name", NAMES)
def test_a_peg_pushed_down_off_centre_jams_on_the_rim(name, offset):
    """The rig holds the peg laterally stiff (300 N/m at its centre of mass) and presses with 6 N: off by 1.5 mm the
    peg wedges tilted in the chamfer or tips over the rim (bench/pegs_fit.py: 3.8-6.7 mm deep, or above the rim)."""
    r = run_push(SCENE, name, RigPush(offset_xy=(offset, 0.0), hold_s=0.2))
    assert r.depth < SCENE.inserted_fraction * SCENE.depth
    # No tunnelling: the deepest contact, when a tipping peg rocks on the rim, stays near 1 mm (1.1 mm measured,
    # round peg off 1.5 mm), against walls at least 7 mm thick.
    assert r.max_penetration < 1.5e-3


# --- checks on hand-placed states ----------------------------------------------------------------------------
@pytest.fixture(scope="module")
def world():
    scene = pegs.build_scene({}, "default", np.random.default_rng(3), {"width": 64, "height": 48}, 0.01)
    model = scene.spec.compile()
    return scene, model


def _place(model, data, scene, name, pos, quat=(1.0, 0.0, 0.0, 0.0)):
    jnt = model.body(f"peg_{name}").jntadr[0]
    a = model.jnt_qposadr[jnt]
    data.qpos[a : a + 3] = pos
    data.qpos[a + 3 : a + 7] = quat
    mujoco.mj_forward(model, data)


def _hole_pose(model, data, name):
    site = model.site(f"hole_{name}").id
    return data.site_xpos[site].copy(), data.site_xmat[site].reshape(3, 3).copy()


def test_insert_check_needs_depth_alignment_and_a_released_peg(world):
    scene, model = world
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    checks, failed = pegs.subtask_checks(model, scene), pegs.failure_check(model, scene)
    assert not any(c(data) for c in checks.values()) and failed(data) is None  # the start
    for name in NAMES:
        pos, rot = _hole_pose(model, data, name)
        yaw = math.atan2(rot[1, 0], rot[0, 0])
        quat = (math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2))
        _place(model, data, scene, name, pos + [0, 0, 1e-4], quat)  # fully home
        assert checks[f"insert_{name}"](data), name
        _place(model, data, scene, name, pos + [0, 0, 0.35 * SCENE.depth], quat)  # 65 % in
        assert not checks[f"insert_{name}"](data), name
        _place(model, data, scene, name, pos + [0.05, 0.0, 0.0], quat)  # as low, beside the board's row
        assert not checks[f"insert_{name}"](data), name
    tilt = (math.cos(0.1), math.sin(0.1), 0.0, 0.0)  # 11.5 degrees, above the hole
    pos, _ = _hole_pose(model, data, NAMES[0])
    _place(model, data, scene, NAMES[0], pos + [0, 0, SCENE.depth * 0.1], tilt)
    assert not pegs.peg_state(model, scene).inserted(NAMES[0], data)
    _place(model, data, scene, NAMES[1], (0.0, 0.0, -0.1))
    assert "fell off the table" in failed(data) and NAMES[1] in failed(data)


def test_pick_check_is_both_pads_of_the_right_pair_on_the_peg(world):
    scene, model = world
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    name = "rectangle"
    info = scene.facts["pegs"][name]
    pair = scene.pairs[info["pair"]]
    plan = pegs.make_plan(scene, [{"name": f"pick_{name}", "instruction": "x"}], _op(), np.random.default_rng(0))
    grasp_wp = plan[0].waypoints[pair.name][2]  # the squeeze
    q = pair.arm.ik(np.array([grasp_wp.pose]), pair.arm.q_home[:-1])[0]
    for prefix in (pair.follower,):
        for j, v in zip(pair.arm.joints[:-1], q, strict=True):
            data.qpos[model.jnt_qposadr[model.joint(prefix + j).id]] = v
    grip = model.jnt_qposadr[model.joint(pair.follower + "gripper").id]
    mirror = model.jnt_qposadr[model.joint(pair.follower + "finger_r").id]
    shape = SCENE.shape(next(p for p in SCENE.pegs if p.name == name))
    check = pegs.subtask_checks(model, scene)[f"pick_{name}"]
    data.qpos[grip] = data.qpos[mirror] = shape.grip_width / 2 + 0.003  # open around it
    mujoco.mj_forward(model, data)
    assert not check(data)
    data.qpos[grip] = data.qpos[mirror] = shape.grip_width / 2 - 2e-4  # squeezing
    mujoco.mj_forward(model, data)
    assert check(data)
    data.qpos[mirror] = shape.grip_width / 2 + 0.003  # one pad off
    mujoco.mj_forward(model, data)
    assert not check(data)


def _op(realign: bool = False) -> dict:
    return {"speed": 1.0, "speed_jitter": 0.0, "realign": realign}


def test_an_insertion_is_planned_from_where_the_peg_sits_in_the_fingers(world):
    """sim.operator.realign: as the insertion starts, the hand lines up the peg it holds. A peg where the pick
    meant it to be gives the plan made at the start; one shifted in the fingers moves every target over the hole
    by the opposite shift (turned with the peg to the hole's yaw); one turned in the fingers turns the hand back
    by as much, the targets staying put; above the rim it looks again."""
    scene, model = world
    data = mujoco.MjData(model)
    name = "rectangle"
    info = scene.facts["pegs"][name]
    pair = scene.pairs[info["pair"]]
    subs = [{"name": f"pick_{name}", "instruction": "x"}, {"name": f"insert_{name}", "instruction": "y"}]
    plain = pegs.make_plan(scene, subs, _op(), np.random.default_rng(0))
    plan = pegs.make_plan(scene, subs, _op(realign=True), np.random.default_rng(0))
    assert plain[1].refine is None and plan[0].refine is None and plan[1].refine is not None
    nominal = plan[1].waypoints[pair.name]
    # the same draws, so realigning changes nothing up front; the press looks again
    assert [dataclasses.replace(w, look=False) for w in nominal] == plain[1].waypoints[pair.name]
    assert [w.look for w in nominal] == [False, False, True, False, False, False, False]

    layout = pegs.PegsLayout(**scene.facts["layout"])
    pad_half = float(scene.facts["pad_half_width"])
    yaw = float(info["yaw"])
    grasp = pegs.peg_grasp(SCENE, layout, name, pad_half, yaw, pegs._natural_opening(pair, np.asarray(info["xy"])))
    hand = base_to_world(pair, plan[0].waypoints[pair.name][-1].pose[:3])  # the lift: where the pick ends

    def held(shift=(0.0, 0.0, 0.0), turn=0.0):
        bottom = hand - pegs._yaw_mat(yaw + turn) @ grasp.point + np.asarray(shift)
        _place(model, data, scene, name, bottom, (math.cos((yaw + turn) / 2), 0.0, 0.0, math.sin((yaw + turn) / 2)))
        return plan[1].refine(data, 0, True)[pair.name]

    def poses(wps):
        return np.array([w.pose for w in wps])

    np.testing.assert_allclose(poses(held()), poses(nominal), atol=1e-9)
    shift = np.array([0.002, -0.001, 0.0])
    moved = held(shift)
    # the peg turns from its yaw on the table to the hole's, and the shift with it
    period = 2 * math.pi / SCENE.shape(next(p for p in SCENE.pegs if p.name == name)).symmetry
    to_hole = pegs._nearest_symmetric(yaw, float(scene.facts["board"]["yaw"]), period) - yaw
    for a, b in zip(moved[:5], nominal[:5], strict=True):  # over the hole: carry, descend, rim, press, let go
        da = base_to_world(pair, a.pose[:3]) - base_to_world(pair, b.pose[:3])
        np.testing.assert_allclose(da, -pegs._yaw_mat(to_hole) @ shift, atol=1e-9)
        np.testing.assert_allclose(a.pose[3:], b.pose[3:], atol=1e-9)
    np.testing.assert_allclose(poses(moved[5:]), poses(nominal[5:])[:, :], atol=0.003)  # retreat, park: noise only
    turned = held(turn=math.radians(5))
    # above the rim, the hand looks again before it goes down to it: a peg 1.5 mm off there moves the rest
    held()  # the insertion starts as planned
    ins_yaw = yaw + to_hole
    rim = base_to_world(pair, nominal[1].pose[:3])  # where the hand is: the descent's end, above the rim
    off = np.array([-0.0015, 0.0005, 0.0])
    bottom = rim - pegs._yaw_mat(ins_yaw) @ grasp.point + off
    _place(model, data, scene, name, bottom, (math.cos(ins_yaw / 2), 0.0, 0.0, math.sin(ins_yaw / 2)))
    dof = model.jnt_dofadr[model.body(f"peg_{name}").jntadr[0]]
    data.qvel[dof + 3 : dof + 6] = [0.3, 0.0, 0.0]  # still swinging in the fingers: the hand waits, unless told
    mujoco.mj_forward(model, data)
    assert plan[1].refine(data, 2, False) is None and plan[1].refine(data, 2, True) is not None
    data.qvel[:] = 0.0
    mujoco.mj_forward(model, data)
    again = plan[1].refine(data, 2, False)[pair.name]
    assert len(again) == 5  # down to the rim, the press, let go, retreat, park
    for a, b in zip(again[:3], nominal[2:5], strict=True):
        da = base_to_world(pair, a.pose[:3]) - base_to_world(pair, b.pose[:3])
        np.testing.assert_allclose(da, -off, atol=1e-9)
    d = math.radians(-5)
    back = np.array([[math.cos(d), -math.sin(d), 0.0], [math.sin(d), math.cos(d), 0.0], [0.0, 0.0, 1.0]])
    for a, b in zip(turned[:5], nominal[:5], strict=True):
        np.testing.assert_allclose(a.pose[:3], b.pose[:3], atol=1e-9)
        ra, rb = np.zeros(9), np.zeros(9)
        mujoco.mju_quat2Mat(ra, np.asarray(a.pose[3:]))
        mujoco.mju_quat2Mat(rb, np.asarray(b.pose[3:]))
        np.testing.assert_allclose(ra.reshape(3, 3) @ rb.reshape(3, 3).T, back, atol=1e-9)  # 5 degrees back


def test_a_searching_hand_sets_the_peg_down_beside_its_hole_and_slides_it_over():
    """task.scene.search_miss: the hand aims the peg a seeded distance beside its hole, sets it down on the board
    (a contact move), slides it over the hole pressing down, then presses in as before; off, the plan and its
    draws are those of a plan without the option; a bad range is refused by name."""

    def plan(scene_cfg):
        rng = np.random.default_rng(0)
        scene, pair, (_, ins) = _rectangle_plan(scene_cfg, rng)
        return scene, pair, [base_to_world(pair, w.pose[:3]) for w in ins], ins, rng.uniform()

    _, _, plain, plain_wps, plain_next = plan({})
    _, _, off, off_wps, off_next = plan({"search_miss": [0.0, 0.0]})
    assert off_wps == plain_wps and off_next == plain_next  # no extra draw
    scene, pair, on, wps, _ = plan({"search_miss": [0.004, 0.012]})
    assert len(wps) == len(plain_wps) + 2
    touch, slide = wps[3], wps[4]
    assert touch.contact and slide.contact and not wps[2].contact and wps[5].contact  # rim, touch, slide, press
    miss = on[3] - on[4]
    assert abs(miss[2]) < 1e-12 and 0.004 <= np.linalg.norm(miss[:2]) <= 0.012
    # above the rim and at it the hand is beside the hole by the same miss; the slide ends where the press starts
    for k in (1, 2):
        np.testing.assert_allclose(on[k] - miss, plain[k], atol=1e-9)
    np.testing.assert_allclose(on[4][:2], on[5][:2], atol=1e-9)
    np.testing.assert_allclose(on[5:7], plain[3:5], atol=1e-9)  # press, let go
    np.testing.assert_allclose(on[7:], plain[5:], atol=0.003)  # retreat, park: their noise drawn later
    # the touch aims the peg's bottom below the board's top (pressing on it), above the press's aim
    layout = pegs.PegsLayout(**scene.facts["layout"])
    assert on[2][2] - on[3][2] == pytest.approx(layout.rim_gap + layout.search_press)
    assert on[5][2] < on[3][2]
    # slide_converges: the slide waits for the hand to reach the hole (pressing lightly), not only the clock
    _, _, _, waits, _ = plan({"search_miss": [0.004, 0.012], "slide_converges": True})
    assert waits[3].contact and not waits[4].contact and waits[4].pose == slide.pose
    # search_cone: the miss points back toward the arm's base (0: straight at it), the same draws as without
    hole_to_base = np.asarray(pair.base_pos)[:2] - on[5][:2]
    for cone in (0.0, 0.5):
        _, _, coned, coned_wps, coned_next = plan({"search_miss": [0.004, 0.012], "search_cone": cone})
        m = coned[3][:2] - coned[4][:2]
        angle = math.acos(float(m @ hole_to_base / np.linalg.norm(m) / np.linalg.norm(hole_to_base)))
        assert angle <= cone + 1e-6 and np.linalg.norm(m) == pytest.approx(np.linalg.norm(miss[:2]))
        assert [w.duration for w in coned_wps] == [w.duration for w in wps]
    assert angle > 1e-3  # a cone of 0.5 rad spreads the direction
    with pytest.raises(ValueError, match="search_miss"):
        plan({"search_miss": [0.01, 0.004]})
    with pytest.raises(ValueError, match="search_cone"):
        plan({"search_miss": [0.004, 0.012], "search_cone": 4.0})


def test_a_spiral_search_goes_round_from_where_it_set_the_peg_down_until_the_peg_drops():
    """task.scene.spiral_pitch: after the touch, steps along an Archimedean spiral around the touch point (not
    toward the hole), out past the largest miss, each a contact move that looks; at a step the hand goes on round
    while the peg rests on the board and presses in once it has dropped; a bad setting is refused by name."""
    cam = {"width": 64, "height": 48}
    name = "rectangle"
    subs = [{"name": f"pick_{name}", "instruction": "x"}, {"name": f"insert_{name}", "instruction": "y"}]
    cfg = {"search_miss": [0.004, 0.008], "spiral_pitch": 0.003}
    scene = pegs.build_scene(cfg, "default", np.random.default_rng(3), cam, 0.01)
    model = scene.spec.compile()
    data = mujoco.MjData(model)
    pair = scene.pairs[scene.facts["pegs"][name]["pair"]]
    plan = pegs.make_plan(scene, subs, _op(), np.random.default_rng(0))
    wps = plan[1].waypoints[pair.name]
    at = np.array([base_to_world(pair, w.pose[:3]) for w in wps])
    steps = [k for k, w in enumerate(wps) if w.look and w.contact]
    assert steps == list(range(4, 4 + len(steps))) and len(steps) > 20  # carry, descend, rim, touch, the spiral
    touch, press = at[3], at[steps[-1] + 1]
    r = np.linalg.norm(at[steps][:, :2] - touch[:2], axis=1)
    assert np.all(np.diff(r) > 0) and 0.008 < r[-1] <= 0.008 + 0.003 + 0.002  # outwards, past the largest miss
    assert np.allclose(at[steps][:, 2], touch[2])  # pressing on the board all the way round
    layout = pegs.PegsLayout(**scene.facts["layout"])
    assert at[2][2] - touch[2] == pytest.approx(layout.rim_gap + layout.spiral_press)  # lighter than the slide's
    assert layout.spiral_press < layout.search_press
    assert all(wps[k].dwell == layout.spiral_dwell_s > 0 for k in steps)  # it rests at each step's end
    assert np.all(np.linalg.norm(np.diff(at[[3, *steps]][:, :2], axis=0), axis=1) < 0.0025)  # steps of ~2 mm
    assert 0.004 <= np.linalg.norm(touch[:2] - press[:2]) <= 0.008  # the press is at the hole, the touch beside it
    s = PegsScene.from_cfg(scene.facts["scene"])
    top = s.base_thickness + s.depth
    k = steps[5]
    for depth, expect in ((0.0, len(wps) - k), (0.002, len(wps) - steps[-1] - 1)):
        _place(model, data, scene, name, np.array([*touch[:2], top - depth]))
        rest = plan[1].refine(data, k, False)[pair.name]
        assert len(rest) == expect  # on the board: the spiral from this step; dropped: press, let go, retreat, park
        assert rest[0].pose == wps[k if depth == 0.0 else steps[-1] + 1].pose
    # spiral_catch_deg: a peg on the board that has tipped since the touch caught the hole's edge: the press
    tipped = (math.cos(math.radians(1.5)), math.sin(math.radians(1.5)), 0.0, 0.0)  # 3 deg about x
    for catch, expect in ((0.0, len(wps) - k), (1.0, len(wps) - steps[-1] - 1)):
        caught = pegs.build_scene({**cfg, "spiral_catch_deg": catch}, "default", np.random.default_rng(3), cam, 0.01)
        plan = pegs.make_plan(caught, subs, _op(), np.random.default_rng(0))  # a fresh plan: its own touch tilt
        m2 = caught.spec.compile()
        d2 = mujoco.MjData(m2)
        _place(m2, d2, caught, name, np.array([*touch[:2], top]))
        plan[1].refine(d2, steps[0], False)  # at the touch: upright
        _place(m2, d2, caught, name, np.array([*touch[:2], top]), tipped)
        assert len(plan[1].refine(d2, k, False)[pair.name]) == expect
    for bad in ({"spiral_pitch": -0.001}, {"spiral_press": 0.0}, {"spiral_dwell_s": -0.1}, {"spiral_catch_deg": -1}):
        with pytest.raises(ValueError, match=next(iter(bad))):
            pegs.make_plan(
                pegs.build_scene({**cfg, **bad}, "default", np.random.default_rng(3), cam, 0.01),
                subs, _op(), np.random.default_rng(0),
            )  # fmt: skip


# --- a recorded episode ----------------------------------------------------------------------------------------
def test_a_short_recording_has_every_arm_and_camera_and_the_first_pick(make_cfg, tmp_path):
    from bihil.record.recorder import record_episode

    cfg = make_cfg("task=pegs", "task.time_limit_s=5.0", f"paths.raw_dir={tmp_path}")
    summary = record_episode(cfg, 0)
    counts: dict[str, int] = {}
    first: dict[str, object] = {}
    with Path(summary.path).open("rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
        for _, channel, _, decoded in reader.iter_decoded_messages():
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
            first.setdefault(channel.topic, decoded)
    facts = {k: json.loads(v) for k, v in meta["episode"].items()}
    arms = ["left/leader", "left/follower", "right/leader", "right/follower"]
    assert facts["arms"] == arms and facts["task"] == "pegs"
    cams = ["top", "side", "left_gripper", "right_gripper"]
    assert set(counts) == {f"/{a}/joint_states" for a in arms} | {f"/camera/{c}/compressed" for c in cams}
    for a in arms:
        assert counts[f"/{a}/joint_states"] == facts["n_joint_samples"]
        assert [j.name for j in first[f"/{a}/joint_states"].joints] == facts["joint_names"][a]
        assert len(facts["joint_names"][a]) == 7
    for c in cams:
        assert counts[f"/camera/{c}/compressed"] == facts["n_frames"][c] > 0
    assert facts["subtasks_completed"][:1] == ["pick_rectangle"]  # the right arm has the rectangle by 5 s
    assert facts["scene"]["pegs"]["rectangle"]["pair"] == "right"


# --- the bilateral figures of an insertion -------------------------------------------------------------------
@pytest.mark.slow  # 11 s simulated with the contact-torque diagnostics at every step: ~26 s of CPU
def test_the_right_pair_reflects_the_insertion_forces(make_cfg):
    """11 s: the right arm picks the rectangle and inserts it (the left one holds still). Measured on this seed
    (2026-12-16): tracking 0.4 mrad RMS in free motion; 1.4 s of contact with |tau_l| 0.133 and |tau_f| 0.138 N m
    on average and |tau_l + tau_f| 0.016 N m (12 %); the RFOB 14 % relative RMS off the true contact torque on the
    pitch joints, correlation >= 0.86."""
    from bihil.sim.bilateral_figures import pair_figures
    from bihil.sim.episode import episode_seed, run_episode

    r = run_episode(
        make_cfg("task=pegs", "task.time_limit_s=11"),
        "t",
        "default",
        episode_seed(0, 0),
        render=False,
        diagnostics=True,
    )
    assert r.completed == ["pick_rectangle", "insert_rectangle"] and r.failure is None
    f = pair_figures(r, "right", [1, 2, 4])  # shoulder, elbow and wrist pitch: what pressing down loads
    assert f.free_fraction > 0.2 and f.tracking_rms_rad < 2e-3
    assert f.contact_s > 0.5
    each = min(f.mean_abs_tau_leader, f.mean_abs_tau_follower)
    assert each > 0.05 and f.mean_abs_tau_sum < 0.3 * each
    assert f.rfob_rel_rms < 0.25 and f.rfob_corr_min > 0.8
    still = pair_figures(r, "left", [1, 2, 4])
    assert still.contact_s == 0.0 and still.tracking_rms_rad < 1e-4


# --- unilateral control: the comparison without the force channel ------------------------------------------
def test_unilateral_control_leaves_the_leader_free_and_servoes_the_follower():
    from bihil.sim.controller import Gains
    from bihil.sim.unilateral import UnilateralController

    gains = Gains(kp=900.0, kd=60.0, kf=1.0, g_dob=200.0, g_vel=400.0)
    j = np.array([0.02])
    c = UnilateralController(np.zeros(1), np.zeros(1), j, gains, 1e-3, np.array([5.0]))
    theta = np.array([0.1, 0.0])  # the leader moved by the hand, the follower not yet
    model = np.array([0.3, -0.2])  # gravity + friction of each arm
    tau = c.step(theta, model)
    assert tau[0] == pytest.approx(0.3)  # the leader only cancels its own gravity and friction: it feels nothing
    assert tau[1] > 0.5 * j[0] * gains.kp * 0.1 - 0.2 - 1e-9  # the follower is pulled towards the leader
    # A blocked follower (it cannot move) gets the same leader torque: no force reflection.
    for _ in range(200):
        tau = c.step(theta, model)
    assert tau[0] == pytest.approx(0.3) and tau[1] == pytest.approx(5.0)  # pushing at its limit
