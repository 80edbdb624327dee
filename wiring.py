"""Shared wiring of the jobs (training, evaluation, prediction): options -> datasets, loaders, network,
losses, devices and autocast.

Owns: ``InputError`` (a user's mistake, reported in one line by ``main.py``), seeding, AMP choice, the
embedded synthetic set and the caches' locations, the loader configuration of each split, the
network's constructor arguments (``--init-depth auto``), batches on the device and the eval-mode
prediction of one batch. Imports only the library layers (model, criteria, dataloaders, helper).
"""
from __future__ import annotations

import os
from argparse import Namespace
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np
import torch
from torch.utils.data import DataLoader

import helper
from helper import one_line
from model import DepthCompletionNet, required_keys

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


def configure_backends(device: torch.device, deterministic: bool) -> None:
    """The entry point's backend choices for a run on ``device``: on CUDA, cuDNN autotuning for the fixed
    training and validation sizes (``cudnn.benchmark``), unless ``deterministic`` (--deterministic), which
    also asks torch for deterministic algorithms (grid_sample's CUDA backward has none: torch then warns, and
    the photometric runs are not bit-reproducible on CUDA). The CPU is deterministic as it is."""
    if deterministic:
        os.environ.setdefault("CUBLAS_WORKSPACE_CONFIG", ":4096:8")  # cuBLAS's condition for determinism
        torch.use_deterministic_algorithms(True, warn_only=True)
    if device.type == "cuda":
        torch.backends.cudnn.benchmark = not deterministic
        torch.backends.cudnn.deterministic = deterministic


def wanted_cuda(args: Namespace) -> bool:
    """--device (auto / cpu / cuda) on this machine; InputError for cuda without CUDA."""
    try:
        return helper.cuda_wanted(args.device)
    except ValueError as exc:
        raise InputError(str(exc)) from None


def amp_settings(choice: str | None, device: torch.device) -> tuple[torch.dtype | None, bool]:
    """(autocast dtype or None, use a GradScaler) for --amp on ``device``."""
    if choice is None:
        return None, False
    if device.type == "cpu":
        if choice == "fp16":
            raise InputError("--amp fp16 needs CUDA; on the CPU use --amp (bf16)")
        return torch.bfloat16, False
    if choice == "auto":  # bf16 only where the GPU has it (is_bf16_supported counts emulation by default)
        choice = "bf16" if torch.cuda.is_bf16_supported(including_emulation=False) else "fp16"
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
    from synthetic import ensure_synthetic_dataset, synthetic_dataset_status
    main_process = ctx is None or ctx.is_main
    if main_process:
        folder, ready = synthetic_dataset_status(args.cache_dir)
        print(f"no --data-folder: the embedded synthetic KITTI set, {folder}: "
              + ("reusing it (generated earlier)" if ready else
                 "generating it now (once; about 1-2 minutes on 2 cores)"), flush=True)
        root = ensure_synthetic_dataset(args.cache_dir, progress=not ready and not getattr(args, "no_progress", False))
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


def loader_config(args: Namespace, split: str, modality: str, data_folder: Path, with_near: bool | None = None):
    """Loader options of ``split`` from the command line: a LoaderConfig (--data-layout kitti; splits
    'train', 'val', 'select', 'test_completion') or a SequenceConfig (kitti_raw / folder; 'train', 'val',
    whose ``gt`` is the held-out LiDAR points). ``with_near``: load nearby frames and poses (None: in the
    training split of the photometric modes, as training does)."""
    from dataloaders.kitti_loader import LoaderConfig
    train = split == "train"
    photo = (train and args.train_mode.endswith("photo")) if with_near is None else with_near
    values = dict(modality=modality, raw_root=None if args.raw_folder is None else str(args.raw_folder),
                  hflip=not args.no_hflip, jitter=args.jitter, with_near=photo, near_window=args.near_window,
                  n_near=2 if args.photo_min_reproj else 1, static_translation_m=args.static_translation,
                  static_parallax_px=args.static_parallax, pose_method=args.pose_method, seed=args.seed,
                  pose_cache_dir=pose_cache_dir(args, data_folder) if photo else None,
                  require_gt=(args.train_mode.startswith("dense") if train else split != "test_completion"),
                  max_samples=args.max_train_samples if train else args.max_val_samples,
                  sparsify=args.sparsify, with_beam=train and bool(getattr(args, "thin_beams", None)),
                  crop_hw=tuple(args.crop) if args.crop and min(args.crop) > 0 and split != "test_completion"
                  else None,
                  train_crop_hw=tuple(args.train_crop) if train and args.train_crop else None)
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
                          val_guard=not args.no_val_guard,
                          projection_cache_dir=None if proj_dir is None else str(proj_dir))


