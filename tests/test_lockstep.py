"""Trials in lockstep (bihil/eval/lockstep.py): several worlds stepped together in one process, one batched
model forward a tick for all of them. The same trials one at a time are the reference: the oracle and the
hold policy give bit-identical rollouts; a trained hierarchy (tiny seeded models) gives the same outcomes
and actions equal up to float rounding of a batched forward. One trial is cut short to check that a trial
leaving the batch changes nothing for the others. Balls (one arm pair) and pegs (two pairs, 42 values)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from tiny_models import tiny_low_policy

from bihil.eval import closed_loop
from bihil.eval.closed_loop import END_FAILURE, TrialSpec, run_rollout, run_rollouts
from bihil.eval.lockstep import lockstep_batches, lockstep_size, policy_forks

pytestmark = pytest.mark.usefixtures("one_torch_thread")

# A batched forward sums in another order than a batch of one: float32 rounding. Measured through 2 s of
# closed loop (actions -> physics -> observations), balls, 3 trials: at most 2.4e-7 (rad, rad/s, N m).
ACTION_ATOL = 1e-5
# Actions of the tiny trained models: the start pose plus the network's output times this (rad): they move
# with the images and the state, so a batching mistake (another trial's row) shows.
ACTION_STD = 0.05
CUT_AT_S = 0.6  # the trial that leaves the batch early


def _record(monkeypatch, cut_seed: int | None = None) -> dict[int, list[np.ndarray]]:
    """Every trial's commands (by seed), as the loop applies them; the trial of `cut_seed` fails at CUT_AT_S."""
    seen: dict[int, list[np.ndarray]] = {}
    command, check = closed_loop.TrialLoop.command, closed_loop.TrialLoop.check

    def spy_command(self, cmd):
        eff = cmd.effort if cmd.effort is not None else np.zeros_like(cmd.position)
        seen.setdefault(self.trial.seed, []).append(np.concatenate([cmd.position, cmd.velocity, eff]))
        return command(self, cmd)

    def cut_check(self, k):
        if self.trial.seed == cut_seed and k * self.world.dt >= CUT_AT_S - 1e-9:
            return self._stop(k, END_FAILURE, "test: cut short")
        return check(self, k)

    monkeypatch.setattr(closed_loop.TrialLoop, "command", spy_command)
    monkeypatch.setattr(closed_loop.TrialLoop, "check", cut_check)
    return seen


def _plain(r) -> dict:
    """A rollout without its timings (those differ run to run)."""
    s = r.summary()
    for k in ("wall_s", "policy_s", "render_s", "reset_s", "lockstep"):
        s.pop(k, None)
    return {**s, "completed": r.completed, "completed_at": r.completed_at, "n_low": r.n_low_ticks,
            "n_high": r.n_high_ticks}  # fmt: skip


def _both(monkeypatch, cfg, policy, trials, cut_seed):
    """(one at a time, in lockstep): rollouts and every trial's commands."""
    alone_cmds = _record(monkeypatch, cut_seed)
    alone = [run_rollout(cfg, policy, t) for t in trials]
    alone_cmds = {k: np.array(v) for k, v in alone_cmds.items()}
    monkeypatch.undo()
    batch_cmds = _record(monkeypatch, cut_seed)
    batched = run_rollouts(cfg, policy_forks(policy, len(trials)), trials)
    batch_cmds = {k: np.array(v) for k, v in batch_cmds.items()}
    monkeypatch.undo()
    return alone, alone_cmds, batched, batch_cmds


def _trials(cfg, variant, n):
    confs = cfg["task"]["configurations"]
    return [TrialSpec(variant, confs[i % len(confs)], i, 1000 + i) for i in range(n)]


def test_batches_group_by_key_in_order_and_the_size_is_checked(make_cfg):
    from bihil.config import compose_config
    from bihil.config.eval import EvalConfig

    items = [("a", 0), ("a", 1), ("b", 0), ("a", 2), ("a", 3), ("b", 1)]
    assert lockstep_batches(items, 3, key=lambda x: x[0]) == [
        [("a", 0), ("a", 1), ("a", 3 - 1)], [("a", 3)], [("b", 0), ("b", 1)]
    ]  # fmt: skip
    assert lockstep_batches(items, 1, key=lambda x: x[0])[0] == [("a", 0)]
    assert lockstep_size(make_cfg("eval.lockstep=3")) == 3
    with pytest.raises(ValueError, match=r"eval.lockstep=0 \(it must be at least 1\)"):
        compose_config(["profile=test", "eval.lockstep=0"])
    with pytest.raises(ValueError, match="eval.lockstep=0"):
        lockstep_size({"eval": {"lockstep": 0}})
    with pytest.raises(ValueError, match="eval.lockstep=-2"):
        EvalConfig(lockstep=-2)


