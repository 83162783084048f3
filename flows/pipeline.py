"""The full pipeline as one Prefect flow, `bihil`, served as the deployment `bihil/full-pipeline`:

    record -> convert -> annotate -> augment -> embed -> train (high, low: every variant)
           -> select_low (every low level; with low.select.candidates > 1)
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
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from prefect import flow

sys.path.insert(0, str(Path(__file__).resolve().parent))  # flows/ is not a package: stage flows are scripts

FLOW_NAME = "bihil"
DEPLOYMENT_NAME = "full-pipeline"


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
    entry = getattr(importlib.import_module(path.stem), stage.spec.entry, None)
    if entry is None:
        raise PipelineError(f"{path}: stage {stage.name!r} calls {stage.spec.entry}(), which the flow file lacks")
    args = (stage.variant,) if stage.variant else ()  # one stage per variant: entry(cfg, variant)
    return lambda cfg: entry(cfg, *args)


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


@dataclass
class PipelineRun:
    """What the stages of one pipeline run share: the config, the forced stages, the file-hash cache (a file
    read by several stages is hashed once), the outcomes so far and the MLflow parent run."""

    cfg: dict[str, Any]
    overrides: list[str]
    log: Any  # the flow run's logger
    force: set[str]
    parent_id: str = ""
    hashes: dict[str, list[Any]] = field(default_factory=dict)
    outcomes: list[Any] = field(default_factory=list)
    t_start: float = field(default_factory=time.perf_counter)

    @property
    def retries(self) -> int:
        return int(self.cfg["pipeline"]["stage_retries"])

    @property
    def workers(self) -> int:
        return int(self.cfg["pipeline"]["train_workers"])

    @property
    def summary_path(self) -> Path:
        from bihil.runs_layout import RunsLayout

        return RunsLayout.from_config(self.cfg).summary_path

    def write_summary(self, status: str) -> dict[str, Any]:
        import json
        from dataclasses import asdict

        from bihil.atomic import atomic_write_text

        doc = {
            "status": status,
            "task": self.cfg["task"]["name"],
            "profile": self.cfg["profile"],
            "overrides": self.overrides,
            "wall_s": round(time.perf_counter() - self.t_start, 3),
            "stages": [asdict(o) for o in self.outcomes],
            "summary_path": str(self.summary_path),
        }
        atomic_write_text(self.summary_path, json.dumps(doc, indent=1, default=str))
        return doc


def _stage_tags(run: PipelineRun, stage, chk) -> dict[str, str]:
    tags = {
        "pipeline.stage": stage.name,
        "pipeline.stage_id": stage.id,
        "pipeline.cached": str(chk.cached).lower(),
        "pipeline.fingerprint": chk.fingerprint.value[:16],
        "pipeline.parent_run_id": run.parent_id,
        "task": run.cfg["task"]["name"],
        "profile": run.cfg["profile"],
    }
    if stage.variant:
        tags.update({"variant": stage.variant, "level": stage.name.removeprefix("train_").removeprefix("select_")})
    if stage.candidate:
        tags["candidate"] = str(stage.candidate)
    return tags


def _check(run: PipelineRun, stage):
    """The stage's cache check, and its outcome line (status ran or cached so far)."""
    from bihil import pipeline as pl

    chk = pl.check(run.cfg, stage, run.force, run.hashes)
    outcome = pl.StageOutcome(
        stage.id, "cached" if chk.cached else "ran", reason=chk.reason,
        fingerprint=chk.fingerprint.value, record=str(pl.record_path(run.cfg, stage)),
    )  # fmt: skip
    return chk, outcome


