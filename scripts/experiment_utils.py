"""Shared machinery of the paper-reproduction scripts (scripts/reproduce_*.py, scripts/run_baselines.py).

- ``Scale`` / ``SCALES``: the "cpu" scale (synthetic set, small network, a few epochs: runs on two CPU
  cores) and the "paper" scale (real KITTI, ResNet-34, full resolution, the paper's optimisation).
- ``Runner``: trains and evaluates one configuration through ``main.main`` (in-process), skipping runs
  whose ``result.json`` exists and resuming an interrupted one from its ``last.pth``; evaluates the
  classical baselines on the same validation frames.
- Tables (``markdown_table``, ``blank_repeats``), the power-law fit (``fit_power_law``) and a log-log
  line plot drawn with OpenCV (``draw_loglog_plot``; no matplotlib).

Metrics follow metrics.py: RMSE / MAE in mm, iRMSE / iMAE in 1/km; regions as evaluate.REGION_TITLES
("gt" = semi-dense GT, "dense" = synthetic dense GT over the frame, "top" = dense GT above the first
semi-dense GT row).
"""
from __future__ import annotations

import argparse
import json
import math
import os
import shlex
import shutil
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping, Sequence

import cv2
import numpy as np

REPO_ROOT = Path(__file__).resolve().parents[1]
if str(REPO_ROOT) not in sys.path:
    sys.path.insert(0, str(REPO_ROOT))

from options import same_run, split_speed_options  # noqa: E402  (the Runner's reuse rule; no torch import)

# IP-Basic (Ku et al., CRV 2018) on the KITTI depth-completion test server, as published.
IP_BASIC_PUBLISHED = {"rmse": 1288.46, "mae": 302.60, "irmse": 3.78, "imae": 1.29}
REGIONS = ("gt", "dense", "top")
REGION_TITLES = {"gt": "semi-dense GT", "dense": "dense GT, full frame", "top": "dense GT, top region"}
BASELINES = ("nearest", "ip_basic", "scan_lines")
BASELINE_TITLES = {"nearest": "nearest-neighbour fill", "ip_basic": "IP-Basic", "scan_lines": "scan-line fill"}


# ============================================================================ scales

@dataclass(frozen=True)
class Scale:
    """One experiment scale.

    Attributes:
        name: "cpu" or "paper".
        train_args: main.py options shared by every training of this scale (network size,
            optimisation, speed, sample limits).
        eval_args: main.py options of every evaluation / baseline run (sample limits, speed).
        width: the network width the experiments vary around (conv1 channels).
        layers: the default ResNet depth.
        description: one line for the result files.
    """
    name: str
    train_args: tuple[str, ...]
    eval_args: tuple[str, ...]
    width: int | None
    layers: int
    description: str


CPU_TRAIN_CROP_HW = (96, 128)
CPU_LR = 2e-3


def cpu_scale(n_train: int, n_epochs: int, n_val: int | None, width: int = 16,
              train_crop_hw: tuple[int, int] = CPU_TRAIN_CROP_HW, eval_crop_hw: tuple[int, int] | None = None,
              lr: float = CPU_LR, n_batch: int = 8, threads: int = 2) -> Scale:
    """The CPU scale: ResNet-18 of ``width`` channels, ``n_train`` training samples for ``n_epochs``,
    Adam lr ``lr`` halved every third of the run (``lr_step_epochs``), fp32 (bf16 autocast is many
    times slower than fp32 on CPUs without AMX / AVX512-BF16).

    Training sees a bottom-centred ``train_crop_hw`` crop of each frame (the full height, so the top
    region is trained on; a fraction of the compute of the whole frame); the network is fully
    convolutional and is evaluated on ``eval_crop_hw`` (None: the loader's default, the whole
    96 x 320 synthetic frame). The per-epoch validation inside training uses the training crop.
    """
    common = ["--threads", str(threads), "-w", "1", "--no-progress"]
    val = [] if n_val is None else ["--max-val-samples", str(n_val)]
    lr_step = lr_step_epochs(n_epochs)
    train = ["-l", "18", "--width", str(width), "--init-depth", "auto",
             "--lr", f"{lr:g}", "--lr-step", str(lr_step), "--lr-gamma", "0.5",
             "-b", str(n_batch),
             "--epochs", str(n_epochs), "--max-train-samples", str(n_train), "--no-tensorboard",
             "--vis-samples", "0", "--crop", *map(str, train_crop_hw), *common, *val]
    # --crop 0 0: the loader's default (the whole frame), not the training crop the checkpoint would pass on
    evaluate = [*common, *val, "--crop", *map(str, eval_crop_hw or (0, 0))]
    eval_text = "the whole frame" if eval_crop_hw is None else f"crop {eval_crop_hw[0]}x{eval_crop_hw[1]}"
    return Scale("cpu", tuple(train), tuple(evaluate), width, 18,
                 f"CPU scale: synthetic set, ResNet-18 width {width}, {n_train} train samples x {n_epochs} epochs, "
                 f"batch {n_batch}, Adam lr {lr:g} halved every {lr_step} epochs, output bias from the median LiDAR depth "
                 f"(--init-depth auto), training crop {train_crop_hw[0]}x{train_crop_hw[1]}, "
                 f"evaluation on {eval_text}, fp32, {threads} threads")


