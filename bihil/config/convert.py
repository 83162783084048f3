"""Config of MCAP -> Parquet conversion (issue: dataset stages)."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass
class ConvertConfig:
    # Placeholder: the stage that owns this section adds its fields here.
    enabled: bool = True
