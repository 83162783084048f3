# @package _global_
# task=pegs, profile=quick (conf/config.yaml composes it after both).
eval:
  # One configuration, so 20 trials of it: the paper-table figures are out of 20 (balls: 10 per configuration x 2).
  trials_per_configuration: 20
aggregate:
  # No aggregation rounds: each round would roll every trained high level out 40 times (about 50 s of 4-arm
  # simulation and 4 cameras each on this machine, docs/results.md) and the 2 h budget of the pipeline goes to the
  # four low-level trainings (0.91 s a step with four cameras against 0.65 s with two, bench/low_level.py).
  rounds: 0
