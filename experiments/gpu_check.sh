#!/usr/bin/env bash
# Checks the paper's setup on one GPU, in under 14 minutes of wall time in all:
#   1. the benchmark on the paper preset at batch 4096;
#   2. the paper preset trained on lego for 4 minutes of wall time, 8 test views;
#   3. the paper network with the occupancy sampler (blender_paper_occupancy) trained
#      on lego for 5 minutes, evaluated on 8 test views, and the two runs compared by
#      the benchmark (evaluations per ray, rays/s, render time).
# The GPU machine already holds a CUDA build of jax, flax, optax, orbax and imageio,
# so the project is installed there without its dependencies.
#
# Usage (from the repository root): DATA=<folder with nerf_synthetic/lego> \
#   OUT=<output folder> bash experiments/gpu_check.sh
# It trains at the resolution of the data given (the shared copy of lego is 200x200;
# the paper's is 800x800) and says so in its output.
set -euo pipefail
DATA=${DATA:-../shared/data}
OUT=${OUT:-gpu_check_out}
mkdir -p "$OUT"
export PYTHONUNBUFFERED=1
python3 -m pip install -q --no-deps --no-build-isolation -e . 2>&1 | tail -2 || \
    python3 -m pip install -q --no-deps -e .
python3 -c "import jax; print('jax', jax.__version__, jax.devices())"
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader || true

timeout 210 python3 -m experiments.benchmark --presets=blender_paper --batch_size=4096 \
    --memory_batch_sizes=4096 --nochild_rss --render_size=400 --out="$OUT/benchmark.json" \
    2>&1 | tee "$OUT/benchmark.log"

LEGO="$DATA/nerf_synthetic/lego"
python3 - "$LEGO" <<'PY'
import sys, imageio.v3 as iio
print("lego image size:", iio.imread(f"{sys.argv[1]}/train/r_0.png").shape)
PY
# Train for at most 4 minutes (the benchmark also times the plain and bf16 steps);
# SIGTERM makes train.py checkpoint and exit.
timeout --signal=TERM 240 python3 -m jaxnerf.train --flagfile=experiments/blender_paper.flags \
    --data_dir="$LEGO" --train_dir="$OUT/lego_paper" --print_every=250 \
    --checkpoint_every=2000 2>&1 | grep -v '^[IW][0-9]' | tee "$OUT/train.log" || true
python3 -m jaxnerf.eval --train_dir="$OUT/lego_paper" --max_images=8 \
    2>&1 | grep -v '^[IW][0-9]' | tee "$OUT/eval.log"
cp "$OUT"/lego_paper/eval_test_*/metrics.json "$OUT/eval_metrics.json"
cp "$OUT"/lego_paper/eval_test_*/rgb_000.png "$OUT/rgb_000.png"

# The occupancy sampler at paper network size; its PSNR against minutes is in train.log
# (one progress line per 250 steps) and in eval_occupancy.log after 5 minutes.
timeout --signal=TERM 300 python3 -m jaxnerf.train \
    --flagfile=experiments/blender_paper_occupancy.flags --data_dir="$LEGO" \
    --train_dir="$OUT/lego_paper_occupancy" --print_every=250 --checkpoint_every=2000 \
    2>&1 | grep -v '^[IW][0-9]' | tee "$OUT/train_occupancy.log" || true
python3 -m jaxnerf.eval --train_dir="$OUT/lego_paper_occupancy" --max_images=8 \
    2>&1 | grep -v '^[IW][0-9]' | tee "$OUT/eval_occupancy.log"
timeout 120 python3 -m experiments.benchmark --runs="$OUT/lego_paper,$OUT/lego_paper_occupancy" \
    --steps=3 --out="$OUT/samplers.json" 2>&1 | grep -v '^[IW][0-9]' | tee "$OUT/samplers.log" || true
