#!/usr/bin/env bash
# A week of synthetic traffic for the default model's city, prepared into DIR/data unless it is there already:
# the store the serving benchmarks (scripts/load.sh, scripts/decision-log-cost.sh) import.
#   scripts/load/week-of-traffic.sh BIN_DIR DIR
set -euo pipefail
BIN="$1" OUT="$2"
if [ ! -f "$OUT/data/traffic-train.safetensors" ]; then  # data set format 2
  printf '\n[week-of-traffic %s] a week of synthetic traffic for the default model'"'"'s city -> %s\n' "$(date +%T)" "$OUT/data" >&2
  "$BIN/cac-train" synth --preset shenzhen --drivers 300 --days 7 --seed 7 --out "$OUT/synth"
  "$BIN/cac-train" prepare --gps "$OUT/synth/gps.csv.gz" --city "$OUT/synth/city.json" --out "$OUT/data" \
    --validation-days 0 --test-days 0
fi
