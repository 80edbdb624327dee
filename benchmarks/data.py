"""The ``data`` section: the training loader with and without the pose cache, and PnP per pair.

Owns the data set of the data/train sections (``ensure_data_root``: --data-folder, else a small
synthetic set), the loader epochs (``loader_benchmark``: sparse only, photo without cache, cold
first epoch, second epoch, first epoch replayed), PnP timing (``pnp_benchmark``: SIFT, ORB) and
``data_section``.
"""
from __future__ import annotations

import argparse
import os
import statistics
import time
from pathlib import Path
from typing import Any, Callable, Iterator


def ensure_data_root(args: argparse.Namespace, scratch: Path) -> tuple[Path, str]:
    """The data set of the data/train sections: --data-folder, else a small synthetic set generated
    into --cache-dir (or ``scratch``). Returns (root, description)."""
    if args.data_folder is not None:
        return args.data_folder, str(args.data_folder)
    from synthetic import SyntheticConfig, ensure_synthetic_dataset
    cache_dir = args.cache_dir or scratch / "synthetic_kitti"
    config = small_synthetic_config(SyntheticConfig, args)
    root = Path(ensure_synthetic_dataset(cache_dir, config))
    return root, f"synthetic ({root})"


def small_synthetic_config(config_class: type, args: argparse.Namespace):
    """Two drives (one train, one val) of --synthetic-frames frames at --synthetic-hw: enough
    ground-truth frames (5..N-6) for the data section's epochs, cheap to generate."""
    height, width = args.synthetic_hw
    big = args.synthetic_frames * height * width > 10 ** 6  # else process start-up outweighs the work
    return config_class(n_drives=2, n_frames=args.synthetic_frames, height=height, width=width,
                        seed=args.seed, workers=2 if big and (os.cpu_count() or 1) > 1 else 1)


def loader_config(args: argparse.Namespace, with_near: bool, pose_cache_dir: Path | None,
                  n_samples: int | None):
    from dataloaders.kitti_loader import LoaderConfig
    return LoaderConfig(modality=args.modality, with_near=with_near,
                        pose_cache_dir=None if pose_cache_dir is None else str(pose_cache_dir),
                        max_samples=n_samples, seed=args.seed)


def time_loader_epoch(dataset, epoch: int, n_batch: int, n_workers: int) -> dict[str, Any]:
    """Iterate one epoch of ``dataset`` through a DataLoader; samples/s over the whole epoch
    (worker start-up included, as a training epoch pays it)."""
    from torch.utils.data import DataLoader
    dataset.set_epoch(epoch)
    loader = DataLoader(dataset, batch_size=n_batch, shuffle=False, num_workers=n_workers)
    start = time.perf_counter()
    n_samples = 0
    for batch in loader:
        n_samples += len(batch["name"])
    seconds = time.perf_counter() - start
    return {"epoch": epoch, "n_samples": n_samples, "seconds": seconds, "samples_per_s": n_samples / seconds}


def count_files(folder: Path) -> int:
    return sum(1 for path in folder.rglob("*") if path.is_file()) if folder.is_dir() else 0


def warm_page_cache(root: Path) -> int:
    """Read every file under ``root`` once, so no loader case pays the first disk read; bytes read."""
    return sum(len(path.read_bytes()) for path in root.rglob("*") if path.is_file())


def loader_benchmark(args: argparse.Namespace, root: Path, scratch: Path) -> dict[str, Any]:
    """Training loader in sparse+photo mode: no cache / cold / second epoch / first epoch replayed."""
    from dataloaders.kitti_loader import KittiDepth
    warm_page_cache(root)
    n_batch = min(args.batch_size, args.data_samples)
    cache_dir = scratch / "pose_cache"
    plain = KittiDepth(root, "train", loader_config(args, False, None, args.data_samples))
    no_cache = KittiDepth(root, "train", loader_config(args, True, None, args.data_samples))
    cached = KittiDepth(root, "train", loader_config(args, True, cache_dir, args.data_samples))
    results = {"sparse_only": time_loader_epoch(plain, 0, n_batch, args.workers),
               "photo_no_cache": time_loader_epoch(no_cache, 0, n_batch, args.workers),
               "photo_cold_epoch1": time_loader_epoch(cached, 0, n_batch, args.workers)}
    n_cached = count_files(cache_dir)
    results["photo_epoch2"] = time_loader_epoch(cached, 1, n_batch, args.workers)
    results["photo_epoch2"]["new_cache_entries"] = count_files(cache_dir) - n_cached
    results["photo_warm_replay_epoch1"] = time_loader_epoch(cached, 0, n_batch, args.workers)
    results["photo_warm_replay_epoch1"]["new_cache_entries"] = count_files(cache_dir) - n_cached - \
        results["photo_epoch2"]["new_cache_entries"]
    cold = results["photo_cold_epoch1"]["samples_per_s"]
    results["speedup_epoch2_vs_cold"] = results["photo_epoch2"]["samples_per_s"] / cold
    results["speedup_warm_replay_vs_cold"] = results["photo_warm_replay_epoch1"]["samples_per_s"] / cold
    results["near_window"] = cached.config.near_window
    results["n_batch"], results["n_workers"] = n_batch, args.workers
    return results


def pnp_pairs(dataset, n_pairs: int) -> Iterator[tuple]:
    """(rgb_cur H x W x 3 uint8, depth_cur H x W metres, rgb_near, K 3 x 3) of the first ``n_pairs``
    samples with their nearest following (else preceding) frame, full uncropped images."""
    from dataloaders.depth_io import read_depth_png, read_rgb
    for record in dataset.samples[:n_pairs]:
        if not record.near_frames:
            continue
        after = [f for f in record.near_frames if f > record.frame]
        near = min(after) if after else max(record.near_frames)
        yield (read_rgb(record.rgb_path), read_depth_png(record.sparse_path),
               read_rgb(record.near_rgb_path(near)), record.K)


def pnp_benchmark(args: argparse.Namespace, root: Path) -> dict[str, Any]:
    """Median seconds per PnP estimate (SIFT, ORB) over the first --pnp-pairs pairs; success rate."""
    from dataloaders.kitti_loader import KittiDepth
    from dataloaders.pose_estimator import METHODS, PoseEstimator
    dataset = KittiDepth(root, "train", loader_config(args, True, None, None))
    pairs = list(pnp_pairs(dataset, args.pnp_pairs))
    if not pairs:
        raise ValueError(f"{root}: no training sample has a nearby frame for PnP")
    results = {"image_hw": list(pairs[0][0].shape[:2]), "n_pairs": len(pairs)}
    for method in METHODS:
        estimator = PoseEstimator(method)
        estimator.estimate(*pairs[0])  # creates the OpenCV objects outside the timing
        times, n_success = [], 0
        for pair in pairs:
            start = time.perf_counter()
            n_success += bool(estimator.estimate(*pair).success)
            times.append(time.perf_counter() - start)
        results[method] = {"median_s": statistics.median(times), "min_s": min(times),
                           "success_rate": n_success / len(pairs)}
    return results


def data_section(args, root: Path, scratch: Path, log: Callable[[str], None]) -> dict[str, Any]:
    log("  timing the loader (sparse+photo, pose cache) ...")
    loader = loader_benchmark(args, root, scratch)
    log("  timing PnP (SIFT, ORB) ...")
    return {"loader": loader, "pnp": pnp_benchmark(args, root)}
