"""Self-supervised depth targets from a stereo recording: the LiDAR, and between its scan lines the
candidate depth the other camera confirms (``stereo_select.py``).

    python scripts/stereo_targets.py --data-folder DATA --out data/stereo_targets
    python scripts/stereo_targets.py --data-folder DATA --out OUT --val-frames 1 --window 9 --margin 0.1

DATA is the official layout with both cameras: ``data_depth_velodyne/<split>/<drive>/proj_depth/
velodyne_raw/image_0{2,3}/<frame>.png`` (for raw scans: ``scripts/velodyne_to_depth.py --camera image_03``
as well as image_02), the images ``kitti_raw/<date>/<drive>/image_0{2,3}/data/<frame>.png`` (or under
``--raw-folder``) and ``kitti_raw/<date>/calib_cam_to_cam.txt``. Nothing of DATA's ground truth is read.

Writes the official layout, so the usual loader and ``-m dense`` train on it:
    OUT/data_depth_velodyne/{train,val}/<drive>/proj_depth/velodyne_raw/image_0X/<frame>.png   the scan (links)
    OUT/data_depth_annotated/{train,val}/<drive>/proj_depth/groundtruth/image_0X/<frame>.png   the targets
    OUT/kitti_raw/<date>/<drive>/image_0X/data/<frame>.png and the date's calib_*.txt          (links)
    OUT/stereo_targets.json                                                                   settings, shares
The last ``--val-frames`` frames of each drive form the val split (both cameras of a frame in the same split).
"""
from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from helper import one_line  # noqa: E402

CAMERAS = ("image_02", "image_03")
COUNT_KEYS = ("lidar", "picked", "kept_fill", "none", "changed", "lr_rejected")


def find_stereo_frames(data: Path, raw: Path) -> list[dict]:
    """Every (drive, frame) with both cameras' LiDAR PNG and image: dicts with ``date``, ``drive``, ``frame``
    (file stem), ``lidar`` and ``image`` ({camera: Path}), ``calib`` (the date's calib_cam_to_cam.txt)."""
    frames = []
    for left in sorted(data.glob("data_depth_velodyne/*/*/proj_depth/velodyne_raw/image_02/*.png")):
        drive_dir = left.parents[3]
        drive, date = drive_dir.name, drive_dir.name[:10]
        lidar = {cam: drive_dir / "proj_depth" / "velodyne_raw" / cam / left.name for cam in CAMERAS}
        image = {cam: raw / date / drive / cam / "data" / left.name for cam in CAMERAS}
        if all(path.is_file() for path in [*lidar.values(), *image.values()]):
            frames.append({"date": date, "drive": drive, "frame": left.stem, "lidar": lidar, "image": image,
                           "calib": raw / date / "calib_cam_to_cam.txt"})
    return frames


def assign_splits(frames: list[dict], n_val: int) -> None:
    """Set each frame's ``split``: the last ``n_val`` frames of each drive "val", the others "train"."""
    by_drive: dict[str, list[dict]] = {}
    for frame in frames:
        by_drive.setdefault(frame["drive"], []).append(frame)
    for group in by_drive.values():
        group.sort(key=lambda f: f["frame"])
        for i, frame in enumerate(group):
            frame["split"] = "val" if i >= len(group) - n_val else "train"


def read_stereo_calibrations(paths: list[Path]) -> dict[Path, tuple[np.ndarray, np.ndarray]]:
    """{calib_cam_to_cam.txt: (3 x 3 K, 4 x 4 ``T_image_02->image_03``)} of each date, read before any work:
    ValueError / FileNotFoundError naming the file when it is not a rectified pair P_rect_02 / P_rect_03."""
    from dataloaders.calibration import read_projection
    from stereo_select import stereo_pose
    pairs = {}
    for path in paths:
        if not path.is_file():
            raise FileNotFoundError(f"calibration {path} not found (the rectified P_rect_02 / P_rect_03)")
        try:
            P = [read_projection(path, cam) for cam in CAMERAS]
            pairs[path] = (P[0][:, :3], stereo_pose(*P))
        except (KeyError, ValueError) as exc:
            raise ValueError(f"{path}: {one_line(exc)}") from None
    return pairs


def check_sizes(frames: list[dict]) -> None:
    """Every frame's two images and two LiDAR PNGs have one size (read from the PNG headers, before any
    work): ValueError naming the file otherwise."""
    from PIL import Image
    for frame in frames:
        files = [frame["image"][cam] for cam in CAMERAS] + [frame["lidar"][cam] for cam in CAMERAS]
        sizes = []
        for path in files:
            try:
                with Image.open(path) as png:
                    sizes.append(png.size)
            except OSError as exc:
                raise ValueError(f"{path}: not a readable PNG ({exc})") from None
        for path, size in zip(files[1:], sizes[1:]):
            if size != sizes[0]:
                raise ValueError(f"{path} is {size[1]}x{size[0]} but {files[0]} is {sizes[0][1]}x{sizes[0][0]} "
                                 "(HxW): the two cameras' images and LiDAR maps of a frame must match")


