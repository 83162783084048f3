"""The process-wide "a stop has begun" flag, below every layer, so that work running in a thread the signal does
not reach (a training in a worker thread of the stage's process, `runner.kind=thread`) can see it.

`bihil.interrupt` sets it on the first SIGINT / SIGTERM and reports what finished inside `checkpoint_guard()`;
the training loop writes each checkpoint inside the same guard and only while no stop has begun. So no checkpoint
is half-written while the stop message reads them, and none comes after it. (Trainings in worker processes, the
default `runner.kind=process`, are stopped and waited for before the report; the message reads the step from
last.pt itself, `bihil.policy.checkpoints.checkpoint_step`.)"""

from __future__ import annotations

import contextlib
import threading
from collections.abc import Iterator

_requested = threading.Event()
_guard = threading.Lock()


class StopRequested(KeyboardInterrupt):
    """Raised by work that saw the flag: it unwinds as a Ctrl-C does (temporaries removed, nothing renamed)."""


def request_stop() -> None:
    _requested.set()


def clear() -> None:
    """A new stage body begins (bihil.interrupt.stop_on_signal): no stop has begun in it."""
    _requested.clear()


def stop_requested() -> bool:
    return _requested.is_set()


@contextlib.contextmanager
def checkpoint_guard(timeout_s: float = -1) -> Iterator[bool]:
    """Held while a checkpoint is written and while a stop reports: neither sees the other half-done. Yields
    whether the guard was taken (False only when `timeout_s` >= 0 ran out: the report goes on without it)."""
    taken = _guard.acquire(timeout=timeout_s)
    try:
        yield taken
    finally:
        if taken:
            _guard.release()


def raise_if_stopping(what: str) -> None:
    """Raise StopRequested once a stop has begun (call inside `checkpoint_guard` before writing)."""
    if _requested.is_set():
        raise StopRequested(f"{what}: a stop has begun")
