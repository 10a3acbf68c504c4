#!/usr/bin/env bash
# The benchmarks on an accelerator, in one call of a few minutes:
#     bash bench/gpu.sh [OUTDIR]
# Uses the JAX already installed there (an accelerator machine may have no network, so
# nothing is installed: the checkout is put on PYTHONPATH) and stops at once, with one line,
# if JAX sees no GPU.  Then it runs the exhaustive-costing benchmark (large batches, the full
# 2^21 search with every local GPU), the decomposition at scale and the k = 500 relaxation
# search.  Tables go to standard output, CSVs and logs to OUTDIR (default: $OUT or
# bench/results/gpu).
set -euo pipefail
cd "$(dirname "$0")/.."
OUTDIR="${1:-${OUT:-bench/results/gpu}}"
mkdir -p "$OUTDIR"
export PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}"
python - <<'PY'
import sys, jax
print("jax", jax.__version__, "backend", jax.default_backend(), "devices:", jax.devices(), flush=True)
if jax.default_backend() == "cpu":
    sys.exit("gpu.sh: JAX sees no accelerator here (backend cpu); nothing was run")
PY
python bench/bench_exhaustive.py --full --numpy-samples 300 --qp-samples 20 --jax-batch 262144 \
    --csv "$OUTDIR/exhaustive.csv" 2>&1 | tee "$OUTDIR/exhaustive.txt"
python bench/bench_decomposition.py --csv "$OUTDIR/decomposition.csv" 2>&1 | tee "$OUTDIR/decomposition.txt"
python bench/bench_relaxation.py --skip-exhaustive --csv "$OUTDIR/relaxation.csv" 2>&1 | tee "$OUTDIR/relaxation.txt"
