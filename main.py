"""Train, evaluate and apply the sparse-to-dense depth completion network.

    python main.py -m sparse+photo -i rgbd -l 18            # train (embedded synthetic set)
    python main.py --evaluate results/RUN/best.pth          # devkit metrics
    python main.py --predict results/RUN/best.pth --rgb img.png --sparse lidar.png --intrinsics K.txt --out out/
    torchrun --nproc_per_node=2 main.py ...                 # DistributedDataParallel

The jobs live in ``trainer.py`` (training, resuming), ``evaluate.py`` (--evaluate) and ``predict.py``
(--predict); ``wiring.py`` builds what they share from the options (``options.py``).
"""
from __future__ import annotations

import sys
import warnings

import torch

import options
from helper import WriteError, one_line_warning
from wiring import InputError


def main(argv: list[str] | None = None) -> int:
    """Parse the options, run the job they ask for; returns the exit code (2: bad input)."""
    warnings.formatwarning = one_line_warning  # the entry point's choice: a warning is one line
    args = options.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    try:
        if args.predict is not None:
            from predict import run_predict
            return run_predict(args, argv)
        if args.evaluate is not None:
            from evaluate import run_evaluate
            return run_evaluate(args, argv)
        from trainer import run_training
        return run_training(args, argv)
    except (InputError, WriteError) as exc:  # WriteError: a full disk or read-only folder, files intact
        print(f"main.py: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
