"""The Prefect task runner a config asks for (`cfg.runner`), shared by every flow that maps work."""

from __future__ import annotations

import functools
import os
import subprocess
from typing import Any

RUNNER_KINDS = ("process", "thread", "sequential", "dask")


def task_runner(cfg: dict[str, Any]):
    """`process`: several cores of this machine; `thread`; `sequential`; `dask`: a Dask cluster through
    prefect-dask (empty `dask_address`: a local cluster started for the flow)."""
    from prefect.task_runners import ProcessPoolTaskRunner, ThreadPoolTaskRunner

    kind, workers = cfg["runner"]["kind"], int(cfg["runner"]["max_workers"])
    if kind == "process":
        from bihil.cli import debugging
        from bihil.interrupt import stopping_here, worker_init

        share_api_server()
        init = (not debugging(), stopping_here())
        return ProcessPoolTaskRunner(max_workers=workers, initializer=worker_init, initargs=init)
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
    server = start_api_server()
    if server is not None:
        os.environ["PREFECT_API_URL"] = server.api_url


def start_api_server():
    """Start this process's temporary Prefect server (None when a server is configured) in a session of its
    own: a terminal's Ctrl-C reaches the whole foreground process group, and a server that died with it
    leaves the stage waiting minutes on API calls (bihil/interrupt.py). Prefect's ephemeral mode uses the
    same singleton, and stops it at exit."""
    from prefect.settings import get_current_settings

    if os.environ.get("PREFECT_API_URL") or get_current_settings().api.url:
        return None
    from prefect.server.api.server import SubprocessASGIServer

    server = SubprocessASGIServer()
    if not server.running:
        popen = subprocess.Popen
        subprocess.Popen = functools.partial(popen, start_new_session=True)  # type: ignore[misc]
        try:  # Prefect builds the server's command line; only how the process starts is changed
            server.start()
        finally:
            subprocess.Popen = popen  # type: ignore[misc]
    return server


def api_server_pid() -> int | None:
    """The pid of this process's temporary Prefect server, if it started one (a signal must spare it)."""
    import sys

    module = sys.modules.get("prefect.server.api.server")
    if module is None:
        return None
    server = module.SubprocessASGIServer._instances.get(None)
    proc = getattr(server, "server_process", None)
    return proc.pid if proc is not None else None
