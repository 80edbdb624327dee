#!/usr/bin/env bash
# Why the paper's self-supervised row (sparse + photometric) loses to photometric only at the CPU scale
# (docs/results/table3.md, "Why self-supervised loses"), recorded as a script.
#
#   bash experiments/study_table3_selfsup.sh [WORK_DIR] [TABLE3_RUNS]
#
# Every run is configs/table3_cpu_sparse_photo.toml (the paper's network and loss at the CPU scale, 1200 steps,
# seed 0) with one thing changed, then evaluated like the table's runs (last checkpoint, whole frame, 50 frames):
#   sparse      -m sparse: no photometric term (what the sparse term alone learns)
#   w_photo1    --w-photo 1: the photometric term 10x the paper's weight against the sparse-depth term
#   lr5e-4      --lr 5e-4: a quarter of the learning rate
#   drop05      --drop-input-points 0.5: half of each sample's LiDAR points hidden from the input and still
#               scored, so the sparse term can no longer be met by passing the input through
# One option changed per run, nothing else.
# Then experiments/selfsup_diagnosis.py splits each network's error against the semi-dense GT into the input
# LiDAR's pixels and the GT pixels between them, beside the table's photo / sparse+photo / dense runs of seed 0
# (TABLE3_RUNS, default results/reproduction/table3-cpu/runs). ~10-14 min per run on one of the 2 cores.
set -euo pipefail
cd "$(dirname "$0")/.."
WORK=${1:-results/table3_selfsup}
TABLE3=${2:-results/reproduction/table3-cpu/runs}
PY=${PYTHON:-.venv/bin/python}
THREADS=${THREADS:-1}
mkdir -p "$WORK/runs"

run() {  # name, the main.py options changed...
  local name=$1; shift
  [ -f "$WORK/runs/$name/eval/eval_last_select.json" ] && return 0
  if [ -f "$WORK/runs/$name/last.pth" ]; then  # interrupted: continue from its last checkpoint
    "$PY" main.py --resume "$WORK/runs/$name/last.pth" --threads "$THREADS" -w 1 --no-progress \
      >> "$WORK/runs/$name.log" 2>&1
  else
    "$PY" main.py --config configs/table3_cpu_sparse_photo.toml --seed 0 --threads "$THREADS" -w 1 --no-progress \
      --pose-cache "$WORK/pose_cache" --result-dir "$WORK/runs" --run-name "$name" "$@" > "$WORK/runs/$name.log" 2>&1
  fi
  "$PY" main.py --evaluate "$WORK/runs/$name/last.pth" --crop 0 0 --max-val-samples 50 --threads "$THREADS" -w 1 \
    --no-progress --eval-out "$WORK/runs/$name/eval" >> "$WORK/runs/$name.log" 2>&1
}

run sparse -m sparse
run w_photo1 --w-photo 1
run lr5e-4 --lr 5e-4
run drop05 --drop-input-points 0.5

echo "last checkpoints, whole frame, 50 frames (RMSE / MAE mm): semi-dense GT | dense GT | top region"
for study in sparse w_photo1 lr5e-4 drop05; do
  "$PY" - "$study" "$WORK/runs/$study/eval/eval_last_select.json" <<'EOF'
import json, sys
name, path = sys.argv[1:]
res = json.load(open(path))["results"]["model"]
print(name, " | ".join(f"{res[r]['rmse']:.0f} / {res[r]['mae']:.0f}" for r in ("gt", "dense", "top")))
EOF
done
checkpoints=()
for row in photo sparse_photo dense; do
  [ -f "$TABLE3/$row-s0/last.pth" ] && checkpoints+=(--checkpoint "$TABLE3/$row-s0/last.pth")
done
for study in sparse w_photo1 lr5e-4 drop05; do checkpoints+=(--checkpoint "$WORK/runs/$study/last.pth"); done
"$PY" experiments/selfsup_diagnosis.py "${checkpoints[@]}" --max-val-samples 50
