#!/usr/bin/env bash
# The test command: installs into .venv if needed, then runs the whole suite on the `test` profile.
# pytest's exit code passes through, so "no tests collected" (5) fails like any other failure.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
bash scripts/bootstrap.sh
export MUJOCO_GL="${MUJOCO_GL:-egl}"
exec .venv/bin/python -m pytest "$@"
