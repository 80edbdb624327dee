#!/usr/bin/env bash
# Does the photometric term help at low density? Stage 2 of scripts/train_sparse_lidar_checkpoint.sh again, with
# -m sparse+photo instead of -m sparse (the same start, data, steps and --thin-beams), then both scored on the real
# frames with GT at 16, 32 and 64 lines (evaluation only: nothing here chooses the shipped checkpoint).
#
#   bash experiments/study_sparse_lidar_photo.sh [WORK_DIR] [SHARED_REALDATA]
#
# WORK_DIR is the recipe's (default results/sparse_lidar): it needs runs/sparse_lidar_pretrain/last.pth, raw/ and
# sparse_lidar_rgbd.pth. Weights: the photometric term of this project is in intensity units (~50 per pixel on
# the real drive), the log-depth L1 ~0.1: --w-photo 0.002 makes them equal, --w-smooth 0.001 a tenth of it.
# The real drive's photometric masks as configs/real_drive_selfsup.toml. Measured in docs/sparse_lidar.md.
set -euo pipefail
cd "$(dirname "$0")/.."
WORK=${1:-results/sparse_lidar}
REAL=${2:-../shared/realdata}
PY=${PYTHON:-.venv/bin/python}
for path in "$WORK/runs/sparse_lidar_pretrain/last.pth" "$WORK/raw" "$WORK/sparse_lidar_rgbd.pth"; do
  [ -e "$path" ] || { echo "study_sparse_lidar_photo.sh: $path not found (run scripts/train_sparse_lidar_checkpoint.sh)" >&2
                      exit 2; }
done

RUN="$WORK/runs/sparse_lidar_finetune_photo"
if [ -f "$RUN/last.pth" ]; then
  "$PY" main.py --resume "$RUN/last.pth" --threads 2 -w 0 --no-progress
else
  "$PY" main.py --config configs/sparse_lidar_finetune.toml --data-folder "$WORK/raw" \
    --init-from "$WORK/runs/sparse_lidar_pretrain/last.pth" --cameras image_02 -m sparse+photo --w-photo 0.002 \
    --w-smooth 0.001 --photo-ssim --photo-min-reproj --photo-automask --photo-min-parallax 2 --near-window 6 \
    --run-name sparse_lidar_finetune_photo --threads 2 -w 0 --result-dir "$WORK/runs" --no-progress
fi
rm -f "$WORK/sparse_lidar_rgbd_photo.pth"
"$PY" scripts/export_checkpoint.py "$RUN/last.pth" "$WORK/sparse_lidar_rgbd_photo.pth" \
  --note "experiments/study_sparse_lidar_photo.sh"
"$PY" scripts/sparse_lidar_study.py --data-folder "$REAL/kitti_dc_gt" \
  --checkpoints "$WORK/sparse_lidar_rgbd.pth" "$WORK/sparse_lidar_rgbd_photo.pth" \
  --levels 16 32 64 --splits full select --samplings beams --out "$WORK/study_photo"
