"""Precompute the PnP pose of every (training frame, nearby frame) pair into one table per drive and camera.

Training in a photometric mode (``sparse+photo``, ``photo``, ``dense+photo``) draws a random nearby
frame among t-N..t+N for every sample and needs its PnP pose. Computed on the fly, that pose is the
slowest part of a sample (0.3-0.5 s of SIFT on a KITTI frame), and the per-pair cache only fills as
the epochs meet the pairs. This script computes them all up front, on all cores, with each frame's
features detected once and reused for all of its pairs, and writes one table per drive and camera
into the pose cache folder that training reads (``<pose cache>/tables/``, dataloaders/pose_table.py).
The poses are exactly those the loader would compute (same estimator, same images and LiDAR).

It lists the training samples as ``main.py`` does from the same data options (layout, cameras,
window, method, --sparsify, train/val split of kitti_raw / folder), so give the options of the
training run. Resumable: kill it and run it again, it continues with the pairs not yet tabled.
Ends with a summary (pairs, success rate, static pairs, pairs/s); ``--json-out`` also writes it.

Examples:
    python scripts/precompute_poses.py --data-folder /data/kitti --workers 16
    python scripts/precompute_poses.py --data-folder /data/raw --data-layout kitti_raw --cameras image_02
    python scripts/precompute_poses.py                      # the embedded synthetic set
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys
from pathlib import Path

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

# main.py's data options that decide which pairs exist and where their poses go (forwarded unchanged)
FORWARDED = {"data_folder": "--data-folder", "data_layout": "--data-layout", "raw_folder": "--raw-folder",
             "cache_dir": "--cache-dir", "result_dir": "--result-dir", "pose_cache": "--pose-cache",
             "projection_cache": "--projection-cache", "drives": "--drives", "val_fraction": "--val-fraction",
             "near_window": "--near-window", "pose_method": "--pose-method", "cameras": "--cameras",
             "sparsify": "--sparsify", "seed": "--seed", "max_train_samples": "--max-train-samples",
             "static_translation": "--static-translation", "static_parallax": "--static-parallax"}


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], epilog=__doc__.split("\n\n", 1)[1],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    data = parser.add_argument_group("data (the options of main.py, same meaning and defaults)")
    data.add_argument("--data-folder", type=Path, help="dataset root (default: the embedded synthetic set)")
    data.add_argument("--data-layout", choices=("kitti", "kitti_raw", "folder"), help="layout of --data-folder")
    data.add_argument("--raw-folder", type=Path, help="KITTI raw tree (kitti layout; default DATA/kitti_raw)")
    data.add_argument("--cache-dir", type=Path, help="folder of the embedded synthetic set")
    data.add_argument("--result-dir", type=Path, help="where the pose cache goes when DATA is read-only")
    data.add_argument("--pose-cache", type=Path, help="pose cache folder (default DATA/pose_cache); the tables "
                                                      "go to its tables/")
    data.add_argument("--projection-cache", type=Path, help="kitti_raw: folder of the projected scans")
    data.add_argument("--drives", nargs="+", metavar="PATTERN", help="kitti_raw: drives to use")
    data.add_argument("--val-fraction", type=float, help="kitti_raw / folder: share of each sequence held out")
    data.add_argument("--near-window", type=int, help="nearby frames t-N..t+N (default 3, the paper's)")
    data.add_argument("--pose-method", choices=("sift", "orb"), help="PnP features (default sift)")
    data.add_argument("--cameras", nargs="+", metavar="CAM", help="cameras (default: the loader's, both)")
    data.add_argument("--sparsify", metavar="SPEC", help="thinned input LiDAR (its poses are other poses)")
    data.add_argument("--seed", type=int, help="the training's --seed: it draws the points of --sparsify uniform:N")
    data.add_argument("--max-train-samples", type=int, help="only N training samples, evenly spaced")
    data.add_argument("--static-translation", type=float, help="metres: the loader's static-pair translation "
                                                               "rule (for the summary's count of static pairs)")
    data.add_argument("--static-parallax", type=float, metavar="PX",
                      help="pixels: the loader's static-pair parallax rule (for the summary's count)")
    run = parser.add_argument_group("run")
    run.add_argument("--workers", type=int, default=os.cpu_count() or 1,
                     help="processes (default: all CPUs); each runs one OpenCV thread")
    run.add_argument("--chunk-frames", type=int, default=32,
                     help="consecutive frames per task: each chunk detects its frames once (plus the nearby "
                          "frames at its edges)")
    run.add_argument("--no-progress", action="store_true", help="no tqdm progress bar")
    run.add_argument("--json-out", type=Path, help="also write the summary as JSON here")
    args = parser.parse_args(argv)
    import helper
    try:  # before any pose is estimated
        if args.json_out is not None:
            helper.check_output_file(args.json_out, "--json-out")
        if args.pose_cache is not None:
            helper.check_writable(args.pose_cache)
    except helper.WriteError as exc:
        parser.error(str(exc))
    if args.workers < 1:
        parser.error(f"--workers must be >= 1, got {args.workers}")
    if args.chunk_frames < 1:
        parser.error(f"--chunk-frames must be >= 1, got {args.chunk_frames}")
    return args


def training_options(args: argparse.Namespace) -> argparse.Namespace:
    """main.py's options of a sparse+photo run with the forwarded data options (ValueError if inconsistent)."""
    import options
    argv = ["--train-mode", "sparse+photo", "--input", "rgbd"]
    for name, flag in FORWARDED.items():
        value = getattr(args, name)
        if value is not None:
            argv += [flag, *map(str, value)] if isinstance(value, list) else [flag, str(value)]
    train_args = options.build_parser().parse_args(argv)
    return options.finalize_args(train_args)


