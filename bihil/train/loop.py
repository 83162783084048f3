"""The training loop both policies use: seeded, resumable, tracked, and data-parallel under torchrun.

    fit(model, loss_fn, train_data, optimizer, schedule, train_cfg, run_dir, val_fn=..., export=...)

- `loss_fn(model, batch) -> (loss, metrics)`: `model` is what to call (the DDP wrapper under torchrun,
  so call it, `model(...)`, rather than its submodules); metrics are scalars (floats or 0-d tensors).
- `val_fn(model) -> metrics | None`: runs on rank 0 with the bare model in eval mode under no_grad;
  its keys are logged as given (name them `val/...`).
- Sampling is by step, not by epoch: step s always sees the same batch for a given seed, so a resumed
  run draws exactly what the uninterrupted one would have (the checkpoint also restores the RNGs).
- Checkpoints (`<run_dir>/checkpoints/{last,best,step_XXXXXXXX}.pt`) hold plain tensors and
  containers only, so they load with `torch.load(weights_only=True)`.
- Only rank 0 shows progress, writes checkpoints and talks to MLflow (into the active run, if any:
  open one with `bihil.tracking.start_run`).
"""

from __future__ import annotations

import contextlib
import copy
import json
import logging
import math
import os
import random
import time
from collections.abc import Callable, Iterator, Mapping
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import mlflow
import numpy as np
import torch
from omegaconf import OmegaConf
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn
from torch import nn
from torch.nn.parallel import DistributedDataParallel
from torch.utils.data import DataLoader, Dataset, DistributedSampler

from bihil.atomic import atomic_path, atomic_write_text
from bihil.config.train import ScheduleConfig, TrainConfig
from bihil.policy.checkpoints import BEST, CHECKPOINT_FORMAT, LAST, checkpoint_dir, load_checkpoint
from bihil.stop import checkpoint_guard, raise_if_stopping
from bihil.train.distributed import (
    DistContext,
    all_reduce_mean,
    init_distributed,
    resolve_device,
    shutdown_distributed,
)

LossFn = Callable[[nn.Module, Any], tuple[torch.Tensor, Mapping[str, Any]]]
ValFn = Callable[[nn.Module], Mapping[str, float] | None]
# Given the trained bare model, the module to log as the MLflow model and a tuple of example input
# tensors (pt2 export traces it; a batch > 1 keeps the batch dimension dynamic).
ExportFn = Callable[[nn.Module], tuple[nn.Module, tuple[torch.Tensor, ...]]]

MAX_TAG_CHARS = 5000  # MLflow tag values are limited (8000); keep the message short of it
_log = logging.getLogger(__name__)


@dataclass
class FitResult:
    step: int  # optimizer steps done in total
    resumed_from: int  # 0 for a fresh run
    train_metrics: dict[str, float]  # the last logging interval's means
    val_metrics: dict[str, float]  # the last validation
    best_val: float | None  # best `schedule.val_metric` seen (None without validation)
    last_checkpoint: Path | None
    best_checkpoint: Path | None
    model_uri: str | None  # the logged MLflow model, when there was an active run
    history: list[dict[str, float]] = field(default_factory=list)  # {"step", metric...} per log
    seconds: float = 0.0  # wall time of this call's training steps
    # No step to do: a finished run resumed (a cached or no-op rerun). What it logged to MLflow then stands
    # and is not logged again (`logged`).
    nothing_new: bool = False


def _as(cls: type, cfg: Any) -> Any:
    """A dataclass config from a dict, a DictConfig or the dataclass itself (schema-checked)."""
    if isinstance(cfg, cls):
        return cfg
    merged = OmegaConf.merge(OmegaConf.structured(cls), cfg if cfg is not None else {})
    return OmegaConf.to_object(merged)


LR_DECAYS = ("constant", "cosine")


