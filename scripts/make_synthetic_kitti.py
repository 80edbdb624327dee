"""Generate the procedural KITTI-layout dataset (the synthetic/ package).

    python scripts/make_synthetic_kitti.py --out DIR [--drives 10 --frames 60 --seed 0 ...]

Prints the wall-clock time and the measured valid-pixel densities.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", required=True, type=Path, help="output folder (must be empty or absent)")
    p.add_argument("--drives", type=int, default=10, help="number of drives (>= 2; the last ~20%% are val)")
    p.add_argument("--frames", type=int, default=60, help="frames per drive (>= 12; GT for frames 5..N-6)")
    p.add_argument("--height", type=int, default=100, help="raw image height in pixels")
    p.add_argument("--width", type=int, default=324, help="raw image width in pixels")
    p.add_argument("--kitti-size", action="store_true", help="375 x 1242 images and KITTI's HDL-64E LiDAR")
    p.add_argument("--lidar", default=None, choices=("hdl64e", "hdl32e", "vlp16", "os1_64"),
                   help="sensor preset (synthetic/config.py LIDAR_PRESETS): Velodyne HDL-64E (KITTI's), HDL-32E, "
                        "VLP-16 (Puck), Ouster OS1-64; default: the HDL-64E at --kitti-size, else a LiDAR scaled to "
                        "the image size")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--moving-cars", type=int, default=0, help="number of moving cars per drive")
    p.add_argument("--stereo", action="store_true", help="also render image_03 (0.54 m baseline)")
    p.add_argument("--velodyne-bin", action="store_true",
                   help="also write full-sweep kitti_raw/<date>/<drive>/velodyne_points/data/*.bin")
    p.add_argument("--workers", type=int, default=2, help="processes (one drive each at a time)")
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    """Bad input (a setting out of range, an --out that is a file or not empty) is one line, rc 2, before
    anything is generated."""
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    import helper
    from synthetic import KITTI_HW, SyntheticConfig, generate_dataset
    from synthetic.config import LIDAR_PRESETS

    args = parse_args(argv)
    height, width = KITTI_HW if args.kitti_size else (args.height, args.width)
    try:
        config = SyntheticConfig(n_drives=args.drives, n_frames=args.frames, height=height, width=width,
                                 seed=args.seed, moving_cars=args.moving_cars, stereo=args.stereo,
                                 velodyne_bin=args.velodyne_bin, workers=args.workers,
                                 lidar=None if args.lidar is None else LIDAR_PRESETS[args.lidar])
        if args.out.exists() and not args.out.is_dir():
            raise ValueError(f"--out {args.out} is a file, not a folder")
        start = time.perf_counter()
        info = generate_dataset(args.out, config)
    except (ValueError, OSError) as exc:
        print(f"make_synthetic_kitti.py: error: {helper.one_line(exc)}",
              file=sys.stderr)
        return 2
    elapsed = time.perf_counter() - start
    print(f"wrote {args.out} in {elapsed:.1f} s: {args.drives} drives x {args.frames} frames, "
          f"{height} x {width}, {info['n_val_selection']} val_selection + {info['n_test_anonymous']} test frames")
    print("lidar:", json.dumps(info["lidar"]))
    print("densities (valid-pixel fractions):", json.dumps(info["densities"], indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
