"""Config of the low-level force-aware CVAE policy."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass
class LowLevelConfig:
    # Placeholder: the stage that owns this section adds its fields here.
    enabled: bool = True
