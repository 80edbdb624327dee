"""Train, evaluate and apply the sparse-to-dense depth completion network.

    python main.py -m sparse+photo -i rgbd -l 18            # train (embedded synthetic set)
    python main.py --evaluate results/RUN/best.pth          # devkit metrics
    python main.py --predict results/RUN/best.pth --rgb img.png --sparse lidar.png --intrinsics K.txt --out out/
    torchrun --nproc_per_node=2 main.py ...                 # DistributedDataParallel

Training call chain: ``Trainer.train -> run_epoch -> process_batch -> compute_losses -> log_step``.

Resuming (``--resume RUN/last.pth``) continues in the checkpoint's run folder with the
checkpoint's options (options given on the command line override them). A run stopped by
Ctrl-C (or SIGTERM) mid-epoch saves ``last.pth`` at the next step boundary; resuming it continues
the *same* epoch with exactly the samples that epoch had not yet seen (the sampling order is a
function of --seed and the epoch). The epoch's train.csv row then averages the resumed part only.
A run killed outright (SIGKILL, power loss) resumes from its last ``last.pth`` (written at each
epoch end, and every --save-every-steps steps); rows logged after that checkpoint are dropped
from the CSV logs, so no epoch appears twice.
"""
from __future__ import annotations

import math
import os
import sys
import time
import warnings
from argparse import Namespace
from collections import defaultdict
from pathlib import Path
from typing import Any, Iterable, Mapping

import numpy as np
import torch
import torch.distributed as dist
from torch.utils.data import DataLoader, default_collate

import helper
import options
from metrics import METRIC_KEYS, MetricAccumulator, format_metrics_table, is_better
from model import DepthCompletionNet, count_parameters, required_keys

IMAGE_KEYS = ("rgb", "g", "rgb_near")  # 4-D image tensors (channels-last candidates)


class InputError(Exception):
    """A problem with the user's input (file, option): reported as one line, no traceback."""


# ============================================================================ setup helpers

def seed_everything(seed: int) -> None:
    """Seed torch, numpy and Python ``random``."""
    import random
    random.seed(seed)
    np.random.seed(seed % 2 ** 32)
    torch.manual_seed(seed)


def amp_settings(choice: str | None, device: torch.device) -> tuple[torch.dtype | None, bool]:
    """(autocast dtype or None, use a GradScaler) for --amp on ``device``."""
    if choice is None:
        return None, False
    if device.type == "cpu":
        if choice == "fp16":
            raise InputError("--amp fp16 needs CUDA; on the CPU use --amp (bf16)")
        return torch.bfloat16, False
    if choice == "auto":
        choice = "bf16" if torch.cuda.is_bf16_supported() else "fp16"
    return (torch.bfloat16, False) if choice == "bf16" else (torch.float16, True)


def autocast(device: torch.device, dtype: torch.dtype | None):
    """Autocast context for ``dtype`` (a disabled one when None)."""
    return torch.autocast(device_type=device.type, dtype=dtype or torch.float32, enabled=dtype is not None)


def resolve_data_folder(args: Namespace, ctx: helper.DistContext | None = None) -> Path:
    """--data-folder, or the embedded synthetic KITTI set (generated once into --cache-dir; kitti layout only)."""
    if args.data_folder is not None:
        if not Path(args.data_folder).is_dir():
            raise InputError(f"--data-folder {args.data_folder} is not a folder")
        return Path(args.data_folder)
    if args.data_layout != "kitti":
        raise InputError(f"--data-layout {args.data_layout} needs --data-folder (the embedded synthetic set "
                         "is in the kitti layout)")
    from dataloaders.synthetic_kitti import ensure_synthetic_dataset
    main_process = ctx is None or ctx.is_main
    if main_process:
        print(f"no --data-folder: using the embedded synthetic KITTI set in {args.cache_dir} "
              "(generated on first use)", flush=True)
        root = ensure_synthetic_dataset(args.cache_dir)
    if ctx is not None:
        helper.barrier(ctx)  # the other processes reuse what rank 0 generated
    if not main_process:
        root = ensure_synthetic_dataset(args.cache_dir)
    return Path(root)


def pose_cache_dir(args: Namespace, data_folder: Path) -> Path | None:
    """Persistent PnP pose cache: --pose-cache, DATA/pose_cache if writable, else under --result-dir."""
    if args.no_pose_cache:
        return None
    if args.pose_cache is not None:
        return Path(args.pose_cache)
    return _writable_cache_dir(data_folder, "pose_cache", Path(args.result_dir))


def projection_cache_dir(args: Namespace, data_folder: Path) -> Path:
    """Projected Velodyne scans (kitti_raw): --projection-cache, DATA/velodyne_projected if writable,
    else under --result-dir."""
    if args.projection_cache is not None:
        return Path(args.projection_cache)
    return _writable_cache_dir(data_folder, "velodyne_projected", Path(args.result_dir))


def _writable_cache_dir(data_folder: Path, name: str, result_dir: Path) -> Path:
    """DATA/name if the data folder is writable, else RESULT_DIR/name/<data folder path as one tag>."""
    if os.access(data_folder, os.W_OK):
        return data_folder / name
    tag = "".join(c if c.isalnum() or c in "-_." else "_" for c in str(data_folder.resolve()).strip("/"))
    return result_dir / name / tag


def loader_config(args: Namespace, split: str, modality: str, data_folder: Path):
    """Loader options of ``split`` from the command line: a LoaderConfig (--data-layout kitti; splits
    'train', 'val', 'select', 'test_completion') or a SequenceConfig (kitti_raw / folder; 'train', 'val',
    whose ``gt`` is the held-out LiDAR points)."""
    from dataloaders.kitti_loader import LoaderConfig
    train = split == "train"
    photo = train and args.train_mode.endswith("photo")
    values = dict(modality=modality, raw_root=None if args.raw_folder is None else str(args.raw_folder),
                  hflip=not args.no_hflip, jitter=args.jitter, with_near=photo, near_window=args.near_window,
                  n_near=2 if args.photo_min_reproj else 1, static_translation_m=args.static_translation,
                  pose_method=args.pose_method, seed=args.seed,
                  pose_cache_dir=pose_cache_dir(args, data_folder) if photo else None,
                  require_gt=(args.train_mode.startswith("dense") if train else split != "test_completion"),
                  max_samples=args.max_train_samples if train else args.max_val_samples,
                  sparsify=args.sparsify,
                  crop_hw=tuple(args.crop) if args.crop and split != "test_completion" else None)
    if args.cameras:
        values["cameras"] = tuple(args.cameras)
    if args.data_layout == "kitti":
        return LoaderConfig(**values)
    from dataloaders.raw_loader import SequenceConfig
    if train and values["require_gt"]:
        raise InputError(f"--train-mode {args.train_mode} needs semi-dense ground truth, which "
                         f"--data-layout {args.data_layout} does not have: use sparse, photo or sparse+photo")
    proj_dir = projection_cache_dir(args, data_folder) if args.data_layout == "kitti_raw" else None
    return SequenceConfig(**values, drives=None if args.drives is None else tuple(args.drives),
                          val_fraction=args.val_fraction, holdout_fraction=args.holdout_fraction,
                          projection_cache_dir=None if proj_dir is None else str(proj_dir))


