"""The evaluate stage: trials of every variant -> per-variant reports in the run tree and MLflow -> the
comparison table read back from MLflow. What `flows/evaluate.py` calls; every function takes the full
plain config.

    trial_batches(cfg, trials) -> [[TrialSpec]]   what one worker runs in lockstep (`eval.lockstep`)
    run_trials(cfg, trials) -> [dict]             trials of one variant in lockstep (worker side; films, plots)
    run_trial(cfg, trial) -> dict                 one trial
    write_variant_report(cfg, variant, results)   report.md / report.csv / outcomes.csv / traces.json
    log_variant_report(cfg, variant, report)      one MLflow run per variant: metrics + artifacts
    comparison_from_mlflow(cfg, variants)         the latest eval run of each variant -> one ResultTable

Files: <runs_dir>/<task>/eval/<variant>/{report.md, report.csv, outcomes.csv, traces.json, videos/, plots/}."""

from __future__ import annotations

import hashlib
import json
import threading
from collections.abc import Mapping, Sequence
from dataclasses import asdict
from pathlib import Path
from typing import Any

from bihil.atomic import atomic_write_text
from bihil.eval.closed_loop import Rollout, TrialSpec, run_rollouts, trial_plan
from bihil.eval.lockstep import lockstep_batches, lockstep_size
from bihil.eval.policies import EvalPolicy, make_policy
from bihil.eval.report import ALL, ResultTable, outcomes_csv, read_outcomes_csv, result_table
from bihil.runs_layout import RunsLayout
from bihil.variants import ORACLE_HIGH, SYSTEMS, get_system

STAGE = "eval"
OUTCOMES_FILE = "outcomes.csv"

# Policies loaded in this process, by (variant, config hash, thread): a worker runs many trials of one
# variant; a policy holds per-trial state, so threads of a thread runner each get their own. The first of each
# list is the loaded one, the rest its forks for trials in lockstep (`policies_for`), which share its models.
_POLICIES: dict[tuple[str, str, int], list[EvalPolicy]] = {}


def eval_dir(cfg: Mapping[str, Any], variant: str | None = None) -> Path:
    return RunsLayout.from_config(cfg).eval_dir(variant)


def _cfg_key(cfg: Mapping[str, Any]) -> str:
    return hashlib.blake2b(json.dumps(cfg, sort_keys=True, default=str).encode(), digest_size=8).hexdigest()


def policies_for(cfg: Mapping[str, Any], variant: str, n: int) -> list[EvalPolicy]:
    """`n` policies of the variant for trials in lockstep: the process's one and forks of it."""
    key = (variant, _cfg_key(cfg), threading.get_ident())
    if key not in _POLICIES:
        _POLICIES[key] = [make_policy(cfg, variant)]
    have = _POLICIES[key]
    have.extend(have[0].fork() for _ in range(n - len(have)))
    return have[:n]


def model_sources(cfg: Mapping[str, Any], variant: str) -> dict[str, str]:
    """Where a system's trained levels are read from ({} for oracle and hold systems): logged with its eval run,
    so runs that read other runs directories (`eval.high_runs_dir` / `eval.low_runs_dir`) say which models."""
    from bihil.eval.policies import high_run_dir, low_ensemble_paths, low_policy_path

    spec = get_system(variant)
    if spec.kind != "trained":
        return {}
    out = {"low_model": str(low_policy_path(cfg, spec.low))}
    if members := low_ensemble_paths(cfg, spec.low):
        out["low_ensemble"] = ",".join(str(m) for m in members)
    if spec.high is not None and spec.high != ORACLE_HIGH:
        out["high_run_dir"] = str(high_run_dir(cfg, spec.high))
    return out


def missing_models(cfg: Mapping[str, Any], variants: Sequence[str]) -> list[str]:
    """The model files the trained variants need that are not there (checked before any trial runs)."""
    from bihil.eval.policies import high_run_dir, low_ensemble_paths, low_policy_path
    from bihil.policy.checkpoints import LAST, checkpoint_dir

    missing = []
    for v in variants:
        spec = get_system(v)
        if spec.kind != "trained":
            continue
        for low in [low_policy_path(cfg, spec.low), *low_ensemble_paths(cfg, spec.low)]:
            if not low.exists():
                missing.append(f"{v}: {low}")
        if spec.high is not None and spec.high != ORACLE_HIGH:
            ckpts = checkpoint_dir(high_run_dir(cfg, spec.high))
            if not any((ckpts / n).exists() for n in (cfg["eval"]["high_checkpoint"], LAST)):
                missing.append(f"{v}: {ckpts}/{cfg['eval']['high_checkpoint']} (or {LAST})")
    return missing


