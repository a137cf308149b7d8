#!/usr/bin/env bash
# The paper's experiment end to end: synth -> prepare -> fit BC, CQL, SAC, CAC, GAIL, cGAIL, TrajGAIL -> eval
# -> Table I.
#   scripts/reproduce.sh            default synthetic Shenzhen, 90k gradient steps per algorithm
#   scripts/reproduce.sh --quick    a tiny city and a few hundred steps (what the tests run)
#   scripts/reproduce.sh --publish  also export the CAC checkpoint, with its evaluation, to models/default
# Stages run one after another: libtorch's threads spin, so two torch jobs side by side slow both down.
set -euo pipefail
cd "$(dirname "$0")/.."
QUICK=0
PUBLISH=0
for arg in "$@"; do
  case "$arg" in
    --quick) QUICK=1 ;;
    --publish) PUBLISH=1 ;;
    *) echo "unknown argument $arg (use --quick, --publish)" >&2; exit 2 ;;
  esac
done
source scripts/env.sh
OUT="${CAC_REPRO_DIR:-runs/$([ $QUICK = 1 ] && echo quick || echo repro)}"
SEED="${CAC_REPRO_SEED:-1}"
if [ $QUICK = 1 ]; then
  SYNTH=(--preset tiny --drivers 40 --days 3)
  FIT=(--steps 300 --save-every 0 --target-update-every 100)
  IL=(--steps 5 --save-every 0 --log-every 1 --rollout-episodes 32 --experts 10)
  EVAL=(--seeds 2 --episodes 500 --fleet 1,10,50)
else
  # A month of a 3000-taxi fleet, so each (cell, slot, weekday) is seen about four times, as in the paper's
  # data; 16 passengers per driver-day keeps the humans' mean seek near the paper's 24 minutes.
  SYNTH=(--preset shenzhen --drivers 3000 --days 28 --passengers-per-driver-day 16)
  FIT=(--steps "${CAC_REPRO_STEPS:-90000}" --save-every 30000)
  # Imitation learners: a step is one iteration (256 DataEnv rollouts, a discriminator step, 4 PPO epochs).
  IL=(--steps "${CAC_REPRO_IL_STEPS:-60}" --save-every 20 --log-every 5)
  EVAL=(--seeds 10 --episodes 10000)
fi
stage() { printf '\n[reproduce %s] %s\n' "$(date +%T)" "$*" >&2; }
timed() { local t=$SECONDS; "$@"; echo "[reproduce] $(( SECONDS - t )) s: ${*:1:3}" >&2; }

stage "building cac-train (release)"
cargo build --release --bin cac-train
BIN=target/release/cac-train
mkdir -p "$OUT"
stage "synth ${SYNTH[*]} -> $OUT/synth"
timed "$BIN" synth "${SYNTH[@]}" --seed "$SEED" --out "$OUT/synth"
stage "prepare -> $OUT/data"
timed "$BIN" prepare --gps "$OUT/synth/gps.csv.gz" --city "$OUT/synth/city.json" --out "$OUT/data" --seed "$SEED"
# The tuned settings of README's Table I: the conservative regulariser at beta = 1 for both CQL and CAC (the
# authors' 0.1 barely moves critics whose TD loss is near 90), and CAC's temperature tuned toward 20 % of the
# uniform policy's entropy. SAC is CAC without the regulariser; BC imitates the logged actions.
extra_flags() {
  case "$1" in
    cql) echo --beta 1.0 ;;
    cac) echo --beta 1.0 --auto-entropy true --target-entropy-ratio 0.2 ;;
  esac
}
for algo in bc cql sac cac; do
  read -r -a EXTRA <<< "$(extra_flags "$algo")"
  stage "fit $algo ${FIT[*]} ${EXTRA[*]}"
  rm -rf "$OUT/models/$algo"
  timed "$BIN" fit --data "$OUT/data" --algo "$algo" --seed "$SEED" --out "$OUT/models/$algo" "${FIT[@]}" "${EXTRA[@]}"
done
# GAIL, cGAIL and TrajGAIL learn from the top earners' demonstrations by acting on the DataEnv.
for algo in gail cgail trajgail; do
  stage "fit $algo ${IL[*]}"
  rm -rf "$OUT/models/$algo"
  timed "$BIN" fit --data "$OUT/data" --algo "$algo" --seed "$SEED" --out "$OUT/models/$algo" "${IL[@]}"
done
stage "eval ${EVAL[*]}"
MODELS=()
for algo in bc cql sac cac gail cgail trajgail; do MODELS+=("$OUT/models/$algo"); done
timed "$BIN" eval --data "$OUT/data" --model "${MODELS[@]}" \
  --world "$OUT/synth/world.json" "${EVAL[@]}" --out "$OUT/report"
if [ $PUBLISH = 1 ]; then
  version="cac-$(date -u +%Y%m%d-%H%M%S)"
  stage "export $OUT/models/cac -> models/default/$version"
  "$BIN" export --from "$OUT/models/cac" --to models/default --version "$version" --evaluation "$OUT/report/table1.json"
fi
stage "done in ${SECONDS} s; Table I is $OUT/report/table1.md"
