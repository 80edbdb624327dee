"""Reproduce Table 3 of Ma et al. (ICRA 2019), the training methods, each run trained to convergence.

    python scripts/reproduce_table3.py                               # CPU scale, synthetic set (~2 h)
    python scripts/reproduce_table3.py --part 0/2 & python scripts/reproduce_table3.py --part 1/2 --threads 1
    python scripts/reproduce_table3.py --scale paper --data-folder KITTI_ROOT

Every row is one recipe, ``configs/table3_cpu_<row>.toml`` at the CPU scale and ``configs/table3_<row>.toml``
at the paper's: photometric loss only (``-m photo``), self-supervised (``-m sparse+photo``: sparse LiDAR +
photometric + smoothness) and supervised (``-m dense``: semi-dense GT), the paper's network and loss
(``--scaffold none``), each trained with ``--n-seeds`` seeds; and the same three refining the IP-Basic fill
(``--scaffold ipbasic``, ours, the first seed). Each run's last checkpoint is evaluated on the validation
selection beside the classical fills, in three regions of the synthetic set: (a) the semi-dense GT (the
paper's protocol), (b) the dense GT over the whole frame, (c) the dense GT above the topmost semi-dense GT
row, where the paper argues (a) underrates self-supervision. Each run's per-epoch validation RMSE is
checked against the convergence rule of scripts/convergence.py (the mean of the last quarter of the
epochs within ``--tolerance`` of the quarter's before); a run that fails it goes on for one more learning-rate stage, up to
``--max-extra-stages``. Writes OUT/results/table3.md (+ table3.json).

Re-running skips finished runs and resumes an interrupted one from its last checkpoint. ``--part I/N``
runs every N-th run only (two parts with ``--threads 1`` side by side use both cores of a 2-core machine
fully); the invocation that finds every run finished writes the table.
"""
from __future__ import annotations

import csv
import math
import sys
from dataclasses import dataclass
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import convergence  # noqa: E402
import experiment_utils as xu  # noqa: E402

REPO_ROOT = Path(__file__).resolve().parents[1]
CONFIGS_DIR = REPO_ROOT / "configs"
HELP_DEFAULTS = {"train_samples": "the recipe's", "epochs": "the recipe's", "val_samples": "the recipe's"}
METRIC_KEYS = ("rmse", "mae", "irmse", "imae")


@dataclass(frozen=True)
class Row:
    """One row of the table: ``key`` (findings), ``recipe`` (configs/table3[_cpu]_<recipe>.toml), ``title``,
    ``paper_rmse`` (Table 3, KITTI val, mm; None: not a row of the paper), ``paper_network`` (trained with
    every seed; the scaffold rows with the first)."""
    key: str
    recipe: str
    title: str
    paper_rmse: float | None
    paper_network: bool


ROWS = (Row("photo", "photo", "photometric only", 1901.16, True),
        Row("sparse+photo", "sparse_photo", "self-supervised (sparse + photo)", 1384.85, True),
        Row("dense", "dense", "supervised (semi-dense GT)", 878.56, True),
        Row("photo+scaffold", "photo_scaffold", "photometric only + scaffold (ours)", None, False),
        Row("sparse+photo+scaffold", "sparse_photo_scaffold", "self-supervised + scaffold (ours)", None, False),
        Row("dense+scaffold", "dense_scaffold", "supervised + scaffold, L1 (ours)", None, False))


def recipe_path(row: Row, scale: str) -> Path:
    """The row's recipe file at ``scale`` ("cpu" or "paper")."""
    return CONFIGS_DIR / f"table3_{'cpu_' if scale == 'cpu' else ''}{row.recipe}.toml"


def jobs(seeds: list[int]) -> list[tuple[Row, int, str]]:
    """(row, seed, run name) of every run, in the order they are trained: the paper's rows seed by seed,
    then the scaffold rows."""
    out = [(row, seed, f"{row.recipe}-s{seed}") for seed in seeds for row in ROWS if row.paper_network]
    return out + [(row, seeds[0], f"{row.recipe}-s{seeds[0]}") for row in ROWS if not row.paper_network]


