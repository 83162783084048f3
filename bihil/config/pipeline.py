"""Config of the full pipeline (`flows/pipeline.py`, deployment `bihil/full-pipeline`) and of the local
Prefect server that serves it (`python -m bihil.serve`)."""

from __future__ import annotations

from dataclasses import dataclass, field

# The stages in pipeline order. Training stages expand to one stage per variant (`train_high.<variant>`;
# `train_low.<variant>.candidate<k>` for the further training runs of low.select.candidates), `select_low` to one
# per low-level variant, `aggregate` to one per trained high-level variant.
STAGE_NAMES = (
    "record", "convert", "annotate", "augment", "embed",
    "train_high", "train_low", "select_low", "aggregate", "evaluate",
)  # fmt: skip


@dataclass
class StageSwitches:
    """Which stages the pipeline runs. A stage switched off is skipped with a log line saying so; a stage
    switched on whose flow file does not exist fails with the file's name."""

    record: bool = True
    convert: bool = True
    annotate: bool = True
    augment: bool = True
    embed: bool = True
    train_high: bool = True
    train_low: bool = True
    select_low: bool = True  # runs only with low.select.candidates > 1
    aggregate: bool = True  # runs only with aggregate.rounds > 0
    evaluate: bool = True


@dataclass
class ServerConfig:
    """The local Prefect server `python -m bihil.serve` starts (and stops) around a pipeline run."""

    host: str = "127.0.0.1"
    port: int = 4200
    home: str = ".prefect"  # PREFECT_HOME (profiles, the SQLite database); relative: to the project root
    database: str = "prefect.db"  # the server's SQLite file, inside `home`
    startup_timeout_s: float = 180.0  # the server's first start runs its migrations (slow on a loaded machine)
    deployment_timeout_s: float = 120.0  # until the served deployment shows up in the API
    poll_s: float = 2.0  # how often the runner looks for scheduled runs and we look at the server
    stop_timeout_s: float = 30.0  # after SIGINT / SIGTERM, before SIGKILL


@dataclass
class PipelineConfig:
    stages: StageSwitches = field(default_factory=StageSwitches)
    cache: bool = True  # skip a stage whose fingerprint (config it reads + inputs + code) is unchanged
    force: list[str] = field(default_factory=list)  # stages to rerun anyway, e.g. [embed, train_low]
    stage_retries: int = 0  # extra tries of a failing stage within one pipeline run
    # Training stages (every high- and low-level variant) run this many at a time, each in a process of its
    # own with train.num_threads threads (0: the cores shared out). 1: one after the other, in this process.
    train_workers: int = 1
    # Stage records (fingerprint, output digest, report) live beside each stage's outputs in this folder.
    record_dir: str = ".stages"
    server: ServerConfig = field(default_factory=ServerConfig)
