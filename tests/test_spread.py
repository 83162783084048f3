"""bihil/eval/spread.py: success across training runs on the same trials."""

from __future__ import annotations

import pytest

from bihil.eval.report import outcomes_csv, read_outcomes_csv
from bihil.eval.spread import seed_spread


def _rows(successes: list[bool], seeds: list[int] | None = None) -> list[dict]:
    seeds = seeds or list(range(len(successes)))
    rows = [
        {"variant": "bihil", "configuration": "left" if i % 2 else "right", "trial": i // 2, "seed": seed,
         "n_subtasks": 12, "n_completed": 12 if ok else 1, "success": ok}
        for i, (ok, seed) in enumerate(zip(successes, seeds, strict=True))
    ]  # fmt: skip
    return read_outcomes_csv(outcomes_csv(rows))  # through the file format the evaluation writes


def test_per_run_rates_mean_range_and_trial_agreement():
    s = seed_spread({
        "a": _rows([True, True, False, False]),
        "b": _rows([True, False, False, False]),
        "c": _rows([True, False, True, False]),
    })  # fmt: skip
    assert s.successes == {"a": 2, "b": 1, "c": 2}
    assert s.n_trials == 4
    assert s.mean == pytest.approx((0.5 + 0.25 + 0.5) / 3)
    assert (s.low, s.high) == (0.25, 0.5)
    # trial 0 solved by all three, trials 1 and 2 by one run each, trial 3 by none
    assert s.agreement == [1, 2, 0, 1]


def test_runs_on_other_trials_do_not_compare():
    with pytest.raises(ValueError, match="run 'b' was evaluated on other trials"):
        seed_spread({"a": _rows([True, False]), "b": _rows([True, False], seeds=[7, 8])})
    with pytest.raises(ValueError, match="no trials"):
        seed_spread({"a": []})
    with pytest.raises(ValueError, match="no runs"):
        seed_spread({})
