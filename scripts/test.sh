#!/usr/bin/env bash
# Every test: installs what it needs (libtorch), then runs the unit, integration and doc tests.
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/env.sh
echo "[test] cargo test --all-targets" >&2
cargo test --all-targets "$@"
echo "[test] cargo test --doc" >&2
cargo test --doc
