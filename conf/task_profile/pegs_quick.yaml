# @package _global_
# task=pegs, profile=quick (conf/config.yaml composes it after both).
# 42 demonstrations: 38 for training (-> 380 with DABI), 4 held out; the profile has 20 + 2. Measured 2026-12-21
# (docs/results.md), the Bi-HIL low level under the oracle high level on the evaluation's first trials: with 38 it
# picked the first peg in 8 of 10; with 20 (2026-12-18, demonstrations before the lining-up hand, which changes
# only the insertions) in none of 4, and trained on to 4000 steps in none of 8.
n_episodes: 42
low:
  # A 3x4 feature map a camera (output stride 16) instead of 2x2: the pegs are 16-24 mm across, a few pixels of
  # the top camera. Same demonstrations, oracle high level, evaluation trials 0-19: the first pick in 20 of 20
  # (stride 32: 18), the first insertion in 4 (1); with the trained high level 20 (17) and 3 (1); trials 10-19
  # alone, which chose nothing: 10 (10) and 2 (1) both ways. A modest gain, at x1.17 a training step
  # (bench/low_level.py --variants "task=pegs" "task=pegs low.backbone_output_stride=16").
  backbone_output_stride: 16
eval:
  # One configuration, so 20 trials of it: the paper-table figures are out of 20 (balls: 10 per configuration x 2).
  trials_per_configuration: 20
  # A trial ends once no subtask has completed for 30 s (a failure, "stalled"), not at the 90 s limit. The 42
  # demonstrations' longest subtask took 9.1 s; in the 40 trained trials of 2026-12-21 the longest wait between two
  # completions was 10.7 s, and ending them this way would have changed no outcome and cut their simulated time to
  # x0.37-0.43 (the trials that stall run most of the evaluation's time).
  stall_s: 30.0
aggregate:
  # No aggregation rounds: each round would roll every trained high level out 40 times (about 50 s of 4-arm
  # simulation and 4 cameras each on this machine, docs/results.md) and the 2 h budget of the pipeline goes to the
  # four low-level trainings (0.91 s a step with four cameras against 0.65 s with two, bench/low_level.py).
  rounds: 0
