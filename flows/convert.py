"""The convert stage as a Prefect flow: MCAP recordings of a task -> its Parquet dataset.

    .venv/bin/python flows/convert.py task=balls [hydra overrides...]
    .venv/bin/python flows/convert.py report source=ros2 [overrides...]   each bag's topics; nothing written

Tasks are thin: the work is in `bihil.data.convert`. Episodes are mapped over the task runner the config
names (`runner.kind`); a bad recording is reported by name and the others still convert."""

from __future__ import annotations

import sys
from typing import Any

from prefect import flow, task, unmapped


@task(name="plan-conversion")
def plan_task(cfg: dict[str, Any]) -> dict[str, Any]:
    from dataclasses import asdict

    from bihil.data.convert import convert_config, plan_conversion
    from bihil.data.layout import DatasetLayout

    return asdict(plan_conversion(DatasetLayout.from_config(cfg), convert_config(cfg["convert"])))


@task(name="convert-episode")
def convert_episode_task(cfg: dict[str, Any], mcap_path: str) -> dict[str, Any]:
    from dataclasses import asdict

    from bihil.data.convert import convert_config, try_convert_episode
    from bihil.data.layout import DatasetLayout

    return asdict(try_convert_episode(mcap_path, DatasetLayout.from_config(cfg), convert_config(cfg["convert"])))


@task(name="write-episode-table")
def finish_task(cfg: dict[str, Any], plan: dict[str, Any], results: list[dict[str, Any]]) -> dict[str, Any]:
    from bihil.data.convert import ConvertPlan, EpisodeResult, convert_config, finish_conversion
    from bihil.data.layout import DatasetLayout

    report = finish_conversion(
        DatasetLayout.from_config(cfg),
        convert_config(cfg["convert"]),
        ConvertPlan(**plan),
        [EpisodeResult(**r) for r in results],
    )
    return report.to_dict()


# no "/" in the name: Prefect refuses it in with_options (and deployments)
@flow(name="bihil-convert")
def convert_flow(cfg: dict[str, Any]) -> dict[str, Any]:
    plan = plan_task(cfg)
    results = convert_episode_task.map(cfg=unmapped(cfg), mcap_path=plan["todo"]).result() if plan["todo"] else []
    report = finish_task(cfg, plan, results)
    _summary(report)
    return report


def _summary(report: dict[str, Any]) -> None:
    from prefect import get_run_logger

    logger = get_run_logger()
    mb = report["source_bytes"] / 1e6
    logger.info(
        "converted %d, unchanged %d, failed %d, pruned %d episodes; %.1f MB, %d frames in %.2f s -> %s",
        len(report["converted"]),
        len(report["unchanged"]),
        len(report["failed"]),
        len(report["pruned"]),
        mb,
        report["frames"],
        report["seconds"],
        report["episodes_path"],
    )
    for name, error in report["failed"].items():
        logger.error("%s: %s", name, error)


def run(cfg: dict[str, Any]) -> dict[str, Any]:
    from bihil.runners import task_runner

    return convert_flow.with_options(task_runner=task_runner(cfg))(cfg)


if __name__ == "__main__":
    from bihil.cli import stage_main  # overrides composed once; `-m` sweeps through Hydra's multirun

    def print_report(report: dict[str, Any]) -> int:
        print(
            f"converted {len(report['converted'])}, unchanged {len(report['unchanged'])}, "
            f"failed {len(report['failed'])} -> {report['episodes_path']}"
        )
        for name, error in report["failed"].items():
            print(f"FAILED {name}: {error}", file=sys.stderr)
        return 1 if report["failed"] else 0

    args = sys.argv[1:]
    if args and args[0] == "report":
        from bihil.data.ros2 import format_report
        from bihil.data.sources import report_sources

        def print_bags(reports: list[Any]) -> int:
            print(format_report(reports))
            return 1 if any(r.error for r in reports) else 0

        stage_main(report_sources, print_bags, args[1:])
    else:
        stage_main(run, print_report, args)
