#!/usr/bin/env bash
# Issue 5's long acceptance run: cpu-small on LIBERO-Object task 0 with 20 scripted demos,
# the Knonik loader, 60 minutes of training, then 20-rollout evaluations of the best and
# latest checkpoints. Run from the repository root after `make setup`; ~90 min on 2 cores.
# Collection and conversion are skipped when $OUT/lossless already holds a dataset.
# Environment: OUT (run folder), THREADS (torch threads, default 2), EPOCHS (default 70),
# LR (AdamW learning rate, default 1e-3: LIBERO's 1e-4 is tuned for 50 epochs x 50 demos).
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${OUT:-runs/task0_60min}
THREADS=${THREADS:-2}
EPOCHS=${EPOCHS:-70}
LR=${LR:-1e-3}
K=.venv/bin/knonik
export MUJOCO_GL=${MUJOCO_GL:-egl} PYOPENGL_PLATFORM=${PYOPENGL_PLATFORM:-egl}
mkdir -p "$OUT"
stamp() { echo "[$(date -u +%T)] $*"; }
if [ ! -f "$OUT/lossless/manifest.json" ]; then
  stamp "collecting 20 scripted demos of task 0"
  $K collect-libero --tasks 0 --demos 20 --seed 1 --out "$OUT/hdf5" --workers 2
  stamp "converting to lossless"
  $K convert "$OUT/hdf5" "$OUT/lossless" --preset lossless --workers 2
fi
stamp "training ($EPOCHS epochs at most, 60 minutes of training at most)"
$K train --data "$OUT/lossless" --task 0 --config cpu-small --loader knonik --seed 0 \
  --epochs "$EPOCHS" --lr "$LR" --max-train-minutes 60 --eval-every 10 --eval-rollouts 4 --eval-workers 2 \
  --threads "$THREADS" --out "$OUT/knonik" --no-progress
for ckpt in best latest; do
  stamp "evaluating $ckpt.pt over 20 rollouts"
  $K eval --checkpoint "$OUT/knonik/$ckpt.pt" --task 0 --rollouts 20 --workers 2 --seed 0 \
    --max-steps 280 --out "$OUT/knonik/eval20_$ckpt.json" --no-progress
done
stamp "done"
