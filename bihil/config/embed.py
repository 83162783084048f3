"""Config of frozen image / instruction encoders and the embedding cache."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass
class EmbedConfig:
    # Placeholder: the stage that owns this section adds its fields here.
    enabled: bool = True
