"""Reproduce the sparsity study of Ma et al. (ICRA 2019): depth error vs the number of input LiDAR points.

    python scripts/reproduce_sparsity.py                              # CPU scale, synthetic set (~25 min)
    python scripts/reproduce_sparsity.py --scale paper --data-folder KITTI_ROOT

The input is thinned two ways at each level (main.py --sparsify): keeping K evenly spaced scan lines
(``beams:K``; the synthetic set's beam-index images, on real KITTI the lasers recovered from the points'
elevation angles, dataloaders/sparsify.py), and keeping as many uniformly drawn points as those K scan
lines have in the same frame (``uniform_match_beams:K``). Networks are trained and evaluated at each
level: supervised by the semi-dense GT (inputs d and rgbd) and self-supervised (sparse + photometric;
input rgbd). Per curve, RMSE = c * x^p (x = mean number of input points per validation frame) is fitted
by least squares in log-log space. The PnP success rate of the self-supervised runs is logged per level
(from their pose caches). Writes OUT/results/sparsity.md, sparsity.json and sparsity_loglog.png.

CPU scale (reduced grid): levels 32 / 8 / 2 of the synthetic LiDAR's 32 beams, self-supervision for rgbd
with scan lines only. Paper scale: 64 / 32 / 16 / 8 / 4 / 2 of the HDL-64E's beams, self-supervision for d
and rgbd, both samplings.
"""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import experiment_utils as xu  # noqa: E402

CPU_DEFAULTS = {"train_samples": 160, "epochs": 6, "val_samples": 40}
GRIDS = {  # scale -> (sensor beams, levels, supervised inputs, self-supervised inputs, self-supervised samplings)
    "cpu": (32, (32, 8, 2), ("d", "rgbd"), ("rgbd",), ("beams",)),
    "paper": (64, (64, 32, 16, 8, 4, 2), ("d", "rgbd"), ("d", "rgbd"), ("beams", "uniform_match_beams")),
}
SAMPLINGS = (("beams", "scan lines"), ("uniform_match_beams", "uniform"))
TRAININGS = (("dense", "supervised"), ("sparse+photo", "self-supervised"))
SELF_SUP_MIN_BEAMS = 4  # the paper: self-supervision breaks down below ~4 scan lines (PnP fails)


def spec_for(sampling: str, level: int, n_total: int) -> str | None:
    """The --sparsify spec of a level (None = the full input: K = all beams, either sampling)."""
    return None if level >= n_total else f"{sampling}:{level}"


def spec_name(spec: str | None) -> str:
    return "full" if spec is None else spec.replace(":", "")


