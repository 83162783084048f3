# @package _global_
# Tiny and fast, for pytest.
profile: test
n_episodes: 2
sim:
  camera: {width: 64, height: 48, rate_hz: 100.0}
  operator: {speed: 1.6}  # ~50 s demonstrations (10/10 complete at this speed)
high:  # a tiny high-level policy: a few seconds of training in pytest
  d_model: 32
  n_layers: 1
  n_heads: 2
  ff_dim: 64
  dropout: 0.0
  lr: 3.0e-3
  eval_phases: 1
  schedule: {steps: 40, batch_size: 16, log_interval: 5, val_interval: 20, checkpoint_interval: 20, grad_clip_norm: 1.0, val_metric: val/cmd_err}
embed:  # a tiny seeded image encoder: embedding in pytest takes milliseconds
  image:
    seeded: {image_size: 32, patch_size: 8, hidden_size: 32, num_hidden_layers: 1, num_attention_heads: 2, intermediate_size: 64, projection_dim: 32}
  batch_size: 8
  read_chunk: 16
low:  # a tiny low-level CVAE: seconds of training in pytest (2 decoder layers, to check all are used)
  chunk_size: 10
  hidden_dim: 32
  n_heads: 2
  enc_layers: 1
  dec_layers: 2
  cvae_enc_layers: 1
  ff_dim: 64
  latent_dim: 8
  dropout: 0.0
  backbone_width_mult: 0.25
  backbone_depth_mult: 0.25
  backbone_stochastic_depth: 0.0
  image_height: 24  # resized inside the model: the backbone's cost dominates even at this size
  image_width: 32
  lr: 1.0e-3
  beta: 1.0
  execute_horizon: 5
  val_sample_stride: 5
  val_max_samples: 32
  val_batch_size: 16
  schedule: {steps: 24, batch_size: 8, log_interval: 4, val_interval: 12, checkpoint_interval: 12, val_metric: val/l1_prior}
train:  # one torch thread: pytest shares the cores with other work (OpenMP contention)
  num_threads: 1
eval:  # one trial per configuration (tests shorten task.time_limit_s further)
  trials_per_configuration: 1