def lr_step_epochs(n_epochs: int) -> int:
    """Epochs between the halvings of the CPU scale's learning rate: a third of the run (at least 1)."""
    return max(1, round(n_epochs / 3))


def paper_scale() -> Scale:
    """The paper's scale: ResNet-34 width 64 (32 for input d), full 352 x 1216 crop, batch 8, Adam lr 1e-5
    halved every 5 epochs, main.py's default epochs (the paper's settings; see options.py)."""
    return Scale("paper", ("-l", "34", "--no-progress"), ("--no-progress",), None, 34,
                 "paper scale: KITTI, ResNet-34, 352x1216, batch 8, Adam lr 1e-5 halved every 5 epochs")


def data_args(scale: str, data_folder: Path | None, cache_dir: Path | None) -> list[str]:
    """main.py options naming the dataset: --data-folder (paper scale: required) or the synthetic --cache-dir."""
    if scale == "paper":
        if data_folder is None:
            print("error: --scale paper needs --data-folder KITTI_ROOT (official depth-completion layout)",
                  file=sys.stderr)
            raise SystemExit(2)
        return ["--data-folder", str(data_folder)]
    if data_folder is not None:
        return ["--data-folder", str(data_folder)]
    return [] if cache_dir is None else ["--cache-dir", str(cache_dir)]


# ============================================================================ command line

def base_parser(description: str, experiment: str, cpu_defaults: Mapping[str, int]) -> argparse.ArgumentParser:
    """Options every reproduction script shares; ``cpu_defaults`` = {"train_samples", "epochs", "val_samples"}.

    At --scale paper the sample limits default to none (the whole splits) and the epochs to main.py's.
    """
    parser = argparse.ArgumentParser(description=description, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scale", choices=("cpu", "paper"), default="cpu",
                        help="cpu: the synthetic set, small network, minutes on a CPU (default); paper: real KITTI "
                             "(--data-folder), the paper's network and optimisation (GPU)")
    parser.add_argument("--data-folder", type=Path, default=None,
                        help="dataset root in the official KITTI depth-completion layout (required at --scale paper)")
    parser.add_argument("--cache-dir", type=Path, default=None,
                        help="folder of the embedded synthetic set (main.py --cache-dir; default: main.py's)")
    parser.add_argument("--out", type=Path, default=None,
                        help=f"output folder (default: results/reproduction/{experiment}-SCALE); tables and plots "
                             "go to OUT/results/, runs to OUT/runs/")
    parser.add_argument("--seed", type=int, default=0, help="seed of every training run")
    parser.add_argument("--train-samples", type=int, default=None,
                        help=f"training samples per run (cpu default {cpu_defaults['train_samples']}; paper: all)")
    parser.add_argument("--epochs", type=int, default=None,
                        help=f"epochs per run (cpu default {cpu_defaults['epochs']}; paper: main.py's default)")
    parser.add_argument("--val-samples", type=int, default=None,
                        help=f"validation frames (cpu default {cpu_defaults['val_samples']}; paper: all)")
    parser.add_argument("--train-crop", type=int, nargs=2, default=None, metavar=("H", "W"),
                        help="cpu scale: bottom-centred crop of the training frames (default "
                             f"{CPU_TRAIN_CROP_HW[0]} {CPU_TRAIN_CROP_HW[1]}: the full height, 40 %% of the width)")
    parser.add_argument("--eval-crop", type=int, nargs=2, default=None, metavar=("H", "W"),
                        help="cpu scale: crop of the evaluation frames (default: the whole frame)")
    parser.add_argument("--threads", type=int, default=2,
                        help="cpu scale: torch threads of every run (default 2; 1 when two scripts share 2 cores)")
    parser.add_argument("--pose-cache", type=Path, default=None,
                        help="PnP pose cache of the photometric runs (default OUT/pose_cache); give the folder "
                             "scripts/precompute_poses.py filled (e.g. DATA/pose_cache) to use its tables")
    parser.add_argument("--publish", type=Path, default=None,
                        help="also copy the tables and plots to this folder (e.g. docs/results)")
    return parser


