#!/usr/bin/env bash
# The paper's experiment end to end, on an honest protocol:
#   synth -> prepare (temporal split: the last week is test, the week before it validation, the rest train)
#   -> sweep (each algorithm's settings and checkpoint chosen on the validation week's mixed world, one seed;
#      a budget only where the curve holds at twice its steps), and a second sweep for the live configuration
#      (three training seeds, the mean curve decides)
#   -> fit BC, CQL, SAC, CAC (5 training seeds each) and GAIL, cGAIL, TrajGAIL (3 seeds) with those settings,
#      and CAC with the live windows (schema v3, a tenth of its transitions feed-less: the published model)
#   -> eval on the test week, once -> Table I with the spread over training seeds (beside the humans, a heuristic,
#      the planner and an oracle), the mixed world with hails (the product rule; learners also served
#      fleet-aware, as `cac-server --fleet-aware` serves them) and the WorldEnv table.
#   scripts/reproduce.sh            default synthetic Shenzhen, a month of 3,000 taxis
#   scripts/reproduce.sh --quick    a tiny city and a few hundred steps (what the tests run)
#   scripts/reproduce.sh --publish  also export the seed-1 live CAC checkpoint, with its evaluation, its training
#                                   profile (seeds an empty store at start) and its report page, to models/default
# Environment: CAC_REPRO_SEEDS (offline training seeds, default 5), CAC_REPRO_IL_SEEDS (default 3),
# CAC_REPRO_SWEEP_STEPS (default 20000), CAC_REPRO_LIVE_STEPS (the live sweep's, default 40000),
# CAC_REPRO_LIVE_SEEDS (the live sweep's training seeds, default 1,2,3),
# CAC_REPRO_IL_STEPS (default 30), CAC_REPRO_DIR, CAC_REPRO_SEED (synth).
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
SEEDS="${CAC_REPRO_SEEDS:-5}"
IL_SEEDS="${CAC_REPRO_IL_SEEDS:-3}"
if [ $QUICK = 1 ]; then
  SYNTH=(--preset tiny --drivers 40 --days 3)
  SPLIT=(--validation-days 1 --test-days 1)
  SWEEP=(--steps 300 --save-every 150)
  SWEEP_COMMON="--target-update-every 100"
  SWEEP_SHARE=0.5 # the tiny city has too few drivers for a 10 % share to draw robotaxis in every run
  LIVE_SWEEP=(--steps 300 --save-every 150 --share 0.5 --eval-seeds 2 --episodes 500)
  LIVE_SEEDS="${CAC_REPRO_LIVE_SEEDS:-1}"
  IL=(--steps 5 --save-every 0 --log-every 1 --rollout-episodes 32 --experts 10)
  EVAL=(--seeds 2 --episodes 500 --fleet 1,10,50)
  SEEDS="${CAC_REPRO_SEEDS:-2}"
  IL_SEEDS="${CAC_REPRO_IL_SEEDS:-1}"
else
  # A month of a 3000-taxi fleet, so each (cell, slot, weekday) of the two train weeks is seen about twice;
  # 16 passengers per driver-day keeps the humans' mean seek near the paper's 24 minutes.
  SYNTH=(--preset shenzhen --drivers 3000 --days 28 --passengers-per-driver-day 16)
  SPLIT=(--validation-days 7 --test-days 7)
  # The training regime every candidate shares, chosen in exploratory sweeps on the validation week
  # (docs/results/sweep-exploration.md): with the paper's learning rates and a target copy every 8,000 steps
  # no learner gets far in a budget that fits this machine.
  SWEEP=(--steps "${CAC_REPRO_SWEEP_STEPS:-20000}" --save-every 5000)
  SWEEP_COMMON="--target-update-every 2000 --critic-lr 2.5e-4 --actor-lr 2.5e-4"
  SWEEP_SHARE=0.1
  # The live configuration's own curve, at every share the headline reports, with more evaluation seeds
  # (a 1 % share has ~300 robotaxi seeks a run): docs/results/curves.md.
  LIVE_SWEEP=(--steps "${CAC_REPRO_LIVE_STEPS:-40000}" --save-every 5000 --share 0.01,0.1,0.5 --eval-seeds 4
    --episodes 2000)
  # Three training seeds per live candidate: one seed's curve swings by more than the 5 % the rule allows.
  LIVE_SEEDS="${CAC_REPRO_LIVE_SEEDS:-1,2,3}"
  # Imitation learners: a step is one iteration (256 DataEnv rollouts, a discriminator step, 4 PPO epochs).
  IL=(--steps "${CAC_REPRO_IL_STEPS:-20}" --save-every 0 --log-every 5)
  EVAL=(--seeds 3 --episodes 10000 --fleet-aware)
