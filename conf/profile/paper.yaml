# @package _global_
# The paper's sizes and rates (meant for a GPU machine).
defaults:
  - override /encoder: clip  # pretrained CLIP + SigLIP (must be in the local HF cache)
profile: paper
n_episodes: 6
sim:
  camera: {width: 320, height: 240, rate_hz: 100.0}
