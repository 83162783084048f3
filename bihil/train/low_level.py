"""Training of the low-level policy on the shared loop (`bihil.train.loop.fit`).

    train_low_level(cfg, variant=None)    one variant (`low.variant` unless given) from the processed dataset

Data: the DABI table's train / val splits (by parent episode), instruction embeddings from the embedding
cache (variants with an instruction). Normalisation statistics come from the training split only. The
run directory ends with `policy.pt` (config + spec + weights, `load_policy`), checkpoints, and the MLflow
run holds params, metrics and the model (pt2, `LowLevelExport`)."""

from __future__ import annotations

import contextlib
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import mlflow
import numpy as np
import torch

from bihil.data.layout import DatasetLayout
from bihil.embed.stage import instruction_embeddings
from bihil.policy.checkpoints import POLICY_FILE
from bihil.policy.low_level import (
    LowLevelExport,
    LowLevelPolicy,
    PolicySpec,
    cvae_loss,
    example_inputs,
    get_variant,
    low_config,
    masked_l1,
    save_policy,
)
from bihil.runs_layout import RunsLayout
from bihil.tracking import is_main_process
from bihil.train.loop import FitResult, fit, logged, mark_logged
from bihil.train.low_level_dataset import LowLevelDataset, load_split

STAGE = "low"


@dataclass
class LowLevelResult:
    policy: LowLevelPolicy
    variant: str
    policy_path: Path
    fit: FitResult
    run_id: str | None = None


def default_run_dir(cfg: Mapping[str, Any], variant: str) -> Path:
    """The variant's run dir; training run `low.candidate` k > 0 has its own (`RunsLayout.low_candidate_dir`)."""
    return RunsLayout.from_config(cfg).low_candidate_dir(variant, int(cfg["low"].get("candidate", 0)))


def build_policy(low: Mapping[str, Any], data: LowLevelDataset) -> LowLevelPolicy:
    info = data.info()
    spec = PolicySpec(
        cameras=info.cameras,
        n_joints=info.n_joints,
        instruction_dim=info.instruction_dim,
        camera_height=info.image_height,
        camera_width=info.image_width,
        quantities=info.quantities,
    )
    return LowLevelPolicy(low, spec)


def batch_inputs(batch: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor | None]:
    return {
        "images": batch["images"],
        "state": batch["state"],
        "instruction": batch.get("instruction"),
        "spr_level": batch.get("spr_level"),
    }


def make_loss_fn(beta: float):
    def loss_fn(model: torch.nn.Module, batch: dict[str, torch.Tensor]):
        out = model(**batch_inputs(batch), actions=batch["actions"], is_pad=batch["is_pad"])
        return cvae_loss(out, batch["is_pad"], beta, model.loss_weight)

    return loss_fn


def make_val_fn(val: LowLevelDataset, low: Mapping[str, Any]):
    """Held-out metrics on a fixed, evenly spread subset: the training loss (posterior z = mu, channels weighted
    as in training), the prior (z = 0, what runs on the robot) L1 in normalised units, every channel alike
    (`low.loss_weights` do not move it, so runs with other weights compare), the same per quantity, and the
    prior's error per quantity in physical units (rad, rad/s, N m)."""
    n = min(len(val), int(low["val_max_samples"]))
    indices = np.linspace(0, len(val) - 1, n).round().astype(int) if n else np.zeros(0, int)
    bs = int(low["val_batch_size"])
    beta = float(low["beta"])

    def val_fn(model: LowLevelPolicy) -> dict[str, float]:
        device = next(model.parameters()).device
        sums: dict[str, float] = {}
        count = 0
        for start in range(0, n, bs):
            items = [val[int(i)] for i in indices[start : start + bs]]
            batch = {k: torch.stack([it[k] for it in items]).to(device) for k in items[0]}
            post = model(**batch_inputs(batch), actions=batch["actions"], is_pad=batch["is_pad"])
            loss, parts = cvae_loss(post, batch["is_pad"], beta, model.loss_weight)
            prior = model(**batch_inputs(batch))
            target = model.normalize_actions(batch["actions"], batch["state"])
            w = len(items)
            metrics = {"val/loss": loss, "val/l1": parts["l1"], "val/kl": parts["kl"]}
            metrics["val/l1_prior"] = masked_l1(prior.actions, target, batch["is_pad"])
            phys = model.denormalize_actions(prior.actions, batch["state"])
            j = model.spec.n_joints
            for q, name in enumerate(model.spec.quantities):
                sl = slice(q * j, (q + 1) * j)
                metrics[f"val/mae_{name}"] = masked_l1(phys[..., sl], batch["actions"][..., sl], batch["is_pad"])
                # the prior's L1 of this quantity alone, normalised (its share of val/l1_prior, unweighted)
                metrics[f"val/l1_prior_{name}"] = masked_l1(prior.actions[..., sl], target[..., sl], batch["is_pad"])
            for k, v in metrics.items():
                sums[k] = sums.get(k, 0.0) + float(v) * w
            count += w
        return {k: v / count for k, v in sums.items()} if count else {}

    return val_fn