def all_trials(cfg: Mapping[str, Any], variants: Sequence[str] | None = None) -> list[TrialSpec]:
    out = []
    for v in variants or cfg["eval"]["variants"]:
        get_system(v)
        out.extend(trial_plan(cfg, v))
    return out


def trial_batches(cfg: Mapping[str, Any], trials: Sequence[TrialSpec]) -> list[list[TrialSpec]]:
    """The trials cut into what one worker runs in lockstep: `eval.lockstep` trials of one variant at most."""
    return lockstep_batches(trials, lockstep_size(cfg), key=lambda t: t.variant)


def run_trial(cfg: Mapping[str, Any], trial: TrialSpec) -> dict[str, Any]:
    """One trial in this process: its outcome, its high-level trace and, when filmed, the video and plot."""
    return run_trials(cfg, [trial])[0]


def run_trials(cfg: Mapping[str, Any], trials: Sequence[TrialSpec]) -> list[dict[str, Any]]:
    """Trials of one variant in lockstep in this process (`trial_batches` makes them), each as `run_trial`."""
    from bihil.eval.media import VideoWriter

    variants = {t.variant for t in trials}
    if len(variants) != 1:
        raise ValueError(f"eval: trials in lockstep share one variant's policy, got {sorted(variants)}")
    policies = policies_for(cfg, trials[0].variant, len(trials))
    ev = cfg["eval"]
    writers: list[VideoWriter | None] = []
    for t in trials:
        path = eval_dir(cfg, t.variant) / "videos" / f"{_stem(t)}.mp4"
        writers.append(VideoWriter(path, float(ev["video"]["fps"]), int(ev["video"]["quality"])) if t.film else None)
    try:
        rollouts = run_rollouts(cfg, policies, trials, writers)
    except BaseException:
        for w in writers:
            if w is not None:
                w.abort()
        raise
    return [_trial_result(cfg, t, r, w) for t, r, w in zip(trials, rollouts, writers, strict=True)]


def _stem(trial: TrialSpec) -> str:
    return f"{trial.configuration}_{trial.trial:03d}"


def _trial_result(cfg: Mapping[str, Any], trial: TrialSpec, r: Rollout, writer) -> dict[str, Any]:
    from bihil.eval.media import plot_trace

    out = eval_dir(cfg, trial.variant)
    video = writer.close() if writer is not None else None
    plot = None
    if trial.film and r.trace:
        names = [s["name"] for s in cfg["task"]["subtasks"]]
        plot = plot_trace(
            r.trace, names, r.completed_at, float(cfg["sim"]["camera"]["rate_hz"]),
            out / "plots" / f"{_stem(trial)}.png",
            f"{get_system(trial.variant).label}: {trial.configuration} trial {trial.trial} (seed {trial.seed}), "
            f"{r.n_completed}/{r.n_subtasks} subtasks, {r.end}",
        )  # fmt: skip
    return {
        "trial": asdict(trial),
        "summary": r.summary(),
        "trace": r.trace,
        "video": str(video) if video else None,
        "plot": str(plot) if plot else None,
    }


def _order(cfg: Mapping[str, Any], results: Sequence[Mapping[str, Any]]) -> list[Mapping[str, Any]]:
    confs = list(cfg["task"]["configurations"])
    return sorted(results, key=lambda r: (confs.index(r["summary"]["configuration"]), r["summary"]["trial"]))


def labels() -> dict[str, str]:
    return {k: v.label for k, v in SYSTEMS.items()}


def write_variant_report(cfg: Mapping[str, Any], variant: str, results: Sequence[Mapping[str, Any]]) -> dict:
    """Table and raw outcomes of one variant's trials, written into its eval directory."""
    mine = [r for r in _order(cfg, results) if r["summary"]["variant"] == variant]
    if not mine:
        raise ValueError(f"eval: no trial results for variant {variant}")
    names = [s["name"] for s in cfg["task"]["subtasks"]]
    outcomes = [dict(r["summary"]) for r in mine]
    table = result_table(outcomes, names, labels(), configurations=list(cfg["task"]["configurations"]))
    out = eval_dir(cfg, variant)
    title = f"{cfg['task']['name']}: {get_system(variant).label} ({len(outcomes)} trials, profile {cfg['profile']})"
    files = {
        "report.md": table.markdown(title),
        "report.csv": table.csv(),
        OUTCOMES_FILE: outcomes_csv(outcomes),
        "traces.json": json.dumps([{"trial": r["trial"], "trace": r["trace"]} for r in mine], default=float),
    }
    paths = {}
    for name, text in files.items():
        atomic_write_text(out / name, text)
        paths[name] = str(out / name)
    media = [p for r in mine for p in (r.get("video"), r.get("plot")) if p]
    return {"variant": variant, "table": table, "outcomes": outcomes, "files": paths, "media": media}


