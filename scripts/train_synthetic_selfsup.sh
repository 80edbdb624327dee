#!/usr/bin/env bash
# The converged self-supervised CPU recipe on the embedded synthetic world, recorded as a script.
#
#   bash scripts/train_synthetic_selfsup.sh [RESULT_DIR]
#
# ResNet-18 width 16, rgbd, trained without any GT (-m sparse+photo: the sparse LiDAR term, the
# photometric term through the PnP pose, second-order smoothness), refining the IP-Basic fill
# (--scaffold ipbasic); all 400 training samples, 12 epochs, lr 2e-4 halved every 2 epochs, photometric
# weight 10 (at the paper's 0.1 the depth above the LiDAR hardly moves: README, "The photometric
# weight"), the SSIM + L1 photometric error and up to half of each sample's LiDAR points hidden from the
# input (the loss study's two best switches; the hidden fraction drawn per sample from [0, 0.5), so that
# the network also corrects the fill of nearly whole scans, as at test time: with a fixed half the
# semi-dense MAE beat IP-Basic's in one seed of three), and validation / checkpoints of the weights' moving
# average (--ema-decay 0.99: without it the semi-dense val RMSE swung 3-5 % between epochs and the rule
# below failed); validation on 40 val_selection_cropped frames; --final-eval scores best.pth beside
# nearest fill and IP-Basic (semi-dense GT, dense GT over the frame, top region). Then the convergence
# rule (scripts/convergence.py: the last quarter of the epochs within 3 % of each other).
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${1:-results}
PY=${PYTHON:-.venv/bin/python}
"$PY" main.py --train-mode sparse+photo --input rgbd --layers 18 --width 16 --lr 2e-4 --lr-step 2 --epochs 12 \
  --max-val-samples 40 --scaffold ipbasic --w-photo 10 --photo-ssim --drop-input-points 0.5 \
  --drop-input-sampling uniform --ema-decay 0.99 --no-progress --result-dir "$OUT" \
  --run-name synthetic_selfsup --final-eval
"$PY" scripts/convergence.py "$OUT/synthetic_selfsup/val.csv"
