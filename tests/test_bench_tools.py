"""The diagnostic scripts under bench/ that the results cite (trial_facts.py, arm_trace.py, grasp_miss.py) on the test
profile: they run, read what they claim to read, and refuse input that does not fit."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest

BENCH = Path(__file__).resolve().parents[1] / "bench"


def _script(name: str):
    spec = importlib.util.spec_from_file_location(f"bench_{name}", BENCH / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _overrides(data_dirs) -> list[str]:
    return ["profile=test"] + [f"{k}={v}" for k, v in data_dirs.items()]


def test_trial_facts_lists_each_trials_positions_in_mm_and_checks_the_seed(data_dirs, make_cfg, tmp_path, capsys):
    facts = _script("trial_facts")
    assert facts.positions({"configuration": "left", "scene": {"a": [1.0]}, "balls_xy": {"green": [0.1, -0.02]}}) == {
        "balls_xy.green": [100.0, -20.0]
    }
    from bihil.eval.report import outcomes_csv
    from bihil.seeds import eval_seed

    cfg = make_cfg()
    seed = eval_seed(cfg, 0, 0)
    row = {"variant": "bihil", "configuration": "left", "trial": 0, "seed": seed, "n_subtasks": 12, "n_completed": 3}
    row |= {"success": False, "end": "time_limit"}
    (tmp_path / "ev" / "bihil").mkdir(parents=True)
    (tmp_path / "ev" / "bihil" / "outcomes.csv").write_text(outcomes_csv([row]))
    facts.main([str(tmp_path / "ev"), "bihil", *_overrides(data_dirs)])
    out = capsys.readouterr().out
    assert out.startswith("left 0: 3/12 time_limit") and "balls_xy.green" in out and "balls_xy.white" in out
    (tmp_path / "ev" / "bihil" / "outcomes.csv").write_text(outcomes_csv([row | {"seed": seed + 1}]))
    with pytest.raises(SystemExit, match="has seed"):
        facts.main([str(tmp_path / "ev"), "bihil", *_overrides(data_dirs)])
    with pytest.raises(SystemExit, match="does not exist"):
        facts.main([str(tmp_path / "nowhere"), "bihil", *_overrides(data_dirs)])


def test_arm_trace_follows_the_oracle_from_home_every_quarter_second(data_dirs, make_cfg, tmp_path):
    from bihil.eval.closed_loop import trial_plan
    from bihil.sim.episode import SimWorld

    trace = _script("arm_trace")
    out = tmp_path / "trace.json"
    cfg = make_cfg()
    trial = trial_plan(cfg, "oracle")[0]
    world = SimWorld(cfg, trial.configuration, trial.seed, render=False)
    ((pair, ps),) = world.pairs.items()
    body = "drawer_top"  # a drawer of the balls cabinet: shut at the start, at its place in the model
    trace.main([str(out), "oracle", "0", "2.0", f"--bodies={body}", *_overrides(data_dirs)])
    got = json.loads(out.read_text())
    rows = got["rows"]
    assert [r["t"] for r in rows] == [0.25 * i for i in range(len(rows))] and len(rows) >= 8
    assert got["seed"] == trial.seed
    home = 1000.0 * ps.pair.arm.fk(ps.q_home[:-1])[:3]
    first, last = np.array(rows[0][pair][:3]), np.array(rows[-1][pair][:3])
    assert np.abs(first - home).max() < 2.0  # mm: the trial starts at home
    assert np.abs(last - first).max() > 10.0  # and the scripted hand has moved the follower within 2 s
    # The commanded leader beside the follower: the scripted hand's follower tracks it within a few mm.
    assert np.abs(np.array(rows[-1][f"{pair}_cmd"][:3]) - last).max() < 5.0
    np.testing.assert_allclose(rows[0][body], 1000.0 * world.model.body(body).pos, atol=0.5)


def test_grasp_miss_writes_every_close_of_the_trials_and_prints_them_per_subtask(data_dirs, make_cfg, tmp_path, capsys):
    """bench/grasp_miss.py on the scripted control: the trial it ran, its first close on the first subtask's knob
    within the probe's tolerance of the scripted grasp, and the per-subtask line that the results cite."""
    from test_grasp_probe import FIRST_CLOSE_S, ORACLE_MISS_MM

    from bihil.eval.closed_loop import trial_plan

    miss = _script("grasp_miss")
    out = tmp_path / "grasps.json"
    miss.main([str(out), "oracle", "1", str(FIRST_CLOSE_S), *_overrides(data_dirs)])
    got = json.loads(out.read_text())
    assert got["system"] == "oracle" and got["seconds"] == FIRST_CLOSE_S
    (trial,) = got["trials"]
    assert trial["seed"] == trial_plan(make_cfg(), "oracle")[0].seed
    first = trial["events"][0]
    sub = make_cfg()["task"]["subtasks"][0]["name"]
    assert first["subtask"] == sub and first["dist_mm"] < ORACLE_MISS_MM
    n_sub = sum(e["subtask"] == sub for e in trial["events"])
    printed = capsys.readouterr().out
    assert f"oracle, 1 trials of {FIRST_CLOSE_S} s" in printed and f"  {sub}: {n_sub}," in printed