def resolve_scale(args: argparse.Namespace, cpu_defaults: Mapping[str, int]) -> Scale:
    """The Scale of the parsed options (sample limits / epochs overridden where given)."""
    if args.scale == "paper":
        scale = paper_scale()
        extra_train, extra_eval = [], []
        if args.train_samples:
            extra_train += ["--max-train-samples", str(args.train_samples)]
        if args.epochs:
            extra_train += ["--epochs", str(args.epochs)]
        if args.val_samples:
            extra_train += ["--max-val-samples", str(args.val_samples)]
            extra_eval += ["--max-val-samples", str(args.val_samples)]
        return Scale(scale.name, scale.train_args + tuple(extra_train), scale.eval_args + tuple(extra_eval),
                     scale.width, scale.layers, scale.description)
    return cpu_scale(args.train_samples or cpu_defaults["train_samples"], args.epochs or cpu_defaults["epochs"],
                     args.val_samples or cpu_defaults["val_samples"],
                     train_crop_hw=tuple(args.train_crop) if args.train_crop else CPU_TRAIN_CROP_HW,
                     eval_crop_hw=tuple(args.eval_crop) if args.eval_crop else None,
                     threads=args.threads)


def output_folder(args: argparse.Namespace, experiment: str) -> Path:
    """OUT (default results/reproduction/EXPERIMENT-SCALE); it and --publish must be writable folders, checked
    before any run (one line, rc 2): they are written after hours of training."""
    import helper
    out = args.out if args.out is not None else Path("results") / "reproduction" / f"{experiment}-{args.scale}"
    try:
        for folder in (out, getattr(args, "publish", None)):
            if folder is not None:
                helper.check_writable(folder)
    except helper.WriteError as exc:
        print(f"reproduction ({experiment}): error: {exc}", file=sys.stderr)
        raise SystemExit(2) from None
    return out


# ============================================================================ running

def read_json(path: Path) -> Any:
    return json.loads(Path(path).read_text())