def build_dataset(args: Namespace, split: str, modality: str, data_folder: Path):
    """The dataset of ``split`` in --data-layout under ``data_folder`` (dataloaders.factory)."""
    from dataloaders.factory import LAYOUT_SPLITS, build_dataset as build_layout_dataset
    if split not in LAYOUT_SPLITS[args.data_layout]:
        raise InputError(f"split {split!r} exists only in --data-layout kitti; --data-layout {args.data_layout} "
                         f"has {', '.join(LAYOUT_SPLITS[args.data_layout])}")
    config = loader_config(args, split, modality, data_folder)
    try:
        return build_layout_dataset(args.data_layout, data_folder, split, config)
    except (FileNotFoundError, PermissionError) as exc:
        raise InputError(f"--data-folder {data_folder} (--data-layout {args.data_layout}): {exc}") from None


def model_kwargs(args: Namespace, train_set=None) -> dict[str, Any]:
    """DepthCompletionNet constructor arguments from the options; ``--init-depth auto`` is resolved
    from ``train_set`` (``auto_init_depth``), which it then needs."""
    init_depth = getattr(args, "init_depth", 0.0)
    if init_depth == "auto":
        if train_set is None:
            raise ValueError("--init-depth auto must be resolved from the training set (pass train_set)")
        init_depth = auto_init_depth(train_set)
    width, depth_fraction = args.width, 0.25
    if args.split is not None:
        n_depth, n_image = args.split
        depth_fraction = n_depth / (n_depth + n_image)
        width = width if width is not None else n_depth + n_image
    return dict(modality=args.input, layers=args.layers, width=width, depth_fraction=depth_fraction,
                skip=not args.no_skip, pairs=args.pairs, maxpool=args.maxpool, dropout=args.dropout,
                activation=args.activation, min_depth=args.min_depth, init_depth=float(init_depth))


def auto_init_depth(dataset, n_samples: int = 16) -> float:
    """Median depth (metres) of the valid input LiDAR ("d", else "gt") of ``n_samples`` training
    samples evenly spaced over ``dataset`` (deterministic, so every DDP process agrees)."""
    n_total = len(dataset)
    if n_total == 0:
        raise InputError("--init-depth auto: the training set is empty")
    n_used = min(n_samples, n_total)
    indices = sorted({round(i * (n_total - 1) / max(1, n_used - 1)) for i in range(n_used)})
    read_depth = getattr(dataset, "input_depth", None)  # FrameDataset: no nearby frames, no PnP
    values = []
    for index in indices:
        if read_depth is not None:
            depth = read_depth(index)
        else:
            sample = dataset[index]
            depth = sample.get("d", sample.get("gt"))
            if depth is None:
                raise InputError("--init-depth auto needs sparse depth (input d) or ground truth in the samples")
        depth = torch.as_tensor(depth)
        values.append(depth[depth > 0].float())
    valid = torch.cat(values)
    if valid.numel() == 0:
        raise InputError(f"--init-depth auto: no valid depth in training samples {indices}")
    return float(valid.median())


def build_criterion(args: Namespace):
    from criteria import DepthCompletionLoss
    extra = {} if args.photo_scales is None else {"photo_scales": tuple(args.photo_scales)}
    return DepthCompletionLoss(args.train_mode, criterion=args.criterion, w_photo=args.w_photo,
                               w_smooth=args.w_smooth, photo_ssim=args.photo_ssim,
                               photo_min_reproj=args.photo_min_reproj, photo_automask=args.photo_automask,
                               smooth=args.smooth, sparse_outlier_removal=args.sparse_outlier_removal, **extra)


def to_device(batch: Mapping[str, Any], device: torch.device, channels_last: bool = False,
              non_blocking: bool = False) -> dict[str, Any]:
    """Tensors of ``batch`` on ``device`` (image tensors channels-last when asked); other values as is."""
    out = {}
    for key, value in batch.items():
        if isinstance(value, torch.Tensor):
            value = value.to(device, non_blocking=non_blocking)
            if channels_last and value.dim() == 4 and key in IMAGE_KEYS + ("d",):
                value = value.contiguous(memory_format=torch.channels_last)
        out[key] = value
    return out


def model_inputs(batch: Mapping[str, Any], modality: str) -> dict[str, torch.Tensor]:
    """Only the tensors the network reads (keeps DDP / compile away from names, poses, ...)."""
    return {key: batch[key] for key in required_keys(modality)}


def drop_input_points(batch: Mapping[str, Any], fraction: float) -> dict[str, Any]:
    """A shallow copy of ``batch`` whose "d" (N x 1 x H x W metres) has each valid point zeroed with
    probability ``fraction``; the caller keeps the original batch as the loss target."""
    depth = batch["d"]
    keep = torch.rand(depth.shape, device=depth.device) >= fraction
    return {**batch, "d": torch.where(keep, depth, torch.zeros_like(depth))}


def load_model(path: Path, device: torch.device) -> tuple[DepthCompletionNet, dict[str, Any]]:
    """Network of a checkpoint (eval mode, on ``device``) and the checkpoint dict."""
    try:
        state = helper.load_checkpoint(path)
    except (FileNotFoundError, ValueError) as exc:
        raise InputError(str(exc)) from None
    if "model_config" not in state or "model" not in state:
        raise InputError(f"checkpoint {path} holds no network (model_config / model missing)")
    net = DepthCompletionNet.from_config(state["model_config"])
    net.load_state_dict(state["model"])
    return net.to(device).eval(), state