class _FakePegs:
    """What `InsertProbe` reads of a pegs world: the referee's count, one peg's depth below its hole's rim, the
    hole site, the peg body and a follower TCP site (x, y in metres)."""

    def __init__(self, depth_at, hole=(0.10, 0.20), peg=(0.103, 0.199), tcp=(0.101, 0.20)):
        from types import SimpleNamespace

        self.depth_at, self.k = depth_at, 0
        self.dt = 0.01
        self.tracker = SimpleNamespace(completed=["pick_round"])
        site_xpos = np.array([[*hole, 0.01], [*tcp, 0.1]])
        self.data = SimpleNamespace(site_xpos=site_xpos, xpos=np.array([[*peg, 0.04]]))
        state = SimpleNamespace(site={"round": 0}, body={"round": 0}, depth=lambda name, data: self.depth_at(self.k))
        self.module = SimpleNamespace(peg_state=lambda model, scene: state)
        self.model = SimpleNamespace(site=lambda name: SimpleNamespace(id=1 if name == "right_f_tcp" else -1))
        self.scene = SimpleNamespace(
            facts={"pegs": {"round": {"pair": "right", "xy": [0.1, -0.2], "yaw": 0.3}}},
            pairs={"right": SimpleNamespace(follower="right_f_")},
        )


def test_insert_miss_writes_where_a_carried_peg_meets_the_board_once_per_insertion():
    im = _script("insert_miss")
    cfg = {"task": {"subtasks": [{"name": "pick_round"}, {"name": "insert_round"}]}}
    # the peg stands below the rim (on the table), is carried 30 mm above it, comes down and goes in
    depths = [0.01, 0.0, -0.03, -0.03, -0.01, -0.001, 0.005, 0.02]
    world = _FakePegs(lambda k: depths[k])
    probe = im.InsertProbe(cfg)
    for k in range(len(depths)):
        world.k = k
        probe(k, world)
    (e,) = probe.events  # not at k = 0 or 1 (not yet carried), once at k = 5, not again
    assert e["t"] == pytest.approx(0.05) and e["subtask"] == "insert_round" and e["pair"] == "right"
    assert e["miss_mm"] == pytest.approx(np.hypot(3.0, 1.0))
    np.testing.assert_allclose(e["in_hand_mm"], [2.0, -1.0], atol=1e-9)
    # where the scene set the peg out and its turn, to tell the grasp's error from the peg's place
    np.testing.assert_allclose(e["start_mm"], [100.0, -200.0])
    assert e["start_yaw"] == pytest.approx(0.3)
    # a peg that is never carried above the board gives nothing
    still = im.InsertProbe(cfg)
    world = _FakePegs(lambda k: 0.01)
    for k in range(5):
        still(k, world)
    assert still.events == []


