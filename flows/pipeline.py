"""The full pipeline as one Prefect flow, `bihil`, served as the deployment `bihil/full-pipeline`:

    record -> convert -> annotate -> augment -> embed -> train (high, low: every variant)
           -> aggregate (every trained high level; with aggregate.rounds > 0) -> evaluate

    bash scripts/pipeline.sh [overrides]                   the served path (local server, deployment run)
    .venv/bin/python flows/pipeline.py task=balls ...      the flow directly (a temporary Prefect server)
    .venv/bin/python flows/pipeline.py --serve             serve the deployment (needs PREFECT_API_URL)
    prefect deployment run bihil/full-pipeline -p 'overrides=["task=balls"]'

The flow takes Hydra overrides (a list of strings), composes them once and hands plain dicts to the stage
flows (subflows). Each stage is skipped when its fingerprint and outputs are unchanged (bihil/pipeline.py);
a stage switched off in `pipeline.stages` is skipped with a log line. MLflow: a parent run `pipeline` in
the task's experiment, one nested run per stage (the stages' own runs nest below it)."""

from __future__ import annotations

import sys
import time
from pathlib import Path
from typing import Any

from prefect import flow

sys.path.insert(0, str(Path(__file__).resolve().parent))  # flows/ is not a package: stage flows are scripts

FLOW_NAME = "bihil"
DEPLOYMENT_NAME = "full-pipeline"
SUMMARY_NAME = "latest.json"


def _stage_callable(stage) -> Any:
    """The function that runs a stage on a plain config; a missing flow file is an error that names it."""
    import importlib

    from bihil.paths import PROJECT_ROOT
    from bihil.pipeline import PipelineError

    path = PROJECT_ROOT / stage.spec.flow_file
    if not path.is_file():
        raise PipelineError(
            f"{path}: stage {stage.name!r} is switched on (pipeline.stages.{stage.name}=true) but its flow "
            f"file does not exist; switch it off or add the flow"
        )
    mod = importlib.import_module(path.stem)
    if stage.name == "train_high":
        return lambda cfg: mod.train_high_flow(cfg, stage.variant)
    if stage.name == "train_low":
        return lambda cfg: mod.train_low_flow(cfg, stage.variant)
    if stage.name == "aggregate":
        return lambda cfg: mod.run(cfg, stage.variant)[0]
    if stage.name in ("annotate", "augment", "embed"):
        return getattr(mod, f"{stage.name}_flow")
    return mod.run  # record, convert, evaluate: the flow with the config's task runner


def _check_report(stage, report: Any) -> None:
    """Stages that report per-item failures instead of raising: a partial result is a failed stage."""
    from bihil.pipeline import PipelineError

    if stage.name == "convert" and report.get("failed"):
        names = ", ".join(f"{k}: {v}" for k, v in report["failed"].items())
        raise PipelineError(f"convert: {len(report['failed'])} recording(s) failed to convert: {names}")


def _pipeline_tags(cfg: dict[str, Any], overrides: list[str]) -> dict[str, str]:
    from prefect.runtime import deployment, flow_run

    return {
        "pipeline": "true",
        "task": cfg["task"]["name"],
        "profile": cfg["profile"],
        "overrides": " ".join(overrides) or "(none)",
        "prefect.flow_run_id": str(flow_run.id or ""),
        "prefect.flow_run_name": str(flow_run.name or ""),
        "prefect.deployment": str(deployment.name or ""),
    }