def log_variant_report(cfg: Mapping[str, Any], variant: str, report: Mapping[str, Any]) -> str:
    """One MLflow run `eval-<variant>` (tags stage=eval, variant) with the table's figures as metrics and
    the report, the outcomes, the video and the plot as artifacts. Returns the run id."""
    import mlflow

    from bihil.tracking import start_run

    table: ResultTable = report["table"]
    tags = {"stage": STAGE, "variant": variant, "profile": cfg.get("profile", "")}
    with start_run(cfg, f"eval-{variant}", tags=tags) as run:
        metrics: dict[str, float] = {}
        for row in table.rows:
            c = row.configuration
            metrics[f"success_pct/{c}"] = row.success_pct
            metrics[f"success_ci_low_pct/{c}"] = row.ci_low_pct
            metrics[f"success_ci_high_pct/{c}"] = row.ci_high_pct
            metrics[f"mean_completed/{c}"] = row.mean_completed
            metrics[f"n_trials/{c}"] = row.n_trials
            for k, v in enumerate(row.completed_pct):
                metrics[f"completed_pct/{c}/{k + 1:02d}"] = v
        outs = report["outcomes"]
        metrics["wall_s_per_trial"] = sum(float(o["wall_s"]) for o in outs) / len(outs)
        metrics["sim_s_per_wall_s"] = sum(float(o["sim_s"]) for o in outs) / max(
            sum(float(o["wall_s"]) - float(o.get("reset_s", 0.0)) for o in outs), 1e-9
        )
        mlflow.log_metrics(metrics)
        mlflow.log_params(model_sources(cfg, variant))
        for path in report["files"].values():
            mlflow.log_artifact(path)
        for path in report["media"]:
            mlflow.log_artifact(path, artifact_path="media")
        return run.info.run_id


def comparison_from_mlflow(cfg: Mapping[str, Any], variants: Sequence[str] | None = None) -> ResultTable:
    """The latest finished eval run of each variant in the task's experiment, their outcomes in one table
    (variants in `variants` order; those never evaluated are left out)."""
    import mlflow

    from bihil.tracking import setup

    exp_id = setup(cfg)
    variants = list(variants or cfg["eval"]["variants"])
    outcomes: list[dict[str, Any]] = []
    for v in variants:
        runs = mlflow.search_runs(
            [exp_id],
            filter_string=f"tags.stage = '{STAGE}' and tags.variant = '{v}' and attributes.status = 'FINISHED'",
            order_by=["attributes.start_time DESC"],
            max_results=1,
            output_format="list",
        )
        if not runs:
            continue
        run_id = runs[0].info.run_id
        path = mlflow.artifacts.download_artifacts(run_id=run_id, artifact_path=OUTCOMES_FILE)
        outcomes.extend(read_outcomes_csv(Path(path).read_text(), f"MLflow run {run_id}: {OUTCOMES_FILE}"))
    names = [s["name"] for s in cfg["task"]["subtasks"]]
    return result_table(outcomes, names, labels(), configurations=list(cfg["task"]["configurations"]))


def write_comparison(cfg: Mapping[str, Any], table: ResultTable) -> dict[str, str]:
    out = eval_dir(cfg)
    title = f"{cfg['task']['name']}: closed-loop comparison (profile {cfg['profile']})"
    atomic_write_text(out / "comparison.md", table.markdown(title))
    atomic_write_text(out / "comparison.csv", table.csv())
    return {"markdown": str(out / "comparison.md"), "csv": str(out / "comparison.csv")}


def success_summary(table: ResultTable) -> dict[str, dict[str, float]]:
    """variant -> pooled success % and interval (what a flow logs in one line per variant)."""
    return {
        r.variant: {"success_pct": r.success_pct, "ci_low_pct": r.ci_low_pct, "ci_high_pct": r.ci_high_pct}
        for r in table.rows
        if r.configuration == ALL
    }
