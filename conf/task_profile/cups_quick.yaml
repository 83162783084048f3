# @package _global_
# task=cups, profile=quick (conf/config.yaml composes it after both). The same data budget, low level and trial
# ending as conf/task_profile/pegs_quick.yaml, where each was measured (the reasons are there); cups' own
# figures with them are in docs/results.md (2026-12-24): without the idle hand's drift (below) the first nesting
# failed under the oracle high level in 20 of 20 trials, as it did in 10 of 10 with 22 demonstrations at output
# stride 32 (2026-12-18); the held-out prior L1 0.307 against 0.309.
# 42 demonstrations: 38 for training (-> 380 with DABI), 4 held out.
n_episodes: 42
low:
  # A 3x4 feature map a camera instead of 2x2: a cup's rim is a few pixels of the top camera.
  backbone_output_stride: 16
  # Absolute angles (`low.relative_position` off, as balls and pegs): offsets kept the idle arm home and closed the
  # first grasp in 6 of 6 oracle-high trials, but on the demonstrations' average cup, and nested none in 10; with
  # absolute angles and the idle hand's drift below, 4 of 10 (docs/results.md, 2026-12-24).
  # The angles count 4x in the loss, as balls' (conf/task_profile/balls_quick.yaml). Bi-HIL's low level on the
  # pipeline's 42 demonstrations under its one high level, the evaluation's trials 0-19 (development seeds), training
  # seeds 0 / 1: first nesting 16 / 15 of 20 against 1 / 18 with every channel alike, the subtasks completed 1.25 /
  # 0.85 a trial against 0.05 / 1.25 (docs/results.md, 2026-12-24 from 15:01). The first nesting no longer hangs on
  # the draw of the training run; the second still does (5 / 1 against 0 / 5).
  loss_weights: {position: 4.0}
sim:
  operator:
    # The hand drifts while it holds a leader still with the gripper open (sim.operator.wobble_idle_rad): the arm
    # with no part in a subtask is not held perfectly still, and the demonstrations show it coming back. Without it
    # the trained idle arm drifted off home and followed the other, and no trial nested the first cup (0 / 20 under
    # the oracle high level); with 0.02 rad, the evaluation's trials 0-9: first nesting 4 / 10 under the oracle high
    # level, 3 / 10 under Bi-HIL's own (docs/results.md, 2026-12-24). Only a hand the coming subtask does not name
    # drifts: drifting in the working hand's pause too cost the scripted oracle through the closed loop a trial
    # (18 / 20, 19 / 20 without the drift); with only the idle hands drifting 20 / 20, and in the full pipeline the
    # trained idle arm stays home; first nestings there 9 / 20 with the command-only low level, 1 / 20 with the
    # SPR-conditioned one (docs/results.md, 2026-12-24 morning).
    wobble_idle_rad: 0.02
eval:
  # One configuration, so 20 trials of it: the paper-table figures are out of 20 (balls: 10 per configuration x 2).
  trials_per_configuration: 20
  # A trial ends once no subtask has completed for 30 s ("stalled"), not at the 75 s limit: the longest subtask of
  # the 42 demonstrations took 9.6 s (docs/results.md, 2026-12-24).
  stall_s: 30.0
aggregate:
  # No aggregation rounds: the 2 h budget goes to the four-camera trainings (as pegs).
  rounds: 0
