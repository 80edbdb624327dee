"""Score fills and checkpoints on held-out scan lines of real drives: the no-GT yardstick of sparse LiDARs.

    python scripts/heldout_lines.py --raw RAW_DRIVES [--checkpoints A.pth B.pth] [--split val] \
        [--levels 16 32 64] [--choose] [--out DIR]

Each frame of RAW_DRIVES' ``--split`` (a KITTI raw tree, e.g. ``scripts/link_udacity_raw.sh``'s link of
../shared/realdata's udacity_sfnd_kitti; each point's laser from its elevation) keeps K of its 64 scan lines
(``wiring.thin_beams``: evenly spaced, a fixed random phase per frame; K = 64 hides a quarter of the points), and
every predictor fills or completes the kept lines; it is scored at the points of the lines it dropped, after the
see-through points of the whole scan are removed (``criteria.remove_sparse_outliers``: the camera does not see
them): RMSE / MAE (mm) and the mean |log ratio|. Unlike ``main.py --evaluate --sparsify beams:K`` on a raw drive,
whose held-out points are thinned with the input and so lie on the kept lines next to input points (where
nearest fill is hard to beat), these targets lie between the kept lines, where a sparse LiDAR's completion is
made or lost.

``--choose``: print the checkpoint with the lowest mean over the levels of (RMSE / the scan-line fill's RMSE +
MAE / its MAE) / 2, the rule by which scripts/train_sparse_lidar_checkpoint.sh picks its weights (no GT).
Writes ``heldout_lines.md`` / ``.json`` to ``--out`` when given.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

N_BEAMS = 64  # KITTI's HDL-64E, of the raw drives and of the synthetic world
FILLS = ("nearest", "ip_basic", "scan_lines")


def lines_dataset(root: Path, split: str, max_frames: int | None = None, layout: str = "kitti_raw"):
    """The frames of ``root``'s ``split`` with each point's laser (``beam``): a KITTI raw tree (camera image_02),
    or with ``layout`` "kitti" a KITTI-layout set such as the synthetic world (its exact laser index, no GT
    needed); at most ``max_frames``, evenly spaced."""
    from dataloaders.factory import build_dataset
    from dataloaders.kitti_loader import LoaderConfig
    from dataloaders.raw_loader import SequenceConfig
    if layout == "kitti_raw":
        config = SequenceConfig(modality="rgbd", with_beam=True, hflip=False, jitter=0.0, cameras=("image_02",),
                                max_samples=max_frames)
    else:
        config = LoaderConfig(modality="rgbd", with_beam=True, hflip=False, jitter=0.0, require_gt=False,
                              max_samples=max_frames)
    return build_dataset(layout, root, split, config)


def score_heldout_lines(dataset, predictors: dict, levels, seed: int = 0) -> dict[int, dict[str, dict[str, float]]]:
    """{level: {name: {"rmse", "mae" (mm), "log_mae", "n_points"}}} of each predictor at the dropped lines' points.

    Args:
        dataset: frames with "d" (1 x H x W metres), "rgb" and "beam" (``lines_dataset``), each read once.
        predictors: name -> callable(batch) -> N x 1 x H x W metres, given the thinned batch.
        levels: scan lines kept of ``N_BEAMS``, one thinning per level and frame.
        seed: the thinnings' generator seed (per level; the same lines for every predictor).
    """
    from torch.utils.data import default_collate
    from criteria import remove_sparse_outliers
    from wiring import thin_beams
    generators = {level: torch.Generator().manual_seed(seed) for level in levels}
    sums = {level: {name: np.zeros(4) for name in predictors} for level in levels}
    for index in range(len(dataset)):
        batch = default_collate([dataset[index]])
        target = remove_sparse_outliers(batch["d"].float())
        for level in levels:
            thinned = thin_beams(batch, [level], N_BEAMS, generators[level])
            mask = thinned["d_hidden"] & (target > 0)
            for name, predict in predictors.items():
                pred = predict(thinned).float()
                error = (pred[mask] - target[mask]) * 1000.0
                log_ratio = torch.log(pred[mask].clamp(min=0.1) / target[mask]).abs()
                sums[level][name] += [float((error ** 2).sum()), float(error.abs().sum()), float(log_ratio.sum()),
                                      int(mask.sum())]
    return {level: {name: {"rmse": float(np.sqrt(s[0] / max(s[3], 1))), "mae": s[1] / max(s[3], 1),
                           "log_mae": s[2] / max(s[3], 1), "n_points": int(s[3])} for name, s in by_name.items()}
            for level, by_name in sums.items()}


def fill_predictor(name: str, **options):
    """callable(batch) -> the classical fill ``name`` of batch["d"] (``evaluate.BASELINES``' names; the
    scan-line fill with keyword ``options`` of ``baselines.torch_fill.scan_line_fill_torch``)."""
    if options:
        from baselines.torch_fill import scan_line_fill_torch
        return lambda batch: scan_line_fill_torch(batch["d"], **options)
    from evaluate import baseline_fill
    return lambda batch: baseline_fill(batch, name)


def network_predictor(net):
    """callable(batch) -> the network's prediction (``wiring.predict_batch``: eval mode, CPU, no grad)."""
    from wiring import predict_batch
    return lambda batch: predict_batch(net, batch, torch.device("cpu"))


