"""The select_low stage's choice among training runs of one low-level variant (`low.select`): each run rolled out
in closed loop on trials of a stream of its own, the best kept for the evaluation. What `flows/select_low.py` calls.

    selection_trials(cfg, variant) -> [TrialSpec]        the trials every candidate runs (the same for all)
    candidate_config(cfg, k) -> cfg                       the config whose evaluation loads candidate k
    choose(cfg, variant, results) -> dict                 each candidate's figures and the chosen one
    write_selection(cfg, variant, doc) -> Path            selection.json (what the evaluation reads) + .md

A hierarchical low level runs under the oracle high level (`bihil.variants.selection_system`), so its choice
does not depend on a high level trained beside it; a flat one runs as the system it is. The ranking: whole-task
successes, then the mean number of subtasks completed (with few trials, most candidates succeed in none), then
the lower candidate index."""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from bihil.atomic import atomic_write_text
from bihil.eval.closed_loop import TrialSpec, trial_plan
from bihil.eval.policies import models_layout
from bihil.eval.report import ALL, result_table
from bihil.runs_layout import LOW, RunsLayout
from bihil.seeds import aggregate_seeds, check_unused, select_seed, training_seeds
from bihil.variants import get_system, selection_system


def candidates(cfg: Mapping[str, Any]) -> int:
    return int(cfg["low"]["select"]["candidates"])


def selection_trials(cfg: Mapping[str, Any], variant: str) -> list[TrialSpec]:
    """`low.select.trials_per_configuration` trials of every configuration of the task, on seeds of
    `low.select.seed_stream`; a seed that a recording, an aggregation rollout or an evaluation trial uses is
    refused (the evaluation refuses these in turn: bihil.eval.closed_loop.trial_plan)."""
    system = selection_system(variant)
    confs = list(cfg["task"]["configurations"])
    taken = [
        (training_seeds(cfg), "a recording"), (aggregate_seeds(cfg), "an aggregation rollout"),
        ({t.seed for t in trial_plan(cfg, system)}, "an evaluation trial"),  # the same seeds for every system
    ]  # fmt: skip
    out = []
    for ci, conf in enumerate(confs):
        for k in range(int(cfg["low"]["select"]["trials_per_configuration"])):
            seed = select_seed(cfg, ci, k)
            check_unused(seed, f"select_low: trial {conf}/{k}", taken, "low.select.seed_stream")
            out.append(TrialSpec(system, conf, k, seed))
    return out


def candidate_config(cfg: Mapping[str, Any], candidate: int) -> dict[str, Any]:
    """The config whose evaluation loads training run `candidate` of every low level, filming nothing."""
    ev = {**cfg["eval"], "low_candidate": int(candidate), "video": {**cfg["eval"]["video"], "enabled": False}}
    return {**cfg, "eval": ev}


def _figures(cfg: Mapping[str, Any], summaries: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """One run's trials as the evaluation's table pools them (bihil.eval.report.result_table), and each trial."""
    (variant,) = {s["variant"] for s in summaries}
    row = result_table(summaries, [s["name"] for s in cfg["task"]["subtasks"]]).row(variant, ALL)
    return {
        "trials": row.n_trials,
        "successes": row.successes,
        "mean_completed": round(row.mean_completed, 4),
        "completed_pct": [round(p, 1) for p in row.completed_pct],  # share of trials past subtask 1, 2, ...
        "outcomes": [
            {k: s[k] for k in ("configuration", "trial", "seed", "n_completed", "success", "end")} for s in summaries
        ],
    }


def choose(cfg: Mapping[str, Any], variant: str, results: Mapping[int, Sequence[Mapping[str, Any]]]) -> dict[str, Any]:
    """`results`: candidate -> its trials' summaries (`Rollout.summary()`). Every candidate must have run the same
    trials: a choice between different states would compare the states."""
    if sorted(results) != list(range(candidates(cfg))):
        expected = f"0..{candidates(cfg) - 1}"
        raise ValueError(f"select_low {variant}: results for candidates {sorted(results)}, expected {expected}")
    plans = {k: sorted((s["configuration"], s["trial"], s["seed"]) for s in r) for k, r in results.items()}
    if any(p != plans[0] for p in plans.values()) or not plans[0]:
        raise ValueError(f"select_low {variant}: the candidates did not run the same (non-empty) trials")
    runs = models_layout(cfg, LOW)  # where the runs were read from (`eval.low_runs_dir`, else paths.runs_dir)
    seed = int(cfg["train"]["seed"])
    rows = [
        {"candidate": k, "train_seed": seed + k, "run_dir": str(runs.low_candidate_dir(variant, k)), **_figures(cfg, r)}
        for k, r in sorted(results.items())
    ]
    best = max(rows, key=lambda r: (r["successes"], r["mean_completed"], -r["candidate"]))
    return {
        "variant": variant,
        "system": selection_system(variant),
        "label": get_system(selection_system(variant)).label,
        "seed_stream": int(cfg["low"]["select"]["seed_stream"]),
        "trials_per_configuration": int(cfg["low"]["select"]["trials_per_configuration"]),
        "chosen": best["candidate"],
        "candidates": rows,
    }


def markdown(doc: Mapping[str, Any], subtask_names: Sequence[str]) -> str:
    head = "| candidate | training seed | successes | mean subtasks | " + " | ".join(
        f"#{i + 1}" for i in range(len(subtask_names))
    )
    lines = [
        f"# select_low {doc['variant']}: {doc['label']}, {len(doc['candidates'][0]['outcomes'])} trials each "
        f"(stream {doc['seed_stream']})",
        "",
        f"Chosen: candidate {doc['chosen']}. Subtasks: "
        + ", ".join(f"#{i + 1} {n}" for i, n in enumerate(subtask_names)),
        "",
        head + " |",
        "|" + "---|" * (4 + len(subtask_names)),
    ]
    for r in doc["candidates"]:
        mark = " (chosen)" if r["candidate"] == doc["chosen"] else ""
        pct = " | ".join(f"{p:.0f} %" for p in r["completed_pct"])
        lines.append(
            f"| {r['candidate']}{mark} | {r['train_seed']} | {r['successes']} / {r['trials']} | "
            f"{r['mean_completed']:.2f} | {pct} |"
        )
    return "\n".join(lines) + "\n"


def write_selection(cfg: Mapping[str, Any], variant: str, doc: Mapping[str, Any]) -> Path:
    """selection.json (written last: what the evaluation reads) and selection.md beside it."""
    runs = RunsLayout.from_config(cfg)
    path = runs.selection_path(variant)
    names = [s["name"] for s in cfg["task"]["subtasks"]]
    atomic_write_text(path.with_suffix(".md"), markdown(doc, names))
    atomic_write_text(path, json.dumps(doc, indent=1))
    return path
