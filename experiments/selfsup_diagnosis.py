"""Where a network's error against the semi-dense GT lies: at the input LiDAR's own pixels or between them.

    python experiments/selfsup_diagnosis.py --checkpoint RUN_A/last.pth --checkpoint RUN_B/last.pth [main.py data options]

A network trained with the sparse-depth term sees the LiDAR points it is scored on, so it can satisfy that term
by passing its input through at those pixels while the depth between them stays what the photometric and
smoothness terms make of it. This script tells the two apart on the validation frames (whole frame): per
checkpoint and for the nearest-neighbour fill, RMSE / MAE (mm) against the semi-dense GT at the pixels that
hold an input LiDAR point and at the GT pixels that do not, and the mean absolute second derivative of the
prediction (the smoothness term's quantity, m / px^2) over the rows the LiDAR covers.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def error_parts(pred, gt, sparse) -> dict[str, float]:
    """Sums for RMSE / MAE at the input points and off them, and the prediction's second derivative.

    Args:
        pred, gt, sparse: N x 1 x H x W metres (0 = no GT / no LiDAR point).
    Returns:
        {"at_sq", "at_abs", "at_n", "off_sq", "off_abs", "off_n", "d2_sum", "d2_n"} (metres, counts).
    """
    import torch
    out = {}
    for name, mask in (("at", (gt > 0) & (sparse > 0)), ("off", (gt > 0) & (sparse <= 0))):
        diff = (pred - gt)[mask]
        out.update({f"{name}_sq": float((diff ** 2).sum()), f"{name}_abs": float(diff.abs().sum()),
                    f"{name}_n": int(mask.sum())})
    rows = torch.nonzero((sparse > 0).any(dim=3).any(dim=0).any(dim=0)).flatten()
    band = pred[..., int(rows.min()):int(rows.max()) + 1, :] if len(rows) else pred[..., :0, :]
    d2x = (band[..., :, 2:] - 2 * band[..., :, 1:-1] + band[..., :, :-2]).abs()
    d2y = (band[..., 2:, :] - 2 * band[..., 1:-1, :] + band[..., :-2, :]).abs()
    out.update({"d2_sum": float(d2x.sum() + d2y.sum()), "d2_n": d2x.numel() + d2y.numel()})
    return out


def summary_row(name: str, totals: dict[str, float]) -> str:
    def rmse_mae(part):
        n = max(totals[f"{part}_n"], 1)
        return f"{1000 * (totals[f'{part}_sq'] / n) ** 0.5:.0f} / {1000 * totals[f'{part}_abs'] / n:.0f}"
    d2 = totals["d2_sum"] / max(totals["d2_n"], 1)
    return f"| {name} | {rmse_mae('at')} | {rmse_mae('off')} | {d2:.3f} |"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], epilog="Other options are main.py's "
                                     "data options (--data-folder, --cache-dir, --max-val-samples, --crop ...).")
    parser.add_argument("--checkpoint", type=Path, action="append", default=[], required=True,
                        help="a network to measure (repeatable)")
    args, data_argv = parser.parse_known_args(argv)
    for path in args.checkpoint:
        if not path.is_file():
            parser.error(f"--checkpoint {path}: no such file")
    import torch
    from torch.utils.data import DataLoader

    import options
    from evaluate import baseline_fill
    from wiring import InputError, build_dataset, load_model, predict_batch, resolve_data_folder
    torch.set_num_threads(1)
    try:
        run_args = options.parse_args(["-w", "0", "--crop", "0", "0", *data_argv])
        dataset = build_dataset(run_args, "select", "rgbd", resolve_data_folder(run_args), with_near=False)
        if len(dataset) == 0:
            raise InputError("the validation selection of the data is empty")
        models = {str(path): load_model(path, torch.device("cpu"))[0] for path in args.checkpoint}
    except (ValueError, InputError) as exc:
        print(f"selfsup_diagnosis.py: error: {exc}", file=sys.stderr)
        return 2
    totals: dict[str, dict[str, float]] = {}
    for batch in DataLoader(dataset, batch_size=4):
        preds = {"nearest-neighbour fill": baseline_fill(batch, "nearest")}
        preds.update({name: predict_batch(net, batch, torch.device("cpu")) for name, net in models.items()})
        for name, pred in preds.items():
            parts = error_parts(pred, batch["gt"], batch["d"])
            totals[name] = {k: totals.get(name, {}).get(k, 0) + v for k, v in parts.items()}
    print(f"{len(dataset)} validation frames, whole frame; RMSE / MAE in mm against the semi-dense GT")
    print("| prediction | at the input LiDAR's pixels | at GT pixels without an input point | "
          "mean abs 2nd derivative, LiDAR rows (m / px^2) |")
    print("| --- | ---: | ---: | ---: |")
    for name, total in totals.items():
        print(summary_row(name, total))
    return 0


if __name__ == "__main__":
    sys.exit(main())
