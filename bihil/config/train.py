"""Config of the training loop both policies share (`bihil/train/loop.py`).

Two parts: `TrainConfig` (the root `train` section) says how a machine trains: device, workers, seed,
resume, distributed backend; `ScheduleConfig` (one per policy, e.g. `low.schedule`) says how long and
how often: steps, batch size, logging / validation / checkpoint intervals. A policy's schedule differs
from the other's; the machine settings do not."""

from __future__ import annotations

from dataclasses import dataclass

from omegaconf import II


@dataclass
class TrainConfig:
    device: str = "auto"  # auto (cuda if available, else cpu) | cpu | cuda | cuda:N
    num_workers: int = 0  # DataLoader worker processes; 0 decodes in the training process
    # torch intra-op threads. The weights depend on it, so it is a fixed count: a training in the pipeline's
    # workers, one run alone (flows/train.py) and the aggregate stage's rounds all use it and train the same
    # weights on any machine with the same CPU kernels (tests/test_determinism.py). 0: every core (alone) or
    # the cores shared out (pipeline workers): faster on an idle machine, but other weights on another
    # machine and alone than in the pipeline. 1 also avoids OpenMP threads spinning against each other on a
    # shared machine (measured here: 10-50x slower steps at 2 of 2).
    num_threads: int = 1
    seed: int = II("seed")  # seeds torch, numpy, python and the sampling order
    resume: bool = True  # continue from <run_dir>/checkpoints/last.pt when it exists
    keep_checkpoints: int = 2  # step checkpoints kept besides last.pt and best.pt (0: only those)
    ddp_backend: str = "auto"  # under torchrun: auto (nccl on cuda, gloo on cpu) | gloo | nccl
    amp_dtype: str = ""  # autocast dtype on cuda ("bfloat16"); empty: full precision
    progress: bool = True  # rich progress bar on rank 0
    log_model: bool = True  # log the final model as an MLflow model


@dataclass
class ScheduleConfig:
    steps: int = 1000  # optimizer steps in total (a resumed run counts the steps already done)
    batch_size: int = 32  # per process; under DDP the global batch is batch_size * world size
    log_interval: int = 20  # steps between metric logs (averaged over the interval)
    val_interval: int = 200  # steps between validations (0: only at the end)
    checkpoint_interval: int = 200  # steps between checkpoints (0: only at the end)
    grad_clip_norm: float = 0.0  # clip the gradient's global norm to this (0: no clipping)
    val_metric: str = "val/loss"  # the validation metric that picks best.pt (lower is better)
    # Learning rate over the steps (`bihil.train.loop.lr_factor`): a linear warm-up from 0 over warmup_steps,
    # then constant or a cosine decay to min_lr_ratio x the optimizer's lr at the last step.
    warmup_steps: int = 0
    lr_decay: str = "constant"  # constant | cosine
    min_lr_ratio: float = 0.0
