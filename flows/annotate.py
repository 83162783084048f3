"""The annotate stage as a Prefect flow: import subtask-boundary annotations, label every camera step.

    .venv/bin/python flows/annotate.py task=balls [hydra overrides...]

Tasks are thin: the work is in `bihil.data.annotations` and `bihil.data.labels`."""

from __future__ import annotations

from typing import Any

from prefect import flow, task


@task(name="import-annotations")
def import_annotations_task(cfg: dict[str, Any]) -> str:
    from bihil.data.annotations import import_for_config

    return str(import_for_config(cfg))


@task(name="label-steps")
def label_steps_task(cfg: dict[str, Any]) -> str:
    from bihil.data.labels import write_labels

    return str(write_labels(cfg))


@flow(name="bihil-annotate")
def annotate_flow(cfg: dict[str, Any]) -> dict[str, str]:
    annotations = import_annotations_task(cfg)
    labels = label_steps_task(cfg, wait_for=[annotations])
    return {"annotations": annotations, "labels": labels}


if __name__ == "__main__":
    from bihil.cli import stage_main  # overrides composed once; `-m` sweeps through Hydra's multirun

    stage_main(annotate_flow, print)