fi
stage() { printf '\n[reproduce %s] %s\n' "$(date +%T)" "$*" >&2; }
timed() { local t=$SECONDS; "$@"; echo "[reproduce] $(( SECONDS - t )) s: ${*:1:3}" >&2; }

stage "building cac-train (release)"
cargo build --release --bin cac-train
BIN=target/release/cac-train
mkdir -p "$OUT"
stage "synth ${SYNTH[*]} -> $OUT/synth"
timed "$BIN" synth "${SYNTH[@]}" --seed "$SEED" --out "$OUT/synth"
stage "prepare ${SPLIT[*]} -> $OUT/data"
timed "$BIN" prepare --gps "$OUT/synth/gps.csv.gz" --city "$OUT/synth/city.json" --out "$OUT/data" "${SPLIT[@]}"

# Model selection on the validation week only, in the world that counts: each candidate's checkpoints are scored
# in the mixed world with hails at a 10 % robotaxi share (quick: 50 %), robotaxi seek over the humans' beside
# them, and each algorithm keeps its best candidate and checkpoint. The "-hazard" candidates learn from the pickup model that
# prices competition (pickups per vacant step of the train seeks) with the hail rule in the buffer
# (docs/results/policy-ablation.md, second round); the others from the paper's profile model.
HAZARD="--pickup-chance true --hail true --pickup-model hazard"
# "-flat": the same with one fare for every pickup (`--fare-prior 1e9`), so that a critic values the time to a
# passenger instead of the long fares a state happened to see once (docs/results/curves.md).
FLAT="--fare-prior 1e9"
stage "sweep on the validation week (${SWEEP[*]} ${SWEEP_COMMON}), chosen in the mixed world at a $SWEEP_SHARE share"
timed "$BIN" sweep --data "$OUT/data" --out "$OUT/sweep" --seed 1 "${SWEEP[@]}" --common "$SWEEP_COMMON" \
  --world "$OUT/synth/world.json" --share "$SWEEP_SHARE" \
  --candidate "cac-b01-h02=--algo cac --beta 0.1 --auto-entropy true --target-entropy-ratio 0.2" \
  --candidate "cac-b01-h02-hazard=--algo cac --beta 0.1 --auto-entropy true --target-entropy-ratio 0.2 $HAZARD" \
  --candidate "cac-b01-h02-hazard-flat=--algo cac --beta 0.1 --auto-entropy true --target-entropy-ratio 0.2 $HAZARD $FLAT" \
  --candidate "cac-b1-h02-hazard=--algo cac --beta 1.0 --auto-entropy true --target-entropy-ratio 0.2 $HAZARD" \
  --candidate "cql-b01=--algo cql --beta 0.1" \
  --candidate "cql-b01-hazard=--algo cql --beta 0.1 $HAZARD" \
  --candidate "cql-b01-hazard-flat=--algo cql --beta 0.1 $HAZARD $FLAT" \
  --candidate "sac-h02=--algo sac --auto-entropy true --target-entropy-ratio 0.2" \
  --candidate "sac-h02-hazard=--algo sac --auto-entropy true --target-entropy-ratio 0.2 $HAZARD" \
  --candidate "sac-h02-hazard-flat=--algo sac --auto-entropy true --target-entropy-ratio 0.2 $HAZARD $FLAT" \
  --candidate "bc=--algo bc"

