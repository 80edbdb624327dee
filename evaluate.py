"""Evaluation: devkit metrics of a network (and the classical baselines: nearest fill, IP-Basic) over a loader, per
region (semi-dense GT, dense GT over the full frame, the top region without LiDAR; on held-out LiDAR also
its points in the camera's view and those the LiDAR sees through a nearer surface), their tables, the
saved predictions' file names, and the ``--evaluate`` job.
"""
from __future__ import annotations

import os
from argparse import Namespace
from collections import defaultdict
from pathlib import Path
from typing import Any, Iterable, Mapping

import torch

import helper
import options
from metrics import METRIC_KEYS, MetricAccumulator, as_devkit_scores, format_metrics_table
from wiring import (InputError, ReadErrors, amp_settings, build_dataset, check_keep_lidar, check_network_options,
                    load_model, make_loader, predict_batch, resolve_data_folder, wanted_cuda)

# ============================================================================ evaluation core

def top_region_mask(gt: torch.Tensor) -> torch.Tensor:
    """Rows above the topmost row with any semi-dense GT, per image (the region without LiDAR/GT).

    Args:
        gt: N x 1 x H x W semi-dense GT, metres (0 = none).
    Returns:
        N x 1 x H x W bool; all False for an image without GT.
    """
    n_batch, _, height, width = gt.shape
    has_row = (gt > 0).any(dim=3)[:, 0]  # N x H
    rows = torch.arange(height, device=gt.device).expand(n_batch, height)
    first = torch.where(has_row, rows, height).min(dim=1).values  # N
    first = torch.where(has_row.any(dim=1), first, 0)
    mask = rows < first[:, None]  # N x H
    return mask[:, None, :, None].expand(n_batch, 1, height, width)


def see_through_mask(sparse: torch.Tensor, heldout: torch.Tensor) -> torch.Tensor:
    """Held-out LiDAR points that the LiDAR sees through a nearer surface (KBNet's rule on the whole scan).

    The LiDAR sits apart from the camera, so near object edges it measures the background at pixels
    where the camera sees the object: such a point is farther than the nearest point of its 7 x 7
    window by more than 1.5 m. A completion that follows the image is scored metres off there.

    Args:
        sparse: N x 1 x H x W input LiDAR, metres (0 = none).
        heldout: N x 1 x H x W held-out LiDAR (the scored points), metres (0 = none).
    Returns:
        N x 1 x H x W bool, True at the held-out points flagged by the rule.
    """
    from criteria import remove_sparse_outliers
    scan = torch.where(heldout > 0, heldout, sparse)
    kept = remove_sparse_outliers(scan)  # its defaults are KBNet's: 7 x 7 window, 1.5 m
    return (heldout > 0) & (kept <= 0)


class EvaluationAccumulator:
    """Devkit metrics (mean of per-image values) of one predictor, against the semi-dense GT and,
    on the synthetic set, against the dense GT over the full frame and over the top region.

    The prediction is scored as the devkit scores it once saved as a PNG (``metrics.as_devkit_scores``:
    1/256 m steps, at most 255.996 m, missing pixels filled by the devkit's rule), so these numbers
    are the devkit's on the files ``--save-pred`` writes.

    A batch with "see_through" (N x 1 x H x W bool, ``see_through_mask`` of its held-out LiDAR "gt") also
    scores the held-out points in the camera's view ("in_view") and those seen through ("see_through") apart."""

    def __init__(self):
        self.parts = defaultdict(MetricAccumulator)

    def add(self, pred: torch.Tensor, batch: Mapping[str, Any]) -> None:
        """pred: N x 1 x H x W metres; batch: with "gt" and optionally "gt_dense", "see_through" (N x 1 x H x W)."""
        pred = as_devkit_scores(pred.detach().float().cpu())
        gt = batch["gt"].cpu() if "gt" in batch else None
        if gt is not None:
            self.parts["gt"].add(pred, gt)
            if "see_through" in batch:
                through = batch["see_through"]
                self.parts["in_view"].add(pred, gt, (gt > 0) & ~through)
                self.parts["see_through"].add(pred, gt, through)
        if "gt_dense" in batch:
            dense = batch["gt_dense"].cpu()
            self.parts["dense"].add(pred, dense)
            if gt is not None:
                self.parts["top"].add(pred, dense, top_region_mask(gt))

    def means(self) -> dict[str, dict]:
        return {name: acc.mean() for name, acc in self.parts.items()}


