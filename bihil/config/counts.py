"""Range checks the schema's types cannot say: a count below zero (`n_episodes=-1`) or a size that must be
at least one is refused when the config is composed, with the key, the value and the least it may be.

Every integer field of the schema is checked: at least `MINIMUMS[key]` where listed, else at least 0 (a
count, a size, an index), unless it is one of the `SIGNED` keys (seeds and the like, any integer)."""

from __future__ import annotations

import dataclasses
import typing
from collections.abc import Iterator, Mapping
from typing import Any

# Keys whose value may be any integer: seeds.
SIGNED = frozenset(
    {
        "seed",
        "train.seed",
        "eval.seed",
        "eval.seed_stream",
        "aggregate.seed_stream",
        "embed.image.seeded.seed",
        "low.select.seed_stream",
    }
)
# Keys that must be at least this (everything else that is an integer: at least 0).
MINIMUMS: dict[str, int] = {
    "n_episodes": 1,  # nothing to record, convert or train on otherwise
    "runner.max_workers": 1,
    "pipeline.train_workers": 1,
    "eval.trials_per_configuration": 1,
    "eval.lockstep": 1,  # trials run together in one process
    "eval.video.trial": -1,  # -1: no trial filmed
    "aggregate.rollouts_per_configuration": 1,
    "data.dabi.n_copies": 1,
    "data.dabi.row_group_size": 1,
    "convert.frame_row_group_size": 1,
    "data.labels.n_spr_bins": 1,
    "high.schedule.steps": 1,
    "high.schedule.batch_size": 1,
    "high.schedule.log_interval": 1,
    "low.schedule.steps": 1,
    "low.schedule.batch_size": 1,
    "low.schedule.log_interval": 1,
    "low.chunk_size": 1,
    "low.execute_horizon": 1,
    "eval.execute_horizon": 1,
    "embed.batch_size": 1,
    "embed.read_chunk": 1,
    "embed.frame_stride": 1,
    "low.sample_stride": 1,
    "low.val_sample_stride": 1,
    "low.val_batch_size": 1,
    "low.select.candidates": 1,
    "low.select.trials_per_configuration": 1,
}


class ConfigValueError(ValueError):
    """A config value out of its range; the message names the key (as an override would)."""


def integer_keys(schema: type) -> Iterator[str]:
    """The dotted keys of the schema's integer fields (`int` or `Optional[int]`), nested dataclasses included."""
    hints = typing.get_type_hints(schema)
    for f in dataclasses.fields(schema):
        t = hints[f.name]
        if dataclasses.is_dataclass(t):
            yield from (f"{f.name}.{k}" for k in integer_keys(t))  # type: ignore[arg-type]
        elif t is int or (int in typing.get_args(t) and type(None) in typing.get_args(t)):
            yield f.name


def minimum(key: str) -> int | None:
    """The least value `key` may take (None: any integer)."""
    if key in MINIMUMS:
        return MINIMUMS[key]
    return None if key in SIGNED else 0


def _get(cfg: Mapping[str, Any], key: str) -> Any:
    node: Any = cfg
    for part in key.split("."):
        if not isinstance(node, Mapping) or part not in node:
            return None
        node = node[part]
    return node


def check_counts(cfg: Mapping[str, Any]) -> None:
    """Refuse (ConfigValueError listing every one) integer values below their minimum."""
    from bihil.config.schema import Config

    bad = []
    for key in integer_keys(Config):
        least, value = minimum(key), _get(cfg, key)
        if least is not None and isinstance(value, int) and not isinstance(value, bool) and value < least:
            bad.append(f"{key}={value} (it must be at least {least})")
    if bad:
        raise ConfigValueError("config value(s) out of range: " + "; ".join(bad))