def test_lockstep_refuses_one_policy_for_two_trials(make_cfg):
    from bihil.eval.policies import make_policy

    cfg = make_cfg("task.time_limit_s=0.1")
    hold = make_policy(cfg, "hold")
    with pytest.raises(ValueError, match="their own policy each"):
        closed_loop.run_rollouts(cfg, [hold, hold], _trials(cfg, "hold", 2))


@pytest.mark.parametrize("variant", ["hold", "oracle"])
def test_oracle_and_hold_in_lockstep_are_bit_identical_to_one_at_a_time(make_cfg, monkeypatch, variant):
    from bihil.eval.policies import make_policy

    # 5 s: the oracle completes a subtask in each trial (tests/test_evaluate.py's flow test).
    cfg = make_cfg("task.time_limit_s=5" if variant == "oracle" else "task.time_limit_s=1.5")
    trials = _trials(cfg, variant, 3)
    alone, alone_cmds, batched, batch_cmds = _both(monkeypatch, cfg, make_policy(cfg, variant), trials, 1001)
    assert [_plain(r) for r in batched] == [_plain(r) for r in alone]
    assert batched[1].end == END_FAILURE and batched[1].sim_s == pytest.approx(CUT_AT_S)  # it left the batch
    for t in trials:
        assert np.array_equal(batch_cmds[t.seed], alone_cmds[t.seed]), t
    if variant == "oracle":
        assert all(r.n_completed >= 1 for i, r in enumerate(batched) if i != 1)
        assert batched[0].extra["lockstep"] == 3 and alone[0].extra["lockstep"] == 1


def _hierarchy(cfg, low_variant="bihil"):
    from bihil.embed.stage import image_encoder
    from bihil.eval.policies import HierarchicalPolicy
    from bihil.policy.high_level import HighLevelPolicy, HighLevelStepper
    from bihil.policy.low_level import LowLevelRunner

    task = cfg["task"]
    encoder = image_encoder(cfg)
    instr = {s["instruction"]: np.random.default_rng(i).normal(size=8).astype(np.float32)
             for i, s in enumerate(task["subtasks"])}  # fmt: skip
    torch.manual_seed(0)
    high = HighLevelPolicy.from_config(
        cfg["high"], emb_dim=encoder.dim, n_cameras=len(task["cameras"]), n_subtasks=len(task["subtasks"])
    ).eval()
    stepper = HighLevelStepper(high, cfg["high"], float(cfg["sim"]["camera"]["rate_hz"]))
    runner = LowLevelRunner(tiny_low_policy(cfg, low_variant, action_std=ACTION_STD))
    return HierarchicalPolicy("bihil", runner, stepper, encoder, list(instr), instr, list(task["cameras"]))


def _assert_same_within_float_rounding(alone, alone_cmds, batched, batch_cmds, trials):
    for a, b in zip(alone, batched, strict=True):
        pa, pb = _plain(a), _plain(b)
        assert pb == pa, (pa, pb)
        assert [t["subtask_index"] for t in b.trace] == [t["subtask_index"] for t in a.trace]
        assert [t["memory"] for t in b.trace] == [t["memory"] for t in a.trace]
        np.testing.assert_allclose([t["spr"] for t in b.trace], [t["spr"] for t in a.trace], atol=1e-5)
    for t in trials:
        a, b = alone_cmds[t.seed], batch_cmds[t.seed]
        assert a.shape == b.shape
        np.testing.assert_allclose(b, a, rtol=0, atol=ACTION_ATOL, err_msg=f"trial {t}")
    # The actions moved (so rows of one trial would not pass for another's), and the trials differ.
    first, second = alone_cmds[trials[0].seed], alone_cmds[trials[1].seed]
    n = min(len(first), len(second))
    assert np.ptp(first[:, 0]) > 10 * ACTION_ATOL and np.abs(first[:n] - second[:n]).max() > 10 * ACTION_ATOL


