#!/usr/bin/env bash
# Serving load benchmark, loopback only and bounded in requests and time (BENCHMARKS.md, "Serving"):
#   1. the release server on a copy of models/default with a populated SQLite traffic store;
#   2. wrk at each concurrency against GET /healthz (a static JSON reply through the same HTTP stack: the
#      ceiling) and POST /v1/action in alternating rounds, reporting /v1/action as a ratio of the ceiling
#      (per round, and the median);
#   3. oha at a fixed rate of half the peak /v1/action throughput: p50 / p99 / p99.9 there; then the same rate
#      evenly paced by examples/loadgen http-rate (oha's -q sends in 1 ms bursts), latency from each scheduled
#      time, in CAC_LOAD_ROUNDS rounds with the median p99 (runs/load/paced-N.png: latency over each round),
#      each beside GET /healthz paced at the same rate and after 2 s of `loadgen stalls` (the CPU time the
#      machine itself withholds): the tail of the machine and the HTTP stack without our handler;
#   4. a sweep of paced rates from 5 to 90 % of the peak, /healthz and /v1/action at each (runs/load/sweep.png),
#      then 90-130 % of the peak without and with a deadline on each request (CAC_LOAD_DEADLINE_MS, 20):
#      what is read past its deadline is refused at once (429) instead of queueing in the connections, and
#      once more with a client that drops unsent what can no longer make its deadline (--drop-late);
#   5. StreamActions over many gRPC streams (examples/loadgen);
#   6. 50 hot swaps under HTTP load: no failed request, every model_version active while in flight;
#   7. a soak of CAC_LOAD_SOAK_REQUESTS requests (default 1 M) with the server's RSS sampled throughout.
# Knobs: CAC_LOAD_SECONDS (per wrk run and per paced run, default 5), CAC_LOAD_ROUNDS (alternating
# /healthz-/v1/action pairs per concurrency, and paced runs; default 5), CAC_LOAD_CONCURRENCY ("16 64 256"), CAC_LOAD_PORT_BASE
# (18080: HTTP, +1 gRPC, +2 admin), CAC_LOAD_DIR (runs/load), CAC_LOAD_SKIP (any of "http sweep grpc swap soak": steps to skip),
# CAC_LOAD_SERVER (another cac-server binary to measure, e.g. an older commit's release build for an A/B run:
# the clients, data and flags stay this tree's), CAC_LOAD_SERVER_ARGS (extra server flags, e.g.
# "--no-decision-log"), CAC_LOAD_DATABASE_URL (a PostgreSQL URL to serve from instead of the fresh SQLite file:
# the traffic is imported into it; its decision log grows from run to run), CAC_LOAD_PERF (1: one more wrk run of
# each endpoint under `perf record` into DIR/perf-{healthz,action}.data).
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/env.sh
SECS="${CAC_LOAD_SECONDS:-5}"
ROUNDS="${CAC_LOAD_ROUNDS:-5}"
read -r -a CONCURRENCY <<< "${CAC_LOAD_CONCURRENCY:-16 64 256}"
SOAK="${CAC_LOAD_SOAK_REQUESTS:-1000000}"
PORT="${CAC_LOAD_PORT_BASE:-18080}"
OUT="${CAC_LOAD_DIR:-runs/load}"
SKIP=" ${CAC_LOAD_SKIP:-} "
HTTP="http://127.0.0.1:$PORT"
GRPC="http://127.0.0.1:$((PORT + 1))"
ADMIN="http://127.0.0.1:$((PORT + 2))"
step() { printf '\n[load %s] %s\n' "$(date +%T)" "$*" >&2; }
skip() { [[ "$SKIP" == *" $1 "* ]]; }

step "tools: wrk (Debian) and oha (cargo)"
if ! command -v wrk >/dev/null; then
  [ "$(id -u)" = 0 ] || { echo "wrk is missing: apt-get install wrk (as root)" >&2; exit 1; }
  apt-get install -y -q wrk >/dev/null
