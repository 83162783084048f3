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


def xdist_group_of(item) -> str | None:
    """The worker group a test belongs to: its file's own `xdist_group` mark, else its file when it requests a
    module-scoped fixture (a recorded demo; the balls pipeline's first run, which the next tests continue from,
    in order); None: any worker."""
    mark = item.get_closest_marker("xdist_group")
    if mark is not None:
        return str(mark.args[0] if mark.args else mark.kwargs.get("name", "default"))
    info = getattr(item, "_fixtureinfo", None)
    scopes = {fd.scope for fds in (info.name2fixturedefs.values() if info else ()) for fd in fds}
    return item.nodeid.split("::")[0] if "module" in scopes else None


@pytest.hookimpl(tryfirst=True)  # before pytest-xdist's own hook, which reads the marks
def pytest_collection_modifyitems(config, items):
    """Under pytest-xdist's `--dist loadgroup` (scripts/test.sh runs `-n`; pyproject's addopts): the tests of a
    group run on one worker, so a module-scoped fixture is built once and the order holds. Without xdist the
    marks do nothing.

    pytest-xdist 3.8.0 groups by a `@group` suffix it writes into `item._nodeid`, which pytest 9.2 no longer
    reads (its ids are structured: pytest-dev/pytest-xdist#1386, open); without the suffix every test was
    scheduled on its own and the balls pipeline's first run was built twice (measured 2026-12-18). So the
    suffix goes into the structured id here; tests/test_xdist_groups.py checks that the grouping holds."""
    regroup = bool(getattr(config.option, "loadgroup", False))  # set on xdist's workers under loadgroup
    for item in items:
        group = xdist_group_of(item)
        if group is None:
            continue
        if item.get_closest_marker("xdist_group") is None:
            item.add_marker(pytest.mark.xdist_group(group))
        if regroup and not item.nodeid.endswith(f"@{group}") and hasattr(item, "_id"):
            item._id = type(item._id).parse(f"{item.nodeid}@{group}")
