"""Measure the self-supervised loss switches of criteria.py against the paper's loss (docs/loss_study.md).

Trains ``main.py -m sparse+photo`` once per (dataset, variant) with the same network, data, budget
and seed, then reads the validation metrics of the final network (semi-dense GT, dense GT over the
full frame and over the top region without LiDAR) and the time per step from the run's logs:

    python experiments/loss_study.py                       # the whole grid (resumable)
    python experiments/loss_study.py --variants paper ssim --datasets static
    python experiments/loss_study.py --table-only          # rewrite the tables from the stored results

Datasets: the embedded synthetic KITTI set (``static``: parked cars only) and the same scenes with
``--moving-cars`` cars driving (``moving``), both generated once into ``--cache-dir``.
Variants: ``paper`` (every switch off), one switch each (``ssim``, ``min_reproj``, ``automask``,
``edge1``, ``outlier``, ``smooth05`` = ``--w-smooth 0.5``, ``drop05`` = ``--drop-input-points 0.5``)
and the preset ``ours`` (``--loss-preset ours``). Every run starts with ``--init-depth auto`` (an
initialisation, not a loss: it lets 60-step runs reach the scene's depth range), or, with
``--scaffold ipbasic``, from the IP-Basic fill (the quick start's network; then pass its ``--lr 5e-4
--w-photo 10`` and a separate ``--out``).

``--time-steps N`` times one training step (forward, loss, backward, Adam) of every variant on the
same real batch, interleaving the variants over N rounds (medians), so that the load of other
processes on a shared machine affects every variant alike; written to ``OUT/step_times.json``.

Each finished run leaves ``OUT/<dataset>__<variant>.json``; a run whose JSON exists is skipped, and
an unfinished run folder is deleted and retrained. The nearest-neighbour fill of the LiDAR is
evaluated once per dataset (``main.py --evaluate --baselines`` on the paper run, which also checks
that the evaluation reproduces the run's last validation row). ``OUT/table.md`` holds the tables.
"""
from __future__ import annotations

import argparse
import csv
import json
import math
import shutil
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

import options  # noqa: E402  (no torch import)
from scaffold import SCAFFOLDS  # noqa: E402  (no torch import)

VARIANTS = {
    "paper": [],
    "ssim": ["--photo-ssim"],
    "min_reproj": ["--photo-min-reproj"],
    "automask": ["--photo-automask"],
    "edge1": ["--smooth", "edge1"],
    "outlier": ["--sparse-outlier-removal"],
    "smooth05": ["--w-smooth", "0.5"],
    "drop05": ["--drop-input-points", "0.5"],
    "ours": ["--loss-preset", "ours"],
}
DATASETS = ("static", "moving")
REGIONS = (("", "semi-dense GT"), ("dense_", "dense GT, full frame"), ("top_", "dense GT, top region"))


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--cache-dir", type=Path, default=None,
                        help="synthetic sets (default: main.py's, $S2D_CACHE or ~/.cache/sparse2dense/...)")
    parser.add_argument("--out", type=Path, default=REPO / "docs" / "results" / "loss_study",
                        help="per-run result JSONs and table.md")
    parser.add_argument("--result-dir", type=Path, default=Path("results") / "loss_study",
                        help="run folders (checkpoints, logs)")
    parser.add_argument("--datasets", nargs="+", default=list(DATASETS), choices=DATASETS)
    parser.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    parser.add_argument("--moving-cars", type=int, default=4, help="moving cars per drive of the 'moving' set")
    parser.add_argument("--width", type=int, default=16, help="ResNet-18 conv1 width")
    parser.add_argument("--batch-size", type=int, default=8)
    parser.add_argument("--epochs", type=int, default=3)
    parser.add_argument("--max-train-samples", type=int, default=160)
    parser.add_argument("--max-val-samples", type=int, default=40)
    parser.add_argument("--lr", type=float, default=2e-3)
    parser.add_argument("--lr-step", type=int, default=100, help="epochs between learning-rate decays")
    parser.add_argument("--lr-gamma", type=float, default=0.5)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--scaffold", choices=SCAFFOLDS, default="none",
                        help="refine a classical fill (main.py --scaffold); replaces --init-depth auto")
    parser.add_argument("--w-photo", type=float, default=None,
                        help="photometric weight of every variant (default: main.py's, the paper's 0.1)")
    parser.add_argument("--threads", type=int, default=1, help="torch threads of each training")
    parser.add_argument("--workers", type=int, default=1, help="data loading workers of each training")
    parser.add_argument("--time-steps", type=int, default=0, metavar="N",
                        help="also time one step of each variant, interleaved over N rounds (0 = no)")
    parser.add_argument("--table-only", action="store_true", help="only rewrite OUT/table.md")
    parser.add_argument("--dry-run", action="store_true", help="print the commands, run nothing")
    return parser.parse_args(argv)


