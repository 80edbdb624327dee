"""The ``train`` section: seconds of real dense-mode training through the loader.

Owns the endless training DataLoader (``training_loader``), the case worker ``run_train_seconds``
(samples/s after the first step, share of time waiting for data, peak memory) and
``train_section``.
"""
from __future__ import annotations

import math
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch

from benchmarks.common import PeakMemory, apply_backend_flags
from benchmarks.network import base_spec, build_model, make_train_step, network_inputs
from model import required_keys

if TYPE_CHECKING:
    from benchmarks.runner import CaseRunner


def training_loader(spec: dict[str, Any]):
    """Dense-mode training DataLoader of ``spec["root"]`` (train split) that draws samples with
    replacement without end: one iterator, so the workers keep prefetching across what would be
    epoch boundaries (a small synthetic set has only a few batches per epoch)."""
    from torch.utils.data import DataLoader, RandomSampler

    from dataloaders.kitti_loader import KittiDepth, LoaderConfig
    dataset = KittiDepth(spec["root"], "train", LoaderConfig(modality=spec["modality"], seed=spec["seed"]))
    sampler = RandomSampler(dataset, replacement=True, num_samples=10 ** 9,
                            generator=torch.Generator().manual_seed(spec["seed"]))
    loader = DataLoader(dataset, batch_size=spec["n_batch"], sampler=sampler, num_workers=spec["workers"],
                        pin_memory=spec["device"] == "cuda")
    return dataset, loader


def run_train_seconds(spec: dict[str, Any]) -> dict[str, Any]:
    """Dense-mode training (masked MSE on ``gt``, Adam; random crops/flips/jitter of the loader)
    through the real loader for ``spec["seconds"]``.

    samples/s counts the steps after the first one (which pays compile / autotuning / warm-up);
    ``data_wait_fraction`` is the share of that time spent waiting for the loader.
    """
    apply_backend_flags(spec)
    device, channels_last = spec["device"], spec.get("channels_last", False)
    dataset, loader = training_loader(spec)
    model = build_model(spec["modality"], spec["layers"], device, spec["seed"], channels_last).train()
    step = make_train_step(model, model, device, spec.get("amp"))
    keys = required_keys(spec["modality"]) + ("gt",)
    memory_format = torch.channels_last if channels_last else torch.contiguous_format
    memory = PeakMemory(device)
    memory.start()
    counters = {"steps": 0, "samples": 0, "wait_s": 0.0, "loss": math.nan, "image_hw": None}
    start = first_step_end = time.perf_counter()
    fetch_start = start
    for batch in loader:
        tensors = {key: batch[key].to(device, non_blocking=True).contiguous(memory_format=memory_format)
                   for key in keys}
        if counters["steps"] > 0:
            counters["wait_s"] += time.perf_counter() - fetch_start
            counters["samples"] += len(batch["name"])
        counters["loss"] = step(network_inputs(tensors, spec["modality"]), tensors["gt"]).item()  # syncs
        counters["steps"] += 1
        counters["image_hw"] = list(tensors["gt"].shape[-2:])
        fetch_start = time.perf_counter()
        if counters["steps"] == 1:
            first_step_end = fetch_start
        if fetch_start - start >= spec["seconds"]:
            break
    elapsed = time.perf_counter() - first_step_end
    result = dict(counters, **memory.result())
    result.update(seconds=time.perf_counter() - start, first_step_s=first_step_end - start,
                  samples_per_s=counters["samples"] / elapsed if counters["samples"] else math.nan,
                  data_wait_fraction=counters["wait_s"] / elapsed if counters["samples"] else math.nan,
                  n_dataset=len(dataset))
    return result


def train_section(args, device: str, root: Path, runner: CaseRunner) -> dict[str, Any]:
    spec = dict(base_spec(args, device, "train_run"), root=str(root), seconds=args.train_seconds,
                workers=args.workers, amp=args.train_amp, channels_last=args.train_channels_last)
    return runner(spec, f"training for {args.train_seconds:g} s")
