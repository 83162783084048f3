#!/usr/bin/env bash
# Creates the repo-local virtual environment (.venv) and installs the project with the locked
# dependencies. Safe to re-run: it only installs what changed.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
py="${PYTHON:-python3}"
if [ ! -x .venv/bin/python ]; then
  "$py" -m venv .venv
fi
stamp=.venv/.bihil-installed
if [ ! -f "$stamp" ] || [ pyproject.toml -nt "$stamp" ] || [ requirements.lock -nt "$stamp" ]; then
  .venv/bin/python -m pip install --quiet --upgrade pip
  # The lock pins every transitive package; torch==2.13.0 resolves to the CPU build on this project's
  # machines. GPU users: install their CUDA torch 2.13.0 into .venv first (see README).
  .venv/bin/python -m pip install --quiet -c requirements.lock -e '.[dev]'
  touch "$stamp"
fi
