"""Reproduce Table 2 of Ma et al. (ICRA 2019): the ablation of the network and training switches.

    python scripts/reproduce_ablation.py                              # CPU scale: input d, ~20 min
    python scripts/reproduce_ablation.py --scale paper --data-folder KITTI_ROOT --inputs d gd

Each row changes one switch of the first row (supervised by the semi-dense GT): loss L1 instead of
L2, the other ResNet depth, no skip connections, width / 2 and / 4, 4 or 3 encoder-decoder pairs,
max-pooling after conv1, dropout + weight decay; for input gd also the conv1 channel split (paper:
16/48 = the first row, 32/32, 8/24) and RGB instead of grey. The table uses the paper's layout: a cell
left empty is the same as in the first row. Writes OUT/results/ablation.md (+ ablation.json).

At the CPU scale the first row is ResNet-18 of width 16, so the widths are 16 / 8 / 4 (the paper's
64 / 32 / 16 scaled by 1/4), the ResNet row tries 34, and only input d is run by default.
"""
from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import experiment_utils as xu  # noqa: E402

CPU_DEFAULTS = {"train_samples": 160, "epochs": 5, "val_samples": 50}
COLUMNS = ("input", "loss", "encoder", "skip", "width", "pairs", "max-pool", "dropout + wd", "split d/img", "image")
DROPOUT, WEIGHT_DECAY = 0.2, 1e-4  # the paper does not state its values (not found in our sources)
# The paper's Table 2 (KITTI val RMSE, mm; ../shared/paper/tables.md): per row, the paper's row that changes the
# same switch. The paper's first rows differ from ours (ResNet-34; d at F1 = 32, the image rows Gray at F1 = 64),
# so compare directions of change, not values.
PAPER_TABLE2 = {
    'd': {
        'base': '1003.78 (ResNet-18)',
        'loss_l1': '1170.58 (L1)',
        'resnet34': '991.35 (first row)',
        'no_skip': '1060.64 (no skips)',
        'width_half': '991.35 (F1 = 32, first row)',
        'width_quarter': '1015.20 (F1 = 16)',
        'pairs4': '996.02 (4 pairs)',
        'pairs3': '1005.94 (3 pairs)',
        'maxpool': '1045.06 (max-pool)',
        'dropout_wd': '1002.43 (dropout & wd)',
    },
    'gd': {
        'base': '875.48 (ResNet-18)',
        'loss_l1': '-',
        'resnet34': '856.75 (first row, Gray)',
        'no_skip': '1070.79 (no skips)',
        'width_half': '887.47 (8/24, F1 = 32)',
        'width_quarter': '-',
        'pairs4': '857.15 (4 pairs)',
        'pairs3': '857.45 (3 pairs)',
        'maxpool': '859.53 (max-pool)',
        'dropout_wd': '-',
        'split_half': '868.97 (split 32/32)',
        'split_narrow': '887.47 (8/24, F1 = 32)',
        'rgb': '859.53 (RGB)',
    },
}

# At --scale paper the rows are the paper's own (d: ResNet-34 at F1 = 32; gd: Gray, ResNet-34, F1 = 64), so each
# row's paper cell is the same setting's number ("-": a row the paper does not have).
PAPER_TABLE2_PAPER_SCALE = {
    modality: {**{row: cell for row, cell in rows.items() if row not in ("base", "resnet34")}, **changes}
    for modality, rows, changes in (
        ("d", PAPER_TABLE2["d"], {"base": "991.35 (first row)", "resnet18": "1003.78 (ResNet-18)",
                                  "width_half": "1015.20 (F1 = 16)", "width_quarter": "-"}),
        ("gd", PAPER_TABLE2["gd"], {"base": "856.75 (first row, Gray)", "resnet18": "875.48 (ResNet-18)",
                                    "width_half": "-", "width_quarter": "-"}))
}


def paper_column(scale_name: str) -> dict:
    """The paper's Table 2 numbers keyed by this scale's row names."""
    return PAPER_TABLE2_PAPER_SCALE if scale_name == "paper" else PAPER_TABLE2


def base_setting(modality: str, layers: int, width: int) -> dict:
    """The first row: L2 loss, skips, 5 pairs, no max-pool, no regularisation, grey image for 'gd'."""
    return {"input": modality, "loss": "l2", "layers": layers, "skip": True, "width": width, "pairs": 5,
            "maxpool": False, "regularise": False, "split": None, "image": "grey" if modality == "gd" else "-"}


