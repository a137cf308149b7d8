#!/usr/bin/env bash
# Scores checkpoints on a world written outside the project's generator (docs/results/outside-city.md): writes
# it with scripts/outside-world.py on the Shenzhen grid, simulates and prepares it with the reproduction's
# split, and scores the given checkpoints on its test week (mixed world with hails at 1 / 10 / 50 %, fleet-aware
# rows, the DataEnv), beside the heuristic and the planner of its own profile. With CAC_OUTSIDE_FIT_SEEDS it
# first trains the published configuration here (its chosen flags, CAC_OUTSIDE_ARGS) with those seeds and
# scores them too.
#
#   scripts/outside-city.sh                              # models/default
#   CAC_OUTSIDE_FIT_SEEDS="1 2 3" scripts/outside-city.sh  # and the configuration retrained here
#
# Environment: CAC_OUTSIDE_DIR (runs/outside), CAC_OUTSIDE_SEED (the world's, 7), CAC_OUTSIDE_MODELS (the
# checkpoints, default models/default), CAC_OUTSIDE_ARGS (a chosen.args file, default the live sweep's of
# scripts/reproduce.sh). Stages run one after another (a v3 fit peaks near 13 GB).
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/env.sh
OUT="${CAC_OUTSIDE_DIR:-runs/outside}"
SEED="${CAC_OUTSIDE_SEED:-7}"
read -r -a MODELS <<< "${CAC_OUTSIDE_MODELS:-models/default}"
ARGS="${CAC_OUTSIDE_ARGS:-runs/repro/sweep-live/chosen/cac.args}"
stage() { printf '\n[outside %s] %s\n' "$(date +%T)" "$*" >&2; }
cargo build --release --bin cac-train
B=target/release/cac-train
mkdir -p "$OUT"
if [ ! -f "$OUT/data/dataset.json" ]; then
  stage "world (seed $SEED), synth, prepare -> $OUT"
  # The reproduction's city file (any synth of the shenzhen preset writes the same one).
  "$B" synth --preset shenzhen --drivers 1 --days 1 --out "$OUT/grid" > /dev/null
  python3 scripts/outside-world.py --city "$OUT/grid/city.json" --seed "$SEED" --out "$OUT/world.json"
  "$B" synth --world "$OUT/world.json" --out "$OUT/synth"
  "$B" prepare --gps "$OUT/synth/gps.csv.gz" --city "$OUT/synth/city.json" --out "$OUT/data" \
    --validation-days 7 --test-days 7
fi
for s in ${CAC_OUTSIDE_FIT_SEEDS:-}; do
  read -r -a CHOSEN < "$ARGS"
  stage "fit the configuration here, seed $s: ${CHOSEN[*]}"
  "$B" fit --data "$OUT/data" --name cac-outside --seed "$s" --out "$OUT/fits/seed-$s" --no-progress \
    --save-every 0 "${CHOSEN[@]}"
  MODELS+=("$OUT/fits/seed-$s")
done
stage "eval on the test week: ${MODELS[*]}"
"$B" eval --data "$OUT/data" --split test --model "${MODELS[@]}" --world "$OUT/synth/world.json" --seeds 3 \
  --episodes 10000 --fleet 10 --fleet-aware --out "$OUT/report"
echo "The report: $OUT/report/index.html"
