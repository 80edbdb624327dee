#!/usr/bin/env bash
# The converged CPU recipe of the scaffold on the embedded synthetic world, recorded as a script.
#
#   bash scripts/train_synthetic_scaffold.sh [RESULT_DIR]
#
# ResNet-18 width 16, rgbd, supervised by the semi-dense GT (-m dense -c l1), refining the IP-Basic fill
# (--scaffold ipbasic); all 400 training samples, 12 epochs, lr 2e-3 halved every 4 epochs; validation on
# 40 val_selection_cropped frames; --final-eval scores best.pth beside nearest fill and IP-Basic (semi-dense GT,
# dense GT over the frame, top region). Then the convergence rule (scripts/convergence.py: the last quarter of
# the epochs within 3 % of each other).
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${1:-results}
PY=${PYTHON:-.venv/bin/python}
"$PY" main.py --train-mode dense --input rgbd --layers 18 --width 16 --lr 2e-3 --lr-step 4 --epochs 12 \
  --max-val-samples 40 --scaffold ipbasic --criterion l1 --no-progress --result-dir "$OUT" \
  --run-name synthetic_scaffold --final-eval
"$PY" scripts/convergence.py "$OUT/synthetic_scaffold/val.csv"
