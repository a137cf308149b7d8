#!/usr/bin/env bash
# What a live (schema v3) request costs beside a v1 request at the same paced rate (BENCHMARKS.md, Serving, "A
# live request against a v1 request"): one release server over a SQLite store with a week of traffic imported, serving in turn (admin
# hot swap, alternating rounds) the reproduction's v1-features CAC (seed 1) and models/default (v3). Before each
# v3 round an hour of events is posted (a pickup, a drop-off and a vacant vehicle per slot in 300 cells), so its
# windows are read, not unknown. Each round: POST /v1/action evenly paced by `loadgen http-rate` at each rate,
# latency from the scheduled time, and the server's CPU per request from /proc (utime + stime).
# Knobs: CAC_LIVE_COST_RATES ("2000 8000"), CAC_LIVE_COST_ROUNDS (3), CAC_LIVE_COST_SECONDS (8),
# CAC_LIVE_COST_V1 (runs/repro/models/cac/seed-1), CAC_LIVE_COST_DIR (runs/live-cost), CAC_LIVE_COST_SERVER
# (another cac-server binary to measure, e.g. an older commit's release build), CAC_LIVE_COST_PERF (1: the
# round after the others is sampled by `perf record -g` into DIR/perf-MODEL-RATE.data, for `perf report`; the
# sampling itself costs the server CPU, so that round is left out of the table). Loopback only.
set -euo pipefail
cd "$(dirname "$0")/../.."
source scripts/env.sh
read -r -a RATES <<< "${CAC_LIVE_COST_RATES:-2000 8000}"
ROUNDS="${CAC_LIVE_COST_ROUNDS:-3}"
SECS="${CAC_LIVE_COST_SECONDS:-8}"
V1="${CAC_LIVE_COST_V1:-runs/repro/models/cac/seed-1}"
OUT="${CAC_LIVE_COST_DIR:-runs/live-cost}"
[ -e "$V1/latest" ] || { echo "[live-cost] no v1 model at $V1 (scripts/reproduce.sh trains it)" >&2; exit 1; }
step() { echo "[live-cost $(date +%T)] $*" >&2; }
step "building cac-server, cac-train and loadgen (release)"
cargo build --release --bin cac-server --bin cac-train --example loadgen
BIN=target/release
LOADGEN=target/release/examples/loadgen
mkdir -p "$OUT"
scripts/load/week-of-traffic.sh "$BIN" "$OUT"
rm -rf "$OUT/models" "$OUT/traffic.sqlite"*
"$BIN/cac-train" export --from "$V1/$(cat "$V1/latest")" --to "$OUT/models/v1" --version v1
"$BIN/cac-train" export --from models/default --to "$OUT/models/v3" --version v3
DB="sqlite://$OUT/traffic.sqlite"
"$BIN/cac-server" import --data "$OUT/data" --database-url "$DB"

export CAC_ADMIN_TOKEN="cost-admin-$(head -c 12 /dev/urandom | od -An -tx1 | tr -d ' \n')"
export CAC_INGEST_TOKEN="cost-ingest-$(head -c 12 /dev/urandom | od -An -tx1 | tr -d ' \n')"
pick_port() { python3 -c 'import socket; s = socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])'; }
HTTP_PORT=$(pick_port) GRPC_PORT=$(pick_port) ADMIN_PORT=$(pick_port)
HTTP="http://127.0.0.1:$HTTP_PORT" ADMIN="http://127.0.0.1:$ADMIN_PORT"
timeout 1800 "${CAC_LIVE_COST_SERVER:-$BIN/cac-server}" --model "$OUT/models/v1/v1" --model-dir "$OUT/models" --database-url "$DB" \
  --http-addr "127.0.0.1:$HTTP_PORT" --grpc-addr "127.0.0.1:$GRPC_PORT" --admin-addr "127.0.0.1:$ADMIN_PORT" \
  --no-snapshot-file > "$OUT/server.log" 2>&1 &
