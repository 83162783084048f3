"""Command lines of the stage flows: Hydra overrides, composed once, or a Hydra multirun sweep.

    .venv/bin/python flows/train.py task=balls low.schedule.steps=200      one run, overrides composed once
    .venv/bin/python flows/train.py low -m low.variant=bihil,bi_act        a sweep: one job per value

The plain path is `compose_config(argv)` (no Hydra app, no output folder, no change to logging). `-m` /
`--multirun` (and Hydra's own flags: `--cfg job`, `--info`, `--help`...) go through `hydra.main`, so
sweeps, launchers and Hydra's sweepers work as Hydra documents; each job composes its config once.

A bad config or bad input ends the command with one line, our error message (which names the file or key
and the fix), and exit status 1; `BIHIL_DEBUG=1` (or `--debug`) shows the full traceback and Prefect's
own error logs as well. Ctrl-C / SIGTERM stop the stage within `runner.stop_grace_s` and say what finished
(bihil/interrupt.py); the exit status is then 130."""

from __future__ import annotations

import logging
import os
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

# Flags that need Hydra's application (the plain path would read them as malformed overrides).
HYDRA_FLAGS = (
    "-m", "--multirun", "--cfg", "-c", "--info", "-i", "--help", "-h", "--hydra-help", "--resolve",
    "--package", "-p", "--shell-completion", "-sc", "--experimental-rerun",
)  # fmt: skip

Report = Callable[[Any], int | None]  # prints a stage's result; returns an exit status (None: 0)


def wants_hydra_app(argv: Sequence[str]) -> bool:
    return any(a.split("=", 1)[0] in HYDRA_FLAGS for a in argv)


DEBUG_ENV = "BIHIL_DEBUG"
DEBUG_FLAG = "--debug"


def debugging() -> bool:
    return os.environ.get(DEBUG_ENV, "").strip().lower() not in ("", "0", "false", "no")


def error_line(err: BaseException) -> str:
    """One line (or our own multi-line list of problems) that says what is wrong, without a traceback."""
    from hydra.errors import ConfigCompositionException
    from omegaconf.errors import OmegaConfBaseException

    msg = str(err).strip()
    if isinstance(err, ConfigCompositionException | OmegaConfBaseException):
        cause = err.__cause__ or err.__context__
        first = str(cause).strip().splitlines()[0] if cause is not None and str(cause).strip() else ""
        msg = " ".join(line.strip() for line in msg.splitlines() if line.strip())
        if first and first not in msg:
            msg = f"{msg} ({first})"
        return f"bad config: {msg}"
    if isinstance(err, ValueError | RuntimeError | OSError | KeyError) and msg:
        return msg
    return f"{type(err).__name__}: {msg}" if msg else type(err).__name__


class PrefectTracebackFilter(logging.Filter):
    """Drops Prefect's console records that repeat a failure: the tracebacks of a failing (or interrupted)
    task and flow and their "Finished in state Failed(...)" lines (the same error up to three times, 60-140
    lines). What Prefect sends to its server (the UI's logs) is untouched."""

    def filter(self, record: logging.LogRecord) -> bool:
        if not record.name.startswith("prefect"):
            return True
        if record.levelno >= logging.ERROR and record.exc_info:
            return False
        return not str(record.msg).startswith(("Finished in state Failed", "Finished in state Running"))


def quiet_prefect_errors() -> None:
    """Put `PrefectTracebackFilter` on the console handlers (Prefect's logging is set up when `prefect`'s
    flow API is imported: the flow files import it before they call `stage_main`)."""
    import prefect.main  # noqa: F401 (sets up Prefect's logging, if the flow file has not yet)

    for handler in logging.getLogger().handlers:
        if isinstance(handler, logging.StreamHandler) and not isinstance(handler, logging.FileHandler):
            if not any(isinstance(f, PrefectTracebackFilter) for f in handler.filters):
                handler.addFilter(PrefectTracebackFilter())


def run_plain(fn: Callable[[dict[str, Any]], Any], argv: Sequence[str], stage: str = "", server: bool = False) -> Any:
    """`fn` on the composed config, stopped as bihil/interrupt.py says on Ctrl-C / SIGTERM. `server`: start
    the temporary Prefect server first (a stage flow's command line), in a session of its own."""
    from bihil.config import compose_config, to_dict
    from bihil.interrupt import stop_on_signal
    from bihil.runners import start_api_server
    from bihil.stage_progress import for_stage

    cfg = to_dict(compose_config(list(argv)))
    if server:
        start_api_server()  # before the flow: in a session of its own, so a Ctrl-C does not take it down first
    with stop_on_signal(stage or "stage", for_stage(stage, cfg), float(cfg["runner"]["stop_grace_s"])):
        return fn(cfg)


def run_hydra_app(fn: Callable[[dict[str, Any]], Any], argv: Sequence[str], report: Report | None = None) -> int:
    """Run `fn` under `hydra.main` with `argv` (a multirun runs it once per job). Returns 1 if any job's
    report said so (a job that raises stops the sweep, as Hydra does)."""
    import hydra
    from omegaconf import DictConfig

    from bihil.config import register_configs, to_dict
    from bihil.config.counts import check_counts
    from bihil.paths import CONF_DIR

    register_configs()
    statuses: list[int] = []

    @hydra.main(config_path=str(CONF_DIR), config_name="config", version_base="1.3")
    def job(cfg: DictConfig) -> None:
        plain = to_dict(cfg)
        check_counts(plain)
        result = fn(plain)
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
    exit with its status (1 with one error line on a bad config or input, 130 when interrupted)."""
    from bihil.interrupt import EXIT_INTERRUPTED, Interrupted, exit_now

    argv = list(sys.argv[1:] if argv is None else argv)
    if DEBUG_FLAG in argv:
        argv.remove(DEBUG_FLAG)
        os.environ[DEBUG_ENV] = "1"
    stage = Path(sys.argv[0]).stem
    if not debugging():
        quiet_prefect_errors()
    try:
        if wants_hydra_app(argv):
            sys.exit(run_hydra_app(fn, argv, report))
        result = run_plain(fn, argv, stage, server=True)
    except KeyboardInterrupt as err:
        exit_now(err.exit_code if isinstance(err, Interrupted) else EXIT_INTERRUPTED)
    except Exception as err:
        if debugging():
            raise
        print(f"{stage}: error: {error_line(err)}", file=sys.stderr)
        print(f"{stage}: (the full traceback: {DEBUG_ENV}=1 or {DEBUG_FLAG})", file=sys.stderr)
        sys.exit(1)
    sys.exit(int((report(result) if report else 0) or 0))
