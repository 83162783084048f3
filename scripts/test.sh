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
# Each worker imports torch, MLflow and Prefect and starts its own Prefect test server (18.4 s user + 1.8 s sys
# alone, measured 2026-12-18), and the balls pipeline's first run with the seven tests that continue from it stays
# on one worker; workers past 4 would mostly add servers (only 2 cores measured).
MAX_WORKERS=4
cores="$(nproc)"
exec .venv/bin/python -m pytest -n "$(( cores < MAX_WORKERS ? cores : MAX_WORKERS ))" "$@"
