#!/usr/bin/env bash
# The shipped checkpoint (checkpoints/real_kitti_rgbd_ipbasic.pth), recorded as a script.
#
#   bash scripts/train_real_checkpoint.sh [SHARED_REALDATA] [WORK_DIR]
#
# Data: the 40 real KITTI raw frames of ../shared/realdata/udacity_sfnd_kitti (image_02 + Velodyne
# scans; the same day's calibration from ../shared/realdata/packnet_kitti_tiny/2011_09_26). No ground
# truth is used: scripts/accumulate_lidar.py builds the targets from the drive's own neighbouring scans
# (PnP poses, photometric + outlier checks), frames 36-39 are the val split. The network is the paper's
# ResNet-18 encoder-decoder (width 16, rgbd), refining the IP-Basic fill (--scaffold ipbasic), trained with
# an L1 loss against those targets. It is then scored on the real frames with semi-dense GT
# (../shared/realdata/kitti_dc_gt, evaluation only) beside nearest fill and IP-Basic.
# Convergence rule: val RMSE of the last quarter of the epochs within 3 % of each other (printed).
set -euo pipefail
cd "$(dirname "$0")/.."
REAL=${1:-../shared/realdata}
WORK=${2:-results/real_checkpoint}
PY=${PYTHON:-.venv/bin/python}
EPOCHS=${EPOCHS:-8}  # the shipped weights: best val epoch (3) of this run

bash scripts/link_udacity_raw.sh "$REAL" "$WORK/raw"
DRIVE="$WORK/raw/2011_09_26/2011_09_26_drive_0001_sync"

if [ ! -f "$WORK/targets/accumulation.json" ]; then
  "$PY" scripts/accumulate_lidar.py --drive "$DRIVE" --out "$WORK/targets" --window 5 --val-frames 4 --workers 2
fi

LAST="$WORK/runs/real_rgbd_ipbasic/last.pth"
if [ -f "$LAST" ]; then
  "$PY" main.py --resume "$LAST" --no-progress
else
  "$PY" main.py --config configs/real_checkpoint.toml --data-folder "$WORK/targets" --epochs "$EPOCHS" \
    --threads 2 -w 0 --result-dir "$WORK/runs" --no-progress
fi

"$PY" scripts/convergence.py "$WORK/runs/real_rgbd_ipbasic/val.csv"

"$PY" scripts/export_checkpoint.py "$WORK/runs/real_rgbd_ipbasic/best.pth" "$WORK/real_kitti_rgbd_ipbasic.pth" \
  --note "trained by scripts/train_real_checkpoint.sh on the self-made targets of the real udacity_sfnd_kitti drive"
"$PY" scripts/evaluate_real.py "$WORK/real_kitti_rgbd_ipbasic.pth" --data-folder "$REAL/kitti_dc_gt" --out "$WORK"