def parse_part(text: str) -> tuple[int, int]:
    """``"I/N"`` -> (I, N), 0 <= I < N."""
    try:
        index, count = (int(v) for v in text.split("/"))
    except ValueError:
        raise ValueError(f"--part: expected I/N (e.g. 0/2), got {text!r}") from None
    if not 0 <= index < count:
        raise ValueError(f"--part: expected 0 <= I < N, got {text!r}")
    return index, count


def build_parser():
    parser = xu.base_parser(__doc__, "table3", HELP_DEFAULTS)
    parser.add_argument("--n-seeds", type=int, default=2,
                        help="seeds of each paper row: --seed, --seed + 1, ... (default 2)")
    parser.add_argument("--tolerance", type=float, default=0.03,
                        help="convergence rule: largest relative change of the mean validation RMSE from the "
                             "quarter of the epochs before the last to the last (default 0.03)")
    parser.add_argument("--max-extra-stages", type=int, default=1,
                        help="a run that fails the rule goes on for one more learning-rate stage (the recipe's "
                             "--lr-step epochs at half the learning rate), at most this many times (default 1)")
    parser.add_argument("--part", default="0/1", metavar="I/N",
                        help="run every N-th run only, starting at the I-th (default 0/1: all); part 0 also "
                             "scores the classical fills")
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        part = parse_part(args.part)
    except ValueError as exc:
        parser.error(str(exc))
    if args.max_extra_stages < 0:
        parser.error(f"--max-extra-stages: expected >= 0, got {args.max_extra_stages}")
    if args.n_seeds < 1:
        parser.error(f"--n-seeds: expected >= 1, got {args.n_seeds}")
    out = xu.output_folder(args, "table3")
    timer = xu.Timer()
    runner = xu.Runner(out, xu.data_args(args.scale, args.data_folder, args.cache_dir))
    pose_cache = args.pose_cache or out / "pose_cache"
    train_extra, eval_args = scale_options(args)
    budget = (args.epochs or recipe_value("epochs", args.scale), recipe_value("lr_step", args.scale))
    seeds = [args.seed + i for i in range(args.n_seeds)]
    all_jobs = jobs(seeds)
    runs = {}
    for index, (row, seed, name) in enumerate(all_jobs):
        if index % part[1] != part[0]:
            continue
        train = ["--config", str(recipe_path(row, args.scale)), "--seed", str(seed), "--pose-cache", str(pose_cache),
                 *train_extra]
        runs[name] = train_to_convergence(runner, name, train, eval_args, budget, args)
    if part[0] == 0:
        baselines = runner.baselines("baselines", eval_args, val="select")
    missing = [name for _, _, name in all_jobs if not (out / "runs" / name / "result.json").is_file()]
    if part[0] != 0 or missing:
        print(f"table3: this part's runs are finished; the table is written by an invocation that finds every run "
              f"finished (missing: {', '.join(missing) or 'baselines'})")
        return 0
    for _, _, name in all_jobs:
        if name not in runs:
            runs[name] = {**xu.read_json(out / "runs" / name / "result.json"),
                          "convergence": run_convergence(out / "runs" / name / "val.csv", args.tolerance)}
    pnp = xu.pnp_success_rate(pose_cache)
    files = write_table(out / "results", all_jobs, runs, baselines, pnp, args, timer.elapsed(), argv)
    xu.publish(files, args.publish)
    print((out / "results" / "table3.md").read_text())
    return 0


