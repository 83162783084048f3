"""Ctrl-C and SIGTERM that stop a stage within seconds, say what finished, and leave nothing partial.

A terminal's Ctrl-C reaches every process of its foreground group at once: the stage's own process, its
worker processes and the temporary Prefect server it started. The server goes first, and the stage's
process then waits for minutes on a server that no longer answers (Prefect retries its API calls), while
a SIGTERM sent to the stage's process alone reaches none of its workers. `stop_on_signal` makes both the
same:

1. the first SIGINT / SIGTERM is passed on to every child process (as SIGINT: a worker unwinds like the
   stage does) and raised as KeyboardInterrupt in the stage's process, so `bihil.atomic` removes what was
   being written and nothing reaches a final name half-done;
2. if the process has not ended `grace_s` later (or at a second Ctrl-C), the children are killed and the
   process exits: a write cut off there leaves only a temporary, which a later run removes;
3. either way it prints what finished and what did not (`progress()`), and that the same command
   resumes: recordings and conversions already done are kept, training continues from its last checkpoint.
"""

from __future__ import annotations

import contextlib
import os
import signal
import sys
import threading
from collections.abc import Callable, Iterator

from bihil import stop

EXIT_INTERRUPTED = 130  # 128 + SIGINT, what a shell reports for a Ctrl-C'd command

_SIGNALS = (signal.SIGINT, signal.SIGTERM)


def _children() -> list:
    import psutil

    try:
        return psutil.Process().children(recursive=True)
    except psutil.Error:
        return []


def signal_children(sig: int, spare: set[int] | frozenset[int] = frozenset()) -> None:
    """Send `sig` to every child process but those in `spare` (and their own children)."""
    import psutil

    spared = set(spare)
    for pid in spare:
        with contextlib.suppress(psutil.Error):
            spared |= {c.pid for c in psutil.Process(pid).children(recursive=True)}
    for child in _children():
        if child.pid not in spared:
            with contextlib.suppress(psutil.Error):
                child.send_signal(sig)


def _spared() -> set[int]:
    """Children that stop on their own at exit, and last: the temporary Prefect server (the stage reports
    its end through it) and multiprocessing's resource tracker (it cleans up what the workers shared)."""
    import psutil

    from bihil.runners import api_server_pid

    pid = api_server_pid()
    spared = {pid} if pid else set()
    for child in _children():
        with contextlib.suppress(psutil.Error):
            if "multiprocessing.resource_tracker" in " ".join(child.cmdline()):
                spared.add(child.pid)
    return spared


def kill_children(timeout_s: float, spare: set[int] | frozenset[int] = frozenset()) -> None:
    """SIGTERM every child process (but those in `spare`), then SIGKILL those still there after `timeout_s`."""
    import psutil

    children = [c for c in _children() if c.pid not in spare]
    for child in children:
        with contextlib.suppress(psutil.Error):
            child.terminate()
    _, alive = psutil.wait_procs(children, timeout=timeout_s)
    for child in alive:
        with contextlib.suppress(psutil.Error):
            child.kill()
    psutil.wait_procs(alive, timeout=timeout_s)


_active = threading.Event()  # set while a `stop_on_signal` body runs in this process


def stopping_here() -> bool:
    """Whether this process stops its workers itself on a signal (it runs under `stop_on_signal`)."""
    return _active.is_set()


def worker_init(quiet: bool, own_group: bool) -> None:
    """Initializer of a process-pool worker (bihil/runners.py): a process group of its own, so a terminal's
    Ctrl-C reaches the stage's process alone, which then stops the workers once (SIGINT: a worker unwinds,
    its temporaries removed) instead of each printing its own tracebacks of the same interrupt; and, unless
    debugging, Prefect's tracebacks kept off its console. `own_group` only where the parent stops its
    workers itself (`stopping_here`): elsewhere (a served flow run) the group's signal must reach them."""
    if own_group:
        with contextlib.suppress(OSError):
            os.setpgrp()
    if quiet:
        from bihil.cli import quiet_prefect_errors

        quiet_prefect_errors()


def _quiet_threads() -> None:
    """While stopping: a thread that dies of the interrupt (a Prefect future waiting on a worker) prints no
    traceback."""
    previous = threading.excepthook

    def hook(args: threading.ExceptHookArgs) -> None:
        exc = args.exc_value
        while exc is not None:
            if isinstance(exc, KeyboardInterrupt):
                return
            exc = exc.__cause__ or exc.__context__
        previous(args)

    threading.excepthook = hook


class Interrupted(KeyboardInterrupt):
    """A stage stopped by SIGINT / SIGTERM (a KeyboardInterrupt, so code that unwinds on Ctrl-C unwinds)."""

    def __init__(self, signum: int = signal.SIGINT) -> None:
        super().__init__(signal.Signals(signum).name)
        self.signum = int(signum)

    @property
    def exit_code(self) -> int:
        return 128 + self.signum  # what a shell reports for a command a signal ended: 130 SIGINT, 143 SIGTERM


