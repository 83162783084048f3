# @package _global_
# The paper's sizes and rates (meant for a GPU machine).
profile: paper
n_episodes: 6
sim:
  camera: {width: 320, height: 240, rate_hz: 100.0}
