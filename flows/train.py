"""The train stage as Prefect flows: the high-level policy and the low-level policy, one flow run per variant.

    .venv/bin/python flows/train.py task=balls                     every variant `eval.variants` needs
    .venv/bin/python flows/train.py high task=balls high.use_spr=false     one high-level variant (the config's)
    .venv/bin/python flows/train.py low low.variant=bi_act                 one low-level variant
    .venv/bin/python flows/train.py low -m low.variant=bihil,bi_act        a Hydra multirun sweep
    .venv/bin/python flows/train.py -m 'eval.variants=[bihil],[bi_act]'    sweep systems (what each needs)

Multi-GPU: `torchrun --nproc_per_node=N flows/train.py low ...` (the shared loop runs DDP under torchrun,
bihil/train/distributed.py; the ranks then skip Prefect, rank 0 logs to MLflow). Flows are thin: the work
is in `bihil.train.high_level` / `bihil.train.low_level`.
Each variant trains into `<runs_dir>/<task>/{high,low}/<variant>/` and resumes there (`train.resume`)."""

from __future__ import annotations

import sys
from typing import Any

from prefect import flow

LEVELS = ("high", "low")


def _fit_summary(fit: Any) -> dict[str, Any]:
    return {
        "steps": fit.step,
        "resumed_from": fit.resumed_from,
        "best_val": fit.best_val,
        "val_metrics": dict(fit.val_metrics),
        "train_metrics": dict(fit.train_metrics),
        "model_uri": fit.model_uri,
        "seconds": fit.seconds,
    }


@flow(name="bihil-train-high")
def train_high_flow(cfg: dict[str, Any], variant: str | None = None) -> dict[str, Any]:
    """One high-level variant (None: as the config's `high.use_keyframes` / `high.use_spr` say)."""
    from bihil.train.high_level import default_run_dir, train_high_level_from_dataset
    from bihil.variants import high_variant_name as variant_name

    res = train_high_level_from_dataset(cfg, variant)
    name = variant or variant_name(cfg["high"]["use_keyframes"], cfg["high"]["use_spr"])
    return {
        "level": "high",
        "variant": res.variant,
        "run_dir": str(default_run_dir(cfg, name)),
        "mlflow_run_id": res.run_id,
        "metrics": dict(res.metrics),
        "plots": [str(p) for p in res.plots],
        **_fit_summary(res.fit),
    }


@flow(name="bihil-train-low")
def train_low_flow(cfg: dict[str, Any], variant: str | None = None) -> dict[str, Any]:
    """One low-level variant (None: `low.variant`)."""
    from bihil.train.low_level import default_run_dir, train_low_level

    res = train_low_level(cfg, variant)
    return {
        "level": "low",
        "variant": res.variant,
        "run_dir": str(default_run_dir(cfg, res.variant)),
        "policy_path": str(res.policy_path),
        "mlflow_run_id": res.run_id,
        **_fit_summary(res.fit),
    }


@flow(name="bihil-train")
def train_flow(cfg: dict[str, Any]) -> list[dict[str, Any]]:
    """Every variant the systems in `eval.variants` need: high-level ones, then low-level ones."""
    from bihil.variants import training_variants

    high, low = training_variants(cfg["eval"]["variants"])
    return [train_high_flow(cfg, v) for v in high] + [train_low_flow(cfg, v) for v in low]


def under_torchrun() -> bool:
    import os

    return int(os.environ.get("WORLD_SIZE", "1")) > 1


def run(cfg: dict[str, Any], level: str = "all") -> list[dict[str, Any]]:
    # Under torchrun every rank runs this: call the flows' plain functions there, so N ranks make no N
    # Prefect flow runs (nor N temporary servers); rank 0 alone tracks to MLflow (bihil/train/loop.py).
    high, low = (train_high_flow.fn, train_low_flow.fn) if under_torchrun() else (train_high_flow, train_low_flow)
    if level == "high":
        return [high(cfg)]
    if level == "low":
        return [low(cfg)]
    if level == "all":
        if under_torchrun():
            from bihil.variants import training_variants

            hv, lv = training_variants(cfg["eval"]["variants"])
            return [high(cfg, v) for v in hv] + [low(cfg, v) for v in lv]
        return train_flow(cfg)
    raise ValueError(f"flows/train.py: level {level!r}: expected one of {(*LEVELS, 'all')}")


def print_report(results: list[dict[str, Any]]) -> int:
    for r in results:
        best = f"{r['best_val']:.4g}" if r["best_val"] is not None else "-"
        print(f"{r['level']}/{r['variant']}: {r['steps']} steps, best val {best}, {r['seconds']:.0f} s")
        print(f"  -> {r['run_dir']}")
    return 0


if __name__ == "__main__":
    from bihil.cli import stage_main

    args = sys.argv[1:]
    level = args.pop(0) if args and args[0] in (*LEVELS, "all") else "all"
    stage_main(lambda cfg: run(cfg, level), print_report, args)
