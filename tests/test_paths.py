"""Outputs go under the directory the command is run from; the code and its conf/ come from the checkout."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from bihil import paths


def test_relative_paths_are_under_the_working_directory(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert paths.resolve("data/raw") == tmp_path / "data" / "raw"
    assert paths.resolve(tmp_path / "x") == tmp_path / "x"
    assert paths.resolve("~/x") == Path.home() / "x"
    assert paths.PROJECT_ROOT != tmp_path  # the code stays where it is


def test_conf_dir_is_the_checkouts_then_the_working_directorys(tmp_path):
    assert paths.CONF_DIR == (paths.PROJECT_ROOT / "conf").resolve()
    bare = tmp_path / "site-packages"  # a package installed without its checkout: no conf/ beside it
    bare.mkdir()
    with pytest.raises(paths.ConfigDirError, match="config.yaml"):
        paths.find_conf_dir(bare, cwd=tmp_path)
    (tmp_path / "conf").mkdir()
    (tmp_path / "conf" / "config.yaml").write_text("defaults: []\n")
    assert paths.find_conf_dir(bare, cwd=tmp_path) == (tmp_path / "conf").resolve()


def test_a_command_run_from_another_directory_writes_there(tmp_path):
    """A fresh process started in another directory (as a second checkout sharing this venv would be):
    it composes the checkout's conf/ and every default output path is under its own working directory."""
    code = (
        "import json\n"
        "from bihil.config import compose_config, to_dict\n"
        "from bihil.data.layout import DatasetLayout\n"
        "from bihil.train.low_level import default_run_dir\n"
        "from bihil.paths import CONF_DIR\n"
        "cfg = to_dict(compose_config(['profile=test']))\n"
        "lay = DatasetLayout.from_config(cfg)\n"
        "print(json.dumps({'conf': str(CONF_DIR), 'raw': str(lay.raw_dir), 'processed': str(lay.processed_dir),"
        " 'runs': str(default_run_dir(cfg, 'bihil'))}))\n"
    )
    done = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    out = json.loads(done.stdout.strip().splitlines()[-1])
    assert Path(out["conf"]) == (paths.PROJECT_ROOT / "conf").resolve()
    assert out["raw"] == str(tmp_path / "data" / "raw" / "balls")
    assert out["processed"] == str(tmp_path / "data" / "processed" / "balls")
    assert out["runs"] == str(tmp_path / "runs" / "balls" / "low" / "bihil")