def _skip_cached(run: PipelineRun, stage, chk, outcome, t0: float) -> None:
    """A cached stage: its own MLflow run says so, with the wall time the recorded run took."""
    import mlflow

    from bihil import tracking

    rec = chk.record or {}
    tags = _stage_tags(run, stage, chk)
    with tracking.start_run(run.cfg, f"stage {stage.id}", tags=tags, log_config=False) as srun:
        outcome.mlflow_run_id = srun.info.run_id
        outcome.report, outcome.wall_s = rec.get("report"), time.perf_counter() - t0
        outcome.extra = {"original_wall_s": rec.get("wall_s"), "finished_at": rec.get("finished_at")}
        run.log.info("stage %s: cached (unchanged; ran %.1f s on %s)", stage.id, rec.get("wall_s", 0.0),
                     rec.get("finished_at", "?"))  # fmt: skip
        mlflow.log_metrics({"wall_s": outcome.wall_s, "original_wall_s": float(rec.get("wall_s", 0.0))})


def _finish(run: PipelineRun, stage, chk, outcome, report: Any, wall_s: float, run_id: str) -> None:
    from bihil import pipeline as pl

    outcome.wall_s, outcome.report = wall_s, report
    pl.write_record(run.cfg, stage, chk.fingerprint, report, wall_s, extra={"mlflow_run_id": run_id}, hashes=run.hashes)
    run.log.info("stage %s: done in %.1f s", stage.id, wall_s)


def _retry_or_fail(run: PipelineRun, stage, outcome, err: BaseException, attempt: int, t0: float) -> bool:
    """The one retry rule (`pipeline.stage_retries`), for stages in this process and in workers alike: True
    to try again; else the outcome is marked failed (the caller raises)."""
    if attempt < run.retries:
        run.log.warning("stage %s: attempt %d failed (%s); retrying", stage.id, attempt + 1, err)
        return True
    outcome.status, outcome.wall_s = "failed", time.perf_counter() - t0
    outcome.reason = f"{type(err).__name__}: {err}"
    run.log.error("stage %s FAILED after %.1f s: %s (re-run the pipeline to retry it; the stages "
                  "before it stay cached)", stage.id, outcome.wall_s, err)  # fmt: skip
    return False


def run_stage(run: PipelineRun, stage) -> None:
    """One stage in this process: skipped when cached, else run (retried as configured) and recorded."""
    import json

    import mlflow

    from bihil import pipeline as pl
    from bihil import tracking

    t0 = time.perf_counter()
    chk, outcome = _check(run, stage)
    if chk.cached:
        _skip_cached(run, stage, chk, outcome, t0)
        run.outcomes.append(outcome)
        return
    tags = _stage_tags(run, stage, chk)
    with tracking.start_run(run.cfg, f"stage {stage.id}", tags=tags, log_config=False) as srun:
        outcome.mlflow_run_id = srun.info.run_id
        run.log.info("stage %s: running (%s)", stage.id, chk.reason)
        note = pl.prepare_run_dir(run.cfg, stage, chk.fingerprint)
        if note:
            run.log.info("stage %s: %s", stage.id, note)
        fn = _stage_callable(stage)
        stage_cfg = pl.variant_config(run.cfg, stage)
        attempt = 0
        while True:
            try:
                report = fn(stage_cfg)
                _check_report(stage, report)
                break
            except Exception as err:
                if _retry_or_fail(run, stage, outcome, err, attempt, t0):
                    attempt += 1
                    continue
                run.outcomes.append(outcome)
                run.write_summary("failed")
                raise
        _finish(run, stage, chk, outcome, report, time.perf_counter() - t0, srun.info.run_id)
        mlflow.log_metric("wall_s", outcome.wall_s)
        mlflow.log_dict(json.loads(json.dumps(report, default=str)), f"{stage.id}.report.json")
        run.outcomes.append(outcome)


