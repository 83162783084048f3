# @package _global_
# Tiny and fast, for pytest.
profile: test
n_episodes: 2
sim:
  camera: {width: 64, height: 48, rate_hz: 100.0}