def scale_options(args) -> tuple[list[str], list[str]]:
    """(main.py options appended to every recipe's training, those of every evaluation and the fills)."""
    train, evaluate = ["--no-progress"], ["--no-progress"]
    if args.scale == "cpu":
        speed = ["--threads", str(args.threads), "-w", "1"]
        train += speed
        evaluate += [*speed, "--crop", *map(str, args.eval_crop or (0, 0))]  # 0 0: the whole frame
    if args.train_samples:
        train += ["--max-train-samples", str(args.train_samples)]
    if args.epochs:
        train += ["--epochs", str(args.epochs)]
    if args.train_crop:
        train += ["--crop", *map(str, args.train_crop)]
    n_val = args.val_samples or (recipe_value("max_val_samples", args.scale))
    if n_val:
        train += ["--max-val-samples", str(n_val)]
        evaluate += ["--max-val-samples", str(n_val)]
    return train, evaluate


def train_to_convergence(runner: xu.Runner, name: str, train: list[str], eval_args: list[str],
                         budget: tuple[int, int | None], args) -> dict:
    """Train run ``name`` (its recipe, ``train``); while it fails the convergence rule, continue it by one more
    learning-rate stage (the recipe's ``--lr-step`` epochs, the learning rate halved once more), at most
    ``--max-extra-stages`` times. ``budget``: (the recipe's epochs, its --lr-step or None). Returns its result
    with "convergence" (``run_convergence``)."""
    result = runner.train_and_evaluate(name, train, eval_args, val="select")
    n_recipe, stage = budget[0], budget[1] or budget[0]
    cap = n_recipe + args.max_extra_stages * stage
    val_csv = runner.runs_dir / name / "val.csv"
    conv = run_convergence(val_csv, args.tolerance)
    while not conv["converged"] and len(conv["rmse"]) < cap:
        done = len(conv["rmse"])
        target = min(cap, n_recipe + stage * math.ceil((done - n_recipe + 1) / stage))
        result = runner.extend(name, target, eval_args, val="select")
        conv = run_convergence(val_csv, args.tolerance)
    if result.get("n_epochs", n_recipe) != len(conv["rmse"]):  # an extension was stopped before its evaluation
        result = runner.extend(name, len(conv["rmse"]), eval_args, val="select")
    return {**result, "convergence": conv}


def recipe_value(dest: str, scale: str):
    """An option's value in the recipes of ``scale`` (they agree on it; checked by the tests)."""
    import options
    return getattr(options.parse_args(["--config", str(recipe_path(ROWS[0], scale))]), dest)


