"""Config of annotation import, labels, DABI, the train/validation split and the LeRobot export."""

from __future__ import annotations

from dataclasses import dataclass, field


@dataclass
class AnnotateConfig:
    """Import of subtask-boundary annotations (`bihil/data/annotations.py`)."""

    # Files to import, globs relative to data/raw/<task>/ (or absolute): CSV (`*.csv`) or a Label Studio
    # JSON export (`*.json`). The scripted operator writes `<episode_id>.annotations.csv` beside each
    # recording.
    sources: list[str] = field(default_factory=lambda: ["*.annotations.csv"])
    # Gaps and overlaps between consecutive segments up to this are an annotator's click precision, not an
    # error (two camera frames at 100 Hz).
    boundary_tolerance_s: float = 0.02
    # A segment may end this far past the episode's duration (the last frame's time rounds up).
    range_tolerance_s: float = 0.02
    # Unannotated time allowed before the first and after the last segment (labelled as the first subtask
    # at SPR 0 / the last at SPR 1).
    max_edge_gap_s: float = 2.0
    # Every episode must carry every subtask of the task's vocabulary, in order; false: a prefix is enough.
    # An episode that episodes.parquet marks `success: false` always needs only a prefix (it ended early).
    require_all_subtasks: bool = True
    # Every episode of episodes.parquet must be annotated.
    require_every_episode: bool = True
    # difflib ratio a misspelled instruction or episode id needs to get a "did you mean" suggestion.
    suggest_cutoff: float = 0.6
    # Frame rate the Label Studio project's <Video frameRate=...> used; 0: the episode's camera rate.
    label_studio_fps: float = 0.0


@dataclass
class LabelsConfig:
    """Per-step labels (`bihil/data/labels.py`)."""

    n_spr_bins: int = 10  # the paper's ten uniform SPR levels for the low-level policy
    # A step is a keyframe target when it lies within +-this many camera steps of a subtask's end
    # (2 steps = +-20 ms at 100 Hz: 5 positive frames per boundary).
    keyframe_tolerance_steps: int = 2
    keyframe_at_final_end: bool = True  # the last subtask's end (the task done) is a keyframe too
    # A failed try (a recording's `excluded_s` span) ends its own SPR clock and its retry starts again at 0.
    # Recordings without failed tries (the default's) are labelled the same either way. Measured 2026-12-24 from
    # 20:46 (docs/results.md) on balls recordings with fumbled picks, both levels trained on the labels, 40 trials
    # of stream 20261231: 24 / 40 with the restart, 3 / 40 without (6 and 5 for two more training seeds).
    spr_restart_at_retry: bool = True


@dataclass
class DabiConfig:
    """DABI augmentation (`bihil/data/dabi.py`)."""

    n_copies: int = 10  # N: joint samples paired with each image, one augmented copy per offset
    compression: str = "zstd"
    row_group_size: int = 16384


@dataclass
class SplitConfig:
    """Train/validation split by parent episode (`bihil/data/splits.py`)."""

    val_fraction: float = 0.2
    min_val_episodes: int = 1  # at least this many validation episodes whenever there are 2 or more
    balance_by: str = "configuration"  # episode-table column to stratify by; "" for none
    val_episodes: list[str] = field(default_factory=list)  # explicit validation episodes (overrides the draw)
    # Leave out of both splits every episode its recording marks unsuccessful (`success` false in
    # episodes.parquet): the hand missed and went on as if it had worked, so its later segments label moves that
    # did nothing. The balls quick profile at 42 demonstrations drew one such episode (balls_036) into validation,
    # which pulled the held-out command accuracy to 0.90 (2026-12-22, docs/results.md). False keeps them.
    exclude_failed: bool = True


@dataclass
class ExportConfig:
    """LeRobot dataset v3 export (`bihil/data/lerobot_export.py`)."""

    out_dir: str = ""  # empty: data/processed/<task>/lerobot
    robot_type: str = "bihil_sim"
    video_codec: str = "libx264"  # h264 decodes everywhere (LeRobot's torchcodec/pyav); av1 is LeRobot's default
    video_crf: int = 18
    video_gop: int = 2  # short GOP: random frame access is cheap (LeRobot uses g=2 too)
    pix_fmt: str = "yuv420p"


@dataclass
class DataConfig:
    annotate: AnnotateConfig = field(default_factory=AnnotateConfig)
    labels: LabelsConfig = field(default_factory=LabelsConfig)
    dabi: DabiConfig = field(default_factory=DabiConfig)
    split: SplitConfig = field(default_factory=SplitConfig)
    export: ExportConfig = field(default_factory=ExportConfig)
