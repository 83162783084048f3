"""Config of the low-level force-aware CVAE policy (`bihil/policy/low_level.py`).

The paper's constants (Bi-HIL, "Training Setting"): 4 encoder / 7 decoder layers, 8 heads, hidden 512,
feed-forward 3200, SPR in 10 uniform levels, Adam lr 1e-5, KL weight beta = 10, 100 Hz. Not in the paper
(ACT's values unless said): chunk size, latent size, dropout, the CVAE encoder's depth, the execution
horizon, the ensembling constant. `conf/profile/*.yaml` sets the sizes per profile.

The quick profile (2 CPU cores, `bench/low_level.py`): the 96x128 frames folded space-to-depth to 48x64 x 12
channels before the stem (2x2 feature tokens per camera; until 2026-12-15 they were area-averaged to 48x64,
the figures below), EfficientNet at width 0.5 / depth 0.25 (one MBConv block per stage, 7 of
B0's 16), hidden 128, 4 heads, 2 encoder / 2 decoder layers, feed-forward 256, a 1 s chunk (100 steps)
executed 20 steps at a time, 2000 steps of 32 at lr 1e-3 (100-step warm-up, cosine decay, no dropout).
Measured on balls with two such trainings sharing the 2 cores (1 thread each): ~1.8-2.2 steps/s each,
~16-18.5 min for 2000 steps; held-out prior L1 0.151 (normalised), angle error 0.037 rad averaged over the
chunk (a constant lr 2e-4 with dropout 0.1: 0.189 and 0.042 rad). The 72x96 / hidden-256 model of the first
version cost ~1.2 s of CPU a step (~0.45 s at 48x64 / hidden 128 with a 30-step chunk, measured side by
side, one thread, batch 32); the full B0 at 96x128 ~3.2 s."""

from __future__ import annotations

from dataclasses import dataclass, field

from omegaconf import II

from bihil.config.train import ScheduleConfig


@dataclass
class LowSelectConfig:
    """Closed-loop choice among training runs of one low-level variant (the `select_low` stage).

    The low level's training seed decides more than the system does and the held-out L1 does not tell the
    runs apart (docs/results.md: on cups, SPR-conditioned low level under the scripted high level, seeds 0 / 1
    made 1 / 20 and 18 / 20 first nestings at held-out prior L1 0.420 / 0.421). So the pipeline may train
    `candidates` runs (training seeds `train.seed`, `train.seed` + 1, ...) and keep the one whose closed loop
    does best on trials of a stream of its own, `seed_stream`, which the evaluation refuses to share: a
    hierarchical low level under the scripted high level (it is chosen as a low level), a flat one on its own.
    Each candidate costs one more training; the rollouts cost little beside it. Balls, five runs of Bi-HIL's low
    level on 40 fresh trials: 70 / 65 / 48 / 42 / 28 %; the best of three by 10 trials here: 60.5 % on average over
    the ten triples (2026-12-24). One run by default: two would not fit the seven systems into the hour."""

    candidates: int = 1  # training runs per low-level variant; 1: one run, no select_low stage
    trials_per_configuration: int = 5  # closed-loop trials per task configuration, per candidate
    seed_stream: int = 65537  # the trials' stream (eval.seed_stream's derivation), never the evaluation's

    def __post_init__(self) -> None:
        # A structured config built directly (tests, tools); a composed one is checked by bihil/config/counts.py.
        for key in ("candidates", "trials_per_configuration"):
            value = getattr(self, key)
            if isinstance(value, int) and value < 1:
                raise ValueError(f"low.select.{key}={value}: at least 1")


