# @package _global_
# The default: sized for one CPU machine (2 cores), offline.
profile: quick
n_episodes: 6
sim:
  camera: {width: 128, height: 96, rate_hz: 100.0}
