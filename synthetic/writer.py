"""Writing the KITTI layout (docs/conventions.md): one drive rendered, scanned and written
(``generate_drive``), poses and calibration files, the depth_selection crops, density report,
the whole dataset (``generate_dataset``, optionally in worker processes) and its cached entry
point (``ensure_synthetic_dataset``); ``read_poses`` reads the poses files back."""
from __future__ import annotations

import hashlib
import json
import math
import os
import re
import shutil
import signal
import socket
import threading
import time
from concurrent.futures import ProcessPoolExecutor
from contextlib import contextmanager
from dataclasses import asdict, dataclass
from multiprocessing import get_context
from pathlib import Path

import cv2
import numpy as np

from dataloaders.calibration import write_cam_to_cam, write_rigid
from dataloaders.depth_io import (atomic_write_bytes, read_depth_png, read_rgb, write_depth_png, write_intrinsics_txt,
                                  write_rgb)

from .config import (COMPLETE_MARKER, GENERATOR_VERSION, GT_FRAME_MARGIN, GT_TOLERANCE_MAX_M, GT_TOLERANCE_MIN_M,
                     GT_TOLERANCE_REL, KITTI_DATE_INTRINSICS, STEREO_BASELINE_M, LidarConfig, SyntheticConfig,
                     camera_offset, crop_window, date_intrinsics, lidar_to_camera)
from .geometry import _inv_rigid, _rotate
from .lidar import accumulate_gt, gt_tolerance, lidar_scan, project_nearest
from .renderer import View, render_view, surface_depth
from .scene import build_drive_scene


def _write_uint8_png(path: Path, image: np.ndarray) -> None:
    """Write an H x W uint8 image as PNG (atomically: temp file + rename; synced with the whole set)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    ok, encoded = cv2.imencode(".png", np.ascontiguousarray(image, dtype=np.uint8))
    if not ok:
        raise OSError(f"cannot write image: {path}")
    atomic_write_bytes(path, encoded.tobytes(), ".tmp.png", durable=False)


def _write_poses(path: Path, poses: np.ndarray) -> None:
    """One camera-to-world 3 x 4 per line (12 numbers, row-major)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("".join(" ".join(f"{v:.9e}" for v in T[:3].ravel()) + "\n" for T in poses))