def build_training_set(args: argparse.Namespace):
    """The training dataset main.py would build (with nearby frames and the pose cache folder)."""
    import wiring
    train_args = training_options(args)
    data_folder = wiring.resolve_data_folder(train_args)
    config = wiring.loader_config(train_args, "train", train_args.input, data_folder)
    if config.pose_cache_dir is None:
        raise ValueError("no pose cache folder (the tables live in it)")
    return wiring.build_dataset(train_args, "train", train_args.input, data_folder)


def static_rule(rule: dict) -> str:
    """The loader's static-pair rule of the summary, in words."""
    parts = []
    if rule.get("static_parallax_px"):
        parts.append(f"parallax < {rule['static_parallax_px']:g} px")
    if rule.get("static_translation_m"):
        parts.append(f"translation < {rule['static_translation_m']:g} m")
    return " or ".join(parts) or "static-pair check off"


def format_summary(summary: dict) -> str:
    rate = summary["pairs_per_s"]
    return (f"pose tables: {summary['pairs']} pairs in {summary['tables']} tables ({summary['table_dir']}); "
            f"computed now {summary['computed']}, already tabled {summary['already_tabled']}; success "
            f"{summary['success_rate']:.1%}, failed {summary['failed_pairs']}, static pairs "
            f"{summary['static_pairs']} ({static_rule(summary['static_rule'])}); "
            + (f"{rate:.2f} pairs/s with {summary['workers']} worker(s), {summary['cpu_s_per_pair']:.3f} CPU s "
               f"per pair, {summary['detections_per_pair']:.2f} feature detections per pair, "
               f"{summary['seconds']:.1f} s" if not math.isnan(rate) else "nothing left to compute"))


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    from dataloaders.pose_table import precompute_tables
    from wiring import InputError
    try:
        dataset = build_training_set(args)
        summary = precompute_tables(dataset, workers=args.workers, chunk_frames=args.chunk_frames,
                                    progress=not args.no_progress,
                                    log=lambda message: print(message, file=sys.stderr, flush=True))
    except (ValueError, FileNotFoundError, InputError) as exc:
        print(f"precompute_poses.py: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("precompute_poses.py: interrupted; the finished chunks are in the tables: run it again to continue",
              file=sys.stderr)
        return 130
    print(format_summary(summary), flush=True)
    if args.json_out is not None:
        args.json_out.parent.mkdir(parents=True, exist_ok=True)
        args.json_out.write_text(json.dumps(summary, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
