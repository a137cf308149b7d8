#!/usr/bin/env bash
# The decision log at scale (issue 31, BENCHMARKS.md "Decision log at scale"): a synthetic log of a 10,000-vehicle
# fleet (10 M decisions by default, with its outcomes) in a store, exported as Parquet day folders and as JSON
# lines, then read back by `cac-train prepare --decisions` and `cac-train ope --log`. For each step: wall
# seconds, rows per second and the peak resident memory (GNU time), so "bounded memory" is a measured figure.
#   scripts/log-scale.sh [DIR]     (default runs/log-scale)
#   CAC_LOG_SCALE_DECISIONS=N      decisions to log (default 10000000)
#   CAC_LOG_SCALE_DB=URL           the store (default sqlite://DIR/log.sqlite; a postgres:// URL works too)
#   CAC_LOG_SCALE_OPE=0            skip the off-policy estimate (20,000 of the log's seeks, models/default)
#   CAC_LOG_SCALE_OPE_SEEKS=all    estimate every seek, the export streamed (default: a sample of 20000)
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/env.sh
OUT=${1:-runs/log-scale}
N=${CAC_LOG_SCALE_DECISIONS:-10000000}
DB=${CAC_LOG_SCALE_DB:-sqlite://$OUT/log.sqlite}
SHOWN=$(sed -E 's#://([^:/@]+):[^@]*@#://\1:***@#' <<<"$DB") # the URL without its password, for the log
mkdir -p "$OUT"
step() { printf '\n[log-scale %s] %s\n' "$(date +%T)" "$*" >&2; }

step "building the release binaries and the load tools"
cargo build --release --bin cac-server --bin cac-train --example loadgen >&2
scripts/load/week-of-traffic.sh target/release "$OUT" # the base data set: the city the fleet drives

# `measure NAME ROWS CMD...`: runs CMD under GNU time and prints one line of figures.
measure() {
  local name=$1 rows=$2
  shift 2
  /usr/bin/time -f "%e %M" -o "$OUT/$name.time" "$@" >"$OUT/$name.out" 2>"$OUT/$name.err"
  local secs kb
  read -r secs kb <"$OUT/$name.time"
  python3 -c "import sys; s, kb, n = float(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3]); \
print(f'{sys.argv[4]:<16} {s:8.1f} s  {n / s:>12,.0f} rows/s  peak RSS {kb / 1024:7.0f} MiB')" "$secs" "$kb" "$rows" "$name"
}

if [ ! -f "$OUT/filled-$N" ]; then
  step "filling $SHOWN with $N decisions"
  rm -f "$OUT/log.sqlite" "$OUT/log.sqlite-wal" "$OUT/log.sqlite-shm"
  measure fill "$N" target/release/examples/loadgen fill-log --city "$OUT/data/city.json" \
    --database-url "$DB" --decisions "$N"
  cp "$OUT/fill.out" "$OUT/filled-$N"
fi
cat "$OUT/filled-$N"
step "figures (rows: decisions; outcomes are a sixth of them)"
window=(--since 1970-01-01T00:00:00Z --until 2200-01-01T00:00:00Z)
rm -rf "$OUT/parquet" "$OUT/jsonl" "$OUT/from-parquet" "$OUT/from-jsonl" "$OUT/ope"
mkdir -p "$OUT/jsonl"
measure export-parquet "$N" target/release/cac-server decisions export --database-url "$DB" "${window[@]}" \
  --out "$OUT/parquet/decisions" --outcomes "$OUT/parquet/outcomes"
measure export-jsonl "$N" target/release/cac-server decisions export --database-url "$DB" "${window[@]}" \
  --out "$OUT/jsonl/decisions.jsonl" --outcomes "$OUT/jsonl/outcomes.jsonl"
echo "sizes: parquet $(du -sh "$OUT/parquet" | cut -f1) ($(find "$OUT/parquet" -name '*.parquet' | wc -l) files), json lines $(du -sh "$OUT/jsonl" | cut -f1)"
measure prepare-parquet "$N" target/release/cac-train prepare --decisions "$OUT/parquet/decisions" \
  --outcomes "$OUT/parquet/outcomes" --base "$OUT/data" --out "$OUT/from-parquet"
measure prepare-jsonl "$N" target/release/cac-train prepare --decisions "$OUT/jsonl/decisions.jsonl" \
  --outcomes "$OUT/jsonl/outcomes.jsonl" --base "$OUT/data" --out "$OUT/from-jsonl"
tail -1 "$OUT/prepare-parquet.out"
if [ "${CAC_LOG_SCALE_OPE:-1}" != 0 ]; then
  # A seeded sample of the log's seeks held in memory, or (all) every seek with the export streamed twice.
  SEEKS=${CAC_LOG_SCALE_OPE_SEEKS:-20000}
  SAMPLE=(--sample-seeks "$SEEKS")
  [ "$SEEKS" = all ] && SAMPLE=()
  measure ope-parquet "$N" target/release/cac-train ope --data "$OUT/data" --log "$OUT/parquet/decisions" \
    --outcomes "$OUT/parquet/outcomes" "${SAMPLE[@]}" --candidate models/default --rollouts 1 \
    --bootstrap 20 --out "$OUT/ope"
fi