REGION_TITLES = {"gt": "semi-dense GT", "dense": "dense GT, full frame", "top": "dense GT, top region",
                 "in_view": "held-out LiDAR in view", "see_through": "held-out LiDAR seen through"}


def gt_title(gt_kind: str | None, holdout_fraction: float | None = None) -> str:
    """Table label of the "gt" region for a dataset's ``gt_kind`` (held-out LiDAR says which share)."""
    if gt_kind == "heldout_lidar":
        share = "" if holdout_fraction is None else f" ({100 * holdout_fraction:g} %)"
        return f"held-out LiDAR{share}"
    return REGION_TITLES["gt"]



BASELINES = ("nearest", "ip_basic", "scan_lines")  # scaffold.py's fills, under their table names
BASELINE_SCAFFOLDS = {"nearest": "nearest", "ip_basic": "ipbasic", "scan_lines": "lines"}


def baseline_fill(batch: Mapping[str, Any], name: str) -> torch.Tensor:
    """A classical fill of the input LiDAR ("nearest", "ip_basic" or "scan_lines", as the scaffolds):
    N x 1 x H x W metres (CPU)."""
    from scaffold import scaffold_fill
    return scaffold_fill(batch["d"].cpu(), BASELINE_SCAFFOLDS[name])



def prediction_file_names(dataset) -> dict[str, str]:
    """Sample name -> output PNG path relative to the prediction folder.

    depth_selection splits (val_selection_cropped, test_depth_completion_anonymous): the name of the
    input *image* file (KITTI's convention; for the test split image and velodyne_raw names agree).
    train/val splits: ``<drive>/<camera>/<frame>.png``.
    """
    names = {}
    for record in dataset.samples:
        if dataset.split in ("select", "test_completion"):
            names[record.name] = Path(record.rgb_path).name
        else:
            names[record.name] = f"{record.name}.png"
    return names


def evaluate_loader(net: torch.nn.Module, loader: Iterable, device: torch.device, *, amp_dtype=None,
                    channels_last: bool = False, baselines: bool = False, save_pred: Path | None = None,
                    file_names: Mapping[str, str] | None = None, with_metrics: bool = True,
                    progress: bool = False, split_see_through: bool = False,
                    keep_lidar: bool = False) -> dict[str, dict]:
    """Run ``net`` (eval mode) over ``loader``; optionally save the predictions as uint16 PNGs.

    ``keep_lidar``: the network's prediction takes the input LiDAR's depth at its pixels
    (``scaffold.keep_lidar_depths``); the classical fills are scored as they are and, with ``baselines``,
    IP-Basic with the LiDAR kept too ("ip_basic_kept": what the step alone gains).

    ``split_see_through``: the "gt" of the batches is held-out LiDAR; also score its points in view and
    seen through apart (``see_through_mask``, once per batch for every predictor).
    Returns:
        {"model": {region: metrics}, "nearest": {...}, "ip_basic": {...} (with ``baselines``)}; regions as
        REGION_TITLES.
    """
    from dataloaders.depth_io import write_depth_png
    from scaffold import keep_lidar_depths
    from tqdm import tqdm
    predictors = {"model": EvaluationAccumulator()}
    fills = BASELINES if baselines else ()
    predictors.update({name: EvaluationAccumulator() for name in fills})
    if baselines and keep_lidar:
        predictors["ip_basic_kept"] = EvaluationAccumulator()
    net.eval()
    for batch in tqdm(loader, desc="evaluate", disable=not progress, leave=False):
        pred = predict_batch(net, batch, device, amp_dtype, channels_last, keep_lidar=keep_lidar)
        if with_metrics:
            if split_see_through:
                batch = {**batch, "see_through": see_through_mask(batch["d"].cpu().float(), batch["gt"].cpu().float())}
            predictors["model"].add(pred, batch)
            for name in fills:
                fill = baseline_fill(batch, name)
                predictors[name].add(fill, batch)
                if name == "ip_basic" and keep_lidar:  # the same fill, with the LiDAR kept
                    predictors["ip_basic_kept"].add(keep_lidar_depths(fill, batch["d"].cpu().float()), batch)
        if save_pred is not None:
            for name, depth in zip(batch["name"], pred.cpu().numpy()):
                write_depth_png(save_pred / (file_names or {}).get(name, f"{name}.png"), depth[0], durable=False)
    if save_pred is not None:
        os.sync()  # once for all the PNGs (an fsync each cost 3-17 ms per frame, as much as a GPU's forward pass)
    return {name: acc.means() for name, acc in predictors.items()}


