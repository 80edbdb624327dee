"""Score checkpoints on the real KITTI frames with semi-dense GT, beside nearest fill and IP-Basic.

    python scripts/evaluate_real.py checkpoints/synthetic_kitti_scale_d_select.pth [--keep-lidar]
    python scripts/evaluate_real.py A.pth B.pth --data-folder ../shared/realdata/kitti_dc_gt --out docs/results/real

The frames: a folder in the official KITTI depth-completion layout (default ``../shared/realdata/kitti_dc_gt``
beside the repository: 2 frames of ``--val full`` and 2 of ``--val select``, 352 x 1216 crops). For each
split, each checkpoint and the two classical fills are scored with the devkit metrics against the
semi-dense GT (mm, 1/km), and the change against IP-Basic is printed (negative = better). With
``--out DIR`` the table is written to DIR/real_frames.md and .json. The metrics of a split are means
over its few frames: a handful of real frames checks transfer, it does not rank close methods.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

SPLITS = {"full": "val", "select": "select"}
KEYS = ("rmse", "mae", "irmse", "imae")


def checkpoint_names(checkpoints: list[Path]) -> list[str]:
    """Row names: the file stems, or as many trailing path parts as make them distinct ("RUN_A/last",
    "RUN_B/last"; the whole path if need be), so that no row overwrites another. The same file twice is
    refused by ``main``."""
    names = []
    for path in checkpoints:
        parts = path.with_suffix("").parts
        for n_parts in range(1, len(parts) + 1):
            name = "/".join(parts[-n_parts:])
            if sum("/".join(other.with_suffix("").parts[-n_parts:]) == name for other in checkpoints) == 1:
                break
        names.append(name)
    return names


def evaluate_split(checkpoints: list[Path], data_folder: Path, val: str, threads: int,
                   keep_lidar: bool = False) -> dict[str, dict]:
    """{predictor: metrics} of ``val`` ("full" / "select"): every checkpoint (``checkpoint_names``), then nearest
    and ip_basic; with ``keep_lidar`` also every checkpoint as "<name> + LiDAR kept" and "ip_basic_kept"."""
    import torch

    import options
    from evaluate import evaluate_loader
    from wiring import ReadErrors, build_dataset, check_keep_lidar, load_model, make_loader
    torch.set_num_threads(threads)
    device = torch.device("cpu")
    results = {}
    names = checkpoint_names(checkpoints)
    for index, path in enumerate(checkpoints):
        net, _ = load_model(path, device)
        if keep_lidar:
            check_keep_lidar(options.parse_args(["--evaluate", str(path), "--keep-lidar"]), net.modality)
        args = options.parse_args(["--evaluate", str(path), "--data-folder", str(data_folder), "--val", val,
                                   "-w", "0", "-b", "1"])
        dataset = build_dataset(args, SPLITS[val], net.modality, data_folder)
        loader = ReadErrors(make_loader(dataset, 1, args, device), f"{SPLITS[val]} sample")
        # the fills once, in the last pass: with keep_lidar it also scores IP-Basic with the LiDAR kept
        out = evaluate_loader(net, loader, device, baselines=index == 0 and not keep_lidar)
        results[names[index]] = out["model"]["gt"]
        if keep_lidar:
            out = evaluate_loader(net, loader, device, baselines=index == 0, keep_lidar=True)
            results[f"{names[index]} + LiDAR kept"] = out["model"]["gt"]
        if index == 0:
            results["nearest"], results["ip_basic"] = out["nearest"]["gt"], out["ip_basic"]["gt"]
            if keep_lidar:
                results["ip_basic_kept"] = out["ip_basic_kept"]["gt"]
    return results


COLUMNS = {"rmse": ("RMSE (mm)", 0), "mae": ("MAE (mm)", 0), "irmse": ("iRMSE (1/km)", 2), "imae": ("iMAE (1/km)", 2)}


def table(results: dict[str, dict[str, dict]], keys: tuple[str, ...] = KEYS) -> str:
    """Markdown table: split, predictor, frames, the metrics ``keys`` and the RMSE / MAE change vs IP-Basic."""
    titles = " | ".join(COLUMNS[k][0] for k in keys)
    lines = [f"| split | predictor | frames | {titles} | RMSE vs IP-Basic | MAE vs IP-Basic |",
             "| --- | --- | --- | " + "--- | " * len(keys) + "--- | --- |"]
    for split, predictors in results.items():
        ref = predictors["ip_basic"]
        for name, m in predictors.items():
            values = " | ".join(f"{m[k]:.{COLUMNS[k][1]}f}" for k in keys)
            change = [f"{100 * (m[k] / ref[k] - 1):+.1f} %" for k in ("rmse", "mae")]
            lines.append(f"| {split} | {name} | {m['n_images']} | {values} | {change[0]} | {change[1]} |")
    return "\n".join(lines)


def add_frame_options(parser: argparse.ArgumentParser, out_stem: str) -> None:
    """--data-folder (the real frames by default), --splits, --out (for OUT_STEM.md / .json), --threads."""
    parser.add_argument("--data-folder", type=Path, default=REPO.parent / "shared" / "realdata" / "kitti_dc_gt",
                        help="KITTI depth-completion layout with val and val_selection_cropped GT")
    parser.add_argument("--splits", nargs="+", choices=sorted(SPLITS), default=["full", "select"])
    parser.add_argument("--out", type=Path, default=None, help=f"folder for {out_stem}.md / .json")
    parser.add_argument("--threads", type=int, default=2)


def parse_frame_args(parser: argparse.ArgumentParser, argv: list[str] | None) -> argparse.Namespace:
    """Parse ``argv``; a missing --data-folder, --threads < 1 and an --out that cannot be written are refused
    in one line (rc 2) before any work starts."""
    args = parser.parse_args(argv)
    if not args.data_folder.is_dir():
        parser.error(f"--data-folder {args.data_folder}: no such folder")
    if args.threads < 1:
        parser.error(f"--threads must be >= 1, got {args.threads}")
    if args.out is not None:
        import helper
        try:
            helper.check_writable(args.out)
        except helper.WriteError as exc:
            parser.error(f"--out: {exc}")
    return args


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("checkpoints", nargs="+", type=Path, help="checkpoints to score")
    parser.add_argument("--keep-lidar", action="store_true",
                        help="also score each checkpoint, and IP-Basic, with the LiDAR's depth kept at its pixels "
                             "(main.py --keep-lidar)")
    add_frame_options(parser, "real_frames")
    args = parse_frame_args(parser, argv)
    for path in args.checkpoints:
        if not path.is_file():
            parser.error(f"checkpoint {path}: no such file")
    resolved = [path.resolve() for path in args.checkpoints]
    for path in args.checkpoints:
        if resolved.count(path.resolve()) > 1:
            parser.error(f"checkpoint {path} is given twice")
    from wiring import InputError
    try:
        results = {val: evaluate_split(args.checkpoints, args.data_folder, val, args.threads, args.keep_lidar)
                   for val in args.splits}
    except InputError as exc:
        parser.error(str(exc))
    text = table(results)
    print(text)
    if args.out is not None:
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / "real_frames.md").write_text(f"# Real KITTI frames with semi-dense GT ({args.data_folder.name})\n\n"
                                                 f"{text}\n")
        (args.out / "real_frames.json").write_text(json.dumps(
            {"data_folder": str(args.data_folder), "checkpoints": [str(p) for p in args.checkpoints],
             "results": results}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