def dataset_root(name: str, args: argparse.Namespace) -> Path:
    """The synthetic set of ``name`` ('static' = the default set, 'moving' = with moving cars)."""
    from synthetic import SyntheticConfig, ensure_synthetic_dataset, synthetic_dataset_status
    config = SyntheticConfig(moving_cars=args.moving_cars if name == "moving" else 0)
    cache = args.cache_dir or options.default_cache_dir()
    if args.dry_run:  # print the commands, generate nothing
        return synthetic_dataset_status(cache, config)[0]
    print(f"[{name}] synthetic set (moving_cars={config.moving_cars}) in {cache} (generated on first use)",
          flush=True)
    return ensure_synthetic_dataset(cache, config)


def train_argv(data_folder: Path, result_dir: Path, variant: str, args: argparse.Namespace) -> list[str]:
    """main.py command line of one run."""
    start = ["--init-depth", "auto"] if args.scaffold == "none" else ["--scaffold", args.scaffold]
    if args.w_photo is not None:
        start += ["--w-photo", f"{args.w_photo:g}"]
    return ["--data-folder", str(data_folder), "--result-dir", str(result_dir), "--run-name", variant,
            "-m", "sparse+photo", "-i", "rgbd", "-l", "18", "--width", str(args.width), *start,
            "-b", str(args.batch_size), "--epochs", str(args.epochs), "--lr", f"{args.lr:g}",
            "--lr-step", str(args.lr_step), "--lr-gamma", f"{args.lr_gamma:g}", "--seed", str(args.seed),
            "--max-train-samples", str(args.max_train_samples), "--max-val-samples", str(args.max_val_samples),
            "--threads", str(args.threads), "-w", str(args.workers), "--cpu", "--no-progress", "--no-tensorboard",
            "--vis-samples", "0", *VARIANTS[variant]]


def run_main(argv: list[str], log_path: Path) -> float:
    """Run ``main.py argv`` in a fresh process, output to ``log_path``; returns the wall time (s)."""
    log_path.parent.mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()
    with open(log_path, "w") as log:
        code = subprocess.call([sys.executable, str(REPO / "main.py"), *argv], stdout=log,
                               stderr=subprocess.STDOUT, cwd=REPO)
    if code != 0:
        raise RuntimeError(f"main.py {' '.join(argv)} failed (exit {code}); see {log_path}")
    return time.perf_counter() - t_start


