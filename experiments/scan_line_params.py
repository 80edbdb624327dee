"""Choose the scan-line fill's parameters (baselines/scan_lines.py) on the synthetic world, never on real GT.

    python experiments/scan_line_params.py --data-folder SYNTHETIC_KITTI_SIZE [--levels 16 32 64]

Scores a grid of (see-through window, line width, edge ratio) on the val split's full frames (352 x 1216
bottom crop) at each number of kept scan lines (the set's exact beam index), against the semi-dense GT, and
prints one table row per setting plus the setting with the lowest mean of RMSE / RMSE(nearest) over the levels
(the choice written into baselines/scan_lines.py). The synthetic set: scripts/make_synthetic_kitti.py
--kitti-size (the HDL-64E pattern at KITTI's pixel scale).
"""
from __future__ import annotations

import argparse
import itertools
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from baselines import ip_basic_fill, nearest_fill  # noqa: E402
from baselines.scan_lines import scan_line_fill  # noqa: E402
from dataloaders.kitti_loader import KittiDepth, LoaderConfig  # noqa: E402

WINDOWS = (None, (5, 5), (7, 7), (9, 9), (11, 11), (3, 9), (5, 15))  # see-through removal windows (rows, columns); None = off
LINE_WIDTHS = (3, 5, 9)
EDGE_RATIOS = (0.5, 1.0, float("inf"))


def frames(root: Path, level: int, n_total: int, max_frames: int):
    """(sparse, gt) H x W metres of the val frames with ``level`` of ``n_total`` scan lines kept."""
    spec = None if level >= n_total else f"beams:{level}"
    dataset = KittiDepth(root, "val", LoaderConfig(modality="d", sparsify=spec, hflip=False, jitter=0.0,
                                                   crop_hw=(352, 1216), max_samples=max_frames))
    for index in range(len(dataset)):
        sample = dataset[index]
        yield sample["d"][0].numpy(), sample["gt"][0].numpy()


def score(pred: np.ndarray, gt: np.ndarray) -> tuple[float, float]:
    """(RMSE, MAE) in mm over the GT pixels."""
    mask = gt > 0
    error = pred[mask] - gt[mask]
    return 1000 * float(np.sqrt(np.mean(error ** 2))), 1000 * float(np.mean(np.abs(error)))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data-folder", type=Path, required=True)
    parser.add_argument("--levels", type=int, nargs="+", default=[16, 32, 64])
    parser.add_argument("--beams-total", type=int, default=64)
    parser.add_argument("--max-frames", type=int, default=40)
    args = parser.parse_args(argv)
    from criteria import remove_sparse_outliers  # the training's see-through rule, here as a preprocessing
    import torch

    def see_through_removed(d, window):
        if window is None:
            return d
        rows, cols = window
        z = torch.from_numpy(d)[None, None]
        valid = z > 0
        filled = torch.where(valid, z, torch.full_like(z, float("inf")))
        low = -torch.nn.functional.max_pool2d(-filled, (rows, cols), stride=1, padding=(rows // 2, cols // 2))
        return torch.where(valid & (z > low + 1.5), torch.zeros_like(z), z)[0, 0].numpy()

    del remove_sparse_outliers
    grid = list(itertools.product(WINDOWS, LINE_WIDTHS, EDGE_RATIOS))
    results = {}  # (name) -> level -> list of (rmse, mae)
    for level in args.levels:
        for d, gt in frames(args.data_folder, level, args.beams_total, args.max_frames):
            results.setdefault("nearest", {}).setdefault(level, []).append(score(nearest_fill(d), gt))
            results.setdefault("ip_basic", {}).setdefault(level, []).append(score(ip_basic_fill(d), gt))
            cleaned = {window: see_through_removed(d, window) for window in WINDOWS}
            for window, width, ratio in grid:
                pred = scan_line_fill(cleaned[window], line_width=width, edge_ratio=ratio)
                results.setdefault((window, width, ratio), {}).setdefault(level, []).append(score(pred, gt))
    means = {name: {level: np.mean(values, axis=0) for level, values in by_level.items()}
             for name, by_level in results.items()}
    header = "| setting | " + " | ".join(f"{k} beams RMSE / MAE" for k in args.levels) + " | mean RMSE / nearest |"
    print(header)
    print("|" + " --- |" * (len(args.levels) + 2))
    relative = {}
    for name, by_level in means.items():
        relative[name] = float(np.mean([by_level[k][0] / means["nearest"][k][0] for k in args.levels]))
        cells = " | ".join(f"{by_level[k][0]:.0f} / {by_level[k][1]:.0f}" for k in args.levels)
        print(f"| {name} | {cells} | {relative[name]:.3f} |")
    best = min((n for n in relative if isinstance(n, tuple)), key=relative.get)
    print(f"best setting (window, line width, edge ratio): {best}, mean RMSE / nearest {relative[best]:.3f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