class DataError(InputError):
    """A training or validation sample could not be read (the message names the file)."""


class ReadErrors:
    """Iterates ``loader``; a sample that cannot be read (the readers' ValueError / OSError name the file)
    becomes a one-line DataError "WHAT: message"."""

    def __init__(self, loader, what: str):
        self.loader, self.what = loader, what

    def __len__(self) -> int:
        return len(self.loader)

    def __iter__(self):
        iterator = iter(self.loader)
        while True:
            try:
                batch = next(iterator)
            except StopIteration:
                return
            except (ValueError, OSError) as exc:
                raise DataError(f"{self.what}: {one_line(exc)}") from exc
            yield batch


def build_dataset(args: Namespace, split: str, modality: str, data_folder: Path, with_near: bool | None = None):
    """The dataset of ``split`` in --data-layout under ``data_folder`` (dataloaders.factory);
    ``with_near`` as in ``loader_config``."""
    from dataloaders.factory import LAYOUT_SPLITS, build_dataset as build_layout_dataset
    if split not in LAYOUT_SPLITS[args.data_layout]:
        raise InputError(f"split {split!r} exists only in --data-layout kitti; --data-layout {args.data_layout} "
                         f"has {', '.join(LAYOUT_SPLITS[args.data_layout])}")
    config = loader_config(args, split, modality, data_folder, with_near)
    try:
        dataset = build_layout_dataset(args.data_layout, data_folder, split, config)
    except (FileNotFoundError, PermissionError) as exc:
        message = _as_flags(str(exc))
        hint = "" if "--drives" in message else LAYOUT_HINTS[args.data_layout]  # a drive list is not a layout
        raise InputError(f"--data-folder {data_folder} (--data-layout {args.data_layout}): {message}{hint}") from None
    except ValueError as exc:  # a file that is there but unreadable (intrinsics, calibration): the readers name it
        raise InputError(f"--data-folder {data_folder}: {_as_flags(one_line(exc))}") from None
    try:
        dataset.check_sparsify()
    except ValueError as exc:
        raise InputError(f"--{exc} (--data-folder {data_folder})") from None
    if config.crop_hw is not None:
        check_crop_fits(dataset, split)
    if config.train_crop_hw is not None and len(dataset):
        try:
            first_crop_hw = dataset.input_depth(0).shape
        except (ValueError, OSError) as exc:  # the readers name the file
            raise InputError(f"{split} sample {dataset.samples[0].name}: {exc}") from None
        check_train_crop(config.train_crop_hw, first_crop_hw)
    return dataset


def check_crop_fits(dataset, split: str) -> None:
    """--crop must fit in the images of ``split``: InputError naming the first image of a drive (camera)
    that is smaller, before any training or evaluation. Reads one image header per drive and camera
    (every file of a sample has its image's size, or the sample is refused when loaded)."""
    from PIL import Image
    crop_h, crop_w = dataset.config.crop_hw
    checked = set()
    for record in dataset.samples:
        if (record.drive, record.camera) in checked:
            continue
        checked.add((record.drive, record.camera))
        try:
            with Image.open(record.rgb_path) as image:
                width, height = image.size
        except (OSError, ValueError) as exc:  # PIL.UnidentifiedImageError is an OSError
            raise InputError(f"{record.rgb_path}: cannot read the image ({exc})") from None
        if crop_h > height or crop_w > width:
            raise InputError(f"--crop {crop_h} {crop_w}: the {split} image {record.rgb_path} is {height} x {width} "
                             "pixels (H x W); the crop must fit in it")


def check_train_crop(train_crop_hw: tuple[int, int], crop_hw: tuple[int, ...]) -> None:
    """--train-crop must fit in the --crop crop of the training samples (InputError before training)."""
    if train_crop_hw[0] > crop_hw[0] or train_crop_hw[1] > crop_hw[1]:
        raise InputError(f"--train-crop {train_crop_hw[0]} {train_crop_hw[1]} does not fit in the training "
                         f"samples' crop of {crop_hw[0]} x {crop_hw[1]} pixels (--crop, or the default crop)")


CONFIG_FLAGS = {"LoaderConfig.raw_root": "--raw-folder", "SequenceConfig.drives": "--drives",
                "LoaderConfig.cameras": "--cameras", "SequenceConfig.cameras": "--cameras"}