def run_training_group(run: PipelineRun, group) -> None:
    """Training stages side by side in `pipeline.train_workers` processes (bihil/stage_workers.py)."""
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
    from multiprocessing import get_context

    from bihil import pipeline as pl
    from bihil.stage_workers import run_training_stage, threads_per_worker

    threads = threads_per_worker(run.cfg, run.workers)
    todo, done = [], {}
    for stage in group:
        t0 = time.perf_counter()
        chk, outcome = _check(run, stage)
        done[stage.id] = outcome
        if chk.cached:
            _skip_cached(run, stage, chk, outcome, t0)
            continue
        note = pl.prepare_run_dir(run.cfg, stage, chk.fingerprint)
        stage_cfg = pl.variant_config(run.cfg, stage)
        stage_cfg["train"] = {**stage_cfg["train"], "num_threads": threads}
        todo.append((stage, chk, stage_cfg, _stage_tags(run, stage, chk), note))
    if todo:
        run.log.info("training %d stage(s) in %d worker processes, %d torch thread(s) each: %s", len(todo),
                     min(run.workers, len(todo)), threads, ", ".join(t[0].id for t in todo))  # fmt: skip
    errors: list[BaseException] = []
    with ProcessPoolExecutor(max_workers=run.workers, mp_context=get_context("spawn")) as pool:
        running = {}

        def submit(item, attempt: int) -> None:
            stage, chk, stage_cfg, tags, note = item
            run.log.info("stage %s: queued for a worker (%s)%s", stage.id, chk.reason, f"; {note}" if note else "")
            fut = pool.submit(run_training_stage, stage.name, stage.variant, stage_cfg, run.parent_id,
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
                    if _retry_or_fail(run, stage, outcome, err, attempt, t0):
                        submit(item, attempt + 1)
                    else:
                        errors.append(err)
                    continue
                outcome.mlflow_run_id = res["mlflow_run_id"]
                # The worker's own wall time: the time queued for a free worker is not the stage's.
                _finish(run, stage, chk, outcome, res["report"], res["wall_s"], res["mlflow_run_id"])
    run.outcomes.extend(done[s.id] for s in group)  # in pipeline order, whichever finished first
    if errors:
        run.write_summary("failed")
        raise errors[0]


def stage_groups(cfg: dict[str, Any], stages) -> list[list[Any]]:
    """The plan in the order it runs: one stage at a time, except consecutive switched-on training stages,
    which run as one group in worker processes when `pipeline.train_workers` > 1."""
    from bihil import pipeline as pl

    workers, switches = int(cfg["pipeline"]["train_workers"]), cfg["pipeline"]["stages"]
    groups: list[list[Any]] = []
    grouping = False  # whether the last group is training stages that run side by side
    for stage in stages:
        trains = workers > 1 and stage.name in pl.TRAINING_STAGE_NAMES and bool(switches[stage.name])
        if trains and grouping:
            groups[-1].append(stage)
        else:
            groups.append([stage])
        grouping = trains
    return groups


def run_stages(cfg: dict[str, Any], overrides: list[str]) -> dict[str, Any]:
    """Run (or skip) every stage in order; returns the per-stage outcomes and where the summary is."""
    import json

    import mlflow
    from prefect import get_run_logger

    from bihil import pipeline as pl
    from bihil import tracking

    pl.clear_code_cache()  # a served process runs many pipelines: re-read the sources each time
    stages = pl.plan(cfg)
    run = PipelineRun(cfg, overrides, get_run_logger(), pl.check_force(cfg, stages))
    with tracking.start_run(cfg, "pipeline", tags=_pipeline_tags(cfg, overrides)) as parent:
        run.parent_id = parent.info.run_id
        mlflow.log_param("overrides", json.dumps(overrides))
        for group in stage_groups(cfg, stages):
            off = pl.switched_off(cfg, group[0])
            if off:
                run.log.info("stage %s: SKIPPED, switched off (%s)", group[0].id, off)
                run.outcomes.append(pl.StageOutcome(group[0].id, "disabled", reason=off))
            elif len(group) > 1:
                run_training_group(run, group)
            else:
                run_stage(run, group[0])
        doc = run.write_summary("completed")
        mlflow.log_metrics({"wall_s": doc["wall_s"], "stages_ran": sum(o.status == "ran" for o in run.outcomes)})
        for o in run.outcomes:
            mlflow.log_metric(f"wall_s.{o.id}", o.wall_s)
        mlflow.log_artifact(str(run.summary_path))
    run.log.info("pipeline %s: %s", cfg["task"]["name"], summary_line(doc))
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