def main(argv: list[str] | None = None) -> int:
    parser = xu.base_parser(__doc__, "sparsity", CPU_DEFAULTS)
    parser.add_argument("--levels", type=int, nargs="+", default=None,
                        help="numbers of scan lines kept (default: cpu 32 8 2; paper 64 32 16 8 4 2)")
    parser.add_argument("--beams-total", type=int, default=None,
                        help="scan lines of the sensor (default: cpu 32 = the synthetic set's; paper 64)")
    parser.add_argument("--self-inputs", nargs="*", default=None, choices=("d", "rgbd"),
                        help="inputs trained self-supervised (default: cpu rgbd; paper d rgbd; none: skip)")
    args = parser.parse_args(argv)
    scale = xu.resolve_scale(args, CPU_DEFAULTS)
    n_total, levels, sup_inputs, self_inputs, self_samplings = GRIDS[args.scale]
    n_total = args.beams_total or n_total
    levels = tuple(sorted(set(args.levels or levels), reverse=True))
    if min(levels) < 1 or max(levels) > n_total:
        parser.error(f"--levels must lie in 1..{n_total} (--beams-total)")
    self_inputs = tuple(self_inputs if args.self_inputs is None else args.self_inputs)
    out = xu.output_folder(args, "sparsity")
    data = xu.data_args(args.scale, args.data_folder, args.cache_dir)
    check_beam_count(args, data, n_total)
    val = "full" if args.scale == "cpu" else "select"  # the synthetic selection has no beam-index images
    timer = xu.Timer()
    runner = xu.Runner(out, data)

    specs = sorted({spec_for(s, k, n_total) for s, _ in SAMPLINGS for k in levels}, key=spec_name)
    baselines, runs, pnp = {}, {}, {}
    for spec in specs:
        baselines[spec_name(spec)] = runner.baselines(f"baselines-{spec_name(spec)}", sparsify_args(spec, scale), val)
    for mode, _ in TRAININGS:
        for modality in (sup_inputs if mode == "dense" else self_inputs):
            for spec in specs:
                if mode != "dense" and spec is not None and spec.split(":")[0] not in self_samplings:
                    continue
                name = f"{mode.replace('+', '_')}-{modality}-{spec_name(spec)}"
                train = [*scale.train_args, "-m", mode, "-i", modality, "--seed", str(args.seed), *sparsify_flag(spec)]
                if mode != "dense":
                    # one folder per level unless --pose-cache names a shared one (its keys and tables name the
                    # thinning already, so precompute_poses.py's tables are found there)
                    cache = args.pose_cache or out / "pose_cache" / spec_name(spec)
                    train += ["--pose-cache", str(cache)]
                runs[name] = runner.train_and_evaluate(name, train, sparsify_args(spec, scale), val)
                if mode != "dense":
                    pnp[f"{modality}-{spec_name(spec)}"] = xu.pnp_success_rate(cache)
    curves = build_curves(runs, baselines, levels, n_total, sup_inputs, self_inputs)
    files = write_results(out / "results", curves, runs, baselines, pnp, levels, n_total, scale, args,
                          timer.elapsed(), argv)
    xu.publish(files, args.publish)
    print((out / "results" / "sparsity.md").read_text())
    return 0


def sparsify_flag(spec: str | None) -> list[str]:
    return [] if spec is None else ["--sparsify", spec]


def sparsify_args(spec: str | None, scale: xu.Scale) -> list[str]:
    return [*scale.eval_args, *sparsify_flag(spec)]


def check_beam_count(args, data: list[str], n_total: int) -> None:
    """On a synthetic set (the embedded one or any --data-folder the generator wrote, e.g. --kitti-size),
    --beams-total must be the generated LiDAR's beam count: with another, "beams:K" keeps K of the real count
    and the level labels would lie. One line, rc 2, before any run."""
    import wiring
    import options
    from dataloaders.kitti_loader import synthetic_beam_count
    if args.scale != "cpu" and args.data_folder is None:
        return
    root = Path(args.data_folder) if args.data_folder is not None else \
        wiring.resolve_data_folder(options.parse_args(data))
    n_beams = synthetic_beam_count(root) if root.is_dir() else None
    if n_beams is not None and n_beams != n_total:
        print(f"reproduce_sparsity.py: error: the synthetic set in {root} has {n_beams} beams; pass "
              f"--beams-total {n_beams} (and --levels within it)", file=sys.stderr)
        raise SystemExit(2)


def build_curves(runs: dict, baselines: dict, levels, n_total: int, sup_inputs, self_inputs) -> list[dict]:
    """One dict per curve: label, key parts, points [(level, x = mean input points, rmse mm)], fit (c, p)."""
    curves = []
    groups = [(mode, title, modality) for mode, title in TRAININGS
              for modality in (sup_inputs if mode == "dense" else self_inputs)]
    for mode, title, modality in groups:
        for sampling, sampling_title in SAMPLINGS:
            points = []
            for level in levels:
                spec = spec_name(spec_for(sampling, level, n_total))
                run = runs.get(f"{mode.replace('+', '_')}-{modality}-{spec}")
                rmse = None if run is None else run["results"].get("gt", {}).get("rmse")
                if rmse is not None:
                    points.append((level, baselines[spec]["mean_input_points"], rmse))
            if len(points) < 2 and len(levels) > 1:  # a sampling not trained at this scale
                continue
            curves.append({"label": f"{modality}, {title}, {sampling_title}", "mode": mode, "input": modality,
                           "sampling": sampling, "points": points, "fit": safe_fit(points)})
    for key in xu.BASELINES:
        for sampling, sampling_title in SAMPLINGS:
            points = []
            for level in levels:
                spec = spec_name(spec_for(sampling, level, n_total))
                rmse = baselines[spec]["results"][key].get("gt", {}).get("rmse")
                points.append((level, baselines[spec]["mean_input_points"], rmse))
            curves.append({"label": f"{xu.BASELINE_TITLES[key]}, {sampling_title}", "mode": key, "input": "d",
                           "sampling": sampling, "points": points, "fit": safe_fit(points)})
    return curves