LAYOUT_HINTS = {
    "kitti": ("; --data-layout kitti is the official depth-completion layout (data_depth_velodyne/, "
              "kitti_raw/ or --raw-folder, docs/conventions.md); raw drives as downloaded: --data-layout "
              "kitti_raw; your own recordings: --data-layout folder"),
    "kitti_raw": ("; --data-layout kitti_raw reads raw drives as downloaded (<date>/<drive>/image_0X/data, "
                  "velodyne_points/data); the official layout: --data-layout kitti; your own recordings: "
                  "--data-layout folder"),
    "folder": ("; --data-layout folder reads images/, sparse_depth/ and intrinsics.txt; KITTI data: "
               "--data-layout kitti or kitti_raw"),
}


def _as_flags(message: str) -> str:
    """A loader's message with its settings' names replaced by the command-line flags the user knows."""
    for setting, flag in CONFIG_FLAGS.items():
        message = message.replace(setting, flag)
    return message


NETWORK_OPTIONS = {"input": "modality", "layers": "layers", "width": "width", "scaffold": "scaffold",
                   "scaffold_head": "scaffold_head"}
# Network options without weights of their own: a fine-tuning run (--init-from) may change them.
FREE_NETWORK_OPTIONS = {"dropout": "dropout", "min_depth": "min_depth", "no_head_residual": "head_residual"}
# The other options that shape the network: given explicitly, they must match the checkpoint's.
SHAPE_OPTIONS = {"pairs": ("pairs",), "maxpool": ("maxpool",), "no_skip": ("skip",), "activation": ("activation",),
                 "split": ("width", "depth_fraction"), "init_depth": ("init_depth",)}


def check_network_options(args: Namespace, explicit: set[str], config: Mapping[str, Any], flag: str,
                          checkpoint: Path, free: tuple[str, ...] = ()) -> dict[str, Any]:
    """The explicitly given network options against a checkpoint's ``model_config``.

    Returns the changes of the options in ``free`` (config key -> value; "scaffold" in ``free`` lets one fill
    replace another, never "none"); any other explicit option that disagrees with the checkpoint is an InputError
    naming it (it would otherwise be silently ignored).
    """
    changes = {}
    for option, key in NETWORK_OPTIONS.items():
        if option not in explicit or getattr(args, option) == config[key]:
            continue
        if option == "scaffold" and "scaffold" in free and "none" not in (args.scaffold, config[key]):
            changes[key] = args.scaffold  # one fill for another: the same input channels and weights
        else:
            flag_name = "--" + option.replace("_", "-")
            raise InputError(f"{flag_name} {getattr(args, option)} disagrees with {flag} {checkpoint}, whose "
                             f"network has {key} {config[key]!r}: omit {flag_name}")
    init_depth = getattr(args, "init_depth", 0.0)
    wanted = model_kwargs(Namespace(**{**vars(args), "init_depth": 0.0 if init_depth == "auto" else init_depth}))
    for option, key in FREE_NETWORK_OPTIONS.items():
        if option in explicit and float(wanted[key]) != float(config[key]):
            if option not in free:
                raise InputError(f"--{option.replace('_', '-')} {getattr(args, option)} disagrees with {flag} "
                                 f"{checkpoint}, whose network has {key} {config[key]!r}: omit it")
            changes[key] = wanted[key]
    for option, keys in SHAPE_OPTIONS.items():
        if option not in explicit or (option == "init_depth" and init_depth == "auto"):
            continue
        if option == "init_depth" and flag != "--resume":
            raise InputError(f"--init-depth sets the untrained network's output; {flag} {checkpoint} "
                             "has trained weights: omit --init-depth")
        differs = [key for key in keys if wanted[key] != config[key] and not (
            isinstance(wanted[key], float) and abs(wanted[key] - float(config[key])) < 1e-9)]
        if differs:
            shown = ", ".join(f"{key} {config[key]!r}" for key in keys)
            raise InputError(f"--{option.replace('_', '-')} disagrees with {flag} {checkpoint}, whose network has "
                             f"{shown}: omit it")
    return changes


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
                activation=args.activation, min_depth=args.min_depth, init_depth=float(init_depth),
                scaffold=getattr(args, "scaffold", "none"), scaffold_head=getattr(args, "scaffold_head", "residual"),
                head_residual=not getattr(args, "no_head_residual", False))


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
                               smooth=args.smooth, sparse_outlier_removal=args.sparse_outlier_removal,
                               photo_region=args.photo_region,
                               photo_automask_region=args.photo_automask_region,
                               photo_min_parallax=args.photo_min_parallax, **extra)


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


