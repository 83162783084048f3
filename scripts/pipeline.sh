#!/usr/bin/env bash
# The main job: installs into .venv if needed, then runs the full pipeline as a Prefect deployment on the
# default config (task balls, profile quick): a local Prefect server (127.0.0.1:4200, SQLite under
# .prefect/), the served deployment bihil/full-pipeline, one run with the given Hydra overrides, then
# everything stopped (bihil/serve.py). Example: bash scripts/pipeline.sh task=balls profile=quick
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
bash scripts/bootstrap.sh
export MUJOCO_GL="${MUJOCO_GL:-egl}"
exec .venv/bin/python -m bihil.serve "$@"
