"""Choose how the scan-line fill interpolates between two lines, on held-out scan lines: no ground truth.

    python experiments/scan_line_interpolation.py --raw RAW_DRIVES [--synthetic SYNTHETIC_KITTI_SIZE]
        [--levels 16 32 64] [--max-frames 12]

Each training frame keeps K of its 64 scan lines and the fill of the kept lines is scored at the points of the
lines it dropped, see-through points removed (``scripts/heldout_lines.py``'s yardstick). RAW_DRIVES is a KITTI raw tree (``scripts/link_udacity_raw.sh`` makes one of ../shared/realdata's
udacity_sfnd_kitti drive; each point's laser from its elevation), SYNTHETIC a ``make_synthetic_kitti.py
--kitti-size`` world (exact laser index). Prints RMSE / MAE (mm) and the mean |log ratio| per interpolation and
level; the choice written into ``baselines/scan_lines.INTERPOLATION`` is the one with the lower mean |log ratio|
(scale-free: a far point weighs as much as a near one) at every level on every set given, and the script also
names each RMSE or MAE cell the choice loses.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "scripts"))
from baselines.scan_lines import INTERPOLATIONS  # noqa: E402
from heldout_lines import fill_predictor, lines_dataset, score_heldout_lines  # noqa: E402



def score_interpolations(dataset, levels) -> dict[int, dict[str, tuple[float, float, float]]]:
    """{level: {interpolation: (RMSE mm, MAE mm, mean |log(fill / target)|)}} of the scan-line fill of each number
    of kept lines at the dropped lines' points (``heldout_lines.score_heldout_lines``)."""
    predictors = {name: fill_predictor("scan_lines", interpolation=name) for name in INTERPOLATIONS}
    return {level: {name: (s["rmse"], s["mae"], s["log_mae"]) for name, s in scores.items()}
            for level, scores in score_heldout_lines(dataset, predictors, levels).items()}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--raw", type=Path, required=True, help="KITTI raw tree of real drives (velodyne_points)")
    parser.add_argument("--synthetic", type=Path, help="a make_synthetic_kitti.py --kitti-size world")
    parser.add_argument("--levels", type=int, nargs="+", default=[16, 32, 64])
    parser.add_argument("--max-frames", type=int, default=12)
    args = parser.parse_args(argv)
    for flag, path in (("--raw", args.raw), ("--synthetic", args.synthetic)):
        if path is not None and not path.is_dir():
            print(f"scan_line_interpolation.py: {flag} {path} is not a folder", file=sys.stderr)
            return 2
    sets = [("real drive (held-out lines)", "kitti_raw", args.raw)]
    if args.synthetic is not None:
        sets.append(("synthetic world (held-out lines)", "kitti", args.synthetic))
    print("| frames | lines | " + " | ".join(f"{name}: RMSE / MAE / mean abs log" for name in INTERPOLATIONS) + " |")
    print("|" + " --- |" * (2 + len(INTERPOLATIONS)))
    wins = {name: True for name in INTERPOLATIONS}
    losses: dict[str, list[str]] = {name: [] for name in INTERPOLATIONS}
    for title, layout, root in sets:
        dataset = lines_dataset(root, "train", args.max_frames, layout)
        for level, scores in score_interpolations(dataset, args.levels).items():
            cells = " | ".join(f"{r:.0f} / {m:.0f} / {g:.4f}" for r, m, g in scores.values())
            print(f"| {title} | {level} | {cells} |", flush=True)
            for name in INTERPOLATIONS:
                others = [scores[o] for o in INTERPOLATIONS if o != name]
                wins[name] &= all(scores[name][2] <= o[2] for o in others)
                for column, metric in ((0, "RMSE"), (1, "MAE")):
                    if any(scores[name][column] > o[column] for o in others):
                        losses[name].append(f"{metric} at {level} lines on the {title.split(' (')[0]}")
    winners = [name for name, won in wins.items() if won]
    if not winners:
        print("lower mean |log ratio| at every level: neither")
        return 0
    print(f"lower mean |log ratio| at every level: {winners[0]}; it loses "
          + ("; ".join(losses[winners[0]]) or "no RMSE or MAE cell"))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
