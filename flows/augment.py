"""The augment stage as a Prefect flow: DABI (each demo x N by phase-offset downsampling), then the
train/validation split by parent episode. A second flow exports the processed dataset to LeRobot v3.

    .venv/bin/python flows/augment.py task=balls [hydra overrides...]
    .venv/bin/python flows/augment.py --export-lerobot task=balls

Tasks are thin: the work is in `bihil.data.dabi`, `bihil.data.splits`, `bihil.data.lerobot_export`."""

from __future__ import annotations

import sys
from typing import Any

from prefect import flow, get_run_logger, task


@task(name="dabi")
def dabi_task(cfg: dict[str, Any]) -> str:
    from bihil.data.dabi import build_dabi

    return str(build_dabi(cfg))


@task(name="split")
def split_task(cfg: dict[str, Any]) -> str:
    from bihil.data.layout import DatasetLayout
    from bihil.data.splits import read_splits, write_splits

    path = write_splits(cfg)
    failed = read_splits(DatasetLayout.from_config(cfg))["failed"]
    if failed:
        get_run_logger().warning(
            f"{len(failed)} episode(s) left out of training and validation, their recordings marked unsuccessful: "
            f"{failed} (data.split.exclude_failed=false keeps them)"
        )
    return str(path)


@task(name="export-lerobot")
def export_lerobot_task(cfg: dict[str, Any]) -> str:
    from bihil.data.lerobot_export import export_for_config

    return str(export_for_config(cfg))


@flow(name="bihil-augment")
def augment_flow(cfg: dict[str, Any]) -> dict[str, str]:
    from bihil.atomic import folder_lock
    from bihil.data.layout import DatasetLayout

    with folder_lock(DatasetLayout.from_config(cfg).processed_dir, "augment"):  # one augment per dataset at a time
        dabi = dabi_task(cfg)
        splits = split_task(cfg, wait_for=[dabi])
        return {"dabi": dabi, "splits": splits}


@flow(name="bihil-export-lerobot")
def export_lerobot_flow(cfg: dict[str, Any]) -> str:
    return export_lerobot_task(cfg)


if __name__ == "__main__":
    from bihil.cli import stage_main  # overrides composed once; `-m` sweeps through Hydra's multirun

    args = sys.argv[1:]
    export = "--export-lerobot" in args
    stage_main(export_lerobot_flow if export else augment_flow, print, [a for a in args if a != "--export-lerobot"])
