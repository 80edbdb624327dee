"""Convert PackNet-SfM's ``KITTI_tiny`` (real KITTI raw frames) into the official depth-completion layout.

PackNet stores the projected LiDAR as ``<date>/<drive>/proj_depth/velodyne/image_0X/<frame>.npz``
(key ``velodyne_depth``, float32 H x W metres, 0 = invalid). ``convert_packnet_tiny`` writes them as
KITTI uint16 PNGs under ``data_depth_velodyne/val/<drive>/proj_depth/velodyne_raw/image_0X/`` and
links (or copies) the RGB frames and calibration files into ``kitti_raw/``, so that
``KittiDepth(dst_root, "val", LoaderConfig(require_gt=False))`` reads the drive. There is no
semi-dense ground truth in that source.
"""
from __future__ import annotations

import os
import re
from pathlib import Path

import numpy as np

from dataloaders.depth_io import place_file, read_rgb, write_depth_png

NPZ_KEY = "velodyne_depth"
CALIB_FILES = ("calib_cam_to_cam.txt", "calib_velo_to_cam.txt", "calib_imu_to_velo.txt")
_DATE = re.compile(r"^\d{4}_\d{2}_\d{2}$")


def _read_npz_depth(path: Path) -> np.ndarray:
    """H x W float32 metres from a PackNet depth npz."""
    with np.load(path) as data:
        if NPZ_KEY not in data.files:
            raise ValueError(f"{path}: expected key {NPZ_KEY!r}, found {data.files}")
        depth = np.asarray(data[NPZ_KEY], dtype=np.float32)
    if depth.ndim != 2:
        raise ValueError(f"{path}: {NPZ_KEY} must be H x W, got shape {depth.shape}")
    return depth


def _convert_drive(drive_dir: Path, dst_root: Path, split: str, link: bool) -> int:
    """Convert one drive; returns the number of depth maps written."""
    date, drive = drive_dir.parent.name, drive_dir.name
    n_written = 0
    depth_root = drive_dir / "proj_depth" / "velodyne"
    for camera_dir in sorted(p for p in depth_root.iterdir() if p.is_dir()) if depth_root.is_dir() else []:
        camera = camera_dir.name
        for npz in sorted(camera_dir.glob("*.npz")):
            rgb_src = drive_dir / camera / "data" / f"{npz.stem}.png"
            if not rgb_src.is_file():
                raise FileNotFoundError(f"no RGB image {rgb_src} for {npz}")
            depth = _read_npz_depth(npz)
            rgb_hw = read_rgb(rgb_src).shape[:2]
            if depth.shape != rgb_hw:
                raise ValueError(f"{npz} is {depth.shape[0]}x{depth.shape[1]} but {rgb_src} is "
                                 f"{rgb_hw[0]}x{rgb_hw[1]} (HxW)")
            out = (dst_root / "data_depth_velodyne" / split / drive / "proj_depth" / "velodyne_raw"
                   / camera / f"{npz.stem}.png")
            write_depth_png(out, depth)
            place_file(rgb_src, dst_root / "kitti_raw" / date / drive / camera / "data" / rgb_src.name, link)
            n_written += 1
    return n_written


def convert_packnet_tiny(src: str | os.PathLike, dst_root: str | os.PathLike, split: str = "val",
                         link: bool = True) -> Path:
    """Write PackNet's KITTI_tiny in the official layout under ``dst_root``.

    Args:
        src: the KITTI_tiny folder (holding ``<date>/calib_*.txt`` and ``<date>/<drive>/``).
        dst_root: dataset root to create (e.g. a temporary folder); existing entries are replaced.
        split: depth-completion split to file the drives under ('val': drive 0023 is a val drive).
        link: symlink RGB and calibration files (True) or copy them.
    Returns:
        ``dst_root`` as a Path.
    Raises:
        FileNotFoundError when ``src`` holds no drive with depth maps, or a partner file is missing.
    """
    src, dst_root = Path(src), Path(dst_root)
    if not src.is_dir():
        raise FileNotFoundError(f"PackNet KITTI_tiny folder not found: {src}")
    n_written = 0
    for date_dir in sorted(p for p in src.iterdir() if p.is_dir() and _DATE.match(p.name)):
        drives = sorted(p for p in date_dir.iterdir() if p.is_dir() and p.name.startswith(date_dir.name))
        n_date = sum(_convert_drive(drive_dir, dst_root, split, link) for drive_dir in drives)
        if n_date:
            if not (date_dir / CALIB_FILES[0]).is_file():
                raise FileNotFoundError(f"no calibration file {date_dir / CALIB_FILES[0]} for the drives of "
                                        f"{date_dir}")
            for name in CALIB_FILES:
                if (date_dir / name).is_file():
                    place_file(date_dir / name, dst_root / "kitti_raw" / date_dir.name / name, link)
        n_written += n_date
    if n_written == 0:
        raise FileNotFoundError(f"no <date>/<drive>/proj_depth/velodyne/image_0X/*.npz under {src}")
    return dst_root
