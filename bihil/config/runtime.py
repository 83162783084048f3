"""Config of where things go and how work is spread: paths, task runner, MLflow."""

from __future__ import annotations

from dataclasses import dataclass

# Config keys that say how a run is shown, resumed or served, never what it computes: left out of the stage
# fingerprints (bihil/pipeline.py) and of the MLflow params (bihil/tracking.py), one list for both.
# `train.resume`: a stage that runs again continues its checkpoint or starts over, to the same weights
# (training is deterministic, tests/test_train_loop.py); as a fingerprint key `train.resume=false` retrained
# every stage. `pipeline.server`: bihil.serve moves a second pipeline to the next free port, and a training
# resumed behind it is still the same run.
NEUTRAL_KEYS = ("train.progress", "train.resume", "pipeline.server")


@dataclass
class PathsConfig:
    raw_dir: str = "data/raw"  # relative paths: under the directory the command is run from (bihil/paths.py)
    processed_dir: str = "data/processed"
    runs_dir: str = "runs"  # checkpoints, reports


@dataclass
class RunnerConfig:
    """How mapped work (episodes, rollouts) is spread. `process`: one machine, several cores;
    `dask`: a Dask cluster through prefect-dask (address empty = a local cluster); `thread`; `sequential`."""

    kind: str = "process"
    max_workers: int = 2
    dask_address: str = ""
    # After Ctrl-C / SIGTERM a stage unwinds (temporaries removed) and stops; one still running this long
    # after is killed with its workers (bihil/interrupt.py). A killed write leaves only a temporary. Measured
    # 2026-12-16 on the 2-core machine at load 9-20 (test profile): a training stopped 0.8 s after SIGTERM and
    # 3.0 s after Ctrl-C, a recording 1.8 s, a conversion with process workers 5-6 s.
    stop_grace_s: float = 5.0


@dataclass
class MlflowConfig:
    tracking_uri: str = ""  # empty: sqlite database under the project root (absolute URI)
    experiment_prefix: str = "bihil"
