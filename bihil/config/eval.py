"""Config of closed-loop evaluation."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass
class EvalConfig:
    # Placeholder: the stage that owns this section adds its fields here.
    enabled: bool = True
