#!/usr/bin/env bash
# Times scripts/run.sh from a fresh clone of HEAD (empty cargo target) until the server answers /readyz, then
# stops it. The crate registry and libtorch caches outside the repo are reused, as on a second run of a machine.
# Usage: scripts/cold-run-time.sh [REV]   (prints "cold run.sh: N s" last; CAC_COLD_KEEP=DIR keeps the clone,
# with its built target, in DIR)
set -euo pipefail
cd "$(dirname "$0")/.."
rev="${1:-HEAD}"
dir="${CAC_COLD_KEEP:-$(mktemp -d /tmp/cac-cold.XXXXXX)}"
mkdir -p "$dir"
cleanup() {
  kill "${pid:-0}" 2>/dev/null || true
  if [ -n "${CAC_COLD_KEEP:-}" ]; then rm -f "$dir/log"; else rm -rf "$dir"; fi
}
trap cleanup EXIT
git clone -q . "$dir/repo"
git -C "$dir/repo" checkout -q "$rev"
port() { python3 -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1",0)); print(s.getsockname()[1])'; }
export CAC_HTTP_ADDR="127.0.0.1:$(port)" CAC_GRPC_ADDR="127.0.0.1:$(port)" CAC_ADMIN_ADDR="127.0.0.1:$(port)"
start=$(date +%s)
(cd "$dir/repo" && exec scripts/run.sh) >"$dir/log" 2>&1 &
pid=$!
until curl -fs "http://$CAC_HTTP_ADDR/readyz" >/dev/null 2>&1; do
  kill -0 "$pid" 2>/dev/null || { tail -n 30 "$dir/log"; echo "scripts/run.sh exited before it was ready" >&2; exit 1; }
  sleep 1
done
echo "cold run.sh ($(git -C "$dir/repo" rev-parse --short HEAD)): $(( $(date +%s) - start )) s"
