"""Shared fixtures: the `test` profile config, an isolated data tree, MLflow and Prefect harnesses."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")


@pytest.fixture
def data_dirs(tmp_path: Path) -> dict[str, str]:
    """Overrides that send every stage's output into a per-test temporary tree."""
    return {
        "paths.raw_dir": str(tmp_path / "raw"),
        "paths.processed_dir": str(tmp_path / "processed"),
        "paths.runs_dir": str(tmp_path / "runs"),
        "mlflow.tracking_uri": f"sqlite:///{tmp_path / 'mlflow.db'}",
    }


@pytest.fixture
def make_cfg(data_dirs):
    """Compose the `test` profile (plus overrides) into a plain dict, as a flow hands it to tasks."""
    from bihil.config import compose_config, to_dict

    def _make(*overrides: str) -> dict:
        base = ["profile=test"] + [f"{k}={v}" for k, v in data_dirs.items()]
        return to_dict(compose_config(base + list(overrides)))

    return _make


@pytest.fixture
def one_torch_thread():
    """One torch thread for the test (modules opt in with `pytestmark`): conv-heavy tests and closed-loop
    rollouts on a shared machine, where OpenMP threads contend (the test profile's train.num_threads does
    the same inside fit)."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture(scope="session")
def prefect_harness():
    """One Prefect test server for the whole session (it takes ~20 s to start)."""
    from prefect.testing.utilities import prefect_test_harness

    with prefect_test_harness(server_startup_timeout=180):
        yield


@pytest.hookimpl(tryfirst=True)  # before pytest-xdist's own hook reads the marks (scripts/test.sh runs `-n`)
def pytest_collection_modifyitems(config, items):
    """Under pytest-xdist's `--dist loadgroup` (pyproject's addopts): the tests that request a module-scoped
    fixture (a recorded demo, the balls pipeline's first run that the next tests continue from, in order) run on
    one worker, so the fixture is built once and the order holds. A test file's own `xdist_group` mark wins.
    Without xdist the mark does nothing."""
    for item in items:
        if item.get_closest_marker("xdist_group") is not None:
            continue
        defs = getattr(item, "_fixtureinfo", None)
        scopes = {fd.scope for fds in (defs.name2fixturedefs.values() if defs else ()) for fd in fds}
        if "module" in scopes:
            item.add_marker(pytest.mark.xdist_group(item.nodeid.split("::")[0]))