SERVER=$!
trap 'kill $SERVER 2>/dev/null || true' EXIT
for _ in $(seq 300); do curl -sf "$HTTP/readyz" >/dev/null 2>&1 && break; sleep 0.2; done
curl -sf "$HTTP/readyz" >/dev/null || { cat "$OUT/server.log" >&2; exit 1; }
PID=$(pgrep -P $SERVER cac-server || echo $SERVER)
cpu_ticks() { awk '{ print $14 + $15 }' "/proc/$PID/stat"; }
load_model() {
  curl -sf -X POST -H "authorization: Bearer $CAC_ADMIN_TOKEN" -H 'content-type: application/json' \
    -d "{\"name\": \"$1\", \"version\": \"$1\"}" "$ADMIN/admin/v1/models/load" > /dev/null
}
post_events() { # an hour of events up to now, in 300 cells of the city
  python3 - "$OUT/data/city.json" "$OUT" <<'PY'
import json, random, sys, time
city = json.load(open(sys.argv[1]))
rows, cols = city["rows"], city["cols"]
random.seed(7)
cells = [(random.randrange(rows), random.randrange(cols)) for _ in range(300)]
now = int(time.time())
events = []
for back in range(12):
    t = now - 60 - back * 300
    for i, (r, c) in enumerate(cells):
        events.append({"kind": "pickup", "row": r, "col": c, "event_time": t, "vehicle_id": f"p{i}"})
        events.append({"kind": "dropoff", "row": r, "col": c, "event_time": t, "vehicle_id": f"d{i}"})
        events.append({"kind": "vacant", "row": r, "col": c, "event_time": t, "vehicle_id": f"v{i}"})
for k in range(0, len(events), 5000):
    with open(f"{sys.argv[2]}/events-{k // 5000}.json", "w") as f:
        json.dump({"events": events[k:k + 5000]}, f)
PY
  for f in "$OUT"/events-*.json; do
    curl -sf -X POST -H "authorization: Bearer $CAC_INGEST_TOKEN" -H 'content-type: application/json' \
      --data-binary "@$f" "$HTTP/v1/traffic" > /dev/null
  done
  sleep 1.5  # the snapshot refresh
}
RESULTS="$OUT/rounds.tsv"
: > "$RESULTS"
step "alternating rounds: ${RATES[*]} req/s, $ROUNDS rounds of ${SECS} s per model and rate"
TOTAL=$ROUNDS
[ "${CAC_LIVE_COST_PERF:-0}" = 1 ] && TOTAL=$((ROUNDS + 1))
for round in $(seq "$TOTAL"); do
  # States at the current time, so that a v3 state's windows reach the events just posted.
  "$LOADGEN" bodies --model models/default --count 512 > "$OUT/bodies.jsonl"
  for model in v1 v3; do
    load_model "$model"
    [ "$model" = v3 ] && post_events
    for rate in "${RATES[@]}"; do
      perf=""
      if [ "${CAC_LIVE_COST_PERF:-0}" = 1 ] && [ "$round" -gt "$ROUNDS" ]; then
        perf record -F 1999 -g -p "$PID" -o "$OUT/perf-$model-$rate.data" -- sleep "$SECS" 2> /dev/null &
        perf=$!
      fi
      before=$(cpu_ticks)
      line=$("$LOADGEN" http-rate --addr "127.0.0.1:$HTTP_PORT" --bodies "$OUT/bodies.jsonl" --rate "$rate" \
        --connections 64 --seconds "$SECS")
      after=$(cpu_ticks)
      if [ -n "$perf" ]; then wait "$perf" || true; continue; fi
      printf '%s\t%s\t%s\t%s\t%s\n' "$model" "$rate" "$round" "$((after - before))" "$line" | tee -a "$RESULTS" >&2
    done
  done
done
curl -sf "$HTTP/metrics" | grep -E '^cac_features_source_total|^cac_live_events_total' > "$OUT/metrics.txt" || true
python3 - "$RESULTS" "$(getconf CLK_TCK)" <<'PY' | tee "$OUT/summary.md"
import re, statistics, sys
tick = int(sys.argv[2])
rows = {}
for line in open(sys.argv[1]):
    model, rate, rnd, ticks, text = line.rstrip("\n").split("\t")
    ok = int(re.search(r": (\d+) ok", text).group(1))
    p50 = float(re.search(r"p50 ([0-9.]+) ms", text).group(1))
    p99 = float(re.search(r"p99 ([0-9.]+) ms", text).group(1))
    failed = int(re.search(r"ok, (\d+) failed", text).group(1))
    cpu_us = int(ticks) / tick * 1e6 / max(ok, 1)
    rows.setdefault((int(rate), model), []).append((p50, p99, cpu_us, failed))
print("| rate (req/s) | model | p50 ms | p99 ms | server CPU us / request | failed | rounds |")
print("| --- | --- | --- | --- | --- | --- | --- |")
med = lambda xs: statistics.median(xs)
for (rate, model), rs in sorted(rows.items()):
    print(f"| {rate} | {model} | {med([r[0] for r in rs]):.3f} | {med([r[1] for r in rs]):.3f} | "
          f"{med([r[2] for r in rs]):.1f} | {sum(r[3] for r in rs)} | {len(rs)} |")
for rate in sorted({r for r, _ in rows}):
    a, b = rows.get((rate, "v1")), rows.get((rate, "v3"))
    if a and b:
        print(f"\n{rate} req/s: v3 / v1 median p50 {med([r[0] for r in b]) / med([r[0] for r in a]):.2f}, "
              f"p99 {med([r[1] for r in b]) / med([r[1] for r in a]):.2f}, "
              f"server CPU per request {med([r[2] for r in b]) / med([r[2] for r in a]):.2f}")
PY