class _Stopper:
    """The watcher thread reacts to a signal at once, through `signal.set_wakeup_fd` (the C-level handler
    writes the signal's number to a pipe while the main thread may still be inside a long native call, a
    training step, where Python's own handler waits for it to return); the Python handler raises."""

    def __init__(self, what: str, progress: Callable[[], str] | None, grace_s: float) -> None:
        self.what, self.progress, self.grace_s = what, progress, grace_s
        self.signals = 0
        self.first = signal.SIGINT  # the signal that started the stop
        self.raised = False
        self.seen = threading.Event()  # the watcher has taken a signal in
        self.reported = False
        self.lock = threading.Lock()
        self.read_fd, self.write_fd = os.pipe()
        os.set_blocking(self.write_fd, False)
        self.watcher = threading.Thread(target=self.watch, name="bihil-stop-watcher", daemon=True)

    def say(self, text: str) -> None:
        with contextlib.suppress(OSError, ValueError):
            print(f"{self.what}: {text}", file=sys.stderr, flush=True)

    def report(self) -> None:
        with self.lock:
            if self.reported:
                return
            self.reported = True
        done = ""
        if self.progress is not None:
            try:
                # inside the guard the training loop writes its checkpoints in: none is half-done now, and none
                # comes after (the stop flag is set), so the message names the last one
                with stop.checkpoint_guard(timeout_s=self.grace_s):
                    done = self.progress()
            except Exception as err:  # a report that fails must not keep the process from stopping
                done = f"(could not tell what finished: {type(err).__name__}: {err})"
        self.say(
            f"stopped. {done}{' ' if done else ''}Nothing was left half-written under a final name; "
            "run the same command again to resume."
        )

    def hard_stop(self) -> None:
        self.say("stopping now: killing the worker processes")
        kill_children(timeout_s=1.0)
        self.report()
        os._exit(128 + int(self.first))

    def received(self, signum: int) -> None:
        """In the watcher thread, as the signal arrives."""
        self.seen.set()
        with self.lock:
            self.signals += 1
            first = self.signals == 1
        if first:
            self.first = signum
            stop.request_stop()  # work in threads the signal does not reach stops at its next check
        elif signum == signal.SIGINT:  # Ctrl-C again. (A SIGTERM again is Prefect's: it re-sends the one
            self.hard_stop()  # it caught during a flow run to the handler before its own; the timer stands.)
        else:
            return
        name = signal.Signals(signum).name
        self.say(f"{name} received: stopping (within {self.grace_s:g} s; Ctrl-C again to stop at once)")
        _quiet_threads()
        signal_children(signal.SIGINT, _spared())
        timer = threading.Timer(self.grace_s, self.hard_stop)
        timer.daemon = True
        timer.start()

    def watch(self) -> None:
        while True:
            try:
                data = os.read(self.read_fd, 16)
            except OSError:
                return
            if not data:
                return
            for signum in data:
                if signum in _SIGNALS:
                    self.received(signum)

    def handle(self, signum: int, frame) -> None:  # noqa: ANN001 (a signal handler's frame)
        if not self.raised:
            self.raised = True
            raise Interrupted(signum)

    def close(self) -> None:
        os.close(self.write_fd)  # the watcher reads end-of-file and returns
        self.watcher.join(timeout=1.0)
        os.close(self.read_fd)


@contextlib.contextmanager
def stop_on_signal(what: str, progress: Callable[[], str] | None, grace_s: float) -> Iterator[None]:
    """Run the body so that SIGINT / SIGTERM stop it as the module says. Outside the main thread (where no
    signal handler can be set) the body runs as it is."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    stopper = _Stopper(what, progress, grace_s)
    old = {sig: signal.getsignal(sig) for sig in _SIGNALS}
    for sig in _SIGNALS:
        signal.signal(sig, stopper.handle)
    old_fd = signal.set_wakeup_fd(stopper.write_fd, warn_on_full_buffer=False)
    stopper.watcher.start()
    _active.set()
    stop.clear()
    try:
        yield
    except BaseException as err:
        # A KeyboardInterrupt, or what the stop became on its way out (Prefect raises its own
        # TerminationSignal for a SIGTERM during a flow run).
        if stopper.signals == 0 and not isinstance(err, KeyboardInterrupt):
            raise
        if stopper.raised:  # our handler raised: the watcher takes the same signal in, if it has not yet
            stopper.seen.wait(timeout=1.0)
        if stopper.signals == 0:  # a KeyboardInterrupt that no signal of ours raised: stop as for one
            stopper.received(signal.SIGINT)
        # the server stays: Prefect sends its last logs there at exit, and then stops it
        kill_children(timeout_s=1.0, spare=_spared())
        stopper.report()
        raise Interrupted(stopper.first) from None
    finally:
        _active.clear()
        if stopper.signals == 0:
            stop.clear()  # else it stays set: the process is stopping, and a worker thread must not write on
        signal.set_wakeup_fd(old_fd)
        for sig, handler in old.items():
            signal.signal(sig, handler)
        stopper.close()


def exit_now(code: int, flush_timeout_s: float = 2.0) -> None:
    """End the process after a stop has unwound and reported: Prefect's last logs sent (for at most
    `flush_timeout_s`), every child process stopped, then exit without the interpreter's own shutdown. That
    shutdown took 10 s after a 4-step training on the loaded 2-core machine (2026-12-16: Prefect stops its
    temporary server, waiting up to 5 s for it, and flushes its workers); everything that matters was
    written and renamed before the report."""
    if "prefect.logging.handlers" in sys.modules:

        def drain() -> None:
            with contextlib.suppress(Exception):
                from prefect.logging.handlers import APILogWorker

                APILogWorker.drain_all(timeout=flush_timeout_s)

        flusher = threading.Thread(target=drain, daemon=True)
        flusher.start()
        flusher.join(timeout=flush_timeout_s)
    kill_children(timeout_s=1.0)
    with contextlib.suppress(Exception):
        sys.stdout.flush()
        sys.stderr.flush()
    os._exit(code)