def read_poses(path: str | os.PathLike) -> np.ndarray:
    """Read ``poses_image_0X.txt``: N x 4 x 4 camera-to-world transforms."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"poses file not found: {path}")
    rows = np.loadtxt(path, ndmin=2)
    if rows.shape[1] != 12:
        raise ValueError(f"{path}: each line must hold 12 numbers (a 3 x 4 pose), found {rows.shape[1]}")
    out = np.tile(np.eye(4), (len(rows), 1, 1))
    out[:, :3, :] = rows.reshape(-1, 3, 4)
    return out


@dataclass(frozen=True)
class DriveJob:
    config: SyntheticConfig
    index: int
    name: str
    date: str
    split: str
    K: tuple
    out_root: str


def _frame_name(frame: int) -> str:
    """KITTI frame file name: 10-digit zero-padded index + .png."""
    return f"{frame:010d}.png"


def drive_paths(root: Path, split: str, date: str, drive: str, camera: int) -> dict[str, Path]:
    """Folders of one drive and camera in the dataset layout (docs/conventions.md)."""
    cam = f"image_{camera:02d}"
    return {
        "rgb": root / "kitti_raw" / date / drive / cam / "data",
        "velodyne_raw": root / "data_depth_velodyne" / split / drive / "proj_depth" / "velodyne_raw" / cam,
        "groundtruth": root / "data_depth_annotated" / split / drive / "proj_depth" / "groundtruth" / cam,
        "dense": root / "synthetic_extras" / drive / "dense_depth" / cam,
        "beam_index": root / "synthetic_extras" / drive / "beam_index" / cam,
        "poses": root / "synthetic_extras" / drive / f"poses_{cam}.txt",
        "velodyne_bin": root / "kitti_raw" / date / drive / "velodyne_points" / "data",
    }


def count_see_through(points_cam: np.ndarray, view: View) -> int:
    """Number of camera-frame points (n x 3, projected into ``view``) lying behind the visible
    surface along their camera ray by more than the GT tolerance: LiDAR parallax see-through."""
    K = view.K
    z = points_cam[:, 2]
    u = K[0, 0] * points_cam[:, 0] / z + K[0, 2]
    v = K[1, 1] * points_cam[:, 1] / z + K[1, 2]
    z_surf = surface_depth(view, u, v)
    return int(np.count_nonzero(np.isfinite(z_surf) & (z - z_surf > gt_tolerance(z_surf))))


def _density_counts(raw: np.ndarray, gt: np.ndarray, dense: np.ndarray, crop: tuple[int, int, int, int],
                    v_top: int, n_see_through: int) -> dict[str, float]:
    top, left, hc, wc = crop

    def frac(a, region):
        return float(np.count_nonzero(region(a) > 0))

    full = lambda a: a  # noqa: E731
    cropped = lambda a: a[top:top + hc, left:left + wc]  # noqa: E731
    bottom = lambda a: a[v_top:]  # noqa: E731
    return {"velodyne_raw_full": frac(raw, full), "velodyne_raw_crop": frac(raw, cropped),
            "groundtruth_full": frac(gt, full), "groundtruth_crop": frac(gt, cropped),
            "groundtruth_bottom": frac(gt, bottom), "dense_full": frac(dense, full), "dense_crop": frac(dense, cropped),
            "velodyne_see_through": float(n_see_through)}


def generate_drive(job: DriveJob) -> dict:
    """Render, scan and write one drive; returns pixel counts for the density report."""
    cfg = job.config
    lidar = cfg.resolved_lidar()
    hw = (cfg.height, cfg.width)
    K = np.array(job.K)
    root = Path(job.out_root)
    scene = build_drive_scene([cfg.seed, job.index, 0], cfg.n_frames, cfg.moving_cars, cfg.scene_range_m)
    states = [scene.state(k, cfg.scene_range_m) for k in range(cfg.n_frames)]
    scans = [lidar_scan(states[k], scene.road, scene.poses[k], lidar,
                        np.random.default_rng([cfg.seed, job.index, 1, k]), cfg.velodyne_bin, scene.s_cam[k])
             for k in range(cfg.n_frames)]
    paths2 = drive_paths(root, job.split, job.date, job.name, 2)
    if cfg.velodyne_bin:
        for k, scan in enumerate(scans):
            out = np.concatenate([scan.velo, scan.reflectance[:, None]], 1).astype(np.float32)
            path = paths2["velodyne_bin"] / f"{k:010d}.bin"
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_bytes(out.tobytes())
    T_velo_cam2 = lidar_to_camera(lidar)
    crop = crop_window(hw)
    v_top = int(np.clip(math.floor(K[1, 2] - K[1, 1] * math.tan(math.radians(lidar.elev_max_deg))), 0, hw[0]))
    counts: dict[str, float] = {}
    n_gt = 0
    for camera in ((2, 3) if cfg.stereo else (2,)):
        paths = drive_paths(root, job.split, job.date, job.name, camera)
        T_cam_from_cam2 = camera_offset(camera)
        poses = scene.poses @ _inv_rigid(T_cam_from_cam2)
        _write_poses(paths["poses"], poses)
        T_velo_cam = T_cam_from_cam2 @ T_velo_cam2
        for k in range(cfg.n_frames):
            view = render_view(states[k], scene.road, poses[k], K, hw, cfg.max_depth_m, scene.s_cam[k])
            write_rgb(paths["rgb"] / _frame_name(k), view.rgb, durable=False)
            write_depth_png(paths["dense"] / _frame_name(k), view.depth, durable=False)
            if not GT_FRAME_MARGIN <= k < cfg.n_frames - GT_FRAME_MARGIN:
                continue
            fwd = scans[k].forward
            pts = _rotate(scans[k].velo[fwd], T_velo_cam[:3, :3]) + T_velo_cam[:3, 3]
            raw, (beam,), win = project_nearest(pts, [scans[k].beam[fwd] + 1], K, hw)
            window = scans[k - GT_FRAME_MARGIN:k + GT_FRAME_MARGIN + 1]
            gt = accumulate_gt(window, view, cfg.max_depth_m)
            write_depth_png(paths["velodyne_raw"] / _frame_name(k), raw, durable=False)
            write_depth_png(paths["groundtruth"] / _frame_name(k), gt, durable=False)
            _write_uint8_png(paths["beam_index"] / _frame_name(k), beam.astype(np.uint8))
            n_see = count_see_through(pts[win], view)
            for key, val in _density_counts(raw, gt, view.depth, crop, v_top, n_see).items():
                counts[key] = counts.get(key, 0.0) + val
            n_gt += 1
    return {"name": job.name, "date": job.date, "split": job.split, "n_frames": cfg.n_frames,
            "speed_m_per_frame": round(scene.speed, 6), "n_gt_frames": n_gt, "counts": counts,
            "n_static_primitives": len(scene.static), "v_top": v_top}


# =========================================================================== dataset

def drive_plan(config: SyntheticConfig) -> list[dict]:
    """Name, date and split of every drive: dates cycle, the last ~val_fraction drives are val."""
    dates = list(KITTI_DATE_INTRINSICS)[:config.n_dates]
    n_val = min(config.n_drives - 1, max(1, round(config.val_fraction * config.n_drives)))
    plan = []
    for i in range(config.n_drives):
        date = dates[i % len(dates)]
        plan.append({"index": i, "date": date, "name": f"{date}_drive_{i + 1:04d}_sync",
                     "split": "val" if i >= config.n_drives - n_val else "train"})
    return plan


def _write_calibration(root: Path, date: str, K: np.ndarray, image_hw: tuple[int, int], lidar: LidarConfig) -> None:
    """calib_cam_to_cam.txt (cameras 0/2 at the same place, 1/3 STEREO_BASELINE_M to the right)
    and calib_velo_to_cam.txt (LiDAR mounting) of one date."""
    P_left = np.hstack([K, np.zeros((3, 1))])
    P_right = np.hstack([K, K @ np.array([[-STEREO_BASELINE_M], [0.0], [0.0]])])
    folder = root / "kitti_raw" / date
    write_cam_to_cam(folder / "calib_cam_to_cam.txt", {0: P_left, 1: P_right, 2: P_left, 3: P_right}, image_hw)
    write_rigid(folder / "calib_velo_to_cam.txt", lidar_to_camera(lidar))


def _write_depth_selection(root: Path, plan: list[dict], config: SyntheticConfig,
                           Ks: dict[str, np.ndarray]) -> tuple[int, int]:
    """val_selection_cropped and test_depth_completion_anonymous from alternating val GT frames,
    bottom/centre-cropped to multiples of 32 with the intrinsics adjusted."""
    from inverse_warp import crop_intrinsics  # torch-importing module; main process only
    hw = (config.height, config.width)
    top, left, hc, wc = crop_window(hw)
    frames = [(d, k) for d in plan if d["split"] == "val"
              for k in range(GT_FRAME_MARGIN, config.n_frames - GT_FRAME_MARGIN)]
    sel_root = root / "depth_selection" / "val_selection_cropped"
    test_root = root / "depth_selection" / "test_depth_completion_anonymous"
    n_sel = n_test = 0
    for i, (d, k) in enumerate(frames):
        paths = drive_paths(root, "val", d["date"], d["name"], 2)
        crop = lambda a: a[top:top + hc, left:left + wc]  # noqa: E731
        rgb = crop(read_rgb(paths["rgb"] / _frame_name(k), hw))
        raw = crop(read_depth_png(paths["velodyne_raw"] / _frame_name(k), hw))
        K = crop_intrinsics(Ks[d["date"]], top, left)
        if i % 2 == 0:
            stem, fr = d["name"], f"{k:010d}"
            write_rgb(sel_root / "image" / f"{stem}_image_{fr}_image_02.png", rgb, durable=False)
            write_depth_png(sel_root / "velodyne_raw" / f"{stem}_velodyne_raw_{fr}_image_02.png", raw, durable=False)
            gt = crop(read_depth_png(paths["groundtruth"] / _frame_name(k), hw))
            write_depth_png(sel_root / "groundtruth_depth" / f"{stem}_groundtruth_depth_{fr}_image_02.png", gt,
                            durable=False)
            dense = crop(read_depth_png(paths["dense"] / _frame_name(k), hw))
            write_depth_png(sel_root / "dense_depth_synthetic" / f"{stem}_dense_depth_{fr}_image_02.png", dense,
                            durable=False)
            write_intrinsics_txt(sel_root / "intrinsics" / f"{stem}_image_{fr}_image_02.txt", K, durable=False)
            n_sel += 1
        else:
            name = f"{n_test:010d}"
            write_rgb(test_root / "image" / f"{name}.png", rgb, durable=False)
            write_depth_png(test_root / "velodyne_raw" / f"{name}.png", raw, durable=False)
            write_intrinsics_txt(test_root / "intrinsics" / f"{name}.txt", K, durable=False)
            n_test += 1
    return n_sel, n_test


def measured_densities(results: list[dict], config: SyntheticConfig) -> dict[str, float]:
    """Mean valid-pixel fractions over all GT frames (image_02 and image_03 alike)."""
    h, w = config.height, config.width
    _, _, hc, wc = crop_window((h, w))
    total = {}
    n = sum(r["n_gt_frames"] for r in results)
    for r in results:
        for key, val in r["counts"].items():
            total[key] = total.get(key, 0.0) + val
    v_top = results[0]["v_top"]
    area = {"full": h * w, "crop": hc * wc, "bottom": (h - v_top) * w}
    out = {}
    for key, val in sorted(total.items()):
        if key == "velodyne_see_through":
            out["velodyne_see_through_of_points"] = round(val / max(total["velodyne_raw_full"], 1.0), 6)
        else:
            out[key] = round(val / (n * area[key.rsplit("_", 1)[1]]), 6)
    out["bottom_part_first_row"] = v_top
    return out


def generate_dataset(out_dir: str | os.PathLike, config: SyntheticConfig | None = None,
                     progress: bool = False) -> dict:
    """Generate the whole dataset under ``out_dir`` (must be empty or absent). Returns the info
    dict that is also written to ``out_dir/dataset_info.json``. ``progress``: a progress bar over the
    drives (stderr)."""
    config = config or SyntheticConfig()
    config.validate()
    root = Path(out_dir)
    if root.exists() and any(root.iterdir()):
        raise ValueError(f"output folder {root} is not empty; choose a new folder")
    root.mkdir(parents=True, exist_ok=True)
    hw = (config.height, config.width)
    lidar = config.resolved_lidar()
    plan = drive_plan(config)
    Ks = {d: date_intrinsics(d, hw) for d in sorted({p["date"] for p in plan})}
    for date, K in Ks.items():
        _write_calibration(root, date, K, hw, lidar)
    jobs = [DriveJob(config, p["index"], p["name"], p["date"], p["split"], tuple(map(tuple, Ks[p["date"]])), str(root))
            for p in plan]
    n_workers = min(config.workers, len(jobs))
    from tqdm import tqdm
    bar = tqdm(total=len(jobs), desc="generating synthetic drives", unit="drive", disable=not progress)
    if n_workers > 1:
        with ProcessPoolExecutor(max_workers=n_workers, mp_context=get_context("spawn")) as pool:
            results = []
            for result in pool.map(generate_drive, jobs):  # in order: the bar moves as drives complete
                results.append(result)
                bar.update()
    else:
        results = []
        for job in jobs:
            results.append(generate_drive(job))
            bar.update()
    bar.close()
    n_sel, n_test = _write_depth_selection(root, plan, config, Ks)
    top, left, hc, wc = crop_window(hw)
    info = {
        "generator": "dataloaders.synthetic_kitti", "generator_version": GENERATOR_VERSION,
        "config": config.identity(), "seed": config.seed, "image_hw": list(hw),
        "crop": {"top": top, "left": left, "height": hc, "width": wc},
        "lidar": asdict(lidar), "max_depth_m": config.max_depth_m,
        "gt_tolerance": {"relative": GT_TOLERANCE_REL, "min_m": GT_TOLERANCE_MIN_M, "max_m": GT_TOLERANCE_MAX_M},
        "gt_frames": f"{GT_FRAME_MARGIN}..N-{GT_FRAME_MARGIN + 1}",
        "intrinsics": {d: np.round(K, 6).tolist() for d, K in Ks.items()},
        "drives": [{k: r[k] for k in ("name", "date", "split", "n_frames", "speed_m_per_frame")} for r in results],
        "n_val_selection": n_sel, "n_test_anonymous": n_test,
        "densities": measured_densities(results, config),
    }
    (root / "dataset_info.json").write_text(json.dumps(info, indent=2, sort_keys=True) + "\n")
    return info


def config_hash(config: SyntheticConfig) -> str:
    """16 hex digits identifying the generated bytes of ``config`` (workers excluded)."""
    return hashlib.sha256(json.dumps(config.identity(), sort_keys=True).encode()).hexdigest()[:16]


TEMP_PREFIX = ".synthetic_kitti_"
LEGACY_TEMP_MAX_AGE_S = 3600.0  # temp folders without an owner (older versions) untouched this long are stale


def _host_tag() -> str:
    return re.sub(r"[^A-Za-z0-9-]", "-", socket.gethostname()) or "host"


def _process_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process
        return True
    return True


def remove_stale_temp_folders(cache: Path) -> list[Path]:
    """Remove the temporary folders of generations that died (SIGKILL, power loss) in ``cache``.

    A temporary folder is named ``.synthetic_kitti_<hash>.<host>.<pid>.<random>``: it is stale when that
    process no longer runs on this host (folders of other hosts are left alone). Folders of older
    versions (``.synthetic_kitti_<hash>.<random>``) are stale once untouched for an hour.
    """
    removed = []
    for folder in cache.glob(TEMP_PREFIX + "*"):
        parts = folder.name[1:].split(".")
        if not folder.is_dir():
            continue
        if len(parts) == 4 and parts[2].isdigit():
            stale = parts[1] == _host_tag() and not _process_alive(int(parts[2]))
        elif len(parts) == 2:
            try:
                newest = max([folder.stat().st_mtime] + [child.stat().st_mtime for child in folder.iterdir()])
            except OSError:
                continue
            stale = time.time() - newest > LEGACY_TEMP_MAX_AGE_S
        else:
            continue
        if stale:
            shutil.rmtree(folder, ignore_errors=True)
            removed.append(folder)
    return removed


@contextmanager
def _sigterm_exits():
    """While generating: SIGTERM raises SystemExit(143) (in the main thread), so that the temporary
    folder is removed on the way out instead of being left behind."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def _exit(signum, frame):
        raise SystemExit(128 + signum)

    previous = signal.signal(signal.SIGTERM, _exit)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous if previous is not None else signal.SIG_DFL)


