"""Config of the high-level policy (command, SPR, keyframes).

The paper's constants (Bi-HIL, "Training Setting"): window N = 5 frames per camera (history 4 + current)
at f_h = 1 Hz, at most K_max = 8 memory keyframes, loss weights all 1, Adam with lr 1e-4. The model size,
the memory's threshold and clustering distance and the training-time memory noise are not given in the
paper: the values here are this project's choices (see `conf/profile/*.yaml`)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Optional  # noqa: UP035  (OmegaConf's structured configs read Optional, not `X | None`)

from bihil.config.train import ScheduleConfig


def _schedule() -> ScheduleConfig:
    # Validation is an offline rollout over held-out episodes; best.pt keeps the lowest command error.
    return ScheduleConfig(
        steps=3000, batch_size=64, val_interval=500, checkpoint_interval=500, grad_clip_norm=1.0,
        val_metric="val/cmd_err",
    )  # fmt: skip


@dataclass
class HighLevelConfig:
    # Inputs (paper): N frames per camera, one every 1 / rate_hz seconds, plus up to k_max keyframes.
    window: int = 5
    rate_hz: float = 1.0
    k_max: int = 8
    # The follower's own state as an input beside the images (not in the paper, whose high level sees images
    # only): these quantities (`position` | `velocity` | `effort`, as recorded) of the joints `state_joints`
    # (indices into the followers' joints, every follower in the recording's order; null: all of them), one token
    # per window frame, z-scored by the training episodes' mean / std (std at least `state_std_floor`). What a
    # real robot has; meant for the grasp: a gripper shut on nothing closes further, and pushes less, than one
    # shut on a ball. Empty: images only. balls, the gripper's angle and torque (`[position, effort]`, joints `[4]`),
    # trained on recordings with fumbled picks, 40 trials of stream 20261231: 26 / 40 over the default's low level
    # against 28 / 40 for the images-only default; it sees a miss and commands the pick again, but that low level
    # does not re-pick from where the miss leaves the arm (docs/results.md, 2026-12-24 from 18:03).
    state_quantities: list[str] = field(default_factory=list)
    state_joints: Optional[list[int]] = None  # noqa: UP045
    state_std_floor: float = 1.0e-3
    # Ablations (paper's "Model Comparison" table): keyframe memory + keyframe head, SPR head.
    use_keyframes: bool = True
    use_spr: bool = True
    # Transformer encoder (not given in the paper).
    d_model: int = 256
    n_layers: int = 4
    n_heads: int = 8
    ff_dim: int = 1024
    dropout: float = 0.1
    # Loss L = w_cmd CE + w_prog MAE + w_kf weighted BCE (paper: all 1).
    w_cmd: float = 1.0
    w_prog: float = 1.0
    w_kf: float = 1.0
    # Positive-class weight of the keyframe BCE; None: n_negative / n_positive of the training windows.
    kf_pos_weight: Optional[float] = None  # noqa: UP045
    # A window frame is a keyframe target when it lies this close to the end of a subtask.
    kf_label_radius_s: float = 0.5
    # Keyframe memory (paper: threshold O_th, 1-D single linkage with a fixed temporal distance, K_max).
    kf_threshold: float = 0.5
    cluster_distance_s: float = 1.5
    memory_keep: str = "latest"  # which keyframes survive the K_max limit: latest | earliest
    # How a tick's command is read from the command head: `argmax` over every subtask (the paper), or
    # `ordered`: the task's subtasks run in order, so the command either stays or moves on to the next one,
    # whichever of the two the head rates higher (it never skips ahead nor goes back).
    command_decoding: str = "argmax"
    # Training-time input noise: Gaussian, this many per-dimension stds of the training embeddings (0: off).
    # On synthetic 100 Hz episodes (quick profile, 3000 steps) 0.5 raised held-out keyframe recall 0.86 -> 0.94.
    emb_noise: float = 0.5
    # Training-time memory input: the labelled keyframes with noise like the running memory's.
    mem_drop_prob: float = 0.1  # a keyframe the running memory missed
    mem_spurious_prob: float = 0.05  # per sample: one false keyframe at a random earlier frame
    mem_jitter_ticks: int = 1  # a cluster median off by up to this many ticks
    mem_max_delay_ticks: int = 1  # a keyframe that enters memory up to this many ticks late
    # Optimisation (paper: Adam, lr 1e-4); steps, batch and intervals for the shared loop.
    lr: float = 1.0e-4
    schedule: ScheduleConfig = field(default_factory=_schedule)
    # Held-out evaluation: offline rollouts at this many phases of the 1 Hz grid per episode.
    eval_phases: int = 2
    kf_tolerance_s: float = 1.0  # a predicted keyframe within this of a subtask end counts as a hit
    encoder_id: str = ""  # embedding cache to read; empty: the embed section's image encoder
