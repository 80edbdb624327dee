#!/usr/bin/env bash
# The density-robust checkpoint (checkpoints/sparse_lidar_rgbd.pth), recorded as a script.
#
#   bash scripts/train_sparse_lidar_checkpoint.sh [WORK_DIR] [SHARED_REALDATA]
#
# No ground truth is used for training or for choosing the weights (the script ships last.pth of each stage).
# Stage 1 (configs/sparse_lidar_pretrain.toml): the KITTI-scale synthetic world (make_synthetic_kitti.py
#   --kitti-size: KITTI's HDL-64E at KITTI's pixel scale, each point's exact laser index), 8 drives x 30 frames.
#   Each training sample keeps 8 to 64 of the 64 scan lines (--thin-beams, a random phase); the target is the
#   LiDAR points of the lines it drops (L1 on log depth). ResNet-18 width 16, rgbd, the lines head over the
#   scan-line fill (--scaffold lines --scaffold-head lines).
# Stage 2 (configs/sparse_lidar_finetune.toml): the same loss on the real raw drive of SHARED_REALDATA
#   (udacity_sfnd_kitti, 40 frames; each point's laser from its elevation, dataloaders/sparsify.py),
#   started from stage 1 (--init-from).
# Then the sparsity study on the real frames with GT (kitti_dc_gt, evaluation only) and on the synthetic
# world's validation frames: WORK_DIR/study_real/sparse_lidar.md, WORK_DIR/study_synthetic/sparse_lidar.md.
# Resumable: rerun the same command after an interruption. LIDAR=vlp16|hdl32e|os1_64 pre-trains on another
# sensor's geometry instead (make_synthetic_kitti.py --lidar).
# Wall time: about 35 min on the idle 2-core machine (31 min plus the world; docs/sparse_lidar.md).
set -euo pipefail
cd "$(dirname "$0")/.."
WORK=${1:-results/sparse_lidar}
REAL=${2:-../shared/realdata}
PY=${PYTHON:-.venv/bin/python}
LIDAR=${LIDAR:-hdl64e}
PRETRAIN_EPOCHS=${PRETRAIN_EPOCHS:-12}
FINETUNE_EPOCHS=${FINETUNE_EPOCHS:-36}
THREADS=${THREADS:-2}
for path in "$REAL/udacity_sfnd_kitti" "$REAL/kitti_dc_gt"; do
  [ -d "$path" ] || { echo "train_sparse_lidar_checkpoint.sh: $path not found (SHARED_REALDATA = $REAL)" >&2; exit 2; }
done

DATA="$WORK/synthetic_$LIDAR"
if [ ! -d "$DATA/data_depth_annotated" ]; then
  rm -rf "$DATA"
  "$PY" scripts/make_synthetic_kitti.py --out "$DATA" --drives 8 --frames 30 --kitti-size --lidar "$LIDAR" --workers 2
fi

# each stage resumes its run if it was interrupted
PRE="$WORK/runs/sparse_lidar_pretrain"
if [ -f "$PRE/last.pth" ]; then
  "$PY" main.py --resume "$PRE/last.pth" --epochs "$PRETRAIN_EPOCHS" --threads "$THREADS" -w 0 --no-progress
else
  "$PY" main.py --config configs/sparse_lidar_pretrain.toml --data-folder "$DATA" --epochs "$PRETRAIN_EPOCHS" \
    --threads "$THREADS" -w 0 --result-dir "$WORK/runs" --no-progress
fi

bash scripts/link_udacity_raw.sh "$REAL" "$WORK/raw"
FINE="$WORK/runs/sparse_lidar_finetune"
if [ -f "$FINE/last.pth" ]; then
  "$PY" main.py --resume "$FINE/last.pth" --epochs "$FINETUNE_EPOCHS" --threads "$THREADS" -w 0 --no-progress
else
  "$PY" main.py --config configs/sparse_lidar_finetune.toml --data-folder "$WORK/raw" --init-from "$PRE/last.pth" \
    --epochs "$FINETUNE_EPOCHS" --cameras image_02 --threads "$THREADS" -w 0 --result-dir "$WORK/runs" --no-progress
fi

OUT="$WORK/sparse_lidar_rgbd.pth"
rm -f "$OUT"
"$PY" scripts/export_checkpoint.py "$FINE/last.pth" "$OUT" \
  --note "trained by scripts/train_sparse_lidar_checkpoint.sh: the KITTI-scale synthetic world ($LIDAR), then the real \
udacity_sfnd_kitti drive; no GT; thinned scan lines supervised by the dropped ones"
"$PY" scripts/sparse_lidar_study.py --data-folder "$REAL/kitti_dc_gt" --checkpoints "$OUT" \
  --levels 8 16 32 64 --splits full select --out "$WORK/study_real"
"$PY" scripts/sparse_lidar_study.py --data-folder "$DATA" --checkpoints "$OUT" "$PRE/last.pth" \
  --levels 16 32 64 --splits full --samplings beams --out "$WORK/study_synthetic"