MODELS=()
for algo in bc cql sac cac; do
  read -r -a CHOSEN < "$OUT/sweep/chosen/$algo.args"
  for s in $(seq 1 "$SEEDS"); do
    stage "fit $algo seed $s: ${CHOSEN[*]}"
    rm -rf "$OUT/models/$algo/seed-$s"
    timed "$BIN" fit --data "$OUT/data" --name "$algo" --seed "$s" --out "$OUT/models/$algo/seed-$s" \
      --no-progress --save-every 0 "${CHOSEN[@]}"
    MODELS+=("$OUT/models/$algo/seed-$s")
  done
done
# The published configuration: CAC with the live windows (schema v3: the train days' own pickups, drop-offs and
# vacant vehicles before each state's slot) and a tenth of the transitions built as if the feed were down, so
# that the served model survives a feed that stops (chosen on the validation week against plain v3 and the
# daily hazard, docs/results/live-features.md). Its conservative weight, its fare rule and its budget come from
# its own validation curves, scored at 1 / 10 / 50 % over three training seeds, where the stability rule holds
# on their mean (docs/results/curves.md).
LIVE="--features v3 --live-dropout 0.1"
stage "sweep of the live configuration on the validation week (${LIVE_SWEEP[*]})"
timed "$BIN" sweep --data "$OUT/data" --out "$OUT/sweep-live" --seed "$LIVE_SEEDS" "${LIVE_SWEEP[@]}" \
  --common "$SWEEP_COMMON" --world "$OUT/synth/world.json" \
  --candidate "cac-v3d-b01=--algo cac --beta 0.1 --auto-entropy true --target-entropy-ratio 0.2 $HAZARD $LIVE" \
  --candidate "cac-v3d-b01-flat=--algo cac --beta 0.1 --auto-entropy true --target-entropy-ratio 0.2 $HAZARD $FLAT $LIVE" \
  --candidate "cac-v3d-b1=--algo cac --beta 1.0 --auto-entropy true --target-entropy-ratio 0.2 $HAZARD $LIVE"
read -r -a CHOSEN < "$OUT/sweep-live/chosen/cac.args"
for s in $(seq 1 "$SEEDS"); do
  stage "fit cac-v3-drop seed $s: ${CHOSEN[*]}"
  rm -rf "$OUT/models/cac-v3-drop/seed-$s"
  timed "$BIN" fit --data "$OUT/data" --name cac-v3-drop --seed "$s" --out "$OUT/models/cac-v3-drop/seed-$s" \
    --no-progress --save-every 0 "${CHOSEN[@]}"
  MODELS+=("$OUT/models/cac-v3-drop/seed-$s")
done
# GAIL, cGAIL and TrajGAIL learn from the top earners' train-week demonstrations by acting on the DataEnv
# (with the train week's goals).
for algo in gail cgail trajgail; do
  for s in $(seq 1 "$IL_SEEDS"); do
    stage "fit $algo seed $s: ${IL[*]}"
    rm -rf "$OUT/models/$algo/seed-$s"
    timed "$BIN" fit --data "$OUT/data" --algo "$algo" --name "$algo" --seed "$s" \
      --out "$OUT/models/$algo/seed-$s" --no-progress "${IL[@]}"
    MODELS+=("$OUT/models/$algo/seed-$s")
  done
done
stage "eval on the test week, once: ${EVAL[*]}"
timed "$BIN" eval --data "$OUT/data" --split test --model "${MODELS[@]}" \
  --world "$OUT/synth/world.json" "${EVAL[@]}" --out "$OUT/report"
if [ $PUBLISH = 1 ]; then
  version="cac-$(date -u +%Y%m%d-%H%M%S)"
  stage "export $OUT/models/cac-v3-drop/seed-1 -> models/default/$version"
  "$BIN" export --from "$OUT/models/cac-v3-drop/seed-1" --to models/default --version "$version" \
    --evaluation "$OUT/report/table1.json" --profile "$OUT/data" --report "$OUT/report/index.html"
fi
stage "done in ${SECONDS} s; Table I is $OUT/report/table1.md, the sweep $OUT/sweep/sweep.md"
echo "The report: $OUT/report/index.html"
