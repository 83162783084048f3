"""Command lines of the stage flows: Hydra overrides, composed once, or a Hydra multirun sweep.

    .venv/bin/python flows/train.py task=balls low.schedule.steps=200      one run, overrides composed once
    .venv/bin/python flows/train.py low -m low.variant=bihil,bi_act        a sweep: one job per value

The plain path is `compose_config(argv)` (no Hydra app, no output folder, no change to logging). `-m` /
`--multirun` (and Hydra's own flags: `--cfg job`, `--info`, `--help`...) go through `hydra.main`, so
sweeps, launchers and Hydra's sweepers work as Hydra documents; each job composes its config once."""

from __future__ import annotations

import sys
from collections.abc import Callable, Sequence
from typing import Any

# Flags that need Hydra's application (the plain path would read them as malformed overrides).
HYDRA_FLAGS = (
    "-m", "--multirun", "--cfg", "-c", "--info", "-i", "--help", "-h", "--hydra-help", "--resolve",
    "--package", "-p", "--shell-completion", "-sc", "--experimental-rerun",
)  # fmt: skip

Report = Callable[[Any], int | None]  # prints a stage's result; returns an exit status (None: 0)


def wants_hydra_app(argv: Sequence[str]) -> bool:
    return any(a.split("=", 1)[0] in HYDRA_FLAGS for a in argv)


def run_plain(fn: Callable[[dict[str, Any]], Any], argv: Sequence[str]) -> Any:
    from bihil.config import compose_config, to_dict

    return fn(to_dict(compose_config(list(argv))))


def run_hydra_app(fn: Callable[[dict[str, Any]], Any], argv: Sequence[str], report: Report | None = None) -> int:
    """Run `fn` under `hydra.main` with `argv` (a multirun runs it once per job). Returns 1 if any job's
    report said so (a job that raises stops the sweep, as Hydra does)."""
    import hydra
    from omegaconf import DictConfig

    from bihil.config import register_configs, to_dict
    from bihil.paths import CONF_DIR

    register_configs()
    statuses: list[int] = []

    @hydra.main(config_path=str(CONF_DIR), config_name="config", version_base="1.3")
    def job(cfg: DictConfig) -> None:
        result = fn(to_dict(cfg))
        statuses.append(int((report(result) if report else 0) or 0))

    saved = sys.argv
    sys.argv = [saved[0], *argv]
    try:
        job()
    finally:
        sys.argv = saved
    return 1 if any(statuses) else 0


def stage_main(
    fn: Callable[[dict[str, Any]], Any], report: Report | None = None, argv: Sequence[str] | None = None
) -> None:
    """A stage flow's `__main__`: run `fn(cfg)` with the command line's overrides, print through `report`,
    exit with its status."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if wants_hydra_app(argv):
        sys.exit(run_hydra_app(fn, argv, report))
    result = run_plain(fn, argv)
    sys.exit(int((report(result) if report else 0) or 0))
