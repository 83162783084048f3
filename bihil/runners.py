"""The Prefect task runner a config asks for (`cfg.runner`), shared by every flow that maps work."""

from __future__ import annotations

import os
from typing import Any

RUNNER_KINDS = ("process", "thread", "sequential", "dask")


def task_runner(cfg: dict[str, Any]):
    """`process`: several cores of this machine; `thread`; `sequential`; `dask`: a Dask cluster through
    prefect-dask (empty `dask_address`: a local cluster started for the flow)."""
    from prefect.task_runners import ProcessPoolTaskRunner, ThreadPoolTaskRunner

    kind, workers = cfg["runner"]["kind"], int(cfg["runner"]["max_workers"])
    if kind == "process":
        share_api_server()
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


def share_api_server() -> None:
    """With no Prefect server configured, each worker process of a process pool would start a temporary
    server of its own (tens of seconds each on a loaded machine). Start this process's temporary server
    now (the same singleton Prefect's ephemeral mode uses) and point the workers at it."""
    from prefect.settings import get_current_settings

    if os.environ.get("PREFECT_API_URL") or get_current_settings().api.url:
        return
    from prefect.server.api.server import SubprocessASGIServer

    server = SubprocessASGIServer()
    server.start()
    os.environ["PREFECT_API_URL"] = server.api_url
