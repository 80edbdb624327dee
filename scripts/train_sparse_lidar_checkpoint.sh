#!/usr/bin/env bash
# The density-robust checkpoint (checkpoints/sparse_lidar_rgbd.pth), recorded as a script.
#
#   bash scripts/train_sparse_lidar_checkpoint.sh [WORK_DIR] [SHARED_REALDATA]
#
# No ground truth is used for training or for choosing the weights.
# Stage 1 (configs/sparse_lidar_pretrain.toml): the KITTI-scale synthetic world (make_synthetic_kitti.py
#   --kitti-size: KITTI's HDL-64E at KITTI's pixel scale, each point's exact laser index), 8 drives x 30 frames.
#   Each training sample keeps 8 to 64 of the 64 scan lines (--thin-beams, a random phase); the target is the
#   LiDAR points of the lines it drops, see-through points removed (L1 on log depth). ResNet-18 width 16, rgbd,
#   the lines head over the scan-line fill (--scaffold lines --scaffold-head lines).
# Stage 2, two variants side by side (one thread each: together about the wall time of one on two threads), both
#   started from stage 1 (--init-from) on the real raw drive of SHARED_REALDATA (udacity_sfnd_kitti, 40 frames;
#   each point's laser from its elevation, dataloaders/sparsify.py), with the adaptive fill (IP-Basic for a
#   64-line scan, the scan-line fill below) and no log-depth residual: configs/sparse_lidar_finetune.toml (the same
#   loss) and configs/sparse_lidar_finetune_photo.toml (plus the photometric term).
# The weights shipped: the variant's last.pth that scores better on the held-out scan lines of the drive's
#   validation frames at 16, 32 and 64 lines (scripts/heldout_lines.py --choose: RMSE and MAE relative to the
#   scan-line fill; WORK_DIR/heldout_lines/heldout_lines.md).
# Then the sparsity study on the real frames with GT (kitti_dc_gt, evaluation only) and on the synthetic
# world's validation frames: WORK_DIR/study_real/sparse_lidar.md, WORK_DIR/study_synthetic/sparse_lidar.md.
# Resumable: rerun the same command after an interruption. LIDAR=vlp16|hdl32e|os1_64 pre-trains on another
# sensor's geometry instead (make_synthetic_kitti.py --lidar).
# Wall time: about 46 min on the idle 2-core machine (stage 2 24.5 min; docs/sparse_lidar.md).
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

# each run resumes if it was interrupted
PRE="$WORK/runs/sparse_lidar_pretrain"
if [ -f "$PRE/last.pth" ]; then
  "$PY" main.py --resume "$PRE/last.pth" --epochs "$PRETRAIN_EPOCHS" --threads "$THREADS" -w 0 --no-progress
else
  "$PY" main.py --config configs/sparse_lidar_pretrain.toml --data-folder "$DATA" --epochs "$PRETRAIN_EPOCHS" \
    --threads "$THREADS" -w 0 --result-dir "$WORK/runs" --no-progress
fi

bash scripts/link_udacity_raw.sh "$REAL" "$WORK/raw"
# stage 2: the two variants side by side, one thread each
FINE="$WORK/runs/sparse_lidar_finetune"
(
  if [ -f "$FINE/last.pth" ]; then
    "$PY" main.py --resume "$FINE/last.pth" --epochs "$FINETUNE_EPOCHS" --threads 1 -w 0 --no-progress
  else
    "$PY" main.py --config configs/sparse_lidar_finetune.toml --data-folder "$WORK/raw" --init-from "$PRE/last.pth" \
      --epochs "$FINETUNE_EPOCHS" --cameras image_02 --threads 1 -w 0 --result-dir "$WORK/runs" --no-progress
  fi
) > "$WORK/finetune.log" 2>&1 &
SPARSE=$!
PHOTO_RUN="$WORK/runs/sparse_lidar_finetune_photo"
(
  if [ -f "$PHOTO_RUN/last.pth" ]; then
    "$PY" main.py --resume "$PHOTO_RUN/last.pth" --epochs "$FINETUNE_EPOCHS" --threads 1 -w 0 --no-progress
  else
    "$PY" main.py --config configs/sparse_lidar_finetune_photo.toml --data-folder "$WORK/raw" --init-from \
      "$PRE/last.pth" --epochs "$FINETUNE_EPOCHS" --cameras image_02 --threads 1 -w 0 --result-dir "$WORK/runs" \
      --no-progress
  fi
) > "$WORK/finetune_photo.log" 2>&1 &
PHOTO=$!
wait "$SPARSE" || { echo "train_sparse_lidar_checkpoint.sh: stage 2 failed, see $WORK/finetune.log" >&2; exit 1; }
wait "$PHOTO" || { echo "train_sparse_lidar_checkpoint.sh: stage 2 failed, see $WORK/finetune_photo.log" >&2; exit 1; }

CHOSEN=$("$PY" scripts/heldout_lines.py --raw "$WORK/raw" --split val --levels 16 32 64 --choose \
  --checkpoints "$FINE/last.pth" "$PHOTO_RUN/last.pth" \
  --out "$WORK/heldout_lines" | sed -n 's/^CHOSEN //p')
[ -n "$CHOSEN" ] || { echo "train_sparse_lidar_checkpoint.sh: no checkpoint chosen" >&2; exit 1; }
echo "chosen on the held-out lines of the drive's validation frames: $CHOSEN"

OUT="$WORK/sparse_lidar_rgbd.pth"
rm -f "$OUT"
"$PY" scripts/export_checkpoint.py "$CHOSEN" "$OUT" \
  --note "trained by scripts/train_sparse_lidar_checkpoint.sh: the KITTI-scale synthetic world ($LIDAR), then the real \
udacity_sfnd_kitti drive ($(basename "$(dirname "$CHOSEN")"), chosen on its held-out scan lines); no GT; thinned scan \
lines supervised by the dropped ones"
"$PY" scripts/sparse_lidar_study.py --data-folder "$REAL/kitti_dc_gt" --checkpoints "$OUT" \
  --levels 8 16 32 64 --splits full select --out "$WORK/study_real"
"$PY" scripts/sparse_lidar_study.py --data-folder "$DATA" --checkpoints "$OUT" "$PRE/last.pth" \
  --levels 16 32 64 --splits full --samplings beams --out "$WORK/study_synthetic"
