"""The ``data`` section: the training loader with and without the pose cache, and PnP per pair.

Owns the data set of the data/train sections (``ensure_data_root``: --data-folder, else a small
synthetic set), the loader epochs (``loader_benchmark``: sparse only, photo without cache, cold
first epoch, second epoch, first epoch replayed), PnP timing (``pnp_benchmark``: SIFT, ORB) and
``data_section``.

Also the ``poses`` section (``poses_section``, on real frames: a raw drive of symlinks made by
``link_pose_drive``): pairs/s per core of the per-pair path against per-frame feature reuse
(``feature_reuse_benchmark``, SIFT and ORB), the poses read back from a pose table against the
per-pair estimates (``table_identity``), sparse+photo samples/s of one loader worker with the
tables, without them and with a warm per-pair cache (``loader_with_tables_benchmark``), the
estimated precompute time of the KITTI train split on 16 cores, and SIFT vs ORB against OXTS
(``pose_accuracy``).
"""
from __future__ import annotations

import argparse
import os
import statistics
import time
from pathlib import Path
from typing import Any, Callable, Iterator

import numpy as np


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


# ============================================================================ poses: tables vs per-pair PnP

KITTI_TRAIN_FRAMES = 85_898  # KITTI depth-completion train split (both cameras)
KITTI_NEAR_FRAMES = 6  # the paper's window: t-3..t+3
NODE_CORES = 16


def link_pose_drive(drive_dir: Path, calib_dir: Path, n_frames: int, scratch: Path) -> Path:
    """A one-drive KITTI raw tree of symlinks (never copies): the first ``n_frames`` frames of
    ``drive_dir`` with an image_02 PNG and a Velodyne scan, and ``calib_dir``'s calibration.
    Returns the raw root."""
    import re
    date = calib_dir.name
    if not re.fullmatch(r"\d{4}_\d{2}_\d{2}", date):
        raise ValueError(f"--pose-calib {calib_dir}: expected a date folder (YYYY_MM_DD) with calib_*.txt")
    for name in ("calib_cam_to_cam.txt", "calib_velo_to_cam.txt"):
        if not (calib_dir / name).is_file():
            raise FileNotFoundError(f"--pose-calib {calib_dir}: no {name}")
    images, scans = drive_dir / "image_02" / "data", drive_dir / "velodyne_points" / "data"
    if not images.is_dir() or not scans.is_dir():
        raise FileNotFoundError(f"--pose-drive {drive_dir}: needs image_02/data and velodyne_points/data")
    frames = sorted(p.stem for p in images.glob("*.png") if (scans / f"{p.stem}.bin").is_file())[:n_frames]
    if len(frames) < 4:
        raise FileNotFoundError(f"--pose-drive {drive_dir}: fewer than 4 frames with an image and a scan")
    root = scratch / "pose_raw"
    drive = root / date / f"{date}_drive_0000_sync"
    for sub, suffix, folder in (("image_02/data", ".png", images), ("velodyne_points/data", ".bin", scans)):
        (drive / sub).mkdir(parents=True, exist_ok=True)
        for stem in frames:
            (drive / sub / f"{stem}{suffix}").symlink_to((folder / f"{stem}{suffix}").resolve())
    for name in ("calib_cam_to_cam.txt", "calib_velo_to_cam.txt"):
        (root / date / name).symlink_to((calib_dir / name).resolve())
    return root


def pose_dataset(args: argparse.Namespace, root: Path, scratch: Path, method: str, pose_cache: Path | None,
                 augment: bool = False):
    """The real drive as the sparse+photo training set (image_02, window 3; full-size frames,
    cropped to 352 x 1216 by the loader); nearby-frame PnP with ``method``."""
    from dataloaders.raw_loader import KittiRawDrives, SequenceConfig
    config = SequenceConfig(modality=args.modality, with_near=True, cameras=("image_02",), pose_method=method,
                            hflip=augment, jitter=0.1 if augment else 0.0, seed=args.seed,
                            holdout_fraction=0.0,  # no held-out val points: the same training frames in every case
                            pose_cache_dir=None if pose_cache is None else str(pose_cache),
                            projection_cache_dir=str(scratch / "pose_projected"))
    return KittiRawDrives(root, "train", config)