def results_table(results: Mapping[str, Mapping[str, dict]], markdown: bool = False,
                  titles: Mapping[str, str] | None = None) -> str:
    """Metrics table, one row per (predictor, region); ``titles`` overrides REGION_TITLES entries."""
    titles = {**REGION_TITLES, **(titles or {})}
    rows = [(f"{predictor} ({titles[region]})", metrics)
            for predictor, regions in results.items() for region, metrics in regions.items()
            if metrics.get("n_images")]
    if not rows:
        return "(no image with ground truth)"
    return format_metrics_table(rows, keys=list(METRIC_KEYS) + ["n_images"], markdown=markdown)


def flatten_results(regions: Mapping[str, dict]) -> dict[str, Any]:
    """{"gt": {...}, "dense": {...}} -> {"rmse": .., "dense_rmse": .., "top_rmse": ..} (CSV row)."""
    row = {}
    for region, metrics in regions.items():
        prefix = "" if region == "gt" else f"{region}_"
        row.update({prefix + key: metrics.get(key) for key in METRIC_KEYS + ("n_images",)})
    return row


# ============================================================================ --evaluate

def run_evaluate(args: Namespace, argv: list[str] | None) -> int:
    """Metrics of a checkpoint on --val (table + JSON + markdown), or a --test submission folder."""
    device = torch.device("cuda" if wanted_cuda(args) else "cpu")
    net, state = load_model(args.evaluate, device)
    explicit = options.explicit_options(argv)
    check_network_options(args, explicit, net.to_config(), "--evaluate", args.evaluate)
    check_keep_lidar(args, net.modality)
    try:
        args = _inherit_data_options(args, state.get("args", {}), explicit)
    except ValueError as exc:
        raise InputError(str(exc)) from None
    data_folder = resolve_data_folder(args)
    split = "test_completion" if args.test else ("select" if args.val == "select" else "val")
    dataset = build_dataset(args, split, net.modality, data_folder)
    loader = make_loader(dataset, args.batch_size, args, device)
    amp_dtype, _ = amp_settings(args.amp, device)
    out_dir = Path(args.eval_out) if args.eval_out else Path(args.evaluate).resolve().parent
    save_pred = args.save_pred
    if args.test and save_pred is None:
        save_pred = out_dir / "test_submission"
    for folder in (out_dir, save_pred):  # before the evaluation, not after it: a file there, a read-only folder
        if folder is not None:
            helper.check_writable(folder)
    try:
        size = evaluated_size(dataset)
    except (ValueError, OSError) as exc:  # the readers name the file
        raise InputError(f"{split} of {data_folder}: {exc}") from None
    kept = ", the LiDAR's depth kept at its pixels" if args.keep_lidar else ""
    print(f"evaluating {args.evaluate} on {split} of {data_folder} ({len(dataset)} samples, {size}{kept})", flush=True)
    results = evaluate_loader(net, ReadErrors(loader, f"{split} sample"), device, amp_dtype=amp_dtype,
                              channels_last=args.channels_last,
                              baselines=args.baselines and not args.test, save_pred=save_pred,
                              file_names=prediction_file_names(dataset), with_metrics=not args.test,
                              progress=not args.no_progress,
                              split_see_through=dataset.gt_kind == "heldout_lidar", keep_lidar=args.keep_lidar)
    if args.test:
        print(f"KITTI submission ({len(dataset)} uint16 PNGs): {save_pred}")
        return 0
    titles = {"gt": gt_title(dataset.gt_kind, getattr(dataset.config, "holdout_fraction", None))}
    print(f"devkit metrics on {split}, {size}:\n{results_table(results, titles=titles)}")
    record = {"checkpoint": str(args.evaluate), "split": split, "data_folder": str(data_folder),
              "data_layout": args.data_layout, "gt_kind": dataset.gt_kind, "n_samples": len(dataset),
              "image_size": size, "keep_lidar": args.keep_lidar, "results": results}
    stem = eval_file_stem(args.evaluate, split, args.keep_lidar)
    helper.write_json(out_dir / f"{stem}.json", record)
    helper.atomic_write_text(out_dir / f"{stem}.md", f"# {args.evaluate} on {split}, {size}{kept}\n\n"
                             f"{results_table(results, markdown=True, titles=titles)}\n")
    print(f"metrics written to {out_dir / stem}.json and .md")
    if save_pred is not None:
        print(f"predictions: {save_pred}")
    return 0


