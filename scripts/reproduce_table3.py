"""Reproduce Table 3 of Ma et al. (ICRA 2019): the training methods, same network and budget.

    python scripts/reproduce_table3.py                               # CPU scale, synthetic set
    python scripts/reproduce_table3.py --scale paper --data-folder KITTI_ROOT

Trains the rgbd network three ways -- photometric loss only (``-m photo``), self-supervised
(``-m sparse+photo``: sparse LiDAR + photometric + smoothness) and supervised (``-m dense``: semi-dense
GT) -- plus rows beyond the paper: self-supervised with ``--drop-input-points 0.5 --w-smooth 0.5``
(the previous quick start's training aids), and the four modes again refining the IP-Basic fill (``--scaffold
ipbasic``; the self-supervised ones at lr 2e-4, a tenth of the others: they start from a good depth
map and larger steps leave it; ``-m sparse`` with the scaffold is the control that says whether the
photometric term earns its place, at the paper's weight and at ``--w-photo 10``), and evaluates each last checkpoint on the validation selection, with the nearest-neighbour fill
and IP-Basic on the same frames. On the synthetic set three regions are scored: (a) the semi-dense GT
(the paper's protocol), (b) the dense GT over the whole frame, (c) the dense GT above the topmost
semi-dense GT row, where the paper argues (a) underrates self-supervision. Writes
OUT/results/table3.md (+ table3.json). Re-running skips finished runs.
"""
from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import experiment_utils as xu  # noqa: E402

CPU_DEFAULTS = {"train_samples": 200, "epochs": 6, "val_samples": 50}
# Beyond the paper: the training aids of an earlier quick start (docs/training_aids.md) (main.py --help, "loss").
AIDS = ("--drop-input-points", "0.5", "--w-smooth", "0.5")
SCAFFOLD_SELF = ("--scaffold", "ipbasic", "--lr", "2e-4")  # the last --lr wins over the scale's
# (run key, train mode, title, paper KITTI val RMSE in mm (Table 3) or None, extra main.py options)
METHODS = (("photo", "photo", "photometric only", 1901, ()),
           ("sparse+photo", "sparse+photo", "self-supervised (sparse + photo)", 1385, ()),
           ("sparse+photo+aids", "sparse+photo", "self-supervised + input-point dropout 0.5, w_smooth 0.5 (ours)",
            None, AIDS),
           ("dense", "dense", "supervised (semi-dense GT)", 879, ()),
           ("photo+scaffold", "photo", "photometric only + scaffold (ours)", None, SCAFFOLD_SELF),
           ("sparse+scaffold", "sparse", "sparse LiDAR only + scaffold (ours, control)", None, SCAFFOLD_SELF),
           ("sparse+photo+scaffold", "sparse+photo", "self-supervised + scaffold (ours)", None, SCAFFOLD_SELF),
           ("sparse+photo+scaffold+w10", "sparse+photo", "self-supervised + scaffold, w_photo 10 (ours)", None,
            (*SCAFFOLD_SELF, "--w-photo", "10")),
           ("dense+scaffold", "dense", "supervised + scaffold, L1 (ours)", None, ("--scaffold", "ipbasic", "-c", "l1")))
METRIC_KEYS = ("rmse", "mae", "irmse", "imae")


def main(argv: list[str] | None = None) -> int:
    parser = xu.base_parser(__doc__, "table3", CPU_DEFAULTS)
    args = parser.parse_args(argv)
    scale = xu.resolve_scale(args, CPU_DEFAULTS)
    out = xu.output_folder(args, "table3")
    timer = xu.Timer()
    runner = xu.Runner(out, xu.data_args(args.scale, args.data_folder, args.cache_dir))
    pose_cache = args.pose_cache or out / "pose_cache"
    runs = {}
    for key, mode, _, _, extra in METHODS:
        train = [*scale.train_args, "-m", mode, "-i", "rgbd", "--seed", str(args.seed), "--pose-cache", str(pose_cache),
                 *extra]
        runs[key] = runner.train_and_evaluate(f"{key.replace('+', '_')}-rgbd", train, scale.eval_args, val="select")
    baselines = runner.baselines("baselines", scale.eval_args, val="select")
    pnp = xu.pnp_success_rate(pose_cache)
    files = write_table(out / "results", runs, baselines, pnp, scale, args, timer.elapsed(), argv)
    xu.publish(files, args.publish)
    print((out / "results" / "table3.md").read_text())
    return 0


def rows_for(region: str, runs: dict, baselines: dict, with_paper: bool) -> list[list[str]]:
    rows = []
    for key, _, title, paper_rmse, _ in METHODS:
        cells = [title, *xu.metric_cells(runs[key]["results"].get(region), METRIC_KEYS)]
        rows.append(cells + (["-" if paper_rmse is None else str(paper_rmse)] if with_paper else []))
    for key in xu.BASELINES:
        cells = [xu.BASELINE_TITLES[key], *xu.metric_cells(baselines["results"][key].get(region), METRIC_KEYS)]
        paper = (f"{xu.IP_BASIC_PUBLISHED['rmse']:.2f} (test)" if key == "ip_basic" else "-")
        rows.append(cells + ([paper] if with_paper else []))
    return rows


def photo_weight(key: str) -> str:
    """The --w-photo of METHODS row ``key``: its own option, else main.py's default."""
    extra = next(extra for k, *_, extra in METHODS if k == key)
    if "--w-photo" in extra:
        return extra[extra.index("--w-photo") + 1]
    import options
    return f"{options.build_parser().get_default('w_photo'):g}"