def frame_targets(frame: dict, K: np.ndarray, T: np.ndarray, settings) -> dict[str, tuple[np.ndarray, dict]]:
    """{camera: (H x W target metres, shares)} of one stereo frame, each camera checked by the other
    (``K``, ``T``: its date's ``read_stereo_calibrations``)."""
    import torch

    from dataloaders.depth_io import read_depth_png, read_rgb
    from stereo_select import stereo_pair_targets
    images = {cam: read_rgb(frame["image"][cam]) for cam in CAMERAS}
    sparse = {cam: read_depth_png(frame["lidar"][cam]) for cam in CAMERAS}
    image = lambda rgb: torch.from_numpy(np.ascontiguousarray(rgb.transpose(2, 0, 1), dtype=np.float32))[None]  # noqa: E731
    depth = lambda d: torch.from_numpy(d.astype(np.float32))[None, None]  # noqa: E731
    views = stereo_pair_targets(tuple(image(images[c]) for c in CAMERAS), tuple(depth(sparse[c]) for c in CAMERAS),
                                torch.from_numpy(K.astype(np.float32)), torch.from_numpy(T.astype(np.float32)), settings)
    return {cam: (target[0, 0].numpy(), shares) for cam, (target, shares) in zip(CAMERAS, views)}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data-folder", type=Path, required=True,
                        help="official layout with both cameras' velodyne_raw PNGs (and kitti_raw/ images)")
    parser.add_argument("--raw-folder", type=Path, default=None, help="the raw tree (default DATA/kitti_raw)")
    parser.add_argument("--out", type=Path, required=True, help="output root (official layout), absent or empty")
    parser.add_argument("--val-frames", type=int, default=1, help="last frames of each drive forming the val split")
    parser.add_argument("--window", type=int, default=9, help="pixels: the patch the photometric error is averaged over")
    parser.add_argument("--spread", type=float, default=1.1,
                        help="candidates farther apart than this ratio disagree (the stereo pick decides)")
    parser.add_argument("--margin", type=float, default=0.1,
                        help="the pick's patch error must be below (1 - margin) x the fill's")
    parser.add_argument("--lr-tolerance", type=float, default=0.1,
                        help="left-right check: a pick must meet the other camera's target within this relative "
                             "tolerance (0 = no check)")
    args = parser.parse_args(argv)
    from stereo_select import StereoSettings
    try:
        settings = StereoSettings(window=args.window, spread=args.spread, margin=args.margin,
                                  lr_tolerance=args.lr_tolerance)
        if args.val_frames < 0:
            raise ValueError(f"--val-frames must be >= 0, got {args.val_frames}")
        raw = args.raw_folder or args.data_folder / "kitti_raw"
        if not args.data_folder.is_dir():
            raise FileNotFoundError(f"--data-folder {args.data_folder}: no such folder")
        frames = find_stereo_frames(args.data_folder, raw)
        if not frames:
            raise FileNotFoundError(f"--data-folder {args.data_folder}: no frame with both cameras' "
                                    "data_depth_velodyne/*/<drive>/proj_depth/velodyne_raw/image_0{2,3}/*.png and "
                                    f"images under {raw}/<date>/<drive>/image_0{{2,3}}/data")
        calibrations = read_stereo_calibrations(sorted({f["calib"] for f in frames}))
        if args.out.exists() and any(args.out.iterdir()):
            raise FileExistsError(f"--out {args.out} is not empty; choose a new folder")
        check_sizes(frames)
        assign_splits(frames, args.val_frames)
        from tqdm import tqdm

        from dataloaders.depth_io import atomic_write_bytes, place_file, write_depth_png
        records = []
        for frame in tqdm(frames, desc="stereo targets"):
            base = f"{frame['split']}/{frame['drive']}/proj_depth"
            for cam, (target, shares) in frame_targets(frame, *calibrations[frame["calib"]], settings).items():
                write_depth_png(args.out / "data_depth_annotated" / base / "groundtruth" / cam / f"{frame['frame']}.png",
                                target, durable=False)
                place_file(frame["lidar"][cam], args.out / "data_depth_velodyne" / base / "velodyne_raw" / cam /
                     f"{frame['frame']}.png")
                place_file(frame["image"][cam], args.out / "kitti_raw" / frame["date"] / frame["drive"] / cam / "data" /
                     f"{frame['frame']}.png")
                records.append({"drive": frame["drive"], "frame": frame["frame"], "camera": cam,
                                "split": frame["split"], **{k: round(v, 5) for k, v in shares.items()}})
        for date in sorted({f["date"] for f in frames}):
            for name in ("calib_cam_to_cam.txt", "calib_velo_to_cam.txt", "calib_imu_to_velo.txt"):
                if (raw / date / name).is_file():
                    place_file(raw / date / name, args.out / "kitti_raw" / date / name)
        mean = {k: float(np.mean([r[k] for r in records])) for k in COUNT_KEYS}
        summary = {"data_folder": str(args.data_folder), "window": args.window, "spread": args.spread,
                   "margin": args.margin, "lr_tolerance": args.lr_tolerance, "n_frames": len(frames),
                   "n_val_frames_per_drive": args.val_frames, "mean_shares": mean, "views": records}
        os.sync()  # the targets before the summary, the study's "done" marker
        atomic_write_bytes(args.out / "stereo_targets.json", json.dumps(summary, indent=1).encode())
    except (OSError, ValueError, KeyError) as exc:
        print(f"stereo_targets.py: error: {one_line(exc)}", file=sys.stderr)
        return 2
    print(f"{len(records)} views of {len(frames)} stereo frames -> {args.out}: targets on "
          f"{100 * (1 - mean['none']):.1f} % of the pixels (LiDAR {100 * mean['lidar']:.1f} %, stereo pick "
          f"{100 * mean['picked']:.1f} %, the fill {100 * mean['kept_fill']:.1f} %; {100 * mean['changed']:.2f} % "
          f"move the fill by > 10 %, {100 * mean['lr_rejected']:.2f} % failed the left-right check)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