def eval_file_stem(checkpoint: str | Path, split: str, keep_lidar: bool = False) -> str:
    """Name of the metrics files of ``checkpoint`` on ``split``: ``eval_<checkpoint stem>_<split>``
    (e.g. eval_best_select; ``_keep_lidar`` appended with --keep-lidar), so that evaluating best.pth and
    last.pth, two checkpoints of one folder, or one with and without --keep-lidar never overwrites the other's."""
    return f"eval_{Path(checkpoint).stem}_{split}" + ("_keep_lidar" if keep_lidar else "")


def evaluated_size(dataset) -> str:
    """The image size the samples of ``dataset`` are scored at, for table titles: "H x W pixels"
    (``--crop``, else the loader's default crop, read from the first sample's input)."""
    crop = getattr(dataset.config, "crop_hw", None)
    if crop is None and len(dataset) and hasattr(dataset, "input_depth"):
        crop = dataset.input_depth(0).shape
    return "size unknown" if crop is None else f"{crop[0]} x {crop[1]} pixels"


DATA_PATH_OPTIONS = ("data_folder", "raw_folder", "cache_dir", "projection_cache")
DATA_VALUE_OPTIONS = ("data_layout", "drives", "val_fraction", "holdout_fraction", "static_translation", "crop",
                      "sparsify", "cameras", "seed")  # seed: it draws the points of --sparsify uniform:N


def _inherit_data_options(args: Namespace, saved: Mapping[str, Any], explicit: set[str]) -> Namespace:
    """Evaluate on the checkpoint's data (folder, layout, drives, val / held-out shares, --crop, --sparsify,
    --cameras, and, on the run's own data folder, its --val split, so that --evaluate and --final-eval score
    what val.csv scored) unless told otherwise.

    Raises ValueError (naming the option) when the result is inconsistent, e.g. --val select on raw drives.
    """
    merged = Namespace(**vars(args))
    for name in DATA_PATH_OPTIONS:
        if name not in explicit and saved.get(name) is not None:
            setattr(merged, name, Path(saved[name]))
    for name in DATA_VALUE_OPTIONS:
        if name not in explicit and name in saved:
            setattr(merged, name, saved[name])
    if "val" not in explicit:  # the run's split on the run's own data; the layout's default on other data
        own_data = not {"data_folder", "cache_dir"} & explicit  # the run's folder (or its embedded synthetic set)
        same_layout = saved.get("data_layout", "kitti") == merged.data_layout
        merged.val = saved["val"] if own_data and same_layout and saved.get("val") else \
            options.default_val(merged.data_layout)
    options.check_layout(merged)
    return merged


