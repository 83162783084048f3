"""The one-way layers (pyproject.toml `[tool.importlinter]`, docs/architecture.md): the package keeps them, and a
back-edge added to a copy of it breaks the contract, so CI fails on one."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
LINT = "import sys; from importlinter.cli import lint_imports; sys.exit(lint_imports(no_cache=True))"


def _lint(root: Path) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-c", LINT],
        cwd=root, env={"PYTHONPATH": str(root), "PATH": ""}, capture_output=True, text=True, timeout=120,
    )  # fmt: skip


def test_the_package_keeps_its_layers():
    res = _lint(ROOT)
    assert res.returncode == 0, res.stdout + res.stderr
    assert "1 kept, 0 broken" in res.stdout


def test_a_back_edge_breaks_the_contract(tmp_path):
    shutil.copytree(ROOT / "bihil", tmp_path / "bihil", ignore=shutil.ignore_patterns("__pycache__"))
    shutil.copy(ROOT / "pyproject.toml", tmp_path)
    splits = tmp_path / "bihil" / "data" / "splits.py"  # the data layer reaching up into the evaluation
    splits.write_text(
        splits.read_text() + "\n\ndef _late():\n    from bihil.eval.report import ALL\n\n    return ALL\n"
    )
    res = _lint(tmp_path)
    assert res.returncode != 0
    assert "0 kept, 1 broken" in res.stdout and "bihil.data.splits -> bihil.eval.report" in res.stdout
