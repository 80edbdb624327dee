"""The GPU check behind ``scripts/gpu_check.sh``: one prepared run (<= 8 minutes) on a CUDA machine
without internet, writing ``gpu_check.json`` and ``gpu_check.md`` into the folder it is given.

Steps, each a subprocess with its own time limit cut from one overall budget (``--budget-s``), so a
slow or failing step is reported and the others still run:
  data      a KITTI-sized synthetic set (375 x 1242, HDL-64E-like LiDAR) generated locally on all
            cores (scripts/make_synthetic_kitti.py): the machine needs no download
  poses     its pose tables (scripts/precompute_poses.py, all cores)
  network   rgbd ResNet-34 at 352 x 1216, batch 8, inference and training step: fp32, bf16 autocast,
            channels_last, both (and cudnn.benchmark with both on CUDA); samples/s, speed-up, peak
            GPU memory per case (scripts/benchmark.py --sections levers)
  train     ~60 s of sparse+photo training through the real loader on the synthetic set, poses from
            the tables, bf16 + channels_last: samples/s, data vs compute seconds per step, peak memory
  trainer   the real main.py: a short sparse+photo training with the IP-Basic scaffold (on the GPU, in
            torch), poses from the tables, bf16 + channels_last, a mid-epoch checkpoint, one validation,
            then --resume for a second epoch and its validation; step time from train.csv and the GPU's
            utilisation sampled by nvidia-smi meanwhile
  torchrun  with two or more GPUs: the same training in 2 processes (DDP, NCCL), one epoch
  compile   torch.compile (+ channels_last + bf16) for inference, then for training: last, as its
            compilation is the slowest and least predictable part
The environment is checked first (torch with CUDA, the other requirements): one line each, rc 2.
``--dry-run`` runs the same steps on the CPU at toy sizes (the test suite does), without compile.

    scripts/gpu_check.sh OUT_DIR                 # on the CUDA machine
    scripts/gpu_check.sh OUT_DIR --dry-run       # the same steps on a CPU, tiny
"""
from __future__ import annotations

import argparse
import collections
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

REPO = Path(__file__).resolve().parents[1]
SCRIPTS = REPO / "scripts"
EAGER_LEVERS_CPU = ("amp_bf16", "channels_last", "channels_last+amp_bf16")
EAGER_LEVERS_CUDA = EAGER_LEVERS_CPU + ("cudnn_benchmark+channels_last+amp_bf16",)
COMPILE_LEVER = "compile+channels_last+amp_bf16"
# per-step caps that fit the default 8-minute budget together (compile takes what is left)
STEP_CAPS_S = {"data": 90, "poses": 60, "network": 120, "train_extra": 45, "trainer": 90, "torchrun": 60}
REQUIRED_MODULES = ("torch", "numpy", "cv2", "skimage", "scipy", "PIL", "tqdm", "tensorboard")
REPORT_RESERVE_S = 10
LOG_TAIL_LINES = 30