fi
command -v oha >/dev/null || cargo install oha --locked --version 1.16.0
step "building cac-server, cac-train and the load clients (release)"
cargo build --release --bin cac-server --bin cac-train --example loadgen
BIN=target/release
LOADGEN=target/release/examples/loadgen
SERVER_BIN="${CAC_LOAD_SERVER:-$BIN/cac-server}"

mkdir -p "$OUT"
scripts/load/week-of-traffic.sh "$BIN" "$OUT"
step "two serving versions of models/default (the hot swap alternates them) and a fresh store"
rm -rf "$OUT/models" "$OUT/traffic.sqlite"*
for v in load-a load-b; do "$BIN/cac-train" export --from models/default --to "$OUT/models/default" --version "$v"; done
DB="${CAC_LOAD_DATABASE_URL:-sqlite://$OUT/traffic.sqlite}"
"$SERVER_BIN" import --data "$OUT/data" --database-url "$DB"  # the server under test migrates its own store
"$LOADGEN" bodies --model models/default --count 512 > "$OUT/bodies.jsonl"

TOKEN="load-$(head -c 16 /dev/urandom | od -An -tx1 | tr -d " \n")"
step "starting cac-server on $HTTP (gRPC $GRPC, admin $ADMIN)"
# `timeout` bounds the server's life even if this script is killed before its trap runs.
CAC_ADMIN_TOKEN="$TOKEN" timeout 3600 "$SERVER_BIN" --model "$OUT/models/default/load-a" \
  --model-dir "$OUT/models" --database-url "$DB" --http-addr "127.0.0.1:$PORT" \
  --grpc-addr "127.0.0.1:$((PORT + 1))" --admin-addr "127.0.0.1:$((PORT + 2))" ${CAC_LOAD_SERVER_ARGS:-} \
  > "$OUT/server.log" 2>&1 &
SERVER=$!
trap 'kill $SERVER 2>/dev/null || true' EXIT
for _ in $(seq 100); do curl -sf "$HTTP/readyz" >/dev/null 2>&1 && break; sleep 0.2; done
curl -sf "$HTTP/readyz" >/dev/null || { cat "$OUT/server.log" >&2; exit 1; }
PID=$(pgrep -P $SERVER cac-server || echo $SERVER)
rss_mb() { awk '/VmRSS/ {printf "%.1f", $2 / 1024}' "/proc/$PID/status"; }
SUMMARY="$OUT/summary.md"
{
  echo "# scripts/load.sh, $(date -u +%FT%TZ), $(nproc) cores, ${SECS} s per wrk run, server $SERVER_BIN ${CAC_LOAD_SERVER_ARGS:-}, store ${DB%%:*}"
  echo
  echo "| endpoint | connections | round | req/s | p50 ms | p99 ms | p99.9 ms | failed | ratio to /healthz |"
  echo "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"
} > "$SUMMARY"
median() { printf '%s\n' "$@" | sort -n | awk '{ v[NR] = $1 } END { print v[int((NR + 1) / 2)] }'; }
field() { sed -n "s/.* $1=\([0-9.]*\).*/\1/p" <<< "$2"; }
ms() { awk -v u="$1" 'BEGIN { printf "%.3f", u / 1000 }'; }
decisions_log() { # the decision log's counters so far: what it wrote and what it dropped
  curl -sf "$HTTP/metrics" | awk '/^cac_decisions_logged_total/ { l = $2 } /^cac_decisions_dropped_total/ { d = $2 }
    END { printf "decision log so far: %d rows written, %d dropped\n", l, d }'
}
PEAK=0
wrk_run() { # endpoint connections [bodies]
  local url=$HTTP$1 args=()
  [ -n "${3:-}" ] && args=(-- "$3")
  wrk -t 2 -c "$2" -d "${SECS}s" --latency -s scripts/load/wrk.lua "$url" "${args[@]}" | grep '^WRK '
}
if ! skip http; then
step "wrk: /healthz (ceiling) and /v1/action at ${CONCURRENCY[*]} connections, $ROUNDS alternating rounds of ${SECS} s"
curl -sf -X POST -H 'content-type: application/json' -d "$(head -1 "$OUT/bodies.jsonl")" "$HTTP/v1/action" > /dev/null
RATIOS=()
for c in "${CONCURRENCY[@]}"; do
  # Alternating rounds: the VM's speed drifts by tens of percent within a minute, and a ratio of two runs
  # taken back to back is only as good as the drift between them.
  ratios=()
  for round in $(seq "$ROUNDS"); do
    hello=$(wrk_run /healthz "$c")
    action=$(wrk_run /v1/action "$c" "$OUT/bodies.jsonl")
    ratio=$(awk -v a="$(field rps "$action")" -v h="$(field rps "$hello")" 'BEGIN { printf "%.2f", a / h }')
    ratios+=("$ratio")
    for pair in "/healthz|$hello|1.00" "/v1/action|$action|$ratio"; do
      IFS='|' read -r ep line r <<< "$pair"
      printf '| %s | %s | %s | %.0f | %s | %s | %s | %d | %s |\n' "$ep" "$c" "$round" "$(field rps "$line")" \
        "$(ms "$(field p50_us "$line")")" "$(ms "$(field p99_us "$line")")" "$(ms "$(field p999_us "$line")")" \
        "$(( $(field non2xx "$line") + $(field socket_errors "$line") ))" "$r" | tee -a "$SUMMARY"
    done
    PEAK=$(awk -v p="$PEAK" -v a="$(field rps "$action")" 'BEGIN { print (a > p ? a : p) }')
  done
  RATIOS+=("$c connections: median $(median "${ratios[@]}") (rounds: ${ratios[*]})")