def read_csv(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as handle:
        return list(csv.DictReader(handle))


def step_times(train_rows: list[dict[str, str]]) -> dict[str, float]:
    """Seconds per training step, step-weighted over the epochs: compute (forward, loss, backward,
    Adam) and data (waiting for the loader). Epoch 0 is left out of 'data' when later epochs exist:
    it computes the PnP poses that later epochs and runs read from the pose cache."""
    def weighted(rows, key):
        n_steps = [float(r["n_steps"]) for r in rows]
        return sum(float(r[key]) * n for r, n in zip(rows, n_steps)) / max(sum(n_steps), 1.0)
    data_rows = train_rows[1:] or train_rows
    return {"time_compute_s": weighted(train_rows, "time_compute"), "time_data_s": weighted(data_rows, "time_data"),
            "n_steps": int(sum(float(r["n_steps"]) for r in train_rows))}


def run_variant(dataset: str, variant: str, data_folder: Path, args: argparse.Namespace) -> dict:
    """Train one variant (unless its result JSON exists) and return its result record."""
    result_path = args.out / f"{dataset}__{variant}.json"
    result_dir = args.result_dir / dataset
    run_dir = result_dir / variant
    argv = train_argv(data_folder, result_dir, variant, args)
    if result_path.is_file():
        done = json.loads(result_path.read_text())
        if options.same_run(done.get("argv"), argv):
            print(f"[{dataset}/{variant}] done before: {result_path}", flush=True)
            return done
        print(f"[{dataset}/{variant}] {result_path} was trained with other options (give another --out to keep "
              "both): training again", flush=True)
    if args.dry_run:
        print("python main.py " + " ".join(argv))
        return {}
    if run_dir.exists():  # an unfinished run of ours: start it again from scratch
        shutil.rmtree(run_dir)
    print(f"[{dataset}/{variant}] training ...", flush=True)
    wall = run_main(argv, args.result_dir / "logs" / f"{dataset}__{variant}.log")
    val = read_csv(run_dir / "val.csv")[-1]
    record = {"dataset": dataset, "variant": variant, "argv": argv, "wall_s": wall,
              **step_times(read_csv(run_dir / "train.csv")),
              "metrics": {key: float(val[key]) for key in val if val[key] not in ("", None)
                          and key not in ("gt_kind",) and _is_number(val[key])}}
    args.out.mkdir(parents=True, exist_ok=True)
    result_path.write_text(json.dumps(record, indent=2, sort_keys=True) + "\n")
    print(f"[{dataset}/{variant}] {wall:.0f} s; dense RMSE {record['metrics'].get('dense_rmse', math.nan):.0f} mm",
          flush=True)
    return record


def run_nearest(dataset: str, args: argparse.Namespace) -> dict:
    """Nearest-neighbour fill of the LiDAR (and a re-evaluation of the paper run) via main.py --evaluate."""
    result_path = args.out / f"{dataset}__nearest.json"
    run_dir = args.result_dir / dataset / "paper"
    argv = ["--evaluate", str(run_dir / "last.pth"), "--baselines", "--cpu", "--no-progress", "-w", "0",
            "--threads", str(args.threads), "--max-val-samples", str(args.max_val_samples),
            "--eval-out", str(run_dir)]
    paper_path = args.out / f"{dataset}__paper.json"
    if result_path.is_file() and paper_path.is_file() and \
            json.loads(result_path.read_text()).get("paper_argv") == json.loads(paper_path.read_text()).get("argv"):
        return json.loads(result_path.read_text())  # the evaluation of this paper run
    if args.dry_run:
        print("python main.py " + " ".join(argv))
        return {}
    run_main(argv, args.result_dir / "logs" / f"{dataset}__evaluate.log")
    results = json.loads((run_dir / "eval_last_select.json").read_text())["results"]
    paper_argv = json.loads(paper_path.read_text()).get("argv") if paper_path.is_file() else None
    record = {"dataset": dataset, "variant": "nearest", "argv": argv, "paper_argv": paper_argv,
              "metrics": _flatten(results["nearest"]), "paper_reevaluated": _flatten(results["model"])}
    result_path.write_text(json.dumps(record, indent=2, sort_keys=True) + "\n")
    return record


def time_variants(data_folder: Path, args: argparse.Namespace) -> dict[str, dict[str, float]]:
    """Seconds of one training step per variant (median over ``args.time_steps`` interleaved rounds).

    One batch of ``args.batch_size`` training samples with two nearby frames (so that every variant
    finds its inputs), the network of the study; each round runs every variant once, in a rotated
    order. Returns {variant: {"median_s", "ratio_to_paper"}}; the data loading is not included
    (``min_reproj`` also loads and PnP-registers a second nearby frame, see the runs' s/step data).
    """
    import statistics
    import torch
    import wiring
    from model import DepthCompletionNet
    from torch.utils.data import default_collate
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    variant_args = {v: options.parse_args(train_argv(data_folder, args.result_dir, v, args)) for v in args.variants}
    loader_args = options.parse_args(train_argv(data_folder, args.result_dir, "paper", args) + ["--photo-min-reproj"])
    dataset = wiring.build_dataset(loader_args, "train", "rgbd", data_folder)
    batch = default_collate([dataset[i] for i in range(args.batch_size)])
    net = DepthCompletionNet(**wiring.model_kwargs(loader_args, dataset)).train()
    optimizer = torch.optim.Adam(net.parameters(), lr=0.0)  # lr 0: every round times the same network
    criteria = {v: wiring.build_criterion(a) for v, a in variant_args.items()}
    times: dict[str, list[float]] = {v: [] for v in criteria}
    names = list(criteria)
    for round_index in range(args.time_steps + 1):  # round 0 warms up
        order = names[round_index % len(names):] + names[:round_index % len(names)]
        for variant in order:
            t_start = time.perf_counter()
            pred = net(wiring.model_inputs(batch, "rgbd"))
            total, _ = criteria[variant](pred, batch)
            optimizer.zero_grad(set_to_none=True)
            total.backward()
            optimizer.step()
            if round_index:
                times[variant].append(time.perf_counter() - t_start)
    medians = {v: statistics.median(t) for v, t in times.items()}
    base = medians.get("paper")
    return {v: {"median_s": m, "ratio_to_paper": None if base is None else m / base} for v, m in medians.items()}


def _flatten(regions: dict) -> dict[str, float]:
    out = {}
    for region, metrics in regions.items():
        prefix = "" if region == "gt" else f"{region}_"
        out.update({prefix + key: value for key, value in metrics.items() if isinstance(value, (int, float))})
    return out


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def results_table(records: dict[tuple[str, str], dict], dataset: str,
                  step_times: dict[str, dict] | None = None) -> str:
    """Markdown table of one dataset: RMSE / MAE (mm) per region, change of the full-frame RMSE
    against the paper's loss, seconds per step in the run, and the interleaved step time vs paper."""
    paper = records.get((dataset, "paper"), {}).get("metrics", {})
    step_times = step_times or {}
    lines = ["| variant | semi-dense RMSE | semi-dense MAE | full-frame RMSE | full-frame MAE | top RMSE | "
             "top MAE | full-frame RMSE vs paper | s/step compute (run) | s/step data (run) | steps | "
             "step time vs paper (interleaved) |",
             "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |"]
    for variant in [*VARIANTS, "nearest"]:
        record = records.get((dataset, variant))
        if not record:
            continue
        m = record["metrics"]
        change = ""
        if paper.get("dense_rmse") and variant not in ("paper", "nearest"):
            change = f"{100 * (m['dense_rmse'] / paper['dense_rmse'] - 1):+.1f} %"
        timing = (f"{record['time_compute_s']:.2f} | {record['time_data_s']:.2f} | {record['n_steps']}"
                  if "time_compute_s" in record else "- | - | -")
        name = "nearest-neighbour fill (no training)" if variant == "nearest" else variant
        cells = [f"{m.get(prefix + key, math.nan):.0f}" for prefix, _ in REGIONS for key in ("rmse", "mae")]
        ratio = (step_times.get(variant) or {}).get("ratio_to_paper")
        ratio_text = "" if ratio is None else f"{ratio:.2f}x ({step_times[variant]['median_s']:.2f} s)"
        lines.append(f"| {name} | " + " | ".join(cells) + f" | {change} | {timing} | {ratio_text} |")
    return "\n".join(lines)


def load_records(out: Path) -> dict[tuple[str, str], dict]:
    records = {}
    for path in sorted(out.glob("*__*.json")):  # <dataset>__<variant>.json
        record = json.loads(path.read_text())
        records[(record["dataset"], record["variant"])] = record
    return records


def write_tables(out: Path) -> Path:
    records = load_records(out)
    step_path = out / "step_times.json"
    step_times = json.loads(step_path.read_text()) if step_path.is_file() else {}
    parts = []
    for dataset in DATASETS:
        if any(key[0] == dataset for key in records):
            table = results_table(records, dataset, step_times.get(dataset, {}).get("variants"))
            parts.append(f"### {dataset}\n\n{table}\n")
    path = out / "table.md"
    out.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(parts))
    return path


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    if not args.table_only:
        t_start = time.perf_counter()
        for dataset in args.datasets:
            root = dataset_root(dataset, args)
            for variant in args.variants:
                run_variant(dataset, variant, root, args)
            if "paper" in args.variants:
                run_nearest(dataset, args)
            if args.time_steps and not args.dry_run:
                step_path = args.out / "step_times.json"
                stored = json.loads(step_path.read_text()) if step_path.is_file() else {}
                stored[dataset] = {"rounds": args.time_steps, "batch_size": args.batch_size,
                                   "variants": time_variants(root, args)}
                args.out.mkdir(parents=True, exist_ok=True)
                step_path.write_text(json.dumps(stored, indent=2, sort_keys=True) + "\n")
        print(f"study wall time this call: {time.perf_counter() - t_start:.0f} s", flush=True)
    if not args.dry_run:
        path = write_tables(args.out)
        print(path.read_text())
    return 0


if __name__ == "__main__":
    sys.exit(main())
