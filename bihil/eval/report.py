"""The paper's result tables from trial outcomes: per variant and configuration, the share of trials that
completed at least subtask #k (the furthest subtask a trial reached, counted up to it), and the success
rate with a Wilson score interval.

    wilson_interval(successes, n, confidence)      -> (low, high)
    result_table(outcomes, subtask_names, labels)  -> ResultTable (rows per variant x configuration)
    ResultTable.markdown() / .csv() / .rows

An outcome is a `Rollout.summary()` dict: `variant`, `configuration`, `n_completed`, `n_subtasks`, `success`."""

from __future__ import annotations

import csv
import io
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from statistics import NormalDist
from typing import Any

ALL = "all"  # the configuration label of a variant's pooled row


def wilson_interval(successes: int, n: int, confidence: float = 0.95) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion (no continuity correction)."""
    if n <= 0:
        raise ValueError(f"wilson_interval: n = {n} trials, needs at least one")
    if not 0 <= successes <= n:
        raise ValueError(f"wilson_interval: {successes} successes out of {n} trials")
    if not 0 < confidence < 1:
        raise ValueError(f"wilson_interval: confidence {confidence} must lie in (0, 1)")
    z = NormalDist().inv_cdf(0.5 + confidence / 2)
    p = successes / n
    denom = 1 + z * z / n
    center = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    # Clamp the rounding at the ends (0/n and n/n have an exact bound of 0 / 1).
    return max(0.0, center - half), min(1.0, center + half)


@dataclass
class TableRow:
    variant: str
    label: str
    configuration: str  # a configuration, or ALL (pooled)
    n_trials: int
    completed_pct: list[float]  # per subtask k: % of trials with at least k + 1 subtasks completed
    successes: int
    success_pct: float
    ci_low_pct: float
    ci_high_pct: float
    mean_completed: float


@dataclass
class ResultTable:
    subtasks: list[str]
    confidence: float
    rows: list[TableRow] = field(default_factory=list)

    def variants(self) -> list[str]:
        return list(dict.fromkeys(r.variant for r in self.rows))

    def row(self, variant: str, configuration: str) -> TableRow:
        for r in self.rows:
            if r.variant == variant and r.configuration == configuration:
                return r
        raise KeyError(f"result table: no row for variant {variant!r}, configuration {configuration!r}")

    def markdown(self, title: str = "") -> str:
        """As the paper: completed % per subtask and configuration; success (with its interval) per
        configuration and pooled over the variant's configurations."""
        n = len(self.subtasks)
        ci = f"{round(self.confidence * 100):d}% CI"
        head = ["Model", "Type", *[f"#{k + 1}" for k in range(n)], "Success %", ci, "Trials"]
        lines = [f"### {title}", ""] if title else []
        lines += ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
        shown: set[str] = set()
        for r in self.rows:
            cells = ["" if r.variant in shown else r.label, r.configuration.capitalize()]  # label once per variant
            shown.add(r.variant)
            cells += [f"{v:.0f}" for v in r.completed_pct]
            success = f"**{r.success_pct:.0f}**" if r.configuration == ALL else f"{r.success_pct:.0f}"
            cells += [success, f"{r.ci_low_pct:.0f}-{r.ci_high_pct:.0f}", str(r.n_trials)]
            lines.append("| " + " | ".join(cells) + " |")
        lines += ["", "Subtasks: " + ", ".join(f"#{k + 1} {s}" for k, s in enumerate(self.subtasks)), ""]
        return "\n".join(lines)

    def csv(self) -> str:
        buf = io.StringIO()
        w = csv.writer(buf, lineterminator="\n")
        n = len(self.subtasks)
        w.writerow(
            ["variant", "label", "configuration", "n_trials", *[f"completed_{k + 1:02d}" for k in range(n)]]
            + ["successes", "success_pct", "ci_low_pct", "ci_high_pct", "mean_completed"]
        )
        for r in self.rows:
            w.writerow(
                [r.variant, r.label, r.configuration, r.n_trials, *[f"{v:.2f}" for v in r.completed_pct]]
                + [r.successes, f"{r.success_pct:.2f}", f"{r.ci_low_pct:.2f}", f"{r.ci_high_pct:.2f}"]
                + [f"{r.mean_completed:.3f}"]
            )
        return buf.getvalue()


