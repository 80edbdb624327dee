"""Depth error against LiDAR density on frames with GT: the classical fills and checkpoints at 8-64 beams.

    python scripts/sparse_lidar_study.py --data-folder ../shared/realdata/kitti_dc_gt \
        --checkpoints checkpoints/sparse_lidar_rgbd.pth --out results/sparse_lidar

Evaluation only (nothing is trained). For each split (``full``: the val split's frames, 352 x 1216 bottom crop,
as ``main.py --val full``; ``select``: depth_selection/val_selection_cropped), each level K (scan lines kept of
the HDL-64E's 64, as ``main.py --sparsify beams:K``: on real frames each point's laser comes from its
elevation) and each sampling (scan lines, or as many uniformly drawn points as those K lines hold in that frame,
``uniform_match_beams:K``), it scores nearest fill, IP-Basic, the scan-line fill and every checkpoint (devkit
metrics, mean over the frames, RMSE / MAE in mm). "best classical" is the best of the three fills per metric;
a checkpoint's gain is relative to it.

Writes OUT/sparse_lidar.md (the targets table of the 16 / 32 / 64-beam rows, the sparsity table, power-law fits
RMSE = c * x^p of each curve, x = input points per frame, and the two findings of the paper's sparsity study
re-examined), OUT/sparse_lidar.json, OUT/sparse_lidar_loglog.png (split ``full``) and OUT/sparse_lidar_frame.png:
the first frame of the first split at ``--picture-beams`` lines, image | input | scan-line fill | each checkpoint |
GT, a white line at the topmost LiDAR row (what a predictor puts above it, in the sky and the trees, no LiDAR
point scores). Real KITTI frames are CC BY-NC-SA: keep such a picture under results/, never commit it.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import experiment_utils as xu  # noqa: E402

N_BEAMS = 64  # the HDL-64E of KITTI's frames
SAMPLINGS = {"beams": "scan lines", "uniform_match_beams": "uniform"}
SPLITS = {"full": "val", "select": "select"}  # split -> KittiDepth split; "full" is bottom-cropped (--crop)
METRICS = ("rmse", "mae")


def spec_of(sampling: str, level: int) -> str | None:
    """The --sparsify spec of a level; None = the scan as recorded (every line, either sampling)."""
    return None if level >= N_BEAMS else f"{sampling}:{level}"


def checkpoint_name(path: Path) -> str:
    return path.stem


def score_split(root: Path, split: str, levels, samplings, nets: dict, device: torch.device,
                full_crop: tuple[int, int]) -> dict:
    """{sampling: {level: {"points": mean input points, predictor: {"rmse", "mae"}}}} of one split."""
    from torch.utils.data import default_collate
    from dataloaders.kitti_loader import KittiDepth, LoaderConfig
    from evaluate import BASELINES, EvaluationAccumulator, baseline_fill
    from wiring import predict_batch
    split_key, crop = SPLITS[split], (full_crop if split == "full" else None)
    out: dict = {}
    for sampling in samplings:
        for level in levels:
            spec = spec_of(sampling, level)
            if spec is None and sampling != "beams":  # the full scan is the same for both samplings
                out.setdefault(sampling, {})[level] = out.get("beams", {}).get(level)
                continue
            dataset = KittiDepth(root, split_key, LoaderConfig(modality="rgbd", sparsify=spec, hflip=False,
                                                               jitter=0.0, crop_hw=crop))
            accumulators = {name: EvaluationAccumulator() for name in (*BASELINES, *nets)}
            points = []
            for index in range(len(dataset)):
                batch = default_collate([dataset[index]])
                points.append(int((batch["d"] > 0).sum()))
                for name in BASELINES:
                    accumulators[name].add(baseline_fill(batch, name), batch)
                for name, net in nets.items():
                    accumulators[name].add(predict_batch(net, batch, device), batch)
            cell = {"points": float(np.mean(points)), "n_frames": len(dataset)}
            for name, accumulator in accumulators.items():
                means = accumulator.means()["gt"]
                cell[name] = {key: means[key] for key in METRICS}
            out.setdefault(sampling, {})[level] = cell
            print(f"{split} {spec or 'as recorded'}: " + ", ".join(
                f"{name} {cell[name]['rmse']:.0f} / {cell[name]['mae']:.0f}" for name in accumulators), flush=True)
    return out


def write_frame_picture(root: Path, split: str, level: int, nets: dict, device: torch.device, path: Path,
                        full_crop: tuple[int, int]) -> Path:
    """image | K-line input | scan-line fill | each checkpoint | semi-dense GT of the split's first frame, one
    colour scale, the topmost LiDAR row marked white in the depth tiles."""
    from torch.utils.data import default_collate
    import visualize
    from criteria import rows_above_lidar
    from dataloaders.kitti_loader import KittiDepth, LoaderConfig
    from evaluate import baseline_fill
    from wiring import predict_batch
    split_key, crop = SPLITS[split], (full_crop if split == "full" else None)
    dataset = KittiDepth(root, split_key, LoaderConfig(modality="rgbd", sparsify=spec_of("beams", level), hflip=False,
                                                       jitter=0.0, crop_hw=crop))
    batch = default_collate([dataset[0]])
    depths = {"input": batch["d"], "scan-line fill": baseline_fill(batch, "scan_lines"),
              **{name: predict_batch(net, batch, device).cpu() for name, net in nets.items()}, "GT": batch["gt"]}
    first_row = int((~rows_above_lidar(batch["d"]))[0, 0, :, 0].nonzero()[0, 0]) if (batch["d"] > 0).any() else 0
    max_depth = 80.0
    tiles = [visualize.image_to_uint8(batch["rgb"][0])]
    for name, depth in depths.items():
        depth = visualize.depth_to_numpy(depth[0])
        tile = visualize.colorize_depth(visualize.dilate_sparse(depth) if name in ("input", "GT") else depth, max_depth)
        tile[max(first_row - 1, 0)] = 255
        tiles.append(tile)
    titles = ["image", f"{level}-line input (white: its top row)", *list(depths)[1:]]
    path.parent.mkdir(parents=True, exist_ok=True)
    visualize.save_image(path, visualize.tile_mosaic(tiles, titles, 2, max_depth))
    return path


def best_classical(cell: dict) -> dict:
    """Per metric, the best of the three fills: {"rmse": (value, fill), "mae": (value, fill)}."""
    from evaluate import BASELINES
    return {key: min((cell[name][key], name) for name in BASELINES) for key in METRICS}


def gain(value: float, reference: float) -> str:
    return f"{100 * (value / reference - 1):+.1f} %"


def targets_table(results: dict, nets: list[str]) -> list[str]:
    """The issue's targets: per split and 16 / 32 / 64 beams, each checkpoint against the best classical fill."""
    from evaluate import BASELINES
    goal = {16: "-20 %", 32: "-10 %", N_BEAMS: "within +1 %"}
    rows = []
    for split, by_sampling in results.items():
        for level in (16, 32, N_BEAMS):
            cell = by_sampling.get("beams", {}).get(level)
            if cell is None:
                continue
            best = best_classical(cell)
            fills = [f"{cell[name]['rmse']:.0f} / {cell[name]['mae']:.0f}" for name in BASELINES]
            best_text = f"{best['rmse'][0]:.0f} / {best['mae'][0]:.0f}"
            for name in nets or [None]:
                net_cells = ["-", "-"] if name is None else [
                    f"{cell[name]['rmse']:.0f} / {cell[name]['mae']:.0f}",
                    f"{gain(cell[name]['rmse'], best['rmse'][0])} / {gain(cell[name]['mae'], best['mae'][0])}"]
                rows.append([split, f"{level}" + (" (as recorded)" if level == N_BEAMS else ""), *fills, best_text,
                             name or "-", *net_cells, goal[level]])
    headers = ["split", "beams", *(xu.BASELINE_TITLES[name] for name in BASELINES), "best classical",
               "checkpoint", "checkpoint RMSE / MAE", "vs best classical", "target"]
    return [xu.markdown_table(headers, rows)]


