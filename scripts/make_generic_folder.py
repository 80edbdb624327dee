"""Write one drive of the synthetic KITTI set as a generic folder (an example for ``--data-layout folder``).

Example:
    python scripts/make_generic_folder.py --synthetic-root DATA --drive 2011_09_26_drive_0001_sync --out RIG
writes ``RIG/images/<frame>.png``, ``RIG/sparse_depth/<frame>.png`` (uint16, metres x 256; or .npy /
.npz with ``--format``) and ``RIG/intrinsics.txt``. Without ``--synthetic-root`` the default
synthetic set is reused from (or generated into) ``--cache-dir`` first: by default main.py's cache, so
after the quick start nothing is generated.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from dataloaders.raw_loader import export_generic_folder_from_synthetic  # noqa: E402


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--synthetic-root", type=Path, default=None,
                        help="a synthetic set (synthetic/); default: generate into --cache-dir")
    parser.add_argument("--cache-dir", type=Path, default=None,
                        help="where the default synthetic set is (or is generated): default main.py's, "
                             "$S2D_CACHE or ~/.cache/sparse2dense/synthetic_kitti")
    parser.add_argument("--drive", default=None, help="drive to export (default: the set's first drive)")
    parser.add_argument("--camera", default="image_02", choices=("image_02", "image_03"))
    parser.add_argument("--format", dest="sparse_format", default="png", choices=("png", "npy", "npz"),
                        help="sparse depth files: uint16 PNG (metres x 256) or float32 metres")
    parser.add_argument("--out", required=True, type=Path, help="output folder (absent or empty)")
    return parser.parse_args(argv)


def first_drive(synthetic_root: Path) -> str:
    """The first drive listed in the set's dataset_info.json."""
    info_path = synthetic_root / "dataset_info.json"
    if not info_path.is_file():
        raise FileNotFoundError(f"--synthetic-root {synthetic_root}: no dataset_info.json (not a synthetic set?); "
                                "name the drive with --drive")
    return json.loads(info_path.read_text())["drives"][0]["name"]


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    root = args.synthetic_root
    if args.out.exists() and not args.out.is_dir():
        print(f"error: --out {args.out} is a file, not a folder", file=sys.stderr)
        return 2
    try:
        if root is None:
            from options import default_cache_dir
            from synthetic import ensure_synthetic_dataset
            root = ensure_synthetic_dataset(args.cache_dir or default_cache_dir(), progress=True)
        drive = args.drive or first_drive(root)
        summary = export_generic_folder_from_synthetic(root, drive, args.out, camera=args.camera,
                                                       sparse_format=args.sparse_format)
    except (OSError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(f"{args.out}: {summary['n_frames']} frames of {drive} ({summary['source']}), "
          f"{summary['image_hw'][0]} x {summary['image_hw'][1]} pixels")
    return 0


if __name__ == "__main__":
    sys.exit(main())
