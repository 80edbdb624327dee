"""Self-supervised targets from a raw recording: each frame's LiDAR plus its neighbours' scans.

    python scripts/accumulate_lidar.py --drive RAW/2011_09_26/2011_09_26_drive_0001_sync --out data/udacity_acc
    python scripts/accumulate_lidar.py --drive DRIVE --out OUT --window 5 --val-frames 4 --workers 2

KITTI built its semi-dense ground truth by accumulating the LiDAR scans of frames t-5..t+5 into frame
t and removing what disagreed with stereo. This does the same with nothing but the recording: the
scans of the frames within ``--window`` are moved into frame t by the PnP-RANSAC pose between the two
images (``dataloaders.pose_estimator``, the pose the photometric loss uses), projected, and a moved
point is kept only if a point of frame t's own scan within ``--radius`` pixels has a depth within
``--tolerance`` of it (this drops occluded points seen from the other viewpoint, moving objects and
bad poses, the jobs KITTI's stereo check did). The result is about 2-3x denser than one scan and
fills the gaps between scan lines; no ground truth, no labels.

Writes the official depth-completion layout (docs/conventions.md), so the usual loader and
``-m dense`` train on it:
    OUT/data_depth_velodyne/{train,val}/<drive>/proj_depth/velodyne_raw/image_02/<frame>.png   one scan
    OUT/data_depth_annotated/{train,val}/<drive>/proj_depth/groundtruth/image_02/<frame>.png   accumulated
    OUT/kitti_raw/<date>/<drive>/image_02/data/<frame>.png (links) and the date's calib_*.txt (links)
    OUT/accumulation.json                                                                     settings, counts
The last ``--val-frames`` frames form the val split (their targets use only val frames, so no
training frame's scan is ever a val target).
"""
from __future__ import annotations

import argparse
import json
import os
import sys
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

CAMERA = "image_02"


def project_scans(drive: Path, calib_dir: Path) -> tuple[dict[int, Path], dict[int, np.ndarray], np.ndarray]:
    """(frame -> image path, frame -> H x W sparse depth in metres, 3 x 3 K) of ``drive``'s image_02."""
    from dataloaders.calibration import image_size, read_intrinsics, velo_to_image
    from dataloaders.velodyne import load_velodyne_bin, project_velodyne
    cam_to_cam, velo_to_cam = calib_dir / "calib_cam_to_cam.txt", calib_dir / "calib_velo_to_cam.txt"
    for path in (cam_to_cam, velo_to_cam):
        if not path.is_file():
            raise FileNotFoundError(f"calibration {path} not found (give --calib-dir)")
    images = {int(p.stem): p for p in sorted((drive / CAMERA / "data").glob("*.png"))}
    scans = {int(p.stem): p for p in sorted((drive / "velodyne_points" / "data").glob("*.bin"))}
    frames = sorted(set(images) & set(scans))
    if len(frames) < 2:
        raise FileNotFoundError(f"--drive {drive}: fewer than 2 frames with both {CAMERA}/data/*.png and "
                                "velodyne_points/data/*.bin")
    P = velo_to_image(cam_to_cam, velo_to_cam, CAMERA)
    hw = image_size(cam_to_cam, CAMERA)
    depths = {f: project_velodyne(load_velodyne_bin(scans[f]), P, hw) for f in frames}
    return {f: images[f] for f in frames}, depths, read_intrinsics(cam_to_cam, CAMERA)


def move_scan(depth_near: np.ndarray, T_cur_to_near: np.ndarray, K: np.ndarray) -> np.ndarray:
    """A nearby frame's sparse depth (H x W metres) seen from the current frame (H x W metres, nearest
    point per pixel, 0 = none). ``T_cur_to_near`` maps current-camera points into the nearby camera."""
    from dataloaders.pose_estimator import backproject
    height, width = depth_near.shape
    v, u = np.nonzero(depth_near > 0)
    points = backproject(np.stack([u, v], axis=1).astype(np.float64), depth_near[v, u].astype(np.float64), K)
    T = np.linalg.inv(T_cur_to_near)  # near -> current
    points = points @ T[:3, :3].T + T[:3, 3]
    z = points[:, 2]
    front = z > 0.5
    uv = points[front] @ np.asarray(K, dtype=np.float64).T
    cols, rows = np.round(uv[:, 0] / uv[:, 2]).astype(int), np.round(uv[:, 1] / uv[:, 2]).astype(int)
    z = z[front]
    inside = (cols >= 0) & (cols < width) & (rows >= 0) & (rows < height)
    moved = np.full((height, width), np.inf, dtype=np.float32)
    np.minimum.at(moved, (rows[inside], cols[inside]), z[inside].astype(np.float32))
    moved[~np.isfinite(moved)] = 0.0
    return moved


def consistent_with(moved: np.ndarray, scan: np.ndarray, radius: int, tolerance: float) -> np.ndarray:
    """Mask of the moved points (H x W) that some point of ``scan`` within ``radius`` pixels confirms:
    ``|z_moved - z_scan| <= max(0.1 m, tolerance x z_moved)``."""
    height, width = scan.shape
    padded = np.pad(scan, radius)
    allowed = np.maximum(0.1, tolerance * moved)
    ok = np.zeros(scan.shape, dtype=bool)
    for dy in range(-radius, radius + 1):
        for dx in range(-radius, radius + 1):
            window = padded[radius + dy:radius + dy + height, radius + dx:radius + dx + width]
            ok |= (window > 0) & (np.abs(window - moved) <= allowed)
    return ok & (moved > 0)