def synthetic_dataset_status(cache_dir: str | os.PathLike, config: SyntheticConfig | None = None
                             ) -> tuple[Path, bool]:
    """(the folder of ``config``'s dataset under ``cache_dir``, whether it is complete there already, i.e.
    whether ``ensure_synthetic_dataset`` will reuse it rather than generate it). Reads only."""
    config = config or SyntheticConfig()
    final = Path(cache_dir) / f"synthetic_kitti_{config_hash(config)}"
    marker = final / COMPLETE_MARKER
    return final, marker.is_file() and marker.read_text() == json.dumps(config.identity(), sort_keys=True)


def ensure_synthetic_dataset(cache_dir: str | os.PathLike, config: SyntheticConfig | None = None,
                             progress: bool = False) -> Path:
    """The dataset for ``config`` under ``cache_dir``, generated on first use (``progress``: with a
    progress bar over the drives).

    Generation goes to a temporary folder that is renamed into place once complete (with a marker
    holding the config), so an interrupted run never leaves a half-written dataset behind. Ctrl-C and
    SIGTERM remove the temporary folder; one left by a killed process is removed by the next call.
    """
    config = config or SyntheticConfig()
    config.validate()
    cache = Path(cache_dir)
    cache.mkdir(parents=True, exist_ok=True)
    remove_stale_temp_folders(cache)
    identity = json.dumps(config.identity(), sort_keys=True)
    final = cache / f"synthetic_kitti_{config_hash(config)}"
    marker = final / COMPLETE_MARKER
    if marker.is_file() and marker.read_text() == identity:
        return final
    if final.exists():  # left by an incompatible or foreign run: regenerate
        shutil.rmtree(final)
    # os.mkdir with 0777 less the umask: tempfile.mkdtemp makes it 0700, and the rename would keep a
    # shared --cache-dir unreadable by the user's group.
    tmp = cache / f".{final.name}.{_host_tag()}.{os.getpid()}.{os.urandom(4).hex()}"
    os.mkdir(tmp, 0o777)
    try:
        with _sigterm_exits():
            generate_dataset(tmp, config, progress=progress)
            os.sync()  # every file on disk before the marker and the rename (the writers skip a per-file fsync)
            (tmp / COMPLETE_MARKER).write_text(identity)
            try:
                os.rename(tmp, final)
            except OSError:
                if not (marker.is_file() and marker.read_text() == identity):  # not a concurrent twin
                    raise
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    return final
