"""Action chunking at run time (ACT): one model query gives `chunk_size` future actions; the controller
executes `execute_horizon` of them before it asks again. With temporal ensembling, every chunk that
covers the current step votes, weighted exp(-k * i) with i = 0 for the oldest prediction (ACT's choice:
older predictions count more, which smooths the motion)."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np


class ActionChunker:
    """Stateful per-episode action selection; `step(query)` once per control tick.

    `query()` returns a (chunk_size, action_dim) array of actions for this tick onward and is called only
    on ticks that need a new chunk (every `execute_horizon` ticks), so callers can build the model's
    inputs lazily."""

    def __init__(
        self,
        chunk_size: int,
        action_dim: int,
        execute_horizon: int,
        temporal_ensemble: bool = False,
        ensemble_k: float = 0.01,
    ):
        if chunk_size <= 0 or action_dim <= 0:
            raise ValueError(f"chunking: chunk_size {chunk_size} and action_dim {action_dim} must be positive")
        if not 1 <= execute_horizon <= chunk_size:
            raise ValueError(f"chunking: execute_horizon {execute_horizon} must lie in 1..chunk_size ({chunk_size})")
        self.chunk_size = chunk_size
        self.action_dim = action_dim
        self.execute_horizon = execute_horizon
        self.temporal_ensemble = temporal_ensemble
        self.ensemble_k = ensemble_k
        self.reset()

    def reset(self) -> None:
        self.t = 0
        self.queries = 0
        # Chunks still covering a future step, oldest first: (tick issued, actions).
        self._chunks: list[tuple[int, np.ndarray]] = []

    def needs_query(self) -> bool:
        return self.t % self.execute_horizon == 0

    def step(self, query: Callable[[], np.ndarray]) -> np.ndarray:
        """The action for the current tick; advances the tick."""
        if self.needs_query():
            chunk = np.asarray(query(), dtype=np.float64)
            if chunk.shape != (self.chunk_size, self.action_dim):
                raise ValueError(
                    f"chunking: query returned shape {chunk.shape}, expected ({self.chunk_size}, {self.action_dim})"
                )
            if not np.all(np.isfinite(chunk)):
                raise FloatingPointError(f"chunking: non-finite action in the chunk queried at tick {self.t}")
            if not self.temporal_ensemble:
                self._chunks.clear()
            self._chunks.append((self.t, chunk))
            self.queries += 1
        t = self.t
        # Drop chunks that end before this tick (they can no longer vote).
        self._chunks = [(t0, c) for t0, c in self._chunks if t - t0 < self.chunk_size]
        if not self.temporal_ensemble:
            t0, chunk = self._chunks[-1]
            action = chunk[t - t0]
        else:
            preds = np.stack([c[t - t0] for t0, c in self._chunks])  # oldest first
            w = np.exp(-self.ensemble_k * np.arange(len(preds)))
            action = (w[:, None] * preds).sum(0) / w.sum()
        self.t += 1
        return action
