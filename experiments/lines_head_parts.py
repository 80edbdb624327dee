"""What each part of a select / lines head does to the fill it refines, on frames with GT.

    python experiments/lines_head_parts.py CHECKPOINT [CHECKPOINT ...] --data-folder KITTI_LAYOUT
        [--split val|select] [--sparsify beams:16 ...]

For each checkpoint (``--scaffold-head select`` or ``lines``) and input density, RMSE / MAE (mm, semi-dense GT) of
the fill alone, of the gated blend of the candidates without the log-depth residual, and of the whole output
(blend x exp(r)), with the mean gate and the mean |r|. Why: a head that is worse than its fill is either
choosing wrong candidates (the blend is worse) or adding a depth noise through r (only the whole output is);
docs/sparse_lidar.md has the figures of the density-robust checkpoint.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from scaffold import select_depth  # noqa: E402
from wiring import InputError, load_model  # noqa: E402


@torch.no_grad()
def head_parts(net, batch) -> dict[str, torch.Tensor]:
    """{"fill", "blend", "output"}: N x 1 x H x W metres, and "gate", "residual": N x 1 x H x W, of one batch."""
    scaffold = net.fill(batch)
    candidates = net.candidates(batch, scaffold)
    raw = net.raw_output(batch, scaffold, candidates).float()
    base = net.base(scaffold)
    floor = net.min_depth
    return {"fill": base.clamp(min=floor),
            "blend": select_depth(base, candidates, raw, residual=False).clamp(min=floor),
            "output": net.scale_output(raw, scaffold, candidates),  # = net(batch), without running it again
            "gate": raw[:, 1:2].clamp(0.0, 1.0), "residual": raw[:, :1]}


def score_parts(net, dataset) -> dict[str, float]:
    """RMSE / MAE (mm) of each part over the frames of ``dataset`` at the GT pixels, mean gate and |r|."""
    from torch.utils.data import default_collate
    sums: dict[str, list[float]] = {}
    for index in range(len(dataset)):
        batch = default_collate([dataset[index]])
        parts = head_parts(net, batch)
        gt, mask = batch["gt"], batch["gt"] > 0
        for name in ("fill", "blend", "output"):
            error = (parts[name][mask] - gt[mask]) * 1000.0
            total = sums.setdefault(name, [0.0, 0.0, 0.0])
            total[0] += float((error ** 2).sum()); total[1] += float(error.abs().sum()); total[2] += int(mask.sum())
        for name in ("gate", "residual"):
            total = sums.setdefault(name, [0.0, 0.0])
            total[0] += float(parts[name].abs().mean()); total[1] += 1
    out = {}
    for name in ("fill", "blend", "output"):
        se, ae, count = sums[name]
        out[f"{name}_rmse"], out[f"{name}_mae"] = float(np.sqrt(se / count)), ae / count
    out["gate"], out["abs_r"] = (sums[name][0] / sums[name][1] for name in ("gate", "residual"))
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("checkpoints", type=Path, nargs="+")
    parser.add_argument("--data-folder", type=Path, required=True, help="KITTI depth-completion layout with GT")
    parser.add_argument("--split", default="val", choices=("val", "select"))
    parser.add_argument("--sparsify", nargs="+", default=["beams:16", "beams:32", "none"],
                        help="input densities (dataloaders/sparsify.py specs; none = as recorded)")
    args = parser.parse_args(argv)
    from dataloaders.kitti_loader import KittiDepth, LoaderConfig
    if not args.data_folder.is_dir():
        print(f"lines_head_parts.py: --data-folder {args.data_folder} is not a folder", file=sys.stderr)
        return 2
    try:
        loaded = [(path, load_model(path, torch.device("cpu"))[0]) for path in args.checkpoints]
    except InputError as exc:
        print(f"lines_head_parts.py: {exc}", file=sys.stderr)
        return 2
    plain = [path for path, net in loaded if not net.select]
    if plain:
        print(f"lines_head_parts.py: {plain[0]} has no select or lines head", file=sys.stderr)
        return 2
    names = [path.name for path in args.checkpoints]
    nets = {(path.name if names.count(path.name) == 1 else str(path)): net for path, net in loaded}
    print("| checkpoint | input | fill | blend (no r) | output | mean gate | mean abs r |")
    print("| --- | --- | ---: | ---: | ---: | ---: | ---: |")
    for spec in args.sparsify:
        dataset = KittiDepth(args.data_folder, args.split,
                             LoaderConfig(modality="rgbd", sparsify=None if spec == "none" else spec, hflip=False,
                                          jitter=0.0))
        for name, net in nets.items():
            s = score_parts(net, dataset)
            print(f"| {name} | {spec} | {s['fill_rmse']:.0f} / {s['fill_mae']:.0f} | {s['blend_rmse']:.0f} / "
                  f"{s['blend_mae']:.0f} | {s['output_rmse']:.0f} / {s['output_mae']:.0f} | {s['gate']:.3f} | "
                  f"{s['abs_r']:.4f} |", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
