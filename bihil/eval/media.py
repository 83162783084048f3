"""A rollout's video (mp4 through imageio-ffmpeg) and its high-level plot (predicted subtask, SPR and
memory keyframes over time, against the subtasks the simulator's checks saw completed)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from bihil.atomic import atomic_path, temp_path_for

VIDEO_MACRO_BLOCK = 16  # H.264 encodes whole 16x16 blocks: frames are padded up to a multiple


class VideoWriter:
    """Frames in, an mp4 out; the file appears under its name only once closed (written to a temporary)."""

    def __init__(self, path: str | Path, fps: float, quality: int):
        import imageio.v2 as imageio

        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._tmp = temp_path_for(self.path).with_suffix(".mp4")  # ffmpeg picks the container by suffix
        self._writer = imageio.get_writer(
            str(self._tmp), fps=fps, codec="libx264", quality=quality, macro_block_size=1, pixelformat="yuv420p"
        )
        self.frames = 0

    def __call__(self, frame: np.ndarray) -> None:
        h, w = frame.shape[:2]
        ph, pw = -h % VIDEO_MACRO_BLOCK, -w % VIDEO_MACRO_BLOCK
        if ph or pw:
            frame = np.pad(frame, ((0, ph), (0, pw), (0, 0)))
        self._writer.append_data(np.ascontiguousarray(frame))
        self.frames += 1

    def close(self) -> Path | None:
        """The finished file (None when no frame came: nothing is left behind)."""
        self._writer.close()
        if not self.frames:
            self._tmp.unlink(missing_ok=True)
            return None
        self._tmp.replace(self.path)
        return self.path

    def abort(self) -> None:
        try:
            self._writer.close()
        finally:
            self._tmp.unlink(missing_ok=True)


def plot_trace(
    trace: Sequence[dict[str, Any]],
    subtask_names: Sequence[str],
    completed_at: Sequence[float],
    frame_rate_hz: float,
    path: str | Path,
    title: str = "",
) -> Path:
    """The paper's figure for a closed-loop rollout: the high level's subtask command and SPR per tick,
    its memory keyframes (red), and the subtask the simulator's checks say is active (grey)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if not trace:
        raise ValueError(f"{path}: no high-level ticks to plot (a variant without a high level?)")
    t = np.array([r["t"] for r in trace])
    pred = np.array([r["subtask_index"] for r in trace])
    active = np.searchsorted(np.asarray(completed_at, dtype=float), t, side="right")
    active = np.minimum(active, len(subtask_names) - 1)
    spr = [r.get("spr") for r in trace]
    has_spr = all(s is not None for s in spr)
    panels = 2 if has_spr else 1
    fig, axes = plt.subplots(panels, 1, figsize=(10, 3 + 2.2 * panels), sharex=True, squeeze=False)
    ax = axes[0, 0]
    ax.step(t, active, where="post", color="0.6", lw=3, label="active subtask (simulator checks)")
    ax.step(t, pred, where="post", color="tab:blue", lw=1.5, label="commanded subtask")
    ax.set_yticks(range(len(subtask_names)), subtask_names, fontsize=7)
    ax.set_ylim(-0.5, len(subtask_names) - 0.5)
    ax.set_ylabel("subtask")
    if has_spr:
        bx = axes[1, 0]
        bx.plot(t, np.asarray(spr, dtype=float), color="tab:green", lw=1.5, label="predicted SPR")
        bx.set_ylim(-0.05, 1.05)
        bx.set_ylabel("SPR")
    keyframes = list(trace[-1].get("memory") or [])
    for a in axes[:, 0]:
        for e in completed_at:
            a.axvline(e, color="0.8", lw=0.8, ls=":")
        for i, f in enumerate(keyframes):
            a.axvline(f / frame_rate_hz, color="red", lw=1.2, label="memory keyframe" if i == 0 else None)
        a.legend(loc="upper left", fontsize=7)
    axes[-1, 0].set_xlabel("time [s]")
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    path = Path(path)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=110)
    plt.close(fig)
    return path
