"""Config of MCAP -> Parquet conversion (`bihil/data/convert.py`)."""

from __future__ import annotations

from dataclasses import dataclass, field

from bihil.config.source import SourceConfig


@dataclass
class ConvertConfig:
    # Measured rates (median sample period) may differ from the metadata's by this fraction: timestamps
    # are rounded to whole ns, so an exact recording is within ~1e-6.
    rate_tolerance: float = 0.01
    # A gap between consecutive samples longer than this many nominal periods is a dropout.
    max_gap_periods: float = 1.5
    # Rows per Parquet row group of the frame table: reading one frame decodes one group (~this many
    # JPEGs), while tiny groups bloat the footer. 32 frames of 128x96 JPEG are ~150 kB.
    frame_row_group_size: int = 32
    joint_compression: str = "zstd"  # Parquet codec of the joint table
    frame_compression: str = "none"  # JPEG bytes do not compress: spend no time trying
    force: bool = False  # reconvert every episode, even those whose source and schema version are unchanged
    # Drop episodes whose MCAP file is gone from the table (and delete their joint/frame files).
    prune_missing: bool = True
    # Where the recordings come from: our own (`sim`) or a ROS 2 bag's topic map (`ros2`); the group conf/source/.
    source: SourceConfig = field(default_factory=SourceConfig)
    # A run whose raw folder is missing or empty, or that would prune every episode, is refused (a mistyped
    # paths.raw_dir must not delete the dataset); true: empty the dataset on purpose.
    allow_prune_all: bool = False