def run_convergence(val_csv: Path, tolerance: float) -> dict:
    """The convergence rule (scripts/convergence.py) on a run's per-epoch validation RMSE.

    Returns:
        {"rmse": [per epoch, mm], "steps": [training steps at each epoch's end], "trend": mean of the last
        quarter / mean of the quarter before - 1, "tail_spread": (max - min) / min over the last quarter
        (the validation's epoch-to-epoch noise), "converged": |trend| < tolerance, "steps_to_converge":
        the steps at the end of the first quarter-long window from which every later window's mean stays
        within ``tolerance`` of the last quarter's (None when not converged)}.
    """
    with val_csv.open(newline="") as handle:
        rows = [r for r in csv.DictReader(handle) if r.get("rmse") not in (None, "", "nan")]
    rmse, steps = [float(r["rmse"]) for r in rows], [int(float(r["step"])) for r in rows]
    change = convergence.trend(rmse) if all(math.isfinite(v) for v in rmse) else None
    if change is None:
        return {"rmse": rmse, "steps": steps, "trend": None, "tail_spread": None, "converged": False,
                "steps_to_converge": None}
    _, rel = convergence.spread(rmse)
    n_tail = max(2, len(rmse) // 4)
    means = [sum(rmse[i:i + n_tail]) / n_tail for i in range(len(rmse) - n_tail + 1)]
    first = next(i for i in range(len(means)) if all(abs(m / means[-1] - 1) < tolerance for m in means[i:]))
    converged = abs(change) < tolerance
    return {"rmse": rmse, "steps": steps, "trend": change, "tail_spread": rel, "converged": converged,
            "steps_to_converge": steps[first + n_tail - 1] if converged else None}


def row_runs(row: Row, all_jobs, runs: dict) -> list[dict]:
    return [runs[name] for r, _, name in all_jobs if r is row]


def mean_metrics(results: list[dict], region: str) -> dict | None:
    """Mean over seeds of each metric in ``region``, with ``rmse_half_range`` / ``mae_half_range``."""
    per_seed = [r["results"].get(region) for r in results]
    if not per_seed or any(m is None for m in per_seed):
        return None
    out = {key: sum(m[key] for m in per_seed) / len(per_seed) for key in METRIC_KEYS}
    for key in ("rmse", "mae"):
        out[f"{key}_half_range"] = (max(m[key] for m in per_seed) - min(m[key] for m in per_seed)) / 2
    return out


def rows_for(region: str, all_jobs, runs: dict, baselines: dict, with_paper: bool) -> list[list[str]]:
    """Cells of one region's table: mean +- half range over seeds (RMSE, MAE), the paper's RMSE."""
    table = []
    for row in ROWS:
        results = row_runs(row, all_jobs, runs)
        mean = mean_metrics(results, region)
        cells = [row.title, str(len(results))]
        if mean is None:
            cells += ["-"] * 4
        else:
            spread = [f" ± {xu.fmt(mean[k + '_half_range'])}" if len(results) > 1 else "" for k in ("rmse", "mae")]
            cells += [xu.fmt(mean["rmse"]) + spread[0], xu.fmt(mean["mae"]) + spread[1],
                      xu.fmt(mean["irmse"], 2), xu.fmt(mean["imae"], 2)]
        table.append(cells + ([xu.fmt(row.paper_rmse) if row.paper_rmse else "-"] if with_paper else []))
    for key in xu.BASELINES:
        cells = [xu.BASELINE_TITLES[key], "-", *xu.metric_cells(baselines["results"][key].get(region), METRIC_KEYS)]
        paper = f"{xu.IP_BASIC_PUBLISHED['rmse']:.0f} (test)" if key == "ip_basic" else "-"
        table.append(cells + ([paper] if with_paper else []))
    return table


def convergence_rows(all_jobs, runs: dict, tolerance: float) -> list[list[str]]:
    table = []
    for row, seed, name in all_jobs:
        conv = runs[name]["convergence"]
        tail = conv["rmse"][-max(2, len(conv["rmse"]) // 4):]
        verdict = "-" if conv["trend"] is None else \
            f"{'pass' if conv['converged'] else 'FAIL'} ({100 * conv['trend']:+.1f} %)"
        noise = "-" if conv["tail_spread"] is None else f"{100 * conv['tail_spread']:.1f} %"
        table.append([row.title, str(seed), str(conv["steps"][-1] if conv["steps"] else "-"),
                      ", ".join(f"{v:.0f}" for v in tail), verdict, noise,
                      str(conv["steps_to_converge"] or "-"), f"{runs[name]['wall_s']['train'] / 60:.1f}"])
    return table


def region_rmse(all_jobs, runs: dict, region: str) -> dict[str, float | None]:
    means = {row.key: mean_metrics(row_runs(row, all_jobs, runs), region) for row in ROWS}
    return {key: None if m is None else m["rmse"] for key, m in means.items()}


def ordering_holds(rmse: dict, suffix: str = "") -> bool:
    """The paper's ordering: photometric only worst, supervised best (photo > sparse+photo > dense)."""
    return rmse[f"photo{suffix}"] > rmse[f"sparse+photo{suffix}"] > rmse[f"dense{suffix}"]


def findings(all_jobs, runs: dict, baselines: dict) -> list[str]:
    """Statements computed from the numbers (never assumed): per region the order of the mean RMSEs,
    whether the paper's ordering holds, and self-supervised / supervised against region (a)."""
    titles = {row.key: row.title.split(" (")[0] for row in ROWS}
    gt = region_rmse(all_jobs, runs, "gt")
    out = []
    for label, region in zip("abc", xu.REGIONS):
        rmse = region_rmse(all_jobs, runs, region)
        if any(v is None for v in rmse.values()):
            continue
        order = sorted(rmse, key=rmse.get)
        line = f"({label}) {xu.REGION_TITLES[region]}: mean RMSE " + " < ".join(
            f"{titles[k]} {rmse[k]:.0f}" for k in order) + " mm"
        for suffix, what in (("", "the paper's network"), ("+scaffold", "with the scaffold")):
            line += (f"; {what}: the paper's ordering (photo worst, supervised best) "
                     f"{'holds' if ordering_holds(rmse, suffix) else 'does NOT hold'}")
        if region != "gt":
            ratio_a, ratio = gt["sparse+photo"] / gt["dense"], rmse["sparse+photo"] / rmse["dense"]
            line += (f"; self-supervised / supervised = {ratio:.2f} (on (a) {ratio_a:.2f}): the gap "
                     f"{'shrinks' if ratio < ratio_a else 'does not shrink'} away from the semi-dense GT")
        for key in ("ip_basic", "nearest"):
            baseline = (baselines["results"][key].get(region) or {}).get("rmse")
            if baseline is not None:
                beaten = [titles[k] for k in order if rmse[k] < baseline]
                line += (f"; {xu.BASELINE_TITLES[key]} {baseline:.0f} mm is beaten by "
                         + (", ".join(beaten) if beaten else "no network"))
        out.append(line + ".")
    return out


def verdict(all_jobs, runs: dict) -> str:
    """The two-sentence answer: does the paper's ordering hold at convergence in each region, and does the
    top region show self-supervision under-rated by the semi-dense GT."""
    names = [name for row, _, name in all_jobs if row.paper_network]
    n_conv = sum(bool(runs[n]["convergence"]["converged"]) for n in names)
    regions = {region: region_rmse(all_jobs, runs, region) for region in xu.REGIONS}
    held = [f"{'holds' if ordering_holds(regions[r]) else 'does NOT hold'} on the {xu.REGION_TITLES[r]}"
            for r in xu.REGIONS if None not in regions[r].values()]
    first = (f"With the paper's network and loss trained to convergence ({n_conv} of {len(names)} runs pass the "
             f"rule), the paper's ordering (photometric only worst, supervised best) " + ", ".join(held) + ".")
    if None in regions["top"].values():
        return first + " The top region needs the dense GT of the synthetic set (not scored here)."
    ratio_a = regions["gt"]["sparse+photo"] / regions["gt"]["dense"]
    ratio_c = regions["top"]["sparse+photo"] / regions["top"]["dense"]
    under = ratio_c < ratio_a
    return first + (f" In the top region self-supervised / supervised RMSE is {ratio_c:.2f} against {ratio_a:.2f} on "
                    f"the semi-dense GT: the semi-dense GT {'under-rates' if under else 'does not under-rate'} "
                    f"self-supervision there" + (", and self-supervision beats supervision in the top region."
                                                 if ratio_c < 1 else "."))


def write_table(folder: Path, all_jobs, runs: dict, baselines: dict, pnp: dict, args, wall_s: float,
                argv: list[str] | None) -> list[Path]:
    headers = ["method", "seeds", "RMSE", "MAE", "iRMSE", "iMAE"]
    n_frames = baselines["n_samples"]
    recipes = ", ".join(f"[{recipe_path(r, args.scale).name}](../../configs/{recipe_path(r, args.scale).name})"
                        for r in ROWS)
    lines = [f"# Table 3 -- training methods at convergence ({args.scale} scale)", "",
             verdict(all_jobs, runs), "",
             "Why the paper's self-supervised row ranks below photometric only here, measured: "
             "[docs/reproduction.md](../reproduction.md#why-self-supervised-loses-to-photometric-only-here).", "",
             f"Recipes: {recipes}. RMSE / MAE in mm (mean ± half the range over the seeds), iRMSE / iMAE in "
             "1/km (mean); mean over the validation frames of per-frame metrics; each network is its run's last "
             "checkpoint (no selection on the validation set).", "",
             f"## (a) against the semi-dense ground truth (the paper's protocol), {n_frames} frames", "",
             xu.markdown_table(headers + ["paper, KITTI val RMSE"], rows_for("gt", all_jobs, runs, baselines, True)),
             "", f"Paper: KITTI val RMSE (Table 3). IP-Basic: published KITTI *test* RMSE "
             f"{xu.IP_BASIC_PUBLISHED['rmse']}.", ""]
    if any(run["results"].get("dense") for run in runs.values()):
        lines += ["## (b) against the dense ground truth, whole frame (synthetic set only)", "",
                  xu.markdown_table(headers, rows_for("dense", all_jobs, runs, baselines, False)), "",
                  "## (c) against the dense ground truth, top region only (above the first semi-dense GT row)", "",
                  xu.markdown_table(headers, rows_for("top", all_jobs, runs, baselines, False)), ""]
    lines += ["## Convergence", "",
              f"Rule (scripts/convergence.py): the mean per-epoch validation RMSE (semi-dense GT, training crop, "
              f"{n_frames} frames) of the last quarter of the epochs is within {100 * args.tolerance:g} % of the "
              "quarter's before (rule column: that change); a run that fails goes on for one more learning-rate "
              "stage. Spread: (max - min) / min over the last quarter, the validation's epoch-to-epoch noise. Steps "
              "to convergence: the end of the first quarter-long window from which every later window's mean stays "
              f"within {100 * args.tolerance:g} % of the last quarter's.", "",
              xu.markdown_table(["run", "seed", "steps", "val RMSE, last quarter", "rule (trend)", "spread",
                                 "steps to convergence", "train min"],
                                convergence_rows(all_jobs, runs, args.tolerance)), ""]
    rate = "-" if pnp["n_pairs"] == 0 else f"{100 * pnp['rate']:.1f} %"
    lines += ["## Findings", ""] + [f"- {line}" for line in findings(all_jobs, runs, baselines)]
    lines += [f"- PnP success rate of the nearby-frame poses (photometric runs): {rate} of {pnp['n_pairs']} pairs.",
              "", "## Provenance", ""]
    compute_s = sum(r["wall_s"]["train"] + r["wall_s"]["eval"] for r in runs.values()) + baselines["wall_s"]
    scale = xu.Scale(args.scale, (), (), None, 18, f"{args.scale} scale: the recipes above, seeds "
                     f"{args.seed}..{args.seed + args.n_seeds - 1} for the paper's rows, {args.seed} for the scaffold rows")
    lines.append(xu.provenance(["scripts/reproduce_table3.py", *(argv if argv is not None else sys.argv[1:])],
                               args.seed, wall_s, scale,
                               [f"summed wall time of the runs (train + eval + baselines): {compute_s / 60:.1f} min"] +
                               [f"run {r['name']}: train {r['wall_s']['train']:.0f} s, eval {r['wall_s']['eval']:.0f} s"
                                for r in runs.values()]))
    folder.mkdir(parents=True, exist_ok=True)
    md = folder / "table3.md"
    md.write_text("\n".join(lines) + "\n")
    data = xu.write_json(folder / "table3.json", {"runs": runs, "baselines": baselines, "pnp": pnp,
                                                   "paper_rmse_mm": {r.key: r.paper_rmse for r in ROWS if r.paper_rmse},
                                                   "ip_basic_published": xu.IP_BASIC_PUBLISHED})
    return [md, data]


if __name__ == "__main__":
    sys.exit(main())
