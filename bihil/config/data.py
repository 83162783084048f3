"""Config of annotation import, labels, DABI, LeRobot export."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass
class DataConfig:
    # Placeholder: the stage that owns this section adds its fields here.
    enabled: bool = True
