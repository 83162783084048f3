"""Closed-loop evaluation: the hierarchy's scheduling (1 Hz / 100 Hz / 1 kHz) and command interpolation in
the real loop, eval seeds, the report on synthetic outcomes (hand-computed), the Wilson interval (known
values), the trained-policy adapters on tiny models, and the flow through Prefect with the hold and
oracle policies (known outcomes)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from tiny_models import tiny_low_policy

from bihil.eval.closed_loop import TrialSpec, run_rollout, trial_plan, trial_range
from bihil.eval.policies import EvalPolicy, HighState, LeaderCommand
from bihil.eval.report import ALL, outcomes_csv, read_outcomes_csv, result_table, wilson_interval
from bihil.eval.schedule import CommandInterpolator, HierarchySchedule, steps_per_tick
from bihil.seeds import eval_seed, training_seeds

pytestmark = pytest.mark.usefixtures("one_torch_thread")


# --- schedule ---


def test_schedule_periods_and_ticks():
    s = HierarchySchedule.from_rates(0.001, 1.0, 100.0, 100.0)
    assert (s.high_every, s.low_every, s.camera_every) == (1000, 10, 10)
    steps = range(3000)
    assert [k for k in steps if s.is_high(k)] == [0, 1000, 2000]
    assert sum(s.is_low(k) for k in steps) == 300
    assert all(s.is_low(k) for k in steps if s.is_high(k))  # every high tick is also a low tick
    assert s.frame_index(1234) == 123 and s.low_tick_index(1239) == 123
    assert HierarchySchedule.from_rates(0.001, 2.0, 50.0, 100.0).low_every == 20


@pytest.mark.parametrize(
    ("high", "low", "cam", "match"),
    [
        (1.0, 30.0, 100.0, "low-level rate 30.0 Hz is not a whole divisor"),
        (40.0, 100.0, 100.0, "multiple of the low-level"),  # 25 steps vs 10
        (1.0, 200.0, 100.0, "multiple of the camera period"),  # a low tick between frames
        (0.0, 100.0, 100.0, "must be positive"),
        (1.0, 2000.0, 2000.0, "not a whole divisor"),  # faster than the control loop
    ],
)
def test_schedule_refuses_rates_it_cannot_keep(high, low, cam, match):
    with pytest.raises(ValueError, match=match):
        HierarchySchedule.from_rates(0.001, high, low, cam)


def test_steps_per_tick_tolerates_float_rounding():
    assert steps_per_tick(100.0, 0.001, "x") == 10 and steps_per_tick(1 / 3, 0.001, "x") == 3000


def test_interpolator_hold_and_linear():
    start = np.array([0.0, 1.0])
    hold = CommandInterpolator("hold", 4, start)
    lin = CommandInterpolator("linear", 4, start)
    for it in (hold, lin):
        it.set(np.array([4.0, 1.0]))
    assert [hold.value()[0] for _ in range(4)] == [4.0] * 4
    assert [lin.value()[0] for _ in range(4)] == [0.0, 1.0, 2.0, 3.0]  # from the start pose toward 4
    lin.set(np.array([0.0, 5.0]))
    assert [tuple(lin.value()) for _ in range(4)] == [(4.0, 1.0), (3.0, 2.0), (2.0, 3.0), (1.0, 4.0)]
    with pytest.raises(ValueError, match="interpolation='cubic'"):
        CommandInterpolator("cubic", 4, start)


# --- the real loop: who runs when, what the controller tracks ---


class RampPolicy(EvalPolicy):
    """Records every call; low tick i commands the start pose + i * STEP on every joint."""

    STEP = 1e-4

    def __init__(self, force: bool):
        self.force = force
        self.calls: list[tuple[str, int]] = []
        self.q0 = None

    def reset(self, setup):
        assert setup is None  # not privileged: reset blind
        self.calls.clear()
        self.q0 = None

    def high_tick(self, obs):
        self.calls.append(("high", obs.step))
        return HighState(subtask_index=0, spr=obs.t / 10)

    def low_tick(self, obs):
        self.calls.append(("low", obs.step))
        if self.q0 is None:
            self.q0 = obs.follower["position"].copy()
        assert obs.low_tick == obs.step // 10 and obs.frame_index == obs.step // 10
        z = np.zeros_like(self.q0)
        return LeaderCommand(self.q0 + obs.low_tick * self.STEP, z, z)


@pytest.mark.parametrize(("mode", "force"), [("linear", True), ("hold", False)])
def test_rollout_runs_each_level_at_its_rate_and_the_controller_tracks_the_interpolated_command(
    make_cfg, monkeypatch, mode, force
):
    from bihil.sim import controller

    cfg = make_cfg("task.time_limit_s=2.5", f"eval.interpolation={mode}")
    seen: list[tuple[np.ndarray, bool]] = []
    step = controller.AutonomousController.step

    def spy(self, theta_f, tau_model, theta_cmd, w_cmd, tau_cmd):
        seen.append((theta_cmd.copy(), tau_cmd is None))
        return step(self, theta_f, tau_model, theta_cmd, w_cmd, tau_cmd)

    monkeypatch.setattr(controller.AutonomousController, "step", spy)
    policy = RampPolicy(force)
    r = run_rollout(cfg, policy, TrialSpec("ramp", "left", 0, 123))

    assert r.end == "time_limit" and r.n_completed == 0 and r.sim_s == pytest.approx(2.5)
    assert [k for kind, k in policy.calls if kind == "high"] == [0, 1000, 2000]
    assert [k for kind, k in policy.calls if kind == "low"] == list(range(0, 2500, 10))
    for i, (kind, k) in enumerate(policy.calls):  # the high level runs first at a shared step
        if kind == "high":
            assert policy.calls[i + 1] == ("low", k)
    assert len(seen) == 2500 and r.n_high_ticks == 3 and r.n_low_ticks == 250
    assert all(none is (not force) for _, none in seen)  # position only without force
    assert [t["spr"] for t in r.trace] == pytest.approx([0.0, 0.1, 0.2])
    q0 = policy.q0
    for k in (0, 5, 9, 10, 13, 1237, 2499):
        i, j = divmod(k, 10)
        if mode == "hold":
            expected = q0 + i * RampPolicy.STEP
        else:  # from the previous tick's action (the start pose before the first) to this tick's
            prev = q0 + (i - 1) * RampPolicy.STEP if i else q0
            expected = prev + (q0 + i * RampPolicy.STEP - prev) * j / 10
        np.testing.assert_allclose(seen[k][0], expected, atol=1e-12, err_msg=f"step {k}")
    # The follower tracks a slow ramp of 10 mrad/s closely (the controller is the recording's).
    reached = q0 + 249 * RampPolicy.STEP
    assert r.policy_s < r.wall_s and np.abs(seen[-1][0] - reached).max() < 1e-3


def test_a_policy_that_makes_no_progress_is_stopped_as_stalled(make_cfg):
    from bihil.eval.policies import make_policy

    cfg = make_cfg("task.time_limit_s=5", "eval.stall_s=1.5")
    r = run_rollout(cfg, make_policy(cfg, "hold"), TrialSpec("hold", "left", 0, 123))
    assert r.end == "failure" and r.failure.startswith("stalled") and r.n_completed == 0
    assert r.sim_s == pytest.approx(1.51)  # the first camera check past 1.5 s (100 Hz)
    off = run_rollout(
        make_cfg("task.time_limit_s=2", "eval.stall_s=0"), make_policy(cfg, "hold"), TrialSpec("hold", "left", 0, 123)
    )
    assert off.end == "time_limit" and off.sim_s == pytest.approx(2.0)


# --- seeds ---


def test_eval_seeds_are_reproducible_distinct_and_never_training_seeds(make_cfg):
    cfg = make_cfg("n_episodes=50", "eval.trials_per_configuration=20")
    plan = trial_plan(cfg, "hold")
    seeds = [t.seed for t in plan]
    assert len(plan) == 40 and len(set(seeds)) == 40
    assert not set(seeds) & training_seeds(cfg)
    assert seeds == [t.seed for t in trial_plan(cfg, "oracle")]  # every variant meets the same worlds
    assert eval_seed(cfg, 1, 3) == plan[23].seed and plan[23].configuration == "right"
    assert [t.trial for t in plan if t.film] == [0, 0]  # eval.video.trial of each configuration
    other = make_cfg("eval.seed_stream=1")
    assert eval_seed(other, 0, 0) != eval_seed(cfg, 0, 0)
    with pytest.raises(ValueError, match="eval.configurations"):
        trial_plan(make_cfg("eval.configurations=[middle]"), "hold")


def test_a_trial_range_is_a_slice_of_the_plan_and_widens_it_to_hold_it(make_cfg):
    cfg = make_cfg("eval.trials_per_configuration=3")
    assert trial_range(cfg, "hold", "2") == trial_plan(cfg, "hold")[:2]
    assert cfg["eval"]["trials_per_configuration"] == 3  # already held
    got = trial_range(cfg, "hold", "4:9")
    assert cfg["eval"]["trials_per_configuration"] == 5  # 9 trials over two configurations
    assert got == trial_plan(cfg, "hold")[4:9] and len(got) == 5
    for bad in ("x", "3:1", "-1:2"):
        with pytest.raises(ValueError, match="trials"):
            trial_range(make_cfg(), "hold", bad)


# --- report ---


def test_wilson_interval_known_values():
    # Wilson score intervals at 95% (z = 1.95996), as tabulated (e.g. Newcombe 1998; statsmodels "wilson").
    cases = {(0, 10): (0.0, 0.27753), (10, 10): (0.72247, 1.0), (5, 10): (0.23659, 0.76341),
             (8, 10): (0.49016, 0.94331), (16, 20): (0.58398, 0.91931), (1, 1): (0.20654, 1.0)}  # fmt: skip
    for (k, n), (lo, hi) in cases.items():
        assert wilson_interval(k, n) == pytest.approx((lo, hi), abs=5e-5), (k, n)
    lo90, hi90 = wilson_interval(8, 10, 0.90)
    assert 0.49016 < lo90 and hi90 < 0.94331  # narrower at lower confidence
    for bad in ((1, 0), (3, 2), (-1, 5)):
        with pytest.raises(ValueError):
            wilson_interval(*bad)


def _outcome(variant, conf, trial, n_completed, n_subtasks=3):
    return {"variant": variant, "configuration": conf, "trial": trial, "n_completed": n_completed,
            "n_subtasks": n_subtasks, "success": n_completed == n_subtasks, "wall_s": 1.0}  # fmt: skip


def test_report_on_synthetic_outcomes_matches_the_hand_computed_table():
    # Variant A: left reached 3 (success), 1, 0 subtasks; right 3, 3. Variant B: left 2, 2.
    outcomes = [_outcome("a", "left", 0, 3), _outcome("a", "left", 1, 1), _outcome("a", "left", 2, 0),
                _outcome("a", "right", 0, 3), _outcome("a", "right", 1, 3),
                _outcome("b", "left", 0, 2), _outcome("b", "left", 1, 2)]  # fmt: skip
    t = result_table(outcomes, ["s1", "s2", "s3"], {"a": "Model A"}, configurations=["left", "right"])
    assert [(r.variant, r.configuration) for r in t.rows] == [
        ("a", "left"), ("a", "right"), ("a", ALL), ("b", "left"), ("b", ALL)
    ]  # fmt: skip
    al, ar, aa, bl = t.row("a", "left"), t.row("a", "right"), t.row("a", ALL), t.row("b", "left")
    assert al.completed_pct == pytest.approx([200 / 3, 100 / 3, 100 / 3]) and al.success_pct == pytest.approx(100 / 3)
    assert ar.completed_pct == [100.0, 100.0, 100.0] and ar.success_pct == 100.0
    assert aa.completed_pct == [80.0, 60.0, 60.0] and (aa.successes, aa.n_trials) == (3, 5)
    assert aa.mean_completed == pytest.approx(2.0)
    assert (aa.ci_low_pct, aa.ci_high_pct) == pytest.approx(tuple(100 * x for x in wilson_interval(3, 5)))
    assert bl.completed_pct == [100.0, 100.0, 0.0] and bl.success_pct == 0.0
    md = t.markdown("t").splitlines()
    assert md[2] == "| Model | Type | #1 | #2 | #3 | Success % | 95% CI | Trials |"
    assert md[4] == "| Model A | Left | 67 | 33 | 33 | 33 | 6-79 | 3 |"
    assert md[6] == "|  | All | 80 | 60 | 60 | **60** | 23-88 | 5 |"
    csv_lines = t.csv().splitlines()
    assert csv_lines[0].startswith("variant,label,configuration,n_trials,completed_01,completed_02,completed_03")
    assert csv_lines[3].startswith("a,Model A,all,5,80.00,60.00,60.00,3,60.00,")
    back = read_outcomes_csv(outcomes_csv(outcomes))
    assert result_table(back, ["s1", "s2", "s3"]).row("a", ALL).completed_pct == [80.0, 60.0, 60.0]


def test_report_refuses_inconsistent_outcomes():
    bad = dict(_outcome("a", "left", 0, 2), success=True)
    with pytest.raises(ValueError, match="success with 2/3"):
        result_table([bad], ["s1", "s2", "s3"])
    with pytest.raises(ValueError, match="4 subtasks"):
        result_table([_outcome("a", "left", 0, 1, n_subtasks=4)], ["s1", "s2", "s3"])
    with pytest.raises(ValueError, match="row 2 lacks"):
        read_outcomes_csv("variant,configuration\na,left\n")


# --- trained-policy adapters on tiny models ---


@pytest.mark.parametrize("variant", ["bi_act", "bi_act_no_force"])
def test_flat_variants_load_from_the_training_run_dir(make_cfg, variant):
    from bihil.eval.policies import low_policy_path, make_policy
    from bihil.eval.stage import missing_models
    from bihil.policy.low_level import save_policy

    cfg = make_cfg("task.time_limit_s=0.3")
    with pytest.raises(FileNotFoundError, match=f"low/{variant}/policy.pt"):
        make_policy(cfg, variant)
    assert [m.split(":")[0] for m in missing_models(cfg, [variant, "bihil", "oracle"])] == [variant, "bihil", "bihil"]
    save_policy(low_policy_path(cfg, variant), tiny_low_policy(cfg, variant))
    policy = make_policy(cfg, variant)
    assert missing_models(cfg, [variant]) == []
    assert policy.stepper is None and policy.force is (variant == "bi_act")
    r = run_rollout(cfg, policy, TrialSpec(variant, "left", 0, 5))
    assert r.n_low_ticks == 30 and r.n_high_ticks == 1 and not r.trace  # no high level: no trace
    assert r.extra["renders"] == 30 // cfg["low"]["execute_horizon"]  # frames only when the chunk is queried


def test_evaluation_can_override_the_low_levels_chunking(make_cfg):
    """`eval.execute_horizon` / `eval.temporal_ensemble` replace what the policy was trained with."""
    from bihil.eval.policies import low_policy_path, make_policy
    from bihil.policy.low_level import save_policy

    cfg = make_cfg("task.time_limit_s=0.3")
    save_policy(low_policy_path(cfg, "bi_act"), tiny_low_policy(cfg, "bi_act"))
    trained = make_policy(cfg, "bi_act").low.chunker
    cfg = make_cfg("task.time_limit_s=0.3", "eval.execute_horizon=3", "eval.temporal_ensemble=true")
    policy = make_policy(cfg, "bi_act")
    assert (policy.low.chunker.execute_horizon, policy.low.chunker.temporal_ensemble) == (3, True)
    assert trained.execute_horizon == cfg["low"]["execute_horizon"] != 3
    r = run_rollout(cfg, policy, TrialSpec("bi_act", "left", 0, 5))
    assert r.extra["renders"] == 30 // 3  # a chunk (and its frames) every 3 ticks


def test_evaluation_reads_each_level_from_the_runs_directory_it_is_given(make_cfg, tmp_path):
    """`eval.high_runs_dir` / `eval.low_runs_dir` pair one run's high level with another's low level (crossed
    training seeds, a lever's training) with nothing copied; the pipeline, which evaluates what it trains, refuses
    them."""
    from bihil.eval.policies import high_run_dir, low_policy_path, make_policy
    from bihil.eval.stage import missing_models, model_sources
    from bihil.pipeline import PipelineError, plan
    from bihil.policy.low_level import save_policy

    home = make_cfg()
    cfg = make_cfg(f"eval.high_runs_dir={tmp_path / 'run_a'}", f"eval.low_runs_dir={tmp_path / 'run_b'}")
    task = cfg["task"]["name"]
    assert low_policy_path(cfg, "bihil") == tmp_path / "run_b" / task / "low" / "bihil" / "policy.pt"
    assert high_run_dir(cfg, "bihil") == tmp_path / "run_a" / task / "high" / "bihil"
    assert low_policy_path(home, "bihil") != low_policy_path(cfg, "bihil")  # empty: paths.runs_dir, as before
    missing = missing_models(cfg, ["bihil"])
    assert len(missing) == 2 and str(tmp_path / "run_b") in missing[0] and str(tmp_path / "run_a") in missing[1]

    save_policy(low_policy_path(cfg, "bi_act"), tiny_low_policy(cfg, "bi_act"))
    assert missing_models(cfg, ["bi_act"]) == [] and missing_models(home, ["bi_act"]) != []
    assert make_policy(cfg, "bi_act").low is not None
    assert model_sources(cfg, "bi_act") == {"low_model": str(low_policy_path(cfg, "bi_act"))}
    assert set(model_sources(cfg, "bihil")) == {"low_model", "high_run_dir"} and model_sources(cfg, "oracle") == {}
    with pytest.raises(PipelineError, match="eval.low_runs_dir=.*flows/evaluate.py"):
        plan(cfg)
    assert plan(home)  # the default plans as before


def test_a_run_time_ensemble_asks_every_member_and_averages_their_leader_targets(make_cfg, tmp_path):
    """`eval.low_ensemble_runs_dirs`: other training seeds' low levels join the first in every query; the chunk is
    the mean of the members' (denormalised) leader targets, and a member of another variant is refused."""
    from bihil.eval.policies import low_ensemble_paths, low_policy_path, make_policy
    from bihil.eval.stage import missing_models, model_sources
    from bihil.policy.low_level import LowLevelRunner, save_policy

    cfg = make_cfg(f"eval.low_ensemble_runs_dirs=['{tmp_path / 'seed1'}']")
    a, b = (tiny_low_policy(cfg, "bi_act", action_std=0.1, seed=s) for s in (0, 1))
    spec = a.spec
    rng = np.random.default_rng(0)
    images = {c: rng.integers(0, 255, (spec.camera_height, spec.camera_width, 3), dtype=np.uint8) for c in spec.cameras}
    follower = {q: rng.normal(size=spec.n_joints).astype(np.float32) for q in spec.quantities}
    both = LowLevelRunner(a, members=[b])
    inputs = [both._inputs(images, follower, None, None)]
    qa, qb = (LowLevelRunner(p).query(inputs) for p in (a, b))
    assert not np.allclose(qa, qb, atol=1e-3)  # the two seeds disagree, so the mean is a test
    assert np.allclose(both.query(inputs), (qa + qb) / 2, atol=1e-5)
    with pytest.raises(ValueError, match="members must match"):
        LowLevelRunner(a, members=[tiny_low_policy(cfg, "bi_act_no_force")])

    save_policy(low_policy_path(cfg, "bi_act"), a)
    (member,) = low_ensemble_paths(cfg, "bi_act")
    assert member.is_relative_to(tmp_path / "seed1")
    assert missing_models(cfg, ["bi_act"]) == [f"bi_act: {member}"]
    save_policy(member, b)
    assert missing_models(cfg, ["bi_act"]) == []
    assert len(make_policy(cfg, "bi_act").low.members) == 1
    assert model_sources(cfg, "bi_act")["low_ensemble"] == str(member)


def test_replay_check_compares_the_policy_with_the_demonstration_it_is_shown(make_cfg):
    """A policy that always commands the start pose, shown the operator's demonstration: its error is the
    demonstration's distance from the start pose, tick by tick."""
    from bihil.eval.policies import low_policy_path
    from bihil.eval.replay_check import replay_check
    from bihil.policy.low_level import save_policy
    from bihil.sim.episode import SimWorld

    cfg = make_cfg("task.time_limit_s=1.5")
    save_policy(low_policy_path(cfg, "bi_act"), tiny_low_policy(cfg, "bi_act"))
    check = replay_check(cfg, "bi_act", "right")
    n = check.n_low_ticks
    assert n == 150 and check.command_accuracy is None  # Bi-ACT has no high level

    from bihil.eval.policies import TrialSetup, make_policy
    from bihil.seeds import eval_seed

    oracle = make_policy(cfg, "oracle")
    seed = eval_seed(cfg, cfg["task"]["configurations"].index("right"), 0)
    assert check.seed == seed
    oracle.reset(TrialSetup("right", seed))
    traj = oracle._traj
    idx = np.minimum(np.arange(n) + int(cfg["eval"]["oracle_offset"]), len(traj["position"]) - 1)
    home = SimWorld(cfg, "right", seed, render=False).q_home
    expected = np.abs(traj["position"][idx] - home).mean(0)
    assert np.allclose(check.mae["position"], expected, atol=1e-4)
    assert np.allclose(check.mae["effort"], np.abs(traj["effort"][idx]).mean(0), atol=1e-4)
    assert max(expected) > 1e-3  # the demonstration moved: the check measured something
    with pytest.raises(ValueError, match="not a trained system"):
        replay_check(cfg, "oracle", "right")


def test_hierarchy_runs_high_level_memory_and_low_level_on_live_frames(make_cfg):
    from bihil.embed.stage import image_encoder
    from bihil.eval.policies import HierarchicalPolicy, load_high_level
    from bihil.policy.high_level import HighLevelPolicy, HighLevelStepper
    from bihil.policy.low_level import LowLevelRunner
    from bihil.train.loop import save_checkpoint

    cfg = make_cfg("task.time_limit_s=2.1")
    names = [s["name"] for s in cfg["task"]["subtasks"]]
    encoder = image_encoder(cfg)
    torch.manual_seed(0)
    high = HighLevelPolicy.from_config(cfg["high"], emb_dim=encoder.dim, n_cameras=2, n_subtasks=len(names))
    # The evaluator reads the high level from its training run dir, as `fit` leaves it.
    from bihil.eval.policies import high_run_dir

    with pytest.raises(FileNotFoundError, match="no high-level checkpoint"):
        load_high_level(cfg, "bihil")
    ckpt = high_run_dir(cfg, "bihil") / "checkpoints" / "best.pt"
    save_checkpoint(ckpt, high, torch.optim.Adam(high.parameters()), 1, 0.5, {"subtask_names": names})
    loaded, high_cfg = load_high_level(cfg, "bihil")
    assert all(torch.equal(a, b) for a, b in zip(loaded.state_dict().values(), high.state_dict().values(), strict=True))
    with pytest.raises(ValueError, match="trained on subtasks"):
        save_checkpoint(ckpt, high, torch.optim.Adam(high.parameters()), 1, 0.5, {"subtask_names": names[::-1]})
        load_high_level(cfg, "bihil")
    # A high level trained with the follower's state loads with the same state settings, and only with them.
    with_state = {**cfg["high"], "state_quantities": ["position"], "state_joints": [4]}
    stateful = HighLevelPolicy.from_config(
        with_state, emb_dim=encoder.dim, n_cameras=2, n_subtasks=len(names), state_dim=1
    )
    extra = {"subtask_names": names, "high": with_state}
    save_checkpoint(ckpt, stateful, torch.optim.Adam(stateful.parameters()), 1, 0.5, extra)
    state_cfg = {**cfg, "high": with_state}
    assert load_high_level(state_cfg, "bihil")[0].state_dim == 1
    for wrong in (cfg, {**cfg, "high": {**with_state, "state_joints": [3]}}):
        with pytest.raises(
            ValueError, match="best.pt: trained with high.state_quantities=.'position'. high.state_joints=.4."
        ):
            load_high_level(wrong, "bihil")
    save_checkpoint(ckpt, high, torch.optim.Adam(high.parameters()), 1, 0.5, {"subtask_names": names})

    instr = {
        s["instruction"]: np.random.default_rng(i).normal(size=8).astype(np.float32)
        for i, s in enumerate(cfg["task"]["subtasks"])
    }
    stepper = HighLevelStepper(loaded, high_cfg, float(cfg["sim"]["camera"]["rate_hz"]))
    runner = LowLevelRunner(tiny_low_policy(cfg, "bihil"))
    seen = []
    step = runner.step

    def spy(images, follower, instruction=None, spr=None):
        seen.append((instruction, spr))
        return step(images, follower, instruction, spr)

    runner.step = spy
    policy = HierarchicalPolicy("bihil", runner, stepper, encoder, list(instr), instr, list(cfg["task"]["cameras"]))
    r = run_rollout(cfg, policy, TrialSpec("bihil", "left", 0, 5))
    assert r.n_high_ticks == 3 and [t["frame_index"] for t in r.trace] == [0, 100, 200]
    assert all(0 <= t["spr"] <= 1 and len(t["keyframe_probs"]) == cfg["high"]["window"] for t in r.trace)
    assert r.trace[-1]["window_frames"] == [0, 0, 0, 100, 200]  # padded with the first frame, as in training
    # The low level holds the tick's command and SPR until the next high tick.
    first = r.trace[0]
    assert np.array_equal(seen[0][0], instr[cfg["task"]["subtasks"][first["subtask_index"]]["instruction"]])
    assert all(s == first["spr"] for _, s in seen[:100]) and seen[100][1] == r.trace[1]["spr"]
    # Rendered on the 42 chunk queries (every 5th of 210 ticks); the high ticks reuse those frames.
    assert r.extra["renders"] == 42 and r.end == "time_limit"


# --- the flow through Prefect ---


def test_evaluate_flow_with_hold_and_oracle(prefect_harness, make_cfg):
    import imageio_ffmpeg
    import mlflow

    from bihil.eval.stage import comparison_from_mlflow, eval_dir
    from flows.evaluate import run

    cfg = make_cfg(
        "task.time_limit_s=5", "eval.trials_per_configuration=1", "eval.configurations=[left]",
        "eval.variants=[hold,oracle]", "runner.kind=sequential",
    )  # fmt: skip
    out = run(cfg)
    rows = {r["variant"]: r for r in out["reports"]}
    assert rows["hold"]["success_pct"] == 0.0 and rows["oracle"]["success_pct"] == 0.0  # 5 s: not done
    hold = read_outcomes_csv((eval_dir(cfg, "hold") / "outcomes.csv").read_text())[0]
    oracle = read_outcomes_csv((eval_dir(cfg, "oracle") / "outcomes.csv").read_text())[0]
    assert hold["n_completed"] == 0 and hold["end"] == "time_limit"
    # The replayed demonstration gets exactly as far as the demonstration itself did (>= 1 subtask in 5 s).
    assert int(oracle["demo_n_completed"]) >= 1 and oracle["n_completed"] == int(oracle["demo_n_completed"])
    video = eval_dir(cfg, "oracle") / "videos" / "left_000.mp4"
    n_frames, seconds = imageio_ffmpeg.count_frames_and_secs(str(video))
    assert n_frames == pytest.approx(5 * cfg["eval"]["video"]["fps"], abs=2) and seconds == pytest.approx(5, abs=0.1)
    assert (eval_dir(cfg, "oracle") / "plots" / "left_000.png").stat().st_size > 0
    assert "| Scripted operator (oracle) | Left | 100 | 0 |" in out["comparison"]
    # Each variant has its MLflow run with the table's figures and the media.
    client = mlflow.tracking.MlflowClient()
    run_ = client.get_run(rows["oracle"]["run_id"])
    assert run_.data.tags["stage"] == "eval" and run_.data.metrics["completed_pct/all/01"] == 100.0
    arts = {a.path for a in client.list_artifacts(run_.info.run_id)} | {
        a.path for a in client.list_artifacts(run_.info.run_id, "media")
    }
    assert {"report.md", "report.csv", "outcomes.csv", "media/left_000.mp4", "media/left_000.png"} <= arts
    table = comparison_from_mlflow(cfg)
    assert table.variants() == ["hold", "oracle"]


def test_oracle_high_level_follows_the_simulators_checks_with_the_demos_lag(make_cfg):
    from bihil.eval.policies import OracleHighLevel, PrivilegedObservation, RobotObservation
    from bihil.sim.operator import SubtaskSpan

    cfg = make_cfg()
    names = [s["name"] for s in cfg["task"]["subtasks"]]
    oracle = OracleHighLevel(cfg)
    # The demo: subtask 0's check passed at 3 s, its segment ended at 5 s (lag 2 s); subtask 1 lasted 4 s.
    spans = [SubtaskSpan(names[0], "", 0.0, 5.0), SubtaskSpan(names[1], "", 5.0, 9.0)]
    oracle.set_timing(spans, {names[0]: 3.0, names[1]: 9.5})
    assert oracle.lag[:2].tolist() == [2.0, 0.0]  # a check after the segment's end: no lag, not a negative one
    assert oracle.duration[:2].tolist() == [5.0, 4.0] and oracle.duration[2] == 4.5  # unreached: the median

    def tick(t, n_completed):
        return oracle.tick(PrivilegedObservation(RobotObservation(t, 0, 0, 0, {}, None), n_completed))

    assert (tick(0.0, 0).subtask_index, tick(0.0, 0).spr) == (0, 0.0)
    assert tick(2.5, 0).spr == 0.5
    assert tick(4.0, 1).subtask_index == 0  # check passed at 4 s: still subtask 0 for the 2 s lag
    assert tick(5.0, 1).subtask_index == 0 and tick(5.0, 1).spr == 1.0
    s = tick(6.0, 1)
    assert (s.subtask_index, s.spr) == (1, 0.0)
    assert tick(8.0, 1).spr == 0.5  # 2 s into a 4 s subtask
    assert tick(9.0, 2).subtask_index == 2  # subtask 1 had no lag: it moves on at the first tick after its check
    s = tick(30.0, len(names))
    assert s.subtask_index == 3  # one completion per tick, as a 1 Hz high level would see them


def test_oracle_high_variant_runs_a_trained_low_level_under_the_demos_timing(make_cfg):
    """A command-only low level under the oracle high level: it is handed the first subtask's instruction
    and the SPR grows with time; no high-level checkpoint is needed."""
    from bihil.data.layout import DatasetLayout
    from bihil.embed.stage import embed_instructions_for_config, instruction_embeddings
    from bihil.eval.policies import low_policy_path, make_policy
    from bihil.eval.stage import missing_models
    from bihil.policy.low_level import save_policy

    cfg = make_cfg("task.time_limit_s=2.1")
    assert [m.split(":")[0] for m in missing_models(cfg, ["oracle_high_command"])] == ["oracle_high_command"]
    embed_instructions_for_config(cfg)
    emb = instruction_embeddings(cfg, DatasetLayout.from_config(cfg))
    first = cfg["task"]["subtasks"][0]["instruction"]
    save_policy(low_policy_path(cfg, "command_only"), tiny_low_policy(cfg, "command_only", len(emb[first])))
    assert missing_models(cfg, ["oracle_high_command"]) == []  # the low level only
    policy = make_policy(cfg, "oracle_high_command")
    seen = []
    step = policy.low.step

    def spy(images, follower, instruction=None, spr=None):
        seen.append(instruction)
        return step(images, follower, instruction, spr)

    policy.low.step = spy
    r = run_rollout(cfg, policy, TrialSpec("oracle_high_command", "left", 0, 5))
    assert [t["subtask_index"] for t in r.trace] == [0, 0, 0]  # the start pose opens no drawer
    sprs = [t["spr"] for t in r.trace]
    assert sprs[0] == 0.0 and 0 < sprs[1] < sprs[2] <= 1.0
    assert len(seen) == 210 and all(np.array_equal(i, emb[first]) for i in seen)