def curves_of(by_sampling: dict, predictors: list[str], levels) -> list[dict]:
    curves = []
    for name in predictors:
        for sampling, title in SAMPLINGS.items():
            cells = [(level, by_sampling.get(sampling, {}).get(level)) for level in levels]
            points = [(level, cell["points"], cell[name]["rmse"], cell[name]["mae"]) for level, cell in cells if cell]
            xy = [(x, y) for _, x, y, _ in points if x > 0 and y > 0]
            fit = xu.fit_power_law(*zip(*xy)) if len({x for x, _ in xy}) >= 2 else None
            label = xu.BASELINE_TITLES.get(name, name)
            curves.append({"label": f"{label}, {title}", "predictor": name, "sampling": sampling, "points": points,
                           "fit": None if fit is None else {"c": fit[0], "p": fit[1]}})
    return curves


def findings(by_sampling: dict, predictors: list[str], nets: list[str], levels) -> list[str]:
    out = []
    sparse = [k for k in levels if k < N_BEAMS]
    for name in predictors:
        a, b = by_sampling.get("beams", {}), by_sampling.get("uniform_match_beams", {})
        compared = [k for k in sparse if a.get(k) and b.get(k)]
        wins = [k for k in compared if b[k][name]["rmse"] < a[k][name]["rmse"]]
        if compared:
            out.append(f"{xu.BASELINE_TITLES.get(name, name)}: uniform points beat scan lines of the same count in "
                       f"RMSE at {len(wins)} of {len(compared)} levels ({', '.join(f'{k}' for k in compared)} beams).")
    for name in nets:
        ratios = []
        for k in levels:
            cell = by_sampling.get("beams", {}).get(k)
            if cell:
                ratios.append(f"{k} beams {cell[name]['rmse'] / best_classical(cell)['rmse'][0]:.2f}")
        out.append(f"{name}: RMSE / best classical fill's RMSE, scan lines: {', '.join(ratios)} (the paper: the "
                   "image helps most at low counts; an rgbd network against the fills shows where it does here).")
    return out


