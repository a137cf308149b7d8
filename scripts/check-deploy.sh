#!/usr/bin/env bash
# Offline validation of deploy/ (scripts/check-deploy.py), in its own virtual environment outside the repo.
set -euo pipefail
cd "$(dirname "$0")/.."
VENV="${CAC_CACHE:-$HOME/.cache/cac-serve}/deploy-check-1.37.0"
if [ ! -x "$VENV/bin/kubernetes-validate" ]; then
  python3 -m venv "$VENV"
  "$VENV/bin/pip" install -q "kubernetes-validate==1.37.0" "PyYAML==6.0.2"
fi
exec "$VENV/bin/python" scripts/check-deploy.py
