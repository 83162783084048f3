#!/usr/bin/env bash
# The MLflow UI on 127.0.0.1 over the project's tracking store (sqlite:///<repo>/mlflow.db unless
# mlflow.tracking_uri says otherwise). Extra arguments are Hydra overrides, e.g. mlflow.tracking_uri=...
# Compare variants: experiment bihil-<task>, filter e.g. `tags.variant = 'bihil'` or `tags.pipeline = 'true'`.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
uri="$(.venv/bin/python -c 'import sys; from bihil.config import compose_config, to_dict; from bihil.tracking import tracking_uri; print(tracking_uri(to_dict(compose_config(sys.argv[1:]))))' "$@")"
port="${MLFLOW_PORT:-5000}"
echo "MLflow UI: http://127.0.0.1:${port} (store ${uri})"
exec .venv/bin/mlflow ui --backend-store-uri "$uri" --host 127.0.0.1 --port "$port"
