"""The select_low stage as a Prefect flow: every training run of one low-level variant (`low.select.candidates`)
in closed loop on the same trials of `low.select.seed_stream`, the best one written down for the evaluation.

    .venv/bin/python flows/select_low.py task=cups low.select.candidates=2         every low level eval.variants needs
    .venv/bin/python flows/select_low.py task=cups low.select.candidates=2 low.variant=bihil   one

Trials map over the task runner as the evaluate stage's (`runner.kind`, `eval.lockstep`); the work is in
`bihil.eval.selection`. Writes <runs_dir>/<task>/select/<variant>/selection.json (+ selection.md); one MLflow run
per variant, `select-<variant>`, with each candidate's figures."""

from __future__ import annotations

import sys
from typing import Any

from prefect import flow, task, unmapped


@task(name="select-trials")
def select_trials_task(cfg: dict[str, Any], trials) -> list[dict[str, Any]]:
    from bihil.eval.stage import run_trials

    return [r["summary"] for r in run_trials(cfg, trials)]


def _log(cfg: dict[str, Any], variant: str, doc: dict[str, Any], path) -> str:
    import mlflow

    from bihil.tracking import start_run

    tags = {"stage": "select_low", "variant": variant, "profile": cfg.get("profile", "")}
    with start_run(cfg, f"select-{variant}", tags=tags, log_config=False) as run:
        mlflow.log_params({"chosen": doc["chosen"], "system": doc["system"], "seed_stream": doc["seed_stream"]})
        for r in doc["candidates"]:
            k = r["candidate"]
            mlflow.log_metrics({f"successes/{k}": r["successes"], f"mean_completed/{k}": r["mean_completed"]})
        mlflow.log_artifact(str(path))
        mlflow.log_artifact(str(path.with_suffix(".md")))
        return run.info.run_id


@flow(name="bihil-select-low")
def select_low_flow(cfg: dict[str, Any], variant: str | None = None) -> dict[str, Any]:
    """One low-level variant's training runs rolled out and ranked (None: `low.variant`)."""
    from prefect import get_run_logger

    from bihil.eval.selection import candidate_config, candidates, choose, selection_trials, write_selection
    from bihil.eval.stage import missing_models, trial_batches
    from bihil.variants import selection_system

    log = get_run_logger()
    variant = variant or str(cfg["low"]["variant"])
    n = candidates(cfg)
    if n < 2:
        raise ValueError(f"select_low {variant}: low.select.candidates={n}: nothing to choose between (at least 2)")
    system = selection_system(variant)
    trials = selection_trials(cfg, variant)
    cfgs = [candidate_config(cfg, k) for k in range(n)]
    missing = [m for c in cfgs for m in missing_models(c, [system])]
    if missing:
        raise FileNotFoundError(
            f"select_low {variant}: training runs missing (run train_low first):\n  " + "\n  ".join(missing)
        )
    futures = {k: select_trials_task.map(cfg=unmapped(c), trials=trial_batches(c, trials)) for k, c in enumerate(cfgs)}
    results = {k: [s for fut in futs for s in fut.result()] for k, futs in futures.items()}
    doc = choose(cfg, variant, results)
    path = write_selection(cfg, variant, doc)
    for r in doc["candidates"]:
        log.info("select_low %s: candidate %d (training seed %d): %d / %d successes, %.2f subtasks on average%s",
                 variant, r["candidate"], r["train_seed"], r["successes"], r["trials"], r["mean_completed"],
                 " (chosen)" if r["candidate"] == doc["chosen"] else "")  # fmt: skip
    keep = ("candidate", "successes", "mean_completed", "completed_pct")
    return {
        "variant": variant, "chosen": doc["chosen"], "selection": str(path),
        "mlflow_run_id": _log(cfg, variant, doc, path),
        "candidates": [{k: r[k] for k in keep} for r in doc["candidates"]],
    }  # fmt: skip


def select_low_stage(cfg: dict[str, Any], variant: str) -> dict[str, Any]:
    """The pipeline's entry: one variant, trials on the configured task runner."""
    from bihil.runners import task_runner

    return select_low_flow.with_options(task_runner=task_runner(cfg))(cfg, variant)


def run(cfg: dict[str, Any]) -> list[dict[str, Any]]:
    """Every low level the systems in `eval.variants` need, or `low.variant` when given on the command line."""
    from bihil.variants import training_variants

    _, low = training_variants(cfg["eval"]["variants"])
    return [select_low_stage(cfg, v) for v in low]


def print_report(results: list[dict[str, Any]]) -> int:
    for r in results:
        figs = ", ".join(f"{c['candidate']}: {c['successes']} / {c['mean_completed']:.2f}" for c in r["candidates"])
        print(f"low/{r['variant']}: chose candidate {r['chosen']} (successes / mean subtasks: {figs})")
        print(f"  -> {r['selection']}")
    return 0


if __name__ == "__main__":
    from bihil.cli import stage_main

    args = sys.argv[1:]
    if any(a.startswith("low.variant=") for a in args):
        stage_main(lambda cfg: [select_low_stage(cfg, str(cfg["low"]["variant"]))], print_report, args)
    else:
        stage_main(run, print_report, args)
