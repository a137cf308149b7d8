#!/usr/bin/env bash
# The decision log's CPU at the server, SQLite and PostgreSQL side by side in one run (BENCHMARKS.md,
# "Decision log"): for each store, CAC_COST_PAIRS pairs of fresh server starts with the log off and on,
# alternated; each serves POST /v1/action at a fixed, evenly paced rate (examples/loadgen http-rate, 64
# connections, loopback) for CAC_COST_SECONDS after 2 s of warm-up. From /proc: the server's CPU (user + system,
# every thread) per request, and the log writer thread's (`cac-decisions`) CPU per logged row; the logged rows
# come from the server's own counter (`cac_decisions_logged_total`). PostgreSQL runs when CAC_COST_POSTGRES_URL
# (or CAC_TEST_POSTGRES_URL) names one; its backend's CPU is not the server's and is not counted.
# Knobs: CAC_COST_RATE (7000 req/s), CAC_COST_SECONDS (8), CAC_COST_PAIRS (3), CAC_COST_PORT (19080),
# CAC_COST_DIR (runs/decision-log), CAC_COST_SERVER (another cac-server binary, e.g. an older build),
# CAC_COST_SERVER_ARGS (extra server flags, e.g. "--decision-log-flush-ms 100").
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/env.sh
RATE="${CAC_COST_RATE:-7000}"
SECS="${CAC_COST_SECONDS:-8}"
PAIRS="${CAC_COST_PAIRS:-3}"
PORT="${CAC_COST_PORT:-19080}"
OUT="${CAC_COST_DIR:-runs/decision-log}"
PG="${CAC_COST_POSTGRES_URL:-${CAC_TEST_POSTGRES_URL:-}}"
step() { printf '\n[decision-log-cost %s] %s\n' "$(date +%T)" "$*" >&2; }

cargo build --release --bin cac-server --bin cac-train --example loadgen
BIN=target/release
SERVER_BIN="${CAC_COST_SERVER:-$BIN/cac-server}"
LOADGEN=target/release/examples/loadgen
mkdir -p "$OUT"
scripts/load/week-of-traffic.sh "$BIN" "$OUT"
"$LOADGEN" bodies --model models/default --count 512 > "$OUT/bodies.jsonl"
TICK=$(getconf CLK_TCK)
cpu_of() { awk -v t="$TICK" '{ print ($14 + $15) / t }' "$1"; }  # utime + stime of a /proc stat file, seconds
writer_stat() { # PID: the stat file of its decision-log writer thread
  for f in /proc/"$1"/task/*; do [ "$(cat "$f/comm")" = cac-decisions ] && { echo "$f/stat"; return; }; done
  return 0 # none: the log is off
}
logged() { curl -sf "http://127.0.0.1:$PORT/metrics" | awk '/^cac_decisions_logged_total/ { n = $2 } END { print n + 0 }'; }

SUMMARY="$OUT/summary.md"
{
  echo "# scripts/decision-log-cost.sh, $(date -u +%FT%TZ), $(nproc) cores, $RATE req/s paced, ${SECS} s, server $SERVER_BIN"
  echo
  echo "| store | log | server CPU per request (us) | writer CPU per logged row (us) | rows logged | writer / request |"
  echo "| --- | --- | --- | --- | --- | --- |"
} > "$SUMMARY"

measure() { # STORE_NAME DATABASE_URL on|off
  local flags=()
  [ "$3" = off ] && flags=(--no-decision-log)
  timeout 600 "$SERVER_BIN" --model models/default --database-url "$2" --http-addr "127.0.0.1:$PORT" \
    --grpc-addr "127.0.0.1:$((PORT + 1))" --admin-addr "127.0.0.1:$((PORT + 2))" "${flags[@]}" ${CAC_COST_SERVER_ARGS:-} \
    > "$OUT/server.log" 2>&1 &
  local server=$!
  trap 'kill '"$server"' 2>/dev/null || true' EXIT
  for _ in $(seq 100); do curl -sf "http://127.0.0.1:$PORT/readyz" >/dev/null 2>&1 && break; sleep 0.2; done
  curl -sf "http://127.0.0.1:$PORT/readyz" >/dev/null || { cat "$OUT/server.log" >&2; kill $server; exit 1; }
  local pid
  pid=$(pgrep -P $server cac-server || echo $server)
  local paced=("$LOADGEN" http-rate --addr "127.0.0.1:$PORT" --rate "$RATE" --connections 64 --bodies "$OUT/bodies.jsonl")
  "${paced[@]}" --seconds 2 > /dev/null
  sleep 0.3 # the writer flushes every 100 ms: the warm-up's rows are written before the count
  local wstat cpu0 w0 rows0 line cpu1 w1 rows1
  wstat=$(writer_stat "$pid")
  cpu0=$(cpu_of "/proc/$pid/stat"); w0=$([ -n "$wstat" ] && cpu_of "$wstat" || echo 0); rows0=$(logged)
  line=$("${paced[@]}" --seconds "$SECS")
  sleep 0.3
  cpu1=$(cpu_of "/proc/$pid/stat"); w1=$([ -n "$wstat" ] && cpu_of "$wstat" || echo 0); rows1=$(logged)
  kill $server; wait $server 2>/dev/null || true
  local ok
  ok=$(sed -n 's/.*): \([0-9]*\) ok, \([0-9]*\) failed.*/\1/p' <<< "$line")
  python3 - "$1" "$3" "$cpu0" "$cpu1" "$w0" "$w1" "$rows0" "$rows1" "$ok" >> "$SUMMARY" <<'PY'
import sys
store, log, c0, c1, w0, w1, r0, r1, ok = sys.argv[1:]
per_req = (float(c1) - float(c0)) / max(int(ok), 1) * 1e6
rows = int(float(r1) - float(r0))
per_row = (float(w1) - float(w0)) / rows * 1e6 if rows else None
row_cells = f"{per_row:.2f} | {rows} | {per_row / per_req * 100:.1f} %" if rows else "- | 0 | -"
print(f"| {store} | {log} | {per_req:.1f} | {row_cells} |")
PY
  tail -n 1 "$SUMMARY" >&2
}

STORES=("sqlite|sqlite://$OUT/traffic.sqlite")
[ -n "$PG" ] && STORES+=("postgres|$PG")
for s in "${STORES[@]}"; do
  name="${s%%|*}" url="${s#*|}"
  [ "$name" = sqlite ] && rm -f "$OUT/traffic.sqlite"*
  step "$name: import the traffic profile"
  "$SERVER_BIN" import --data "$OUT/data" --database-url "$url"
done
# Pairs alternate stores and log off / on, so every cell of the table sees the same machine.
for pair in $(seq "$PAIRS"); do
  for s in "${STORES[@]}"; do
    name="${s%%|*}" url="${s#*|}"
    step "pair $pair, $name: log off, then on"
    measure "$name" "$url" off
    measure "$name" "$url" on
  done
done
cat "$SUMMARY"
