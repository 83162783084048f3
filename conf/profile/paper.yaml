# @package _global_
# The paper's sizes and rates (meant for a GPU machine).
defaults:
  - override /encoder: clip  # pretrained CLIP + SigLIP (must be in the local HF cache)
profile: paper
n_episodes: 6
sim:
  camera: {width: 320, height: 240, rate_hz: 100.0}
high:  # the paper's constants: N = 5 at 1 Hz, K_max = 8, loss weights 1, Adam lr 1e-4 (size: ours)
  window: 5
  rate_hz: 1.0
  k_max: 8
  w_cmd: 1.0
  w_prog: 1.0
  w_kf: 1.0
  lr: 1.0e-4
  d_model: 256
  n_layers: 4
  n_heads: 8
  ff_dim: 1024
  schedule: {steps: 20000, batch_size: 128, log_interval: 50, val_interval: 1000, checkpoint_interval: 1000, grad_clip_norm: 1.0, val_metric: val/cmd_err}
low:  # the paper's low-level constants (4/7 layers, 8 heads, 512, 3200, lr 1e-5, beta 10); chunk and ensembling: ACT's
  hidden_dim: 512
  n_heads: 8
  enc_layers: 4
  dec_layers: 7
  ff_dim: 3200
  lr: 1.0e-5
  beta: 10.0
  chunk_size: 100
  execute_horizon: 1
  temporal_ensemble: true
  schedule: {steps: 50000, batch_size: 32, log_interval: 50, val_interval: 2000, checkpoint_interval: 2000, val_metric: val/l1_prior}
eval:  # closed loop: the paper ran 5 trials per configuration (Left / Right)
  trials_per_configuration: 5
