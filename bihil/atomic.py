"""Write-to-temporary-then-rename, so a killed stage never leaves a file a later stage takes as finished.

A temporary is named `.<name>.<pid>.<host>.tmp` beside its final file. A killed write leaves it behind; a
later write of the same file, or `remove_stale_temporaries` over a folder, removes the ones it can prove
are stale: written on this host by a process that no longer exists. A temporary of a live process, or of
another host (a shared folder), is left alone. The older form `.<name>.<pid>.tmp` counts as this host's."""

from __future__ import annotations

import contextlib
import os
import re
import socket
from collections.abc import Iterator
from pathlib import Path

_TEMP = re.compile(r"^\.(?P<name>.+)\.(?P<pid>\d+)(?:\.(?P<host>[A-Za-z0-9_-]+))?\.tmp$")


def _host() -> str:
    """This machine's name as it goes into a temporary's name (letters, digits, '-' and '_' only)."""
    return re.sub(r"[^A-Za-z0-9_-]", "_", socket.gethostname()) or "host"


def temp_path_for(path: Path) -> Path:
    """The temporary sibling a file is written under until it is complete (same dir: rename is atomic)."""
    return path.with_name(f".{path.name}.{os.getpid()}.{_host()}.tmp")


def pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's live process
        return True
    return True


def is_stale_temporary(path: Path) -> bool:
    """Whether `path` is a temporary of this module whose writer is provably gone (this host, dead pid)."""
    m = _TEMP.match(path.name)
    if m is None:
        return False
    if m["host"] is not None and m["host"] != _host():
        return False
    pid = int(m["pid"])
    return pid != os.getpid() and not pid_alive(pid)


def _remove(path: Path) -> bool:
    try:
        if path.is_dir() and not path.is_symlink():
            import shutil

            shutil.rmtree(path)
        else:
            path.unlink()
    except FileNotFoundError:
        return False
    return True


def remove_stale_temporaries(folder: str | Path, name: str | None = None) -> list[Path]:
    """Remove the stale temporaries directly in `folder` (only those of the file `name`, if given); the
    paths removed. A missing folder has none."""
    folder = Path(folder)
    if not folder.is_dir():
        return []
    pattern = f".{_glob_escape(name)}.*.tmp" if name else ".*.tmp"
    return [p for p in sorted(folder.glob(pattern)) if is_stale_temporary(p) and _remove(p)]


def _glob_escape(name: str) -> str:
    import glob

    return glob.escape(name)


@contextlib.contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """Yield a temporary path to write; on success it is renamed to `path`, on error it is removed."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_temporaries(path.parent, path.name)
    tmp = temp_path_for(path)
    try:
        yield tmp
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def atomic_write_bytes(path: str | Path, data: bytes) -> None:
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)


def atomic_write_text(path: str | Path, text: str) -> None:
    atomic_write_bytes(path, text.encode("utf-8"))


@contextlib.contextmanager
def folder_lock(folder: str | Path, what: str) -> Iterator[Path]:
    """Hold `<folder>/.<what>.lock` (an advisory `flock`) for the body, so two runs of one stage on the same
    dataset cannot interleave their writes: a second run waits for the first (and then finds its outputs
    current). The kernel releases the lock when its holder exits, killed or not: nothing stale is left."""
    import fcntl

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f".{what}.lock"
    with open(path, "a+") as f:
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            f.seek(0)
            holder = f.read().strip() or "another process"
            print(f"{what}: {folder} is in use by {holder}; waiting for it to finish", flush=True)
            fcntl.flock(f, fcntl.LOCK_EX)
        f.seek(0)
        f.truncate()
        f.write(f"pid {os.getpid()} on {_host()}")
        f.flush()
        try:
            yield path
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)