class OneLineParser(argparse.ArgumentParser):
    """argparse whose errors are one line (rc 2)."""

    def error(self, message: str):  # noqa: D102
        print(f"gpu_check.sh: error: {message} (see --help)", file=sys.stderr)
        sys.exit(2)


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = OneLineParser(prog="gpu_check.sh", description=__doc__.split("\n\n")[0],
                           epilog=__doc__.split("\n\n", 1)[1], formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("out_dir", type=Path, help="folder for gpu_check.json and gpu_check.md (created)")
    parser.add_argument("--dry-run", action="store_true",
                        help="CPU, toy sizes (32 x 96 network, 64 x 224 frames, ResNet-18, 3 s of training), no compile")
    parser.add_argument("--budget-s", type=float, default=480.0, help="overall time limit, seconds (default 8 min)")
    parser.add_argument("--train-seconds", type=float, default=None, help="sparse+photo training run (default 60)")
    parser.add_argument("--workers", type=int, default=None,
                        help="loader workers of the training run (default: CPUs - 2, at most 12)")
    parser.add_argument("--iters", type=int, default=None, help="timed iterations per network case (default 10)")
    parser.add_argument("--no-compile", action="store_true", help="skip the torch.compile step")
    parser.add_argument("--work-dir", type=Path, default=None, help="scratch parent (default: the system temp)")
    parser.add_argument("--keep-work", action="store_true", help="keep the scratch folder (data, tables, parts)")
    args = parser.parse_args(argv)
    if args.budget_s <= 0:
        parser.error(f"--budget-s must be > 0, got {args.budget_s}")
    for name in ("train_seconds", "workers", "iters"):
        value = getattr(args, name)
        if value is not None and value <= 0:
            parser.error(f"--{name.replace('_', '-')} must be > 0, got {value}")
    return args


def settings(args: argparse.Namespace) -> dict[str, Any]:
    """Sizes and options of the run (the real check, or the CPU dry run)."""
    cpus = os.cpu_count() or 1
    if args.dry_run:
        base = {"device": "cpu", "height": 32, "width": 96, "batch_size": 1, "layers": 18, "iters": 1, "warmup": 0,
                "gemm_size": 128, "synthetic_hw": (64, 224), "drives": 2, "frames": 12, "train_seconds": 3.0,
                "workers": 1, "train_batch_size": 1, "train_amp": None, "compile": False, "trainer_samples": 4,
                "eager_levers": EAGER_LEVERS_CPU}
    else:
        base = {"device": "cuda", "height": 352, "width": 1216, "batch_size": 8, "layers": 34, "iters": 10, "warmup": 1,
                "gemm_size": None, "synthetic_hw": (375, 1242), "drives": 16, "frames": 16, "train_seconds": 60.0,
                "workers": max(1, min(12, cpus - 2)), "train_batch_size": 8, "train_amp": "bf16", "trainer_samples": 64,
                "compile": True, "eager_levers": EAGER_LEVERS_CUDA}
    for name in ("train_seconds", "workers", "iters"):
        if getattr(args, name) is not None:
            base[name] = getattr(args, name)
    if args.no_compile:
        base["compile"] = False
    base["cpus"] = cpus
    return base


# ============================================================================ steps

class Step:
    """One subprocess with a time limit; its output is echoed live and its tail kept for the report."""

    def __init__(self, name: str, command: list[str], timeout_s: float):
        self.name, self.command, self.timeout_s = name, command, timeout_s
        self.tail: collections.deque[str] = collections.deque(maxlen=LOG_TAIL_LINES)

    def _pump(self, stream) -> None:
        for line in stream:
            sys.stdout.write(f"[{self.name}] {line}")
            sys.stdout.flush()
            self.tail.append(line.rstrip("\n"))

    def run(self) -> dict[str, Any]:
        print(f"== {self.name} (limit {self.timeout_s:.0f} s): {' '.join(self.command[1:])}", flush=True)
        start = time.perf_counter()
        process = subprocess.Popen(self.command, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                                   start_new_session=True)  # its own process group: a timeout ends its workers too
        pump = threading.Thread(target=self._pump, args=(process.stdout,), daemon=True)
        pump.start()
        status = "ok"
        try:
            returncode = process.wait(timeout=self.timeout_s)
            if returncode != 0:
                status = "failed"
        except subprocess.TimeoutExpired:
            os.killpg(process.pid, signal.SIGKILL)
            returncode = process.wait()
            status = "timeout"
        pump.join(timeout=5)
        return {"status": status, "returncode": returncode, "wall_s": time.perf_counter() - start,
                "limit_s": self.timeout_s, "log_tail": list(self.tail)}


def skipped(reason: str) -> dict[str, Any]:
    return {"status": "skipped", "reason": reason, "wall_s": 0.0}


def read_json(path: Path) -> dict[str, Any] | None:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def benchmark_command(python: str, cfg: dict[str, Any], json_out: Path, extra: list[str]) -> list[str]:
    command = [python, str(SCRIPTS / "benchmark.py"), "--device", cfg["device"], "--modality", "rgbd",
               "--layers", str(cfg["layers"]), "--iters", str(cfg["iters"]), "--warmup", str(cfg["warmup"]),
               "--no-isolate", "--json-out", str(json_out)]
    if cfg["gemm_size"]:
        command += ["--gemm-size", str(cfg["gemm_size"])]
    return command + extra


def network_extra(cfg: dict[str, Any], levers: tuple[str, ...], modes: str, compile_ok: bool) -> list[str]:
    extra = ["--sections", "levers", "--levers", ",".join(levers), "--lever-modes", modes,
             "--height", str(cfg["height"]), "--width", str(cfg["width"]), "--batch-size", str(cfg["batch_size"])]
    return extra + ([] if compile_ok else ["--no-compile"])


def run_steps(args: argparse.Namespace, cfg: dict[str, Any], work: Path, deadline: float) -> dict[str, Any]:
    """Run data, poses, network, train, compile within ``deadline`` (perf_counter seconds)."""
    python = sys.executable
    synthetic, poses = work / "synthetic", work / "poses"
    parts = {name: work / f"{name}.json" for name in ("poses", "network", "train", "compile_infer", "compile_train")}
    steps: dict[str, dict[str, Any]] = {}

    def limit(cap: float) -> float:
        return min(cap, deadline - time.perf_counter() - REPORT_RESERVE_S)

    def run(name: str, command: list[str], cap: float, needs: tuple[str, ...] = ()) -> None:
        missing = [n for n in needs if steps.get(n, {}).get("status") != "ok"]
        if missing:
            steps[name] = skipped(f"needs the {', '.join(missing)} step")
            return
        timeout = limit(cap)
        if timeout < 5:
            steps[name] = skipped(f"no time left in the {args.budget_s:g} s budget")
            return
        steps[name] = Step(name, command, timeout).run()

    height, width = cfg["synthetic_hw"]
    size = ["--kitti-size"] if (height, width) == (375, 1242) else ["--height", str(height), "--width", str(width)]
    run("data", [python, str(SCRIPTS / "make_synthetic_kitti.py"), "--out", str(synthetic), "--drives",
                 str(cfg["drives"]), "--frames", str(cfg["frames"]), *size,
                 "--workers", str(max(1, min(cfg["drives"], cfg["cpus"])))], STEP_CAPS_S["data"])
    run("poses", [python, str(SCRIPTS / "precompute_poses.py"), "--data-folder", str(synthetic), "--pose-cache",
                  str(poses), "--workers", str(cfg["cpus"]), "--no-progress", "--json-out", str(parts["poses"])],
        STEP_CAPS_S["poses"], needs=("data",))
    run("network", benchmark_command(python, cfg, parts["network"],
                                     network_extra(cfg, cfg["eager_levers"], "infer,train", False)),
        STEP_CAPS_S["network"])
    train = ["--sections", "train", "--train-seconds", f"{cfg['train_seconds']:g}", "--train-mode", "sparse+photo",
             "--train-pose-cache", str(poses), "--data-folder", str(synthetic), "--batch-size",
             str(cfg["train_batch_size"]), "--workers", str(cfg["workers"]), "--train-channels-last"]
    if cfg["train_amp"]:
        train += ["--train-amp", cfg["train_amp"]]
    run("train", benchmark_command(python, cfg, parts["train"], train),
        cfg["train_seconds"] + STEP_CAPS_S["train_extra"], needs=("data",))
    run_trainer(run, cfg, synthetic, poses, work, steps)
    for mode in ("infer", "train"):
        name = f"compile_{mode}"
        if not cfg["compile"]:
            steps[name] = skipped("dry run" if args.dry_run else "--no-compile")
            continue
        run(name, benchmark_command(python, cfg, parts[name], network_extra(cfg, (COMPILE_LEVER,), mode, True)),
            math.inf)
    return {"steps": steps, "parts": {name: read_json(path) for name, path in parts.items()}}


def trainer_command(python: str, cfg: dict[str, Any], synthetic: Path, poses: Path, runs: Path, name: str,
                    *extra: str) -> list[str]:
    """main.py on the generated set: sparse+photo, IP-Basic scaffold, ResNet-18, poses from the tables."""
    command = [python, str(REPO / "main.py"), "--data-folder", str(synthetic), "--pose-cache", str(poses),
               "-m", "sparse+photo", "-i", "rgbd", "-l", "18", "--scaffold", "ipbasic", "--w-photo", "10",
               "--lr", "5e-4", "-b", str(cfg["train_batch_size"]), "-w", str(cfg["workers"]),
               "--max-train-samples", str(cfg["trainer_samples"]), "--max-val-samples", "2", "--epochs", "1",
               "--save-every-steps", "2", "--device", cfg["device"], "--result-dir", str(runs), "--run-name", name,
               "--no-progress", "--no-tensorboard", "--vis-samples", "1"]
    if cfg["device"] == "cuda":
        command += ["--amp", "--channels-last", "--pin-memory", "--persistent-workers"]
    return command + list(extra)


def run_trainer(run, cfg: dict[str, Any], synthetic: Path, poses: Path, work: Path,
                steps: dict[str, dict[str, Any]]) -> None:
    """The trainer step (and torchrun with two or more GPUs): main.py for real, a --resume, validations."""
    python, runs = sys.executable, work / "runs"
    sampler = UtilisationSampler() if cfg["device"] == "cuda" else None
    run("trainer", trainer_command(python, cfg, synthetic, poses, runs, "single"), STEP_CAPS_S["trainer"] / 2,
        needs=("data", "poses"))
    run("trainer_resume", [python, str(REPO / "main.py"), "--resume", str(runs / "single" / "last.pth"),
                           "--epochs", "2", "--no-progress"], STEP_CAPS_S["trainer"] / 2, needs=("trainer",))
    steps["trainer"]["figures"] = trainer_figures(runs / "single", sampler.stop() if sampler else None)
    n_gpus = cfg.get("n_gpus", 0)
    if n_gpus < 2:
        steps["torchrun"] = skipped(f"{n_gpus} GPU(s): needs two")
        return
    run("torchrun", [python, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2",
                     *trainer_command(python, cfg, synthetic, poses, runs, "ddp")[1:]], STEP_CAPS_S["torchrun"],
        needs=("data", "poses"))


def trainer_figures(run_dir: Path, utilisation: list[float] | None) -> dict[str, Any]:
    """What the trainer's run folder says: steps, samples/s, data and compute seconds per step per epoch, the
    validations, the checkpoints; and the GPU utilisation samples (percent) taken while it ran."""
    import csv
    figures: dict[str, Any] = {"checkpoints": sorted(p.name for p in run_dir.glob("*.pth"))}
    for name in ("train", "val"):
        path = run_dir / f"{name}.csv"
        figures[name] = list(csv.DictReader(path.open())) if path.is_file() else []
    figures["epochs"] = [{key: row.get(key) for key in ("epoch", "n_steps", "samples_per_s", "time_data",
                                                          "time_compute", "total")} for row in figures.pop("train")]
    figures["validations"] = [{key: row.get(key) for key in ("epoch", "rmse", "mae")} for row in figures.pop("val")]
    if utilisation:
        figures["gpu_utilisation_pct"] = {"median": sorted(utilisation)[len(utilisation) // 2],
                                          "max": max(utilisation), "n_samples": len(utilisation)}
    return figures


class UtilisationSampler:
    """nvidia-smi's utilization.gpu of GPU 0 once a second, in a thread, until ``stop``."""

    def __init__(self):
        self.samples: list[float] = []
        self._done = threading.Event()
        self._thread = threading.Thread(target=self._poll, daemon=True)
        if shutil.which("nvidia-smi"):
            self._thread.start()

    def _poll(self) -> None:
        while not self._done.wait(1.0):
            done = subprocess.run(["nvidia-smi", "--query-gpu=utilization.gpu", "--format=csv,noheader,nounits",
                                   "-i", "0"], capture_output=True, text=True, timeout=10)
            try:
                self.samples.append(float(done.stdout.strip().splitlines()[0]))
            except (ValueError, IndexError):
                continue

    def stop(self) -> list[float]:
        self._done.set()
        if self._thread.is_alive():
            self._thread.join(timeout=5)
        return self.samples


def check_environment(device: str) -> list[str]:
    """One line per missing requirement (a module of requirements.txt, a CUDA build for the real check)."""
    import importlib.util
    problems = [f"gpu_check.sh: error: Python module {name} is missing: pip install -r requirements.txt"
                for name in REQUIRED_MODULES if importlib.util.find_spec(name) is None]
    if not problems and device == "cuda":
        import torch
        if torch.version.cuda is None:
            problems.append(f"gpu_check.sh: error: torch {torch.__version__} is a CPU build: install the CUDA build "
                            "(README, Train on KITTI), or add --dry-run")
        elif not torch.cuda.is_available():
            problems.append("gpu_check.sh: error: CUDA is not available here (no GPU visible; run it on the CUDA "
                            "machine, or add --dry-run)")
    return problems


# ============================================================================ report

CASE_KEYS = ("median_s", "samples_per_s", "speedup", "peak_mem_mib", "mem_kind", "fraction_of_peak", "first_iter_s",
             "error")


def network_rows(parts: dict[str, Any]) -> dict[str, dict[str, dict[str, Any]]]:
    """mode -> case -> figures; the compile cases' speed-up is against the network step's fp32
    (the compile step's own fp32 baseline is kept as ``fp32 (compile step)``)."""
    rows: dict[str, dict[str, dict[str, Any]]] = {"infer": {}, "train": {}}
    network = (parts.get("network") or {}).get("levers", {})
    for mode in rows:
        for name, row in network.get(mode, {}).items():
            rows[mode][name] = {k: row[k] for k in CASE_KEYS if k in row}
    for mode in rows:
        compiled = (parts.get(f"compile_{mode}") or {}).get("levers", {}).get(mode, {})
        baseline = rows[mode].get("fp32", {}).get("median_s")
        for name, row in compiled.items():
            label = "fp32 (compile step)" if name == "fp32" else name
            entry = {k: row[k] for k in CASE_KEYS if k in row}
            if name != "fp32" and baseline and "median_s" in row:
                entry["speedup"] = baseline / row["median_s"]
            rows[mode][label] = entry
    return rows


def environment(cfg: dict[str, Any]) -> dict[str, Any]:
    import torch
    info: dict[str, Any] = {"python": sys.version.split()[0], "torch": torch.__version__, "cuda": torch.version.cuda,
                            "cuda_available": torch.cuda.is_available(), "cpus": cfg["cpus"],
                            "load_avg_1_5_15min": list(os.getloadavg())}
    if torch.cuda.is_available():
        props = torch.cuda.get_device_properties(0)
        info.update(gpu=props.name, gpu_memory_gib=props.total_memory / 2 ** 30, cudnn=torch.backends.cudnn.version(),
                    bf16_supported=torch.cuda.is_bf16_supported())
    if shutil.which("nvidia-smi"):
        done = subprocess.run(["nvidia-smi", "--query-gpu=name,memory.total,driver_version,power.limit",
                               "--format=csv,noheader"], capture_output=True, text=True, timeout=30)
        info["nvidia_smi"] = done.stdout.strip() or done.stderr.strip()
    return info


def summarise(args: argparse.Namespace, cfg: dict[str, Any], env: dict[str, Any], outcome: dict[str, Any],
              total_s: float) -> dict[str, Any]:
    parts = outcome["parts"]
    train = (parts.get("train") or {}).get("train_run")
    rows = network_rows(parts)
    peaks = [row["peak_mem_mib"] for mode in rows.values() for row in mode.values() if "peak_mem_mib" in row]
    if train and "peak_mem_mib" in train:
        peaks.append(train["peak_mem_mib"])
    return {"config": {k: (list(v) if isinstance(v, tuple) else v) for k, v in cfg.items()},
            "dry_run": args.dry_run, "budget_s": args.budget_s, "total_s": total_s, "environment": env,
            "steps": outcome["steps"], "network": rows, "train_run": train, "poses": parts.get("poses"),
            "peak_memory_mib": max(peaks) if peaks else None,
            "network_machine": (parts.get("network") or {}).get("machine"),
            "all_ok": all_ok(outcome["steps"])}


def all_ok(steps: dict[str, dict[str, Any]]) -> bool:
    """Every step ok; the compile steps may be skipped (--no-compile, dry run), torchrun too (one GPU)."""
    return all(step["status"] == "ok" or (name.startswith(("compile", "torchrun")) and step["status"] == "skipped")
               for name, step in steps.items())


def _num(text: Any) -> float | None:
    try:
        return float(text)
    except (TypeError, ValueError):
        return None


def _f(value: Any, spec: str = ".2f", missing: str = "-") -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return missing
    return format(value, spec)


def markdown(summary: dict[str, Any]) -> str:
    cfg, env = summary["config"], summary["environment"]
    gpu = env.get("gpu") or "no GPU (CPU)"
    lines = [f"# GPU check{' (dry run on the CPU)' if summary['dry_run'] else ''}", "",
             f"- machine: {gpu}; {env['cpus']} CPUs; torch {env['torch']}, CUDA {env.get('cuda')}; "
             f"load average at start {env['load_avg_1_5_15min']}",
             f"- total {summary['total_s']:.0f} s of a {summary['budget_s']:g} s budget; "
             f"all steps ok: {'yes' if summary['all_ok'] else 'NO'}",
             f"- peak memory ({'GPU, max allocated' if cfg['device'] == 'cuda' else 'process RSS'}): "
             f"{_f(summary['peak_memory_mib'], '.0f')} MiB", "",
             f"## Network: rgbd ResNet-{cfg['layers']}, {cfg['height']} x {cfg['width']}, batch {cfg['batch_size']}",
             "", "| case | inference samples/s | speed-up | peak MiB | training samples/s | speed-up | peak MiB |",
             "| --- | ---: | ---: | ---: | ---: | ---: | ---: |"]
    rows = summary["network"]
    for name in dict.fromkeys(list(rows["infer"]) + list(rows["train"])):
        cells = []
        for mode in ("infer", "train"):
            row = rows[mode].get(name, {})
            if "error" in row:
                cells += [f"error: {row['error'][:60]}", "", ""]
            else:
                cells += [_f(row.get("samples_per_s")), _f(row.get("speedup")) + ("x" if row.get("speedup") else ""),
                          _f(row.get("peak_mem_mib"), ".0f")]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    compiled = [(mode, row["first_iter_s"]) for mode in ("infer", "train") for name, row in rows[mode].items()
                if name.startswith("compile") and "first_iter_s" in row]
    if compiled:
        lines += ["", "torch.compile first call (compilation included): "
                  + ", ".join(f"{mode} {seconds:.1f} s" for mode, seconds in compiled) + "."]
    train = summary["train_run"]
    lines += ["", "## sparse+photo training run (real loader, poses from the tables)", ""]
    if not train:
        lines.append("not measured (see the steps below)")
    elif "error" in train:
        lines.append(f"error: {train['error']}")
    else:
        lines += ["| figure | value |", "| --- | ---: |",
                  f"| steps / seconds | {train['steps']} / {train['seconds']:.1f} s (first step {train['first_step_s']:.1f} s) |",
                  f"| samples/s after the first step | {_f(train['samples_per_s'])} |",
                  f"| data per step, median (mean) | {_f(train['data_per_step']['median_s'], '.3f')} s "
                  f"({_f(train['data_per_step']['mean_s'], '.3f')} s) |",
                  f"| compute per step, median (mean) | {_f(train['compute_per_step']['median_s'], '.3f')} s "
                  f"({_f(train['compute_per_step']['mean_s'], '.3f')} s) |",
                  f"| time waiting for data | {100 * train['data_wait_fraction']:.0f} % |" if
                  isinstance(train.get("data_wait_fraction"), float) and math.isfinite(train["data_wait_fraction"])
                  else "| time waiting for data | - |",
                  f"| peak memory | {_f(train['peak_mem_mib'], '.0f')} MiB |",
                  f"| batch, loader workers, amp, images | {train['n_batch']}, {train['workers']}, "
                  f"{cfg['train_amp'] or 'fp32'} + channels_last, {train['image_hw'][0]} x {train['image_hw'][1]} |",
                  f"| poses from the tables | {'yes' if train.get('pose_tables') else 'no'} |"]
    trainer = summary["steps"].get("trainer", {}).get("figures")
    lines += ["", "## main.py: sparse+photo with the IP-Basic scaffold, a checkpoint, --resume, validations", ""]
    if not trainer or not trainer.get("epochs"):
        lines.append("not measured (see the steps below)")
    else:
        lines += ["| epoch | steps | samples/s | data s / step | compute s / step | val RMSE mm |",
                  "| ---: | ---: | ---: | ---: | ---: | ---: |"]
        rmse = {row["epoch"]: row["rmse"] for row in trainer["validations"]}
        for row in trainer["epochs"]:
            lines.append(f"| {row['epoch']} | {row['n_steps']} | {_f(_num(row['samples_per_s']))} | "
                         f"{_f(_num(row['time_data']), '.3f')} | {_f(_num(row['time_compute']), '.3f')} | "
                         f"{_f(_num(rmse.get(row['epoch'])), '.0f')} |")
        utilisation = trainer.get("gpu_utilisation_pct")
        lines.append("" if utilisation is None else
                     f"\nGPU utilisation while it ran (nvidia-smi, 1 s samples): median {utilisation['median']:.0f} %, "
                     f"max {utilisation['max']:.0f} % ({utilisation['n_samples']} samples).")
        lines.append(f"Checkpoints: {', '.join(trainer['checkpoints'])}.")
    poses = summary["poses"]
    if poses:
        lines += ["", f"Pose tables: {poses['pairs']} pairs, success {100 * poses['success_rate']:.1f} %, "
                      f"{_f(poses['pairs_per_s'], '.1f')} pairs/s with {poses['workers']} workers "
                      f"({_f(poses['cpu_s_per_pair'], '.3f')} CPU s per pair)."]
    lines += ["", "## Steps", "", "| step | status | wall s | limit s |", "| --- | --- | ---: | ---: |"]
    for name, step in summary["steps"].items():
        status = step["status"] + (f" ({step['reason']})" if step.get("reason") else "")
        lines.append(f"| {name} | {status} | {step['wall_s']:.1f} | {_f(step.get('limit_s'), '.0f')} |")
    failed = [(n, s) for n, s in summary["steps"].items() if s["status"] in ("failed", "timeout")]
    for name, step in failed:
        lines += ["", f"### {name}: {step['status']}", "", "```", *step.get("log_tail", [])[-15:], "```"]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    start = time.perf_counter()
    cfg = settings(args)
    problems = check_environment(cfg["device"])
    if problems:
        print("\n".join(problems), file=sys.stderr)
        return 2
    import torch
    cfg["n_gpus"] = torch.cuda.device_count() if cfg["device"] == "cuda" else 0
    try:
        args.out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        print(f"gpu_check.sh: error: cannot create {args.out_dir} ({exc})", file=sys.stderr)
        return 2
    env = environment(cfg)
    print(f"gpu_check: {env.get('gpu', 'CPU')}, torch {env['torch']}, {cfg['cpus']} CPUs; budget {args.budget_s:g} s",
          flush=True)
    work = Path(tempfile.mkdtemp(prefix="gpu_check_", dir=args.work_dir))
    try:
        outcome = run_steps(args, cfg, work, start + args.budget_s)
    finally:
        if not args.keep_work:
            shutil.rmtree(work, ignore_errors=True)
    summary = summarise(args, cfg, env, outcome, time.perf_counter() - start)
    (args.out_dir / "gpu_check.json").write_text(json.dumps(summary, indent=2, default=str) + "\n")
    (args.out_dir / "gpu_check.md").write_text(markdown(summary))
    print(markdown(summary), flush=True)
    print(f"gpu_check: wrote {args.out_dir / 'gpu_check.json'} and gpu_check.md in {summary['total_s']:.0f} s",
          flush=True)
    return 0 if summary["all_ok"] else 1


if __name__ == "__main__":
    sys.exit(main())
