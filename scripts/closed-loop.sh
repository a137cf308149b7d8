#!/usr/bin/env bash
# The closed loop at full size (docs/design.md §9.2, docs/results/closed-loop.md): the release cac-server serving
# a checkpoint on a driven clock with the data set's train profile imported into a fresh SQLite store, and
# cac-loop running the mixed world (hails, the test week) through it at robotaxi shares 1 / 10 / 50 %, beside
# the same runs in process; then the server's decision log with the reported outcomes is exported (for
# `cac-train ope --log`). Loopback only; the server stops with the script.
# Knobs: CAC_LOOP_DATA (runs/repro/data), CAC_LOOP_WORLD (runs/repro/synth/world.json), CAC_LOOP_MODEL
# (models/default: the model folder the server serves; its latest version is scored in process),
# CAC_LOOP_SEEDS (3), CAC_LOOP_SHARES (0.01,0.1,0.5), CAC_LOOP_OUT (runs/closed-loop), CAC_LOOP_FLEET_AWARE=1
# (the server with --fleet-aware, the in-process runs with the same discount), CAC_LOOP_ARGS (more cac-loop
# flags, e.g. --split validation).
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/env.sh
DATA="${CAC_LOOP_DATA:-runs/repro/data}"
WORLD="${CAC_LOOP_WORLD:-runs/repro/synth/world.json}"
MODEL="${CAC_LOOP_MODEL:-models/default}"
OUT="${CAC_LOOP_OUT:-runs/closed-loop}"
for f in "$DATA/dataset.json" "$WORLD" "$MODEL/latest"; do
  [ -e "$f" ] || { echo "[closed-loop] missing $f (scripts/reproduce.sh makes the data set and world)" >&2; exit 1; }
done
VERSION="$MODEL/$(cat "$MODEL/latest")"
FLEET=""; [ "${CAC_LOOP_FLEET_AWARE:-0}" = 1 ] && FLEET="--fleet-aware"
step() { echo "[closed-loop] $*" >&2; }
step "cargo build --release -p cac-server -p cac-loop"
cargo build --release -p cac-server --bin cac-server -p cac-loop --bin cac-loop

mkdir -p "$OUT"
WORK="$(mktemp -d /tmp/cac-closed-loop.XXXXXX)"
export CAC_ADMIN_TOKEN="loop-admin-$(head -c 12 /dev/urandom | od -An -tx1 | tr -d ' \n')"
export CAC_INGEST_TOKEN="loop-ingest-$(head -c 12 /dev/urandom | od -An -tx1 | tr -d ' \n')"
DB="sqlite://$WORK/traffic.sqlite"
step "importing $DATA's train profile into $DB"
target/release/cac-server import --data "$DATA" --database-url "$DB" >&2
pick_port() { python3 -c 'import socket; s = socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])'; }
HTTP_PORT=$(pick_port) GRPC_PORT=$(pick_port) ADMIN_PORT=$(pick_port)
step "cac-server ($VERSION) on a driven clock, gRPC :$GRPC_PORT, admin :$ADMIN_PORT"
# No stream budget and a high ingest rate: one client speaks for the whole simulated fleet.
timeout 7200 target/release/cac-server --model "$MODEL" --model-dir "$(dirname "$MODEL")" --database-url "$DB" \
  --http-addr "127.0.0.1:$HTTP_PORT" --grpc-addr "127.0.0.1:$GRPC_PORT" --admin-addr "127.0.0.1:$ADMIN_PORT" \
  --driven-clock --stream-message-rate 0 --ingest-rate 10000000 --no-snapshot-file --shutdown-drain-secs 0 $FLEET \
  > "$OUT/server.log" 2>&1 &
PID=$!
cleanup() { kill "$PID" 2>/dev/null || true; wait "$PID" 2>/dev/null || true; rm -rf "$WORK"; }
trap cleanup EXIT
for _ in $(seq 600); do curl -sf "http://127.0.0.1:$HTTP_PORT/readyz" >/dev/null 2>&1 && break; sleep 0.2; done
curl -sf "http://127.0.0.1:$HTTP_PORT/readyz" >/dev/null || { cat "$OUT/server.log" >&2; exit 1; }

step "cac-loop: seeds ${CAC_LOOP_SEEDS:-3}, shares ${CAC_LOOP_SHARES:-0.01,0.1,0.5}"
# shellcheck disable=SC2086
/usr/bin/time -v target/release/cac-loop --data "$DATA" --world "$WORLD" --model "$VERSION" \
  --seeds "${CAC_LOOP_SEEDS:-3}" --shares "${CAC_LOOP_SHARES:-0.01,0.1,0.5}" \
  --grpc "http://127.0.0.1:$GRPC_PORT" --admin "http://127.0.0.1:$ADMIN_PORT" --out "$OUT/loop.json" \
  $FLEET ${CAC_LOOP_ARGS:-} 2> >(tee "$OUT/loop.log" >&2)
curl -sf "http://127.0.0.1:$HTTP_PORT/metrics" > "$OUT/metrics.txt" || true
# The served fleet's decision log with its outcomes, as `cac-train ope --log` reads it: the server first
# stops (writing what it has queued); the driven clock ran ahead of the wall clock, hence --until.
kill "$PID"; wait "$PID" 2>/dev/null || true
target/release/cac-server decisions export --database-url "$DB" --since 1970-01-01T00:00:00Z \
  --until 2200-01-01T00:00:00Z --out "$OUT/decisions.jsonl" --outcomes "$OUT/outcomes.jsonl" >&2
step "report: $OUT/loop.json; the decision log: $OUT/decisions.jsonl, $OUT/outcomes.jsonl"