def _row(
    variant: str, label: str, configuration: str, group: Sequence[Mapping[str, Any]], n_sub: int, conf: float
) -> TableRow:
    n = len(group)
    reached = [int(o["n_completed"]) for o in group]
    wins = sum(bool(o["success"]) for o in group)
    lo, hi = wilson_interval(wins, n, conf)
    return TableRow(
        variant=variant,
        label=label,
        configuration=configuration,
        n_trials=n,
        completed_pct=[100.0 * sum(r >= k + 1 for r in reached) / n for k in range(n_sub)],
        successes=wins,
        success_pct=100.0 * wins / n,
        ci_low_pct=100.0 * lo,
        ci_high_pct=100.0 * hi,
        mean_completed=sum(reached) / n,
    )


def result_table(
    outcomes: Sequence[Mapping[str, Any]],
    subtask_names: Sequence[str],
    labels: Mapping[str, str] | None = None,
    confidence: float = 0.95,
    configurations: Sequence[str] | None = None,
) -> ResultTable:
    """Rows per variant (in first-seen order) and configuration (`configurations` order, else first seen),
    then the variant's pooled row. A success must have completed every subtask (checked: a report of
    inconsistent outcomes would lie)."""
    n_sub = len(subtask_names)
    table = ResultTable(list(subtask_names), confidence)
    if not outcomes:
        return table
    for o in outcomes:
        if int(o["n_subtasks"]) != n_sub:
            raise ValueError(f"report: outcome of {o['variant']} has {o['n_subtasks']} subtasks, expected {n_sub}")
        if bool(o["success"]) and int(o["n_completed"]) != n_sub:
            raise ValueError(
                f"report: {o['variant']} {o['configuration']} trial {o.get('trial')} counts as a success with "
                f"{o['n_completed']}/{n_sub} subtasks"
            )
    variants = list(dict.fromkeys(o["variant"] for o in outcomes))
    confs = list(configurations or dict.fromkeys(o["configuration"] for o in outcomes))
    for v in variants:
        mine = [o for o in outcomes if o["variant"] == v]
        label = (labels or {}).get(v, v)
        for c in confs:
            group = [o for o in mine if o["configuration"] == c]
            if group:
                table.rows.append(_row(v, label, c, group, n_sub, confidence))
        table.rows.append(_row(v, label, ALL, mine, n_sub, confidence))
    return table


def outcomes_csv(outcomes: Sequence[Mapping[str, Any]]) -> str:
    """One row per trial (the raw outcomes the table is computed from)."""
    if not outcomes:
        return ""
    keys = list(dict.fromkeys(k for o in outcomes for k in o))
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=keys, lineterminator="\n")
    w.writeheader()
    for o in outcomes:
        w.writerow(o)
    return buf.getvalue()


def read_outcomes_csv(text: str, where: str = "outcomes.csv") -> list[dict[str, Any]]:
    """`outcomes_csv` back to outcome dicts (typed where the table needs it)."""
    rows = list(csv.DictReader(io.StringIO(text)))
    need = ("variant", "configuration", "n_completed", "n_subtasks", "success")
    out = []
    for i, r in enumerate(rows):
        missing = [k for k in need if k not in r]
        if missing:
            raise ValueError(f"{where}: row {i + 2} lacks columns {missing}")
        r = dict(r)
        r["n_completed"], r["n_subtasks"] = int(r["n_completed"]), int(r["n_subtasks"])
        if r["success"] not in ("True", "False"):
            raise ValueError(f"{where}: row {i + 2}: success {r['success']!r} is not True / False")
        r["success"] = r["success"] == "True"
        out.append(r)
    return out
