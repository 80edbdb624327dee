#!/usr/bin/env bash
# Self-made targets from stereo (scripts/stereo_targets.py) on the real frames of ../shared/realdata, as
# measured in docs/self_made_targets.md ("Self-made targets from a stereo recording"), recorded as a script.
#
#   bash experiments/study_stereo_targets.sh [REALDATA] [WORK]
#
# 1. The targets of the one real stereo frame with KITTI's GT (kitti_dc_gt, drive 0035 frame 5, both
#    cameras), scored against that GT (scripts/score_targets.py; the GT is only read there).
# 2. The targets of the 7 stereo frames of packnet_kitti_tiny (drive 0023, no GT; frame 6 is val), and the
#    recommended checkpoint fine-tuned on them with -c berhu and -c l1 (--init-from, 30 epochs of 3 steps,
#    best epoch by the val frame's targets), both scored on kitti_dc_gt beside IP-Basic.
# 29 min on the 2-core AMD EPYC beside the test suite (2026-12-17).
set -euo pipefail
cd "$(dirname "$0")/.."
REAL=${1:-../shared/realdata}
WORK=${2:-results/stereo_targets}
PY=${PYTHON:-.venv/bin/python}
mkdir -p "$WORK"

if [ ! -f "$WORK/kitti_dc_gt_targets/stereo_targets.json" ]; then
  rm -rf "$WORK/kitti_dc_gt_targets"
  "$PY" scripts/stereo_targets.py --data-folder "$REAL/kitti_dc_gt" --out "$WORK/kitti_dc_gt_targets" --val-frames 0
fi
"$PY" scripts/score_targets.py --targets "$WORK/kitti_dc_gt_targets" --gt "$REAL/kitti_dc_gt" \
  --out "$WORK/kitti_dc_gt_scores.json"

if [ ! -d "$WORK/packnet/kitti_raw" ]; then
  "$PY" -c "import sys; sys.path.insert(0, '.'); from dataloaders.packnet_adapter import convert_packnet_tiny; \
convert_packnet_tiny(sys.argv[1], sys.argv[2])" "$REAL/packnet_kitti_tiny" "$WORK/packnet"
fi
if [ ! -f "$WORK/packnet_targets/stereo_targets.json" ]; then
  rm -rf "$WORK/packnet_targets"
  "$PY" scripts/stereo_targets.py --data-folder "$WORK/packnet" --out "$WORK/packnet_targets" --val-frames 1
fi

for LOSS in berhu l1; do
  RUN="$WORK/runs/d_select_stereo_$LOSS"
  if [ ! -f "$RUN/val.csv" ] || [ "$(wc -l < "$RUN/val.csv")" -lt 31 ]; then
    rm -rf "$RUN"
    "$PY" main.py --init-from checkpoints/synthetic_kitti_scale_d_select.pth --data-folder "$WORK/packnet_targets" \
      --val full -m dense -c "$LOSS" --crop 352 1216 --train-crop 128 512 --lr 1e-4 --lr-step 15 -b 4 --epochs 30 \
      --ema-decay 0.99 --threads 2 -w 0 --result-dir "$WORK/runs" --run-name "d_select_stereo_$LOSS" \
      --no-progress --vis-samples 1 --no-tensorboard
  fi
done
"$PY" scripts/evaluate_real.py "$WORK/runs/d_select_stereo_berhu/best.pth" "$WORK/runs/d_select_stereo_l1/best.pth" \
  checkpoints/synthetic_kitti_scale_d_select.pth --keep-lidar --data-folder "$REAL/kitti_dc_gt" --out "$WORK"