def make_loader(dataset, batch_size: int, args: Namespace, device: torch.device, sampler=None,
                shuffle: bool = False) -> DataLoader:
    workers = args.workers
    return DataLoader(dataset, batch_size=batch_size, sampler=sampler, shuffle=shuffle if sampler is None else False,
                      num_workers=workers, pin_memory=args.pin_memory and device.type == "cuda",
                      persistent_workers=args.persistent_workers and workers > 0,
                      worker_init_fn=helper.worker_init if workers > 0 else None)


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


class EvaluationAccumulator:
    """Devkit metrics (mean of per-image values) of one predictor, against the semi-dense GT and,
    on the synthetic set, against the dense GT over the full frame and over the top region."""

    def __init__(self):
        self.parts = defaultdict(MetricAccumulator)

    def add(self, pred: torch.Tensor, batch: Mapping[str, Any]) -> None:
        """pred: N x 1 x H x W metres; batch: with "gt" and optionally "gt_dense" (N x 1 x H x W)."""
        pred = pred.detach().float().cpu()
        gt = batch["gt"].cpu() if "gt" in batch else None
        if gt is not None:
            self.parts["gt"].add(pred, gt)
        if "gt_dense" in batch:
            dense = batch["gt_dense"].cpu()
            self.parts["dense"].add(pred, dense)
            if gt is not None:
                self.parts["top"].add(pred, dense, top_region_mask(gt))

    def means(self) -> dict[str, dict]:
        return {name: acc.mean() for name, acc in self.parts.items()}


REGION_TITLES = {"gt": "semi-dense GT", "dense": "dense GT, full frame", "top": "dense GT, top region"}


def gt_title(gt_kind: str | None, holdout_fraction: float | None = None) -> str:
    """Table label of the "gt" region for a dataset's ``gt_kind`` (held-out LiDAR says which share)."""
    if gt_kind == "heldout_lidar":
        share = "" if holdout_fraction is None else f" ({100 * holdout_fraction:g} %)"
        return f"held-out LiDAR{share}"
    return REGION_TITLES["gt"]


def predict_batch(net: torch.nn.Module, batch: Mapping[str, Any], device: torch.device,
                  amp_dtype: torch.dtype | None = None, channels_last: bool = False) -> torch.Tensor:
    """Eval-mode prediction N x 1 x H x W metres (float32, on ``device``)."""
    batch = to_device(batch, device, channels_last)
    with torch.no_grad(), autocast(device, amp_dtype):
        return net(model_inputs(batch, net.modality)).float()


def nearest_baseline(batch: Mapping[str, Any]) -> torch.Tensor:
    """Nearest-neighbour fill of the input LiDAR: N x 1 x H x W metres (CPU)."""
    from baselines.nearest import nearest_fill
    d = batch["d"].cpu().numpy()
    return torch.from_numpy(np.stack([nearest_fill(x[0])[None] for x in d]))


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
                    progress: bool = False) -> dict[str, dict]:
    """Run ``net`` (eval mode) over ``loader``; optionally save the predictions as uint16 PNGs.

    Returns:
        {"model": {region: metrics}, "nearest": {...} (with ``baselines``)}; regions as REGION_TITLES.
    """
    from dataloaders.depth_io import write_depth_png
    from tqdm import tqdm
    predictors = {"model": EvaluationAccumulator()}
    if baselines:
        predictors["nearest"] = EvaluationAccumulator()
    net.eval()
    for batch in tqdm(loader, desc="evaluate", disable=not progress, leave=False):
        pred = predict_batch(net, batch, device, amp_dtype, channels_last)
        if with_metrics:
            predictors["model"].add(pred, batch)
            if baselines:
                predictors["nearest"].add(nearest_baseline(batch), batch)
        if save_pred is not None:
            for name, depth in zip(batch["name"], pred.cpu().numpy()):
                write_depth_png(save_pred / (file_names or {}).get(name, f"{name}.png"), depth[0])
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


# ============================================================================ training

def scale_max_depth(depth: torch.Tensor) -> float:
    """Top of a depth colour scale (metres): the data's maximum rounded up to 10 m (at least 10)."""
    return float(max(10.0, math.ceil(float(depth.max()) / 10.0) * 10.0))


def count_static_pairs(batch: Mapping[str, Any]) -> torch.Tensor:
    """(static pairs, nearby-frame pairs) of a batch as a float64 2-vector; zeros without nearby frames.

    ``pose_static`` / ``pose_static2``: N bool, True where the PnP translation was below
    --static-translation (the car stood still; that pair gets no photometric loss).
    """
    counts = torch.zeros(2, dtype=torch.float64)
    for key in ("pose_static", "pose_static2"):
        if key in batch:
            flags = torch.as_tensor(batch[key]).reshape(-1)
            counts += torch.tensor([float(flags.sum()), float(flags.numel())], dtype=torch.float64)
    return counts


class RunningMeans:
    """Means of named floats over the steps of an epoch."""

    def __init__(self):
        self.sums, self.counts = defaultdict(float), defaultdict(int)

    def update(self, values: Mapping[str, float]) -> None:
        for key, value in values.items():
            if value is not None and math.isfinite(value):
                self.sums[key] += value
                self.counts[key] += 1

    def means(self) -> dict[str, float]:
        return {key: self.sums[key] / self.counts[key] for key in self.sums if self.counts[key]}


class NonFiniteLossError(RuntimeError):
    pass


