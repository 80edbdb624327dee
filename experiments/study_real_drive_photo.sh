#!/usr/bin/env bash
# sparse vs sparse+photo on the real Udacity drive (docs/photometric_term.md: "Does the photometric term earn its place?"),
# recorded as a script.
#
#   bash experiments/study_real_drive_photo.sh [SHARED_REALDATA] [WORK_DIR] [SEED ...]      (seeds 0 1 2 by default)
#
# Data: the 40 real KITTI raw frames of ../shared/realdata/udacity_sfnd_kitti as a raw tree
# (scripts/link_udacity_raw.sh); frames 36-39 are the val block, scored on their held-out LiDAR (10 % of
# each scan, never an input). No ground truth anywhere. Every run: ResNet-18 width 16, rgbd, refining the
# IP-Basic fill (--scaffold ipbasic), 5 epochs of the 33 training frames (~45 steps), berHu, a fifth of the
# input points hidden, weight average; full 375 x 1242 frames (the band above the LiDAR included).
# Runs per seed (~3.5-9 min each on the 2-core machine):
#   sparse          -m sparse
#   photo           -m sparse+photo --w-photo 10 --photo-ssim
#   photo_masks     the same + --photo-min-reproj --photo-automask (frames t-k and t+k, per-pixel minimum;
#                   pixels the unwarped frame explains better are left out)
#   photo_parallax  the same + --photo-min-parallax 2 (a frame counts only where it moves the pixel by >= 2 px)
#   photo_window6   the same + --near-window 6 (the nearby frame drawn among t-6..t+6 instead of t-3..t+3:
#                   twice the baseline on this slow drive; its first run computes the new pairs' poses, ~9 min)
# Prints per run: held-out RMSE / MAE (mm), all points and those in the camera's view, and the photometric
# error above the LiDAR on the val frames.
set -euo pipefail
cd "$(dirname "$0")/.."
REAL=${1:-../shared/realdata}
WORK=${2:-results/real_drive_photo}
PY=${PYTHON:-.venv/bin/python}
SEEDS=${*:3}
SEEDS=${SEEDS:-0 1 2}
RAW="$WORK/raw"
bash scripts/link_udacity_raw.sh "$REAL" "$RAW"
mkdir -p "$WORK/runs"

run() {  # name, main.py options of the mode...
  local name=$1; shift
  # eval_val.json: a run scored before --evaluate named its files by the checkpoint
  [ -f "$WORK/runs/$name/eval_last_val.json" ] || [ -f "$WORK/runs/$name/eval_val.json" ] && return 0
  "$PY" main.py --data-folder "$RAW" --data-layout kitti_raw -i rgbd -l 18 --width 16 --scaffold ipbasic \
    --lr 5e-4 --lr-step 8 -b 4 --epochs 5 -c berhu --drop-input-points 0.2 --ema-decay 0.99 --no-progress \
    --result-dir "$WORK/runs" --run-name "$name" "$@" > "$WORK/runs/$name.log" 2>&1
  "$PY" main.py --evaluate "$WORK/runs/$name/last.pth" --baselines --data-folder "$RAW" --data-layout kitti_raw \
    >> "$WORK/runs/$name.log" 2>&1
}

checkpoints=()
for seed in $SEEDS; do
  run "sparse_s$seed" -m sparse --seed "$seed"
  run "photo_s$seed" -m sparse+photo --w-photo 10 --photo-ssim --seed "$seed"
  run "photo_masks_s$seed" -m sparse+photo --w-photo 10 --photo-ssim --photo-min-reproj --photo-automask --seed "$seed"
  run "photo_parallax_s$seed" -m sparse+photo --w-photo 10 --photo-ssim --photo-min-reproj --photo-automask \
    --photo-min-parallax 2 --seed "$seed"
  run "photo_window6_s$seed" -m sparse+photo --w-photo 10 --photo-ssim --photo-min-reproj --photo-automask \
    --photo-min-parallax 2 --near-window 6 --seed "$seed"
  checkpoints+=(--checkpoint "$WORK/runs/sparse_s$seed/last.pth" --checkpoint "$WORK/runs/photo_s$seed/last.pth"
                --checkpoint "$WORK/runs/photo_masks_s$seed/last.pth"
                --checkpoint "$WORK/runs/photo_parallax_s$seed/last.pth"
                --checkpoint "$WORK/runs/photo_window6_s$seed/last.pth")
done

echo "held-out LiDAR of the val frames (RMSE / MAE mm; all points, and those in the camera's view):"
"$PY" - "$WORK"/runs/*/eval_last_val.json "$WORK"/runs/*/eval_val.json <<'EOF'
import json, sys
from pathlib import Path
for path in sys.argv[1:]:
    if not Path(path).is_file():  # a pattern that matched nothing
        continue
    results = json.loads(Path(path).read_text())["results"]
    row = [f"{Path(path).parent.name:20s}"]
    for region in ("gt", "in_view"):
        model, fill = results["model"].get(region), results["ip_basic"].get(region)
        if model is not None:  # in_view: evaluations since the split was added
            row.append(f"{region:7s} model {model['rmse']:6.0f} / {model['mae']:4.0f}  "
                       f"IP-Basic {fill['rmse']:6.0f} / {fill['mae']:4.0f}")
    print("   ".join(row))
EOF
echo "photometric error above the LiDAR on the val frames (columns folder/last; 'fill x1' = IP-Basic):"
"$PY" experiments/photometric_signal.py --data-folder "$RAW" --data-layout kitti_raw --split val "${checkpoints[@]}"
