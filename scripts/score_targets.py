"""Score self-made depth targets (scripts/stereo_targets.py, scripts/accumulate_lidar.py) against a ground truth.

    python scripts/score_targets.py --targets data/stereo_targets --gt ../shared/realdata/kitti_dc_gt

Both folders are in the official layout; views are paired by drive, camera and frame
(``data_depth_annotated/<split>/<drive>/proj_depth/groundtruth/image_0X/<frame>.png``, any split). Prints,
per view and as the mean over views, the devkit RMSE / MAE (mm) against the GT of: the targets where
they have a value, IP-Basic there, and the targets completed by IP-Basic elsewhere against IP-Basic
everywhere (what a network that learned the targets exactly would score). ``--out FILE`` writes them as JSON.
The GT is only read here: nothing of it reaches the targets.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from helper import one_line  # noqa: E402

PATTERN = "data_depth_annotated/*/*/proj_depth/groundtruth/image_0[23]/*.png"


def view_key(path: Path) -> tuple[str, str, str]:
    """(drive, camera, frame) of a groundtruth PNG of the official layout."""
    return path.parents[3].name, path.parent.name, path.stem


def rmse_mae_mm(pred: np.ndarray, gt: np.ndarray, mask: np.ndarray) -> tuple[float, float]:
    """Devkit RMSE and MAE in mm over ``mask`` (H x W bool) of two H x W depth maps in metres."""
    error = (pred - gt)[mask]
    if error.size == 0:
        return float("nan"), float("nan")
    return float(np.sqrt(np.mean(error ** 2)) * 1000), float(np.mean(np.abs(error)) * 1000)


def score_view(target: np.ndarray, sparse: np.ndarray, gt: np.ndarray) -> dict[str, float]:
    """Scores of one view (H x W metres each; 0 = none)."""
    from scaffold import fill_numpy
    fill = fill_numpy(sparse, "ipbasic")
    has_gt, has_target = gt > 0, (gt > 0) & (target > 0)
    completed = np.where(target > 0, target, fill)
    row = {"target_coverage_of_gt": float(has_target.sum() / max(1, has_gt.sum()))}
    for name, (pred, mask) in {"targets": (target, has_target), "ip_basic_at_targets": (fill, has_target),
                               "targets_completed": (completed, has_gt), "ip_basic": (fill, has_gt)}.items():
        row[f"{name}_rmse"], row[f"{name}_mae"] = rmse_mae_mm(pred, gt, mask)
    return row


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--targets", type=Path, required=True, help="official layout holding the targets")
    parser.add_argument("--gt", type=Path, required=True, help="official layout holding the ground truth")
    parser.add_argument("--out", type=Path, default=None, help="also write the scores as JSON")
    args = parser.parse_args(argv)
    from dataloaders.depth_io import atomic_write_bytes, read_depth_png
    from helper import check_output_file
    try:
        for name, folder in (("--targets", args.targets), ("--gt", args.gt)):
            if not folder.is_dir():
                raise FileNotFoundError(f"{name} {folder}: no such folder")
        if args.out is not None:
            check_output_file(args.out, "--out")
        gts = {view_key(p): p for p in args.gt.glob(PATTERN)}
        pairs = [(key, p, gts[key]) for p in sorted(args.targets.glob(PATTERN)) if (key := view_key(p)) in gts]
        if not pairs:
            raise FileNotFoundError(f"no view (drive, camera, frame) of {args.targets}/{PATTERN} has a GT in "
                                    f"{args.gt}")
        rows = {}
        for key, target_path, gt_path in pairs:
            scan = target_path.parents[6] / "data_depth_velodyne" / target_path.parents[4].name / key[0] / \
                "proj_depth" / "velodyne_raw" / key[1] / target_path.name
            rows["/".join(key)] = score_view(read_depth_png(target_path), read_depth_png(scan), read_depth_png(gt_path))
        mean = {k: float(np.nanmean([r[k] for r in rows.values()])) for k in next(iter(rows.values()))}
        if args.out is not None:
            atomic_write_bytes(args.out, json.dumps({"views": rows, "mean": mean}, indent=1).encode())
    except (OSError, ValueError) as exc:  # helper.WriteError is an OSError
        print(f"score_targets.py: error: {one_line(exc)}", file=sys.stderr)
        return 2
    for name, row in [*rows.items(), ("mean", mean)]:
        print(f"{name}: targets cover {100 * row['target_coverage_of_gt']:.0f} % of the GT pixels; there "
              f"{row['targets_rmse']:.0f} / {row['targets_mae']:.0f} mm (IP-Basic {row['ip_basic_at_targets_rmse']:.0f} / "
              f"{row['ip_basic_at_targets_mae']:.0f}); completed by IP-Basic {row['targets_completed_rmse']:.0f} / "
              f"{row['targets_completed_mae']:.0f} mm vs IP-Basic {row['ip_basic_rmse']:.0f} / {row['ip_basic_mae']:.0f} "
              f"({100 * (row['targets_completed_rmse'] / row['ip_basic_rmse'] - 1):+.1f} % / "
              f"{100 * (row['targets_completed_mae'] / row['ip_basic_mae'] - 1):+.1f} %)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
