"""Where the aggregate stage keeps each round: <runs_dir>/<task>/aggregate/<high variant>/round_<r>/

rollouts/<configuration>_<index>.npz   one labelled rollout (bihil.aggregate.rollouts)
high/                                  the round's high-level run dir (checkpoints/, plots/), as train_high's
trained.json                           written last: the round's training finished (its report)"""

from __future__ import annotations

from pathlib import Path

STAGE_DIR = "aggregate"
TRAINED_FILE = "trained.json"


def variant_dir(runs_dir: Path, task: str, variant: str) -> Path:
    return Path(runs_dir) / task / STAGE_DIR / variant


def round_dir(runs_dir: Path, task: str, variant: str, round_index: int) -> Path:
    if round_index < 1:
        raise ValueError(f"aggregate: round {round_index}: rounds count from 1")
    return variant_dir(runs_dir, task, variant) / f"round_{round_index}"


def round_high_dir(runs_dir: Path, task: str, variant: str, round_index: int) -> Path:
    return round_dir(runs_dir, task, variant, round_index) / "high"


def rollout_path(runs_dir: Path, task: str, variant: str, round_index: int, configuration: str, index: int) -> Path:
    return round_dir(runs_dir, task, variant, round_index) / "rollouts" / f"{configuration}_{index:03d}.npz"
