#!/usr/bin/env bash
# The reproduction's companion at a lower data density: two weeks of the synth defaults' 600-taxi fleet, the
# first week train and the second test (no validation week: every learner is trained with the flags the
# month's validation sweep chose, runs/repro/sweep/chosen), three training seeds each, scored on the test week
# as reproduce.sh scores the month. Run scripts/reproduce.sh first. With CAC_DENSITY_DAYS=28, a month of the
# same fleet split as the reproduction splits its month (two train weeks, validation, test): a fifth of its data.
#   CAC_DENSITY_SEEDS (default 3), CAC_DENSITY_ALGOS (default "cac sac cql bc"; "cac-live" is the published
#   configuration, what reproduce.sh's live sweep chose, runs/repro/sweep-live/chosen; "cac-v3-drop" the one
#   before it: CAC's chosen flags with --features v3 --live-dropout 0.1), CAC_DENSITY_DIR,
#   CAC_DENSITY_DAYS (14 or 28), CAC_REPRO_DIR (where the sweeps' choices are, runs/repro).
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/env.sh
OUT="${CAC_DENSITY_DIR:-runs/density-week}"
REPRO="${CAC_REPRO_DIR:-runs/repro}"
SEEDS="${CAC_DENSITY_SEEDS:-3}"
DAYS="${CAC_DENSITY_DAYS:-14}"
case "$DAYS" in 14) VALIDATION=0 ;; 28) VALIDATION=7 ;; *) echo "CAC_DENSITY_DAYS is 14 or 28" >&2; exit 2 ;; esac
stage() { printf '\n[density %s] %s\n' "$(date +%T)" "$*" >&2; }
cargo build --release --bin cac-train
BIN=target/release/cac-train
stage "synth: the defaults' 600 taxis, $DAYS days"
"$BIN" synth --preset shenzhen --days "$DAYS" --seed 2 --out "$OUT/synth"
"$BIN" prepare --gps "$OUT/synth/gps.csv.gz" --city "$OUT/synth/city.json" --out "$OUT/data" \
  --validation-days "$VALIDATION" --test-days 7
MODELS=()
for algo in ${CAC_DENSITY_ALGOS:-cac sac cql bc}; do
  EXTRA=()
  case "$algo" in
    # The published configuration: what scripts/reproduce.sh's live sweep chose.
    cac-live) ARGS="$REPRO/sweep-live/chosen/cac.args" ;;
    # The configuration published before it: CAC's chosen flags on the live windows.
    cac-v3-drop) ARGS="$REPRO/sweep/chosen/cac.args"; EXTRA=(--features v3 --live-dropout 0.1) ;;
    *) ARGS="$REPRO/sweep/chosen/$algo.args" ;;
  esac
  [ -f "$ARGS" ] || { echo "no $ARGS: run scripts/reproduce.sh first" >&2; exit 2; }
  read -r -a FLAGS < "$ARGS"
  FLAGS+=("${EXTRA[@]}")
  for s in $(seq 1 "$SEEDS"); do
    stage "fit $algo seed $s: ${FLAGS[*]}"
    "$BIN" fit --data "$OUT/data" --name "$algo" --seed "$s" --out "$OUT/models/$algo/seed-$s" \
      --no-progress --save-every 0 "${FLAGS[@]}"
    MODELS+=("$OUT/models/$algo/seed-$s")
  done
done
stage "eval on the test week"
"$BIN" eval --data "$OUT/data" --split test --model "${MODELS[@]}" --world "$OUT/synth/world.json" \
  --seeds 3 --episodes 10000 --out "$OUT/report"
stage "done in ${SECONDS} s; $OUT/report/table1.md"
