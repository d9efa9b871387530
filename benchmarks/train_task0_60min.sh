#!/usr/bin/env bash
# Issue 5's long acceptance run: cpu-small on LIBERO-Object task 0 with 20 scripted demos,
# the Knonik loader, 60 minutes of training, then 20-rollout evaluations of the best and
# latest checkpoints. Run from the repository root after `make setup`; ~90 min on 2 cores.
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${OUT:-runs/task0_60min}
K=.venv/bin/knonik
export MUJOCO_GL=${MUJOCO_GL:-egl} PYOPENGL_PLATFORM=${PYOPENGL_PLATFORM:-egl}
mkdir -p "$OUT"
$K collect-libero --tasks 0 --demos 20 --seed 1 --out "$OUT/hdf5" --workers 2
$K convert "$OUT/hdf5" "$OUT/lossless" --preset lossless --workers 2
$K train --data "$OUT/lossless" --task 0 --config cpu-small --loader knonik --seed 0 \
  --epochs 30 --max-train-minutes 60 --eval-every 5 --eval-rollouts 4 --eval-workers 2 \
  --threads 1 --out "$OUT/knonik" --no-progress
for ckpt in best latest; do
  $K eval --checkpoint "$OUT/knonik/$ckpt.pt" --task 0 --rollouts 20 --workers 2 --seed 0 \
    --max-steps 280 --out "$OUT/knonik/eval20_$ckpt.json" --no-progress
done
