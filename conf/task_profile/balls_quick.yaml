# @package _global_
# task=balls, profile=quick (conf/config.yaml composes it after both).
low:
  # The angles count 4x in the low level's L1 (`low.loss_weights`; 2 / 0.5 / 0.5 for angles / velocities / torques
  # once scaled to a mean of 1). In normalised units the angles are the smallest error of the three (held out:
  # 0.07 against 0.25 and 0.36), so with every channel alike a reach that misses the ball costs little of the loss.
  # Bi-HIL's low level, training seeds 0 / 1 / 2 on the same 22 demonstrations under one high level, the 40 trials
  # of each of two streams no run had used (20261229, 20261224): 177 / 240 (74 %) against 143 / 240 (60 %) with every
  # channel alike; the white ball's pick, where most trials stopped, failed in 2 trials of seed 0 on 20261224 instead
  # of 14 (docs/results.md, 2026-12-24 from 12:08). cups weights them too (conf/task_profile/cups_quick.yaml); pegs keeps
  # every channel alike.
  loss_weights: {position: 4.0}
