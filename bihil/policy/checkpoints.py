"""Where a trained policy's checkpoints are and how one is read back: training writes them (bihil/train/loop.py),
the evaluation and the aggregation rounds load them, so the format is defined here, below both."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch

CHECKPOINT_DIR = "checkpoints"  # in a run dir
LAST = "last.pt"
BEST = "best.pt"
CHECKPOINT_FORMAT = 1  # bump when the checkpoint layout changes
POLICY_FILE = "policy.pt"  # the low level's exported policy, in its run dir


def checkpoint_dir(run_dir: str | Path) -> Path:
    return Path(run_dir) / CHECKPOINT_DIR


def load_checkpoint(path: str | Path, map_location: str | torch.device = "cpu", mmap: bool = False) -> dict[str, Any]:
    """A checkpoint written by `bihil.train.loop.save_checkpoint` (weights_only: no code runs while loading;
    `mmap`: the tensors memory-mapped, not read)."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such checkpoint")
    try:
        state = torch.load(path, map_location=map_location, weights_only=True, mmap=mmap)
    except Exception as err:  # truncated file, foreign pickle, ...
        raise RuntimeError(f"{path}: not a readable checkpoint ({type(err).__name__}: {err})") from err
    if not isinstance(state, dict) or state.get("format") != CHECKPOINT_FORMAT:
        raise RuntimeError(f"{path}: not a bihil checkpoint of format {CHECKPOINT_FORMAT}")
    return state


def checkpoint_step(path: str | Path) -> int:
    """The step a checkpoint holds, read without loading its tensors: what a resumed run starts from. For the stop
    message, which must name last.pt's step: a stop can fall between writing last.pt and the step_XXXXXXXX.pt copy
    of it (2-3 of 5 Ctrl-C runs of tests/test_faults.py said step 4 with step 6 in last.pt)."""
    return int(load_checkpoint(path, mmap=True)["step"])