def _pairs(dataset) -> list[tuple[int, int]]:
    return [(index, near) for index, record in enumerate(dataset.samples) for near in record.near_frames]


def _rates(n_pairs: int, wall_s: float, cpu_s: float) -> dict[str, float]:
    return {"wall_s": wall_s, "cpu_s": cpu_s, "pairs_per_s": n_pairs / wall_s, "pairs_per_cpu_s": n_pairs / cpu_s,
            "wall_s_per_pair": wall_s / n_pairs, "cpu_s_per_pair": cpu_s / n_pairs}


def feature_reuse_benchmark(args: argparse.Namespace, root: Path, scratch: Path,
                            method: str) -> tuple[dict, list, dict]:
    """Per-pair path (the loader's: both images read and detected for every pair) against per-frame
    features (``compute_chunk``: each frame read and detected once), one process, one OpenCV thread
    ("per core"), same pairs; image reading included in both.

    Returns:
        (figures, per-frame [(key, PoseResult, static)], per-pair {key: PoseResult}).
    """
    import cv2
    from dataloaders.depth_io import read_rgb
    from dataloaders.pose_table import compute_chunk, group_samples, plan_chunks
    dataset = pose_dataset(args, root, scratch, method, None)
    dataset.project_all()  # the projected scans are a one-off cost of any use of the drive
    estimator = dataset._get_pose_estimator()
    pairs = _pairs(dataset)
    record = dataset.samples[0]
    warm_page_cache(root)
    threads = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        arrays = dataset._load_arrays(record)
        estimator.estimate(arrays["rgb"], arrays["d"], read_rgb(record.near_rgb_path(record.near_frames[0])),
                           record.K)  # creates the detector outside the timing
        per_pair, wall, cpu = {}, time.perf_counter(), time.process_time()
        for index, near in pairs:
            record = dataset.samples[index]
            K = np.asarray(record.K, dtype=np.float64)
            arrays = dataset._sparsify_input(record, dataset._load_arrays(record), K)
            per_pair[dataset.pair_key(record, near)] = estimator.estimate(
                arrays["rgb"], arrays["d"], read_rgb(record.near_rgb_path(near)), K)
        pair_rates = _rates(len(pairs), time.perf_counter() - wall, time.process_time() - cpu)
        per_frame, n_detections, wall, cpu = [], 0, time.perf_counter(), time.process_time()
        for indices in group_samples(dataset).values():
            for chunk in plan_chunks(dataset, indices, set(), args.pose_chunk_frames):
                results, stats = compute_chunk(dataset, estimator, chunk)
                per_frame += results
                n_detections += stats["n_detections"]
        frame_rates = _rates(len(pairs), time.perf_counter() - wall, time.process_time() - cpu)
    finally:
        cv2.setNumThreads(threads)
    identical = sum(1 for key, result, _ in per_frame if _same_result(result, per_pair[key]))
    frame_rates["detections_per_pair"] = n_detections / len(pairs)
    return {"method": method, "n_frames": len(dataset.samples), "n_pairs": len(pairs),
            "image_hw": list(arrays["rgb"].shape[:2]), "per_pair": pair_rates, "per_frame": frame_rates,
            "speedup_per_core": pair_rates["cpu_s_per_pair"] / frame_rates["cpu_s_per_pair"],
            "speedup_wall": pair_rates["wall_s_per_pair"] / frame_rates["wall_s_per_pair"],
            "identical_fraction": identical / len(pairs),
            "success_rate": sum(r.success for _, r, _ in per_frame) / len(pairs)}, per_frame, per_pair


