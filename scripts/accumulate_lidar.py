"""Self-supervised targets from a raw recording: each frame's LiDAR plus its neighbours' scans.

    python scripts/accumulate_lidar.py --drive RAW/2011_09_26/2011_09_26_drive_0001_sync --out data/udacity_acc
    python scripts/accumulate_lidar.py --drive DRIVE --out OUT --window 5 --val-frames 4 --workers 2

KITTI built its semi-dense ground truth by accumulating the LiDAR scans of frames t-5..t+5 into frame
t and removing what disagreed with stereo. This does the same with nothing but the recording: the
scans of the frames within ``--window`` are moved into frame t by the PnP-RANSAC pose between the two
images (``dataloaders.pose_estimator``, the pose the photometric loss uses), projected, and a moved
point is kept only if a point of frame t's cleaned scan within ``--radius`` pixels has a depth within
``--tolerance`` of it. KITTI's stereo check becomes a multi-view photometric check: every point, the
frame's own included, must land on the same 3 x 3 image patch in at least ``--photo-votes`` nearby
images (mean grey difference <= ``--photo-threshold``), after KBNet's outlier rule on the frame's
own scan (``--outlier-threshold``), which removes the points the LiDAR sees
through foreground objects (it sits behind the camera), points of moving objects and bad poses. The
result is denser than one scan and fills the gaps between scan lines; no ground truth, no labels.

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
import multiprocessing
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


def photo_error(depth: np.ndarray, grey_cur: np.ndarray, grey_near: np.ndarray, T_cur_to_near: np.ndarray,
                K: np.ndarray) -> np.ndarray:
    """Mean absolute grey difference (0..255) of the 3 x 3 patch around each depth pixel and the patch
    where that 3D point lands in the nearby image; H x W, inf where there is no point or it leaves the image.

    A LiDAR point seen through a foreground object (the LiDAR sits behind the camera) lands on the
    background's pixel in the nearby image, not on the foreground's that the current pixel shows, so its
    error is large; the same holds for points of moving objects and for a wrong pose.
    """
    import cv2

    from dataloaders.pose_estimator import backproject
    height, width = depth.shape
    error = np.full((height, width), np.inf, dtype=np.float32)
    v, u = np.nonzero(depth > 0)
    points = backproject(np.stack([u, v], axis=1).astype(np.float64), depth[v, u].astype(np.float64), K)
    points = points @ T_cur_to_near[:3, :3].T + T_cur_to_near[:3, 3]
    front = points[:, 2] > 0.5
    uv = points @ np.asarray(K, dtype=np.float64).T
    qu, qv = uv[:, 0] / np.maximum(uv[:, 2], 1e-6), uv[:, 1] / np.maximum(uv[:, 2], 1e-6)
    inside = front & (qu >= 1) & (qu <= width - 2) & (qv >= 1) & (qv <= height - 2) & \
        (u >= 1) & (u <= width - 2) & (v >= 1) & (v <= height - 2)
    u, v, qu, qv = u[inside], v[inside], qu[inside].astype(np.float32), qv[inside].astype(np.float32)
    total = np.zeros(len(u), dtype=np.float32)
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            near = cv2.remap(grey_near, (qu + dx)[None], (qv + dy)[None], cv2.INTER_LINEAR)[0]
            total += np.abs(near - grey_cur[v + dy, u + dx])
    error[v, u] = total / 9.0
    return error


def merge_moved_scans(confirmed: np.ndarray, moved_scans: list[np.ndarray], radius: int, tolerance: float,
                      photo_ok) -> tuple[np.ndarray, int, int]:
    """The target of a frame: its cleaned scan ``confirmed`` (H x W metres) plus the points of each moved
    nearby scan (H x W metres, in order) that ``confirmed`` confirms (``consistent_with``), that land on an
    empty pixel and pass ``photo_ok`` (H x W metres -> bool). Only the frame's own cleaned scan confirms:
    points added from an earlier nearby scan do not confirm later ones (a chain of them would walk away from
    what the frame measured). Returns (target H x W float32 metres, points moved in, points kept)."""
    target = confirmed.astype(np.float32).copy()
    n_moved = n_kept = 0
    for moved in moved_scans:
        keep = consistent_with(moved, confirmed, radius, tolerance) & (target == 0)
        keep &= photo_ok(np.where(keep, moved, 0.0))
        n_moved += int((moved > 0).sum())
        n_kept += int(keep.sum())
        target[keep] = moved[keep]
    return target, n_moved, n_kept


def accumulate_frame(job: dict) -> dict:
    """One frame's accumulated target; ``job`` holds its frame, images, depths, K and the settings.

    1. PnP poses to the nearby frames; 2. the frame's own points that pass the photometric test
    (``photo_error`` below ``--photo-threshold`` in at least ``--photo-votes`` nearby images) form the
    cleaned scan; 3. each nearby scan, moved into the frame, adds the points that the cleaned scan
    confirms (``consistent_with``) and that pass the photometric test themselves.
    """
    from dataloaders.depth_io import read_rgb
    from dataloaders.pose_estimator import PoseEstimator
    from dataloaders.transforms import rgb_to_grey
    estimator = PoseEstimator(method=job["pose_method"])
    frame, depths, K = job["frame"], job["depths"], job["K"]
    rgbs = {g: read_rgb(job["images"][g]) for g in [frame, *job["nears"]]}  # each image read once
    grey = {g: rgb_to_grey(rgb)[..., 0] for g, rgb in rgbs.items()}
    cur = estimator.frame_features(rgbs[frame], depths[frame], K)  # detected once for all its pairs
    poses = {}
    for near in job["nears"]:
        result = estimator.estimate_from_features(cur, estimator.frame_features(rgbs[near]))
        if result.success:
            poses[near] = result.T
    votes = min(job["photo_votes"], max(1, len(poses) // 2)) if poses and job["photo_votes"] else 0

    def photo_ok(depth: np.ndarray) -> np.ndarray:
        if votes == 0:
            return depth > 0
        errors = np.stack([photo_error(depth, grey[frame], grey[g], T, K) for g, T in poses.items()])
        return (depth > 0) & (np.sort(errors, axis=0)[votes - 1] <= job["photo_threshold"])

    scan = depths[frame]
    if job["outlier_threshold"] > 0:  # KBNet's rule: far behind the nearest point of a 7 x 7 window
        import torch

        from criteria import remove_sparse_outliers
        clean = remove_sparse_outliers(torch.from_numpy(scan)[None, None], 7, job["outlier_threshold"])[0, 0].numpy()
    else:
        clean = scan
    confirmed = np.where(photo_ok(clean), clean, 0.0).astype(np.float32)
    moved_scans = [move_scan(depths[near], T, K) for near, T in poses.items()]
    target, n_moved, n_kept = merge_moved_scans(confirmed, moved_scans, job["radius"], job["tolerance"], photo_ok)
    return {"frame": frame, "target": target, "n_pairs": len(poses), "n_moved": n_moved, "n_kept": n_kept,
            "n_scan": int((scan > 0).sum()), "n_scan_kept": int(((target > 0) & (scan > 0)).sum()),
            "n_target": int((target > 0).sum())}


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
    parser.add_argument("--photo-threshold", type=float, default=8.0,
                        help="largest mean grey difference (0..255) of a point's 3 x 3 patch in a nearby image")
    parser.add_argument("--photo-votes", type=int, default=4,
                        help="nearby images in which a point must pass the photometric test, at most half of "
                             "those with a pose (0 = no test)")
    parser.add_argument("--outlier-threshold", type=float, default=1.5,
                        help="metres: a frame's own point this much farther than the nearest point of its 7 x 7 "
                             "window is dropped first (criteria.remove_sparse_outliers; 0 = keep all)")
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
                     "pose_method": args.pose_method, "radius": args.radius, "tolerance": args.tolerance,
                     "photo_threshold": args.photo_threshold, "photo_votes": args.photo_votes,
                     "outlier_threshold": args.outlier_threshold})
    from tqdm import tqdm

    from dataloaders.depth_io import place_file, write_depth_png
    drive, date = args.drive.name, args.drive.parent.name
    stats = []
    spawn = multiprocessing.get_context("spawn")  # fork can deadlock in OpenCV's inherited thread pool
    with ProcessPoolExecutor(args.workers, mp_context=spawn) if args.workers > 1 else _Inline() as pool:
        for result in tqdm(pool.map(accumulate_frame, jobs), total=len(jobs), desc="accumulate"):
            f = result.pop("frame")
            split = splits[f]
            base = f"{split}/{drive}/proj_depth"
            write_depth_png(args.out / "data_depth_velodyne" / base / "velodyne_raw" / CAMERA / f"{f:010d}.png", depths[f])
            write_depth_png(args.out / "data_depth_annotated" / base / "groundtruth" / CAMERA / f"{f:010d}.png",
                            result.pop("target"))
            place_file(images[f], args.out / "kitti_raw" / date / drive / CAMERA / "data" / f"{f:010d}.png")
            stats.append({"frame": f, "split": split, **result})
    for name in ("calib_cam_to_cam.txt", "calib_velo_to_cam.txt"):
        place_file(calib_dir / name, args.out / "kitti_raw" / date / name)
    n_scan = sum(s["n_scan"] for s in stats)
    n_kept = sum(s["n_kept"] for s in stats)
    n_target = sum(s["n_target"] for s in stats)
    summary = {"drive": str(args.drive), "window": args.window, "radius": args.radius, "tolerance": args.tolerance,
               "photo_threshold": args.photo_threshold, "photo_votes": args.photo_votes,
               "outlier_threshold": args.outlier_threshold,
               "scan_kept": sum(s["n_scan_kept"] for s in stats) / max(1, n_scan),
               "pose_method": args.pose_method, "n_frames": len(stats), "n_val": args.val_frames,
               "density_gain": n_target / max(1, n_scan), "frames": sorted(stats, key=lambda s: s["frame"])}
    (args.out / "accumulation.json").write_text(json.dumps(summary, indent=1))
    print(f"{len(stats)} frames ({args.val_frames} val) -> {args.out}; targets hold {summary['density_gain']:.2f}x "
          f"the points of one scan; {100 * summary['scan_kept']:.1f} % of the frames' own points pass the "
          f"photometric test; {n_kept} moved points kept of {sum(s['n_moved'] for s in stats)}")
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