class Trainer:
    """Builds data, network, optimiser and run folder from the options and trains.

    Position in training: ``epoch`` (0-based, the epoch being / to be trained), ``batch_in_epoch``
    (training steps of that epoch already done) and ``global_step`` (all steps so far).
    """

    def __init__(self, args: Namespace, ctx: helper.DistContext, resume_state: Mapping[str, Any] | None = None):
        self.args, self.ctx, self.device = args, ctx, ctx.device
        seed_everything(args.seed + ctx.rank)
        self.data_folder = resolve_data_folder(args, ctx)
        self.train_set = build_dataset(args, "train", args.input, self.data_folder)
        self.val_set = (build_dataset(args, "select" if args.val == "select" else "val", args.input,
                                      self.data_folder) if ctx.is_main else None)
        self.net = self._build_network(resume_state)
        self.model = self._wrap_network(self.net)
        self.optimizer = torch.optim.Adam(self.net.parameters(), lr=args.lr, weight_decay=args.weight_decay)
        self.scheduler = torch.optim.lr_scheduler.StepLR(self.optimizer, step_size=args.lr_step, gamma=args.lr_gamma)
        self.criterion = build_criterion(args)
        self.amp_dtype, use_scaler = amp_settings(args.amp, self.device)
        self.scaler = torch.amp.GradScaler(self.device.type) if use_scaler else None
        self.epoch, self.batch_in_epoch, self.global_step = 0, 0, 0
        self.best: dict[str, Any] | None = None
        self.n_nonfinite = 0
        self.stop: helper.GracefulInterrupt | None = None
        self.stop_now = False  # stop agreed by every process (set at step boundaries)
        self.vis_max_depth = args.vis_max_depth
        if resume_state is not None:
            self._restore(resume_state)
        elif args.start_epoch:
            self._set_epoch_position(args.start_epoch)
        self.sampler = helper.ResumableSampler(self.train_set, ctx.world_size, ctx.rank, shuffle=True, seed=args.seed)
        self.train_loader = make_loader(helper.EpochDataset(self.train_set), args.batch_size, args, self.device,
                                        sampler=self.sampler)
        self.n_batches_per_epoch = math.ceil(self.sampler.num_samples / args.batch_size)
        self.val_loader = (make_loader(self.val_set, args.batch_size, args, self.device)
                           if self.val_set is not None else None)
        self.run_dir = self._prepare_run_dir(resume_state)
        self.writer = helper.LazySummaryWriter(
            self.run_dir / "tensorboard" if self.run_dir else None,
            enabled=ctx.is_main and not args.no_tensorboard,
            purge_step=self.global_step if resume_state is not None else None)
        self.train_log = helper.CsvLog(self.run_dir / "train.csv") if self.run_dir else None
        self.val_log = helper.CsvLog(self.run_dir / "val.csv") if self.run_dir else None
        if resume_state is not None and ctx.is_main:
            self.train_log.drop_epochs_from(self.epoch)
            self.val_log.drop_epochs_from(self.epoch)
        self._print_summary()

    # ------------------------------------------------------------------ construction
    def _build_network(self, resume_state: Mapping | None) -> torch.nn.Module:
        if resume_state is not None:
            net = DepthCompletionNet.from_config(resume_state["model_config"])
            if net.modality != self.args.input:
                raise InputError(f"--resume {self.args.resume}: the checkpoint's network takes input "
                                 f"{net.modality!r}, not --input {self.args.input}")
        else:
            net = DepthCompletionNet(**model_kwargs(self.args, self.train_set))
        if self.args.sync_bn and self.ctx.distributed:
            if self.device.type != "cuda":
                raise InputError("--sync-bn needs CUDA (PyTorch's SyncBatchNorm is GPU-only); omit it on CPUs")
            net = torch.nn.SyncBatchNorm.convert_sync_batchnorm(net)
        net = net.to(self.device)
        if self.args.channels_last:
            net = net.to(memory_format=torch.channels_last)
        return net

    def _wrap_network(self, net: torch.nn.Module) -> torch.nn.Module:
        model = net
        if self.ctx.distributed:
            device_ids = [self.device.index] if self.device.type == "cuda" else None
            model = torch.nn.parallel.DistributedDataParallel(net, device_ids=device_ids)
        if self.args.compile:
            model = torch.compile(model)
        return model

    def _set_epoch_position(self, epoch: int, batch_in_epoch: int = 0) -> None:
        self.epoch, self.batch_in_epoch = epoch, batch_in_epoch
        with warnings.catch_warnings():  # "scheduler.step() before optimizer.step()": intended here
            warnings.simplefilter("ignore")
            for _ in range(epoch - self.scheduler.last_epoch):
                self.scheduler.step()

    def _restore(self, state: Mapping[str, Any]) -> None:
        """Network, optimiser, scheduler, scaler, RNG and position from a checkpoint."""
        self.net.load_state_dict(state["model"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.scheduler.load_state_dict(state["scheduler"])
        if self.scaler is not None and state.get("scaler"):
            self.scaler.load_state_dict(state["scaler"])
        self.global_step = int(state["step"])
        self.best = state.get("best")
        self.vis_max_depth = self.vis_max_depth or state.get("vis_max_depth")
        if self.args.start_epoch is not None:
            self._set_epoch_position(self.args.start_epoch)
        else:
            self.epoch, self.batch_in_epoch = int(state["next_epoch"]), int(state["next_batch"])
        if self.batch_in_epoch and int(state.get("world_size", 1)) != self.ctx.world_size:
            warnings.warn("resuming mid-epoch with a different number of processes: restarting that epoch")
            self.batch_in_epoch = 0
        if self.ctx.world_size == 1:
            helper.set_rng_state(state["rng"])
        else:  # one saved state cannot serve every rank: derive fresh, distinct seeds
            seed_everything(self.args.seed + self.ctx.rank + 1000003 * self.global_step)

    def _prepare_run_dir(self, resume_state: Mapping | None) -> Path | None:
        """The run folder (rank 0 only): the checkpoint's when resuming, else a new one with args.json."""
        if not self.ctx.is_main:
            return None
        if resume_state is not None:
            run_dir = Path(self.args.resume).resolve().parent
            helper.remove_stale_temp_files(run_dir)
        else:
            name = self.args.run_name or helper.run_folder_name(self.args)
            run_dir = helper.create_run_dir(self.args.result_dir, name)
        helper.write_json(run_dir / "args.json", vars(self.args))
        helper.write_json(run_dir / "config.json", {
            "model": self.net_config(), "n_parameters": count_parameters(self.net),
            "train_loader": self.train_set.config.to_dict(), "val_loader": self.val_set.config.to_dict(),
            "data_folder": str(self.data_folder), "world_size": self.ctx.world_size})
        return run_dir

    def net_config(self) -> dict[str, Any]:
        return self.net.to_config() if hasattr(self.net, "to_config") else {}

    def _print_summary(self) -> None:
        if not self.ctx.is_main:
            return
        a = self.args
        print(f"run folder: {self.run_dir}\n"
              f"data: {self.data_folder}, layout {a.data_layout} ({len(self.train_set)} train / "
              f"{len(self.val_set)} val samples; val scored on {self.val_gt_title()})\n"
              f"network: ResNet-{a.layers} {self.net.modality}, {count_parameters(self.net) / 1e6:.2f} M parameters; "
              f"initial output {self.net.to_config()['init_depth']:.2f} m; "
              f"device {self.device}, {self.ctx.world_size} process(es), batch {a.batch_size} per process\n"
              f"training: mode {a.train_mode}, epochs {self.epoch}..{a.epochs - 1}, lr {a.lr:g}", flush=True)

    # ------------------------------------------------------------------ loop
    def train(self) -> int:
        """Train to --epochs. Returns the exit code (0, or 130 when interrupted)."""
        if self.epoch >= self.args.epochs and self.ctx.is_main:
            print(f"nothing to do: already trained {self.epoch} of --epochs {self.args.epochs}")
        with helper.GracefulInterrupt() as stop:
            self.stop = stop
            while self.epoch < self.args.epochs:
                train_row = self.run_epoch()
                if self.stop_now and self.batch_in_epoch < self.n_batches_per_epoch:
                    self.save_last()
                    return self._report_interrupt()
                self.end_epoch(train_row)
                if self.sync_stop():
                    return self._report_interrupt()
        self.writer.close()
        return 0

    def run_epoch(self) -> dict[str, Any]:
        """One pass over the training set from ``batch_in_epoch`` on. Returns its train.csv row."""
        from tqdm import tqdm
        self.model.train()
        self.sampler.set_epoch(self.epoch)
        self.sampler.skip_first(self.batch_in_epoch * self.args.batch_size)
        means, n_samples = RunningMeans(), 0
        pair_counts = torch.zeros(2, dtype=torch.float64)  # static pairs, nearby-frame pairs
        train_metrics = MetricAccumulator()
        t_start = time.perf_counter()
        bar = tqdm(self.train_loader, desc=f"epoch {self.epoch}", dynamic_ncols=True,
                   disable=self.args.no_progress or not self.ctx.is_main)
        t_ready = time.perf_counter()
        for index, batch in enumerate(bar):
            t_data = time.perf_counter() - t_ready
            batch = to_device(batch, self.device, self.args.channels_last, non_blocking=self.args.pin_memory)
            pred, total, parts = self.process_batch(batch)
            stepped = self.optimise(total)
            t_compute = time.perf_counter() - t_ready - t_data
            self.batch_in_epoch += 1
            self.global_step += 1
            n_samples += len(batch["name"])
            pair_counts += count_static_pairs(batch)
            if stepped:
                means.update({**parts, "time_data": t_data, "time_compute": t_compute})
                if "gt" in batch:
                    train_metrics.add(pred.detach().float(), batch["gt"])
            self.log_step(bar, batch, pred, parts, t_data, t_compute, first=index == 0, pair_counts=pair_counts)
            if self.args.save_every_steps and self.global_step % self.args.save_every_steps == 0:
                self.save_last()
            if self.stop_now:
                break
            t_ready = time.perf_counter()
        bar.close()
        elapsed = time.perf_counter() - t_start
        row = {"epoch": self.epoch, "step": self.global_step, "lr": self.optimizer.param_groups[0]["lr"],
               "n_steps": self.batch_in_epoch, **means.means(),
               "samples_per_s": n_samples * self.ctx.world_size / max(elapsed, 1e-9), "time_epoch": elapsed}
        if train_metrics.count:
            row.update({key: value for key, value in train_metrics.mean().items() if key in ("rmse", "mae")})
        if self.train_set.config.with_near:
            n_static, n_pairs = self.reduce_counts(pair_counts)
            row.update({"static_pairs": int(n_static), "n_pairs": int(n_pairs)})
        return row

    def reduce_counts(self, counts: torch.Tensor) -> list[float]:
        """Sums of ``counts`` (float64 vector) over the processes."""
        if self.ctx.distributed:
            counts = counts.to(self.device)
            dist.all_reduce(counts)
        return counts.cpu().tolist()

    def process_batch(self, batch: Mapping[str, Any]) -> tuple[torch.Tensor, torch.Tensor, dict[str, float]]:
        """Forward pass (autocast) and losses. Returns (pred N x 1 x H x W metres, total loss, parts)."""
        inputs = batch
        if self.args.drop_input_points > 0 and self.model.training and "d" in batch:
            inputs = drop_input_points(batch, self.args.drop_input_points)
        with autocast(self.device, self.amp_dtype):
            pred = self.model(model_inputs(inputs, self.net.modality))
        pred = pred.float()
        total, parts = self.compute_losses(pred, batch)
        return pred, total, parts

    def compute_losses(self, pred: torch.Tensor, batch: Mapping[str, Any]) -> tuple[torch.Tensor, dict[str, float]]:
        """Losses of the train mode in float32: (total scalar, {"depth", "photo", "smooth", "total"})."""
        return self.criterion(pred, batch)

    def optimise(self, total: torch.Tensor) -> bool:
        """Backward + Adam step; a non-finite loss (on any process) skips the step. Returns True if stepped."""
        finite = bool(torch.isfinite(total.detach()))
        stop = bool(self.stop is not None and self.stop.requested)
        if self.ctx.distributed:  # every process must skip together, and stop together
            flags = torch.tensor([float(not finite), float(stop)], device=self.device)
            dist.all_reduce(flags, op=dist.ReduceOp.MAX)
            finite, stop = flags[0].item() == 0, flags[1].item() > 0
        self.stop_now = stop
        self.optimizer.zero_grad(set_to_none=True)
        if not finite:
            self.n_nonfinite += 1
            warnings.warn(f"non-finite loss at epoch {self.epoch} step {self.global_step}: step skipped "
                          f"({self.n_nonfinite} in a row)")
            if self.n_nonfinite >= self.args.max_nonfinite:
                raise NonFiniteLossError(f"{self.n_nonfinite} non-finite losses in a row: stopping "
                                         "(lower --lr, or try without --amp)")
            return False
        self.n_nonfinite = 0
        if self.scaler is not None:
            self.scaler.scale(total).backward()
            self.scaler.step(self.optimizer)
            self.scaler.update()
        else:
            total.backward()
            self.optimizer.step()
        return True

    def log_step(self, bar, batch: Mapping[str, Any], pred: torch.Tensor, parts: Mapping[str, float],
                 t_data: float, t_compute: float, first: bool, pair_counts: torch.Tensor | None = None) -> None:
        """Progress bar and TensorBoard scalars every --print-freq steps; images at an epoch's first step.

        ``pair_counts``: (static pairs, nearby-frame pairs) of this process so far in the epoch.
        """
        if not self.ctx.is_main:
            return
        if self.global_step % self.args.print_freq == 0 or first:
            postfix = dict(loss=f"{parts['total']:.4g}", data=f"{t_data:.2f}s", compute=f"{t_compute:.2f}s")
            if pair_counts is not None and pair_counts[1] > 0:
                postfix["static"] = f"{int(pair_counts[0])}/{int(pair_counts[1])}"
            bar.set_postfix(**postfix)
            self.writer.scalars("train", {**parts, "lr": self.optimizer.param_groups[0]["lr"],
                                          "time_data": t_data, "time_compute": t_compute}, self.global_step)
        if first and self.writer.enabled:
            self.log_train_images(batch, pred)

    def log_train_images(self, batch: Mapping[str, Any], pred: torch.Tensor) -> None:
        """TensorBoard: input, prediction, GT and (photometric modes) warped nearby image + error."""
        max_depth = self.vis_max_depth or scale_max_depth(batch["gt"] if "gt" in batch else batch["d"])
        cmap, step = self.args.colormap, self.global_step
        self.writer.image("train/rgb", helper.image_to_uint8(batch["rgb"][0]), step)
        self.writer.image("train/sparse", helper.colorize_depth(
            helper.dilate_sparse(helper.depth_to_numpy(batch["d"][0])), max_depth, cmap), step)
        self.writer.image("train/pred", helper.colorize_depth(helper.depth_to_numpy(pred[0]), max_depth, cmap), step)
        if "gt" in batch:
            self.writer.image("train/gt", helper.colorize_depth(helper.depth_to_numpy(batch["gt"][0]), max_depth, cmap), step)
        if "rgb_near" in batch:
            from inverse_warp import inverse_warp
            with torch.no_grad():
                warped, valid = inverse_warp(batch["rgb_near"][:1].float(), pred[:1].detach().float(),
                                             batch["pose"][:1].float(), batch["K"][:1].float())
            error = ((warped - batch["rgb"][:1].float()).abs().mean(1) * valid[:, 0]).cpu().numpy()[0]
            self.writer.image("train/warped_near", helper.image_to_uint8(warped[0] * valid[0]), step)
            self.writer.image("train/photometric_error", helper.colorize_error(error), step)

    def end_epoch(self, train_row: dict[str, Any]) -> None:
        """Validate (rank 0), log, save last/best, advance the epoch and the learning rate."""
        val_row = None
        if self.ctx.is_main:
            self.train_log.append(train_row)
            self.writer.scalars("epoch_train", train_row, self.epoch)
            val_row = self.validate()
        self.scheduler.step()
        completed = self.epoch
        self.epoch, self.batch_in_epoch = self.epoch + 1, 0
        if self.ctx.is_main:
            self.val_log.append(val_row)
            value = val_row.get(self.args.rank_metric)
            improved = value is not None and is_better(self.args.rank_metric, value,
                                                       None if self.best is None else self.best["value"])
            if improved:
                self.best = {"epoch": completed, "metric": self.args.rank_metric,
                             "value": val_row[self.args.rank_metric]}
            state = self.checkpoint_state(metrics=val_row)
            if improved:  # best before last: a kill in between re-runs this epoch, rewriting both
                helper.save_checkpoint(self.run_dir / "best.pth", state)
                helper.write_best_txt(self.run_dir / "best.txt", self.args.rank_metric, val_row)
            helper.save_checkpoint(self.run_dir / "last.pth", state)
            static = (f"; static pairs {train_row['static_pairs']}/{train_row['n_pairs']}"
                      if "n_pairs" in train_row else "")
            print(f"epoch {completed}: val {self.args.rank_metric} = {value if value is None else f'{value:.4g}'}"
                  f" ({self.val_gt_title()}){' (best)' if improved else ''}; train loss "
                  f"{train_row.get('total', float('nan')):.4g}{static}", flush=True)
        helper.barrier(self.ctx)

    def validate(self) -> dict[str, Any]:
        """Metrics on the validation set (rank 0), the comparison image, TensorBoard. Returns the val.csv row."""
        t_start = time.perf_counter()
        self.net.eval()
        results = evaluate_loader(self.net, self.val_loader, self.device, amp_dtype=self.amp_dtype,
                                  channels_last=self.args.channels_last, progress=not self.args.no_progress)
        row = {"epoch": self.epoch, "step": self.global_step, "gt_kind": self.val_set.gt_kind,
               **flatten_results(results["model"]), "time_val": time.perf_counter() - t_start}
        self.writer.scalars("val", {k: v for k, v in row.items() if k not in ("epoch", "step")}, self.epoch)
        self.save_comparison()
        self.net.train()
        return row

    def val_gt_title(self) -> str:
        """What the validation "gt" region is, e.g. "semi-dense GT" or "held-out LiDAR (10 %)"."""
        return gt_title(self.val_set.gt_kind, getattr(self.val_set.config, "holdout_fraction", None))

    def save_comparison(self) -> None:
        """images/epoch_XXX.png: rgb | sparse | prediction | GT of fixed validation samples (net in eval mode)."""
        n_vis = min(self.args.vis_samples, len(self.val_set))
        if n_vis == 0:
            return
        batch = default_collate([self.val_set[i] for i in range(n_vis)])
        pred = predict_batch(self.net, batch, self.device, self.amp_dtype, self.args.channels_last).cpu()
        gt = batch.get("gt_dense", batch.get("gt"))
        if self.vis_max_depth is None:  # fixed for the whole run, from the data
            self.vis_max_depth = scale_max_depth(gt if gt is not None else batch["d"])
        rows = [{"rgb": batch["rgb"][i], "d": batch["d"][i], "pred": pred[i],
                 "gt": None if gt is None else gt[i]} for i in range(n_vis)]
        grid = helper.comparison_grid(rows, self.vis_max_depth, self.args.colormap)
        helper.save_image(self.run_dir / "images" / f"epoch_{self.epoch:03d}.png", grid)
        self.writer.image("val/comparison", grid, self.epoch)

    # ------------------------------------------------------------------ checkpoints
    def checkpoint_state(self, metrics: Mapping[str, Any] | None = None) -> dict[str, Any]:
        """Everything needed to resume at the current position; tensors and plain data only."""
        return {
            "model": self.net.state_dict(), "optimizer": self.optimizer.state_dict(),
            "scheduler": self.scheduler.state_dict(),
            "scaler": self.scaler.state_dict() if self.scaler is not None else None,
            "next_epoch": self.epoch, "next_batch": self.batch_in_epoch, "step": self.global_step,
            "rng": helper.get_rng_state(), "model_config": helper.to_jsonable(self.net_config()),
            "args": helper.to_jsonable(vars(self.args)), "best": self.best,
            "metrics": helper.to_jsonable(dict(metrics or {})), "world_size": self.ctx.world_size,
            "vis_max_depth": self.vis_max_depth, "torch_version": str(torch.__version__),
            "gt_kind": self.val_set.gt_kind if self.val_set is not None else None,
        }

    def save_last(self) -> None:
        if self.ctx.is_main:
            helper.save_checkpoint(self.run_dir / "last.pth", self.checkpoint_state())

    def sync_stop(self) -> bool:
        """Whether any process was asked to stop (all processes agree)."""
        stop = bool(self.stop is not None and self.stop.requested)
        if self.ctx.distributed:
            flag = torch.tensor([float(stop)], device=self.device)
            dist.all_reduce(flag, op=dist.ReduceOp.MAX)
            stop = flag.item() > 0
        self.stop_now = stop
        return stop

    def _report_interrupt(self) -> int:
        """Tell how to continue; returns the exit code of an interrupted run (130, as for SIGINT)."""
        self.writer.close()
        if self.ctx.is_main:
            print(f"stopped at epoch {self.epoch}, {self.batch_in_epoch} steps into it; checkpoint "
                  f"{self.run_dir / 'last.pth'}; continue with\n"
                  f"  python main.py --resume {self.run_dir / 'last.pth'}", flush=True)
        return 130


def run_training(args: Namespace, argv: list[str] | None) -> int:
    resume_state = None
    if args.resume:
        try:
            resume_state = helper.load_checkpoint(args.resume)
        except (FileNotFoundError, ValueError) as exc:
            raise InputError(f"--resume: {exc}") from None
        args = options.merge_resumed_args(resume_state.get("args", {}), args, options.explicit_options(argv))
    ctx = helper.init_distributed(args.cpu)
    try:
        trainer = Trainer(args, ctx, resume_state)
        code = trainer.train()
    finally:
        helper.shutdown_distributed()
    if code == 0 and args.final_eval and ctx.is_main:
        code = run_final_evaluation(trainer.run_dir / "best.pth", args)
    return code


def run_final_evaluation(checkpoint: Path, train_args: Namespace) -> int:
    """--final-eval: evaluate the run's best checkpoint, with the nearest-neighbour baseline."""
    argv = ["--evaluate", str(checkpoint), "--baselines", "--no-progress"]
    if train_args.max_val_samples:
        argv += ["--max-val-samples", str(train_args.max_val_samples)]
    if train_args.threads:
        argv += ["--threads", str(train_args.threads)]
    return run_evaluate(options.parse_args(argv), argv)


# ============================================================================ --evaluate

def run_evaluate(args: Namespace, argv: list[str] | None) -> int:
    """Metrics of a checkpoint on --val (table + JSON + markdown), or a --test submission folder."""
    device = torch.device("cuda" if torch.cuda.is_available() and not args.cpu else "cpu")
    net, state = load_model(args.evaluate, device)
    try:
        args = _inherit_data_options(args, state.get("args", {}), options.explicit_options(argv))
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
    print(f"evaluating {args.evaluate} on {split} of {data_folder} ({len(dataset)} samples)", flush=True)
    results = evaluate_loader(net, loader, device, amp_dtype=amp_dtype, channels_last=args.channels_last,
                              baselines=args.baselines and not args.test, save_pred=save_pred,
                              file_names=prediction_file_names(dataset), with_metrics=not args.test,
                              progress=not args.no_progress)
    if args.test:
        print(f"KITTI submission ({len(dataset)} uint16 PNGs): {save_pred}")
        return 0
    titles = {"gt": gt_title(dataset.gt_kind, getattr(dataset.config, "holdout_fraction", None))}
    print(results_table(results, titles=titles))
    record = {"checkpoint": str(args.evaluate), "split": split, "data_folder": str(data_folder),
              "data_layout": args.data_layout, "gt_kind": dataset.gt_kind, "n_samples": len(dataset),
              "results": results}
    helper.write_json(out_dir / f"eval_{split}.json", record)
    helper.atomic_write_text(out_dir / f"eval_{split}.md", f"# {args.evaluate} on {split}\n\n"
                             f"{results_table(results, markdown=True, titles=titles)}\n")
    print(f"metrics written to {out_dir / f'eval_{split}.json'} and .md")
    if save_pred is not None:
        print(f"predictions: {save_pred}")
    return 0


DATA_PATH_OPTIONS = ("data_folder", "raw_folder", "cache_dir", "projection_cache")
DATA_VALUE_OPTIONS = ("data_layout", "drives", "val_fraction", "holdout_fraction", "static_translation")


def _inherit_data_options(args: Namespace, saved: Mapping[str, Any], explicit: set[str]) -> Namespace:
    """Evaluate on the checkpoint's data (folder, layout, drives, val / held-out shares) unless told otherwise.

    Raises ValueError (naming the option) when the result is inconsistent, e.g. --val select on raw drives.
    """
    merged = Namespace(**vars(args))
    for name in DATA_PATH_OPTIONS:
        if name not in explicit and saved.get(name) is not None:
            setattr(merged, name, Path(saved[name]))
    for name in DATA_VALUE_OPTIONS:
        if name not in explicit and name in saved:
            setattr(merged, name, saved[name])
    if "val" not in explicit:
        merged.val = options.default_val(merged.data_layout)
    options.check_layout(merged)
    return merged


# ============================================================================ --predict

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp")


def list_files(path: Path | None, suffixes: tuple[str, ...], option: str) -> dict[str, Path]:
    """stem -> file: ``path`` itself, or the files of the folder ``path`` with these suffixes."""
    if path is None:
        return {}
    path = Path(path)
    if path.is_file():
        return {path.stem: path}
    if not path.is_dir():
        raise InputError(f"{option} {path}: no such file or folder")
    files = {p.stem: p for p in sorted(path.iterdir()) if p.suffix.lower() in suffixes and p.is_file()}
    if not files:
        raise InputError(f"{option} {path}: no {'/'.join(suffixes)} files in the folder")
    return files


def _kitti_partner_stem(stem: str) -> str:
    """KITTI val_selection_cropped names: <drive>_velodyne_raw_<frame>_image_02 -> <drive>_image_<frame>_image_02."""
    return stem.replace("_velodyne_raw_", "_image_")


def pair_predict_inputs(args: Namespace, modality: str) -> list[tuple[str, Path | None, Path | None]]:
    """(stem, rgb file or None, sparse file or None) per sample, paired by file stem."""
    rgbs = list_files(args.rgb, IMAGE_SUFFIXES, "--rgb")
    sparses = {_kitti_partner_stem(stem): path for stem, path in list_files(args.sparse, (".png",), "--sparse").items()}
    needs_image, needs_depth = modality != "d", modality.endswith("d")
    if needs_image and not rgbs:
        raise InputError(f"the checkpoint's network takes input {modality!r}: give --rgb")
    if needs_depth and not sparses:
        raise InputError(f"the checkpoint's network takes input {modality!r}: give --sparse (uint16 PNG)")
    if len(rgbs) == 1 and len(sparses) == 1:  # two single files pair whatever their names
        return [(next(iter(rgbs)), next(iter(rgbs.values())), next(iter(sparses.values())))]
    stems = sorted(rgbs) if rgbs else sorted(sparses)
    pairs = []
    for stem in stems:
        if rgbs and sparses and stem not in sparses:
            raise InputError(f"--rgb {rgbs[stem]} has no sparse depth with the same name in --sparse {args.sparse}")
        pairs.append((stem, rgbs.get(stem), sparses.get(stem)))
    return pairs


def read_predict_intrinsics(path: Path | None, stem: str, camera: str) -> np.ndarray:
    """3 x 3 K: a 9-number file, a folder of ``<stem>.txt``, or a KITTI calib_cam_to_cam.txt."""
    from dataloaders.calibration import read_intrinsics
    from dataloaders.depth_io import read_intrinsics_txt
    if path is None:
        raise InputError("--intrinsics is needed for the point cloud (a 9-number K file, a folder of "
                         "<name>.txt, or a KITTI calib_cam_to_cam.txt)")
    path = Path(path)
    if path.is_dir():
        path = path / f"{stem}.txt"
    if not path.is_file():
        raise InputError(f"--intrinsics: {path} not found")
    if "P_rect_" in path.read_text():
        return read_intrinsics(path, camera)
    return read_intrinsics_txt(path)


def predict_sample(net: DepthCompletionNet, rgb: np.ndarray | None, sparse: np.ndarray | None,
                   device: torch.device) -> np.ndarray:
    """rgb: H x W x 3 uint8, sparse: H x W metres (either may be None if unused). Returns H x W metres."""
    from dataloaders.transforms import rgb_to_grey
    batch = {}
    if rgb is not None:
        batch["rgb"] = torch.from_numpy(rgb.transpose(2, 0, 1).astype(np.float32))[None]
        batch["g"] = torch.from_numpy(np.asarray(rgb_to_grey(rgb), dtype=np.float32).reshape(1, *rgb.shape[:2]))[None]
    if sparse is not None:
        batch["d"] = torch.from_numpy(sparse.astype(np.float32))[None, None]
    return predict_batch(net, batch, device).cpu().numpy()[0, 0]


def run_predict(args: Namespace) -> int:
    """Dense depth PNG, colourised PNG and coloured PLY point cloud per input."""
    from dataloaders.depth_io import read_depth_png, read_rgb, write_depth_png
    device = torch.device("cuda" if torch.cuda.is_available() and not args.cpu else "cpu")
    net, _ = load_model(args.predict, device)
    out = Path(args.out)
    pairs = pair_predict_inputs(args, net.modality)
    for stem, rgb_path, sparse_path in pairs:
        rgb = read_rgb(rgb_path) if rgb_path is not None else None
        sparse = read_depth_png(sparse_path) if sparse_path is not None else None
        if rgb is not None and sparse is not None and rgb.shape[:2] != sparse.shape:
            raise InputError(f"{rgb_path} is {rgb.shape[0]}x{rgb.shape[1]} but {sparse_path} is "
                             f"{sparse.shape[0]}x{sparse.shape[1]} (HxW): they must match")
        K = read_predict_intrinsics(args.intrinsics, stem, args.camera)
        depth = predict_sample(net, rgb, sparse if net.modality.endswith("d") else None, device)
        write_depth_png(out / f"{stem}_depth.png", depth)
        max_depth = args.vis_max_depth or _display_max_depth(depth, sparse)
        colour = helper.colorize_depth(depth, max_depth, args.colormap)
        helper.save_image(out / f"{stem}_depth_color.png", colour)
        points, used = helper.backproject(depth, K, args.ply_max_depth)
        point_colours = (rgb if rgb is not None else colour)[used]
        helper.write_ply(out / f"{stem}.ply", points, point_colours, binary=args.ply == "binary")
        print(f"{stem}: {out / (stem + '_depth.png')}, {stem}_depth_color.png, {stem}.ply ({len(points)} points)")
    return 0


def _display_max_depth(depth: np.ndarray, sparse: np.ndarray | None) -> float:
    """Top of the colour scale: the LiDAR's largest depth, else the prediction's 99th percentile."""
    if sparse is not None and (sparse > 0).any():
        return float(sparse.max())
    return float(max(np.percentile(depth, 99), 1.0))


# ============================================================================ entry point

def main(argv: list[str] | None = None) -> int:
    args = options.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    try:
        if args.predict is not None:
            return run_predict(args)
        if args.evaluate is not None:
            return run_evaluate(args, argv)
        return run_training(args, argv)
    except InputError as exc:
        print(f"main.py: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