def lr_factor(step: int, sched: ScheduleConfig) -> float:
    """The multiplier of the optimizer's lr for the update at 0-based `step`: linear warm-up to 1 over
    `warmup_steps`, then 1 (constant) or a cosine from 1 to `min_lr_ratio` at the last step. A pure
    function of the step, so a resumed run continues the same curve."""
    if sched.lr_decay not in LR_DECAYS:
        raise ValueError(f"schedule.lr_decay: {sched.lr_decay!r} is not one of {LR_DECAYS}")
    if sched.warmup_steps > 0 and step < sched.warmup_steps:
        return (step + 1) / sched.warmup_steps
    if sched.lr_decay == "constant":
        return 1.0
    span = max(sched.steps - 1 - sched.warmup_steps, 1)
    progress = min(max(step - sched.warmup_steps, 0) / span, 1.0)
    return sched.min_lr_ratio + (1.0 - sched.min_lr_ratio) * 0.5 * (1.0 + math.cos(math.pi * progress))


def available_cores() -> int:
    """The CPU cores this process may run on (its affinity mask; all of the machine's without one)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # no affinity masks on this platform
        return max(1, os.cpu_count() or 1)


def resolve_num_threads(num_threads: int) -> int:
    """The torch intra-op threads a training runs with: `train.num_threads`, or (0) every core this process
    may use. The thread count splits the reductions of the matmuls and convolutions, so it changes the
    trained weights: a tiny low-level training (test profile, 24 steps) gave other weights with 2 threads
    than with 1, and the same weights each time at the same count (tests/test_determinism.py)."""
    if num_threads < 0:
        raise ValueError(f"train.num_threads={num_threads}: must be >= 0 (0: every core of this machine)")
    return num_threads if num_threads > 0 else available_cores()


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


# --- RNG state as plain tensors (weights_only checkpoints refuse numpy arrays and tuples of them) ---


def rng_state() -> dict[str, Any]:
    np_state = np.random.get_state()
    py_version, py_internal, py_gauss = random.getstate()
    state: dict[str, Any] = {
        "torch": torch.get_rng_state(),
        "numpy_keys": torch.from_numpy(np_state[1].astype(np.int64)),
        "numpy_pos": int(np_state[2]),
        "numpy_has_gauss": int(np_state[3]),
        "numpy_gauss": float(np_state[4]),
        "python_version": int(py_version),
        "python_internal": torch.tensor(py_internal, dtype=torch.int64),
        "python_gauss": py_gauss,
    }
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: Mapping[str, Any]) -> None:
    torch.set_rng_state(state["torch"])
    np.random.set_state(
        (
            "MT19937",
            state["numpy_keys"].numpy().astype(np.uint32),
            state["numpy_pos"],
            state["numpy_has_gauss"],
            state["numpy_gauss"],
        )
    )
    internal = tuple(int(v) for v in state["python_internal"].tolist())
    random.setstate((state["python_version"], internal, state["python_gauss"]))
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


# --- sampling by step ---


class StepBatchSampler:
    """Batches of indices forever, epoch after epoch, from step `start_step` on.

    Each epoch is a DistributedSampler permutation (seeded by `seed` and the epoch; this rank's shard;
    a world of 1 off torchrun), cut into full batches. Skipping to a step skips indices only, no data."""

    def __init__(self, n: int, batch_size: int, seed: int, rank: int, world_size: int, start_step: int = 0) -> None:
        self.sampler = DistributedSampler(
            range(n), num_replicas=world_size, rank=rank, shuffle=True, seed=seed, drop_last=True
        )
        self.batch_size = batch_size
        self.batches_per_epoch = len(self.sampler) // batch_size
        if self.batches_per_epoch == 0:
            raise ValueError(
                f"training data has {n} samples, fewer than one batch of {batch_size} per process "
                f"(world size {world_size}): lower the schedule's batch_size"
            )
        self.start_step = start_step

    def __iter__(self) -> Iterator[list[int]]:
        epoch, skip = divmod(self.start_step, self.batches_per_epoch)
        while True:
            self.sampler.set_epoch(epoch)
            indices = list(self.sampler)
            for b in range(skip, self.batches_per_epoch):
                yield indices[b * self.batch_size : (b + 1) * self.batch_size]
            skip = 0
            epoch += 1


def to_device(batch: Any, device: torch.device) -> Any:
    """Move every tensor in nested dicts / lists / tuples to `device`."""
    if isinstance(batch, torch.Tensor):
        return batch.to(device, non_blocking=True)
    if isinstance(batch, Mapping):
        return {k: to_device(v, device) for k, v in batch.items()}
    if isinstance(batch, list | tuple):
        return type(batch)(to_device(v, device) for v in batch)
    return batch


# --- checkpoints ---


def save_checkpoint(
    path: Path,
    model: nn.Module,
    optimizer: torch.optim.Optimizer,
    step: int,
    best_val: float | None,
    extra: Mapping[str, Any] | None = None,
) -> None:
    state = {
        "format": CHECKPOINT_FORMAT,
        "model": model.state_dict(),
        "optimizer": optimizer.state_dict(),
        "step": step,
        "best_val": math.nan if best_val is None else float(best_val),
        "rng": rng_state(),
        "extra": dict(extra or {}),
    }
    with atomic_path(path) as tmp:
        torch.save(state, tmp)


def _prune(ckpt_dir: Path, keep: int) -> None:
    steps = sorted(ckpt_dir.glob("step_*.pt"))
    for old in steps[: max(len(steps) - keep, 0)]:
        old.unlink(missing_ok=True)


# --- the loop ---


def _scalar(v: Any) -> torch.Tensor:
    return v.detach().float() if isinstance(v, torch.Tensor) else torch.tensor(float(v))


LOGGED_FILE = "mlflow_logged.json"  # in checkpoints/: what this run dir's MLflow run already holds


def _logged_path(run_dir: str | Path) -> Path:
    return checkpoint_dir(run_dir) / LOGGED_FILE


def logged(run_dir: str | Path, what: str, step: int) -> Any:
    """What `mark_logged(run_dir, what, step, value)` stored, if it was for the active MLflow run at this
    step; None otherwise (then it is logged again: a run stopped before it logged everything completes)."""
    run = mlflow.active_run()
    try:
        doc = json.loads(_logged_path(run_dir).read_text())
    except (OSError, ValueError):
        return None
    entry = doc.get(what) if isinstance(doc, dict) and run is not None else None
    if isinstance(entry, dict) and entry.get("run_id") == run.info.run_id and entry.get("step") == step:
        return entry.get("value", True)
    return None


def mark_logged(run_dir: str | Path, what: str, step: int, value: Any = True) -> None:
    """Remember that the active MLflow run holds `what` (the model, the final metrics) of `step`."""
    run = mlflow.active_run()
    if run is None:
        return
    path = _logged_path(run_dir)
    try:
        doc = json.loads(path.read_text())
    except (OSError, ValueError):
        doc = {}
    doc[what] = {"run_id": run.info.run_id, "step": step, "value": value}
    atomic_write_text(path, json.dumps(doc, indent=1))


def _log_mlflow(metrics: Mapping[str, float], step: int) -> None:
    if mlflow.active_run() is not None and metrics:
        mlflow.log_metrics({k: float(v) for k, v in metrics.items()}, step=step)


def fit(
    model: nn.Module,
    loss_fn: LossFn,
    train_data: Dataset,
    optimizer: torch.optim.Optimizer,
    schedule: ScheduleConfig | Mapping[str, Any],
    train_cfg: TrainConfig | Mapping[str, Any],
    run_dir: str | Path,
    *,
    val_fn: ValFn | None = None,
    collate_fn: Callable[[list[Any]], Any] | None = None,
    export: ExportFn | None = None,
    model_name: str = "model",
    extra_state: Callable[[], Mapping[str, Any]] | None = None,
) -> FitResult:
    """Train `model` for `schedule.steps` optimizer steps (continuing from last.pt when resuming).

    `optimizer` must be built over `model.parameters()`; the model is moved to the device in place, so
    the optimizer keeps pointing at its parameters. `extra_state()` adds plain data (e.g. normalisation
    statistics kept outside the model) to every checkpoint under "extra"."""
    sched: ScheduleConfig = _as(ScheduleConfig, schedule)
    tcfg: TrainConfig = _as(TrainConfig, train_cfg)
    if sched.steps <= 0 or sched.batch_size <= 0 or sched.log_interval <= 0:
        raise ValueError(f"schedule: steps, batch_size and log_interval must be positive, got {sched}")
    lr_factor(0, sched)  # an unknown lr_decay fails here, before any work
    if sched.warmup_steps < 0 or not 0.0 <= sched.min_lr_ratio <= 1.0:
        raise ValueError(f"schedule: warmup_steps must be >= 0 and min_lr_ratio in [0, 1], got {sched}")

    # Always set (and restored after): a count left in the process by earlier work (the evaluation's
    # eval.torch_threads, another training) must not decide the weights.
    threads_before = torch.get_num_threads()
    torch.set_num_threads(resolve_num_threads(tcfg.num_threads))
    local_rank = int(os.environ.get("LOCAL_RANK", "0"))
    device = resolve_device(tcfg.device, local_rank)
    ctx: DistContext = init_distributed(device, tcfg.ddp_backend)
    try:
        return _fit(
            model, loss_fn, train_data, optimizer, sched, tcfg, Path(run_dir), device, ctx,
            val_fn, collate_fn, export, model_name, extra_state,
        )  # fmt: skip
    finally:
        shutdown_distributed(ctx)
        torch.set_num_threads(threads_before)


def _fit(
    model: nn.Module,
    loss_fn: LossFn,
    train_data: Dataset,
    optimizer: torch.optim.Optimizer,
    sched: ScheduleConfig,
    tcfg: TrainConfig,
    run_dir: Path,
    device: torch.device,
    ctx: DistContext,
    val_fn: ValFn | None,
    collate_fn: Callable[[list[Any]], Any] | None,
    export: ExportFn | None,
    model_name: str,
    extra_state: Callable[[], Mapping[str, Any]] | None,
) -> FitResult:
    for group in optimizer.param_groups:  # the schedule scales this; a checkpoint brings back its own copy
        group.setdefault("initial_lr", group["lr"])
    # Each rank its own stream of dropout / noise; rank 0 reproduces a single-process run.
    seed_everything(tcfg.seed + ctx.rank)
    model.to(device)
    ckpt_dir = checkpoint_dir(run_dir)
    start_step, best_val = 0, None
    last_path = ckpt_dir / LAST
    if tcfg.resume and last_path.exists():
        state = load_checkpoint(last_path, map_location=device)
        model.load_state_dict(state["model"])
        optimizer.load_state_dict(state["optimizer"])
        start_step = int(state["step"])
        best_val = None if math.isnan(state["best_val"]) else float(state["best_val"])
        if ctx.rank == 0:
            set_rng_state(state["rng"])
        else:
            seed_everything(tcfg.seed + ctx.rank + start_step)
    main = ctx.is_main
    tracking = main and mlflow.active_run() is not None
    if tracking:
        n_params = sum(p.numel() for p in model.parameters())
        fit_params = {f"fit.{k}": v for k, v in asdict(sched).items()}
        fit_params.update({"fit.n_parameters": n_params, "fit.world_size": ctx.world_size})
        fit_params["fit.device"] = str(device)
        # What the weights depend on besides the config and the data: the thread count and the CPU kernels
        # torch dispatches to (ATEN_CPU_CAPABILITY=default instead of avx2 gave other weights too).
        fit_params["fit.num_threads"] = torch.get_num_threads()
        fit_params["fit.cpu_capability"] = torch.backends.cpu.get_cpu_capability()
        with contextlib.suppress(mlflow.exceptions.MlflowException):  # same keys on resume
            mlflow.log_params({k: str(v) for k, v in fit_params.items()})

    net: nn.Module = model
    if ctx.enabled:
        net = DistributedDataParallel(model, device_ids=[device.index] if device.type == "cuda" else None)

    sampler = StepBatchSampler(
        len(train_data),
        sched.batch_size,
        tcfg.seed,
        ctx.rank,
        ctx.world_size,
        start_step,  # type: ignore[arg-type]
    )
    loader = DataLoader(
        train_data,
        batch_sampler=sampler,  # type: ignore[arg-type]
        num_workers=tcfg.num_workers,
        collate_fn=collate_fn,
        pin_memory=device.type == "cuda",
        persistent_workers=tcfg.num_workers > 0,
        generator=torch.Generator().manual_seed(tcfg.seed + start_step),
    )
    autocast = (
        torch.autocast(device.type, dtype=getattr(torch, tcfg.amp_dtype))
        if tcfg.amp_dtype
        else contextlib.nullcontext()
    )

    result = FitResult(start_step, start_step, {}, {}, best_val, None, None, None)
    sums: dict[str, torch.Tensor] = {}
    count = 0
    t0 = time.perf_counter()
    t_interval = t0
    progress = Progress(
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("{task.fields[info]}"),
        TimeRemainingColumn(),
        disable=not (main and tcfg.progress),
    )

    def validate(done: int) -> None:
        if val_fn is None:
            return
        model.eval()
        with torch.no_grad(), autocast:
            metrics = val_fn(model)
        model.train()
        if not metrics:
            return
        result.val_metrics = {k: float(v) for k, v in metrics.items()}
        _log_mlflow(result.val_metrics, done)
        value = result.val_metrics.get(sched.val_metric)
        if value is not None and (result.best_val is None or value < result.best_val):
            result.best_val = value
            save_checkpoint(ckpt_dir / BEST, model, optimizer, done, value, extra_state() if extra_state else None)
            result.best_checkpoint = ckpt_dir / BEST

    with progress:
        bar = progress.add_task(model_name, total=sched.steps, completed=start_step, info="")
        batches = iter(loader)
        model.train()
        for step in range(start_step, sched.steps):
            raise_if_stopping(model_name)  # a worker thread the signal does not reach stops here
            batch = to_device(next(batches), device)
            with autocast:
                loss, metrics = loss_fn(net, batch)
            if not torch.isfinite(loss.detach()).all():
                raise FloatingPointError(f"{model_name}: loss is {loss.item()} at step {step} (run_dir {run_dir})")
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            factor = lr_factor(step, sched)
            for group in optimizer.param_groups:
                group["lr"] = group["initial_lr"] * factor
            if sched.grad_clip_norm > 0:
                torch.nn.utils.clip_grad_norm_(model.parameters(), sched.grad_clip_norm)
            optimizer.step()

            # Accumulate as tensors: no device sync per step, only at logging time.
            for k, v in {"train/loss": loss, **{f"train/{k}": v for k, v in metrics.items()}}.items():
                sums[k] = sums.get(k, 0.0) + _scalar(v)
            count += 1
            done = step + 1
            last = done == sched.steps

            if done % sched.log_interval == 0 or last:
                now = time.perf_counter()
                means = {k: float(v) / count for k, v in sums.items()}
                means["train/steps_per_s"] = count / max(now - t_interval, 1e-9)
                means["train/lr"] = float(optimizer.param_groups[0]["lr"])
                means = all_reduce_mean(means, ctx, device)
                sums, count, t_interval = {}, 0, now
                result.train_metrics = means
                if main:
                    result.history.append({"step": float(done), **means})
                    if tracking:
                        _log_mlflow(means, done)
                    progress.update(bar, completed=done, info=f"loss {means['train/loss']:.4f}")
            if main and ((sched.val_interval and done % sched.val_interval == 0) or last):
                validate(done)
            if main and ((sched.checkpoint_interval and done % sched.checkpoint_interval == 0) or last):
                extra = extra_state() if extra_state else None
                # No checkpoint once a stop has begun (bihil/stop.py): the stop message names the last one.
                with checkpoint_guard():
                    raise_if_stopping(model_name)
                    save_checkpoint(last_path, model, optimizer, done, result.best_val, extra)
                    if tcfg.keep_checkpoints > 0:
                        save_checkpoint(
                            ckpt_dir / f"step_{done:08d}.pt", model, optimizer, done, result.best_val, extra
                        )
                        _prune(ckpt_dir, tcfg.keep_checkpoints)
                result.last_checkpoint = last_path
            result.step = done
    result.seconds = time.perf_counter() - t0
    if start_step >= sched.steps and main:
        result.last_checkpoint = last_path  # nothing left to do: the finished run's checkpoint stands
    if main and (ckpt_dir / BEST).exists():
        result.best_checkpoint = ckpt_dir / BEST

    result.nothing_new = start_step >= sched.steps
    earlier = logged(run_dir, "model", result.step) if tracking and result.nothing_new else None
    if earlier is not None:
        result.model_uri = str(earlier)  # the finished run's model is in MLflow already: log nothing new
    elif tracking and tcfg.log_model:
        try:
            result.model_uri = log_model(model, export, model_name)
            mark_logged(run_dir, "model", result.step, result.model_uri)
        except Exception as err:  # the trained weights are in the checkpoint: do not lose the run over this
            msg = f"{model_name}: logging the MLflow model failed ({type(err).__name__}: {err})"
            _log.warning("%s; the weights are in %s", msg, result.last_checkpoint)
            mlflow.set_tag("model_log_error", msg[:MAX_TAG_CHARS])
    return result


def log_model(model: nn.Module, export: ExportFn | None, name: str) -> str:
    """Log the trained model into the active run: torch.export (pt2, no pickle) when `export` gives
    a module and example inputs, else a pickled module (loading it needs
    MLFLOW_ALLOW_MODEL_CODE_EXECUTION=true, MLflow's guard against code in pickles)."""
    import mlflow.pytorch

    was_training = model.training
    model.eval()
    reqs = [f"torch=={torch.__version__.split('+')[0]}"]
    try:
        if export is not None:
            module, example = export(model)
            # Exported on CPU from a copy: MLflow traces with CPU tensors, and the caller keeps its model.
            module = copy.deepcopy(module).cpu().eval()
            arrays = tuple(t.detach().cpu().numpy() for t in example)
            with torch.no_grad():
                out = module(*(torch.from_numpy(a) for a in arrays))
            info = mlflow.pytorch.log_model(
                module,
                name=name,
                input_example=arrays,
                signature=_tensor_signature(arrays, out),
                serialization_format="pt2",
                pip_requirements=reqs,
            )
        else:
            info = mlflow.pytorch.log_model(
                copy.deepcopy(model).cpu(), name=name, serialization_format="pickle", pip_requirements=reqs
            )
    finally:
        model.train(was_training)
    return info.model_uri


def _tensor_signature(inputs: tuple[np.ndarray, ...], output: Any) -> Any:
    """pt2 logging wants a TensorSpec signature; dim 0 is the (dynamic) batch."""
    from mlflow.models import ModelSignature
    from mlflow.types.schema import Schema, TensorSpec

    def spec(a: np.ndarray, name: str | None) -> TensorSpec:
        return TensorSpec(a.dtype, (-1, *a.shape[1:]), name)

    names = [None] if len(inputs) == 1 else [f"input_{i}" for i in range(len(inputs))]
    outputs = None
    if isinstance(output, torch.Tensor):
        outputs = Schema([spec(output.detach().cpu().numpy(), None)])
    return ModelSignature(inputs=Schema([spec(a, n) for a, n in zip(inputs, names, strict=True)]), outputs=outputs)
