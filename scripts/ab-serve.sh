#!/usr/bin/env bash
# Two server builds side by side (BENCHMARKS.md): each serves models/default on its own loopback ports with an
# empty SQLite store, and wrk runs POST /v1/action and GET /healthz against them in alternating rounds, so both
# see the same machine. Bounded: ROUNDS x 2 builds x 2 routes x SECS seconds.
# Usage: scripts/ab-serve.sh OLD_BIN NEW_BIN   (CAC_AB_ROUNDS=3, CAC_AB_SECONDS=5, CAC_AB_CONNECTIONS=64)
set -euo pipefail
cd "$(dirname "$0")/.."
old="$1" new="$2"
ROUNDS="${CAC_AB_ROUNDS:-3}" SECS="${CAC_AB_SECONDS:-5}" CONN="${CAC_AB_CONNECTIONS:-64}"
if ! command -v wrk >/dev/null; then
  [ "$(id -u)" = 0 ] || { echo "wrk is missing: apt-get install wrk (as root)" >&2; exit 1; }
  apt-get install -y -q wrk >/dev/null
fi
work="$(mktemp -d /tmp/cac-ab.XXXXXX)"
pids=()
trap 'kill "${pids[@]}" 2>/dev/null || true; rm -rf "$work"' EXIT
cat > "$work/action.lua" <<'LUA'
wrk.method = "POST"
wrk.headers["Content-Type"] = "application/json"
wrk.body = '{"lat": 22.60, "lng": 114.05, "timestamp": "2016-07-04T08:30:00+08:00"}'
LUA
start() { # NAME BIN PORT
  mkdir -p "$work/$1"
  CAC_HTTP_ADDR="127.0.0.1:$3" CAC_GRPC_ADDR="127.0.0.1:$(($3 + 1))" CAC_ADMIN_ADDR="127.0.0.1:$(($3 + 2))" \
    CAC_DATA_DIR="$work/$1" CAC_MODEL=models/default RUST_LOG=warn "$2" >"$work/$1.log" 2>&1 &
  pids+=("$!")
  for _ in $(seq 100); do curl -fs "http://127.0.0.1:$3/readyz" >/dev/null && return; sleep 0.2; done
  echo "$1 did not become ready" >&2; cat "$work/$1.log" >&2; exit 1
}
start old "$old" 28080
start new "$new" 28180
rate() { # URL [SCRIPT]: requests/s
  wrk -t1 -c"$CONN" -d"${SECS}s" ${2:+-s "$2"} "$1" | awk '/Requests\/sec/ {print $2}'
}
echo "round build action_rps healthz_rps ratio"
for r in $(seq "$ROUNDS"); do
  for b in old new; do
    port=28080; [ "$b" = new ] && port=28180
    a=$(rate "http://127.0.0.1:$port/v1/action" "$work/action.lua")
    h=$(rate "http://127.0.0.1:$port/healthz")
    echo "$r $b $a $h $(python3 -c "print(f'{$a/$h:.3f}')")"
  done
done
