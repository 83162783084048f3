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
# Each worker imports torch, MLflow and Prefect and starts its own Prefect test server (a one-test run that only
# starts it: 18.4 s user + 1.8 s sys), and the balls pipeline's first run with the tests that continue from it stays
# on one worker (1052 s of the 1521 s wall of the whole suite on 2 workers, 2 cores at load ~7, 2026-12-18; the
# two workers were busy 1473 s and 1465 s). Workers past 4 would mostly add servers (only 2 cores measured).
MAX_WORKERS=4
cores="$(nproc)"
exec .venv/bin/python -m pytest -n "$(( cores < MAX_WORKERS ? cores : MAX_WORKERS ))" "$@"