def train_low_level(
    cfg: Mapping[str, Any],
    variant: str | None = None,
    *,
    run_dir: str | Path | None = None,
    run_name: str | None = None,
    track: bool = True,
    embeddings: Mapping[str, np.ndarray] | None = None,
) -> LowLevelResult:
    """Train one low-level variant on the processed dataset of `cfg`'s task.

    `cfg` is the full plain config (`bihil.config.to_dict`). `embeddings` replaces the embedding cache
    (tests); with `track`, an MLflow run in the task's experiment (nested under an active run) gets the
    config, every metric and the model."""
    low = dict(cfg["low"])
    low["variant"] = variant = variant or low["variant"]
    cfg = {**cfg, "low": low}  # what MLflow records is what was trained
    candidate = int(low.get("candidate", 0))
    if candidate:  # another training run of the same variant: its own draw of batches, noise and dropout
        cfg["train"] = {**cfg["train"], "seed": int(cfg["train"]["seed"]) + candidate}
    v = get_variant(variant)
    typed = low_config(low)  # schema check before any data is read
    layout = DatasetLayout.from_config(cfg)
    run_dir = Path(run_dir) if run_dir is not None else default_run_dir(cfg, variant)
    emb = None
    if v.instruction:
        emb = dict(embeddings) if embeddings is not None else instruction_embeddings(cfg, layout)
    train = load_split(layout, "train", low, emb, int(low["sample_stride"]))
    val = load_split(layout, "val", low, emb, int(low["val_sample_stride"]))

    torch.manual_seed(int(cfg["seed"]))  # the initial weights; fit seeds the rest
    policy = build_policy(low, train)
    policy.set_normalization(train.norm_stats(float(low["norm_std_floor"]), bool(low["relative_position"])))
    optimizer = torch.optim.Adam(policy.parameters(), lr=typed.lr, weight_decay=typed.weight_decay)
    params = {
        "low.variant_used": variant,
        "low.n_train_samples": len(train),
        "low.n_val_samples": len(val),
        "low.n_parameters": sum(p.numel() for p in policy.parameters()),
    }
    run_ctx: Any = contextlib.nullcontext(None)
    if track:
        from bihil.tracking import start_run

        tags = {"stage": STAGE, "policy": "low", "variant": variant, "profile": cfg.get("profile", ""),
                "candidate": str(candidate)}  # fmt: skip
        name = f"low-{variant}" + (f"-candidate{candidate}" if candidate else "")
        run_ctx = start_run(cfg, run_name or name, tags=tags, run_dir=run_dir)
    with run_ctx as run:
        if run is not None:
            with contextlib.suppress(mlflow.exceptions.MlflowException):  # same values on resume
                mlflow.log_params({k: str(x) for k, x in params.items()})
        result = fit(
            policy,
            make_loss_fn(typed.beta),
            train,
            optimizer,
            low["schedule"],
            cfg["train"],
            run_dir,
            val_fn=make_val_fn(val, low) if len(val) else None,
            export=lambda m: (LowLevelExport(m), example_inputs(m)),
            model_name=f"low_{variant}",
        )
        policy_path = run_dir / POLICY_FILE
        if is_main_process():  # under torchrun every rank holds the same weights; one writes them
            save_policy(policy_path, policy, {"step": result.step})
        if run is not None and not (result.nothing_new and logged(run_dir, "policy", result.step)):
            mlflow.log_artifact(str(policy_path))  # a no-op rerun of a finished run logs nothing new
            mark_logged(run_dir, "policy", result.step)
    return LowLevelResult(policy, variant, policy_path, result, run.info.run_id if run is not None else None)
