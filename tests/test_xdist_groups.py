"""scripts/test.sh runs the suite on several pytest-xdist workers with pyproject's `--dist loadgroup`: the tests
tests/conftest.py groups (those that request a module-scoped fixture; a file with its own `xdist_group` mark)
run on one worker, so the fixture is built once and the order holds. Checked on a small suite in a subprocess
(pytest-xdist 3.8.0 stopped grouping silently on pytest 9.2: pytest-dev/pytest-xdist#1386)."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

# The two tests collected first share a module-scoped fixture: scheduled one by one, they would go to the two
# workers (each worker's first unit of work).
SHARED = """
import os
from pathlib import Path

import pytest

LOG = Path(__file__).with_name("log.txt")


def note(what):
    with LOG.open("a") as f:
        f.write(f"{what} {os.getpid()}\\n")


@pytest.fixture(scope="module")
def built():
    note("fixture")


def test_g1(built):
    note("grouped")


def test_g2(built):
    note("grouped")


def test_free1():
    note("free")


def test_g3(built):
    note("grouped")


def test_free2():
    note("free")
"""

# A file grouped by its own mark (as tests/test_faults.py, whose last test reads what the others recorded).
MARKED = """
import os

import pytest

from test_shared import note

pytestmark = pytest.mark.xdist_group("marked")
SEEN = []


def test_m1():
    SEEN.append(1)
    note("marked")


def test_m2():
    SEEN.append(2)
    note("marked")


def test_m3():
    assert SEEN == [1, 2]
    note("marked")
"""


def test_grouped_tests_run_on_one_worker_and_build_their_fixture_once(tmp_path):
    shutil.copy(ROOT / "tests" / "conftest.py", tmp_path)
    (tmp_path / "test_shared.py").write_text(SHARED)
    (tmp_path / "test_marked.py").write_text(MARKED)
    # The project's pytest settings (the addopts that choose loadgroup), on this directory's tests.
    cmd = [sys.executable, "-m", "pytest", "-n", "2", "-c", str(ROOT / "pyproject.toml"), "--rootdir", str(tmp_path),
           "-p", "no:cacheprovider", "-q", str(tmp_path)]  # fmt: skip
    out = subprocess.run(cmd, cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    assert "8 passed" in out.stdout, out.stdout[-3000:]
    rows = [line.split() for line in (tmp_path / "log.txt").read_text().splitlines()]
    pids = {what: [pid for w, pid in rows if w == what] for what in ("fixture", "grouped", "free", "marked")}
    assert len(pids["fixture"]) == 1, rows  # built once
    assert set(pids["grouped"]) == set(pids["fixture"]) and len(pids["grouped"]) == 3, rows
    assert len(set(pids["marked"])) == 1 and len(pids["marked"]) == 3, rows
    assert len({pid for _, pid in rows}) == 2, rows  # and the work did go to both workers
