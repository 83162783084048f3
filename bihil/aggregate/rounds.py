"""The aggregate stage's rounds: which system each high level is rolled out in, and a round's training.

    aggregation_systems(cfg) -> {high variant: system}   the trained high levels of `eval.variants`
    pending_jobs(cfg, variant, system, r)                 round r's rollouts not on disk yet
    train_round(cfg, variant, r) -> report                the high level on demos + rounds 1..r's rollouts

Round r's high level trains from scratch (as `train_high` does, same seed and schedule) on the
demonstrations plus the rollouts of every round up to r; it is validated on the held-out demonstrations."""

from __future__ import annotations

import json
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from bihil.aggregate.rollouts import RolloutJob, load_rollout, round_jobs, to_series
from bihil.runs_layout import TRAINED_FILE, RunsLayout

STAGE = "aggregate"


def check_config(cfg: Mapping[str, Any]) -> None:
    agg = cfg["aggregate"]
    if int(agg["rounds"]) < 0:
        raise ValueError(f"aggregate.rounds={agg['rounds']}: must be >= 0 (0: off)")
    if int(agg["rollouts_per_configuration"]) < 1:
        raise ValueError(f"aggregate.rollouts_per_configuration={agg['rollouts_per_configuration']}: must be >= 1")
    if float(agg["stall_factor"]) <= 0:
        raise ValueError(f"aggregate.stall_factor={agg['stall_factor']}: must be > 0")


def aggregation_systems(cfg: Mapping[str, Any]) -> dict[str, str]:
    """High-level variant -> the system of `eval.variants` whose low level it is rolled out with. Every
    trained high level of the compared systems is aggregated, so the comparison stays like for like; one
    high level under two different low levels would be ambiguous and is refused."""
    from bihil.variants import ORACLE_HIGH, get_system

    out: dict[str, str] = {}
    for name in cfg["eval"]["variants"]:
        spec = get_system(name)
        if spec.kind != "trained" or spec.high in (None, ORACLE_HIGH):
            continue
        if spec.high in out and get_system(out[spec.high]).low != spec.low:
            raise ValueError(
                f"aggregate: high-level variant {spec.high} is used by {out[spec.high]} and {name} with different "
                "low levels; evaluate them in separate runs"
            )
        out.setdefault(spec.high, name)
    return out


def job_path(cfg: Mapping[str, Any], job: RolloutJob) -> Path:
    return RunsLayout.from_config(cfg).rollout_path(job.variant, job.round_index, job.configuration, job.index)


def pending_jobs(cfg: Mapping[str, Any], variant: str, system: str, round_index: int) -> list[RolloutJob]:
    """Round r's rollouts whose file is not there yet (a retried stage keeps the ones it finished)."""
    return [j for j in round_jobs(cfg, variant, system, round_index) if not job_path(cfg, j).is_file()]


def trained_report(cfg: Mapping[str, Any], variant: str, round_index: int) -> dict[str, Any] | None:
    """Round r's training report when that training finished, else None."""
    path = RunsLayout.from_config(cfg).round_dir(variant, round_index) / TRAINED_FILE
    if not path.is_file():
        return None
    try:
        return json.loads(path.read_text())
    except ValueError as err:
        raise ValueError(f"{path}: unreadable ({err}); delete it to train round {round_index} again") from err


def rollout_series(cfg: Mapping[str, Any], variant: str, system: str, upto: int, frame_rate_hz: float):
    """Training episodes from the rollouts of rounds 1..upto (in round, configuration, index order) and the
    count of rollouts / frames kept and left out."""
    agg, window = cfg["aggregate"], int(cfg["high"]["window"])
    series, stats = [], {"rollouts": 0, "kept": 0, "too_short": 0, "frames": 0, "frames_cut": 0}
    for r in range(1, upto + 1):
        for job in round_jobs(cfg, variant, system, r):
            path = job_path(cfg, job)
            if not path.is_file():
                raise FileNotFoundError(f"{path}: rollout of round {r} missing; collect it first")
            rollout = load_rollout(path)
            # Fewer frames than two windows hold too little context to learn the command from.
            ep = to_series(rollout, float(agg["stall_factor"]), 2 * window, frame_rate_hz, cfg["high"])
            stats["rollouts"] += 1
            if ep is None:
                stats["too_short"] += 1
                continue
            stats["kept"] += 1
            stats["frames"] += ep.n_frames
            stats["frames_cut"] += len(rollout["t"]) - ep.n_frames
            series.append(ep)
    return series, stats


def train_round(cfg: Mapping[str, Any], variant: str, system: str, round_index: int) -> dict[str, Any]:
    """Train round r's high level into its run dir; writes `trained.json` (atomically) last."""
    from bihil.atomic import atomic_write_text
    from bihil.policy.high_level import with_variant
    from bihil.train.high_level import load_dataset_episodes, train_high_level

    vcfg = with_variant(dict(cfg), variant)
    demos, val = load_dataset_episodes(vcfg)
    stride = int(cfg["embed"]["frame_stride"])
    rate = float(cfg["sim"]["camera"]["rate_hz"]) / stride
    if abs(demos[0].frame_rate_hz - rate) > 1e-6:
        raise ValueError(
            f"aggregate: the demonstrations' embeddings run at {demos[0].frame_rate_hz} Hz, the rollouts keep every "
            f"{stride}-th frame ({rate} Hz); re-embed with the same embed.frame_stride"
        )
    rollouts, stats = rollout_series(cfg, variant, system, round_index, rate)
    t0 = time.perf_counter()
    run_dir = RunsLayout.from_config(cfg).round_high_dir(variant, round_index)
    res = train_high_level(
        vcfg, demos + rollouts, val, run_dir=run_dir, run_name=f"aggregate-{variant}-round{round_index}"
    )
    report = {
        "round": round_index,
        "variant": variant,
        "system": system,
        "demonstrations": len(demos),
        "demonstration_frames": sum(e.n_frames for e in demos),
        **{f"rollout_{k}": v for k, v in stats.items()},
        "train_s": round(time.perf_counter() - t0, 1),
        "steps": res.fit.step,
        "val_metrics": dict(res.metrics),
        "run_dir": str(run_dir),
        "mlflow_run_id": res.run_id,
    }
    atomic_write_text(run_dir.parent / TRAINED_FILE, json.dumps(report, indent=1, default=float))
    return report
