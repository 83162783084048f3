"""Success across training runs evaluated on the same trials: how much of a table is the draw of one training.

Each run is one variant's outcomes (`report.read_outcomes_csv`) over the same trial plan (same configurations,
trial indices and seeds); a mismatch is an error naming the run, since runs on other trials do not compare."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any


@dataclass(frozen=True)
class Spread:
    successes: dict[str, int]  # per run
    n_trials: int
    # agreement[k]: how many trials exactly k of the runs succeed in (k = 0 .. len(runs))
    agreement: list[int]

    @property
    def rates(self) -> dict[str, float]:
        return {name: s / self.n_trials for name, s in self.successes.items()}

    @property
    def mean(self) -> float:
        return sum(self.rates.values()) / len(self.rates)

    @property
    def low(self) -> float:
        return min(self.rates.values())

    @property
    def high(self) -> float:
        return max(self.rates.values())


def _key(row: Mapping[str, Any]) -> tuple[str, int, str]:
    return (str(row["configuration"]), int(row["trial"]), str(row.get("seed", "")))


def seed_spread(runs: Mapping[str, Sequence[Mapping[str, Any]]]) -> Spread:
    """Per run its successes; across runs, per trial how many runs succeed in it."""
    if not runs:
        raise ValueError("seed spread: no runs given")
    plans = {name: {_key(r): bool(r["success"]) for r in rows} for name, rows in runs.items()}
    first, plan = next(iter(plans.items()))
    if not plan:
        raise ValueError(f"seed spread: run {first!r} has no trials")
    for name, other in plans.items():
        if other.keys() != plan.keys():
            extra, missing = sorted(other.keys() - plan.keys()), sorted(plan.keys() - other.keys())
            raise ValueError(
                f"seed spread: run {name!r} was evaluated on other trials than {first!r} "
                f"(only in {name!r}: {extra[:3]}, missing: {missing[:3]}); evaluate both on the same stream and count"
            )
    agreement = [0] * (len(plans) + 1)
    for key in plan:
        agreement[sum(p[key] for p in plans.values())] += 1
    return Spread({name: sum(p.values()) for name, p in plans.items()}, len(plan), agreement)