def test_insert_miss_measures_the_search_on_the_board_a_spiral_from_a_slide():
    """After the peg meets the board, the probe follows it while it stays at the rim: two circles around the touch
    point are two turns and their path, a straight slide to the hole no turn; lifted off the board it counts nothing."""
    im = _script("insert_miss")
    cfg = {"task": {"subtasks": [{"name": "pick_round"}, {"name": "insert_round"}]}}
    touch = np.array([0.103, 0.199])
    n = 400
    circle = [touch + 0.003 * np.array([np.cos(a), np.sin(a)]) for a in np.linspace(0, 4 * np.pi, n)]
    slide = [touch + (np.array([0.10, 0.20]) - touch) * f for f in np.linspace(0, 1, n)]
    got = {}
    for name, path in (("spiral", circle), ("slide", slide)):
        depths = [-0.03, -0.001] + [0.0] * n + [-0.03] * 5  # carried, at the rim, the search, lifted again
        xy = [touch, touch, *path, *[path[-1] + [0.01, 0.0]] * 5]
        world = _FakePegs(lambda k, d=depths: d[k])
        world.dt = 0.001  # a physics step; the referee checks every 10th (100 Hz)
        probe = im.InsertProbe(cfg)
        for k in range(len(depths)):
            world.k = k
            world.data.xpos[0, :2] = xy[k]
            probe(10 * k, world)
        (e,) = probe.events
        got[name] = e["search"]
    spiral, slide = got["spiral"], got["slide"]
    assert abs(spiral["turns"]) == pytest.approx(2.0, abs=0.02)
    assert spiral["path_mm"] == pytest.approx(3.0 + 4 * np.pi * 3.0, rel=0.02)  # out to the circle, then round
    assert spiral["on_board_s"] == pytest.approx(n * 0.01) and spiral["closest_mm"] < 0.3
    assert abs(slide["turns"]) < 0.05 and slide["closest_mm"] == pytest.approx(0.0, abs=1e-6)
    assert slide["path_mm"] == pytest.approx(np.hypot(3.0, 1.0), rel=0.02)


def test_insert_miss_slopes_tell_a_hand_that_follows_the_hole_from_one_that_goes_to_one_spot():
    im = _script("insert_miss")
    holes = [[100.0 + d, 200.0 - d] for d in (-8.0, -3.0, 0.0, 4.0, 9.0)]
    follows = [{"hole_mm": h, "peg_mm": [h[0] + 0.5, h[1]]} for h in holes]
    one_spot = [{"hole_mm": h, "peg_mm": [100.5, 200.0]} for h in holes]
    assert im.slopes(follows, "hole_mm", "peg_mm").endswith("1.00") and ", 1.00;" in im.slopes(
        follows, "hole_mm", "peg_mm"
    )
    assert im.slopes(one_spot, "hole_mm", "peg_mm").count(", 0.00") == 2
    assert im.slopes(follows[:2], "hole_mm", "peg_mm") == "too few"


def test_low_swap_finds_the_one_camera_a_predictor_reads():
    """bench/low_swap.py's slopes on a stand-in predictor that reads camera 1's mean brightness, the target's only
    cause: swapping camera 1 carries the whole difference over, the other camera and the state none."""
    import torch

    sw = _script("low_swap")
    g = torch.Generator().manual_seed(0)
    items = []
    for _ in range(6):
        images = torch.randint(0, 256, (2, 3, 4, 4), dtype=torch.uint8, generator=g)
        state = torch.randn(3, generator=g)
        target = images[1].float().mean() / 255.0
        items.append({"images": images, "state": state, "actions": target.repeat(5, 2), "is_pad": torch.zeros(5)})

    def predict(batch):  # (B, chunk 5, 2 channels): channel 0 reads camera 1, channel 1 (not compared) the state
        cam = batch["images"][:, 1].float().mean(dim=(1, 2, 3)) / 255.0
        return torch.stack([cam, batch["state"][:, 0]], dim=1)[:, None].repeat(1, 5, 1).numpy()

    res = sw.swap_slopes(predict, items, ["top", "wrist"], np.array([0]))
    assert res["camera wrist"] == pytest.approx(1.0) and res["every camera"] == pytest.approx(1.0)
    assert res["camera top"] == pytest.approx(0.0) and res["follower state"] == pytest.approx(0.0)
    assert res["everything"] == pytest.approx(1.0) and res["_pairs"] == 30
    assert 0.2 < res["_image_change wrist"] < 0.5 and 0.2 < res["_image_change top"] < 0.5  # uniform pixels: ~1/3
    same = [dict(it, images=items[0]["images"]) for it in items]
    assert sw.swap_slopes(predict, same, ["top", "wrist"], np.array([0]))["_image_change wrist"] == 0.0
    assert sw.slope(np.zeros(3), np.zeros(3)) != sw.slope(np.zeros(3), np.zeros(3))  # nan: nothing to follow