def _spy_low_forward(monkeypatch) -> list[torch.Tensor]:
    """The camera images of every low-level forward, (batch, cameras, 3, H, W) each."""
    from bihil.policy.low_level import LowLevelPolicy

    seen: list[torch.Tensor] = []
    forward = LowLevelPolicy.forward

    def spy(self, images, *args, **kwargs):
        seen.append(images.clone())
        return forward(self, images, *args, **kwargs)

    monkeypatch.setattr(LowLevelPolicy, "forward", spy)
    return seen


def test_a_trained_hierarchy_in_lockstep_matches_one_at_a_time(make_cfg, monkeypatch):
    cfg = make_cfg("task.time_limit_s=2.1")
    trials = _trials(cfg, "bihil", 3)
    alone, alone_cmds, batched, batch_cmds = _both(monkeypatch, cfg, _hierarchy(cfg), trials, 1001)
    assert batched[1].sim_s == pytest.approx(CUT_AT_S) and batched[0].sim_s == pytest.approx(2.1)
    assert [r.n_high_ticks for r in batched] == [3, 1, 3]  # high ticks at 0, 1, 2 s; the cut trial only at 0
    _assert_same_within_float_rounding(alone, alone_cmds, batched, batch_cmds, trials)


def test_the_low_level_is_queried_once_a_chunk_for_the_whole_batch(make_cfg, monkeypatch):
    cfg = make_cfg("task.time_limit_s=1.0")
    trials = _trials(cfg, "bihil", 3)
    batches = _spy_low_forward(monkeypatch)
    _record(monkeypatch, cut_seed=1001)
    run_rollouts(cfg, policy_forks(_hierarchy(cfg), 3), trials)
    horizon = int(cfg["low"]["execute_horizon"])  # low ticks a chunk lasts (100 Hz)
    before, after = round(CUT_AT_S * 100 / horizon), round((1.0 - CUT_AT_S) * 100 / horizon)
    assert [b.shape[0] for b in batches] == [3] * before + [2] * after


def test_a_bimanual_task_runs_in_lockstep(make_cfg, monkeypatch):
    """Pegs: two arm pairs, 14 joints, a 42-value state and action, four cameras. Each world renders in its
    own GL context: the frames a batched forward sees are, row by row, those each trial sees alone."""
    from bihil.eval.policies import HierarchicalPolicy
    from bihil.policy.low_level import LowLevelRunner

    cfg = make_cfg("task=pegs", "task.time_limit_s=0.5")
    low = tiny_low_policy(cfg, "bi_act", action_std=ACTION_STD)
    assert low.spec.state_dim == 42 and len(low.spec.cameras) == 4
    policy = HierarchicalPolicy("bi_act", LowLevelRunner(low), cameras=list(cfg["task"]["cameras"]))
    trials = [TrialSpec("bi_act", "default", i, 2000 + i) for i in range(2)]
    alone_imgs = []
    for t in trials:
        seen = _spy_low_forward(monkeypatch)
        run_rollout(cfg, policy, t)
        alone_imgs.append(torch.cat(seen))
        monkeypatch.undo()
    seen = _spy_low_forward(monkeypatch)
    run_rollouts(cfg, policy_forks(policy, 2), trials)
    monkeypatch.undo()
    batch_imgs = torch.stack(seen)  # (queries, trials, cameras, 3, H, W)
    assert batch_imgs.shape[:3] == (10, 2, 4)  # 50 low ticks, a chunk every 5
    for i in range(2):
        assert torch.equal(batch_imgs[:, i], alone_imgs[i])
    assert not torch.equal(batch_imgs[:, 0], batch_imgs[:, 1])  # two worlds (seeds), two views

    alone, alone_cmds, batched, batch_cmds = _both(monkeypatch, cfg, policy, trials, None)
    for a, b in zip(alone, batched, strict=True):
        assert _plain(b) == _plain(a)
    for t in trials:
        assert batch_cmds[t.seed].shape == (50, 42)
        np.testing.assert_allclose(batch_cmds[t.seed], alone_cmds[t.seed], rtol=0, atol=ACTION_ATOL)