def write_outputs(out_dir: Path, results: dict, nets: list[str], levels, argv, wall_s: float) -> list[Path]:
    from evaluate import BASELINES
    out_dir.mkdir(parents=True, exist_ok=True)
    predictors = [*BASELINES, *nets]
    lines = ["# Depth error against LiDAR density", "",
             "Devkit RMSE / MAE in mm against the semi-dense GT (mean over the frames). Scan lines: K of the "
             "HDL-64E's 64 lasers kept, evenly spaced (each point's laser from its elevation angle); uniform: as "
             "many uniformly drawn points as those K lines hold in the same frame. best classical = the best of "
             "the three fills per metric.", "", "## Targets (scan lines)", ""]
    lines += targets_table(results, nets)
    curves_by_split = {}
    for split, by_sampling in results.items():
        curves = curves_by_split[split] = curves_of(by_sampling, predictors, levels)
        lines += ["", f"## Split {split}: RMSE / MAE against input points", ""]
        header = ["predictor", "sampling", *(f"{k} beams" for k in levels), "fit RMSE = c x^p"]
        rows = []
        for curve in curves:
            cells = {level: f"{rmse:.0f} / {mae:.0f}" for level, _, rmse, mae in curve["points"]}
            fit = curve["fit"]
            rows.append([xu.BASELINE_TITLES.get(curve["predictor"], curve["predictor"]), SAMPLINGS[curve["sampling"]],
                         *(cells.get(k, "-") for k in levels),
                         "-" if fit is None else f"{fit['c']:.4g} x^{fit['p']:.3f}"])
        lines.append(xu.markdown_table(header, rows))
        points = [f"{k} beams: {by_sampling['beams'][k]['points']:.0f}" for k in levels if by_sampling["beams"].get(k)]
        lines += ["", f"Input points per frame: {', '.join(points)} (frames: "
                      f"{by_sampling['beams'][levels[0]]['n_frames']}).", ""]
        lines += [f"- {text}" for text in findings(by_sampling, predictors, nets, levels)]
    files = [out_dir / "sparse_lidar.md", out_dir / "sparse_lidar.json"]
    if "full" in curves_by_split:
        plot = out_dir / "sparse_lidar_loglog.png"
        xu.draw_loglog_plot([xu.Curve(c["label"], [p[1] for p in c["points"]], [p[2] for p in c["points"]],
                                      dashed=c["sampling"] != "beams",
                                      fit=None if c["fit"] is None else (c["fit"]["c"], c["fit"]["p"]))
                             for c in curves_by_split["full"] if c["points"]],
                            plot, "RMSE vs input points (split full); dashed = uniform", "input LiDAR points per frame",
                            "RMSE vs semi-dense GT [mm]")
        lines += ["", f"![log-log plot]({plot.name})"]
        files.append(plot)
    lines += ["", "## Provenance", "", f"- command: `python {xu.command_line(['scripts/sparse_lidar_study.py', *argv])}`",
              f"- wall time {wall_s / 60:.1f} min; CPU threads {torch.get_num_threads()}; load average at the end: "
              f"{xu.load_average()}"]
    files[0].write_text("\n".join(lines) + "\n")
    xu.write_json(files[1], {"results": results, "curves": curves_by_split, "levels": list(levels)})
    return files


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data-folder", type=Path, required=True, help="KITTI depth-completion layout with GT")
    parser.add_argument("--checkpoints", type=Path, nargs="*", default=[], metavar="CKPT")
    parser.add_argument("--levels", type=int, nargs="+", default=[8, 16, 32, 64], help="scan lines kept (of 64)")
    parser.add_argument("--splits", nargs="+", default=["full", "select"], choices=sorted(SPLITS))
    parser.add_argument("--samplings", nargs="+", default=list(SAMPLINGS), choices=list(SAMPLINGS))
    parser.add_argument("--out", type=Path, default=Path("results/sparse_lidar"))
    parser.add_argument("--threads", type=int, default=None)
    parser.add_argument("--crop", type=int, nargs=2, default=[352, 1216], metavar=("H", "W"),
                        help="split full's bottom crop (pixels; KITTI's val frames as main.py --val full)")
    parser.add_argument("--picture-beams", type=int, default=16, help="scan lines of the picture's input")
    args = parser.parse_args(argv)
    if not args.data_folder.is_dir():
        parser.exit(2, f"sparse_lidar_study.py: --data-folder {args.data_folder}: not a folder\n")
    if min(args.levels + [args.picture_beams]) < 1 or max(args.levels + [args.picture_beams]) > N_BEAMS:
        parser.exit(2, f"sparse_lidar_study.py: --levels and --picture-beams must lie in 1..{N_BEAMS}\n")
    for path in args.checkpoints:
        if not path.is_file():
            parser.exit(2, f"sparse_lidar_study.py: checkpoint {path}: no such file\n")
    if args.threads:
        torch.set_num_threads(args.threads)
    from wiring import InputError, load_model
    device = torch.device("cpu")
    try:
        nets = {checkpoint_name(path): load_model(path, device)[0] for path in args.checkpoints}
    except InputError as exc:
        parser.exit(2, f"sparse_lidar_study.py: {exc}\n")
    levels = sorted(set(args.levels))
    start = time.monotonic()
    samplings = ["beams", *(s for s in args.samplings if s != "beams")]
    results = {split: score_split(args.data_folder, split, levels, samplings, nets, device,
                                      tuple(args.crop)) for split in args.splits}
    files = write_outputs(args.out, results, list(nets), levels, argv, time.monotonic() - start)
    files.append(write_frame_picture(args.data_folder, args.splits[0], args.picture_beams, nets, device,
                                     args.out / "sparse_lidar_frame.png", tuple(args.crop)))
    print("\n".join(f"wrote {path}" for path in files))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
