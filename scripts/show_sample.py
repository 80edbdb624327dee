"""Render one sample of a KITTI-layout dataset as a picture: image | LiDAR | semi-dense GT | dense GT.

    python scripts/show_sample.py --data-folder DIR --split val --index 0 --out sample.png

The dense GT column exists for the synthetic set only (``synthetic_extras``); one colour scale
(0 .. --max-depth metres, near = hot) is shared by every depth column; black = no value.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data-folder", required=True, type=Path)
    p.add_argument("--split", default="val", choices=["train", "val", "select"])
    p.add_argument("--index", type=int, default=0)
    p.add_argument("--max-depth", type=float, default=60.0, help="metres at the far end of the colour scale")
    p.add_argument("--out", required=True, type=Path)
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    import helper
    import visualize
    from dataloaders.kitti_loader import KittiDepth, LoaderConfig

    args = parse_args(argv)
    try:  # bad input: one line, rc 2
        if args.max_depth is not None and not args.max_depth > 0:
            raise ValueError(f"--max-depth must be > 0 metres, got {args.max_depth}")
        dataset = KittiDepth(args.data_folder, args.split, LoaderConfig(hflip=False, jitter=0.0))
        if not 0 <= args.index < len(dataset):
            raise ValueError(f"--index {args.index}: the {args.split} split has {len(dataset)} samples")
        helper.check_writable(Path(args.out).parent)
        sample = dataset[args.index]
    except (ValueError, OSError) as exc:
        print(f"show_sample.py: error: {helper.one_line(exc)}", file=sys.stderr)
        return 2
    columns = [sample["rgb"].permute(1, 2, 0).numpy().astype(np.uint8)]
    for key in ("d", "gt", "gt_dense"):
        if key in sample:
            columns.append(visualize.colorize_depth(sample[key][0].numpy(), args.max_depth))
    gap = np.full((columns[0].shape[0], 2, 3), 255, np.uint8)
    picture = np.concatenate([part for column in columns for part in (column, gap)][:-1], axis=1)
    visualize.save_image(args.out, picture)
    print(f"{sample['name']}: {' | '.join(['image', 'LiDAR', 'semi-dense GT', 'dense GT'][:len(columns)])} -> {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
