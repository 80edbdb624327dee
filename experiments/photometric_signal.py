"""Does the photometric loss know the right depth on this data? A diagnostic for self-supervision.

    python experiments/photometric_signal.py [--samples 20] [main.py data options ...]
    python experiments/photometric_signal.py --data-folder RAW --data-layout kitti_raw --samples 20
    python experiments/photometric_signal.py --checkpoint A.pth --checkpoint B.pth --split val [data options ...]

For evenly spaced training samples of the data that ``main.py`` would train on (the same data
options: ``--data-folder``, ``--data-layout``, ``--drives``, ``--crop``, ``--near-window``, ...;
nearby frames and poses as in ``-m sparse+photo``), the nearby image is warped into the current
frame with the IP-Basic fill of the LiDAR multiplied by a scale (0.5 .. 4), with the dense GT where
the data has one (the synthetic world), and not at all. Printed per region (``lidar``: rows from
the top LiDAR row down; ``above``: the rows above it, where only the photometric term teaches a
network): the mean L1 photometric error (0..255) of each, on the pixels where the warp of every
depth is valid; how often each scale is the best; and the parallax (pixels the translation moves a
pixel at its fill depth beyond where it would be at infinity: only that part of the motion carries
depth). A second table scales the LiDAR depths themselves by 0.90 .. 1.12 and gives, per LiDAR
depth band, the scale the photometric error prefers at the LiDAR's own pixels: x1 means the two
agree; anything else is a bias a photometric term teaches inside the LiDAR's view (poses, calibration,
sensor timing); each band is also split by the auto-mask's test (``--photo-automask``) at the LiDAR
depth: the pixels the unwarped frame explains better, which the auto-mask leaves out, and the rest.
``--checkpoint CKPT`` (repeatable) adds a column per network: the error of the warp with its
prediction, which scores a model where no GT exists (above the LiDAR of a real drive); use
``--split val`` (frames it did not train on).

Reading it: if the error's minimum sits at scale 1, the photometric term agrees with the fill and has
nothing to add; a flat curve (parallax ~1 px) means it cannot tell depths apart; a minimum at
another scale says which way it pulls the network; a GT error well below the fill's says how much a
perfect depth would gain. Only static pairs and failed poses are skipped, as the loader marks them.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

SCALES = (0.5, 0.8, 1.0, 1.25, 2.0, 4.0)
REGIONS = ("lidar", "above")
FINE_SCALES = tuple(round(0.90 + 0.02 * i, 2) for i in range(12))  # 0.90 .. 1.12
DEPTH_BANDS_M = ((0.0, 10.0), (10.0, 20.0), (20.0, float("inf")))
# The LiDAR pixels split by monodepth2's auto-mask test at the LiDAR's own depth (--photo-automask): the
# unwarped nearby image explains the pixel better than the warp does (it looks static to the camera).
AUTOMASK_SPLIT = (", auto-mask keeps", ", auto-mask drops")


def region_rows(sparse: np.ndarray) -> dict[str, slice]:
    """Row ranges of the regions of an H x W sparse depth map (metres): lidar = from its top point down."""
    rows = np.nonzero((sparse > 0).any(axis=1))[0]
    top = int(rows.min()) if rows.size else sparse.shape[0]
    return {"lidar": slice(top, None), "above": slice(0, top)}


def sample_errors(sample: dict, scales: tuple[float, ...] = SCALES,
                  predictions: dict | None = None) -> dict[str, dict[str, float]]:
    """Photometric errors of one sample.

    Args:
        sample: a training sample of a photometric mode: "rgb", "rgb_near" 3 x H x W (0..255),
            "d" 1 x H x W metres, "pose" 4 x 4 T_{cur->near}, "K" 3 x 3, optionally "gt_dense".
        scales: factors applied to the fill.
        predictions: {name: 1 x 1 x H x W metres} networks' depths of this sample, scored as well.
    Returns:
        {region: {"x<scale>": error, "gt": error (if dense GT), name: error (each prediction),
        "nowarp": error, "parallax": px,
        "n_pixels": count}}; regions with no pixel valid for every warp are left out.
    """
    import torch

    from baselines import ip_basic_fill
    from inverse_warp import inverse_warp, parallax_px
    sparse = sample["d"][0].numpy()
    fill = torch.from_numpy(ip_basic_fill(sparse))[None, None]
    rgb, near = sample["rgb"][None].float(), sample["rgb_near"][None].float()
    pose, K = sample["pose"][None].float(), sample["K"][None].float()
    depths = {**{f"x{s:g}": fill * s for s in scales}, **(predictions or {})}
    if "gt_dense" in sample:  # every depth on the GT's pixels, so all rows score the same pixels
        gt = sample["gt_dense"][None].float()
        depths = {name: torch.where(gt > 0, d, torch.zeros_like(d)) for name, d in depths.items()}
        depths["gt"] = gt
    errors, valid = {}, torch.ones_like(fill, dtype=torch.bool)
    for name, depth in depths.items():
        warped, ok = inverse_warp(near, depth, pose, K)
        errors[name] = (warped - rgb).abs().mean(dim=1, keepdim=True)
        valid &= ok
    errors["nowarp"] = (near - rgb).abs().mean(dim=1, keepdim=True)
    parallax = parallax_px(fill, pose, K)
    out = {}
    for region, rows in region_rows(sparse).items():
        mask = valid[..., rows, :]
        if not bool(mask.any()):
            continue
        stats = {name: float(e[..., rows, :][mask].mean()) for name, e in errors.items()}
        stats["parallax"] = float(parallax[..., rows, :][mask].median())
        stats["n_pixels"] = int(mask.sum())
        out[region] = stats
    return out


def band_name(band: tuple[float, float]) -> str:
    low, high = band
    return f"< {high:g} m" if low == 0 else (f">= {low:g} m" if high == float("inf") else f"{low:g}-{high:g} m")


def lidar_scale_curves(sample: dict, scales: tuple[float, ...] = FINE_SCALES,
                       bands: tuple[tuple[float, float], ...] = DEPTH_BANDS_M) -> dict[str, tuple[np.ndarray, int]]:
    """Photometric error at the LiDAR's own pixels when every LiDAR depth is multiplied by a scale.

    Finer than the fill's scales: it asks whether the photometric optimum and the LiDAR agree to a per
    cent, which decides whether a photometric term can pull a network away from the LiDAR inside its
    view. Only the LiDAR pixels are warped (no fill between them), and only pixels whose warp is valid
    at every scale count.

    Args:
        sample: as ``sample_errors``.
    Returns:
        {band name: (len(scales) float64 sums of the per-pixel L1 error (0..255), n_points)} per LiDAR
        depth band (metres), and per band + ``AUTOMASK_SPLIT`` suffix the same over the points the
        auto-mask keeps / drops (unwarped error below the warp's at x1); an empty entry is left out.
    """
    import torch

    from inverse_warp import inverse_warp
    sparse = sample["d"][None].float()
    rgb, near = sample["rgb"][None].float(), sample["rgb_near"][None].float()
    pose, K = sample["pose"][None].float(), sample["K"][None].float()
    errors, valid = [], sparse > 0
    for scale in scales:
        warped, ok = inverse_warp(near, sparse * scale, pose, K)
        errors.append((warped - rgb).abs().mean(dim=1, keepdim=True))
        valid &= ok
    errors = torch.cat(errors, dim=1)[0].double()  # S x H x W
    depth, valid = sparse[0, 0], valid[0, 0]
    static = (near - rgb).abs().mean(dim=1)[0].double() < errors[scales.index(1.0)]
    out = {}
    for band in bands:
        in_band = valid & (depth >= band[0]) & (depth < band[1])
        for suffix, points in (("", in_band), (AUTOMASK_SPLIT[0], in_band & ~static),
                               (AUTOMASK_SPLIT[1], in_band & static)):
            if bool(points.any()):
                out[band_name(band) + suffix] = (errors[:, points].sum(dim=1).numpy(), int(points.sum()))
    return out


def parabola_minimum(scales: tuple[float, ...], curve: np.ndarray) -> float:
    """The scale minimising ``curve`` (evenly spaced ``scales``), refined by a parabola through the
    lowest sample and its neighbours; an end sample is returned as is (the minimum may lie beyond)."""
    j = int(np.argmin(curve))
    if j == 0 or j == len(curve) - 1:
        return float(scales[j])
    a, b, c = curve[j - 1], curve[j], curve[j + 1]
    step = scales[j + 1] - scales[j]
    denominator = a - 2 * b + c
    return float(scales[j] + (0.5 * (a - c) / denominator * step if denominator > 0 else 0.0))


def summarise_lidar_scales(per_sample: list[dict], scales: tuple[float, ...] = FINE_SCALES) -> str:
    """Table of the pooled photometric optimum at the LiDAR's pixels per depth band."""
    ones = scales.index(1.0)
    lines = ["| LiDAR depth | points | optimum scale | error at x1 | error at the optimum's sample |",
             "| --- | --- | --- | --- | --- |"]
    names = [band_name(band) + suffix for band in DEPTH_BANDS_M for suffix in ("", *AUTOMASK_SPLIT)]
    for name in names:
        rows = [s[name] for s in per_sample if name in s]
        if not rows:
            continue
        n_points = sum(n for _, n in rows)
        curve = sum(total for total, _ in rows) / n_points
        lines.append(f"| {name} | {n_points} | x{parabola_minimum(scales, curve):.3f} | {curve[ones]:.3f} | "
                     f"{curve.min():.3f} |")
    return "\n".join(lines)


def summarise(per_sample: list[dict], scales: tuple[float, ...] = SCALES, models: tuple[str, ...] = ()) -> str:
    """The printed table: mean errors per region, how often each scale wins, median parallax."""
    names = [f"x{s:g}" for s in scales]
    has_gt = any("gt" in r for s in per_sample for r in s.values())
    header = ["region", "pairs"] + [f"fill {n}" for n in names] + (["GT"] if has_gt else []) + list(models) + \
        ["no warp", "best scale (pairs)", "parallax px (median)"]
    lines = ["| " + " | ".join(header) + " |", "|" + " --- |" * len(header)]
    for region in REGIONS:
        rows = [s[region] for s in per_sample if region in s]
        if not rows:
            continue
        means = [np.mean([r[n] for r in rows]) for n in names]
        best = [scales[int(np.argmin([r[n] for n in names]))] for r in rows]
        wins = ", ".join(f"x{s:g}: {best.count(s)}" for s in scales if best.count(s))
        cells = [region, str(len(rows))] + [f"{m:.2f}" for m in means]
        if has_gt:
            cells.append(f"{np.mean([r['gt'] for r in rows if 'gt' in r]):.2f}")
        cells += [f"{np.mean([r[m] for r in rows]):.2f}" for m in models]
        cells += [f"{np.mean([r['nowarp'] for r in rows]):.2f}", wins, f"{np.median([r['parallax'] for r in rows]):.1f}"]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def model_names(paths: list[Path]) -> dict[str, Path]:
    """Column names of the checkpoints: the file stem, or folder/stem where stems repeat (runs' best.pth)."""
    stems = [path.stem for path in paths]
    names = {(path.stem if stems.count(path.stem) == 1 else f"{path.parent.name}/{path.stem}"): path for path in paths}
    if len(names) < len(paths):
        raise ValueError("--checkpoint: the same checkpoint twice")
    return names


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                     epilog="Other options are main.py's data options.")
    parser.add_argument("--samples", type=int, default=20, help="samples to measure (evenly spaced)")
    parser.add_argument("--split", choices=("train", "val"), default="train",
                        help="val: the frames a model did not train on (raw / folder layouts: the val block)")
    parser.add_argument("--checkpoint", type=Path, action="append", default=[],
                        help="also score the warp with this network's prediction (repeatable)")
    args, data_argv = parser.parse_known_args(argv)
    if args.samples < 1:
        parser.error(f"--samples {args.samples}: must be >= 1")
    for path in args.checkpoint:
        if not path.is_file():
            parser.error(f"--checkpoint {path}: no such file")
    import torch
    from torch.utils.data import default_collate

    import options
    from wiring import InputError, build_dataset, load_model, predict_batch, resolve_data_folder
    torch.set_num_threads(1)
    try:
        run_args = options.parse_args(["-m", "sparse+photo", "--no-hflip", "--jitter", "0", "-w", "0", *data_argv])
        dataset = build_dataset(run_args, args.split, "rgbd", resolve_data_folder(run_args), with_near=True)
        if len(dataset) == 0:
            raise InputError(f"the {args.split} split of the data is empty")
        models = {name: load_model(path, torch.device("cpu"))[0] for name, path in model_names(args.checkpoint).items()}
    except (ValueError, InputError) as exc:
        print(f"photometric_signal.py: error: {exc}", file=sys.stderr)
        return 2
    indices = np.unique(np.linspace(0, len(dataset) - 1, min(args.samples, len(dataset))).round().astype(int))
    per_sample, at_lidar, skipped = [], [], 0
    for index in indices:
        sample = dataset[int(index)]
        if not bool(sample["pose_valid"]) or bool(sample.get("pose_static", False)):
            skipped += 1
            continue
        batch = default_collate([sample])
        predictions = {name: predict_batch(net, batch, torch.device("cpu")) for name, net in models.items()}
        per_sample.append(sample_errors(sample, predictions=predictions))
        at_lidar.append(lidar_scale_curves(sample))
    print(f"{len(per_sample)} pairs measured, {skipped} static or failed poses skipped "
          f"({len(dataset)} {args.split} samples); photometric L1 error, 0..255, lower = better")
    if per_sample:
        print(summarise(per_sample, models=tuple(models)))
        print(f"\nAt the LiDAR's own pixels, every LiDAR depth x {FINE_SCALES[0]:g} .. {FINE_SCALES[-1]:g} "
              "(optimum: parabola through the lowest three; x1 = the photometric term agrees with the LiDAR):")
        print(summarise_lidar_scales(at_lidar))
    return 0


if __name__ == "__main__":
    sys.exit(main())
