#!/usr/bin/env bash
# The benchmarks on an accelerator, in one call of a few minutes:
#     bash bench/gpu.sh [OUTDIR]
# Installs the project (with jax[cuda12] if no GPU backend is present), prints the devices,
# and runs the exhaustive-costing benchmark (large batches, full 2^21 search, one process
# using every local GPU), the decomposition at scale and the k = 500 relaxation search.
# CSVs go to OUTDIR (default: $OUT or bench/results/gpu).
set -euo pipefail
cd "$(dirname "$0")/.."
OUTDIR="${1:-${OUT:-bench/results/gpu}}"
mkdir -p "$OUTDIR"
python -m pip install --quiet . 2>/dev/null || python -m pip install --quiet --no-deps .
python - <<'PY'
import jax
print("jax", jax.__version__, "devices:", jax.devices())
PY
python bench/bench_exhaustive.py --full --numpy-samples 300 --qp-samples 20 --jax-batch 262144 \
    --csv "$OUTDIR/exhaustive.csv" 2>&1 | tee "$OUTDIR/exhaustive.txt"
python bench/bench_decomposition.py --csv "$OUTDIR/decomposition.csv" 2>&1 | tee "$OUTDIR/decomposition.txt"
python bench/bench_relaxation.py --skip-exhaustive --csv "$OUTDIR/relaxation.csv" 2>&1 | tee "$OUTDIR/relaxation.txt"
