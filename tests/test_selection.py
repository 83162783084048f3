"""Choosing among a low level's training runs in closed loop (`low.select`, bihil/eval/selection.py): which system
a variant is rolled out as, the ranking, the trials' seeds kept apart from the evaluation's, and which run the
evaluation then loads (the choice, an explicit candidate, or a clear error). The stage end to end on the pipeline's
low level: tests/test_pipeline.py."""

from __future__ import annotations

import json

import pytest

from bihil.eval.selection import choose, markdown, selection_trials, write_selection
from bihil.runs_layout import RunsLayout
from bihil.variants import LOW_VARIANTS, get_system, selection_system


def test_every_low_variant_is_chosen_as_itself_under_the_oracle_high_level_or_alone():
    assert {v: selection_system(v) for v in LOW_VARIANTS} == {
        "bihil": "oracle_high_bihil", "command_only": "oracle_high_command",
        "bi_act": "bi_act", "bi_act_no_force": "bi_act_no_force",
    }  # fmt: skip
    for v in LOW_VARIANTS:
        assert get_system(selection_system(v)).low == v
    with pytest.raises(ValueError, match="unknown variant 'nope'"):
        selection_system("nope")


def _summary(conf, trial, seed, done, success=False, n_sub=12):
    end = "success" if success else "time_limit"
    return {"variant": "oracle_high_bihil", "configuration": conf, "trial": trial, "seed": seed,
            "n_completed": done, "n_subtasks": n_sub, "success": success, "end": end}  # fmt: skip


def test_the_ranking_is_successes_then_subtasks_then_the_first_run(make_cfg):
    cfg = make_cfg("low.select.candidates=3")
    plan = [("left", 0, 11), ("right", 0, 12)]

    def runs(*done_success):
        return [_summary(c, t, s, d, ok) for (c, t, s), (d, ok) in zip(plan, done_success, strict=True)]

    # 1: more subtasks on average but no success; 2: one success -> 2
    doc = choose(cfg, "bihil", {0: runs((1, False), (1, False)), 1: runs((11, False), (11, False)),
                                2: runs((12, True), (0, False))})  # fmt: skip
    assert doc["chosen"] == 2 and [c["train_seed"] for c in doc["candidates"]] == [0, 1, 2]
    assert doc["candidates"][1]["mean_completed"] == 11.0 and doc["candidates"][1]["completed_pct"][10] == 100.0
    assert doc["candidates"][2]["completed_pct"][0] == 50.0 and doc["system"] == "oracle_high_bihil"
    # no success anywhere: the most subtasks; a tie: the first run
    assert choose(cfg, "bihil", {0: runs((2, False), (2, False)), 1: runs((3, False), (2, False)),
                                 2: runs((1, False), (1, False))})["chosen"] == 1  # fmt: skip
    elsewhere = make_cfg("low.select.candidates=3", "eval.low_runs_dir=/elsewhere/runs")
    rows = choose(elsewhere, "bihil", {k: runs((1, False), (1, False)) for k in range(3)})["candidates"]
    assert rows[2]["run_dir"] == f"/elsewhere/runs/{cfg['task']['name']}/low/bihil.candidate2"  # where they were read
    same = runs((2, False), (2, False))
    assert choose(cfg, "bihil", {0: same, 1: same, 2: same})["chosen"] == 0
    names = [s["name"] for s in cfg["task"]["subtasks"]]
    assert "| 0 (chosen) | 0 | 0 / 2 | 2.00 |" in markdown(choose(cfg, "bihil", {0: same, 1: same, 2: same}), names)


def test_candidates_on_different_trials_or_missing_ones_are_refused(make_cfg):
    cfg = make_cfg("low.select.candidates=2")
    a = [_summary("left", 0, 11, 1)]
    with pytest.raises(ValueError, match="did not run the same"):
        choose(cfg, "bihil", {0: a, 1: [_summary("left", 0, 99, 1)]})
    with pytest.raises(ValueError, match=r"candidates \[0\], expected 0..1"):
        choose(cfg, "bihil", {0: a})


