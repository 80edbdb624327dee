#!/usr/bin/env bash
# The KITTI-scale synthetic checkpoint (checkpoints/synthetic_kitti_scale_d_select.pth), recorded as a script.
#
#   bash scripts/train_kitti_scale_checkpoint.sh [WORK_DIR] [SHARED_REALDATA]
#
# Data: the embedded synthetic world at KITTI's pixel scale (scripts/make_synthetic_kitti.py --kitti-size:
# 375 x 1242 images, the HDL-64E pattern, so scan lines and points are as many pixels apart as in real
# KITTI frames), 8 drives x 30 frames: 120 training and 40 validation frames with semi-dense GT built
# the way KITTI built it. No real data is used for training. The network is the paper's ResNet-18
# encoder-decoder (width 16) on the sparse depth alone (-i d: nothing of the synthetic images' look to
# transfer), refining the IP-Basic fill with the select head (--scaffold ipbasic --scaffold-head select),
# trained -m dense -c l1 on 256 x 1216 crops. It is then scored on the real frames with semi-dense GT
# (../shared/realdata/kitti_dc_gt, evaluation only) beside nearest fill and IP-Basic.
# Convergence rule: val RMSE of the last quarter of the epochs within 3 % of each other (printed).
set -euo pipefail
cd "$(dirname "$0")/.."
WORK=${1:-results/kitti_scale}
REAL=${2:-../shared/realdata}
PY=${PYTHON:-.venv/bin/python}
EPOCHS=${EPOCHS:-10}  # the shipped weights: 6 epochs, then --resume to 10 (the step schedule is the same)

DATA="$WORK/synthetic_kitti_scale"
if [ ! -d "$DATA/data_depth_annotated" ]; then
  rm -rf "$DATA"
  "$PY" scripts/make_synthetic_kitti.py --out "$DATA" --drives 8 --frames 30 --kitti-size --workers 2
fi

RUN="$WORK/runs/kitti_scale_d_select"
if [ -f "$RUN/last.pth" ]; then
  "$PY" main.py --resume "$RUN/last.pth" --epochs "$EPOCHS" --no-progress
else
  "$PY" main.py --config configs/kitti_scale_checkpoint.toml --data-folder "$DATA" --epochs "$EPOCHS" \
    --threads 2 -w 0 --result-dir "$WORK/runs" --no-progress
fi

"$PY" scripts/convergence.py "$RUN/val.csv"
"$PY" main.py --evaluate "$RUN/best.pth" --baselines --crop 256 1216 --no-progress

"$PY" scripts/export_checkpoint.py "$RUN/best.pth" "$WORK/synthetic_kitti_scale_d_select.pth" \
  --note "trained by scripts/train_kitti_scale_checkpoint.sh on the KITTI-scale synthetic world only (no real data)"
"$PY" scripts/evaluate_real.py "$WORK/synthetic_kitti_scale_d_select.pth" --data-folder "$REAL/kitti_dc_gt" --out "$WORK"