done
echo -e "\n/v1/action as a ratio of /healthz, median over $ROUNDS alternating rounds:" | tee -a "$SUMMARY"
printf -- '- %s\n' "${RATIOS[@]}" | tee -a "$SUMMARY"
decisions_log | tee -a "$SUMMARY"
if [ "${CAC_LOAD_PERF:-0}" = 1 ]; then
  # One more wrk run of each endpoint at the first concurrency, the server sampled by perf (call graphs from
  # DWARF, so Rust frames without frame pointers unwind) and its CPU per request read from /proc: where the
  # microseconds of a request go (BENCHMARKS.md, "Where the time goes"). Not part of the table above.
  for ep in healthz action; do
    path=/healthz bodies=""
    [ "$ep" = action ] && path=/v1/action bodies="$OUT/bodies.jsonl"
    perf record -F 999 --call-graph dwarf,16384 -p "$PID" -o "$OUT/perf-$ep.data" -- sleep "$SECS" 2> /dev/null &
    recorder=$!
    before=$(awk '{ print $14 + $15 }' "/proc/$PID/stat")
    line=$(wrk_run "$path" "${CONCURRENCY[0]}" "$bodies")
    after=$(awk '{ print $14 + $15 }' "/proc/$PID/stat")
    wait "$recorder" || true
    awk -v t=$((after - before)) -v hz="$(getconf CLK_TCK)" -v rps="$(field rps "$line")" -v s="$SECS" -v ep="$ep" \
      'BEGIN { printf "perf round %s: %.0f req/s, server %.1f us of CPU per request (sampled)\n", ep, rps, t / hz * 1e6 / (rps * s) }' \
      | tee -a "$SUMMARY"
  done
fi

HALF=$(awk -v p="$PEAK" 'BEGIN { printf "%d", p / 2 }')
step "oha: /v1/action at a fixed $HALF req/s (half of the peak $PEAK), 64 connections, ${SECS} s"
oha -z "${SECS}s" -c 64 -q "$HALF" --latency-correction --no-tui --output-format json -m POST \
  -H 'content-type: application/json' -d "$(head -1 "$OUT/bodies.jsonl")" "$HTTP/v1/action" > "$OUT/oha-half.json"
