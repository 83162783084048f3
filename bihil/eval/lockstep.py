"""Several closed-loop trials in lockstep in one process: one batched model forward a tick for all of them.

    lockstep_size(cfg) -> int                      `eval.lockstep`, checked
    lockstep_batches(items, n, key) -> [[item]]    consecutive items of one key (variant, system) in groups of n
    policy_forks(policy, n) -> [EvalPolicy]        the policy and n - 1 forks (shared models, own trial state)

The loop itself is `bihil.eval.closed_loop.run_rollouts`: every trial keeps its own world (same TrialSpec ->
same world), its own policy state and its own order of operations; only the models' forwards are shared.
A batch runs as long as its longest trial: the trials that ended leave it, the others go on at a smaller
batch. Worker processes (`runner.max_workers`) each run one batch at a time."""

from __future__ import annotations

from collections.abc import Callable, Hashable, Mapping, Sequence
from typing import Any, TypeVar

from bihil.eval.policies import EvalPolicy

T = TypeVar("T")


def lockstep_size(cfg: Mapping[str, Any]) -> int:
    """How many trials a worker runs together (`eval.lockstep`); 1 = one at a time."""
    n = cfg["eval"]["lockstep"]
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise ValueError(
            f"eval.lockstep={n!r}: trials run together in one process, a whole number >= 1 (1: one at a time)"
        )
    return n


def lockstep_batches(items: Sequence[T], n: int, key: Callable[[T], Hashable]) -> list[list[T]]:
    """`items` in their order, cut into groups of at most `n` that share `key` (one policy drives a batch)."""
    if n < 1:
        raise ValueError(f"lockstep batches of {n}: must be >= 1")
    groups: dict[Hashable, list[T]] = {}
    for it in items:
        groups.setdefault(key(it), []).append(it)
    return [g[i : i + n] for g in groups.values() for i in range(0, len(g), n)]


def policy_forks(policy: EvalPolicy, n: int) -> list[EvalPolicy]:
    """`policy` and `n - 1` forks of it: one policy per trial of a batch, the models shared."""
    return [policy, *(policy.fork() for _ in range(n - 1))]
