#!/usr/bin/env bash
# The committed `cpu` study (benchmarks/results/study_cpu), end to end and resumable:
# rerunning it keeps collected demos, converted datasets and finished cells, and
# continues an interrupted cell from its latest.pt. Run it alone on the machine (2 cores:
# no test suite, benchmark or second training beside it), in the background:
#
#     nohup bash benchmarks/study_cpu.sh >> benchmarks/results/study_cpu/study.log 2>&1 &
#
# MODES/TASKS/SEEDS override the matrix, e.g. SEEDS=0,47 TASKS=1 for a second seed.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
OUT=${OUT:-benchmarks/results/study_cpu}
WORK=${WORK:-data/study_cpu_work}
SOURCE=${SOURCE:-data/libero_object}
MODES=${MODES:-hdf5,lossless,lossy,ultra,lossless-cap2}
TASKS=${TASKS:-0-2}
SEEDS=${SEEDS:-0}
export MUJOCO_GL=${MUJOCO_GL:-egl} PYOPENGL_PLATFORM=${PYOPENGL_PLATFORM:-egl}

# Every cell runs the same code: the package as of STUDY_COMMIT, extracted once into
# data/study_code/<commit> and put in front of the editable install (a sitecustomize
# remaps it), so later commits (the sampler's state layout, the manifest layout) and edits in
# the working tree never reach a running study or its simulator workers.
STUDY_COMMIT=${STUDY_COMMIT:-0673f03}
SNAP=data/study_code/$STUDY_COMMIT
if [ ! -f "$SNAP/sitecustomize.py" ]; then
    rm -rf "$SNAP" && mkdir -p "$SNAP"
    git archive "$STUDY_COMMIT" knonik_torchrl | tar -x -C "$SNAP"
    cp benchmarks/study_sitecustomize.py "$SNAP/sitecustomize.py"
fi
export PYTHONPATH="$PWD/$SNAP${PYTHONPATH:+:$PYTHONPATH}"

# 20 scripted demos per task from seeded random placements (never the fixed init states).
nice -n 10 "$(dirname "$PY")/knonik" collect-libero --tasks "$TASKS" --demos 20 --seed 11 \
    --out "$SOURCE" --workers 2
nice -n 10 "$PY" benchmarks/study.py --scale cpu --modes "$MODES" --tasks "$TASKS" \
    --seeds "$SEEDS" --source "$SOURCE" --out "$OUT" --work "$WORK" \
    --stages prepare,train,eval,tables --convert-workers 2