@dataclass
class QuantityLossWeights:
    """How much each quantity's channels count in the low level's L1 (normalised units; scaled so that the
    channels' mean weight is 1, which keeps the KL term's balance at beta). All 1: every channel alike (the
    paper's L1). The angles are a third of the channels and, in normalised units, the smallest error (balls:
    the torques' sample-to-sample noise alone is 0.1-0.24 of their spread against the angles' 0.005-0.03,
    docs/results.md), so a mean reach that ignores where the object stands costs the angles little of the loss."""

    position: float = 1.0  # the leader's angles (and the gripper's opening)
    velocity: float = 1.0
    effort: float = 1.0  # the leader's torque (variants without force have none)

    def __post_init__(self) -> None:
        values = {"position": self.position, "velocity": self.velocity, "effort": self.effort}
        if any(isinstance(v, (int, float)) and v < 0 for v in values.values()):
            raise ValueError(f"low.loss_weights {values}: a weight is at least 0")


def _low_schedule() -> ScheduleConfig:
    # best.pt follows what the robot runs: the prior (z = 0) prediction's L1 on held-out episodes.
    return ScheduleConfig(val_metric="val/l1_prior")


@dataclass
class LowLevelConfig:
    # bihil (instruction + SPR) | command_only (instruction: the w/o SPR and w/o KF&SPR ablations) |
    # bi_act (no high-level input) | bi_act_no_force (no torque in or out: the follower runs by position)
    variant: str = "bihil"
    # Which training run of the variant this is (`select.candidates` > 1): it trains with seed train.seed +
    # candidate into <runs>/low/<variant>.candidate<k>/ (0: <runs>/low/<variant>/, as without a choice).
    candidate: int = 0
    select: LowSelectConfig = field(default_factory=LowSelectConfig)
    # Action chunk: leader (angle, velocity[, torque]) at steps t + action_offset ... + chunk_size - 1.
    chunk_size: int = 100
    action_offset: int = 1  # the paper predicts the *next* leader state
    # Predict the chunk's leader angles as offsets from the follower's current angle (the runtime adds it
    # back) instead of absolute angles (the paper). Measured on balls (quick, 2000 steps): offsets cut the
    # held-out angle error 2.5x, but in closed loop they integrate and the arm ended 0.2-0.3 rad off the
    # demonstrated pose; absolute angles with a 1 s chunk stayed closer. Off by default.
    relative_position: bool = False
    # A learned linear path from the (normalised) follower state to every step of the chunk, beside the
    # transformer (zero at init): the model can pass its state through to the near steps exactly, the
    # transformer then learns the rest. relative_position fixes that path to the identity on the angles. Off:
    # measured worse in closed loop twice (docs/results.md): balls, oracle first subtask 2 / 10 against 8 / 10
    # (2026-12-14); cups, held-out L1 0.280 against 0.307 but the idle arm left home sooner (2026-12-24).
    state_skip: bool = False
    # Transformer CVAE (ACT-style).
    hidden_dim: int = 512
    n_heads: int = 8
    enc_layers: int = 4
    dec_layers: int = 7
    cvae_enc_layers: int = 4  # the CVAE (style) encoder over the target chunk; ACT uses enc_layers
    ff_dim: int = 3200
    dropout: float = 0.1
    latent_dim: int = 32
    pre_norm: bool = True  # pre-LayerNorm layers (steadier at small batch and low lr than ACT's post-norm)
    activation: str = "relu"
    # FiLM-conditioned EfficientNet (torchvision's B0 at multipliers 1; smaller is our CPU choice).
    backbone_width_mult: float = 1.0
    backbone_depth_mult: float = 1.0
    backbone_stochastic_depth: float = 0.2
    backbone_output_stride: int = 32  # 16: a finer feature map from the same weights (bihil/policy/efficientnet.py)
    # 2: the image (image_height x image_width) folded 2x2 into channels before the stem, so the backbone
    # runs at the cost of an image half the size but its stem sees every pixel (bihil/policy/efficientnet.py).
    backbone_space_to_depth: int = 1
    # True: each image gets two coordinate channels (x, y in [-1, 1]) at the stem's input (CoordConv), so the
    # coarse feature map (3x4 cells a camera at 96x128, stride 16, fold 2) can carry where in its cell an
    # object stands. Off: measured 2026-12-25 (docs/results.md), training seed 0 against the same run without:
    # pegs' insertion misses its hole by a median 12.7 mm (11.1 without), the peg follows the hole no better;
    # cups' first nesting 7 / 20 (16 / 20 without). Where the low level goes is not limited by this.
    backbone_coord_channels: bool = False
    # > 0: this many spatial-softmax keypoints a camera (bihil/policy/keypoints.py), read off the last MBConv
    # stage whose output has `keypoint_stride` over the folded image (4: 12x16 cells of a 48x64 fold), their
    # expected (x, y) one more token a camera beside the feature map's. 0: none. Pegs, 16 keypoints (2026-12-22,
    # docs/results.md): the learned grasp still hardly follows the peg (slope 0.3 / -0.2 against 0.03 / 0.00),
    # first insertion 1 / 20 against 3 / 20 without; balls (2026-12-23): Bi-HIL 9 / 40 against 20 / 40 for the same
    # training seed without (10 / 40 for the next seed). Off by default.
    keypoints: int = 0
    keypoint_stride: int = 4
    backbone_weights: str = ""  # a torchvision efficientnet_b0 state_dict file; empty: random init
    film: bool = True  # FiLM after every MBConv block (only variants with an instruction)
    # Images are resized to this inside the model (0: the camera's size), so training and runtime agree.
    image_height: int = 0
    image_width: int = 0
    # Conditioning.
    n_spr_levels: int = II("data.labels.n_spr_bins")
    encoder_id: str = ""  # instruction-embedding cache; empty: the embed section's text encoder
    # Loss and optimisation (paper: Adam, lr 1e-5, beta 10).
    beta: float = 10.0
    loss_weights: QuantityLossWeights = field(default_factory=QuantityLossWeights)
    lr: float = 1.0e-5
    weight_decay: float = 0.0
    # Training only: Gaussian noise (in normalised units) on the follower state the model sees, so it cannot
    # lean on the state alone (with the velocity, "continue as before" predicts the next step well and then
    # misses every turn of the demonstration in closed loop). The targets stay relative to the true state.
    state_noise_std: float = 0.0
    # Training only: every camera image shifted by up to this many pixels in x and y (its edge repeated), each
    # image of a batch on its own (bihil/policy/image_shift.py; at the model's image size). 0: none. Balls, 4 px
    # (2026-12-23, docs/results.md): Bi-HIL 0 / 40 against 20 / 40 without, the first pick made in 8 of 40 (not
    # tested why; both cameras are fixed to the scene or the hand, so a ball's place in the frame is itself the
    # grasp cue that a shift moves). Off by default.
    image_shift_px: int = 0
    # Training only: each sample's SPR level moves by a uniform integer in [-k, k] (clamped to the levels).
    # At run time the level comes from the high level's estimate at 1 Hz, held between its ticks (off by a
    # level or two), and a low level that reads its exact phase from the training SPR holds still when the
    # estimate stops advancing (the arm off the demonstrations' path: the estimate stays mid-subtask).
    spr_jitter_levels: int = 0
    norm_std_floor: float = 1.0e-4  # a (near-)constant joint channel is not blown up by normalisation
    schedule: ScheduleConfig = field(default_factory=_low_schedule)
    # Samples: every sample_stride-th 100 Hz step of every DABI copy (1: all).
    sample_stride: int = 1
    val_sample_stride: int = 50  # validation reads fewer samples (held-out parent episodes)
    val_max_samples: int = 512
    val_batch_size: int = 32
    # Inference at 100 Hz: query the model every execute_horizon steps (<= chunk_size); with temporal
    # ensembling every step's action averages all chunks that cover it, weights exp(-ensemble_k * i),
    # i = 0 for the oldest (ACT).
    execute_horizon: int = 20
    temporal_ensemble: bool = False
    ensemble_k: float = 0.01
