"""The record stage as a Prefect flow: scripted bilateral demonstrations -> MCAP + annotation files.

    .venv/bin/python flows/record.py task=balls n_episodes=6 [hydra overrides...]

Episodes map over the task runner the config names (`runner.kind`, default: processes on this
machine's cores); each task is one call into `bihil.record.recorder`."""

from __future__ import annotations

from typing import Any

from prefect import flow, task, unmapped


@task(name="record-episode")
def record_episode_task(cfg: dict[str, Any], index: int) -> dict[str, Any]:
    from dataclasses import asdict

    from bihil.record.recorder import record_episode

    return asdict(record_episode(cfg, index))


@flow(name="bihil-record")
def record_flow(cfg: dict[str, Any]) -> dict[str, Any]:
    from rich.progress import track

    from bihil.record.recorder import EpisodeSummary, summary_table

    futures = record_episode_task.map(cfg=unmapped(cfg), index=list(range(int(cfg["n_episodes"]))))
    rows = []
    for fut in track(futures, description="recording", total=len(futures)):  # in order, as they finish
        rows.append(EpisodeSummary(**fut.result()))
        _log_episode(rows[-1])
    report = summary_table(rows)
    _log_summary(report)
    return report


def _log_episode(s) -> None:
    from prefect import get_run_logger

    state = "unchanged" if s.skipped else f"{s.wall_s:.1f} s wall"
    get_run_logger().info(
        "episode %s (%s, seed %d): %d/%d subtasks, %.1f s, %.1f MB, %s",
        s.episode_id,
        s.configuration,
        s.seed,
        s.subtasks_completed,
        s.n_subtasks,
        s.duration_s,
        s.bytes / 1e6,
        state,
    )


def _log_summary(report: dict[str, Any]) -> None:
    from prefect import get_run_logger

    get_run_logger().info(
        "%d episodes (%d recorded, %d unchanged), %d all subtasks done, %d subtasks tried again (%d fumbled on "
        "purpose first), %.1f s of demonstrations, %.1f MB",
        report["episodes"],
        report["recorded"],
        report["skipped"],
        report["successful"],
        report["retried"],
        report["fumbled"],
        report["duration_s"],
        report["bytes"] / 1e6,
    )


def run(cfg: dict[str, Any]) -> dict[str, Any]:
    from bihil.runners import task_runner

    return record_flow.with_options(task_runner=task_runner(cfg))(cfg)


def print_report(report: dict[str, Any]) -> None:
    from rich.console import Console
    from rich.table import Table

    table = Table(title="recorded episodes")
    for col in ("episode", "config", "seed", "subtasks", "duration s", "MB", "wall s"):
        table.add_column(col)
    for r in report["rows"]:
        table.add_row(
            r["episode_id"],
            r["configuration"],
            str(r["seed"]),
            f"{r['subtasks_completed']}/{r['n_subtasks']}",
            f"{r['duration_s']:.1f}",
            f"{r['bytes'] / 1e6:.1f}",
            "cached" if r["skipped"] else f"{r['wall_s']:.1f}",
        )
    Console().print(table)
    print(
        f"{report['episodes']} episodes, {report['successful']} with every subtask done, "
        f"{report['duration_s']:.1f} s, {report['bytes'] / 1e6:.1f} MB"
    )


if __name__ == "__main__":
    from bihil.cli import stage_main  # overrides composed once; `-m` sweeps through Hydra's multirun

    stage_main(run, print_report)
