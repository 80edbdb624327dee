#!/usr/bin/env bash
# The KITTI-scale loss study of docs/real_frames.md ("Training at KITTI's pixel scale"), recorded as a script.
#
#   bash experiments/study_kitti_scale_berhu.sh DATA [TARGETS] [WORK] [REAL]
#
# DATA: the KITTI-scale synthetic set (scripts/train_kitti_scale_checkpoint.sh makes it in
# results/kitti_scale/synthetic_kitti_scale; or scripts/make_synthetic_kitti.py --kitti-size).
# TARGETS (optional): self-made targets of a real drive in the official layout (scripts/accumulate_lidar.py,
# as scripts/train_real_checkpoint.sh makes them) for the fine-tuning step.
#
# ResNet-18 width 16 on the sparse depth alone (-i d), --scaffold ipbasic, -m dense on the synthetic
# semi-dense GT, trained on random 128 x 512 windows (--train-crop) of the 256 x 1216 crop and validated on
# whole 256 x 1216 crops of 16 frames; CRITERION=berhu (default) | l1 | l2; weights averaged
# (--ema-decay 0.99). Then the real frames with semi-dense GT (scripts/evaluate_real.py), and, with
# TARGETS, a fine-tuning of best.pth on them (-m dense -c berhu, lr 2e-4, 12 epochs) scored the same way.
set -euo pipefail
cd "$(dirname "$0")/.."
DATA=${1:?usage: study_kitti_scale_berhu.sh DATA [TARGETS] [WORK] [REAL]}
TARGETS=${2:-}
WORK=${3:-results/kitti_scale_study}
REAL=${4:-../shared/realdata}
PY=${PYTHON:-.venv/bin/python}
CRITERION=${CRITERION:-berhu}
EPOCHS=${EPOCHS:-24}

RUN="$WORK/runs/ks_d_residual_$CRITERION"
"$PY" main.py --data-folder "$DATA" --val full -m dense -i d -l 18 --width 16 --scaffold ipbasic \
  --criterion "$CRITERION" --crop 256 1216 --train-crop 128 512 --lr 5e-4 --lr-step 8 -b 8 --epochs "$EPOCHS" \
  --ema-decay 0.99 --threads 2 -w 0 --max-val-samples 16 --result-dir "$WORK/runs" \
  --run-name "ks_d_residual_$CRITERION" --no-progress --vis-samples 1
"$PY" scripts/convergence.py "$RUN/val.csv"
cp "$RUN/best.pth" "$WORK/ks_d_residual_$CRITERION.pth"
"$PY" scripts/evaluate_real.py "$WORK/ks_d_residual_$CRITERION.pth" --data-folder "$REAL/kitti_dc_gt" --out "$WORK"

if [ -n "$TARGETS" ]; then
  "$PY" main.py --init-from "$RUN/best.pth" --data-folder "$TARGETS" --val full -m dense -c berhu \
    --crop 256 1216 --train-crop 128 512 --lr 2e-4 --lr-step 8 -b 4 --epochs 12 --ema-decay 0.99 --threads 2 -w 0 \
    --result-dir "$WORK/runs" --run-name "ks_d_residual_${CRITERION}_real_ft" --no-progress --vis-samples 1
  cp "$WORK/runs/ks_d_residual_${CRITERION}_real_ft/best.pth" "$WORK/ks_d_residual_${CRITERION}_real_ft.pth"
  "$PY" scripts/evaluate_real.py "$WORK/ks_d_residual_$CRITERION.pth" "$WORK/ks_d_residual_${CRITERION}_real_ft.pth" \
    --data-folder "$REAL/kitti_dc_gt" --out "$WORK"
fi
