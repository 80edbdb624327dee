#!/usr/bin/env bash
# GPU check: one prepared run (<= 8 min) for a CUDA machine without internet. It generates its own
# data (a KITTI-sized synthetic set, on all cores) and its pose tables, then measures the rgbd
# ResNet-34 at 352 x 1216, batch 8, inference and training: fp32 vs bf16 autocast, channels_last,
# cudnn.benchmark and torch.compile (samples/s, speed-up, peak GPU memory per case), and ~60 s of
# sparse+photo training through the real loader (samples/s, data vs compute seconds per step, peak
# GPU memory), then the real main.py (sparse+photo with the IP-Basic scaffold, a checkpoint, --resume, two
# validations; GPU utilisation from nvidia-smi) and, with two GPUs, a 2-process torchrun. It checks its
# environment first (torch with CUDA, the other requirements; one line each, rc 2).
# Writes OUT_DIR/gpu_check.json and OUT_DIR/gpu_check.md (benchmarks/gpu_check.py).
#
#   scripts/gpu_check.sh OUT_DIR                 # on the CUDA machine
#   scripts/gpu_check.sh OUT_DIR --dry-run       # the same steps on a CPU at toy sizes (the test suite runs it)
#   scripts/gpu_check.sh --help                  # every option (--budget-s, --train-seconds, --no-compile, ...)
#
# Python: $PYTHON, else the repository's .venv, ../venv, or python3 (it needs torch with CUDA).
# Exit status: 0 all steps ok, 1 a step failed or timed out (the files say which), 2 bad input.
set -euo pipefail

repo="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
if [[ $# -lt 1 ]]; then
    echo "gpu_check.sh: error: give the output folder: scripts/gpu_check.sh OUT_DIR [--dry-run] (see --help)" >&2
    exit 2
fi
if [[ -z "${PYTHON:-}" ]]; then
    for candidate in "$repo/.venv/bin/python" "$repo/../venv/bin/python" python3; do
        if command -v "$candidate" >/dev/null 2>&1; then PYTHON="$candidate"; break; fi
    done
fi
if ! command -v "${PYTHON:-}" >/dev/null 2>&1; then
    echo "gpu_check.sh: error: no Python found (set PYTHON)" >&2
    exit 2
fi
exec "$PYTHON" "$repo/benchmarks/gpu_check.py" "$@"
