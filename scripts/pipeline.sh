#!/usr/bin/env bash
# The main job: installs into .venv if needed, then runs the pipeline's stages on the default config.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
bash scripts/bootstrap.sh
export MUJOCO_GL="${MUJOCO_GL:-egl}"
exec .venv/bin/python flows/record.py "$@"