def accumulate_frame(job: dict) -> dict:
    """One frame's accumulated target; ``job`` holds its frame, images, depths, K and the settings."""
    from dataloaders.depth_io import read_rgb
    from dataloaders.pose_estimator import PoseEstimator
    estimator = PoseEstimator(method=job["pose_method"])
    frame, depths, K = job["frame"], job["depths"], job["K"]
    rgb = read_rgb(job["images"][frame])
    target = depths[frame].copy()
    n_moved = n_kept = n_pairs = 0
    for near in job["nears"]:
        result = estimator.estimate(rgb, depths[frame], read_rgb(job["images"][near]), K)
        if not result.success:
            continue
        n_pairs += 1
        moved = move_scan(depths[near], result.T, K)
        keep = consistent_with(moved, depths[frame], job["radius"], job["tolerance"]) & (target == 0)
        n_moved += int((moved > 0).sum())
        n_kept += int(keep.sum())
        target[keep] = moved[keep]
    return {"frame": frame, "target": target, "n_pairs": n_pairs, "n_moved": n_moved, "n_kept": n_kept,
            "n_scan": int((depths[frame] > 0).sum())}


def link(src: Path, dst: Path) -> None:
    dst.parent.mkdir(parents=True, exist_ok=True)
    if dst.is_symlink() or dst.exists():
        dst.unlink()
    os.symlink(src.resolve(), dst)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--drive", type=Path, required=True,
                        help="raw drive folder <date>/<drive> with image_02/data and velodyne_points/data")
    parser.add_argument("--calib-dir", type=Path, default=None,
                        help="folder of calib_cam_to_cam.txt / calib_velo_to_cam.txt (default: the drive's parent)")
    parser.add_argument("--out", type=Path, required=True, help="output root (official layout)")
    parser.add_argument("--window", type=int, default=5, help="scans of frames t-W..t+W (KITTI: 5)")
    parser.add_argument("--radius", type=int, default=3, help="pixels around a moved point searched for a confirming point")
    parser.add_argument("--tolerance", type=float, default=0.05, help="relative depth agreement of a confirmation")
    parser.add_argument("--val-frames", type=int, default=4, help="last frames forming the val split")
    parser.add_argument("--pose-method", default="sift", choices=("sift", "orb"))
    parser.add_argument("--workers", type=int, default=1)
    args = parser.parse_args(argv)
    if not args.drive.is_dir():
        parser.error(f"--drive {args.drive}: no such folder")
    if args.window < 1 or args.radius < 0 or not 0 < args.tolerance < 1 or args.val_frames < 0:
        parser.error("--window >= 1, --radius >= 0, --tolerance in (0, 1) and --val-frames >= 0 are needed")
    calib_dir = args.calib_dir or args.drive.parent
    try:
        images, depths, K = project_scans(args.drive, calib_dir)
    except FileNotFoundError as exc:
        parser.error(str(exc))
    frames = sorted(depths)
    if args.val_frames >= len(frames):
        parser.error(f"--val-frames {args.val_frames}: the drive has only {len(frames)} frames")
    split_at = len(frames) - args.val_frames
    splits = {f: ("train" if i < split_at else "val") for i, f in enumerate(frames)}
    jobs = []
    for f in frames:
        same = [g for g in frames if splits[g] == splits[f] and 0 < abs(g - f) <= args.window]
        jobs.append({"frame": f, "nears": same, "images": {g: images[g] for g in [f, *same]},
                     "depths": {g: depths[g] for g in [f, *same]}, "K": K,
                     "pose_method": args.pose_method, "radius": args.radius, "tolerance": args.tolerance})
    from tqdm import tqdm

    from dataloaders.depth_io import write_depth_png
    drive, date = args.drive.name, args.drive.parent.name
    stats = []
    with ProcessPoolExecutor(args.workers) if args.workers > 1 else _Inline() as pool:
        for result in tqdm(pool.map(accumulate_frame, jobs), total=len(jobs), desc="accumulate"):
            f = result.pop("frame")
            split = splits[f]
            base = f"{split}/{drive}/proj_depth"
            write_depth_png(args.out / "data_depth_velodyne" / base / "velodyne_raw" / CAMERA / f"{f:010d}.png", depths[f])
            write_depth_png(args.out / "data_depth_annotated" / base / "groundtruth" / CAMERA / f"{f:010d}.png",
                            result.pop("target"))
            link(images[f], args.out / "kitti_raw" / date / drive / CAMERA / "data" / f"{f:010d}.png")
            stats.append({"frame": f, "split": split, **result})
    for name in ("calib_cam_to_cam.txt", "calib_velo_to_cam.txt"):
        link(calib_dir / name, args.out / "kitti_raw" / date / name)
    n_scan = sum(s["n_scan"] for s in stats)
    n_kept = sum(s["n_kept"] for s in stats)
    summary = {"drive": str(args.drive), "window": args.window, "radius": args.radius, "tolerance": args.tolerance,
               "pose_method": args.pose_method, "n_frames": len(stats), "n_val": args.val_frames,
               "density_gain": (n_scan + n_kept) / max(1, n_scan), "frames": sorted(stats, key=lambda s: s["frame"])}
    (args.out / "accumulation.json").write_text(json.dumps(summary, indent=1))
    print(f"{len(stats)} frames ({args.val_frames} val) -> {args.out}; targets hold {summary['density_gain']:.2f}x "
          f"the points of one scan ({n_kept} moved points kept of {sum(s['n_moved'] for s in stats)})")
    return 0


class _Inline:
    """A stand-in for a process pool with one worker: map in this process."""

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False

    @staticmethod
    def map(fn, items):
        return map(fn, items)


if __name__ == "__main__":
    sys.exit(main())
