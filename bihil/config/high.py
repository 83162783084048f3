"""Config of the high-level policy (command, SPR, keyframes)."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass
class HighLevelConfig:
    # Placeholder: the stage that owns this section adds its fields here.
    enabled: bool = True