python3 - "$OUT/oha-half.json" "$HALF" <<'PY' | tee -a "$SUMMARY"
import json, sys
r = json.load(open(sys.argv[1]))
s, p = r["summary"], r["latencyPercentiles"]
codes = r.get("statusCodeDistribution", {})
# oha cancels what is in flight when its -z time is up ("aborted due to deadline"): not server failures.
errors = {k: v for k, v in r.get("errorDistribution", {}).items() if "aborted due to deadline" not in k}
failed = sum(v for k, v in codes.items() if not k.startswith("2")) + sum(errors.values())
print(f"\nFixed rate {sys.argv[2]} req/s (half of peak; oha -q, in bursts of rate/1000 each ms): achieved {s['requestsPerSec']:.0f} req/s, "
      f"p50 {p['p50'] * 1e3:.3f} ms, p99 {p['p99'] * 1e3:.3f} ms, p99.9 {p['p99.9'] * 1e3:.3f} ms, {failed} failed")
PY
step "loadgen http-rate: /v1/action and GET /healthz at the same $HALF req/s, evenly paced, 64 connections, $ROUNDS rounds of ${SECS} s each"
paced() { # http-rate's endpoint arguments
  "$LOADGEN" http-rate --addr "127.0.0.1:$PORT" --rate "$HALF" --connections 64 --seconds "$SECS" "$@"
}
p99() { sed -n 's/.* p99 \([0-9.]*\) ms, p99\.9.*/\1/p' <<< "$1"; }
P99S=()
HELLO_P99S=()
LOST=()
for round in $(seq "$ROUNDS"); do
  # The machine's own stalls just before the round (every core spinning, 2 s): on a VM the host takes vCPUs
  # away for milliseconds at a time, and the share of time it does is a floor under the tail.
  stalls=$("$LOADGEN" stalls --seconds 2)
  LOST+=("$(sed -n 's/.* \([0-9.]*\) % of core time lost.*/\1/p' <<< "$stalls")")
  # The static /healthz at the same rate: the tail of the machine and the HTTP stack without our handler.
  hello=$(paced --path /healthz)
  line=$(paced --bodies "$OUT/bodies.jsonl" --plot "$OUT/paced-$round.png")
  printf 'round %s: %s\n  reference: %s\n  just before: %s\n' "$round" "$line" "$hello" "$stalls" | tee -a "$SUMMARY"
  P99S+=("$(p99 "$line")")
  HELLO_P99S+=("$(p99 "$hello")")
done
{
  echo "Paced p99 at half of peak, median over $ROUNDS rounds: /v1/action $(median "${P99S[@]}") ms (rounds: ${P99S[*]});" \
    "GET /healthz at the same rate $(median "${HELLO_P99S[@]}") ms (rounds: ${HELLO_P99S[*]})"
  echo "Core time the machine withheld just before each round (% in stalls > 1 ms): ${LOST[*]}"
  decisions_log
} | tee -a "$SUMMARY"
fi

if ! skip http && ! skip sweep; then
  RATES=$(awk -v p="$PEAK" 'BEGIN { n = split("0.05 0.1 0.25 0.5 0.75 0.9", f, " ");
    for (i = 1; i <= n; i++) printf "%s%d", (i > 1 ? "," : ""), p * f[i] }')
  step "sweep: GET /healthz then /v1/action paced at $RATES req/s (5-90 % of the peak), ${SECS} s each"
  echo -e "\nLatency against offered load (loadgen sweep; $OUT/sweep.png):\n" >> "$SUMMARY"
  "$LOADGEN" sweep --addr "127.0.0.1:$PORT" --bodies "$OUT/bodies.jsonl" --rates "$RATES" \
    --seconds "$SECS" --plot "$OUT/sweep.png" | tee -a "$SUMMARY"
  # Past the knee the queue is in the connections; requests that carry a deadline (x-request-deadline) and
  # are read too late are refused at once (429), which frees their connections. Both ways at each rate.
  KNEE=$(awk -v p="$PEAK" 'BEGIN { printf "%d,%d,%d", p * 0.9, p * 1.1, p * 1.3 }')
  DEADLINE_MS="${CAC_LOAD_DEADLINE_MS:-20}"
  step "past the knee: /v1/action paced at $KNEE req/s (90-130 % of the peak), without and with a ${DEADLINE_MS} ms deadline"
  echo -e "\nPast the knee, without deadlines:\n" >> "$SUMMARY"
  "$LOADGEN" sweep --addr "127.0.0.1:$PORT" --bodies "$OUT/bodies.jsonl" --rates "$KNEE" \
    --seconds "$SECS" | tee -a "$SUMMARY"
  echo -e "\nPast the knee, each request due ${DEADLINE_MS} ms after its scheduled time:\n" >> "$SUMMARY"
  "$LOADGEN" sweep --addr "127.0.0.1:$PORT" --bodies "$OUT/bodies.jsonl" --rates "$KNEE" \
    --seconds "$SECS" --deadline-ms "$DEADLINE_MS" | tee -a "$SUMMARY"
  # A client that keeps deadlines (as gRPC clients do) does not send what can no longer make it.
  echo -e "\nPast the knee, due ${DEADLINE_MS} ms after, the client dropping what can no longer make it:\n" >> "$SUMMARY"
  "$LOADGEN" sweep --addr "127.0.0.1:$PORT" --bodies "$OUT/bodies.jsonl" --rates "$KNEE" \
    --seconds "$SECS" --deadline-ms "$DEADLINE_MS" --drop-late | tee -a "$SUMMARY"
