"""The convergence rule of the recorded recipes, applied to a run's val.csv.

    python scripts/convergence.py results/RUN/val.csv [--metric rmse] [--tolerance 0.03]

Rule: over the last quarter of the epochs (at least 2), the validation metric stays within
``--tolerance`` (relative) of its smallest value there. Prints the curve and the verdict; exits 0
either way (a verdict, not a test), 2 on a missing or empty file.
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
    print(f"val {args.metric} per epoch: {', '.join(f'{v:.0f}' for v in values)}")
    verdict = "converged" if rel < args.tolerance else "NOT converged"
    print(f"last quarter ({len(tail)} epochs): spread {100 * rel:.1f} % -> {verdict} (rule: < {100 * args.tolerance:g} %)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
