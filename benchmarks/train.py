"""The ``train`` section: seconds of real training through the loader, dense or sparse+photo.

Owns the endless training DataLoader (``training_loader``), the case worker ``run_train_seconds``
(samples/s after the first step, data vs compute seconds per step, share of time waiting for data,
peak memory) and ``train_section``. ``sparse+photo`` (``--train-mode``) trains with the project's
``DepthCompletionLoss`` on nearby frames whose PnP poses come from ``--train-pose-cache`` (its
precomputed pose tables, scripts/precompute_poses.py), else from PnP on the fly.
"""
from __future__ import annotations

import math
import statistics
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch

from benchmarks.common import PeakMemory, apply_backend_flags, autocast_context
from benchmarks.network import LR, base_spec, build_model, make_train_step, network_inputs
from model import required_keys

if TYPE_CHECKING:
    from benchmarks.runner import CaseRunner


def training_loader(spec: dict[str, Any]):
    """Dense-mode training DataLoader of ``spec["root"]`` (train split) that draws samples with
    replacement without end: one iterator, so the workers keep prefetching across what would be
    epoch boundaries (a small synthetic set has only a few batches per epoch)."""
    from torch.utils.data import DataLoader, RandomSampler

    from dataloaders.kitti_loader import KittiDepth, LoaderConfig
    photo = spec.get("train_mode", "dense") != "dense"
    config = LoaderConfig(modality=spec["modality"], seed=spec["seed"], with_near=photo, require_gt=not photo,
                          pose_cache_dir=spec.get("pose_cache") if photo else None)
    dataset = KittiDepth(spec["root"], "train", config)
    sampler = RandomSampler(dataset, replacement=True, num_samples=10 ** 9,
                            generator=torch.Generator().manual_seed(spec["seed"]))
    loader = DataLoader(dataset, batch_size=spec["n_batch"], sampler=sampler, num_workers=spec["workers"],
                        pin_memory=spec["device"] == "cuda")
    return dataset, loader


def make_photo_step(model: torch.nn.Module, device: str, amp: str | None, train_mode: str, modality: str):
    """``step(batch)`` of a photometric mode: forward under autocast, ``DepthCompletionLoss`` (depth +
    photometric + smoothness, the paper's weights) in fp32, backward, Adam. Returns the loss."""
    from criteria import DepthCompletionLoss
    optimizer = torch.optim.Adam(model.parameters(), lr=LR)
    criterion = DepthCompletionLoss(train_mode)
    scaler = torch.amp.GradScaler("cuda", enabled=amp == "fp16" and device == "cuda")

    def step(batch: dict[str, torch.Tensor]) -> torch.Tensor:
        optimizer.zero_grad(set_to_none=True)
        with autocast_context(device, amp):
            pred = model(network_inputs(batch, modality))
        total, _ = criterion(pred.float(), batch)
        scaler.scale(total).backward()
        scaler.step(optimizer)
        scaler.update()
        return total.detach()
    return step


def _per_step(values: list[float]) -> dict[str, float]:
    if not values:
        return {"median_s": math.nan, "mean_s": math.nan}
    return {"median_s": statistics.median(values), "mean_s": sum(values) / len(values)}


MIN_STEPS = 3


def run_train_seconds(spec: dict[str, Any]) -> dict[str, Any]:
    """Training through the real loader for ``spec["seconds"]``: dense (masked MSE on ``gt``) or
    ``spec["train_mode"]`` sparse+photo (``DepthCompletionLoss`` with nearby frames and PnP poses);
    Adam; the loader's random crops/flips/jitter.

    samples/s counts the steps after the first one (which pays compile / autotuning / warm-up);
    ``data_per_step`` is the wait for the loader before a step, ``compute_per_step`` the step itself
    (host-to-device copies, forward, loss, backward, Adam; synchronised), both after the first step;
    ``data_wait_fraction`` is the share of the time spent waiting for the loader.
    """
    apply_backend_flags(spec)
    device, channels_last = spec["device"], spec.get("channels_last", False)
    train_mode = spec.get("train_mode", "dense")
    dataset, loader = training_loader(spec)
    model = build_model(spec["modality"], spec["layers"], device, spec["seed"], channels_last).train()
    if train_mode == "dense":
        dense_step = make_train_step(model, model, device, spec.get("amp"))
        keys = required_keys(spec["modality"]) + ("gt",)
        step = lambda tensors: dense_step(network_inputs(tensors, spec["modality"]), tensors["gt"])  # noqa: E731
    else:
        step = make_photo_step(model, device, spec.get("amp"), train_mode, spec["modality"])
        keys = None  # every tensor of the batch: images, nearby frames, poses, K, flags
    memory_format = torch.channels_last if channels_last else torch.contiguous_format
    memory = PeakMemory(device)
    memory.start()
    counters = {"steps": 0, "samples": 0, "wait_s": 0.0, "loss": math.nan, "image_hw": None}
    data_times, compute_times = [], []
    start = first_step_end = time.perf_counter()
    fetch_start = start
    for batch in loader:
        step_start = time.perf_counter()
        tensors = {key: (value.to(device, non_blocking=True).contiguous(memory_format=memory_format)
                         if value.dim() == 4 else value.to(device, non_blocking=True))
                   for key, value in batch.items() if isinstance(value, torch.Tensor) and (keys is None or key in keys)}
        if counters["steps"] > 0:
            data_times.append(step_start - fetch_start)
            counters["wait_s"] += step_start - fetch_start
            counters["samples"] += len(batch["name"])
        counters["loss"] = step(tensors).item()  # syncs
        counters["steps"] += 1
        counters["image_hw"] = list(tensors["gt" if train_mode == "dense" else "d"].shape[-2:])
        fetch_start = time.perf_counter()
        if counters["steps"] == 1:
            first_step_end = fetch_start
        else:
            compute_times.append(fetch_start - step_start)
        # at least MIN_STEPS steps whatever the load: the first is warm-up, per-step figures need two more
        if fetch_start - start >= spec["seconds"] and counters["steps"] >= MIN_STEPS:
            break
    elapsed = time.perf_counter() - first_step_end
    result = dict(counters, **memory.result())
    result.update(seconds=time.perf_counter() - start, first_step_s=first_step_end - start,
                  samples_per_s=counters["samples"] / elapsed if counters["samples"] else math.nan,
                  data_wait_fraction=counters["wait_s"] / elapsed if counters["samples"] else math.nan,
                  data_per_step=_per_step(data_times), compute_per_step=_per_step(compute_times),
                  n_dataset=len(dataset), train_mode=train_mode, workers=spec["workers"], n_batch=spec["n_batch"])
    if train_mode != "dense":
        result["pose_tables"] = bool(spec.get("pose_cache")) and (Path(spec["pose_cache"]) / "tables").is_dir()
    return result


def train_section(args, device: str, root: Path, runner: CaseRunner) -> dict[str, Any]:
    spec = dict(base_spec(args, device, "train_run"), root=str(root), seconds=args.train_seconds,
                workers=args.workers, amp=args.train_amp, channels_last=args.train_channels_last,
                train_mode=args.train_mode,
                pose_cache=None if args.train_pose_cache is None else str(args.train_pose_cache))
    return runner(spec, f"training for {args.train_seconds:g} s")
