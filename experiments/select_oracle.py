"""How much a per-pixel choice among nearby LiDAR depths could gain over IP-Basic (an upper bound).

    .venv/bin/python experiments/select_oracle.py         # ../shared/realdata/kitti_dc_gt, both splits
    .venv/bin/python experiments/select_oracle.py --data-folder D --splits full --out docs/results/real

For every frame with semi-dense GT of a folder in the official KITTI depth-completion layout, three
predictions are scored with the devkit metrics (RMSE / MAE in mm, means over frames):

- ``ip_basic``: the scaffold (IP-Basic fast, extrapolated, Gaussian blur);
- ``oracle_select``: per pixel, the candidate of the select head (``scaffold.local_candidates``: the
  fill and the farthest / nearest LiDAR depth of 5, 9 and 15 px windows) closest to the GT;
- ``oracle_5px``: the same over the fill and the 5 px pair only.

An oracle sees the GT: it bounds what ``--scaffold-head select`` could reach with a perfect choice,
it is not a method. The gap between the bound and what a trained network reaches says whether the
candidates or the learning of the choice is what limits it (docs/scaffold.md).
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "scripts"))

PREDICTORS = ("ip_basic", "oracle_select", "oracle_5px")


def oracle_pick(candidates, gt):
    """Per pixel, the candidate closest to the GT.

    Args:
        candidates: N x K x H x W metres.
        gt: N x 1 x H x W metres (0 = no GT; there the first candidate is kept).
    Returns:
        N x 1 x H x W metres.
    """
    import torch
    nearest = (candidates - gt).abs().argmin(dim=1, keepdim=True)
    return candidates.gather(1, torch.where(gt > 0, nearest, torch.zeros_like(nearest)))


def score_split(data_folder: Path, val: str) -> dict[str, dict]:
    """{predictor: devkit means} over the frames of ``val`` ("full" / "select")."""
    import options
    from evaluate_real import SPLITS
    from metrics import MetricAccumulator
    from scaffold import local_candidates, scaffold_fill
    from wiring import InputError, build_dataset, one_line
    args = options.parse_args(["--data-folder", str(data_folder), "--val", val, "-i", "d", "-w", "0"])
    dataset = build_dataset(args, SPLITS[val], "d", data_folder)
    accumulators = {name: MetricAccumulator() for name in PREDICTORS}
    for index in range(len(dataset)):
        try:
            sample = dataset[index]
        except (ValueError, OSError) as exc:  # the readers name the file
            raise InputError(f"{SPLITS[val]} sample: {one_line(exc)}") from None
        sparse, gt = sample["d"][None].float(), sample["gt"][None].float()
        fill = scaffold_fill(sparse, "ipbasic")
        candidates = local_candidates(sparse, fill)
        predictions = {"ip_basic": fill, "oracle_select": oracle_pick(candidates, gt),
                       "oracle_5px": oracle_pick(candidates[:, :3], gt)}
        for name, pred in predictions.items():
            accumulators[name].add(pred[0], gt[0])
    return {name: accumulator.mean() for name, accumulator in accumulators.items()}


def main(argv: list[str] | None = None) -> int:
    from evaluate_real import add_frame_options, parse_frame_args, table
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    add_frame_options(parser, "select_oracle")
    args = parse_frame_args(parser, argv)
    import torch
    torch.set_num_threads(args.threads)
    from wiring import InputError
    try:
        results = {val: score_split(args.data_folder, val) for val in args.splits}
    except InputError as exc:
        parser.error(str(exc))
    text = table(results, keys=("rmse", "mae"))
    print(text)
    if args.out is not None:
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / "select_oracle.md").write_text(text + "\n")
        (args.out / "select_oracle.json").write_text(json.dumps(results, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
