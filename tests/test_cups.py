"""6-Cup Downstack: the cups nest and stand still, the checks read the simulator state right."""

from __future__ import annotations

import json
import math
from dataclasses import replace
from pathlib import Path

import mujoco
import numpy as np
import pytest

from bihil.sim.bimanual import BIT_LEFT, BIT_OBJECT
from bihil.sim.cups import CUPS, CupsScene, CupState, add_cup, cup_pieces, nesting_pitch, pyramid_positions

# The simulator's physics options (the bimanual world uses the same; bihil/sim's worlds run at 1 ms).
TIMESTEP = 0.001


def cups_on_table(s: CupsScene, placements: dict[str, tuple[tuple[float, float, float], float]], extra=None):
    """A table (top at z = 0) and the named cups at (base position, yaw); `extra(spec)` may add bodies."""
    spec = mujoco.MjSpec()
    spec.option.timestep = TIMESTEP
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    spec.option.cone = mujoco.mjtCone.mjCONE_ELLIPTIC
    spec.option.impratio = 10
    spec.worldbody.add_geom(
        name="table",
        type=mujoco.mjtGeom.mjGEOM_BOX,
        size=[0.4, 0.4, 0.01],
        pos=[0, 0, -0.01],
        friction=[0.6, 0.005, 1e-4],
    )
    for name, (pos, yaw) in placements.items():
        add_cup(spec.worldbody, s, name, pos, yaw)
    if extra is not None:
        extra(spec)
    model = spec.compile()
    return model, mujoco.MjData(model)


def run(model, data, seconds: float) -> None:
    for _ in range(round(seconds / model.opt.timestep)):
        mujoco.mj_step(model, data)


def stack_placements(s: CupsScene, names=CUPS, xy=(0.0, 0.0)):
    """Each cup a little above its nested height, each turned by a different amount."""
    p = nesting_pitch(s)
    return {n: ((xy[0], xy[1], i * (p + 0.0003)), 0.37 * i) for i, n in enumerate(names)}


@pytest.fixture(scope="module")
def scene() -> CupsScene:
    return CupsScene()


def test_wall_pieces_close_the_ring(scene):
    """Every point of the wall's mid-surface lies inside some wall box: no gap for anything to leak through."""
    s = scene
    pieces = cup_pieces(s)
    rot = [np.zeros(9) for _ in pieces]
    for r, (_, _, q) in zip(rot, pieces, strict=True):
        mujoco.mju_quat2Mat(r, q)
    inside_count = []
    for z in np.linspace(0.05, 0.95, 7) * s.height:
        r_mid = s.base_radius + z * math.tan(s.taper) - 0.5 * s.wall / math.cos(s.taper)
        for phi in np.linspace(0, 2 * math.pi, 181)[:-1]:
            p = np.array([r_mid * math.cos(phi), r_mid * math.sin(phi), s.foot_radius + z])
            n = 0
            for (size, pos, _), r in zip(pieces, rot, strict=True):
                local = r.reshape(3, 3).T @ (p - pos)
                n += bool(np.all(np.abs(local) <= size + 1e-9))
            inside_count.append(n)
    assert min(inside_count) >= 1
    assert max(inside_count) >= 2  # neighbours overlap


def test_nesting_pitch_is_measured_on_the_geoms(scene):
    """The ring of boxes and the feet set a nested cup above a round cup's pitch, by a few millimetres."""
    p = nesting_pitch(scene)
    assert scene.round_pitch < p < scene.round_pitch + 0.008
    thick = replace(scene, wall=0.003)
    assert nesting_pitch(thick) > p  # thicker walls: a taller stack


