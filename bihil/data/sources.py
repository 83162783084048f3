"""Which reader turns a raw episode file into an `EpisodeRecording`: the one place convert asks
(`convert.source.kind`, conf/source/)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from bihil.config.source import SourceConfig, source_config
from bihil.record.reader import read_episode_mcap
from bihil.record.writer import EpisodeRecording


def read_source_episode(
    path: str | Path, data: bytes, source: SourceConfig | dict[str, Any], task: str
) -> EpisodeRecording:
    """`sim`: our own recording (`read_episode_mcap`); `ros2`: a ROS 2 bag through the topic map."""
    src = source_config(source)
    if src.kind == "ros2":
        from bihil.data.ros2 import read_ros2_episode

        return read_ros2_episode(path, data, src.ros2, task)
    return read_episode_mcap(path, data=data)


def report_sources(cfg: dict[str, Any]) -> list[Any]:
    """`flows/convert.py report`: every recording's topics (type, rate, gaps, span) and whether it converts."""
    from bihil.data.layout import DatasetLayout
    from bihil.data.ros2 import report_bag

    layout = DatasetLayout.from_config(cfg)
    src = source_config(cfg["convert"]["source"])
    return [report_bag(f, src.ros2, layout.task, check=src.kind == "ros2") for f in layout.mcap_files()]
