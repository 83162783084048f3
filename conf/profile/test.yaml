# @package _global_
# Tiny and fast, for pytest.
profile: test
n_episodes: 2
sim:
  camera: {width: 64, height: 48, rate_hz: 100.0}
embed:  # a tiny seeded image encoder: embedding in pytest takes milliseconds
  image:
    seeded: {image_size: 32, patch_size: 8, hidden_size: 32, num_hidden_layers: 1, num_attention_heads: 2, intermediate_size: 64, projection_dim: 32}
  batch_size: 8
  read_chunk: 16
high:  # a tiny high-level policy: a few seconds of training in pytest
  d_model: 32
  n_layers: 1
  n_heads: 2
  ff_dim: 64
  dropout: 0.0
  lr: 3.0e-3
  eval_phases: 1
  schedule: {steps: 40, batch_size: 16, log_interval: 5, val_interval: 20, checkpoint_interval: 20, grad_clip_norm: 1.0, val_metric: val/cmd_err}