@pytest.mark.parametrize("offset", [(0.0, 0.0), (0.003, -0.002)])
def test_cup_dropped_over_another_nests(scene, offset):
    s = scene
    model, data = cups_on_table(
        s, {"base_left": ((0, 0, 0), 0.0), "base_centre": ((offset[0], offset[1], 0.9 * s.height), 0.5)}
    )
    state = CupState(model, s, {}, set(), ("base_left", "base_centre"))
    run(model, data, 1.5)
    d = state.base(data, "base_centre") - state.base(data, "base_left")
    assert np.hypot(d[0], d[1]) < 0.001  # the taper centres it
    assert abs(d[2] - nesting_pitch(s)) < 0.001
    assert d[2] < s.height  # its base is inside the lower cup (below that cup's rim), not perched on it
    assert state.nested_in(data, "base_centre", "base_left")
    assert not state.nested_in(data, "base_left", "base_centre")
    assert state.resting(data, ["base_left", "base_centre"])


def test_stack_of_six_stays_put(scene):
    """A nested stack of six, settled for 1 s, then 5 s more: no jitter, no creeping through the walls."""
    s = scene
    model, data = cups_on_table(s, stack_placements(s))
    state = CupState(model, s, {}, set())
    run(model, data, 1.0)
    start = {c: state.base(data, c).copy() for c in CUPS}
    worst_speed = 0.0
    for _ in range(5):
        run(model, data, 1.0)
        worst_speed = max(worst_speed, max(state.speed(data, c) for c in CUPS))
    drift = max(np.linalg.norm(state.base(data, c) - start[c]) for c in CUPS)
    # Measured 2026-12-16: 0.05 mm over the 5 s, resting speeds ~1e-5 m/s.
    assert drift < 2e-4, f"the stack crept {drift * 1000:.3f} mm in 5 s"
    assert worst_speed < 1e-3
    assert state.stack(data, list(CUPS))
    assert not state.stack(data, list(reversed(CUPS)))


def test_start_pyramid_is_stable(scene):
    s = scene
    pos = pyramid_positions(s, (0.02, -0.01), (0.3, 1.0))
    model, data = cups_on_table(s, {n: (p, 0.3 * i) for i, (n, p) in enumerate(pos.items())})  # any turn of a cup
    state = CupState(model, s, {}, set())
    run(model, data, 1.0)
    start = {c: state.base(data, c).copy() for c in CUPS}
    run(model, data, 5.0)
    drift = max(np.linalg.norm(state.base(data, c) - start[c]) for c in CUPS)
    assert drift < 2e-4, f"the pyramid moved {drift * 1000:.3f} mm in 5 s"
    for c in CUPS:
        assert state.axis(data, c)[2] > math.cos(0.02), f"{c} tilted"
        assert np.linalg.norm(state.base(data, c)[:2] - np.array(pos[c][:2])) < 0.001
    # Upper tiers stand on the rims below: a whole cup height up, not nested.
    for upper, (a, b) in {"middle_left": ("base_left", "base_centre"), "top": ("middle_left", "middle_right")}.items():
        assert not state.nested_in(data, upper, a) and not state.nested_in(data, upper, b)
        assert state.base(data, upper)[2] - state.base(data, a)[2] > s.height
    assert state.fallen(data) is None


def _finger(spec: mujoco.MjSpec, pos) -> None:
    """A fixed block standing in for a gripper finger."""
    body = spec.worldbody.add_body(name="finger", pos=list(pos))
    body.add_geom(type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.004, 0.01, 0.01], contype=BIT_LEFT, conaffinity=BIT_OBJECT)