def write_json(path: Path, data: Any) -> Path:
    """Write ``data`` as indented JSON atomically (temp file + rename)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(data, indent=2, sort_keys=True, default=_json_default) + "\n")
    os.replace(tmp, path)
    return path


def _json_default(value: Any) -> Any:
    if isinstance(value, Path):
        return str(value)
    if isinstance(value, (np.floating, np.integer)):
        return value.item()
    raise TypeError(f"not JSON-serialisable: {type(value).__name__}")


def command_line(argv: Sequence[str]) -> str:
    """The shell command that reproduces a script run (``python scripts/X.py ...``)."""
    return " ".join(shlex.quote(a) for a in argv)


class Runner:
    """Trains / evaluates configurations under ``out_dir/runs/<name>/`` and logs what it does.

    Every run's outcome is ``runs/<name>/result.json``; a run with that file is not repeated (so a
    script can be re-started after an interruption and continues where it stopped). A finished run
    whose recorded evaluation options differ from the current ones is evaluated again, not retrained;
    one whose training options differ is trained again, unless they differ only in options of speed or
    logging (``options.same_run``: --threads, -w, --pose-cache ...).
    """

    def __init__(self, out_dir: Path, data: Sequence[str], log: Callable[[str], None] = print):
        self.out_dir = Path(out_dir)
        self.runs_dir = self.out_dir / "runs"
        self.data = list(data)
        self.log = log

    # ---------------------------------------------------------------- training runs
    def train_and_evaluate(self, name: str, train_args: Sequence[str], eval_args: Sequence[str],
                           val: str) -> dict[str, Any]:
        """Train ``main.py <data> <train_args>`` as run ``name``, then evaluate its last checkpoint.

        Args:
            train_args: main.py training options (mode, input, network, scale options).
            eval_args: options of the evaluation (--sparsify, --crop, --max-val-samples, ...).
            val: "select" or "full" (main.py --val), for both the per-epoch validation and the evaluation.
        Returns:
            the run's result dict: {"name", "train_argv", "eval_argv", "wall_s": {...}, "results": {region: metrics}}.
        """
        run_dir = self.runs_dir / name
        result_path = run_dir / "result.json"
        last = run_dir / "last.pth"
        eval_argv = self._eval_argv(name, eval_args, val)
        train_argv = [*self.data, *train_args, "--val", val, "--result-dir", str(self.runs_dir), "--run-name", name]
        argv_path = self.runs_dir / f".{name}.train_argv.json"  # what the run folder is trained with (beside it:
        # main.py names a run folder that exists otherwise)
        trained_with = read_json(argv_path).get("train_argv") if argv_path.is_file() else None
        if result_path.is_file():
            done = read_json(result_path)
            if not same_run(done.get("train_argv"), train_argv):  # another seed, budget or data: not these numbers
                self.log(f"[retrain] {name}: the training options changed")
            elif same_run(done.get("eval_argv"), eval_argv):
                self.log(f"[skip] {name}: {result_path} exists")
                return done
            else:
                self.log(f"[re-evaluate] {name}: the evaluation options changed")
                return self._evaluate(name, done["train_argv"], eval_argv, done["wall_s"]["train"], val,
                                      done.get("n_epochs"))
        import main
        start = time.perf_counter()
        legacy = trained_with is None and not argv_path.exists()  # a run folder of an older version: resume it
        if last.is_file() and (same_run(trained_with, train_argv) or legacy) and not result_path.is_file():
            self.log(f"[resume] {name}")
            # today's --threads, -w, --pose-cache ... (a resumed run would take the checkpoint's)
            rc = main.main(["--resume", str(last), "--no-progress", *split_speed_options(train_argv)[1]])
        else:
            if run_dir.exists():  # killed before its first checkpoint, or trained otherwise: start over
                shutil.rmtree(run_dir)
            write_json(argv_path, {"train_argv": train_argv})
            self.log(f"[train] {name}: main.py {command_line(train_argv)}")
            rc = main.main(train_argv)
        if rc != 0:
            raise RuntimeError(f"training run {name} failed (main.py exit code {rc})")
        return self._evaluate(name, train_argv, eval_argv, time.perf_counter() - start, val)

    def extend(self, name: str, n_epochs: int, eval_args: Sequence[str], val: str) -> dict[str, Any]:
        """Continue finished run ``name`` from its last checkpoint to ``n_epochs`` epochs (``main.py --resume
        --epochs``: its learning-rate schedule goes on), then evaluate the new last checkpoint.

        Returns:
            the run's result dict (as ``train_and_evaluate``) with "n_epochs"; the training time adds up.
        """
        import main
        run_dir = self.runs_dir / name
        done = read_json(run_dir / "result.json")
        start = time.perf_counter()
        self.log(f"[extend] {name}: to {n_epochs} epochs")
        rc = main.main(["--resume", str(run_dir / "last.pth"), "--epochs", str(n_epochs), "--no-progress",
                        *split_speed_options(done["train_argv"])[1]])
        if rc != 0:
            raise RuntimeError(f"extending run {name} failed (main.py exit code {rc})")
        return self._evaluate(name, done["train_argv"], self._eval_argv(name, eval_args, val),
                              done["wall_s"]["train"] + time.perf_counter() - start, val, n_epochs)

    def _eval_argv(self, name: str, eval_args: Sequence[str], val: str) -> list[str]:
        """main.py command line evaluating run ``name``'s last checkpoint into its eval/ folder."""
        run_dir = self.runs_dir / name
        return ["--evaluate", str(run_dir / "last.pth"), *self.data, *eval_args, "--val", val,
                "--eval-out", str(run_dir / "eval")]

    def _evaluate(self, name: str, train_argv: list[str], eval_argv: list[str], train_s: float,
                  val: str, n_epochs: int | None = None) -> dict[str, Any]:
        """Evaluate run ``name``'s last checkpoint with ``eval_argv`` and write its result.json (with
        "n_epochs" when the run was extended, ``extend``)."""
        import main
        run_dir = self.runs_dir / name
        result_path = run_dir / "result.json"
        start = time.perf_counter()
        rc = main.main(eval_argv)
        if rc != 0:
            raise RuntimeError(f"evaluation of {name} failed (main.py exit code {rc})")
        eval_s = time.perf_counter() - start
        split = "select" if val == "select" else "val"
        record = read_json(run_dir / "eval" / f"eval_last_{split}.json")
        result = {"name": name, "train_argv": train_argv, "eval_argv": eval_argv,
                  "wall_s": {"train": round(train_s, 1), "eval": round(eval_s, 1)},
                  "n_samples": record["n_samples"], "results": record["results"]["model"]}
        if n_epochs is not None:
            result["n_epochs"] = n_epochs
        write_json(result_path, result)
        self.log(f"[done] {name}: rmse {fmt(result['results'].get('gt', {}).get('rmse'))} mm, "
                 f"train {train_s:.0f} s, eval {eval_s:.0f} s")
        return result

    # ---------------------------------------------------------------- baselines
    def baselines(self, name: str, eval_args: Sequence[str], val: str) -> dict[str, Any]:
        """Nearest-neighbour fill and IP-Basic on the validation frames of ``main.py <data> <eval_args>``.

        Returns:
            {"name", "argv", "wall_s", "n_samples", "mean_input_points": float (valid input pixels per
            frame, after crop and sparsification), "results": {baseline: {region: metrics}}}.
        """
        result_path = self.runs_dir / name / "result.json"
        argv = [*self.data, *eval_args, "--val", val]
        if result_path.is_file() and read_json(result_path).get("argv") == argv:
            self.log(f"[skip] {name}: {result_path} exists")
            return read_json(result_path)
        self.log(f"[baselines] {name}: {command_line(argv)}")
        start = time.perf_counter()
        results, n_samples, mean_points = evaluate_baselines(argv)
        result = {"name": name, "argv": argv, "wall_s": round(time.perf_counter() - start, 1),
                  "n_samples": n_samples, "mean_input_points": mean_points, "results": results}
        write_json(result_path, result)
        return result


