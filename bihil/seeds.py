"""Every seed the pipeline derives, in one place: the recordings' episode seeds, the evaluation trials' seeds and
the aggregation rollouts' seeds, and the checks that keep them apart (a trial or a rollout on a state a model
was trained on would measure memory, not the policy).

Each seed is drawn from a `numpy.random.SeedSequence` of the integers that name it, so a seed never depends on
how many others were drawn before it. Pure functions of the config (a plain dict): no simulator, no model."""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from typing import Any

import numpy as np


def episode_id(task: str, index: int) -> str:
    """The name of a task's recording number `index` (its MCAP, annotation file and dataset rows)."""
    return f"{task}_{index:03d}"


def episode_seed(base_seed: int, index: int) -> int:
    """Distinct, reproducible seed per recorded episode index."""
    return int(np.random.SeedSequence([base_seed, index]).generate_state(1)[0])


def eval_seed(cfg: Mapping[str, Any], configuration_index: int, trial: int) -> int:
    """Trial `trial` of the task's configuration `configuration_index`, on the stream `eval.seed_stream`."""
    ev = cfg["eval"]
    ss = np.random.SeedSequence([int(ev["seed"]), int(ev["seed_stream"]), int(configuration_index), int(trial)])
    return int(ss.generate_state(1)[0])


def _seed_on_stream(cfg: Mapping[str, Any], stream: Any, configuration_index: int, index: int) -> int:
    """The evaluation's derivation (`eval_seed`) on another stream."""
    return eval_seed({**cfg, "eval": {**cfg["eval"], "seed_stream": int(stream)}}, configuration_index, index)


def rollout_seed(cfg: Mapping[str, Any], configuration_index: int, index: int) -> int:
    """An aggregation rollout's seed: the evaluation's derivation on the stream `aggregate.seed_stream`."""
    return _seed_on_stream(cfg, cfg["aggregate"]["seed_stream"], configuration_index, index)


def select_seed(cfg: Mapping[str, Any], configuration_index: int, index: int) -> int:
    """A select_low trial's seed: the evaluation's derivation on the stream `low.select.seed_stream`."""
    return _seed_on_stream(cfg, cfg["low"]["select"]["seed_stream"], configuration_index, index)


def training_seeds(cfg: Mapping[str, Any]) -> set[int]:
    """The seeds of the recorded demonstrations (`n_episodes` of them)."""
    return {episode_seed(int(cfg["seed"]), i) for i in range(int(cfg["n_episodes"]))}


def aggregate_seeds(cfg: Mapping[str, Any]) -> set[int]:
    """The seeds that the aggregate stage's rounds 1..`aggregate.rounds` roll out on (empty when it is off)."""
    agg = cfg["aggregate"]
    n = int(agg["rounds"]) * int(agg["rollouts_per_configuration"])
    return {rollout_seed(cfg, ci, i) for ci in range(len(cfg["task"]["configurations"])) for i in range(n)}


def select_seeds(cfg: Mapping[str, Any]) -> set[int]:
    """The seeds the select_low stage's trials run on (empty with one candidate: the stage does not run)."""
    sel = cfg["low"]["select"]
    if int(sel["candidates"]) <= 1:
        return set()
    n = int(sel["trials_per_configuration"])
    return {select_seed(cfg, ci, i) for ci in range(len(cfg["task"]["configurations"])) for i in range(n)}


def check_unused(seed: int, what: str, taken: Iterable[tuple[set[int], str]], fix: str) -> None:
    """Refuse `seed` (of `what`, e.g. "eval: trial left/3") when one of the `taken` seed sets holds it;
    the error names whose seed it is and the config key that picks another."""
    for seeds, whose in taken:
        if seed in seeds:
            raise ValueError(f"{what} has seed {seed}, which {whose} uses; change {fix}")