def test_checks_on_hand_placed_states(scene):
    s = scene
    p = nesting_pitch(s)
    # Two nested cups, a third beside them, a fourth held above the third's mouth (not yet in), a fifth touched
    # by a finger; read as placed (no step).
    placements = {
        "base_left": ((0.0, 0.0, 0.0), 0.0),
        "base_centre": ((0.0, 0.0, p), 0.2),
        "base_right": ((0.1, 0.0, 0.0), 0.0),
        "middle_left": ((0.1, 0.0, s.rim_inner_z + 0.001), 0.0),
        "middle_right": ((-0.1, 0.0, 0.0), 0.0),
        "top": ((0.0, 0.1, 0.0), 0.0),
    }
    finger_x = -0.1 + s.base_radius + 0.5 * s.height * math.tan(s.taper) + 0.004 + s.foot_out
    model, data = cups_on_table(s, placements, extra=lambda spec: _finger(spec, (finger_x, 0.0, 0.5 * s.height)))
    finger = model.body("finger").id
    state = CupState(model, s, {"left": {finger}}, {finger})
    mujoco.mj_forward(model, data)
    assert state.nested_in(data, "base_centre", "base_left")
    assert not state.nested_in(data, "middle_left", "base_right")  # above the mouth
    assert not state.nested_in(data, "base_right", "base_left")  # beside
    assert state.stack(data, ["base_left", "base_centre"])
    assert state.touched(data) == {"middle_right"}
    assert state.held_by(data, "middle_right", "left") and not state.held_by(data, "middle_right", "right")
    assert not state.resting(data, ["middle_right"])
    assert state.resting(data, ["base_left", "base_centre", "top"])
    assert not state.lifted(data, "middle_right", "left", 0.01)  # held, but on the table
    assert state.lifted(data, "middle_right", "left", -0.01)
    assert state.fallen(data) is None
    # Knocked off the table: below the table top.
    adr = model.jnt_qposadr[model.joint("top").id]
    data.qpos[adr : adr + 3] = [0.6, 0.0, -0.2]
    mujoco.mj_forward(model, data)
    assert state.fallen(data) == "top"


def test_scene_config_is_checked(scene):
    with pytest.raises(ValueError, match="unknown keys"):
        CupsScene.from_cfg({"rim_radus": 0.02})
    with pytest.raises(ValueError, match="overlap"):
        CupsScene.from_cfg({"piece_overlap": 0.9})
    with pytest.raises(ValueError, match="base_radius"):
        CupsScene.from_cfg({"base_radius": 0.03})
    assert CupsScene.from_cfg({"rim_radius": 0.02}).rim_radius == 0.02
    with pytest.raises(ValueError, match="pyramid_jitter must be >= 0"):
        CupsScene.from_cfg({"pyramid_jitter": -0.001})


def test_the_pyramid_takes_its_own_jitter_from_the_same_draws():
    from bihil.sim import cups

    cam = {"width": 64, "height": 48}
    task = cups.build_scene({}, "default", np.random.default_rng(4), cam, 0.01).facts
    marked = cups.build_scene({"pyramid_jitter": 0.0}, "default", np.random.default_rng(4), cam, 0.01).facts
    assert task["cups_start"]["base_centre"][:2] != [0.0, 0.0]
    assert marked["cups_start"]["base_centre"][:2] == [0.0, 0.0]  # CupsScene.pyramid_xy
    assert marked["pyramid_yaw"] == task["pyramid_yaw"]  # the turn is the seed's, whatever the place's jitter