def _same_result(a, b) -> bool:
    return bool(np.array_equal(a.T, b.T) and (a.success, a.n_matches, a.n_inliers, a.reason)
                == (b.success, b.n_matches, b.n_inliers, b.reason))


def write_tables(dataset, results: list, cache_dir: Path) -> None:
    """Per-frame results into the dataset's pose tables under ``cache_dir`` (as precompute_poses.py writes)."""
    from dataloaders.pose_table import PoseTableWriter, TABLE_DIR, table_header, table_name
    record = dataset.samples[0]
    settings = dataset._get_pose_estimator().settings()
    header = table_header(record.drive, record.camera, dataset.config.pose_method, None, settings)
    PoseTableWriter(cache_dir / TABLE_DIR / table_name(record.drive, record.camera, dataset.config.pose_method),
                    header).append(results)


def table_identity(dataset, per_pair: dict) -> float:
    """Share of the pairs whose pose read back through the loader's tables (``PoseTables``) equals,
    bit for bit, the per-pair estimate."""
    tables = dataset._get_pose_tables()
    pairs = _pairs(dataset)
    same = 0
    for index, near in pairs:
        record = dataset.samples[index]
        key = dataset.pair_key(record, near)
        tabled = tables.lookup(record.drive, record.camera, key)
        same += tabled is not None and _same_result(tabled, per_pair[key])
    return same / len(pairs)


def time_samples(datasets: dict[str, Any], indices: list[int], epoch: int = 0) -> dict[str, dict[str, Any]]:
    """Wall seconds of ``dataset[i]`` (one process: one loader worker) for each of ``datasets`` on the
    same samples, interleaved (sample by sample, the cases in turn) so that a varying machine load
    hits every case alike: per case median and mean wall seconds per sample, samples/s, and the mean
    CPU seconds of this process per sample (what a loaded machine inflates least)."""
    times: dict[str, list[float]] = {name: [] for name in datasets}
    cpu_times: dict[str, list[float]] = {name: [] for name in datasets}
    for dataset in datasets.values():
        dataset.set_epoch(epoch)
    for index in indices:
        for name, dataset in datasets.items():
            start, cpu_start = time.perf_counter(), time.process_time()
            sample = dataset[index]
            times[name].append(time.perf_counter() - start)
            cpu_times[name].append(time.process_time() - cpu_start)
    out = {}
    for name, values in times.items():
        mean = sum(values) / len(values)
        out[name] = {"n_samples": len(values), "median_s": statistics.median(values), "mean_s": mean,
                     "max_s": max(values), "samples_per_s": 1.0 / mean,
                     "cpu_mean_s": sum(cpu_times[name]) / len(values), "image_hw": list(sample["rgb"].shape[-2:])}
    return out


def loader_with_tables_benchmark(args: argparse.Namespace, root: Path, scratch: Path, table_dir: Path) -> dict:
    """sparse+photo samples per second of one loader worker (one process, one OpenCV thread) at the
    loader's 352 x 1216 crop, with training's augmentation: with the pose tables, without any pose
    store (PnP every sample) and with a warm per-pair cache (every draw cached by an untimed pass)."""
    import cv2
    threads = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        pair_cache = scratch / "pose_pair_cache"
        datasets = {"with_table": pose_dataset(args, root, scratch, "sift", table_dir, augment=True),
                    "without_table": pose_dataset(args, root, scratch, "sift", None, augment=True),
                    "per_pair_cache": pose_dataset(args, root, scratch, "sift", pair_cache, augment=True)}
        n = min(args.pose_samples, len(datasets["with_table"]))
        indices = [int(i) for i in np.linspace(0, len(datasets["with_table"]) - 1, n).round()]
        time_samples({"per_pair_cache": datasets["per_pair_cache"]}, indices)  # caches exactly these draws
        for dataset in datasets.values():
            dataset[indices[0]]  # detector, calibration and table loaded outside the timing
        out = time_samples(datasets, indices)
        tables = datasets["with_table"]._get_pose_tables()
        out["with_table"]["table_hits"], out["with_table"]["table_misses"] = tables.n_hits, tables.n_misses
        out["per_pair_cache"]["cache_entries"] = count_files(pair_cache)
    finally:
        cv2.setNumThreads(threads)
    out["opencv_threads"] = 1
    return out