def choose(results: dict, checkpoints: list[str], levels) -> str:
    """The checkpoint with the lowest mean over ``levels`` of (RMSE / fill RMSE + MAE / fill MAE) / 2."""
    def relative(name):
        return float(np.mean([(results[k][name]["rmse"] / results[k]["scan_lines"]["rmse"]
                               + results[k][name]["mae"] / results[k]["scan_lines"]["mae"]) / 2 for k in levels]))
    return min(checkpoints, key=relative)


def table(results: dict, names: list[str], levels) -> list[str]:
    lines = ["| predictor | " + " | ".join(f"{k} lines RMSE / MAE" for k in levels) + " |",
             "| --- |" + " ---: |" * len(levels)]
    for name in names:
        lines.append(f"| {name} | " + " | ".join(f"{results[k][name]['rmse']:.0f} / {results[k][name]['mae']:.0f}"
                                               for k in levels) + " |")
    return lines


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--raw", type=Path, required=True, help="KITTI raw tree of real drives (velodyne_points)")
    parser.add_argument("--checkpoints", type=Path, nargs="*", default=[])
    parser.add_argument("--split", default="val", choices=("train", "val"))
    parser.add_argument("--levels", type=int, nargs="+", default=[16, 32, 64])
    parser.add_argument("--max-frames", type=int, default=None)
    parser.add_argument("--choose", action="store_true", help="print the checkpoint the recipe's rule picks")
    parser.add_argument("--out", type=Path, default=None, help="folder for heldout_lines.md / .json")
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args(argv)
    from wiring import InputError, load_model
    if not args.raw.is_dir():
        print(f"heldout_lines.py: --raw {args.raw} is not a folder", file=sys.stderr)
        return 2
    if args.choose and not args.checkpoints:
        print("heldout_lines.py: --choose needs --checkpoints", file=sys.stderr)
        return 2
    if len({str(path) for path in args.checkpoints}) != len(args.checkpoints):
        print("heldout_lines.py: --checkpoints names a file twice", file=sys.stderr)
        return 2
    torch.set_num_threads(args.threads)
    try:
        nets = {str(path): load_model(path, torch.device("cpu"))[0] for path in args.checkpoints}
    except InputError as exc:
        print(f"heldout_lines.py: {exc}", file=sys.stderr)
        return 2
    predictors = {**{name: fill_predictor(name) for name in FILLS},
                  **{name: network_predictor(net) for name, net in nets.items()}}
    try:
        dataset = lines_dataset(args.raw, args.split, args.max_frames)
    except (FileNotFoundError, ValueError) as exc:
        print(f"heldout_lines.py: --raw {args.raw}: {exc}", file=sys.stderr)
        return 2
    results = score_heldout_lines(dataset, predictors, args.levels)
    for level, by_name in results.items():
        print(f"{level} lines: " + ", ".join(f"{Path(name).name} {r['rmse']:.0f} / {r['mae']:.0f}"
                                            for name, r in by_name.items()), flush=True)
    lines = [f"# Held-out scan lines of {args.raw} ({args.split}, {len(dataset)} frames), RMSE / MAE mm", "",
             *table(results, list(predictors), args.levels)]
    chosen = None
    if args.choose:
        chosen = choose(results, [str(path) for path in args.checkpoints], args.levels)
        lines += ["", f"chosen (lowest mean of RMSE and MAE relative to the scan-line fill): {chosen}"]
    print("\n".join(lines))
    if args.out is not None:
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / "heldout_lines.md").write_text("\n".join(lines) + "\n")
        (args.out / "heldout_lines.json").write_text(json.dumps(
            {"raw": str(args.raw), "split": args.split, "levels": args.levels, "chosen": chosen,
             "results": {str(k): v for k, v in results.items()}}, indent=1))
    if chosen is not None:
        print(f"CHOSEN {chosen}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
