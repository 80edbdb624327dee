"""The convergence rule of the recorded recipes, applied to a run's val.csv.

    python scripts/convergence.py results/RUN/val.csv [--metric rmse] [--tolerance 0.03]

Rule (converged): the mean validation metric of the last quarter of the epochs (at least 2) is within
``--tolerance`` (relative) of the mean of the quarter before it: no trend left. Also printed: the spread
of the last quarter ((max - min) / min), the epoch-to-epoch noise of the validation, which a converged
run can exceed (a small validation set, a loss without a fixed scale). Prints the curve and the
verdict; exits 0 either way (a verdict, not a test), 2 on a missing or empty file.
"""
from __future__ import annotations

import argparse
import csv
import math
import sys
from pathlib import Path


def spread(values: list[float]) -> tuple[list[float], float]:
    """(the last quarter of ``values``, at least 2; its (max - min) / min)."""
    tail = values[-max(2, len(values) // 4):]
    return tail, (max(tail) - min(tail)) / min(tail)


def trend(values: list[float]) -> float | None:
    """mean(last quarter) / mean(the quarter before) - 1 (quarters of at least 2 values); None below 4 values."""
    n_tail = max(2, len(values) // 4)
    if len(values) < 2 * n_tail:
        return None
    last, before = values[-n_tail:], values[-2 * n_tail:-n_tail]
    return (sum(last) / n_tail) / (sum(before) / n_tail) - 1


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="convergence.py", description=__doc__.split("\n\n")[0])
    parser.add_argument("val_csv", type=Path)
    parser.add_argument("--metric", default="rmse")
    parser.add_argument("--tolerance", type=float, default=0.03)
    args = parser.parse_args(argv)
    if not args.val_csv.is_file():
        parser.error(f"{args.val_csv}: no such file")
    try:
        with args.val_csv.open(newline="") as handle:
            rows = list(csv.DictReader(handle))
        values = [float(r[args.metric]) for r in rows if r.get(args.metric) not in (None, "", "nan")]
    except (UnicodeDecodeError, ValueError, csv.Error) as exc:
        parser.error(f"{args.val_csv}: not a val.csv with numbers in its {args.metric} column ({exc})")
    if len(values) < 2:
        parser.error(f"{args.val_csv}: fewer than 2 epochs with {args.metric}")
    if not all(math.isfinite(v) and v > 0 for v in values):
        parser.error(f"{args.val_csv}: {args.metric} must be finite and > 0 in every epoch, got {values}")
    tail, rel = spread(values)
    change = trend(values)
    print(f"val {args.metric} per epoch: {', '.join(f'{v:.0f}' for v in values)}")
    if change is None:
        print(f"fewer than 4 epochs: no trend to measure -> NOT converged (spread of the last {len(tail)}: "
              f"{100 * rel:.1f} %)")
        return 0
    verdict = "converged" if abs(change) < args.tolerance else "NOT converged"
    print(f"last quarter ({len(tail)} epochs) against the quarter before: mean {100 * change:+.1f} % -> {verdict} "
          f"(rule: within {100 * args.tolerance:g} %); spread of the last quarter {100 * rel:.1f} %")
    return 0


if __name__ == "__main__":
    sys.exit(main())
