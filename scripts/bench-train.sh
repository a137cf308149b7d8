#!/usr/bin/env bash
# Training-step throughput, Rust against PyTorch, side by side on this machine (numbers go to BENCHMARKS.md):
#   1. criterion: cargo bench --bench train_step (CAC, SAC, CQL, BC; batch 64 and 256; conv and MLP encoders)
#   2. the same CAC step as a plain PyTorch loop, and d3rlpy's DiscreteSAC, from benches/pytorch_baseline.py
# The PyTorch side needs torch==2.13.0 and d3rlpy==2.8.1 (about 5 GB with the CUDA wheels), installed once into
# ~/.cache/cac-serve/pyenv-bench. Run nothing else meanwhile: libtorch's threads spin and any other load on the
# two cores distorts both sides.
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/env.sh
THREADS="${CAC_BENCH_THREADS:-2}"
VENV="$HOME/.cache/cac-serve/pyenv-bench"
if [ ! -x "$VENV/bin/python" ] || ! "$VENV/bin/python" -c 'import torch, d3rlpy' 2>/dev/null; then
  echo "[bench] installing torch==2.13.0 d3rlpy==2.8.1 into $VENV" >&2
  python3 -m venv "$VENV"
  "$VENV/bin/pip" install -q torch==2.13.0 d3rlpy==2.8.1
fi
echo "[bench] cargo bench --bench train_step (threads $THREADS)" >&2
CAC_BENCH_THREADS=$THREADS cargo bench --bench train_step -- --noplot
echo "[bench] PyTorch baselines (threads $THREADS)" >&2
"$VENV/bin/python" benches/pytorch_baseline.py --threads "$THREADS" --steps "${CAC_BENCH_PY_STEPS:-400}"
