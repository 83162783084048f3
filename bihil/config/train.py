"""Config of training loops shared by both policies."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass
class TrainConfig:
    # Placeholder: the stage that owns this section adds its fields here.
    enabled: bool = True
