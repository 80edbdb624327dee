#!/usr/bin/env bash
# The training-aids study of docs/training_aids.md ("Training aids for short runs"): sparse+photo with and
# without --init-depth auto / --drop-input-points / a larger --w-smooth, and supervised `dense`, at
# an equal budget of 100 steps (200 samples x 4 epochs), two runs at a time with one thread each.
# Usage: bash experiments/study_training_aids.sh [RESULT_DIR]   (default results/training_aids)
# Prints each run's val RMSE (mm, semi-dense GT of 40 val_selection_cropped frames) after epoch 3.
set -euo pipefail
cd "$(dirname "$0")/.."
out=${1:-results/training_aids}
py=${PYTHON:-.venv/bin/python}
common=(--input rgbd --layers 18 --width 16 --lr 2e-3 --lr-step 100 --epochs 4 --max-train-samples 200
        --max-val-samples 40 --threads 1 -w 1 --no-progress --no-tensorboard --result-dir "$out")
run() {  # name, options...
    local name=$1; shift
    [ -f "$out/$name/val.csv" ] && [ "$(wc -l < "$out/$name/val.csv")" -ge 5 ] && return 0
    "$py" main.py "${common[@]}" --run-name "$name" "$@" > "$out/$name.log" 2>&1 ||
        { echo "run $name failed (exit $?): the end of $out/$name.log:" >&2; tail -n 3 "$out/$name.log" >&2; return 1; }
}
pair() {  # two runs at a time; the study stops if either fails (a background job's failure is not lost)
    local a=$1 b=$2
    eval "run $a" & local pid_a=$!
    eval "run $b" & local pid_b=$!
    local rc=0
    wait "$pid_a" || rc=1
    wait "$pid_b" || rc=1
    return $rc
}
mkdir -p "$out"
pair "paper -m sparse+photo" "dense -m dense"
pair "init_auto -m sparse+photo --init-depth auto" "init_auto_smooth05 -m sparse+photo --init-depth auto --w-smooth 0.5"
pair "drop03 -m sparse+photo --init-depth auto --drop-input-points 0.3" \
     "drop05 -m sparse+photo --init-depth auto --drop-input-points 0.5"
run drop05_smooth05 -m sparse+photo --init-depth auto --drop-input-points 0.5 --w-smooth 0.5
for name in paper init_auto init_auto_smooth05 drop03 drop05 drop05_smooth05 dense; do
    rmse=$(awk -F, 'NR == 1 { for (i = 1; i <= NF; i++) if ($i == "rmse") c = i } $1 == "3" { print $c }' "$out/$name/val.csv")
    echo "$name: val RMSE after 100 steps = $rmse mm"
done
