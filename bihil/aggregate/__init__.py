"""Closed-loop data aggregation for the high level (the `aggregate` stage): DAgger with the simulator's
subtask checks as the annotator. `layout` (where each round lives), `rollouts` (collect and label one
rollout), `rounds` (plan the rounds, train a round's high level)."""