def pose_accuracy(oxts_root: Path) -> dict[str, Any]:
    """SIFT and ORB against the OXTS motion on real frames (scripts/evaluate_pose.py, offsets 1-3)."""
    from scripts.evaluate_pose import evaluate_real
    out = {}
    for method in ("sift", "orb"):
        ns = argparse.Namespace(realdata=oxts_root, camera="image_02", offsets=[1, 2, 3], both_directions=False,
                                method=method, min_inliers=None)
        start = time.perf_counter()
        drives = evaluate_real(ns)
        out[method] = {drive: {"n_pairs": summary["n_pairs"],
                               **{ref: {k: summary[ref][k] for k in ("success_rate", "median_rot_err_deg",
                                                                      "median_trans_err_rel", "p90_rot_err_deg",
                                                                      "p90_trans_err_rel")}
                                  for ref in ("oxts_velocity", "oxts_gps")}}
                       for drive, summary in drives.items()}
        out[method]["seconds"] = time.perf_counter() - start
    return out


def poses_section(args: argparse.Namespace, scratch: Path, log: Callable[[str], None]) -> dict[str, Any]:
    """Feature reuse (SIFT, ORB), tables vs per-pair estimates, loader samples/s with and without the
    tables, the estimated KITTI precompute time and ORB vs SIFT accuracy against OXTS."""
    root = link_pose_drive(args.pose_drive, args.pose_calib, args.pose_n_frames, scratch)
    out: dict[str, Any] = {"drive": str(args.pose_drive), "load_avg_start": list(os.getloadavg())}
    for method in ("sift", "orb"):
        log(f"  per-pair vs per-frame features, {method} ...")
        figures, per_frame, per_pair = feature_reuse_benchmark(args, root, scratch, method)
        if method == "sift":  # the loader's tables below hold these poses
            table_dir = scratch / "pose_tables_cache"
            dataset = pose_dataset(args, root, scratch, method, table_dir)
            write_tables(dataset, per_frame, table_dir)
            figures["table_identical_fraction"] = table_identity(dataset, per_pair)
        out[method] = figures
    sift = out["sift"]
    n_pairs = KITTI_TRAIN_FRAMES * KITTI_NEAR_FRAMES
    out["kitti_estimate"] = {
        "frames": KITTI_TRAIN_FRAMES, "near_frames": KITTI_NEAR_FRAMES, "pairs": n_pairs, "cores": NODE_CORES,
        "hours": n_pairs * sift["per_frame"]["cpu_s_per_pair"] / NODE_CORES / 3600,
        "hours_by_wall": n_pairs * sift["per_frame"]["wall_s_per_pair"] / NODE_CORES / 3600,
        "hours_per_pair_path": n_pairs * sift["per_pair"]["cpu_s_per_pair"] / NODE_CORES / 3600,
        "assumes": "SIFT; this run's per-frame CPU seconds per pair on one core, 16 processes scaling linearly"}
    log("  loader samples/s: with the tables, without, with the per-pair cache ...")
    out["loader"] = loader_with_tables_benchmark(args, root, scratch, scratch / "pose_tables_cache")
    if args.oxts_data is not None and args.oxts_data.is_dir():
        log("  SIFT vs ORB against OXTS ...")
        out["accuracy"] = pose_accuracy(args.oxts_data)
    else:
        out["accuracy"] = {"skipped": f"no OXTS frames at {args.oxts_data}"}
    out["load_avg_end"] = list(os.getloadavg())
    return out
