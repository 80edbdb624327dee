r"""Project raw KITTI Velodyne scans into a camera and write ``velodyne_raw``-style uint16 depth PNGs.

Example:
    python scripts/velodyne_to_depth.py --bin DRIVE/velodyne_points/data --calib-dir DATE_DIR \
        --camera image_02 --out OUT_DIR
writes ``OUT_DIR/<stem>.png`` (metres x 256, 0 = no point) for every ``<stem>.bin``.
"""
from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from dataloaders.calibration import image_size, velo_to_image  # noqa: E402
from dataloaders.depth_io import write_depth_png  # noqa: E402
from dataloaders.velodyne import VELODYNE_POINT_BYTES, load_velodyne_bin, project_velodyne  # noqa: E402
from helper import check_writable, one_line  # noqa: E402


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--bin", required=True, type=Path, help="a .bin scan or a folder of them")
    parser.add_argument("--calib-dir", required=True, type=Path,
                        help="KITTI date folder with calib_cam_to_cam.txt and calib_velo_to_cam.txt")
    parser.add_argument("--camera", default="image_02", help="image_00 .. image_03 (default image_02)")
    parser.add_argument("--out", required=True, type=Path, help="output folder for <stem>.png")
    parser.add_argument("--image-hw", nargs=2, type=int, metavar=("H", "W"), default=None,
                        help="output size (default: S_rect_0X of calib_cam_to_cam.txt)")
    return parser.parse_args(argv)


def list_scans(bin_arg: Path) -> list[Path]:
    """The .bin files named by ``--bin`` (one file, or every .bin in a folder, sorted)."""
    if bin_arg.is_dir():
        scans = sorted(bin_arg.glob("*.bin"))
        if not scans:
            raise FileNotFoundError(f"--bin {bin_arg}: folder holds no .bin scans")
        return scans
    if not bin_arg.is_file():
        raise FileNotFoundError(f"--bin {bin_arg}: no such file or folder")
    return [bin_arg]


def main(argv: list[str] | None = None) -> int:
    """Bad input (a missing or malformed scan, calibration file or camera, an --out that cannot be written)
    is one line naming it, rc 2; scans, calibration and --out are all checked before the first PNG is written."""
    args = parse_args(argv)
    try:
        scans = list_scans(args.bin)
        cam_to_cam = args.calib_dir / "calib_cam_to_cam.txt"
        velo_to_cam = args.calib_dir / "calib_velo_to_cam.txt"
        P = velo_to_image(cam_to_cam, velo_to_cam, args.camera)
        image_hw = tuple(args.image_hw) if args.image_hw else image_size(cam_to_cam, args.camera)
        if min(image_hw) < 1:
            raise ValueError(f"--image-hw must be >= 1, got {list(image_hw)}")
        for scan in scans:  # the sizes only: a truncated scan stops here, not halfway through the folder
            if scan.stat().st_size % VELODYNE_POINT_BYTES:
                load_velodyne_bin(scan)  # raises, naming the file
        check_writable(args.out)
        for scan in scans:
            depth = project_velodyne(load_velodyne_bin(scan), P, image_hw)
            out_path = args.out / f"{scan.stem}.png"
            write_depth_png(out_path, depth, durable=False)  # synced once below (an fsync each: +7 ms per scan)
            valid = depth > 0
            print(f"{out_path}: {int(valid.sum())} valid pixels ({100.0 * valid.mean():.2f} %), "
                  f"depth {depth[valid].min() if valid.any() else 0:.2f}-{depth.max():.2f} m")
        os.sync()
    except (OSError, ValueError, KeyError) as exc:  # WriteError is an OSError
        print(f"velodyne_to_depth.py: error: {one_line(exc)}",
              file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