# --- the stages: evaluate's trials and aggregate's rollouts, in batches of eval.lockstep ---


def test_the_evaluate_stage_runs_batches_of_one_variant_and_films_in_lockstep(make_cfg):
    import imageio_ffmpeg

    from bihil.eval.stage import all_trials, eval_dir, run_trial, run_trials, trial_batches

    cfg = make_cfg(
        "task.time_limit_s=1", "eval.trials_per_configuration=3", "eval.variants=[hold,oracle]", "eval.lockstep=4"
    )  # fmt: skip
    batches = trial_batches(cfg, all_trials(cfg))
    assert [[(t.variant, t.configuration, t.trial) for t in b] for b in batches] == [
        [("hold", "left", 0), ("hold", "left", 1), ("hold", "left", 2), ("hold", "right", 0)],
        [("hold", "right", 1), ("hold", "right", 2)],
        [("oracle", "left", 0), ("oracle", "left", 1), ("oracle", "left", 2), ("oracle", "right", 0)],
        [("oracle", "right", 1), ("oracle", "right", 2)],
    ]
    with pytest.raises(ValueError, match="share one variant"):
        run_trials(cfg, [batches[1][0], batches[3][0]])
    # Two hold trials together, the first filmed (trial 0 of each configuration): its video, the other none.
    pair = [batches[0][0], batches[0][1]]
    assert [t.film for t in pair] == [True, False]
    together = run_trials(cfg, pair)
    video = eval_dir(cfg, "hold") / "videos" / "left_000.mp4"
    n_frames, _ = imageio_ffmpeg.count_frames_and_secs(str(video))
    assert together[0]["video"] == str(video) and together[1]["video"] is None
    assert n_frames == pytest.approx(cfg["eval"]["video"]["fps"], abs=1)  # 1 s filmed
    alone = [run_trial(cfg, t) for t in pair]
    untimed = {"wall_s": 0, "policy_s": 0, "render_s": 0, "reset_s": 0, "lockstep": 0}
    for a, b in zip(alone, together, strict=True):
        assert {**a["summary"], **untimed} == {**b["summary"], **untimed}
    assert together[0]["summary"]["lockstep"] == 2


def test_aggregate_rollouts_in_lockstep_keep_the_frames_and_labels_of_one_at_a_time(make_cfg, monkeypatch, tmp_path):
    from bihil.aggregate.rollouts import collect_rollout, collect_rollouts, load_rollout, rollout_batches, round_jobs
    from bihil.eval import stage

    cfg = make_cfg("task.time_limit_s=1.1", "embed.frame_stride=10", "aggregate.rollouts_per_configuration=2",
                   "eval.lockstep=3")  # fmt: skip
    hierarchy = _hierarchy(cfg)
    monkeypatch.setattr(stage, "make_policy", lambda c, v: hierarchy)  # the tiny models, not trained run dirs
    jobs = round_jobs(cfg, "bihil", "bihil", 1)
    assert [len(b) for b in rollout_batches(cfg, jobs)] == [3, 1]
    batch = jobs[:3]
    together = collect_rollouts(cfg, batch, [tmp_path / "lock" / f"{i}.npz" for i in range(3)])
    alone = [collect_rollout(cfg, j, tmp_path / "alone" / f"{i}.npz") for i, j in enumerate(batch)]
    for i in range(3):
        a, b = load_rollout(alone[i]["path"]), load_rollout(together[i]["path"])
        assert b["meta"]["seed"] == batch[i].seed and len(b["t"]) == 11  # frames 0, 10, ..., 100
        for k in ("t", "n_completed", "subtask", "spr", "t_in"):
            np.testing.assert_array_equal(b[k], a[k])
        # The frames are the same; their embeddings come from one encoder call for the batch: float rounding, up to
        # 5.7e-3 where the CPU library picks another convolution kernel for a batch (AMD EPYC, AVX-512, 2026-12-24;
        # 1e-5 on the machine before).
        np.testing.assert_allclose(b["embeddings"], a["embeddings"], rtol=0, atol=2e-2)
    first = load_rollout(together[0]["path"])["embeddings"]
    assert np.abs(first - load_rollout(together[1]["path"])["embeddings"]).max() > 0.2  # two worlds, two views