def test_the_choices_trials_never_share_a_seed_with_the_evaluation_or_the_recordings(make_cfg):
    from bihil.eval.closed_loop import trial_plan
    from bihil.seeds import training_seeds

    cfg = make_cfg("low.select.candidates=2", "low.select.trials_per_configuration=4")
    trials = selection_trials(cfg, "bihil")
    assert len(trials) == 4 * len(cfg["task"]["configurations"]) and {t.variant for t in trials} == {
        "oracle_high_bihil"
    }
    seeds = {t.seed for t in trials}
    assert len(seeds) == len(trials)
    assert not seeds & {t.seed for t in trial_plan(cfg, "bihil")} and not seeds & training_seeds(cfg)
    assert selection_trials(cfg, "bi_act")[0].seed == trials[0].seed  # every variant on the same states
    # One stream for both: each side refuses, naming the key that moves it.
    clash = make_cfg("low.select.candidates=2", f"low.select.seed_stream={cfg['eval']['seed_stream']}")
    with pytest.raises(ValueError, match="a select_low trial .*change eval.seed_stream"):
        trial_plan(clash, "bihil")
    # With one training run there is no choice, and its stream takes nothing from the evaluation.
    one = make_cfg(f"low.select.seed_stream={cfg['eval']['seed_stream']}")
    assert trial_plan(one, "bihil")


def test_the_evaluation_loads_the_chosen_run_a_named_one_or_says_what_is_missing(make_cfg):
    from bihil.eval.policies import low_policy_path

    cfg = make_cfg("low.select.candidates=2")
    runs = RunsLayout.from_config(cfg)
    one = make_cfg()
    assert low_policy_path(one, "bihil") == runs.train_dir("low", "bihil") / "policy.pt"  # no choice: as before
    with pytest.raises(FileNotFoundError, match=r"select/bihil/selection.json: no choice .*select_low"):
        low_policy_path(cfg, "bihil")
    doc = choose(cfg, "bihil", {0: [_summary("left", 0, 11, 0)], 1: [_summary("left", 0, 11, 3)]})
    path = write_selection(cfg, "bihil", doc)
    assert path == runs.selection_path("bihil") and path.with_suffix(".md").is_file()
    assert json.loads(path.read_text())["chosen"] == 1
    assert low_policy_path(cfg, "bihil") == runs.low_candidate_dir("bihil", 1) / "policy.pt"
    assert str(runs.low_candidate_dir("bihil", 1)).endswith("low/bihil.candidate1")
    assert low_policy_path(make_cfg("low.select.candidates=2", "eval.low_candidate=0"), "bihil") == (
        runs.train_dir("low", "bihil") / "policy.pt"
    )
    path.write_text("{not json")
    with pytest.raises(ValueError, match=r"selection.json: not a select_low result"):
        low_policy_path(cfg, "bihil")


def test_a_further_training_run_trains_with_the_next_seed_into_its_own_dir(make_cfg):
    from bihil.pipeline import SPECS, Stage, variant_config
    from bihil.train.low_level import default_run_dir

    cfg = make_cfg("low.select.candidates=2")
    stage = Stage(SPECS["train_low"], "bihil", 1)
    run_cfg = variant_config(cfg, stage)
    assert stage.id == "train_low.bihil.candidate1" and run_cfg["low"]["candidate"] == 1
    assert default_run_dir(run_cfg, "bihil") == RunsLayout.from_config(cfg).low_candidate_dir("bihil", 1)
    assert default_run_dir(cfg, "bihil") == RunsLayout.from_config(cfg).train_dir("low", "bihil")
    with pytest.raises(ValueError, match="candidates count from 0"):
        RunsLayout.from_config(cfg).low_candidate_dir("bihil", -1)