def safe_fit(points) -> dict | None:
    """Power-law fit of (x, rmse) points with its log-log R^2; None with fewer than two usable points."""
    xy = [(x, y) for _, x, y in points if x and y and x > 0 and y > 0]
    if len({x for x, _ in xy}) < 2:
        return None
    x, y = np.array(xy, dtype=float).T
    c, p = xu.fit_power_law(x, y)
    residual = np.log(y) - np.log(c * x ** p)
    total = np.sum((np.log(y) - np.log(y).mean()) ** 2)
    r2 = float(1 - np.sum(residual ** 2) / total) if total > 0 else float("nan")
    return {"c": c, "p": p, "r2": r2, "n_points": len(xy)}


def write_results(folder: Path, curves: list[dict], runs: dict, baselines: dict, pnp: dict, levels, n_total: int,
                  scale: xu.Scale, args, wall_s: float, argv) -> list[Path]:
    folder.mkdir(parents=True, exist_ok=True)
    level_cols = [f"{k} beams" for k in levels]
    lines = [f"# Sparsity study -- RMSE vs number of input points ({args.scale} scale)", "",
             "RMSE in mm against the semi-dense GT of the validation frames; x = mean number of input LiDAR "
             "points per frame (after the crop). Scan lines: K of the sensor's "
             f"{n_total} beams, evenly spaced; uniform: as many uniformly drawn points as those K scan lines "
             "have in the same frame. Fit: RMSE = c * x^p by least squares in log-log space (R^2 in log space).",
             "", "## Input points per level", ""]
    point_rows = []
    for sampling, title in SAMPLINGS:
        cells = [title]
        for k in levels:
            spec = spec_name(spec_for(sampling, k, n_total))
            cells.append(xu.fmt(baselines[spec]["mean_input_points"]))
        point_rows.append(cells)
    lines += [xu.markdown_table(["sampling", *level_cols], point_rows), "", "## RMSE (mm) and power-law fits", ""]
    rows = []
    for curve in curves:
        by_level = {level: rmse for level, _, rmse in curve["points"]}
        fit = curve["fit"]
        rows.append([curve["label"], *[xu.fmt(by_level.get(k)) for k in levels],
                     "-" if fit is None else f"{fit['c']:.4g}", "-" if fit is None else f"{fit['p']:.3f}",
                     "-" if fit is None else f"{fit['r2']:.3f}"])
    lines += [xu.markdown_table(["curve", *level_cols, "c", "p", "R^2"], rows), ""]
    if pnp:
        lines += ["## PnP success rate of the self-supervised runs (nearby-frame poses from the thinned LiDAR)", ""]
        pnp_rows = []
        for key, stats in sorted(pnp.items()):
            rate = "-" if stats["n_pairs"] == 0 else f"{100 * stats['rate']:.1f} %"
            pnp_rows.append([key, rate, str(stats["n_pairs"])])
        lines += [xu.markdown_table(["input-level", "PnP success", "pairs"], pnp_rows), ""]
    plot = folder / "sparsity_loglog.png"
    plotted = [xu.Curve(c["label"], [x for _, x, _ in c["points"]], [y for _, _, y in c["points"]],
                        dashed=c["sampling"] != "beams",
                        fit=None if c["fit"] is None else (c["fit"]["c"], c["fit"]["p"]))
               for c in curves if c["points"] and c["mode"] != "nearest"]
    xu.draw_loglog_plot(plotted, plot, f"RMSE vs input points ({args.scale} scale); dashed = uniform sampling",
                        "input LiDAR points per frame", "RMSE vs semi-dense GT [mm]")
    lines += [f"![log-log plot]({plot.name})", "", "## Findings", ""]
    lines += [f"- {line}" for line in findings(curves, pnp, levels, n_total)]
    compute_s = (sum(r["wall_s"]["train"] + r["wall_s"]["eval"] for r in runs.values())
                 + sum(b["wall_s"] for b in baselines.values()))
    lines += ["", "## Provenance", "",
              xu.provenance(["scripts/reproduce_sparsity.py", *(argv if argv is not None else sys.argv[1:])],
                            args.seed, wall_s, scale,
                            [f"levels {', '.join(map(str, levels))} of {n_total} beams",
                             f"summed wall time of the runs (train + eval + baselines): {compute_s / 60:.1f} min"])]
    md = folder / "sparsity.md"
    md.write_text("\n".join(lines) + "\n")
    data = xu.write_json(folder / "sparsity.json", {"curves": curves, "runs": runs, "baselines": baselines, "pnp": pnp})
    return [md, data, plot]


