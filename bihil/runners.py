"""The Prefect task runner a config asks for (`cfg.runner`), shared by every flow that maps work."""

from __future__ import annotations

from typing import Any

RUNNER_KINDS = ("process", "thread", "sequential", "dask")


def task_runner(cfg: dict[str, Any]):
    """`process`: several cores of this machine; `thread`; `sequential`; `dask`: a Dask cluster through
    prefect-dask (empty `dask_address`: a local cluster started for the flow)."""
    from prefect.task_runners import ProcessPoolTaskRunner, ThreadPoolTaskRunner

    kind, workers = cfg["runner"]["kind"], int(cfg["runner"]["max_workers"])
    if kind == "process":
        return ProcessPoolTaskRunner(max_workers=workers)
    if kind == "thread":
        return ThreadPoolTaskRunner(max_workers=workers)
    if kind == "sequential":
        return ThreadPoolTaskRunner(max_workers=1)
    if kind == "dask":
        from prefect_dask import DaskTaskRunner

        address = cfg["runner"]["dask_address"]
        if address:
            return DaskTaskRunner(address=address)
        return DaskTaskRunner(cluster_kwargs={"n_workers": workers, "threads_per_worker": 1})
    raise ValueError(f"runner.kind {kind!r}: expected one of {RUNNER_KINDS}")
