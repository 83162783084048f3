"""A stage's code digest follows what its flow file imports (bihil/stage_code.py): an edit to a module a stage
runs reruns that stage, an edit elsewhere reruns nothing. Checked on a copy of the sources, edited for real, in a
fresh interpreter (so grimp reads the edited copy)."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

# In the copy: for each edit, the stages whose fingerprint changes and why (`explain`), the edit then undone.
PROBE = r"""
import json, sys
from pathlib import Path
from bihil import pipeline as pl
from bihil.config import compose_config, to_dict
from bihil.paths import PROJECT_ROOT

cfg = to_dict(compose_config(["profile=test", "aggregate.rounds=1"]))
stages = pl.plan(cfg)
before = {s.id: pl.fingerprint(cfg, s).parts for s in stages}
out = {}
for rel, text in json.loads(sys.argv[1]).items():
    path = PROJECT_ROOT / rel
    old = path.read_bytes() if path.exists() else None
    path.write_text((old or b"").decode() + text)
    pl.clear_code_cache()
    after = {s.id: pl.fingerprint(cfg, s).parts for s in stages}
    out[rel] = {i: pl.explain(before[i], after[i]) for i in after if after[i] != before[i]}
    path.write_bytes(old) if old is not None else path.unlink()
print(json.dumps(out))
"""


@pytest.fixture(scope="module")
def edited(tmp_path_factory):
    """Which stages rerun after each edit (a comment line appended, or a new module)."""
    tmp = tmp_path_factory.mktemp("code")
    for name in ("bihil", "flows", "conf"):
        shutil.copytree(ROOT / name, tmp / name, ignore=shutil.ignore_patterns("__pycache__"))
    shutil.copy(ROOT / "pyproject.toml", tmp)
    line = "\n# an edit that changes no behaviour\n"
    edits = {
        "bihil/aggregate/rollouts.py": line,
        "bihil/sim/balls.py": line,
        "bihil/eval/closed_loop.py": line,
        "bihil/data/dabi.py": line,
        "bihil/embed/encoders.py": line,
        "bihil/train/loop.py": line,
        "flows/evaluate.py": line,
        "bihil/nothing_imports_me.py": "X = 1\n",
    }
    res = subprocess.run(
        [sys.executable, "-c", PROBE, json.dumps(edits)], cwd=tmp, env={"PYTHONPATH": str(tmp), "PATH": ""},
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert res.returncode == 0, res.stderr
    return json.loads(res.stdout.strip().splitlines()[-1])


def _names(ids) -> set[str]:
    return {i.split(".")[0] for i in ids}


DATA = {"record", "convert", "annotate", "augment", "embed"}
TRAIN_AND_AFTER = {"train_high", "train_low", "select_low", "aggregate", "evaluate"}


def test_an_edit_to_a_module_a_stage_imports_reruns_it_and_names_the_file(edited):
    # The bug this replaced: the evaluation's hand-kept list left out modules it imports, so an edit to one
    # of them left a stale table cached.
    for rel in ("bihil/eval/closed_loop.py", "bihil/sim/balls.py"):  # balls: the task's sim_module, by name
        assert _names(edited[rel]) == {"evaluate", "aggregate", "select_low"}, rel  # select_low: closed-loop trials
        assert edited[rel]["evaluate"] == f"code changed: {rel}"
    # The aggregation rounds import the rollouts; the evaluation does not (it reads the rounds' models, as
    # inputs: a round that trains another model reruns it through its input digest).
    rollouts = edited["bihil/aggregate/rollouts.py"]
    assert _names(rollouts) == {"aggregate"} and len(rollouts) == 4  # every trained high level's rounds
    assert set(rollouts.values()) == {"code changed: bihil/aggregate/rollouts.py"}


def test_an_edit_reruns_nothing_that_does_not_import_it(edited):
    assert set(edited["flows/evaluate.py"]) == {"evaluate"}
    assert edited["bihil/nothing_imports_me.py"] == {}
    # Training code is not evaluation code: the evaluation loads checkpoints through bihil.policy.checkpoints.
    assert _names(edited["bihil/train/loop.py"]) == {"train_high", "train_low", "aggregate"}


def test_data_and_embedding_edits_rerun_their_stage_and_what_trains_on_it(edited):
    assert _names(edited["bihil/data/dabi.py"]) == {"augment", "train_high", "train_low", "aggregate"}
    assert _names(edited["bihil/embed/encoders.py"]) == {"embed"} | TRAIN_AND_AFTER
    # Recording is keyed by the simulator's config and the package version, not by code.
    assert not any("record" in _names(v) for v in edited.values())
    assert not _names(edited["bihil/embed/encoders.py"]) & (DATA - {"embed"})