def test_a_grasp_off_its_height_carries_and_lets_go_by_the_cup(cups_cfg):
    """A seeded grasp offset along the cup moves every held-cup waypoint of that hand by the same offset (the
    cup goes where the plan puts it), and `t_settle` adds a wait, hand open, at the grasp pose."""
    from bihil.sim import cups
    from bihil.sim.task import GRIP_CLOSE, GRIP_OPEN

    cfg = cups_cfg()
    sim = cfg["sim"]

    def left_nest(scene_over: dict) -> list:
        # Off unless set here (the task's default turns both on).
        off = {"grasp_height_jitter": [0.0, 0.0], "t_settle": 0.0}
        scene_cfg = {**cfg["task"]["scene"], "pyramid_jitter": 0.0, **off, **scene_over}
        scene = cups.build_scene(scene_cfg, "default", np.random.default_rng(3), sim["camera"], 0.01)
        plan = cups.make_plan(scene, cfg["task"]["subtasks"], sim["operator"], np.random.default_rng(5))
        return plan[1].waypoints["left"]  # nest_middle_left: ready, then the pick and the place

    def grip_and_release(wps: list) -> tuple[float, float]:
        grip = next(w for w in wps if w.grip == GRIP_CLOSE and w.contact)
        k = next(i for i, w in enumerate(wps) if i > 0 and w.grip == GRIP_OPEN and wps[i - 1].grip == GRIP_CLOSE)
        return grip.pose[2], wps[k].pose[2]

    g0, r0 = grip_and_release(left_nest({}))
    offsets = []
    for lo, hi in ((0.004, 0.006), (-0.002, 0.008)):
        wps = left_nest({"grasp_height_jitter": [lo, hi]})
        g, r = grip_and_release(wps)
        dz = g - g0
        assert lo <= dz <= hi
        assert r - r0 == pytest.approx(dz, abs=1e-9)  # released with the cup where it would be
        offsets.append(dz)
    assert offsets[0] != offsets[1]
    plain, settled = left_nest({}), left_nest({"t_settle": 0.3})
    assert len(settled) == len(plain) + 1
    k = next(i for i, w in enumerate(settled) if w.grip == GRIP_CLOSE) - 1
    assert settled[k].grip == GRIP_OPEN and settled[k].pose == settled[k - 1].pose and settled[k].duration > 0
    with pytest.raises(ValueError, match="grasp_height_jitter"):
        cups.CupsScene.from_cfg({"grasp_height_jitter": [0.003, 0.001]})
    with pytest.raises(ValueError, match="grasp_height_jitter"):
        cups.CupsScene.from_cfg({"grasp_height_jitter": [0.0, 0.02]})
    with pytest.raises(ValueError, match="t_settle"):
        cups.CupsScene.from_cfg({"t_settle": -0.1})


# --- the task on the bimanual world -------------------------------------------------------------------------

# At the test profile's hand speed the right hand has the top cup in the right middle cup after ~6 s
# (measured 2026-12-16); 8 s of simulation records that subtask and its check.
SHORT_EPISODE_S = 8.0


@pytest.fixture(scope="module")
def cups_cfg():
    from bihil.config import compose_config, to_dict

    def make(*overrides: str) -> dict:
        return to_dict(compose_config(["profile=test", "task=cups", *overrides]))

    return make


def test_scene_plan_and_checks_at_the_start(cups_cfg):
    from bihil.sim import cups

    cfg = cups_cfg()
    sim = cfg["sim"]
    scene = cups.build_scene(cfg["task"]["scene"], "default", np.random.default_rng(3), sim["camera"], 0.01)
    model = scene.spec.compile()
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    assert set(scene.pairs) == {"left", "right"}
    assert scene.pairs["left"].base_pos[1] == pytest.approx(cfg["task"]["scene"]["base_y"])
    start = scene.facts["cups_start"]
    assert start["top"][2] > start["middle_left"][2] > start["base_left"][2] == 0.0
    # Seeded: the pyramid moves with the seed, and the same seed gives the same scene.
    again = cups.build_scene(cfg["task"]["scene"], "default", np.random.default_rng(3), sim["camera"], 0.01)
    other = cups.build_scene(cfg["task"]["scene"], "default", np.random.default_rng(4), sim["camera"], 0.01)
    assert again.facts["cups_start"] == start and other.facts["cups_start"] != start
    checks = cups.subtask_checks(model, scene)
    assert set(checks) == {s["name"] for s in cfg["task"]["subtasks"]}
    assert not any(check(data) for check in checks.values())
    assert cups.failure_check(model, scene)(data) is None
    plan = cups.make_plan(scene, cfg["task"]["subtasks"], sim["operator"], np.random.default_rng(3))
    hands = [sorted(p.waypoints) for p in plan]
    assert hands[:4] == [["right"], ["left"], ["right"], ["left"]]
    assert all(h == ["left", "right"] for h in hands[4:])  # the last four take both arms
    with pytest.raises(ValueError, match="configuration"):
        cups.build_scene({}, "left", np.random.default_rng(0), sim["camera"], 0.01)
    with pytest.raises(ValueError, match="unknown keys"):
        cups.build_scene({"rim_radus": 0.02}, "default", np.random.default_rng(0), sim["camera"], 0.01)


