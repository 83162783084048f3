# @package _global_
# The default: sized for one CPU machine (2 cores), offline.
profile: quick
n_episodes: 6
sim:
  camera: {width: 128, height: 96, rate_hz: 100.0}
high:  # CPU-sized high-level policy (the paper gives no size); window, K_max, loss weights as the paper
  d_model: 128
  n_layers: 2
  n_heads: 4
  ff_dim: 512
  lr: 3.0e-4
  schedule: {steps: 3000, batch_size: 64, log_interval: 20, val_interval: 500, checkpoint_interval: 500, grad_clip_norm: 1.0, val_metric: val/cmd_err}
