#!/usr/bin/env bash
# Scores one CAC configuration as issue 29 asks, without the whole reproduction: fit it with several training
# seeds on the reproduction's data set, score the checkpoints once on its test week beside models/default (the
# mixed world with hails, fleet-aware rows too, and the DataEnv), then on the test week of a data set made with a
# synth seed nobody tuned on. The configuration itself must come from the validation week
# (docs/results/policy-ablation.md); this script never looks at validation scores.
#
#   scripts/score-config.sh            # the configuration below, 5 seeds
#
# Environment: CAC_SCORE_FLAGS (fit flags beyond the reproduction's regime, the conservative weight included), CAC_SCORE_STEPS (15000),
# CAC_SCORE_SEEDS (5), CAC_SCORE_DIR (runs/score), CAC_SCORE_DATA / CAC_SCORE_WORLD (a prepared data set and its
# world.json; default: synthesised with the reproduction's settings and synth seed 1), CAC_SCORE_UNSEEN_SEED
# (20261227). Stages run one after another (libtorch's threads spin).
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/env.sh
FLAGS="${CAC_SCORE_FLAGS:---beta 0.1 --pickup-chance true --hail true --pickup-model hazard}"
STEPS="${CAC_SCORE_STEPS:-15000}"
SEEDS="${CAC_SCORE_SEEDS:-5}"
OUT="${CAC_SCORE_DIR:-runs/score}"
UNSEEN="${CAC_SCORE_UNSEEN_SEED:-20261227}"
# The reproduction's data settings and training regime (scripts/reproduce.sh).
SYNTH=(--preset shenzhen --drivers 3000 --days 28 --passengers-per-driver-day 16)
SPLIT=(--validation-days 7 --test-days 7)
REGIME=(--target-update-every 2000 --critic-lr 2.5e-4 --actor-lr 2.5e-4 --auto-entropy true
  --target-entropy-ratio 0.2)
EVAL=(--seeds 3 --fleet 10 --fleet-aware)
stage() { printf '\n[score %s] %s\n' "$(date +%T)" "$*" >&2; }
timed() { local t=$SECONDS; "$@"; echo "[score] $(( SECONDS - t )) s: ${*:1:3}" >&2; }

cargo build --release --bin cac-train
BIN=target/release/cac-train
mkdir -p "$OUT"
data_set() { # SEED DIR: synth + prepare, unless DIR/data exists
  if [ ! -f "$2/data/dataset.json" ]; then
    timed "$BIN" synth "${SYNTH[@]}" --seed "$1" --out "$2/synth"
    timed "$BIN" prepare --gps "$2/synth/gps.csv.gz" --city "$2/synth/city.json" --out "$2/data" "${SPLIT[@]}"
  fi
}
if [ -n "${CAC_SCORE_DATA:-}" ]; then
  DATA="$CAC_SCORE_DATA"; WORLD="${CAC_SCORE_WORLD:?set CAC_SCORE_WORLD to the world.json of CAC_SCORE_DATA}"
else
  data_set 1 "$OUT/seed-1"; DATA="$OUT/seed-1/data"; WORLD="$OUT/seed-1/synth/world.json"
fi
read -r -a EXTRA <<< "$FLAGS"
MODELS=()
for s in $(seq 1 "$SEEDS"); do
  stage "fit cac seed $s: ${REGIME[*]} ${EXTRA[*]} --steps $STEPS"
  rm -rf "$OUT/models/seed-$s"
  timed "$BIN" fit --data "$DATA" --algo cac --name cac --seed "$s" --out "$OUT/models/seed-$s" \
    --steps "$STEPS" --save-every 0 --no-progress "${REGIME[@]}" "${EXTRA[@]}"
  MODELS+=("$OUT/models/seed-$s")
done
stage "eval on the test week, once: ${EVAL[*]}"
timed "$BIN" eval --data "$DATA" --split test --model "${MODELS[@]}" models/default --world "$WORLD" \
  "${EVAL[@]}" --out "$OUT/test"
stage "a data set of synth seed $UNSEEN, its test week"
data_set "$UNSEEN" "$OUT/seed-$UNSEEN"
timed "$BIN" eval --data "$OUT/seed-$UNSEEN/data" --split test --model "${MODELS[@]}" models/default \
  --world "$OUT/seed-$UNSEEN/synth/world.json" "${EVAL[@]}" --out "$OUT/unseen"
stage "done in ${SECONDS} s: $OUT/test/mixed.md, $OUT/unseen/mixed.md"
