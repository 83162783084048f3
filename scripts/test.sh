#!/usr/bin/env bash
# The test command: installs into .venv if needed, then runs the whole suite on the `test` profile.
# pytest's exit code passes through, so "no tests collected" (5) fails like any other failure.
# The tests run in parallel on this machine's cores (pytest-xdist, at most MAX_WORKERS), grouped as
# tests/conftest.py says (pyproject's `--dist loadgroup`); arguments come after, so `-n 0` runs them in one process.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
bash scripts/bootstrap.sh
export MUJOCO_GL="${MUJOCO_GL:-egl}"
# Each worker starts its own Prefect test server and imports torch, MLflow and Prefect: more workers than this
# buy little while the longest group (the balls pipeline's run and the tests that continue from it) runs alone.
MAX_WORKERS=4
cores="$(nproc)"
exec .venv/bin/python -m pytest -n "$(( cores < MAX_WORKERS ? cores : MAX_WORKERS ))" "$@"