def run_stages(cfg: dict[str, Any], overrides: list[str]) -> dict[str, Any]:
    """Run (or skip) every stage in order; returns the per-stage outcomes and where the summary is."""
    import json
    from dataclasses import asdict

    import mlflow
    from prefect import get_run_logger

    from bihil import pipeline as pl
    from bihil import tracking
    from bihil.atomic import atomic_write_text
    from bihil.paths import resolve

    log = get_run_logger()
    pl.clear_code_cache()  # a served process runs many pipelines: re-read the sources each time
    stages = pl.plan(cfg)
    force = pl.check_force(cfg, stages)
    switches = cfg["pipeline"]["stages"]
    retries = int(cfg["pipeline"]["stage_retries"])
    hashes: dict[str, list[Any]] = {}
    outcomes: list[pl.StageOutcome] = []
    summary_path = resolve(cfg["paths"]["runs_dir"]) / cfg["task"]["name"] / "pipeline" / SUMMARY_NAME
    t_start = time.perf_counter()

    def write_summary(status: str) -> dict[str, Any]:
        doc = {
            "status": status,
            "task": cfg["task"]["name"],
            "profile": cfg["profile"],
            "overrides": overrides,
            "wall_s": round(time.perf_counter() - t_start, 3),
            "stages": [asdict(o) for o in outcomes],
            "summary_path": str(summary_path),
        }
        atomic_write_text(summary_path, json.dumps(doc, indent=1, default=str))
        return doc

    def stage_tags(stage, chk, parent_id: str) -> dict[str, str]:
        tags = {
            "pipeline.stage": stage.name,
            "pipeline.stage_id": stage.id,
            "pipeline.cached": str(chk.cached).lower(),
            "pipeline.fingerprint": chk.fingerprint.value[:16],
            "pipeline.parent_run_id": parent_id,
            "task": cfg["task"]["name"],
            "profile": cfg["profile"],
        }
        if stage.variant:
            tags.update({"variant": stage.variant, "level": stage.name.removeprefix("train_")})
        return tags

    def new_outcome(stage, chk) -> pl.StageOutcome:
        return pl.StageOutcome(
            stage.id, "cached" if chk.cached else "ran", reason=chk.reason,
            fingerprint=chk.fingerprint.value, record=str(pl.record_path(cfg, stage)),
        )  # fmt: skip

    def skip_cached(stage, chk, outcome: pl.StageOutcome, t0: float) -> None:
        rec = chk.record or {}
        outcome.report, outcome.wall_s = rec.get("report"), time.perf_counter() - t0
        outcome.extra = {"original_wall_s": rec.get("wall_s"), "finished_at": rec.get("finished_at")}
        log.info("stage %s: cached (unchanged; ran %.1f s on %s)", stage.id, rec.get("wall_s", 0.0),
                 rec.get("finished_at", "?"))  # fmt: skip
        mlflow.log_metrics({"wall_s": outcome.wall_s, "original_wall_s": float(rec.get("wall_s", 0.0))})

    def finish(stage, chk, outcome: pl.StageOutcome, report: Any, wall_s: float, run_id: str) -> None:
        outcome.wall_s, outcome.report = wall_s, report
        pl.write_record(
            cfg, stage, chk.fingerprint, report, wall_s, extra={"mlflow_run_id": run_id}, hashes=hashes
        )  # fmt: skip
        log.info("stage %s: done in %.1f s", stage.id, wall_s)

    def fail(stage, outcome: pl.StageOutcome, err: BaseException, t0: float) -> None:
        outcome.status, outcome.wall_s = "failed", time.perf_counter() - t0
        outcome.reason = f"{type(err).__name__}: {err}"
        log.error("stage %s FAILED after %.1f s: %s (re-run the pipeline to retry it; the stages "
                  "before it stay cached)", stage.id, outcome.wall_s, err)  # fmt: skip

    def run_one(stage, parent_id: str) -> None:
        t0 = time.perf_counter()
        chk = pl.check(cfg, stage, force, hashes)
        outcome = new_outcome(stage, chk)
        with tracking.start_run(
            cfg, f"stage {stage.id}", tags=stage_tags(stage, chk, parent_id), log_config=False
        ) as srun:
            outcome.mlflow_run_id = srun.info.run_id
            if chk.cached:
                skip_cached(stage, chk, outcome, t0)
                outcomes.append(outcome)
                return
            log.info("stage %s: running (%s)", stage.id, chk.reason)
            note = pl.prepare_run_dir(cfg, stage, chk.fingerprint)
            if note:
                log.info("stage %s: %s", stage.id, note)
            run = _stage_callable(stage)
            stage_cfg = pl.variant_config(cfg, stage)
            for attempt in range(retries + 1):
                try:
                    report = run(stage_cfg)
                    _check_report(stage, report)
                    break
                except Exception as err:
                    if attempt < retries:
                        log.warning("stage %s: attempt %d failed (%s); retrying", stage.id, attempt + 1, err)
                        continue
                    fail(stage, outcome, err, t0)
                    outcomes.append(outcome)
                    write_summary("failed")
                    raise
            finish(stage, chk, outcome, report, time.perf_counter() - t0, srun.info.run_id)
            mlflow.log_metric("wall_s", outcome.wall_s)
            mlflow.log_dict(json.loads(json.dumps(report, default=str)), f"{stage.id}.report.json")
            outcomes.append(outcome)

    def run_training_group(group, parent_id: str) -> None:
        """Training stages side by side in `pipeline.train_workers` processes (bihil/stage_workers.py)."""
        from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
        from multiprocessing import get_context

        from bihil.stage_workers import run_training_stage, threads_per_worker

        threads = threads_per_worker(cfg, workers)
        todo, done = [], {}
        for stage in group:
            t0 = time.perf_counter()
            chk = pl.check(cfg, stage, force, hashes)
            outcome = new_outcome(stage, chk)
            done[stage.id] = outcome
            if chk.cached:
                with tracking.start_run(cfg, f"stage {stage.id}", tags=stage_tags(stage, chk, parent_id),
                                        log_config=False) as srun:  # fmt: skip
                    outcome.mlflow_run_id = srun.info.run_id
                    skip_cached(stage, chk, outcome, t0)
                continue
            note = pl.prepare_run_dir(cfg, stage, chk.fingerprint)
            stage_cfg = pl.variant_config(cfg, stage)
            stage_cfg["train"] = {**stage_cfg["train"], "num_threads": threads}
            todo.append((stage, chk, stage_cfg, stage_tags(stage, chk, parent_id), note))
        if todo:
            log.info("training %d stage(s) in %d worker processes, %d torch thread(s) each: %s", len(todo),
                     min(workers, len(todo)), threads, ", ".join(t[0].id for t in todo))  # fmt: skip
        errors: list[BaseException] = []
        with ProcessPoolExecutor(max_workers=workers, mp_context=get_context("spawn")) as pool:
            running = {}

            def submit(item, attempt: int) -> None:
                stage, chk, stage_cfg, tags, note = item
                log.info("stage %s: queued for a worker (%s)%s", stage.id, chk.reason, f"; {note}" if note else "")
                fut = pool.submit(run_training_stage, stage.name, stage.variant, stage_cfg, parent_id,
                                  f"stage {stage.id}", tags)  # fmt: skip
                running[fut] = (item, attempt, time.perf_counter())

            for item in todo:
                submit(item, 0)
            while running:
                finished, _ = wait(running, return_when=FIRST_COMPLETED)
                for fut in finished:
                    item, attempt, t0 = running.pop(fut)
                    stage, chk = item[0], item[1]
                    outcome = done[stage.id]
                    try:
                        res = fut.result()
                    except Exception as err:
                        if attempt < retries:
                            log.warning("stage %s: attempt %d failed (%s); retrying", stage.id, attempt + 1, err)
                            submit(item, attempt + 1)
                            continue
                        fail(stage, outcome, err, t0)
                        errors.append(err)
                        continue
                    outcome.mlflow_run_id = res["mlflow_run_id"]
                    # The worker's own wall time: the time queued for a free worker is not the stage's.
                    finish(stage, chk, outcome, res["report"], res["wall_s"], res["mlflow_run_id"])
        outcomes.extend(done[s.id] for s in group)  # in pipeline order, whichever finished first
        if errors:
            write_summary("failed")
            raise errors[0]

    workers = int(cfg["pipeline"]["train_workers"])
    with tracking.start_run(cfg, "pipeline", tags=_pipeline_tags(cfg, overrides)) as parent:
        mlflow.log_param("overrides", json.dumps(overrides))
        i = 0
        while i < len(stages):
            stage = stages[i]
            off = pl.switched_off(cfg, stage)
            if off:
                log.info("stage %s: SKIPPED, switched off (%s)", stage.id, off)
                outcomes.append(pl.StageOutcome(stage.id, "disabled", reason=off))
                i += 1
                continue
            group = []
            while workers > 1 and i + len(group) < len(stages):
                nxt = stages[i + len(group)]
                if nxt.name not in pl.TRAINING_STAGE_NAMES or not switches[nxt.name]:
                    break
                group.append(nxt)
            if len(group) > 1:
                run_training_group(group, parent.info.run_id)
                i += len(group)
                continue
            run_one(stage, parent.info.run_id)
            i += 1
        doc = write_summary("completed")
        mlflow.log_metrics({"wall_s": doc["wall_s"], "stages_ran": sum(o.status == "ran" for o in outcomes)})
        for o in outcomes:
            mlflow.log_metric(f"wall_s.{o.id}", o.wall_s)
        mlflow.log_artifact(str(summary_path))
    log.info("pipeline %s: %s", cfg["task"]["name"], summary_line(doc))
    return doc


