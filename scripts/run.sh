#!/usr/bin/env bash
# The main job on embedded defaults: build the release binaries and serve the bundled model (models/default).
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/env.sh
echo "[run] cargo build --release -p cac-server (the serving crate only: no trainer, no plotting)" >&2
cargo build --release -p cac-server --bin cac-server
echo "[run] starting cac-server on ${CAC_HTTP_ADDR:-127.0.0.1:8080} with ${CAC_MODEL:-models/default}" >&2
exec target/release/cac-server "$@"