def drop_input_points(batch: Mapping[str, Any], fraction: float, sampling: str = "fixed") -> dict[str, Any]:
    """A shallow copy of ``batch`` whose "d" (N x 1 x H x W metres) has each valid point zeroed with
    probability ``fraction`` ("fixed") or, per sample, with a probability drawn uniformly from
    [0, ``fraction``) ("uniform": the network also sees nearly whole scans, as at test time); the caller
    keeps the original batch as the loss target."""
    depth = batch["d"]
    if sampling == "uniform":
        fraction = fraction * torch.rand((depth.shape[0], 1, 1, 1), device=depth.device)
    elif sampling != "fixed":
        raise ValueError(f"sampling must be 'fixed' or 'uniform', got {sampling!r}")
    keep = torch.rand(depth.shape, device=depth.device) >= fraction
    return {**batch, "d": torch.where(keep, depth, torch.zeros_like(depth))}


ALL_LINES_HIDDEN_SHARE = 0.25  # --thin-beams K >= the sensor's lines: this share of the points is hidden


def thin_beams(batch: Mapping[str, Any], counts: Sequence[int], n_beams_total: int,
               generator: torch.Generator | None = None) -> dict[str, Any]:
    """A shallow copy of ``batch`` whose "d" keeps, per sample, the points of K evenly spaced scan lines of the
    sensor's ``n_beams_total`` (K drawn from ``counts``, the lines ``ceil(phase + j * n_beams_total / K)``,
    a random phase), and whose "d_hidden" marks the points it dropped (the depth loss's target). A K of all
    the lines keeps them all and hides a random ``ALL_LINES_HIDDEN_SHARE`` of the points instead.

    ``batch["beam"]``: N x 1 x H x W scan-line index (0 = no point, k + 1 = line k); "d": N x 1 x H x W metres.
    Draws on the batch's device: no host round trip.
    """
    depth, beam = batch["d"], batch["beam"].to(torch.int64)
    n_batch, device = depth.shape[0], depth.device
    choices = torch.tensor([min(int(k), n_beams_total) for k in counts], device=device)
    pick = torch.randint(len(counts), (n_batch,), device=device, generator=generator)
    stride = (n_beams_total / choices[pick].to(torch.float64)).reshape(-1, 1, 1, 1)
    phase = torch.rand((n_batch, 1, 1, 1), device=device, dtype=torch.float64, generator=generator) * stride
    # line b is kept when b = ceil(phase + j * stride) (mod n) for some j: when (b - phase) mod stride < 1
    offset = torch.remainder(torch.remainder((beam - 1).to(torch.float64) - phase, float(n_beams_total)), stride)
    kept = (beam > 0) & (offset < 1)
    # K = every line: nothing would be left to score, so a random share of the points is hidden instead
    all_lines = (choices[pick] >= n_beams_total).reshape(-1, 1, 1, 1)
    point_kept = torch.rand(depth.shape, device=device, generator=generator) >= ALL_LINES_HIDDEN_SHARE
    kept = torch.where(all_lines, point_kept, kept)
    valid = depth > 0
    return {**batch, "d": torch.where(kept, depth, torch.zeros_like(depth)), "d_hidden": valid & ~kept}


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
    """The loader of ``dataset``; on CUDA with pinned host memory and (with workers) workers kept from epoch to
    epoch by default, so that the copy to the GPU overlaps the step (``to_device(..., non_blocking=True)``)."""
    workers, cuda = args.workers, device.type == "cuda"
    return DataLoader(dataset, batch_size=batch_size, sampler=sampler, shuffle=shuffle if sampler is None else False,
                      num_workers=workers, pin_memory=cuda,
                      persistent_workers=(args.persistent_workers or cuda) and workers > 0,
                      worker_init_fn=helper.worker_init if workers > 0 else None)



def check_keep_lidar(args: Namespace, modality: str) -> None:
    """--keep-lidar needs a network that takes the LiDAR: InputError naming the checkpoint otherwise."""
    if args.keep_lidar and not modality.endswith("d"):
        checkpoint = args.evaluate if args.evaluate is not None else args.predict
        raise InputError(f"--keep-lidar: {checkpoint} takes input {modality!r}, no LiDAR to keep")


def predict_batch(net: torch.nn.Module, batch: Mapping[str, Any], device: torch.device,
                  amp_dtype: torch.dtype | None = None, channels_last: bool = False,
                  keep_lidar: bool = False) -> torch.Tensor:
    """Eval-mode prediction N x 1 x H x W metres (float32, on ``device``); ``keep_lidar``: the input LiDAR's
    depth at its pixels (``scaffold.keep_lidar_depths``; the batch must hold "d")."""
    batch = to_device(batch, device, channels_last)
    with torch.no_grad(), autocast(device, amp_dtype):
        pred = net(model_inputs(batch, net.modality)).float()
    if keep_lidar:
        from scaffold import keep_lidar_depths
        pred = keep_lidar_depths(pred, batch["d"].float())
    return pred