def summary_line(doc: dict[str, Any]) -> str:
    counts: dict[str, int] = {}
    for s in doc["stages"]:
        counts[s["status"]] = counts.get(s["status"], 0) + 1
    parts = ", ".join(f"{n} {k}" for k, n in counts.items())
    return f"{doc['status']} in {doc['wall_s']:.1f} s ({parts}) -> {doc['summary_path']}"


@flow(name=FLOW_NAME)
def bihil(overrides: list[str] | None = None) -> dict[str, Any]:
    """The whole pipeline for one task: `overrides` are Hydra overrides (`["task=balls", "profile=quick"]`)."""
    from bihil.config import compose_config, to_dict

    overrides = list(overrides or [])
    return run_stages(to_dict(compose_config(overrides)), overrides)


# The same flow for an already composed config: what each job of a Hydra sweep (`-m`) runs.
bihil_config = flow(name=FLOW_NAME)(run_stages)


def sweep_job(cfg: dict[str, Any]) -> dict[str, Any]:
    """One job of `flows/pipeline.py -m ...`: the flow on the job's config, its overrides as the record."""
    from hydra.core.hydra_config import HydraConfig

    return bihil_config(cfg, list(HydraConfig.get().overrides.task))


def print_summary(doc: dict[str, Any]) -> int:
    from rich.console import Console
    from rich.table import Table

    table = Table(title=f"pipeline {doc['task']} ({doc['profile']})")
    for col in ("stage", "status", "wall s", "why"):
        table.add_column(col)
    for s in doc["stages"]:
        table.add_row(s["id"], s["status"], f"{s['wall_s']:.1f}", s["reason"])
    Console().print(table)
    print(summary_line(doc))
    return 0 if doc["status"] == "completed" else 1


def serve() -> None:
    """Serve the deployment `bihil/full-pipeline` until interrupted (`python -m bihil.serve` runs this)."""
    # No schedules: nothing to pause when the server stops, and a later `serve` finds it as it left it.
    bihil.serve(
        name=DEPLOYMENT_NAME,
        description="record -> ... -> evaluate for one task; parameter `overrides`: Hydra overrides",
        pause_on_shutdown=False,
    )


if __name__ == "__main__":
    if sys.argv[1:] == ["--serve"]:
        serve()
    else:
        from bihil.cli import run_hydra_app, wants_hydra_app

        args = sys.argv[1:]
        if wants_hydra_app(args):  # a sweep: Hydra's app composes each job's config once
            sys.exit(run_hydra_app(sweep_job, args, print_summary))
        sys.exit(print_summary(bihil(args)))