def evaluate_baselines(argv: Sequence[str]) -> tuple[dict[str, dict], int, float]:
    """Evaluate the classical fills (BASELINES) on the validation set that main.py ``argv`` would evaluate on.

    Returns:
        ({"nearest": {region: metrics}, "ip_basic": {...}, "scan_lines": {...}}, number of frames, mean valid
        input pixels per frame).
    """
    import torch
    import options
    import wiring
    from evaluate import EvaluationAccumulator
    from baselines import ip_basic_fill, nearest_fill
    from baselines.scan_lines import scan_line_fill

    args = options.parse_args(list(argv))
    data_folder = wiring.resolve_data_folder(args)
    split = "select" if args.val == "select" else "val"
    dataset = wiring.build_dataset(args, split, "d", data_folder)
    fills = {"nearest": nearest_fill, "ip_basic": ip_basic_fill, "scan_lines": scan_line_fill}
    accumulators = {key: EvaluationAccumulator() for key in fills}
    n_points = []
    for index in range(len(dataset)):
        sample = dataset[index]
        batch = {key: value[None] for key, value in sample.items() if isinstance(value, torch.Tensor)}
        d = sample["d"][0].numpy()
        n_points.append(int(np.count_nonzero(d > 0)))
        for key, fill in fills.items():
            pred = torch.from_numpy(np.asarray(fill(d), dtype=np.float32))[None, None]
            accumulators[key].add(pred, batch)
    results = {key: acc.means() for key, acc in accumulators.items()}
    return results, len(dataset), float(np.mean(n_points)) if n_points else 0.0


def pnp_success_rate(pose_cache_dir: Path) -> dict[str, float | int]:
    """Share of the PnP estimates in a pose-cache folder that succeeded.

    Returns:
        {"n_pairs": int, "n_success": int, "rate": float (NaN when empty)}.
    """
    entries = sorted(Path(pose_cache_dir).glob("*.json")) if Path(pose_cache_dir).is_dir() else []
    n_success = 0
    for path in entries:
        try:
            n_success += bool(read_json(path).get("success"))
        except (json.JSONDecodeError, OSError):
            continue
    rate = n_success / len(entries) if entries else float("nan")
    return {"n_pairs": len(entries), "n_success": n_success, "rate": rate}


