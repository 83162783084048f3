"""Offline rollout of the high-level policy alone along recorded episodes, at its rate, with its own
keyframe memory (`HighLevelStepper`, the code the closed-loop runner uses), its metrics and a plot like
the paper's figure (predicted subtask and SPR over time, keyframes in red, ground truth beside it).

Metrics over held-out episodes:
- `cmd_acc`: fraction of ticks whose predicted subtask is the labelled one; `cmd_acc_second_half` over the
  ticks in the second half of each episode (where the Left/Right history matters), `cmd_err` = 1 - acc.
- `spr_mae`: mean |predicted - labelled SPR| over ticks (variants with an SPR head).
- `kf_recall`: fraction of subtask ends with a memory keyframe (any cluster median, before the K_max
  limit) within `kf_tolerance_s`; `kf_precision`: fraction of those keyframes within it of a subtask end
  (variants with keyframes)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from bihil.atomic import atomic_path
from bihil.policy.high_level import HighLevelPolicy, HighLevelStepper
from bihil.train.high_level_dataset import EpisodeSeries, stride_frames


@dataclass
class EpisodeRollout:
    episode_id: str
    phase: int  # the first tick's frame
    frame_rate_hz: float
    n_frames: int
    frames: np.ndarray  # (T,) current frame per tick
    true_subtask: np.ndarray  # (T,)
    pred_subtask: np.ndarray  # (T,)
    true_spr: np.ndarray  # (T,)
    pred_spr: np.ndarray | None  # (T,)
    keyframes: list[int]  # every memory keyframe at the end (cluster medians, before the K_max limit)
    memory: list[int]  # the memory at the end (after the K_max limit)
    subtask_ends: np.ndarray  # labelled ends of completed subtasks
    uses_keyframes: bool  # the policy ran a keyframe memory

    @property
    def seconds(self) -> np.ndarray:
        return self.frames / self.frame_rate_hz


@torch.no_grad()
def rollout_episode(
    model: HighLevelPolicy,
    high: Mapping[str, Any],
    episode: EpisodeSeries,
    phase: int = 0,
    device: str = "cpu",
) -> EpisodeRollout:
    """Run the policy at `high.rate_hz` along a recorded episode, starting at frame `phase`."""
    stride = stride_frames(episode.frame_rate_hz, high["rate_hz"])
    if not 0 <= phase < min(stride, episode.n_frames):
        raise ValueError(f"high_level rollout: phase {phase} outside [0, {stride}) for episode {episode.episode_id}")
    stepper = HighLevelStepper(model, high, episode.frame_rate_hz, device)
    frames = np.arange(phase, episode.n_frames, stride)
    pred, spr = [], []
    if model.state_dim and episode.state is None:
        raise ValueError(
            f"high_level rollout: episode {episode.episode_id} has no follower state; the policy takes one"
        )
    for f in frames:
        out = stepper.step(int(f), episode.embeddings[f], episode.state[f] if model.state_dim else None)
        pred.append(out.subtask_index)
        spr.append(out.spr)
    memory = stepper.memory
    return EpisodeRollout(
        episode_id=episode.episode_id,
        phase=phase,
        frame_rate_hz=episode.frame_rate_hz,
        n_frames=episode.n_frames,
        frames=frames,
        true_subtask=episode.subtask[frames],
        pred_subtask=np.asarray(pred),
        true_spr=episode.spr[frames],
        pred_spr=np.asarray(spr, dtype=np.float32) if model.use_spr else None,
        keyframes=memory.all_keyframes() if memory is not None else [],
        memory=memory.keyframes() if memory is not None else [],
        subtask_ends=episode.subtask_ends,
        uses_keyframes=memory is not None,
    )


def rollout_phases(n_phases: int, stride: int) -> list[int]:
    """`n_phases` start frames spread evenly over one tick (phase 0 first)."""
    n = max(1, min(n_phases, stride))
    return [int(round(i * stride / n)) for i in range(n)]


def rollout_episodes(
    model: HighLevelPolicy, high: Mapping[str, Any], episodes: Sequence[EpisodeSeries], device: str = "cpu"
) -> list[EpisodeRollout]:
    out = []
    for ep in episodes:
        stride = stride_frames(ep.frame_rate_hz, high["rate_hz"])
        for phase in rollout_phases(high["eval_phases"], stride):
            if phase < ep.n_frames:
                out.append(rollout_episode(model, high, ep, phase, device))
    return out


def keyframe_hits(predicted: Sequence[int], ends: Sequence[int], tolerance: float) -> tuple[int, int]:
    """(ends with a predicted keyframe within `tolerance`, predicted keyframes within it of an end)."""
    p, e = np.asarray(predicted, dtype=np.float64), np.asarray(ends, dtype=np.float64)
    if p.size == 0 or e.size == 0:
        return 0, 0
    d = np.abs(p[:, None] - e[None, :])
    return int((d.min(0) <= tolerance).sum()), int((d.min(1) <= tolerance).sum())


def rollout_metrics(rollouts: Sequence[EpisodeRollout], kf_tolerance_s: float) -> dict[str, float]:
    if not rollouts:
        raise ValueError("high_level rollout: no rollouts to score")
    correct = np.concatenate([r.pred_subtask == r.true_subtask for r in rollouts])
    late = np.concatenate([r.frames >= r.n_frames / 2 for r in rollouts])
    metrics = {
        "cmd_acc": float(correct.mean()),
        "cmd_err": float(1.0 - correct.mean()),
        "cmd_acc_second_half": float(correct[late].mean()) if late.any() else float("nan"),
        "cmd_acc_first_half": float(correct[~late].mean()) if (~late).any() else float("nan"),
    }
    if all(r.pred_spr is not None for r in rollouts):
        metrics["spr_mae"] = float(np.mean(np.concatenate([np.abs(r.pred_spr - r.true_spr) for r in rollouts])))
    if all(r.uses_keyframes for r in rollouts):
        n_ends = n_pred = recalled = precise = 0
        for r in rollouts:
            rec, pre = keyframe_hits(r.keyframes, r.subtask_ends, kf_tolerance_s * r.frame_rate_hz)
            recalled, precise = recalled + rec, precise + pre
            n_ends, n_pred = n_ends + len(r.subtask_ends), n_pred + len(r.keyframes)
        metrics["kf_recall"] = recalled / n_ends if n_ends else float("nan")
        metrics["kf_precision"] = precise / n_pred if n_pred else 0.0
        metrics["kf_per_end"] = n_pred / n_ends if n_ends else float("nan")
    return metrics


def plot_rollout(rollout: EpisodeRollout, subtask_names: Sequence[str], path: str | Path, title: str = "") -> Path:
    """The paper's figure for one episode: predicted subtask and SPR over time against the labels, memory
    keyframes as red lines. Written atomically as PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = rollout.seconds
    panels = 2 if rollout.pred_spr is not None else 1
    fig, axes = plt.subplots(panels, 1, figsize=(10, 3 + 2.2 * panels), sharex=True, squeeze=False)
    ax = axes[0, 0]
    ax.step(t, rollout.true_subtask, where="post", color="0.6", lw=3, label="labelled subtask")
    ax.step(t, rollout.pred_subtask, where="post", color="tab:blue", lw=1.5, label="predicted subtask")
    ax.set_yticks(range(len(subtask_names)), subtask_names, fontsize=7)
    ax.set_ylim(-0.5, len(subtask_names) - 0.5)
    ax.set_ylabel("subtask")
    if len(axes) > 1:
        bx = axes[1, 0]
        bx.plot(t, rollout.true_spr, color="0.6", lw=3, label="labelled SPR")
        bx.plot(t, rollout.pred_spr, color="tab:green", lw=1.5, label="predicted SPR")
        bx.set_ylim(-0.05, 1.05)
        bx.set_ylabel("SPR")
    for a in axes[:, 0]:
        for e in rollout.subtask_ends / rollout.frame_rate_hz:
            a.axvline(e, color="0.8", lw=0.8, ls=":")
        for i, k in enumerate(rollout.keyframes):
            a.axvline(k / rollout.frame_rate_hz, color="red", lw=1.2, label="keyframe" if i == 0 else None)
        a.legend(loc="upper left", fontsize=7)
    axes[-1, 0].set_xlabel("time [s]")
    fig.suptitle(title or f"{rollout.episode_id} (phase {rollout.phase})", fontsize=10)
    fig.tight_layout()
    path = Path(path)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=110)
    plt.close(fig)
    return path