def findings(runs: dict, baselines: dict) -> list[str]:
    """Statements computed from the numbers (never assumed)."""
    titles = {key: title for key, _, title, _, _ in METHODS}
    out = []
    for label, region in zip("abc", xu.REGIONS):
        rmse = {key: (runs[key]["results"].get(region) or {}).get("rmse") for key, *_ in METHODS}
        if any(v is None for v in rmse.values()):
            continue
        order = sorted(rmse, key=rmse.get)
        text = " < ".join(f"{titles[m].split(' (')[0]} {rmse[m]:.0f}" for m in order)
        line = f"({label}) {xu.REGION_TITLES[region]}: RMSE {text} mm"
        if region == "gt":
            for suffix, what in (("", "the paper's networks"), ("+scaffold", "with the scaffold")):
                holds = rmse[f"photo{suffix}"] > rmse[f"sparse+photo{suffix}"] > rmse[f"dense{suffix}"]
                line += (f"; {what}: the paper's ordering (photo worst, supervised best) "
                         f"{'holds' if holds else 'does NOT hold'}")
        else:
            ratio_a = runs["sparse+photo"]["results"]["gt"]["rmse"] / runs["dense"]["results"]["gt"]["rmse"]
            ratio = rmse["sparse+photo"] / rmse["dense"]
            line += (f"; self-supervised / supervised = {ratio:.2f} (on (a) {ratio_a:.2f}): "
                     f"the gap {'shrinks' if ratio < ratio_a else 'does not shrink'} away from the semi-dense GT")
        for key in ("sparse+photo+scaffold", "sparse+photo+scaffold+w10"):
            weight = photo_weight(key)
            gain = rmse[key] / rmse["sparse+scaffold"] - 1
            line += (f"; the photometric term (w_photo {weight}) with the scaffold: sparse+photo vs sparse "
                     f"{100 * gain:+.1f} % RMSE ({'earns its place' if gain < 0 else 'does not help'})")
        for key in ("ip_basic", "nearest"):
            baseline = (baselines["results"][key].get(region) or {}).get("rmse")
            if baseline is not None:
                beaten = [titles[m].split(" (")[0] for m in order if rmse[m] < baseline]
                line += (f"; {xu.BASELINE_TITLES[key]} {baseline:.0f} mm is beaten by "
                         + (", ".join(beaten) if beaten else "no network"))
        out.append(line + ".")
    return out


def write_table(folder: Path, runs: dict, baselines: dict, pnp: dict, scale: xu.Scale, args, wall_s: float,
                argv: list[str] | None) -> list[Path]:
    headers = ["method", "RMSE", "MAE", "iRMSE", "iMAE"]
    n_frames = baselines["n_samples"]
    lines = [f"# Table 3 -- training methods ({args.scale} scale)", "",
             "RMSE / MAE in mm, iRMSE / iMAE in 1/km; mean over the validation frames of per-frame metrics; the "
             "networks are the last checkpoints (no selection on the validation set).", "",
             f"## (a) against the semi-dense ground truth (the paper's protocol), {n_frames} frames", "",
             xu.markdown_table(headers + ["paper, KITTI val RMSE"], rows_for("gt", runs, baselines, True)), "",
             f"Paper: KITTI val RMSE (Table 3). IP-Basic: published KITTI *test* numbers RMSE "
             f"{xu.IP_BASIC_PUBLISHED['rmse']}, MAE {xu.IP_BASIC_PUBLISHED['mae']}, iRMSE "
             f"{xu.IP_BASIC_PUBLISHED['irmse']}, iMAE {xu.IP_BASIC_PUBLISHED['imae']}.", ""]
    if any(run["results"].get("dense") for run in runs.values()):
        lines += ["## (b) against the dense ground truth, whole frame (synthetic set only)", "",
                  xu.markdown_table(headers, rows_for("dense", runs, baselines, False)), "",
                  "## (c) against the dense ground truth, top region only (above the first semi-dense GT row)", "",
                  xu.markdown_table(headers, rows_for("top", runs, baselines, False)), ""]
    rate = "-" if pnp["n_pairs"] == 0 else f"{100 * pnp['rate']:.1f} %"
    lines += ["## Findings", ""] + [f"- {line}" for line in findings(runs, baselines)]
    lines += [f"- PnP success rate of the nearby-frame poses (photometric runs): {rate} of {pnp['n_pairs']} pairs.",
              "", "## Provenance", ""]
    compute_s = sum(r["wall_s"]["train"] + r["wall_s"]["eval"] for r in runs.values()) + baselines["wall_s"]
    lines.append(xu.provenance(["scripts/reproduce_table3.py", *(argv if argv is not None else sys.argv[1:])],
                               args.seed, wall_s, scale,
                               [f"summed wall time of the runs (train + eval + baselines): {compute_s / 60:.1f} min"] +
                               [f"run {r['name']}: train {r['wall_s']['train']:.0f} s, eval {r['wall_s']['eval']:.0f} s"
                                for r in runs.values()]))
    folder.mkdir(parents=True, exist_ok=True)
    md = folder / "table3.md"
    md.write_text("\n".join(lines) + "\n")
    data = xu.write_json(folder / "table3.json", {"runs": runs, "baselines": baselines, "pnp": pnp,
                                                   "paper_rmse_mm": {k: p for k, _, _, p, _ in METHODS if p is not None},
                                                   "ip_basic_published": xu.IP_BASIC_PUBLISHED})
    return [md, data]


if __name__ == "__main__":
    sys.exit(main())