# ============================================================================ tables

def fmt(value: float | None, digits: int = 0) -> str:
    """A number for a table cell ('-' for missing / non-finite)."""
    if value is None or not math.isfinite(float(value)):
        return "-"
    return f"{float(value):.{digits}f}"


def markdown_table(headers: Sequence[str], rows: Iterable[Sequence[str]],
                   align: Sequence[str] | None = None) -> str:
    """A GitHub markdown table. ``align``: per column "l" or "r" (default: first left, others right)."""
    headers = list(headers)
    rows = [list(map(str, row)) for row in rows]
    for row in rows:
        if len(row) != len(headers):
            raise ValueError(f"table row has {len(row)} cells, the header {len(headers)}: {row}")
    align = list(align) if align is not None else ["l"] + ["r"] * (len(headers) - 1)
    rule = ["---:" if a == "r" else ":---" for a in align]
    lines = ["| " + " | ".join(headers) + " |", "| " + " | ".join(rule) + " |"]
    lines += ["| " + " | ".join(row) + " |" for row in rows]
    return "\n".join(lines)


def blank_repeats(rows: Sequence[Sequence[str]], columns: Sequence[int]) -> list[list[str]]:
    """The paper's Table 2 layout: in ``columns``, a cell equal to the first row's is left empty.

    The first row keeps all its cells; other columns (results) are never blanked.
    """
    if not rows:
        return []
    first = list(rows[0])
    out = [first]
    for row in rows[1:]:
        out.append(["" if i in columns and cell == first[i] else cell for i, cell in enumerate(row)])
    return out


def metric_cells(metrics: Mapping[str, Any] | None, keys: Sequence[str] = ("rmse", "mae", "irmse", "imae")
                 ) -> list[str]:
    """Formatted cells of ``keys`` (mm values with 0 decimals, 1/km with 2)."""
    metrics = metrics or {}
    return [fmt(metrics.get(key), 0 if key in ("rmse", "mae") else 2) for key in keys]


# ============================================================================ power law

def fit_power_law(x: Sequence[float], y: Sequence[float]) -> tuple[float, float]:
    """Least-squares fit of ``y = c * x^p`` in log-log space.

    Args:
        x, y: positive values (e.g. number of input points, RMSE in mm), at least two distinct x.
    Returns:
        (c, p).
    """
    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    if x.shape != y.shape or x.ndim != 1:
        raise ValueError(f"x and y must be 1-D of the same length, got {x.shape} and {y.shape}")
    if np.any(x <= 0) or np.any(y <= 0) or not np.all(np.isfinite(x)) or not np.all(np.isfinite(y)):
        raise ValueError("power-law fit needs finite positive x and y")
    if np.unique(x).size < 2:
        raise ValueError("power-law fit needs at least two distinct x values")
    p, log_c = np.polyfit(np.log(x), np.log(y), 1)
    return float(np.exp(log_c)), float(p)


# ============================================================================ plot

PLOT_COLOURS_BGR = [(180, 119, 31), (14, 127, 255), (44, 160, 44), (40, 39, 214), (189, 103, 148),
                    (75, 86, 140), (194, 119, 227), (127, 127, 127), (34, 189, 188), (207, 190, 23)]


@dataclass
class Curve:
    """One line of a plot: points (x, y) > 0, a legend label, dashed or solid."""
    label: str
    x: list[float]
    y: list[float]
    dashed: bool = False
    fit: tuple[float, float] | None = field(default=None)  # (c, p): also draw the fitted power law


def _log_ticks(lo: float, hi: float) -> list[tuple[float, bool]]:
    """(value, is_decade) ticks at 1, 2, 3, 5 x 10^k inside [lo, hi]."""
    ticks = []
    for k in range(math.floor(math.log10(lo)) - 1, math.ceil(math.log10(hi)) + 1):
        for m in (1, 2, 3, 5):
            value = m * 10.0 ** k
            if lo <= value <= hi:
                ticks.append((value, m == 1))
    return ticks


def _tick_label(value: float) -> str:
    return f"{value:g}" if value < 1e5 else f"{value:.0e}"


