# @package _global_
# task=cups, profile=quick (conf/config.yaml composes it after both). The same data budget, low level and trial
# ending as conf/task_profile/pegs_quick.yaml, where each was measured (the reasons are there); cups' own
# figures with them are in docs/results.md (2026-12-24): the first nesting fails under the oracle high level in 20
# of 20 trials, as it did in 10 of 10 with 22 demonstrations at output stride 32 (2026-12-18); the held-out prior
# L1 0.307 against 0.309.
# 42 demonstrations: 38 for training (-> 380 with DABI), 4 held out.
n_episodes: 42
low:
  # A 3x4 feature map a camera instead of 2x2: a cup's rim is a few pixels of the top camera.
  backbone_output_stride: 16
  # The chunk's angles as offsets from the follower's (balls keeps absolute angles: there the offsets integrated).
  # Absolute angles are normalised by the whole task's spread, and the arm with no part in a subtask drifted off
  # home and followed the other (docs/results.md, 2026-12-24). Same data, oracle high level, the evaluation's
  # trials 0-5 (`bench/grasp_miss.py`, 14 s): the working arm closes on a cup in 6 of 6 trials (absolute angles:
  # 1 close in 4 trials of 20 s), and in trial 0 the idle arm stays within 2 mm of home (`bench/arm_trace.py`). It
  # closes where the demonstrations' average cup stands (20 mm low), so no nesting completes yet either way (0 / 10).
  relative_position: true
eval:
  # One configuration, so 20 trials of it: the paper-table figures are out of 20 (balls: 10 per configuration x 2).
  trials_per_configuration: 20
  # A trial ends once no subtask has completed for 30 s ("stalled"), not at the 75 s limit: the longest subtask of
  # the 42 demonstrations took 9.6 s (docs/results.md, 2026-12-24).
  stall_s: 30.0
aggregate:
  # No aggregation rounds: the 2 h budget goes to the four-camera trainings (as pegs).
  rounds: 0
