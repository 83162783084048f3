# @package _global_
# The default: sized for one CPU machine (2 cores), offline.
profile: quick
n_episodes: 8  # 6 for training (-> 60 with DABI) and 2 held out, one per configuration
data:
  split: {val_fraction: 0.25}
sim:
  camera: {width: 128, height: 96, rate_hz: 100.0}
embed:
  # Every 5th frame (20 Hz): the 1 Hz high-level windows still start at 20 phases a second, and the embed
  # stage takes a fifth of the time (all 100 Hz frames: ~97k for 8 episodes at ~90 frames/s on 2 cores).
  frame_stride: 5
high:  # CPU-sized high-level policy (the paper gives no size); window, K_max, loss weights as the paper
  d_model: 128
  n_layers: 2
  n_heads: 4
  ff_dim: 512
  # Warmed up and decayed (cosine): half the steps of a constant 3e-4 for the same held-out figures (bihil:
  # command accuracy 0.984 / 2nd half 0.992 / SPR MAE 0.063 / keyframe recall 1.0 at 1500 steps, 1 thread;
  # the pipeline's run at 3000 constant steps: 0.984 / 0.992 / 0.069 / 1.0; docs/results.md).
  lr: 1.0e-3
  schedule: {steps: 1500, batch_size: 64, log_interval: 20, val_interval: 500, checkpoint_interval: 500, grad_clip_norm: 1.0, val_metric: val/cmd_err, warmup_steps: 100, lr_decay: cosine}
low:  # CPU-sized low-level CVAE (bench/low_level.py; sizes and why: bihil/config/low.py's docstring)
  image_height: 48  # the 96x128 frames at 0.5 (aspect kept): 2x2 feature tokens per camera
  image_width: 64
  backbone_width_mult: 0.5
  backbone_depth_mult: 0.25  # one MBConv block per stage: 7 blocks instead of 16
  hidden_dim: 128
  n_heads: 4
  enc_layers: 2
  dec_layers: 2
  cvae_enc_layers: 1
  ff_dim: 256  # with the chunk, the decoder's matmuls are most of a batch-1 query on CPU
  chunk_size: 100  # 1 s at 100 Hz (30 drifted off the demonstrations within a second in closed loop)
  execute_horizon: 20
  # Every chunk that covers a step votes (ACT's temporal ensembling; at a query every 20 steps, 5 chunks, so
  # no extra model queries). Without it the arm stalled at the grasp with the gripper open, the commands
  # alternating between successive chunks. One command-only model, oracle high level, 10 trials: furthest
  # subtask mean 1.8, two trials reached 6, against mean 1.1 and max 2 without (docs/results.md).
  temporal_ensemble: true
  # Noise on the follower state the model sees in training (normalised units), so it leans on the images.
  # Command-only low level, oracle high level, ensembling, 10 trials: 3 successes and furthest subtask mean
  # 5.4, against 0 and 1.8 / 1.9 for two training seeds without; under the trained w/o SPR high level 4/20
  # successes against 2/20 (docs/results.md, 2026-12-15). One training run with the noise so far.
  state_noise_std: 0.1
  # 100x the paper's lr, warmed up and decayed (cosine), no dropout: two thousand steps, not the paper's
  # many epochs. Measured on balls against a constant 2e-4 with dropout 0.1: held-out prior L1 0.151
  # instead of 0.189 at 2000 steps (0.183 already at 800).
  lr: 1.0e-3
  dropout: 0.0
  beta: 10.0
  schedule: {steps: 2000, batch_size: 32, log_interval: 20, val_interval: 250, checkpoint_interval: 250, grad_clip_norm: 10.0, val_metric: val/l1_prior, warmup_steps: 100, lr_decay: cosine}
eval:  # closed loop: 10 trials per configuration (20 for balls: the issue's 80% target is out of 20)
  trials_per_configuration: 10
pipeline:
  # Two training stages at a time, one torch thread each: on 2 cores two small trainings side by side made
  # ~1.4x the steps of one with both threads (docs/results.md).
  train_workers: 2
