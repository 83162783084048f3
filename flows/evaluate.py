"""The evaluate stage as a Prefect flow: closed-loop trials of every variant -> reports -> comparison.

    .venv/bin/python flows/evaluate.py task=balls                          every variant in eval.variants
    .venv/bin/python flows/evaluate.py task=balls 'eval.variants=[oracle]' one variant
    .venv/bin/python flows/evaluate.py compare task=balls                  only print the table from MLflow
    .venv/bin/python flows/evaluate.py replay 'eval.variants=[bihil]'      open loop along the demonstrations

Trials of all variants map over the task runner the config names (`runner.kind`, default: processes
on this machine's cores); each task is one call into `bihil.eval.stage.run_trials`: `eval.lockstep` trials
of one variant stepped together in that worker, one batched model forward a tick. Each variant's report
goes to its own MLflow run; the comparison table is then read back from MLflow (the latest run of each
variant, so variants evaluated at different times compare too)."""

from __future__ import annotations

import sys
from typing import Any

from prefect import flow, task, unmapped


@task(name="eval-trials")
def eval_trials_task(cfg: dict[str, Any], trials) -> list[dict[str, Any]]:
    from bihil.eval.stage import run_trials

    return run_trials(cfg, trials)


@task(name="eval-report")
def eval_report_task(cfg: dict[str, Any], variant: str, results: list[dict[str, Any]]) -> dict[str, Any]:
    from bihil.eval.report import ALL
    from bihil.eval.stage import log_variant_report, write_variant_report

    report = write_variant_report(cfg, variant, results)
    run_id = log_variant_report(cfg, variant, report)
    pooled = report["table"].row(variant, ALL)
    return {
        "variant": variant,
        "run_id": run_id,
        "files": report["files"],
        "media": report["media"],
        "success_pct": pooled.success_pct,
        "ci": (pooled.ci_low_pct, pooled.ci_high_pct),
        "n_trials": pooled.n_trials,
    }


@flow(name="bihil-evaluate")
def evaluate_flow(cfg: dict[str, Any]) -> dict[str, Any]:
    from prefect import get_run_logger

    from bihil.eval.stage import all_trials, comparison_from_mlflow, missing_models, trial_batches, write_comparison

    log = get_run_logger()
    variants = list(cfg["eval"]["variants"])
    missing = missing_models(cfg, variants)
    if missing:  # fail before hours of trials, naming every model that is not trained yet
        raise FileNotFoundError("eval: trained models missing (run the train stages first):\n  " + "\n  ".join(missing))
    batches = trial_batches(cfg, all_trials(cfg, variants))
    futures = eval_trials_task.map(cfg=unmapped(cfg), trials=batches)
    results = []
    for fut in futures:  # in order, so progress shows as batches finish
        for res in fut.result():
            results.append(res)
            s = res["summary"]
            log.info(
                "%s %s trial %d (seed %d): %d/%d subtasks, %s after %.1f s (%.1f s wall)",
                s["variant"], s["configuration"], s["trial"], s["seed"], s["n_completed"], s["n_subtasks"],
                s["end"], s["sim_s"], s["wall_s"],
            )  # fmt: skip
    reports = []
    for v in variants:
        rep = eval_report_task(cfg, v, [r for r in results if r["summary"]["variant"] == v])
        log.info("%s: success %.0f%% (95%% CI %.0f-%.0f) of %d", v, rep["success_pct"], *rep["ci"], rep["n_trials"])
        reports.append(rep)
    table = comparison_from_mlflow(cfg, variants)
    files = write_comparison(cfg, table)
    return {"reports": reports, "comparison": table.markdown(), "comparison_files": files}


def run(cfg: dict[str, Any]) -> dict[str, Any]:
    from bihil.runners import task_runner

    return evaluate_flow.with_options(task_runner=task_runner(cfg))(cfg)


def compare(cfg: dict[str, Any]) -> str:
    from bihil.eval.stage import comparison_from_mlflow, write_comparison

    table = comparison_from_mlflow(cfg)
    if not table.rows:
        raise SystemExit(f"no eval runs of {cfg['eval']['variants']} for task {cfg['task']['name']} in MLflow")
    write_comparison(cfg, table)
    return table.markdown(f"{cfg['task']['name']}: closed-loop comparison")


def replay(cfg: dict[str, Any]) -> str:
    """Every trained system of `eval.variants`, open loop along the first trial's demonstration of every
    configuration (bihil/eval/replay_check.py): how far its actions and commands are from the operator's."""
    import json

    from bihil.eval.replay_check import replay_check
    from bihil.variants import get_system

    lines = []
    for v in cfg["eval"]["variants"]:
        if get_system(v).kind != "trained":
            continue
        for conf in cfg["eval"]["configurations"] or cfg["task"]["configurations"]:
            lines.append(json.dumps(replay_check(cfg, v, conf).summary()))
    return "\n".join(lines)


if __name__ == "__main__":
    from bihil.cli import stage_main  # overrides composed once; `-m` sweeps through Hydra's multirun

    args = sys.argv[1:]
    if args and args[0] == "compare":
        stage_main(compare, print, args[1:])
    elif args and args[0] == "replay":
        stage_main(replay, print, args[1:])
    else:
        stage_main(run, lambda out: print(out["comparison"]), args)
