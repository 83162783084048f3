"""Open-loop check of a trained system along the scripted operator's demonstration, in the simulator.

The oracle (`OraclePolicy`) drives the follower along the demonstration of a trial's seed; at every tick
the trained system is shown the same observations (live frames, follower state) and asked what it would
do, without acting. What it says is compared with the demonstration:

- low level: its next leader target (a fresh chunk every tick, so no chunk is stale) against the
  demonstration's, per quantity and joint (mean absolute error);
- high level: its command against the demonstration's subtask at the tick.

Small errors here and failure in closed loop mean the runtime path is right and the policy drifts off the
demonstrations on its own (compounding error); large errors here mean the policy, or what the runtime
feeds it, is wrong before any drift. Used by `flows/evaluate.py replay`."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from bihil.eval.policies import QUANTITIES, EvalPolicy, HighState, LeaderCommand, PrivilegedObservation, TrialSetup


@dataclass
class ReplayCheck:
    variant: str
    configuration: str
    seed: int
    n_low_ticks: int
    mae: dict[str, list[float]]  # quantity -> per-joint mean |policy - demonstration|
    command_accuracy: float | None  # the high level's command = the demonstration's subtask (None: no high level)
    commands: list[tuple[int, int]] = field(default_factory=list)  # (demonstration, policy) per high tick

    def summary(self) -> dict[str, Any]:
        """Every field but the per-tick command pairs."""
        return {k: v for k, v in asdict(self).items() if k != "commands"}


class _Shadow(EvalPolicy):
    """The oracle acts; the trained policy sees the same observations and its answers are kept."""

    needs_images = True
    privileged = True  # the oracle's view; the trained system is handed what it may see (`_view`)

    def __init__(self, oracle, trained):
        self.oracle, self.trained = oracle, trained
        self.force = True  # the oracle replays the demonstration's torque
        self.demo_actions: list[np.ndarray] = []
        self.pred_actions: list[np.ndarray] = []
        self.commands: list[tuple[int, int]] = []

    def reset(self, setup: TrialSetup | None) -> None:
        self.oracle.reset(setup)
        self.trained.reset(setup if self.trained.privileged else None)

    def _view(self, obs: PrivilegedObservation):
        return obs if self.trained.privileged else obs.robot

    def high_tick(self, obs: PrivilegedObservation) -> HighState | None:
        truth = self.oracle.high_tick(obs)
        mine = self.trained.high_tick(self._view(obs))
        if truth is not None and mine is not None:
            self.commands.append((truth.subtask_index, mine.subtask_index))
        return truth

    def low_tick(self, obs: PrivilegedObservation) -> LeaderCommand:
        cmd = self.oracle.low_tick(obs)
        self.trained.low.reset()  # a fresh query: the chunk's first action for exactly this observation
        mine = self.trained.low_tick(self._view(obs))
        quantities = QUANTITIES if mine.effort is not None else QUANTITIES[:2]
        self.demo_actions.append(np.concatenate([np.asarray(getattr(cmd, q)) for q in quantities]))
        self.pred_actions.append(np.concatenate([np.asarray(getattr(mine, q)) for q in quantities]))
        return cmd


def replay_check(cfg: Mapping[str, Any], variant: str, configuration: str, trial: int = 0) -> ReplayCheck:
    """Run the check for `variant` (a trained system of `eval.variants`) on one evaluation trial's seed."""
    from bihil.eval.closed_loop import TrialSpec, run_rollout
    from bihil.eval.policies import make_policy
    from bihil.seeds import eval_seed
    from bihil.variants import get_system

    if get_system(variant).kind != "trained":
        raise ValueError(f"replay check: {variant} is not a trained system")
    confs = list(cfg["task"]["configurations"])
    if configuration not in confs:
        raise ValueError(f"replay check: unknown configuration {configuration!r}; the task has {confs}")
    seed = eval_seed(cfg, confs.index(configuration), trial)
    shadow = _Shadow(make_policy(cfg, "oracle"), make_policy(cfg, variant))
    run_rollout(cfg, shadow, TrialSpec(variant, configuration, trial, seed))
    demo, pred = np.stack(shadow.demo_actions), np.stack(shadow.pred_actions)
    n_j = shadow.oracle.n_joints  # every pair's leader joints
    err = np.abs(pred - demo).mean(0)
    quantities = QUANTITIES[: demo.shape[1] // n_j]
    mae = {q: err[k * n_j : (k + 1) * n_j].round(6).tolist() for k, q in enumerate(quantities)}
    cmds = shadow.commands
    acc = float(np.mean([a == b for a, b in cmds])) if cmds else None
    return ReplayCheck(variant, configuration, seed, len(demo), mae, acc, cmds)
