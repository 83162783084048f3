"""Config of the `aggregate` stage (`bihil/aggregate/`, `flows/aggregate.py`): closed-loop data for the
high level, DAgger-style, with the simulator's subtask checks as the annotator.

Each round rolls the trained system out on seeds of its own stream, labels the frames its high level saw
with the simulator's checks (as `OracleHighLevel` reads them) and trains the high level again on the
demonstrations plus every round's rollouts so far. 0 rounds: the stage is off and the evaluation reads the
high level `train_high` left."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass
class AggregateConfig:
    rounds: int = 0  # 0: off
    # Rollouts per configuration and round (round r uses rollout indices (r-1)*n .. r*n-1 of the stream).
    rollouts_per_configuration: int = 20
    # A rollout is cut once the time in its current subtask passes this times the demonstration's duration
    # of that subtask: after that the arm is stuck, and its frames would crowd out everything else.
    stall_factor: float = 1.5
    # Rollout seeds are SeedSequence([seed, seed_stream, configuration index, rollout]), as the evaluation's
    # (eval.seed_stream) but on a stream of their own; a seed that a recording or an eval trial uses is refused.
    seed_stream: int = 104729
