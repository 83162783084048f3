# @package _global_
# The default: sized for one CPU machine (2 cores), offline.
profile: quick
# 20 for training (-> 200 with DABI) and 2 held out, one per configuration. The paper (and the paper
# profile) has 6 demonstrations; here the ball positions vary by up to 1 cm and the two configurations swap
# the balls, and with 3 demonstrations per configuration the low level did not learn where the ball is: it
# went to the demonstrations' average spot. Command-only low level, oracle high level, 10 trials: 5 whole
# task successes with 20 demonstrations, none with 6 (both at the folded 96x128 frames; docs/results.md, 2026-12-15).
# 42 (38 for training) did not do better: Bi-HIL over three training seeds on 40 fresh trials, mean 28 % against
# 32 % with 22 (docs/results.md, 2026-12-22).
n_episodes: 22
data:
  split: {val_fraction: 0.1}
sim:
  camera: {width: 128, height: 96, rate_hz: 100.0}
embed:
  # Every 10th frame (10 Hz): the 1 Hz high-level windows still start at 10 phases a second, and the embed
  # stage takes a tenth of the time (8 episodes, every 5th frame: 36 s; every frame ~97k frames at ~90/s).
  frame_stride: 10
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
  # The 96x128 frames at full size, folded 2x2 into 12 channels before the stem (space-to-depth): the
  # backbone costs what a 48x64 image costs (2x2 feature tokens per camera; training step 709 against 704 ms,
  # 72x96 850, 96x128 unfolded 1482) but its stem sees every pixel. Command-only low level, oracle high
  # level, 20 trials: the arm turned to the green ball's side in 19 / 20 trials, against 15 / 20 with the
  # frames area-averaged to 48x64; 10 trials: 9 picked it up, against 5 (docs/results.md, 2026-12-15).
  image_height: 96
  image_width: 128
  backbone_space_to_depth: 2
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
  # successes against 2/20 (docs/results.md, 2026-12-15). One training run with the noise so far. 0.02 on pegs
  # and cups (2026-12-25, one run each against the same seed at 0.1): pegs' insertion misses by a median 8.1 mm
  # instead of 11.1 (none within the 2 mm chamfer either way), cups' first nesting 10 / 20 instead of 16.
  state_noise_std: 0.1
  # The SPR level moved by up to 2 levels in training. Without it the Bi-HIL low level read its phase from the
  # SPR: in one trial the arm stopped short of a knob, the high level's estimate stayed at the demos' "grip
  # the knob, hold still" level, and the arm waited there for 20 s. Under the pipeline's Bi-HIL high level,
  # 10 trials: 5 successes (furthest subtask mean 7.5) against 1 (2.5) without; 4 (8.4) at 4 levels. All 20
  # trials: 11 / 20 (docs/results.md, `low.spr_jitter_levels`, 2026-12-15).
  spr_jitter_levels: 2
  # 100x the paper's lr, warmed up and decayed (cosine), no dropout: two thousand steps, not the paper's
  # many epochs. Measured on balls against a constant 2e-4 with dropout 0.1: held-out prior L1 0.151
  # instead of 0.189 at 2000 steps (0.183 already at 800).
  lr: 1.0e-3
  dropout: 0.0
  beta: 10.0
  schedule: {steps: 2000, batch_size: 32, log_interval: 20, val_interval: 250, checkpoint_interval: 250, grad_clip_norm: 10.0, val_metric: val/l1_prior, warmup_steps: 100, lr_decay: cosine}
# No aggregation rounds by default (flows/aggregate.py, `aggregate.rounds=2` turns two on): each round rolls
# every trained high level out 40 times, labels the rollouts by the simulator's subtask checks and trains the
# high level again on demos + rollouts. On the 20 eval trials Bi-HIL made 16 / 20 with two rounds and 11 / 20
# without, but on fresh seeds the gain did not hold: 27 against 18 / 40 (stream 31337) and 22 against 26 / 40
# (a user's unseen stream), 49 against 44 / 80 together, for 74 of the main command's 138 min on 2 cores
# (docs/results.md, `aggregate.rounds`, 2026-12-15/16).
aggregate:
  rounds: 0
eval:  # closed loop: 10 trials per configuration (20 for balls' two; conf/task_profile/ gives one-configuration tasks 20)
  trials_per_configuration: 10
pipeline:
  # Two training stages at a time, one torch thread each: on 2 cores two small trainings side by side made
  # ~1.4x the steps of one with both threads (docs/results.md).
  train_workers: 2