def draw_loglog_plot(curves: Sequence[Curve], path: Path, title: str, x_label: str, y_label: str,
                     size_wh: tuple[int, int] = (960, 640)) -> Path:
    """Draw ``curves`` on log-log axes (ticks at 1/2/3/5 x 10^k, grid, legend) and save a PNG; a curve's
    fitted power law (``Curve.fit``) is drawn thin and dashed, clipped to the axes."""
    curves = [c for c in curves if len(c.x) > 0]
    if not curves:
        raise ValueError("draw_loglog_plot: no curve with points")
    xs = np.concatenate([np.asarray(c.x, float) for c in curves])
    ys = np.concatenate([np.asarray(c.y, float) for c in curves])
    if np.any(xs <= 0) or np.any(ys <= 0):
        raise ValueError("draw_loglog_plot: log axes need positive values")
    width, height = size_wh
    margin_l, margin_r, margin_t, margin_b = 125, 30, 50, 70
    x_lo, x_hi = xs.min() / 1.25, xs.max() * 1.25
    y_lo, y_hi = ys.min() / 1.25, ys.max() * 1.25
    plot_w, plot_h = width - margin_l - margin_r, height - margin_t - margin_b

    def to_px(x: float, y: float) -> tuple[int, int]:
        u = margin_l + (math.log(x) - math.log(x_lo)) / (math.log(x_hi) - math.log(x_lo)) * plot_w
        v = margin_t + (1 - (math.log(y) - math.log(y_lo)) / (math.log(y_hi) - math.log(y_lo))) * plot_h
        return int(round(u)), int(round(v))

    img = np.full((height, width, 3), 255, np.uint8)
    font, black, grey = cv2.FONT_HERSHEY_SIMPLEX, (0, 0, 0), (215, 215, 215)
    for value, decade in _log_ticks(x_lo, x_hi):
        u, _ = to_px(value, y_lo)
        cv2.line(img, (u, margin_t), (u, margin_t + plot_h), grey if decade else (238, 238, 238), 1)
        cv2.line(img, (u, margin_t + plot_h), (u, margin_t + plot_h + (8 if decade else 4)), black, 1)
        text = _tick_label(value)
        (tw, _), _ = cv2.getTextSize(text, font, 0.45, 1)
        cv2.putText(img, text, (u - tw // 2, margin_t + plot_h + 24), font, 0.45, black, 1, cv2.LINE_AA)
    for value, decade in _log_ticks(y_lo, y_hi):
        _, v = to_px(x_lo, value)
        cv2.line(img, (margin_l, v), (margin_l + plot_w, v), grey if decade else (238, 238, 238), 1)
        cv2.line(img, (margin_l - (8 if decade else 4), v), (margin_l, v), black, 1)
        text = _tick_label(value)
        (tw, th), _ = cv2.getTextSize(text, font, 0.45, 1)
        cv2.putText(img, text, (margin_l - 12 - tw, v + th // 2), font, 0.45, black, 1, cv2.LINE_AA)
    cv2.rectangle(img, (margin_l, margin_t), (margin_l + plot_w, margin_t + plot_h), black, 1)
    for index, curve in enumerate(curves):
        colour = PLOT_COLOURS_BGR[index % len(PLOT_COLOURS_BGR)]
        order = np.argsort(curve.x)
        points = [to_px(curve.x[i], curve.y[i]) for i in order]
        for a, b in zip(points[:-1], points[1:]):
            _draw_segment(img, a, b, colour, dashed=curve.dashed)
        for point in points:
            cv2.circle(img, point, 5, colour, -1, cv2.LINE_AA)
        if curve.fit is not None:
            c, p = curve.fit
            grid = np.geomspace(min(curve.x), max(curve.x), 40)
            fit_points = [to_px(g, c * g ** p) for g in grid]
            plot_rect = (margin_l, margin_t, plot_w, plot_h)
            for a, b in zip(fit_points[:-1], fit_points[1:]):
                inside, a, b = cv2.clipLine(plot_rect, a, b)
                if inside:
                    _draw_segment(img, a, b, colour, dashed=True, thickness=1)
    _draw_legend(img, curves, (margin_l + plot_w - 10, margin_t + 10), font)
    (tw, _), _ = cv2.getTextSize(title, font, 0.6, 1)
    cv2.putText(img, title, ((width - tw) // 2, 30), font, 0.6, black, 1, cv2.LINE_AA)
    (tw, _), _ = cv2.getTextSize(x_label, font, 0.5, 1)
    cv2.putText(img, x_label, (margin_l + (plot_w - tw) // 2, height - 18), font, 0.5, black, 1, cv2.LINE_AA)
    label_img = np.full((40, plot_h, 3), 255, np.uint8)
    (tw, _), _ = cv2.getTextSize(y_label, font, 0.5, 1)
    cv2.putText(label_img, y_label, ((plot_h - tw) // 2, 26), font, 0.5, black, 1, cv2.LINE_AA)
    img[margin_t:margin_t + plot_h, 8:48] = cv2.rotate(label_img, cv2.ROTATE_90_COUNTERCLOCKWISE)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), img):
        raise OSError(f"cannot write plot {path}")
    return path


def _draw_segment(img: np.ndarray, a: tuple[int, int], b: tuple[int, int], colour, dashed: bool,
                  thickness: int = 2) -> None:
    if not dashed:
        cv2.line(img, a, b, colour, thickness, cv2.LINE_AA)
        return
    length = math.hypot(b[0] - a[0], b[1] - a[1])
    n_dashes = max(1, int(length // 12))
    for i in range(n_dashes):
        t0, t1 = i / n_dashes, min(1.0, (i + 0.55) / n_dashes)
        p0 = (int(a[0] + (b[0] - a[0]) * t0), int(a[1] + (b[1] - a[1]) * t0))
        p1 = (int(a[0] + (b[0] - a[0]) * t1), int(a[1] + (b[1] - a[1]) * t1))
        cv2.line(img, p0, p1, colour, thickness, cv2.LINE_AA)


def _draw_legend(img: np.ndarray, curves: Sequence[Curve], top_right: tuple[int, int], font) -> None:
    scale, line_h = 0.45, 20
    labels = [c.label + (f"  (p = {c.fit[1]:.2f})" if c.fit else "") for c in curves]
    text_w = max(cv2.getTextSize(t, font, scale, 1)[0][0] for t in labels)
    box_w, box_h = text_w + 60, line_h * len(curves) + 10
    x0, y0 = top_right[0] - box_w, top_right[1]
    cv2.rectangle(img, (x0, y0), (x0 + box_w, y0 + box_h), (255, 255, 255), -1)
    cv2.rectangle(img, (x0, y0), (x0 + box_w, y0 + box_h), (160, 160, 160), 1)
    for i, (curve, text) in enumerate(zip(curves, labels)):
        colour = PLOT_COLOURS_BGR[i % len(PLOT_COLOURS_BGR)]
        y = y0 + 15 + i * line_h
        _draw_segment(img, (x0 + 8, y - 4), (x0 + 40, y - 4), colour, dashed=curve.dashed)
        cv2.circle(img, (x0 + 24, y - 4), 4, colour, -1, cv2.LINE_AA)
        cv2.putText(img, text, (x0 + 48, y), font, scale, (0, 0, 0), 1, cv2.LINE_AA)


# ============================================================================ result files

class Timer:
    """Wall-clock seconds since construction."""

    def __init__(self):
        self.start = time.perf_counter()

    def elapsed(self) -> float:
        return time.perf_counter() - self.start


def load_average() -> str:
    """The 1/5/15-minute load averages (other jobs sharing the CPUs slow the runs down)."""
    try:
        return " / ".join(f"{v:.1f}" for v in os.getloadavg())
    except OSError:
        return "unknown"


def provenance(argv: Sequence[str], seed: int, wall_s: float, scale: Scale, notes: Sequence[str] = ()) -> str:
    """Markdown block: exact command, seed, wall time, scale and machine load."""
    lines = [f"- command: `python {command_line(argv)}`",
             f"- seed: {seed}; wall time of this invocation: {wall_s / 60:.1f} min "
             f"(runs skipped because their result existed cost ~0)",
             f"- {scale.description}",
             f"- CPU threads: {os.cpu_count()}; load average at the end: {load_average()}"]
    lines += [f"- {note}" for note in notes]
    return "\n".join(lines)


def publish(files: Iterable[Path], folder: Path | None) -> None:
    """Copy result files (tables, plots) to ``folder`` (e.g. docs/results/) when given."""
    if folder is None:
        return
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    for path in files:
        shutil.copyfile(path, folder / Path(path).name)
