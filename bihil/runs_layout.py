"""Where the trained models, the aggregation rounds, the evaluation and the pipeline's summary live, as
`bihil.data.layout.DatasetLayout` is for the dataset: every stage reads these paths here (from `paths.runs_dir`).

    <runs_dir>/<task>/high/<variant>/                      train_high's run dir (checkpoints/, plots/)
    <runs_dir>/<task>/low/<variant>/                       train_low's run dir (checkpoints/, policy.pt)
    <runs_dir>/<task>/low/<variant>.candidate<k>/          training run k > 0 of the variant (low.select.candidates)
    <runs_dir>/<task>/select/<variant>/selection.json      which run select_low chose, each run's trials
    <runs_dir>/<task>/aggregate/<variant>/round_<r>/       one aggregation round:
        rollouts/<configuration>_<index>.npz                   a labelled rollout (bihil.aggregate.rollouts)
        high/                                                  the round's high-level run dir, as train_high's
        trained.json                                           written last: the round's training finished
    <runs_dir>/<task>/eval/[<variant>/]                    the comparison; each system's report (bihil.eval.stage)
    <runs_dir>/<task>/pipeline/latest.json                 the last pipeline run's summary"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from bihil.paths import resolve

HIGH, LOW, AGGREGATE, EVAL, PIPELINE, SELECT = "high", "low", "aggregate", "eval", "pipeline", "select"
TRAINED_FILE = "trained.json"
SELECTION_FILE = "selection.json"
CANDIDATE_SUFFIX = ".candidate"
SUMMARY_FILE = "latest.json"


@dataclass(frozen=True)
class RunsLayout:
    runs_dir: Path
    task: str

    @classmethod
    def from_config(cls, cfg: Mapping[str, Any]) -> RunsLayout:
        return cls(resolve(cfg["paths"]["runs_dir"]), str(cfg["task"]["name"]))

    @property
    def task_dir(self) -> Path:
        return self.runs_dir / self.task

    def train_dir(self, level: str, variant: str) -> Path:
        """A training stage's run dir; `level` is "high" or "low"."""
        if level not in (HIGH, LOW):
            raise ValueError(f"runs layout: level {level!r} is not {HIGH!r} or {LOW!r}")
        return self.task_dir / level / variant

    def low_candidate_dir(self, variant: str, candidate: int) -> Path:
        """Training run `candidate` of a low-level variant: 0 is train_dir(LOW, variant) itself."""
        if candidate < 0:
            raise ValueError(f"runs layout: low-level candidate {candidate}: candidates count from 0")
        return self.train_dir(LOW, variant if candidate == 0 else f"{variant}{CANDIDATE_SUFFIX}{candidate}")

    def select_dir(self, variant: str) -> Path:
        return self.task_dir / SELECT / variant

    def selection_path(self, variant: str) -> Path:
        return self.select_dir(variant) / SELECTION_FILE

    def aggregate_dir(self, variant: str) -> Path:
        return self.task_dir / AGGREGATE / variant

    def round_dir(self, variant: str, round_index: int) -> Path:
        if round_index < 1:
            raise ValueError(f"aggregate: round {round_index}: rounds count from 1")
        return self.aggregate_dir(variant) / f"round_{round_index}"

    def round_high_dir(self, variant: str, round_index: int) -> Path:
        return self.round_dir(variant, round_index) / HIGH

    def rollout_path(self, variant: str, round_index: int, configuration: str, index: int) -> Path:
        return self.round_dir(variant, round_index) / "rollouts" / f"{configuration}_{index:03d}.npz"

    def eval_dir(self, variant: str | None = None) -> Path:
        return self.task_dir / EVAL / variant if variant else self.task_dir / EVAL

    @property
    def summary_path(self) -> Path:
        return self.task_dir / PIPELINE / SUMMARY_FILE
