"""MLflow helpers: one absolute tracking URI, one experiment per task, runs that log the whole config.

MLflow 3 defaults to a *relative* sqlite file in the cwd, so two stages started from different
directories would write to different databases; everything here resolves the URI from the config."""

from __future__ import annotations

import contextlib
import json
import os
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

import mlflow
from mlflow.exceptions import MlflowException

from bihil.atomic import folder_lock
from bihil.config.runtime import NEUTRAL_KEYS
from bihil.paths import resolve

DEFAULT_DB_NAME = "mlflow.db"
ARTIFACT_DIR = "mlartifacts"  # beside a sqlite store: the artifacts of its experiments
RUN_ID_FILE = "mlflow_run_id"  # written into a run directory so a resumed training continues its run
MAX_PARAM_CHARS = 6000  # MLflow's limit on a param value


def is_main_process() -> bool:
    """Whether this process tracks (and writes shared files): rank 0 under torchrun, or a single process."""
    import torch.distributed as dist

    if dist.is_available() and dist.is_initialized():
        return dist.get_rank() == 0
    return int(os.environ.get("RANK", "0")) == 0


def _mlflow_section(cfg: Mapping[str, Any]) -> Mapping[str, Any]:
    try:
        return cfg["mlflow"]
    except (KeyError, TypeError) as err:
        raise KeyError("config has no `mlflow` section (bihil/config/runtime.py: MlflowConfig)") from err


def tracking_uri(cfg: Mapping[str, Any]) -> str:
    """`mlflow.tracking_uri` as given, or `sqlite:///<run dir>/mlflow.db` (absolute) when empty.
    A relative sqlite path in the config is taken relative to the directory the command is run from."""
    uri = str(_mlflow_section(cfg).get("tracking_uri", "") or "")
    if not uri:
        return f"sqlite:///{resolve(DEFAULT_DB_NAME).resolve()}"
    prefix = "sqlite:///"
    if uri.startswith(prefix) and not uri[len(prefix) :].startswith("/"):
        return f"{prefix}{resolve(uri[len(prefix) :])}"
    return uri


def experiment_name(cfg: Mapping[str, Any], task: str | None = None) -> str:
    """`<experiment_prefix>-<task>`: every stage and variant of one task lands in one experiment."""
    task = task or cfg["task"]["name"]
    return f"{_mlflow_section(cfg)['experiment_prefix']}-{task}"


def setup(cfg: Mapping[str, Any], task: str | None = None) -> str:
    """Point MLflow at the config's store and experiment; returns the experiment id."""
    uri = tracking_uri(cfg)
    mlflow.set_tracking_uri(uri)
    name = experiment_name(cfg, task)
    root = artifact_root(uri)
    if root is None:
        return mlflow.set_experiment(name).experiment_id
    # The first touch of a new sqlite file creates MLflow's tables; two processes doing it at once (two trainings
    # started together on one store) lose with "table ... already exists". One at a time, under a lock beside it.
    with folder_lock(root.parent, "mlflow-setup"):
        if mlflow.get_experiment_by_name(name) is None:
            # MLflow would put a new experiment's artifacts under ./mlruns of whatever the cwd is: keep them
            # beside the database instead, so one store is one folder.
            with contextlib.suppress(MlflowException):  # another process created it first
                mlflow.create_experiment(name, artifact_location=(root / name).as_uri())
        return mlflow.set_experiment(name).experiment_id


def artifact_root(uri: str) -> Path | None:
    """`<folder of the sqlite file>/mlartifacts` for a sqlite store; None for a server (it has its own)."""
    prefix = "sqlite:///"
    return Path(uri[len(prefix) :]).parent / ARTIFACT_DIR if uri.startswith(prefix) else None


def flatten(tree: Mapping[str, Any], prefix: str = "") -> dict[str, str]:
    """Nested config -> {"low.hidden_dim": "512", ...}; lists become JSON (MLflow params are strings)."""
    out: dict[str, str] = {}
    for key, value in tree.items():
        name = f"{prefix}{key}"
        if isinstance(value, Mapping):
            out.update(flatten(value, f"{name}."))
            continue
        text = json.dumps(value) if isinstance(value, list | tuple) else str(value)
        if len(text) > MAX_PARAM_CHARS:
            text = text[: MAX_PARAM_CHARS - 3] + "..."
        out[name] = text
    return out


def log_params(params: Mapping[str, Any]) -> None:
    """Log params; a changed value on a resumed run is an error that names the param."""
    neutral = tuple(k + "." for k in NEUTRAL_KEYS)
    flat = {k: v for k, v in flatten(params).items() if k not in NEUTRAL_KEYS and not k.startswith(neutral)}
    try:
        mlflow.log_params(flat)
    except MlflowException as err:
        raise MlflowException(
            f"MLflow refused params for run {mlflow.active_run().info.run_id}: a resumed run was given a "
            f"config that differs from the one it started with ({err.message}). Start a fresh run "
            "directory or set train.resume=false."
        ) from err


@contextlib.contextmanager
def start_run(
    cfg: Mapping[str, Any],
    run_name: str,
    *,
    task: str | None = None,
    tags: Mapping[str, Any] | None = None,
    nested: bool = False,
    run_dir: str | Path | None = None,
    log_config: bool = True,
) -> Iterator[mlflow.ActiveRun | None]:
    """A run in the task's experiment with the flattened config as params and `tags` (e.g. the variant).

    It opens under the active run when there is one (a pipeline's parent run), whatever `nested` says;
    `nested=True` states that intent where no parent is active yet. With `run_dir`, the run id is
    stored there and a later call with the same directory (a resumed training, `train.resume`) continues
    that run instead of starting another. Under torchrun only rank 0 tracks: other ranks get None."""
    if not is_main_process():
        yield None
        return
    setup(cfg, task)
    run_id = None
    id_file = Path(run_dir) / RUN_ID_FILE if run_dir is not None else None
    resume = bool(cfg.get("train", {}).get("resume", True))
    if id_file is not None and id_file.exists() and resume:
        run_id = id_file.read_text().strip() or None
    with mlflow.start_run(
        run_id=run_id, run_name=None if run_id else run_name, nested=nested or mlflow.active_run() is not None
    ) as run:
        if id_file is not None:
            id_file.parent.mkdir(parents=True, exist_ok=True)
            id_file.write_text(run.info.run_id)
        if tags:
            mlflow.set_tags({k: str(v) for k, v in tags.items()})
        if log_config:
            log_params(dict(cfg))
        yield run
