"""Training stages of the pipeline in worker processes, several at once (`pipeline.train_workers`).

Training variants do not depend on each other, and on a few CPU cores two small trainings side by side
(one torch thread each) get more done than one after the other with all threads: the optimiser's
Python overhead and the batch-1-sized ops do not scale with threads. Each worker is a fresh (spawned)
process that runs the stage's plain function (the Prefect flow's `.fn`: the pipeline flow keeps the
Prefect record, the logs and the stage outcome) inside an MLflow run nested under the pipeline's run,
exactly as the stage would in the pipeline's own process."""

from __future__ import annotations

import json
import sys
import time
from collections.abc import Mapping
from typing import Any

from bihil.paths import PROJECT_ROOT
from bihil.pipeline import TRAINING_STAGE_NAMES


def threads_per_worker(cfg: Mapping[str, Any], workers: int) -> int:
    """`train.num_threads` when > 0: the count a training run alone (`flows/train.py`, the aggregate stage's
    rounds) uses too, so a worker trains the same weights as the stage on its own. 0: the cores shared out
    between the workers (at least one each), which depends on the machine and is not what the stage alone
    uses (every core): other weights (bihil.train.loop.resolve_num_threads)."""
    from bihil.train.loop import available_cores, resolve_num_threads

    n = int(cfg["train"]["num_threads"])
    return resolve_num_threads(n) if n > 0 else max(1, available_cores() // max(1, workers))


def run_training_stage(
    name: str,
    variant: str | None,
    cfg: dict[str, Any],
    parent_run_id: str | None,
    run_name: str,
    tags: Mapping[str, str],
) -> dict[str, Any]:
    """In a worker: train one stage's variant; returns its report, the stage's MLflow run id and wall time."""
    import mlflow

    from bihil import tracking

    if name not in TRAINING_STAGE_NAMES:
        raise ValueError(f"stage workers run training stages {TRAINING_STAGE_NAMES}, not {name!r}")
    flows_dir = str(PROJECT_ROOT / "flows")
    if flows_dir not in sys.path:  # flows/ is not a package: its stage flows are scripts
        sys.path.insert(0, flows_dir)
    import train  # flows/train.py

    t0 = time.perf_counter()
    tracking.setup(cfg)
    with mlflow.start_run(run_name=run_name, parent_run_id=parent_run_id, tags=dict(tags)) as run:
        fn = train.train_high_flow.fn if name == "train_high" else train.train_low_flow.fn
        report = fn(cfg, variant)
        wall_s = time.perf_counter() - t0
        mlflow.log_metric("wall_s", wall_s)
        mlflow.log_dict(json.loads(json.dumps(report, default=str)), f"{run_name.removeprefix('stage ')}.report.json")
    return {"report": report, "mlflow_run_id": run.info.run_id, "wall_s": wall_s}