def grid(modality: str, layers: int, width: int) -> list[tuple[str, dict]]:
    """(row name, setting) of the ablation rows for one input."""
    base = base_setting(modality, layers, width)
    other_layers = 18 if layers == 34 else 34
    rows = [("base", base),
            ("loss_l1", {**base, "loss": "l1"}),
            (f"resnet{other_layers}", {**base, "layers": other_layers}),
            ("no_skip", {**base, "skip": False}),
            ("width_half", {**base, "width": width // 2}),
            ("width_quarter", {**base, "width": width // 4}),
            ("pairs4", {**base, "pairs": 4}),
            ("pairs3", {**base, "pairs": 3}),
            ("maxpool", {**base, "maxpool": True}),
            ("dropout_wd", {**base, "regularise": True})]
    if modality == "gd":
        rows += [("split_half", {**base, "split": (width // 2, width // 2)}),
                 ("split_narrow", {**base, "width": width // 2, "split": (width // 8, 3 * width // 8)}),
                 ("rgb", {**base, "input": "rgbd", "image": "rgb"})]
    return rows


def setting_args(setting: dict) -> list[str]:
    """main.py options of a setting."""
    args = ["-i", setting["input"], "-c", setting["loss"], "-l", str(setting["layers"]), "--width", str(setting["width"]),
            "--pairs", str(setting["pairs"])]
    if not setting["skip"]:
        args.append("--no-skip")
    if setting["maxpool"]:
        args.append("--maxpool")
    if setting["regularise"]:
        args += ["--dropout", str(DROPOUT), "--weight-decay", str(WEIGHT_DECAY)]
    if setting["split"] is not None:
        args += ["--split", *map(str, setting["split"])]
    return args


def setting_cells(setting: dict) -> list[str]:
    """The switch columns of a table row (COLUMNS order)."""
    split = setting["split"]
    if split is None and setting["input"] in ("gd", "rgbd"):
        n_depth = round(setting["width"] * 0.25)
        split = (n_depth, setting["width"] - n_depth)
    return [setting["input"], setting["loss"].upper(), f"ResNet-{setting['layers']}", "yes" if setting["skip"] else "no",
            str(setting["width"]), str(setting["pairs"]), "yes" if setting["maxpool"] else "no",
            f"{DROPOUT} / {WEIGHT_DECAY:g}" if setting["regularise"] else "no",
            "-" if split is None else f"{split[0]}/{split[1]}", setting["image"]]


def base_width(scale: xu.Scale, modality: str) -> int:
    """conv1 width of the first row: the scale's, else the paper's (32 for input d, 64 with an image)."""
    return scale.width or (32 if modality == "d" else 64)


def strip_scale_network(train_args: tuple[str, ...]) -> list[str]:
    """The scale's training options without -l / --width (each row sets its own)."""
    out, skip = [], 0
    for arg in train_args:
        if skip:
            skip -= 1
            continue
        if arg in ("-l", "--layers", "--width"):
            skip = 1
            continue
        out.append(arg)
    return out


def main(argv: list[str] | None = None) -> int:
    parser = xu.base_parser(__doc__, "ablation", CPU_DEFAULTS)
    parser.add_argument("--inputs", nargs="+", choices=("d", "gd"), default=None,
                        help="inputs of the ablation (default: cpu d; paper d gd)")
    parser.add_argument("--rows", nargs="+", default=None, metavar="ROW",
                        help="only these rows (names as in the result folders, e.g. base loss_l1 pairs3)")
    args = parser.parse_args(argv)
    scale = xu.resolve_scale(args, CPU_DEFAULTS)
    inputs = args.inputs or (["d"] if args.scale == "cpu" else ["d", "gd"])
    if args.rows:  # a misspelt row would silently train the base row alone
        known = {name for modality in inputs for name, _ in grid(modality, scale.layers, base_width(scale, modality))}
        unknown = sorted(set(args.rows) - known)
        if unknown:
            parser.error(f"--rows {' '.join(unknown)}: not a row at --scale {args.scale} (rows: {' '.join(sorted(known))})")
    out = xu.output_folder(args, "ablation")
    timer = xu.Timer()
    runner = xu.Runner(out, xu.data_args(args.scale, args.data_folder, args.cache_dir))
    common = strip_scale_network(scale.train_args)
    results = {}
    for modality in inputs:
        for name, setting in grid(modality, scale.layers, base_width(scale, modality)):
            if args.rows and name not in args.rows and name != "base":
                continue
            train = [*common, "-m", "dense", *setting_args(setting), "--seed", str(args.seed)]
            run = runner.train_and_evaluate(f"{modality}-{name}", train, scale.eval_args, val="select")
            results[f"{modality}-{name}"] = (setting, run)
    baselines = runner.baselines("baselines", scale.eval_args, val="select")
    files = write_table(out / "results", results, baselines, inputs, scale, args, timer.elapsed(), argv)
    xu.publish(files, args.publish)
    print((out / "results" / "ablation.md").read_text())
    return 0


def write_table(folder: Path, results: dict, baselines: dict, inputs, scale: xu.Scale, args,
                wall_s: float, argv) -> list[Path]:
    folder.mkdir(parents=True, exist_ok=True)
    metric_headers = ["RMSE", "MAE", "iRMSE", "iMAE"]
    has_dense = any(run["results"].get("dense") for _, run in results.values())
    extra_headers = ["RMSE dense GT", "RMSE top"] if has_dense else []
    lines = [f"# Table 2 -- ablation ({args.scale} scale)", "",
             "Supervised (semi-dense GT) training; metrics of the last checkpoint against the semi-dense GT of the "
             "validation selection (RMSE / MAE mm, iRMSE / iMAE 1/km)"
             + ("; RMSE against the synthetic dense GT over the frame and in the top region beside" if has_dense else "")
             + ". An empty switch cell = as in the input's first row.", ""]
    for modality in inputs:
        rows = [(key, setting, run) for key, (setting, run) in results.items() if key.startswith(f"{modality}-")]
        if not rows:
            continue
        table = []
        for key, setting, run in rows:
            regions = run["results"]
            cells = setting_cells(setting) + xu.metric_cells(regions.get("gt"))
            if has_dense:
                cells += [xu.fmt((regions.get("dense") or {}).get("rmse")), xu.fmt((regions.get("top") or {}).get("rmse"))]
            table.append(cells + [paper_column(args.scale).get(modality, {}).get(row_name(key), "-")])
        table = xu.blank_repeats(table, columns=range(1, len(COLUMNS)))
        lines += [f"## input {modality}", "",
                  xu.markdown_table([*COLUMNS, *metric_headers, *extra_headers, "paper, KITTI val RMSE"], table,
                                    align=["l"] * len(COLUMNS) + ["r"] * (len(metric_headers) + len(extra_headers) + 1)),
                  ""]
    lines += ["## Classical baselines on the same frames", ""]
    rows = []
    for key in xu.BASELINES:
        regions = baselines["results"][key]
        cells = [xu.BASELINE_TITLES[key], *xu.metric_cells(regions.get("gt"))]
        if has_dense:
            cells += [xu.fmt((regions.get("dense") or {}).get("rmse")), xu.fmt((regions.get("top") or {}).get("rmse"))]
        published = (f"{xu.IP_BASIC_PUBLISHED['rmse']} (test)" if key == "ip_basic" else "-")
        rows.append(cells + [published])
    lines += [xu.markdown_table(["method", *metric_headers, *extra_headers, "published KITTI RMSE"], rows), ""]
    lines += ["## Findings", ""] + [f"- {line}" for line in findings(results)]
    lines += ["- The paper column is its Table 2 row that changes the same switch (its first rows are ResNet-34, d at "
              "F1 = 32, the image rows Gray at F1 = 64): compare the direction of each change, not the values.",
              "", "## Provenance", ""]
    compute_s = sum(run["wall_s"]["train"] + run["wall_s"]["eval"] for _, run in results.values()) + baselines["wall_s"]
    notes = [f"dropout {DROPOUT} and weight decay {WEIGHT_DECAY:g} in the regularised row (the paper's values unknown)",
             f"summed wall time of the runs (train + eval + baselines): {compute_s / 60:.1f} min"]
    if args.scale == "cpu":
        width = base_width(scale, inputs[0])
        notes.append(f"widths {width} / {width // 2} / {width // 4} stand for the paper's 64 / 32 / 16")
    lines.append(xu.provenance(["scripts/reproduce_ablation.py", *(argv if argv is not None else sys.argv[1:])],
                               args.seed, wall_s, scale, notes))
    md = folder / "ablation.md"
    md.write_text("\n".join(lines) + "\n")
    data = xu.write_json(folder / "ablation.json", {key: {"setting": s, "run": r} for key, (s, r) in results.items()}
                         | {"baselines": baselines})
    return [md, data]


def row_name(key: str) -> str:
    """Row name of a result key "<modality>-<row>" (the rgb row is filed under gd)."""
    return key.split("-", 1)[1]


def findings(results: dict) -> list[str]:
    """Each row's RMSE change relative to its input's first row."""
    out = []
    bases = {key.split("-", 1)[0]: run for key, (_, run) in results.items() if key.endswith("-base")}
    for key, (_, run) in results.items():
        modality, name = key.split("-", 1)
        base = bases.get(modality)
        if name == "base" or base is None:
            continue
        ref, value = base["results"].get("gt", {}).get("rmse"), run["results"].get("gt", {}).get("rmse")
        if ref and value:
            out.append(f"{modality} {name}: RMSE {value:.0f} mm ({100 * (value / ref - 1):+.1f} % vs the first row)")
    return out or ["(no finished runs)"]


if __name__ == "__main__":
    sys.exit(main())