def rmse_ratios(numerator: dict, denominator: dict, levels) -> dict:
    """{level: RMSE of ``numerator`` / RMSE of ``denominator``} over the levels both curves have."""
    top = {k: y for k, _, y in numerator["points"]}
    bottom = {k: y for k, _, y in denominator["points"]}
    return {k: top[k] / bottom[k] for k in levels if k in top and k in bottom and bottom[k]}


def findings(curves: list[dict], pnp: dict, levels, n_total: int) -> list[str]:
    """The paper's claims, checked against these numbers."""
    out = []
    by = {(c["mode"], c["input"], c["sampling"]): c for c in curves}
    for c in curves:
        if c["mode"] == "dense" and c["fit"] is not None:
            fit = c["fit"]
            out.append(f"{c['label']}: RMSE ~ {fit['c']:.3g} x^{fit['p']:.3f}, log-log R^2 {fit['r2']:.3f} "
                       f"({fit['n_points']} points).")
    sparse_levels = [k for k in levels if k < n_total]
    for mode, modality in sorted({(c["mode"], c["input"]) for c in curves if c["mode"] in ("dense", "sparse+photo")}):
        lines_c, uniform_c = by.get((mode, modality, "beams")), by.get((mode, modality, "uniform_match_beams"))
        if not lines_c or not uniform_c:
            continue
        a = {k: y for k, _, y in lines_c["points"]}
        b = {k: y for k, _, y in uniform_c["points"]}
        wins = [k for k in sparse_levels if k in a and k in b and b[k] < a[k]]
        compared = [k for k in sparse_levels if k in a and k in b]
        if compared:
            out.append(f"{modality}, {dict(TRAININGS)[mode]}: uniform sampling beats scan lines at "
                       f"{len(wins)} of {len(compared)} sparse levels ({', '.join(f'{k} beams' for k in compared)}).")
    d_c, rgbd_c = by.get(("dense", "d", "beams")), by.get(("dense", "rgbd", "beams"))
    if d_c and rgbd_c:
        gains = rmse_ratios(d_c, rgbd_c, levels)
        if gains:
            text = ", ".join(f"{k} beams {g:.2f}" for k, g in gains.items())
            most = max(gains, key=gains.get)
            out.append(f"RMSE(d) / RMSE(rgbd), supervised, scan lines: {text}; the image helps most at "
                       f"{most} beams (the paper: most at low counts).")
    if pnp:
        rates = {key: stats["rate"] for key, stats in pnp.items() if stats["n_pairs"]}
        text = ", ".join(f"{key} {100 * rate:.0f} %" for key, rate in sorted(rates.items()))
        out.append(f"PnP success per level: {text}. The paper: self-supervision breaks down below ~"
                   f"{SELF_SUP_MIN_BEAMS} scan lines because PnP fails.")
        self_c, sup_c = by.get(("sparse+photo", "rgbd", "beams")), by.get(("dense", "rgbd", "beams"))
        if self_c and sup_c:
            ratio = rmse_ratios(self_c, sup_c, levels)
            if ratio:
                out.append("self-supervised / supervised RMSE (rgbd, scan lines): "
                           + ", ".join(f"{k} beams {r:.2f}" for k, r in ratio.items()) + ".")
    return out or ["(no finished runs)"]


if __name__ == "__main__":
    sys.exit(main())