def test_short_recording_reads_back_with_the_mcap_reader(cups_cfg, tmp_path):
    """One short episode on the test profile: the first subtask's check passes, and the MCAP file carries
    every arm's joint states at 1 kHz and every camera, as the mcap library reads it."""
    from mcap.reader import make_reader
    from mcap_protobuf.decoder import DecoderFactory

    from bihil.record.recorder import ANNOTATION_SUFFIX, record_episode

    cfg = cups_cfg(f"paths.raw_dir={tmp_path}", f"task.time_limit_s={SHORT_EPISODE_S}")
    summary = record_episode(cfg, 0)
    assert summary.subtasks_completed >= 1 and summary.failure is None
    counts: dict[str, int] = {}
    names: dict[str, list[str]] = {}
    with open(summary.path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
        for _, channel, _, decoded in reader.iter_decoded_messages():
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
            if channel.topic.endswith("joint_states"):
                names.setdefault(channel.topic, [j.name for j in decoded.joints])
    facts = {k: json.loads(v) for k, v in meta["episode"].items()}
    arms = ["left/leader", "left/follower", "right/leader", "right/follower"]
    assert facts["arms"] == arms and facts["task"] == "cups"
    cams = ["top", "side", "left_gripper", "right_gripper"]
    assert set(counts) == {f"/{a}/joint_states" for a in arms} | {f"/camera/{c}/compressed" for c in cams}
    n = facts["n_joint_samples"]
    assert n == pytest.approx(SHORT_EPISODE_S * 1000, abs=2)
    assert all(counts[f"/{a}/joint_states"] == n for a in arms)
    assert all(counts[f"/camera/{c}/compressed"] == facts["n_frames"][c] > 0 for c in cams)
    assert len(names["/right/follower/joint_states"]) == 7  # six joints and the gripper
    assert facts["subtasks_completed"][0] == "nest_top_cup"
    assert (Path(summary.path).parent / f"{summary.episode_id}{ANNOTATION_SUFFIX}").exists()


def test_held_for_needs_the_state_without_a_break():
    from types import SimpleNamespace

    from bihil.sim.cups import held_for

    state = {"ok": True}
    check = held_for(lambda data: state["ok"], 0.5)
    assert not check(SimpleNamespace(time=1.0))
    assert not check(SimpleNamespace(time=1.4))
    state["ok"] = False
    assert not check(SimpleNamespace(time=1.6))  # a break starts the clock again
    state["ok"] = True
    assert not check(SimpleNamespace(time=1.7))
    assert check(SimpleNamespace(time=2.2))
    assert not check(SimpleNamespace(time=0.1))  # a new episode from t = 0


def test_a_cup_knocked_upside_down_is_not_nested_and_no_error(scene):
    """A trained policy knocked a cup over in closed loop: its axis opposite the other's took the dot product past
    -1 by rounding, and acos raised (the cups evaluation stopped with 'math domain error', 2026-12-18)."""
    from bihil.sim.task import angle_between

    up = np.array([0.0, 0.0, 1.0])
    assert angle_between(up, -up * (1 + 1e-12)) == math.pi and angle_between(up, up * (1 + 1e-12)) == 0.0
    p = nesting_pitch(scene)
    flipped = (0.0, 1.0, 0.0, 0.0)  # 180 degrees about x
    placements = {n: ((0.1 * i, 0.15, 0.0), 0.0) for i, n in enumerate(CUPS)}  # the others apart
    placements.update({"base_left": ((0.0, 0.0, 0.0), 0.0), "base_centre": ((0.0, 0.0, p), 0.0)})
    model, data = cups_on_table(scene, placements)
    adr = model.jnt_qposadr[model.joint("base_centre").id]
    data.qpos[adr + 3 : adr + 7] = flipped
    mujoco.mj_forward(model, data)
    state = CupState(model, scene, {}, set())
    assert not state.nested_in(data, "base_centre", "base_left")
