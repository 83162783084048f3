"""The aggregate stage as a Prefect flow: closed-loop rollouts of the trained system, labelled by the
simulator's subtask checks, and the high level trained again on demonstrations + rollouts (DAgger with the
simulator as the annotator), `aggregate.rounds` times, one flow run per trained high-level variant.

    .venv/bin/python flows/aggregate.py aggregate.rounds=2                every high level eval.variants needs
    .venv/bin/python flows/aggregate.py aggregate.rounds=2 'eval.variants=[bihil]'

The rollouts of a round map over the config's task runner (`runner.kind`, default processes on this
machine's cores); each task is one call into `bihil.aggregate.rollouts.collect_rollouts`: `eval.lockstep`
rollouts stepped together in that worker, one batched model forward a tick. Round r's rollouts run
round r - 1's high level (round 0: train_high's); the evaluation then reads round R's
(<runs_dir>/<task>/aggregate/<variant>/round_<R>/high). A retried run keeps the rollouts and the rounds
that finished. The work is in `bihil.aggregate`."""

from __future__ import annotations

import sys
from typing import Any

from prefect import flow, task, unmapped


@task(name="aggregate-rollouts")
def rollouts_task(cfg: dict[str, Any], jobs) -> list[dict[str, Any]]:
    from bihil.aggregate.rollouts import collect_rollouts
    from bihil.aggregate.rounds import job_path

    return collect_rollouts(cfg, jobs, [job_path(cfg, j) for j in jobs])


@task(name="aggregate-train-round")
def train_round_task(cfg: dict[str, Any], variant: str, system: str, round_index: int) -> dict[str, Any]:
    from bihil.aggregate.rounds import train_round

    return train_round(cfg, variant, system, round_index)


def _round_metrics(rollouts: list[dict[str, Any]], trained: dict[str, Any]) -> dict[str, float]:
    out = {f"val/{k}": float(v) for k, v in trained["val_metrics"].items()}
    out.update({"rollout_frames": float(trained["rollout_frames"]), "rollouts_kept": float(trained["rollout_kept"])})
    if rollouts:
        out["rollout_success_pct"] = 100.0 * sum(r["success"] for r in rollouts) / len(rollouts)
        out["rollout_mean_completed"] = sum(r["n_completed_end"] for r in rollouts) / len(rollouts)
    return out


@flow(name="bihil-aggregate")
def aggregate_flow(cfg: dict[str, Any], variant: str) -> dict[str, Any]:
    """`aggregate.rounds` rounds for one high-level variant."""
    import mlflow
    from prefect import get_run_logger

    from bihil.aggregate.rollouts import rollout_batches
    from bihil.aggregate.rounds import STAGE, aggregation_systems, check_config, pending_jobs, trained_report
    from bihil.runs_layout import RunsLayout
    from bihil.tracking import start_run

    log = get_run_logger()
    check_config(cfg)
    systems = aggregation_systems(cfg)
    if variant not in systems:
        raise ValueError(f"aggregate: no system of eval.variants {cfg['eval']['variants']} has high level {variant}")
    system, n_rounds = systems[variant], int(cfg["aggregate"]["rounds"])
    rounds = []
    with start_run(cfg, f"aggregate-{variant}", tags={"stage": STAGE, "variant": variant, "system": system}):
        for r in range(1, n_rounds + 1):
            done = trained_report(cfg, variant, r)
            if done is not None:
                log.info("aggregate %s round %d: trained earlier (%s)", variant, r, done["run_dir"])
                rounds.append({**done, "rollouts": []})
                continue
            batches = rollout_batches(cfg, pending_jobs(cfg, variant, system, r))
            results = []
            for fut in rollouts_task.map(cfg=unmapped(cfg), jobs=batches):
                for s in fut.result():
                    results.append(s)
                    log.info(
                        "aggregate %s round %d: %s rollout %d (seed %d): %d/%d subtasks, %s after %.1f s (%.1f s "
                        "wall)", variant, r, s["configuration"], s["index"], s["seed"], s["n_completed_end"],
                        s["n_subtasks"], s["end"], s["sim_s"], s["wall_s"],
                    )  # fmt: skip
            trained = train_round_task(cfg, variant, system, r)
            log.info(
                "aggregate %s round %d: trained on %d demonstrations + %d rollouts (%d frames; %d too short) in "
                "%.0f s; held-out %s", variant, r, trained["demonstrations"], trained["rollout_kept"],
                trained["rollout_frames"], trained["rollout_too_short"], trained["train_s"], trained["val_metrics"],
            )  # fmt: skip
            mlflow.log_metrics(_round_metrics(results, trained), step=r)
            rounds.append({**trained, "rollouts": results})
    final = RunsLayout.from_config(cfg).round_high_dir(variant, n_rounds) if n_rounds else None
    return {"variant": variant, "system": system, "rounds": rounds, "high_dir": str(final) if final else None}


def aggregate_stage(cfg: dict[str, Any], variant: str) -> dict[str, Any]:
    """The pipeline's stage `aggregate.<variant>`: one trained high level's rounds, on the config's task runner."""
    return run(cfg, variant)[0]


def run(cfg: dict[str, Any], variant: str | None = None) -> list[dict[str, Any]]:
    """One variant, or (None) every high level the systems in eval.variants train."""
    from bihil.aggregate.rounds import aggregation_systems
    from bihil.runners import task_runner

    variants = [variant] if variant else list(aggregation_systems(cfg))
    return [aggregate_flow.with_options(task_runner=task_runner(cfg))(cfg, v) for v in variants]


def print_report(results: list[dict[str, Any]]) -> int:
    for res in results:
        for r in res["rounds"]:
            ok = sum(x["success"] for x in r["rollouts"])
            rolled = f"{ok}/{len(r['rollouts'])} rollouts succeeded, " if r["rollouts"] else ""
            print(f"{res['variant']} round {r['round']}: {rolled}trained on {r['rollout_kept']} rollouts, "
                  f"held-out {r['val_metrics']}")  # fmt: skip
        print(f"  -> {res['high_dir']}")
    return 0


if __name__ == "__main__":
    from bihil.cli import stage_main

    stage_main(run, print_report, sys.argv[1:])
