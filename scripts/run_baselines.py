"""Evaluate the classical baselines (nearest-neighbour fill, IP-Basic) on the validation frames.

    python scripts/run_baselines.py                                   # synthetic set (CPU scale crop)
    python scripts/run_baselines.py --scale paper --data-folder KITTI_ROOT

The same frames, crop and metrics as the reproduction scripts (whose tables include these rows);
on the synthetic set also against the dense GT (whole frame and top region). IP-Basic's published
KITTI test-server numbers are shown beside. Optionally at several input sparsities (--sparsify).
Writes OUT/results/baselines.md (+ baselines.json).
"""
from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import experiment_utils as xu  # noqa: E402

CPU_DEFAULTS = {"train_samples": 1, "epochs": 1, "val_samples": 50}


def main(argv: list[str] | None = None) -> int:
    parser = xu.base_parser(__doc__, "baselines", CPU_DEFAULTS)
    parser.add_argument("--val", choices=("select", "full"), default="select",
                        help="validation selection (default) or the full val split")
    parser.add_argument("--sparsify", nargs="+", default=None, metavar="SPEC",
                        help="also evaluate with thinned input, e.g. beams:8 uniform_match_beams:8 (beam kinds on "
                             "the synthetic set: with --val full)")
    args = parser.parse_args(argv)
    import options
    from wiring import InputError
    for spec in args.sparsify or []:  # every spec before the first evaluation
        if not options.SPARSIFY_SPEC.match(spec):
            parser.error(f"--sparsify {spec!r}: expected beams:K, uniform:N or uniform_match_beams:K (counts >= 1)")
    synthetic = args.data_folder is None or (Path(args.data_folder) / "dataset_info.json").is_file()
    if args.sparsify and any(spec.startswith("beams") or "match_beams" in spec for spec in args.sparsify) \
            and args.val == "select" and synthetic:
        parser.error("--sparsify beams:K on the synthetic set needs its beam-index images, which only the full "
                     "val split has: add --val full")
    scale = xu.resolve_scale(args, CPU_DEFAULTS)
    out = xu.output_folder(args, "baselines")
    timer = xu.Timer()
    runner = xu.Runner(out, xu.data_args(args.scale, args.data_folder, args.cache_dir))
    try:
        results = {"full": runner.baselines(f"baselines-{args.val}-full", scale.eval_args, args.val)}
        for spec in args.sparsify or []:
            name = spec.replace(":", "")
            results[name] = runner.baselines(f"baselines-{args.val}-{name}", [*scale.eval_args, "--sparsify", spec],
                                             args.val)
    except InputError as exc:
        parser.error(str(exc))
    files = write_table(out / "results", results, scale, args, timer.elapsed(), argv)
    xu.publish(files, args.publish)
    print((out / "results" / "baselines.md").read_text())
    return 0


def write_table(folder: Path, results: dict, scale: xu.Scale, args, wall_s: float, argv) -> list[Path]:
    folder.mkdir(parents=True, exist_ok=True)
    headers = ["method", "input", "points / frame", "region", "RMSE", "MAE", "iRMSE", "iMAE"]
    rows = []
    for level, result in results.items():
        for key in xu.BASELINES:
            for region, metrics in result["results"][key].items():
                if metrics.get("n_images"):
                    rows.append([xu.BASELINE_TITLES[key], level, xu.fmt(result["mean_input_points"]),
                                 xu.REGION_TITLES[region], *xu.metric_cells(metrics)])
    rows.append(["IP-Basic, published (KITTI test server)", "full", "-", "semi-dense GT",
                 *xu.metric_cells(xu.IP_BASIC_PUBLISHED)])
    n_frames = next(iter(results.values()))["n_samples"]
    lines = [f"# Classical baselines ({args.scale} scale, {n_frames} validation frames, --val {args.val})", "",
             "RMSE / MAE in mm, iRMSE / iMAE in 1/km, mean of per-frame metrics.", "",
             xu.markdown_table(headers, rows, align=["l", "l", "r", "l", "r", "r", "r", "r"]), "",
             "## Provenance", "",
             xu.provenance(["scripts/run_baselines.py", *(argv if argv is not None else sys.argv[1:])], args.seed,
                           wall_s, scale)]
    md = folder / "baselines.md"
    md.write_text("\n".join(lines) + "\n")
    return [md, xu.write_json(folder / "baselines.json", results)]


if __name__ == "__main__":
    sys.exit(main())