fi

if ! skip grpc; then
  step "gRPC StreamActions: 256 streams x 2000 states, window 8"
  echo | tee -a "$SUMMARY"
  "$LOADGEN" grpc-stream --grpc "$GRPC" --model models/default --streams 256 --states-per-stream 2000 \
    --connections 4 --window 8 --max-seconds 120 | tee -a "$SUMMARY"
  step "gRPC fairness: 100 streams at 10 states/s alone, then beside one stream sending as fast as it can"
  "$LOADGEN" grpc-fair --grpc "$GRPC" --model models/default --streams 100 --rate 10 --seconds 10 \
    | tee -a "$SUMMARY"
  step "gRPC one stream: 20,000 states at once (paced by --stream-message-rate, none refused)"
  "$LOADGEN" grpc-stream --grpc "$GRPC" --model models/default --streams 1 --states-per-stream 20000 \
    --connections 1 --window 20000 --max-seconds 60 | tee -a "$SUMMARY"
fi
if ! skip swap; then
  step "50 hot swaps between load-a and load-b under 32 HTTP connections"
  CAC_ADMIN_TOKEN="$TOKEN" "$LOADGEN" swap --http "$HTTP" --admin "$ADMIN" --model models/default \
    --name default --versions load-a,load-b --swaps 50 --connections 32 --interval-ms 100 | tee -a "$SUMMARY"
fi
if ! skip soak; then
  step "soak: $SOAK requests to /v1/action at 64 connections, RSS sampled every 5 s"
  echo -e "\nRSS soak ($SOAK requests, 64 connections): before $(rss_mb) MB" | tee -a "$SUMMARY"
  oha -n "$SOAK" -c 64 --no-tui --output-format json -m POST -H 'content-type: application/json' \
    -d "$(head -1 "$OUT/bodies.jsonl")" "$HTTP/v1/action" > "$OUT/oha-soak.json" &
  LOADER=$!
  samples=()
  while kill -0 $LOADER 2>/dev/null; do samples+=("$(rss_mb)"); sleep 5; done
  wait $LOADER
  python3 - "$OUT/oha-soak.json" "$(rss_mb)" "${samples[@]}" <<'PY' | tee -a "$SUMMARY"
import json, sys
r = json.load(open(sys.argv[1]))
codes = r.get("statusCodeDistribution", {})
ok = sum(v for k, v in codes.items() if k.startswith("2"))
after, samples = float(sys.argv[2]), [float(x) for x in sys.argv[3:]]
print(f"RSS soak: {ok} ok of {sum(codes.values())} at {r['summary']['requestsPerSec']:.0f} req/s; "
      f"RSS every 5 s (MB): {' '.join(f'{x:.0f}' for x in samples)}; after {after:.1f} MB")
PY
fi
step "done: $SUMMARY"
