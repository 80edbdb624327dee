"""Speed benchmark of the depth-completion toolkit: network, speed levers and data pipeline.

Prints a table (stdout; stderr with ``--json``) and, with ``--json``, one JSON object on stdout.

Sections (``--sections``, comma separated; default ``model,levers,data``):
  model   FLOPs per forward pass and per training step (forward + backward, counted with
          ``torch.utils.flop_counter.FlopCounterMode``: convolutions and matmuls only), the machine's
          measured GEMM peak (fp32, bf16; tf32 and fp16 as well on CUDA), inference latency (eval,
          ``inference_mode``) and training-step time (train mode, forward + masked-MSE backward + Adam
          step), both medians of ``--iters``; samples/s; achieved FLOP/s as a fraction of the peak of
          the dtype the convolutions run in; peak memory.
  levers  each speed option on and off in the same run, as speed-ups over the fp32 eager baseline:
          autocast (bf16; fp16 too on CUDA), channels_last, both, torch.compile (unless
          ``--no-compile``), cudnn.benchmark (CUDA), oneDNN disabled (CPU: what oneDNN buys) and
          ``no_grad`` instead of ``inference_mode`` (inference); plus the numeric effect of autocast on
          the prediction: relative RMSE of the bf16 output against fp32 on the same inputs.
  data    the training loader in sparse+photo mode (``with_near=True``), samples/s: without a pose
          cache, first epoch with an empty cache (cold), second epoch (new random nearby frames, the
          cache holds the first epoch's pairs) and the first epoch's draws again (every pose cached);
          PnP seconds per pair for SIFT and ORB. Runs on ``--data-folder``, else on a small synthetic
          set generated into a temporary folder (or ``--cache-dir``).
  train   with ``--train-seconds S``: S seconds of training on the same data set through the real
          loader, dense (default) or ``--train-mode sparse+photo`` (poses from the pose tables of
          ``--train-pose-cache``); samples/s, data vs compute seconds per step, peak memory.
  poses   (not in the default sections) on real frames, ``--pose-drive`` (default the udacity drive
          of ../shared/realdata, linked, never copied): pairs/s per core of today's per-pair PnP
          path vs per-frame feature reuse (scripts/precompute_poses.py), SIFT and ORB, at the full
          375 x 1242; the share of poses read back from a pose table that equal the per-pair
          estimates; sparse+photo samples/s of one loader worker at 352 x 1216 with the tables,
          without them and with a warm per-pair cache; the estimated time to precompute the KITTI
          train split (85,898 frames x 6 nearby frames) on 16 cores; SIFT vs ORB against OXTS
          (``--oxts-data``).
  deploy  (not in the default sections) each shipped checkpoint as a user runs it, ms per frame at 1 and 2
          threads (or ``--threads``): main.py --predict's eager path (OpenCV fill + network) and the fill's
          share of it, the deployable module with its torch fill, its torch.export program, and ONNX Runtime
          (when requirements-export.txt is installed); on a real 352 x 1216 frame where ../shared has one.

Each timed network case runs in a fresh subprocess (unless ``--no-isolate``), so the peak memory
(VmHWM on the CPU, ``torch.cuda.max_memory_allocated`` on CUDA), torch.compile caches and backend
flags of one case do not leak into the next.

Examples:
    python scripts/benchmark.py --sections model --layers 34 --iters 3
    python scripts/benchmark.py --sections levers --height 128 --width 416 --no-compile
    python scripts/benchmark.py --device cuda --batch-size 8 --json > bench.json

The code of the sections is the ``benchmarks`` package: ``benchmarks.network`` (the ``model``
section and the network cases), ``benchmarks.levers``, ``benchmarks.data``, ``benchmarks.train``,
with ``benchmarks.common`` (timing, peak memory, machine, backend flags), ``benchmarks.peak`` (GEMM
peak), ``benchmarks.runner`` (case isolation) and ``benchmarks.report`` (targets, table). This
script is the CLI: options, dispatch to the sections, table and JSON output, and the
``--worker-spec`` entry point of an isolated case.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
from pathlib import Path
from typing import Any, Callable

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import torch  # noqa: E402

from benchmarks.common import AMP_DTYPES, RESULT_PREFIX, machine_info  # noqa: E402
from benchmarks.data import data_section, ensure_data_root, poses_section  # noqa: E402
from benchmarks.deploy import deploy_section  # noqa: E402
from benchmarks.levers import levers_section, selected_levers  # noqa: E402
from benchmarks.network import count_flops, model_section  # noqa: E402
from benchmarks.peak import measure_peaks  # noqa: E402
from benchmarks.report import evaluate_targets, format_table  # noqa: E402
from benchmarks.runner import CaseRunner, run_worker  # noqa: E402
from benchmarks.train import train_section  # noqa: E402
from model import required_keys  # noqa: E402

SECTIONS = ("model", "levers", "data", "train", "poses", "deploy")
REALDATA = Path(__file__).resolve().parents[2] / "shared" / "realdata"
DEFAULT_SECTIONS = ("model", "levers", "data")


# ============================================================================ arguments

def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sections", default=",".join(DEFAULT_SECTIONS),
                        help=f"comma-separated subset of {','.join(SECTIONS)} (train needs --train-seconds)")
    parser.add_argument("--modality", default="rgbd", help="network input modality (d, rgb, rgbd, g, gd)")
    parser.add_argument("--layers", type=int, default=34, choices=(18, 34), help="ResNet encoder depth")
    parser.add_argument("--height", type=int, default=352, help="input height, pixels")
    parser.add_argument("--width", type=int, default=1216, help="input width, pixels")
    parser.add_argument("--batch-size", type=int, default=1, help="samples per forward pass")
    parser.add_argument("--device", default="auto", choices=("auto", "cpu", "cuda"),
                        help="auto = cuda when available, else cpu")
    parser.add_argument("--iters", type=int, default=3, help="timed iterations per case (median reported)")
    parser.add_argument("--warmup", type=int, default=1, help="untimed iterations before timing")
    parser.add_argument("--threads", type=int, default=None, help="torch intra-op threads (default: torch's)")
    parser.add_argument("--seed", type=int, default=0, help="seed of weights and random inputs")
    parser.add_argument("--no-compile", action="store_true", help="skip torch.compile (slow to compile on few cores)")
    parser.add_argument("--lever-modes", default="infer,train",
                        help="which of infer,train the levers section times")
    parser.add_argument("--levers", default=None,
                        help="comma-separated lever variants to time (default all; fp32 baseline always), "
                             "e.g. channels_last,amp_bf16,compile_freezing")
    parser.add_argument("--gemm-size", type=int, default=None,
                        help="matrix side of the GEMM peak (default: grown until one product takes "
                             ">= 0.2 s, at most 4096 on the CPU, 8192 on CUDA)")
    parser.add_argument("--no-isolate", action="store_true",
                        help="run every case in this process (peak RSS is then reset via "
                             "/proc/self/clear_refs where possible)")
    parser.add_argument("--case-timeout", type=float, default=None,
                        help="seconds after which an isolated case is abandoned (reported as an error)")
    parser.add_argument("--data-folder", type=Path, default=None,
                        help="KITTI-layout data set for the data/train sections (default: synthetic)")
    parser.add_argument("--cache-dir", type=Path, default=None,
                        help="where the synthetic set is generated/reused (default: a temporary folder)")
    parser.add_argument("--synthetic-hw", type=int, nargs=2, default=(375, 1242), metavar=("H", "W"),
                        help="image size of the generated synthetic set (default KITTI's 375 x 1242)")
    parser.add_argument("--synthetic-frames", type=int, default=20,
                        help="frames per synthetic drive (ground truth exists for frames 5..N-6)")
    parser.add_argument("--data-samples", type=int, default=8, help="samples per loader epoch (data section)")
    parser.add_argument("--pnp-pairs", type=int, default=6, help="frame pairs timed per PnP method")
    parser.add_argument("--pose-drive", type=Path, default=REALDATA / "udacity_sfnd_kitti" / "2011_09_26",
                        help="poses section: a raw drive folder (image_02/data, velodyne_points/data; default the "
                             "real udacity frames)")
    parser.add_argument("--pose-calib", type=Path, default=REALDATA / "packnet_kitti_tiny" / "2011_09_26",
                        help="poses section: the date folder with calib_cam_to_cam.txt, calib_velo_to_cam.txt")
    parser.add_argument("--pose-n-frames", type=int, default=24, help="poses section: first N frames of the drive")
    parser.add_argument("--pose-samples", type=int, default=12, help="poses section: loader samples timed per case")
    parser.add_argument("--pose-chunk-frames", type=int, default=32,
                        help="poses section: frames per chunk of the per-frame path (precompute_poses.py's default)")
    parser.add_argument("--oxts-data", type=Path, default=REALDATA / "packnet_kitti_tiny",
                        help="poses section: real frames with OXTS for SIFT vs ORB accuracy (skipped if absent)")
    parser.add_argument("--workers", type=int, default=0, help="DataLoader worker processes")
    parser.add_argument("--train-seconds", type=float, default=0.0,
                        help="train section: seconds of dense-mode training (0 = skip)")
    parser.add_argument("--train-amp", default=None, choices=sorted(AMP_DTYPES),
                        help="train section: autocast dtype (default fp32)")
    parser.add_argument("--train-channels-last", action="store_true", help="train section: channels_last")
    parser.add_argument("--train-mode", default="dense", choices=("dense", "sparse+photo"),
                        help="train section: dense (masked MSE on GT) or sparse+photo (nearby frames + PnP poses)")
    parser.add_argument("--train-pose-cache", type=Path, default=None,
                        help="train section, sparse+photo: pose cache folder whose precomputed tables serve the "
                             "poses (scripts/precompute_poses.py; default: PnP on the fly)")
    parser.add_argument("--json", action="store_true", help="print one JSON object on stdout (table on stderr)")
    parser.add_argument("--json-out", type=Path, default=None, help="also write the JSON object to this file")
    parser.add_argument("--worker-spec", default=None, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.json_out is not None:  # before the benchmark, not after it
        import helper
        try:
            helper.check_output_file(args.json_out, "--json-out")
        except helper.WriteError as exc:
            parser.error(str(exc))
    _check_args(parser, args)
    return args


def _check_args(parser: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    sections = [s for s in args.sections.split(",") if s]
    unknown = sorted(set(sections) - set(SECTIONS))
    if unknown:
        parser.error(f"--sections: unknown section(s) {', '.join(unknown)}; choose from {', '.join(SECTIONS)}")
    if "train" in sections and args.train_seconds <= 0:
        parser.error("--sections train needs --train-seconds > 0")
    if args.train_seconds > 0 and "train" not in sections:
        sections.append("train")
    args.sections = tuple(sections)
    modes = [m for m in args.lever_modes.split(",") if m]
    if not modes or set(modes) - {"infer", "train"}:
        parser.error(f"--lever-modes must be a comma-separated subset of infer,train, got {args.lever_modes!r}")
    args.lever_modes = tuple(modes)
    args.levers = None if args.levers is None else tuple(v for v in args.levers.split(",") if v)
    try:
        required_keys(args.modality)
    except ValueError as exc:
        parser.error(f"--modality: {exc}")
    for name in ("height", "width", "batch_size", "iters", "data_samples", "pnp_pairs", "pose_n_frames",
                 "pose_samples", "pose_chunk_frames"):
        if getattr(args, name) < 1:
            parser.error(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    if args.warmup < 0 or args.workers < 0:
        parser.error("--warmup and --workers must be >= 0")
    if args.device == "cuda" and not torch.cuda.is_available():
        parser.error("--device cuda: CUDA is not available on this machine")
    if args.data_folder is not None and not args.data_folder.is_dir():
        parser.error(f"--data-folder {args.data_folder} is not a folder")


def resolve_device(name: str) -> str:
    """'auto' -> 'cuda' when available else 'cpu'; other names unchanged."""
    if name == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    return name


# ============================================================================ main

def run_benchmark(args: argparse.Namespace, log: Callable[[str], None]) -> dict[str, Any]:
    device = resolve_device(args.device)
    if args.threads:
        torch.set_num_threads(args.threads)
    results: dict[str, Any] = {"config": {k: (str(v) if isinstance(v, Path) else v)
                                          for k, v in vars(args).items() if k != "worker_spec"},
                               "machine": machine_info(device)}
    runner = CaseRunner(not args.no_isolate, args.case_timeout, log)
    if "levers" in args.sections:
        for mode in args.lever_modes:
            selected_levers(args, device, mode)  # fail on a bad --levers before any timing
    if {"model", "levers"} & set(args.sections):
        log("measuring the GEMM peak and counting FLOPs ...")
        results["peaks"] = measure_peaks(device, args.gemm_size)
        results["flops"] = {key: count_flops(args.modality, args.layers, args.batch_size, args.height,
                                             args.width, train) for key, train in (("forward", False),
                                                                                   ("train_step", True))}
    if "model" in args.sections:
        log("model section:")
        results["model"] = model_section(args, device, runner, results["flops"], results["peaks"])
    if "levers" in args.sections:
        log("levers section:")
        results["levers"] = levers_section(args, device, runner, results["flops"], results["peaks"])
    if {"data", "train"} & set(args.sections):
        with tempfile.TemporaryDirectory(prefix="s2d_benchmark_") as scratch:
            root, description = ensure_data_root(args, Path(scratch))
            if "data" in args.sections:
                log("data section:")
                results["data"] = dict(data_section(args, root, Path(scratch), log), root=description)
            if "train" in args.sections:
                log("train section:")
                results["train_run"] = train_section(args, device, root, runner)
    if "poses" in args.sections:
        log("poses section:")
        with tempfile.TemporaryDirectory(prefix="s2d_benchmark_poses_") as scratch:
            results["poses"] = poses_section(args, Path(scratch), log)
    if "deploy" in args.sections:
        log("deploy section:")
        results["deploy"] = deploy_section(args, log)
    results["machine"]["load_avg_1_5_15min_end"] = list(os.getloadavg())
    results["targets"] = evaluate_targets(results, (args.height, args.width))
    return results


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    if args.worker_spec is not None:
        print(RESULT_PREFIX + json.dumps(run_worker(json.loads(args.worker_spec))), flush=True)
        return 0
    table_stream = sys.stderr if args.json else sys.stdout
    try:
        results = run_benchmark(args, lambda message: print(message, file=sys.stderr, flush=True))
    except (ValueError, FileNotFoundError) as exc:  # bad --levers, unusable --data-folder, ...
        print(f"benchmark.py: error: {exc}", file=sys.stderr)
        return 2
    print(format_table(results), file=table_stream, flush=True)
    text = json.dumps(results, indent=None if args.json else 2, default=str)
    if args.json_out is not None:
        args.json_out.parent.mkdir(parents=True, exist_ok=True)
        args.json_out.write_text(text + "\n")
    if args.json:
        print(text, flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
