"""The root structured config: Hydra validates every composed config against it, so an unknown key or a
value of the wrong type is refused with a message naming it."""

from __future__ import annotations

from dataclasses import dataclass, field

from bihil.config.aggregate import AggregateConfig
from bihil.config.convert import ConvertConfig
from bihil.config.data import DataConfig
from bihil.config.embed import EmbedConfig
from bihil.config.eval import EvalConfig
from bihil.config.high import HighLevelConfig
from bihil.config.low import LowLevelConfig
from bihil.config.pipeline import PipelineConfig
from bihil.config.runtime import MlflowConfig, PathsConfig, RunnerConfig
from bihil.config.sim import SimConfig, TaskConfig
from bihil.config.train import TrainConfig


@dataclass
class Config:
    profile: str = "quick"  # the name of the profile file that set the sizes (test | quick | paper)
    seed: int = 0  # base seed: every random choice derives from it
    n_episodes: int = 6  # demonstrations to record (alternating configurations)
    task: TaskConfig = field(default_factory=TaskConfig)
    sim: SimConfig = field(default_factory=SimConfig)
    convert: ConvertConfig = field(default_factory=ConvertConfig)
    data: DataConfig = field(default_factory=DataConfig)
    embed: EmbedConfig = field(default_factory=EmbedConfig)
    high: HighLevelConfig = field(default_factory=HighLevelConfig)
    low: LowLevelConfig = field(default_factory=LowLevelConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    aggregate: AggregateConfig = field(default_factory=AggregateConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)
    paths: PathsConfig = field(default_factory=PathsConfig)
    runner: RunnerConfig = field(default_factory=RunnerConfig)
    mlflow: MlflowConfig = field(default_factory=MlflowConfig)
    pipeline: PipelineConfig = field(default_factory=PipelineConfig)
