"""Command-line options of ``main.py``, grouped by purpose (``python main.py --help``).

``build_parser()`` builds the parser; ``parse_args(argv)`` parses and resolves the defaults that
depend on other options (batch size from the input, learning-rate schedule, amp dtype) and rejects
inconsistent combinations with a message naming the option.
"""
from __future__ import annotations

import argparse
import math
import os
import re
import sys
import warnings
from pathlib import Path

from config_file import ConfigError, expand_config, file_sha256
from scaffold import SCAFFOLD_HEADS, SCAFFOLDS

TRAIN_MODES = ("dense", "sparse", "photo", "sparse+photo", "dense+photo")
INPUTS = ("d", "rgb", "rgbd", "g", "gd")
# Ranking metrics (metrics.METRIC_DIRECTION keys); duplicated so that --help needs no torch import.
RANK_METRICS = ("rmse", "mae", "irmse", "imae", "log_mae", "log_rmse", "silog",
                "abs_rel", "sq_rel", "delta1", "delta2", "delta3")
LR_DECAYS = {"paper": (5, 0.5), "reference": (5, 0.1)}  # (step in epochs, factor)
ACTIVATIONS = {"leaky": "leaky_relu", "leaky_relu": "leaky_relu", "relu": "relu"}
COLORMAPS = ("turbo", "jet", "magma", "inferno", "plasma", "viridis")
# --sparsify specs (dataloaders/sparsify.py parses them; duplicated so that --help needs no torch import).
SPARSIFY_SPEC = re.compile(r"^(beams|uniform|uniform_match_beams):[1-9][0-9]*$")
# dataloaders.factory.LAYOUTS, duplicated so that --help needs no torch import.
DATA_LAYOUTS = ("kitti", "kitti_raw", "folder")
# a bare --predict: trained on the KITTI-scale synthetic world only, the best of the shipped two on real frames
SHIPPED_CHECKPOINT = Path(__file__).resolve().parent / "checkpoints" / "synthetic_kitti_scale_d_select.pth"
# Self-supervised loss switches of each --loss-preset (criteria.DepthCompletionLoss keywords);
# "ours" is the setting docs/loss_study.md measured best on the synthetic benchmark (SSIM + L1 alone
# beat every other switch and the combinations tried).
LOSS_PRESETS = {
    "paper": {},
    "ours": {"photo_ssim": True, "drop_input_points": 0.5, "w_smooth": 0.5},
}
DEFAULT_SMOOTH = "second"
# Options a preset may set to a value; their own default applies when neither the command line nor the
# preset gives one (the parser's default is None so that an explicit value always wins over the preset).
PRESET_VALUE_DEFAULTS = {"smooth": DEFAULT_SMOOTH, "w_smooth": 0.1, "drop_input_points": 0.0}

EPILOG = """\
examples:
  # self-supervised training (the paper's framework) on the embedded synthetic KITTI set
  python main.py -m sparse+photo -i rgbd -l 18
  # supervised training on KITTI depth completion
  python main.py -m dense -i rgbd --data-folder /data/kitti
  # 4 GPUs (DistributedDataParallel); -b is the batch size of EACH process
  torchrun --nproc_per_node=4 main.py -m sparse+photo -i rgbd --data-folder /data/kitti -b 2
  # evaluate a checkpoint beside the classical fills (nearest neighbour, IP-Basic), and save the predictions
  python main.py --evaluate results/RUN/last.pth --baselines --save-pred preds/
  # a KITTI test-server submission folder
  python main.py --evaluate results/RUN/last.pth --test --save-pred submission/
  # your own data: dense depth PNG, colour PNG and a coloured point cloud
  python main.py --predict results/RUN/last.pth --rgb img.png --sparse lidar.png \\
      --intrinsics K.txt --out out/
  # the shipped checkpoint (LiDAR only; the image colours the point cloud) on a KITTI Velodyne scan
  python main.py --predict --keep-lidar --rgb img.png --sparse scan.bin --calib DATE_DIR --out out/
"""


def default_cache_dir() -> Path:
    """Where the embedded synthetic KITTI set is generated: $S2D_CACHE or ~/.cache/sparse2dense/..."""
    env = os.environ.get("S2D_CACHE")
    if env:
        return Path(env).expanduser()
    return Path.home() / ".cache" / "sparse2dense" / "synthetic_kitti"


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of main.py, one argparse group per purpose."""
    parser = _OneLineErrorParser(
        prog="main.py", epilog=EPILOG, formatter_class=_HelpFormatter,
        description="Sparse-to-dense depth completion (Ma, Cavalheiro & Karaman, ICRA 2019): "
                    "train, evaluate, predict.")
    _add_path_options(parser.add_argument_group("paths"))
    _add_data_options(parser.add_argument_group("data"))
    _add_model_options(parser.add_argument_group("model / ablation"))
    _add_training_options(parser.add_argument_group("training / optimisation"))
    _add_loss_options(parser.add_argument_group("losses"))
    _add_speed_options(parser.add_argument_group("speed"))
    _add_logging_options(parser.add_argument_group("logging"))
    _add_eval_options(parser.add_argument_group("evaluation / prediction"))
    return parser


class _OneLineErrorParser(argparse.ArgumentParser):
    """A bad option is one line (``main.py: error: ...``, rc 2), not the 50-line usage before it
    (``--help`` prints the usage)."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message}\n")


class _HelpFormatter(argparse.RawDescriptionHelpFormatter):
    """Keeps the examples' line breaks; appends "(default: X)" where the help does not say it."""

    def _get_help_string(self, action):
        text = action.help or ""
        if "default" in text or action.default in (None, False, argparse.SUPPRESS) or not action.option_strings:
            return text
        return f"{text} (default: %(default)s)"


def _add_path_options(group) -> None:
    group.add_argument("--config", type=Path, default=None, metavar="FILE.toml",
                       help="a recipe (configs/*.toml): TOML keys are long option names and set their "
                            "defaults; options on the command line win; args.json records the file and "
                            "its SHA-256")
    group.add_argument("--data-folder", type=Path, default=None,
                       help="dataset root (KITTI layout, docs/conventions.md); default: the embedded "
                            "synthetic KITTI set, generated once into --cache-dir")
    group.add_argument("--raw-folder", type=Path, default=None,
                       help="KITTI raw tree (default: DATA_FOLDER/kitti_raw)")
    group.add_argument("--cache-dir", type=Path, default=None,
                       help="folder of the embedded synthetic set (default: $S2D_CACHE or "
                            "~/.cache/sparse2dense/synthetic_kitti)")
    group.add_argument("--result-dir", type=Path, default=Path("results"),
                       help="parent folder of the run folders")
    group.add_argument("--run-name", default=None,
                       help="run folder name (default: built from the configuration + a timestamp)")
    group.add_argument("--pose-cache", type=Path, default=None,
                       help="persistent PnP pose cache (default: DATA_FOLDER/pose_cache if writable, "
                            "else RESULT_DIR/pose_cache/<data folder>)")
    group.add_argument("--no-pose-cache", action="store_true", help="recompute PnP poses every epoch")
    group.add_argument("--projection-cache", type=Path, default=None,
                       help="--data-layout kitti_raw: folder of the projected Velodyne scans (default: "
                            "DATA_FOLDER/velodyne_projected if writable, else "
                            "RESULT_DIR/velodyne_projected/<data folder>)")


def _add_data_options(group) -> None:
    group.add_argument("--data-layout", default="kitti", choices=DATA_LAYOUTS,
                       help="layout of --data-folder: kitti (official depth completion + raw, "
                            "docs/conventions.md), kitti_raw (raw drives as downloaded: images + "
                            "velodyne_points .bin + calib; no ground truth needed), folder (images/, "
                            "sparse_depth/, intrinsics.txt). kitti_raw / folder validate on held-out LiDAR "
                            "points of each sequence's last frames and train with sparse, photo or sparse+photo")
    group.add_argument("--drives", nargs="+", default=None, metavar="PATTERN",
                       help="--data-layout kitti_raw: drives to use, names or shell patterns "
                            "(e.g. '2011_09_26_drive_00*'; default: all)")
    group.add_argument("--val-fraction", type=float, default=0.1,
                       help="kitti_raw / folder: share of each sequence's frames (its last ones) used for "
                            "validation")
    group.add_argument("--holdout-fraction", type=float, default=0.1,
                       help="kitti_raw / folder: share of each validation frame's LiDAR points withheld from "
                            "the input and scored as ground truth")
    group.add_argument("--no-val-guard", action="store_true",
                       help="kitti_raw / folder: keep the training frames next to the validation frames that "
                            "are near-duplicates of them (their LiDAR, copied, predicts a validation frame's "
                            "held-out points better than the frame's own points do: a slow or standing car); "
                            "by default they are left out of training, with a warning")
    group.add_argument("--static-parallax", type=float, default=1.0, metavar="PX",
                       help="pixels: a nearby frame whose PnP translation moves the LiDAR points by less than "
                            "this (median) is a static pair (no parallax: the car stood still or crept) and "
                            "gets no photometric loss; 0 = off")
    group.add_argument("--static-translation", type=float, default=0.0, metavar="M",
                       help="metres: also a static pair when the PnP translation is shorter; 0 = off (the "
                            "reference implementation uses 0.1, which marks a car creeping at 8-10 cm per "
                            "frame as standing still)")
    group.add_argument("-i", "--input", default="rgbd", choices=INPUTS, help="network input modality")
    group.add_argument("--val", default=None, choices=("select", "full"),
                       help="validation set: depth_selection/val_selection_cropped (1000 KITTI frames) or the "
                            "full val split (default: select for --data-layout kitti; kitti_raw / folder "
                            "have only their held-out val frames, i.e. full)")
    group.add_argument("--jitter", type=float, default=0.1,
                       help="colour jitter strength of training images (0 = off)")
    group.add_argument("--no-hflip", action="store_true", help="no random horizontal flips in training")
    group.add_argument("--near-window", type=int, default=3,
                       help="nearby frame for the photometric loss: drawn among t-N..t+N")
    group.add_argument("--pose-method", default="sift", choices=("sift", "orb"),
                       help="features matched for the PnP pose of the nearby frame")
    group.add_argument("--cameras", nargs="+", default=None, metavar="CAM",
                       help="cameras used for training, e.g. image_02 image_03 (default: the loader's)")
    group.add_argument("--max-train-samples", type=int, default=None,
                       help="use only N training samples, evenly spaced over the sorted list (quick runs)")
    group.add_argument("--max-val-samples", type=int, default=None,
                       help="use only N validation samples, evenly spaced (quick runs)")
    group.add_argument("--sparsify", default=None, metavar="SPEC",
                       help="thin the input LiDAR of train and val samples (sparsity study): beams:K (K evenly "
                            "spaced scan lines), uniform:N (N uniform points) or uniform_match_beams:K (as many "
                            "uniform points as beams:K keeps in that frame)")
    group.add_argument("--crop", type=int, nargs=2, default=None, metavar=("H", "W"),
                       help="bottom-centred crop of train and val samples, pixels (default: 352 x 1216, or the "
                            "largest multiples of 32 of smaller images; 0 0 = that default even where --evaluate "
                            "would take the checkpoint's training crop)")
    group.add_argument("--train-crop", type=int, nargs=2, default=None, metavar=("H", "W"),
                       help="train on random H x W windows of the --crop crop (a new position per sample and "
                            "epoch; validation and evaluation keep --crop): cheaper steps at the data's own "
                            "pixel spacing, e.g. 128 512 on KITTI-size frames")
    group.add_argument("-w", "--workers", type=int, default=None,
                       help="data loading worker processes (default: min(4, CPU count))")


def _add_model_options(group) -> None:
    group.add_argument("-l", "--layers", type=int, default=34, choices=(18, 34), help="ResNet encoder depth")
    group.add_argument("--width", type=int, default=None,
                       help="channels of conv1 / the first stage (default: 64, or 32 for input d)")
    group.add_argument("--no-skip", action="store_true", help="no encoder-decoder skip connections")
    group.add_argument("--pairs", type=int, default=5, choices=(1, 2, 3, 4, 5),
                       help="number of encoder-decoder pairs")
    group.add_argument("--maxpool", action="store_true", help="3x3 stride-2 max-pool after conv1")
    group.add_argument("--dropout", type=float, default=0.0, help="Dropout2d after decoder layers")
    group.add_argument("--split", type=int, nargs=2, default=None, metavar=("D", "I"),
                       help="conv1 channels of the depth and image branches (default 16 48 at width 64); "
                            "sets the width to D + I unless --width is given")
    group.add_argument("--activation", default="leaky", choices=sorted(ACTIVATIONS),
                       help="activation outside the residual blocks (leaky = LeakyReLU 0.2, the reference)")
    group.add_argument("--min-depth", type=float, default=0.9,
                       help="tau, metres: evaluation predictions are clipped below at it")
    group.add_argument("--init-depth", type=_init_depth, default=0.0, metavar="METRES|auto",
                       help="depth the untrained network predicts everywhere (its output bias): 0 = the "
                            "reference's init; auto = the median input LiDAR depth of 16 training samples. "
                            "Short runs reach the scene's depth range in a few steps instead of tens")
    group.add_argument("--scaffold", default="none", choices=SCAFFOLDS,
                       help="beyond the paper: refine a classical fill of the input LiDAR (nearest, "
                            "ipbasic or lines, the scan-line fill for sparse LiDARs, or adaptive: IP-Basic for a dense scan, the scan-line fill for "
                            "a sparser one): the fill is a second depth input and the output is fill x exp(r), "
                            "r initialised to 0 (the untrained network outputs the fill); none = the paper. With "
                            "--init-from one fill may replace the checkpoint's")
    group.add_argument("--scaffold-head", default="residual", choices=SCAFFOLD_HEADS,
                       help="with --scaffold: residual = fill x exp(r); select = the network also blends the "
                            "farthest / nearest LiDAR depths of 5, 9, 15 px windows around each pixel (a "
                            "softmax and a gate, zero-initialised: the untrained network still outputs the "
                            "fill), which lets it move object boundaries the fill smears; lines = the same over "
                            "the depths of the two scan lines above and the two below each pixel (for sparse "
                            "LiDARs: the image tells which line's surface a pixel between them belongs to)")
    group.add_argument("--no-head-residual", action="store_true",
                       help="with --scaffold-head select or lines: no log-depth residual, the output is the gated "
                            "blend of the candidate depths alone (may differ from an --init-from checkpoint's)")


def _init_depth(text: str) -> float | str:
    """--init-depth value: "auto" or metres >= 0."""
    if text == "auto":
        return text
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected metres >= 0 or 'auto', got {text!r}") from None
    if not value >= 0 or value == float("inf"):
        raise argparse.ArgumentTypeError(f"expected metres >= 0 or 'auto', got {text!r}")
    return value


def _add_training_options(group) -> None:
    group.add_argument("-m", "--train-mode", default="dense", choices=TRAIN_MODES,
                       help="supervision: dense (semi-dense GT), sparse (input LiDAR), photo "
                            "(photometric + smoothness), sparse+photo (the paper), dense+photo")
    group.add_argument("--epochs", type=int, default=12, help="number of epochs")
    group.add_argument("--start-epoch", type=int, default=None,
                       help="epoch to start at (default 0, or the checkpoint's with --resume)")
    group.add_argument("-b", "--batch-size", type=int, default=None,
                       help="batch size PER PROCESS (under torchrun the effective batch is b x "
                            "processes); default 8 for inputs with an image, 16 for d")
    group.add_argument("--lr", type=float, default=1e-5, help="initial learning rate (Adam)")
    group.add_argument("--weight-decay", type=float, default=0.0, help="Adam weight decay")
    group.add_argument("--lr-decay", default="paper", choices=sorted(LR_DECAYS),
                       help="step schedule: paper = halve every 5 epochs, reference = /10 every 5")
    group.add_argument("--lr-step", type=int, default=None, help="epochs between decays (overrides --lr-decay)")
    group.add_argument("--lr-gamma", type=float, default=None, help="decay factor (overrides --lr-decay)")
    group.add_argument("--ema-decay", type=float, default=0.0, metavar="D",
                       help="validate, save and ship an exponential moving average of the weights with this "
                            "decay per step (e.g. 0.99; 0 = off, the paper): steadier epochs in self-supervised "
                            "runs; --resume keeps training the raw weights")
    group.add_argument("--resume", type=Path, default=None,
                       help="continue from a checkpoint, in its run folder and with its options (options given "
                            "again override them); a mid-epoch checkpoint (Ctrl-C, --save-every-steps) "
                            "continues that epoch with the samples it had not seen")
    group.add_argument("--init-from", type=Path, default=None, metavar="CKPT",
                       help="start a NEW run from a checkpoint's network and weights (fine-tuning; not "
                            "--resume: fresh optimiser, schedule and run folder; the network options come "
                            "from the checkpoint)")
    group.add_argument("--seed", type=int, default=0, help="random seed (process rank is added)")
    group.add_argument("--device", default="auto", choices=("auto", "cpu", "cuda"),
                       help="auto: CUDA when this torch has it and a GPU is visible, else the CPU; cuda: fail in "
                            "one line otherwise (never inherited by --resume)")
    group.add_argument("--cpu", action="store_true", help="the same as --device cpu")
    group.add_argument("--deterministic", action="store_true",
                       help="on CUDA: no cuDNN autotuning and torch's deterministic algorithms where they exist "
                            "(slower; grid_sample's backward, in the photometric loss, has none); the CPU is "
                            "deterministic without it")
    group.add_argument("--sync-bn", action="store_true", help="SyncBatchNorm across processes (torchrun; CUDA only)")
    group.add_argument("--dist-timeout", type=float, default=60.0, metavar="MIN",
                       help="torchrun: minutes a process waits for the others at a collective (rank 0 validates "
                            "alone while they wait: NCCL's default 10 min is short for a large --val full)")
    group.add_argument("--max-nonfinite", type=int, default=10,
                       help="stop after this many consecutive non-finite losses (each is skipped)")


def _add_loss_options(group) -> None:
    group.add_argument("-c", "--criterion", default="l2", choices=("l1", "l2", "berhu", "l1log"),
                       help="depth loss (dense / sparse modes): l2 (the paper), l1, berhu (L1 below 1 m of "
                            "error, L2 beyond: MAE and RMSE both count), or l1log (L1 of the log depths: a "
                            "relative error, so far see-through LiDAR targets do not outweigh the near field)")
    group.add_argument("--w-photo", type=float, default=0.1,
                       help="photometric loss weight (beta1; the paper's 0.1; with --scaffold the quick start "
                            "uses 10: docs/photometric_term.md)")
    group.add_argument("--w-smooth", type=float, default=None,
                       help="smoothness loss weight (beta2; default 0.1, or the --loss-preset's)")
    group.add_argument("--photo-scales", type=int, nargs="+", default=None, metavar="S",
                       help="downsampling factors of the multi-scale photometric loss "
                            "(default: the criterion's, 2 4 8 16 32)")
    group.add_argument("--drop-input-points", type=float, default=None, metavar="F",
                       help="training only: hide a random fraction F of each sample's LiDAR points from the "
                            "network input while the depth loss still scores them, so sparse-depth supervision "
                            "teaches interpolation instead of copying (beyond the paper; default 0 = off, or the "
                            "--loss-preset's)")
    group.add_argument("--thin-beams", type=int, nargs="+", default=None, metavar="K",
                       help="training only, -m sparse / sparse+photo: each sample's input keeps K of the LiDAR's "
                            "scan lines (K drawn per sample from the list, evenly spaced, a random phase) and the "
                            "depth loss scores the points of the scan lines it drops: the network learns to "
                            "complete a K-beam scan from the LiDAR itself, without GT (beyond the paper; beam "
                            "index: the synthetic set's, else from each point's elevation; K = all of the "
                            "sensor's lines hides a random quarter of the points instead)")
    group.add_argument("--drop-input-sampling", default="fixed", choices=("fixed", "uniform"),
                       help="with --drop-input-points F: hide the fraction F of every sample's points (fixed), or "
                            "a fraction drawn per sample uniformly from [0, F) (uniform: the network also learns "
                            "to correct the fill of a nearly whole scan, which is what it gets at test time)")
    group.add_argument("--drop-loss", default="all", choices=("all", "dropped"),
                       help="with --drop-input-points in the sparse modes: the depth loss scores all LiDAR "
                            "points (all) or only the hidden ones (dropped: predict what the input does not "
                            "show, so copying the input earns nothing)")
    group.add_argument("--loss-preset", default="paper", choices=sorted(LOSS_PRESETS),
                       help="self-supervised loss: paper = the paper's (every switch below off), ours = "
                            + " + ".join(f"--{k.replace('_', '-')}" + ("" if v is True else f" {v}")
                                         for k, v in LOSS_PRESETS["ours"].items())
                            + " (docs/loss_study.md); switches given as well are added to the preset")
    group.add_argument("--photo-ssim", action="store_true", help="SSIM + L1 photometric error")
    group.add_argument("--photo-min-reproj", action="store_true",
                       help="per-pixel minimum over nearby frames (monodepth2)")
    group.add_argument("--photo-automask", action="store_true", help="monodepth2 auto-masking")
    group.add_argument("--photo-automask-region", default="all", choices=("all", "lidar-view"),
                       help="where --photo-automask drops pixels: all, or lidar-view (from each sample's first "
                            "LiDAR row down; the rows above, whose fill starts too near, always count)")
    group.add_argument("--photo-min-parallax", type=float, default=0.0, metavar="PX",
                       help="a nearby frame counts at a pixel only where its translation moves that pixel by at "
                            "least PX full-resolution pixels at the predicted depth (0 = off; below that the "
                            "comparison says little about the depth and much about the pose's error)")
    group.add_argument("--photo-region", default="all", choices=("all", "above-lidar"),
                       help="pixels the photometric term scores: all (the paper's: every pixel without a "
                            "depth target) or above-lidar (only the rows above each sample's first LiDAR row, "
                            "the band the LiDAR does not see; inside its view the sparse term alone decides)")
    group.add_argument("--smooth", default=None, choices=("second", "edge1"),
                       help="smoothness term: the paper's second derivative, or an edge-aware first "
                            "derivative of the inverse depth (default: the --loss-preset's; second for paper)")
    group.add_argument("--sparse-outlier-removal", action="store_true",
                       help="drop LiDAR points occluded in the image from the sparse loss")


def _add_speed_options(group) -> None:
    group.add_argument("--amp", nargs="?", const="auto", default=None, choices=("auto", "bf16", "fp16"),
                       help="mixed precision; bare --amp = bf16 on CPU, bf16 (or fp16 + GradScaler "
                            "where bf16 is unsupported) on CUDA")
    group.add_argument("--channels-last", action="store_true", help="channels-last memory format")
    group.add_argument("--compile", action="store_true", help="torch.compile the network")
    group.add_argument("--persistent-workers", action="store_true",
                       help="keep loader workers alive between epochs (always on CUDA)")
    group.add_argument("--pin-memory", action="store_true", help="pinned host memory (always on CUDA; no effect "
                                                                 "on the CPU)")
    group.add_argument("--threads", type=int, default=None,
                       help="CPU threads of torch per process (default: torch's; 1 helps on busy machines)")


def _add_logging_options(group) -> None:
    group.add_argument("-p", "--print-freq", type=int, default=10,
                       help="steps between progress-bar / TensorBoard scalar updates")
    group.add_argument("--save-every-steps", type=int, default=0,
                       help="also save the 'last' checkpoint every N steps (0 = at epoch ends only)")
    group.add_argument("--no-tensorboard", action="store_true", help="no TensorBoard event files")
    group.add_argument("--no-progress", action="store_true", help="no progress bars")
    group.add_argument("--vis-samples", type=int, default=4,
                       help="validation samples shown in the per-epoch comparison image")
    group.add_argument("--vis-max-depth", type=float, default=None,
                       help="depth (m) at the top of the colour scale (default: the data's max)")
    group.add_argument("--colormap", default="turbo", choices=COLORMAPS, help="depth colour map")


def _add_eval_options(group) -> None:
    group.add_argument("--rank-metric", default="rmse", choices=RANK_METRICS,
                       help="validation metric that picks the best checkpoint")
    group.add_argument("-e", "--evaluate", type=Path, default=None, metavar="CKPT",
                       help="evaluate a checkpoint on --val (or --test) and exit")
    group.add_argument("--test", action="store_true",
                       help="with --evaluate: write a KITTI submission for test_depth_completion_anonymous")
    group.add_argument("--save-pred", type=Path, default=None, metavar="DIR",
                       help="with --evaluate: write predictions as uint16 PNGs (metres x 256), named like "
                            "the input image files (KITTI's convention; --val full: DRIVE/CAMERA/FRAME.png)")
    group.add_argument("--final-eval", nargs="?", const="last", default=None, choices=("last", "best"),
                       help="after training: evaluate last.pth (or best.pth: chosen on the very frames it is then "
                            "scored on) with --baselines (metrics JSON/markdown in the run folder)")
    group.add_argument("--baselines", action="store_true",
                       help="with --evaluate: also evaluate the classical fills of the LiDAR (nearest "
                            "neighbour and IP-Basic)")
    group.add_argument("--keep-lidar", action="store_true",
                       help="with --evaluate / --predict: output the LiDAR's own depth at its pixels and the network's "
                            "elsewhere (points seen through a nearer object, > 1.5 m beyond their 7 x 7 window's "
                            "nearest, keep the network's)")
    group.add_argument("--eval-out", type=Path, default=None,
                       help="with --evaluate: folder for metrics JSON/markdown (default: the checkpoint's)")
    group.add_argument("--predict", type=Path, nargs="?", const=SHIPPED_CHECKPOINT, default=None, metavar="CKPT",
                       help="complete your own data (--rgb, --sparse, --intrinsics, --out) and exit; without "
                            "CKPT the shipped checkpoints/synthetic_kitti_scale_d_select.pth (LiDAR only, the "
                            "project's best on real KITTI frames), or no network with --method nearest|ip_basic")
    group.add_argument("--rgb", type=Path, default=None, help="with --predict: image file or folder")
    group.add_argument("--sparse", type=Path, default=None,
                       help="with --predict: sparse depth PNG (uint16, metres x 256), a LiDAR point cloud (KITTI "
                            "Velodyne .bin, or an N x 3 / N x 4 .npy of x, y, z [, reflectance] in metres; needs "
                            "--calib or --lidar-to-camera), or a folder of them")
    group.add_argument("--calib", type=Path, default=None, metavar="DATE_DIR|FILE",
                       help="with --predict and .bin / .npy point clouds: a KITTI raw date folder "
                            "(calib_cam_to_cam.txt + calib_velo_to_cam.txt; --camera picks the camera) or a KITTI "
                            "object-benchmark calibration file (P2, R0_rect, Tr_velo_to_cam)")
    group.add_argument("--lidar-to-camera", type=Path, default=None, metavar="FILE",
                       help="with --predict and .bin / .npy point clouds of any rig: the 4 x 4 (or 3 x 4) "
                            "LiDAR-to-camera transform (16 or 12 numbers); K comes from --intrinsics")
    group.add_argument("--intrinsics", type=Path, default=None,
                       help="with --predict: 9-number K file, folder of them, or KITTI calib_cam_to_cam.txt "
                            "(for the .ply point clouds; without it only the depth PNGs are written)")
    group.add_argument("--camera", default="image_02",
                       help="camera of a calib_cam_to_cam.txt (--intrinsics) or of --calib (image_02 / image_03)")
    group.add_argument("--out", type=Path, default=None, help="with --predict: output folder")
    group.add_argument("--ply", default="binary", choices=("binary", "ascii"), help="point cloud format")
    group.add_argument("--ply-max-depth", type=float, default=None,
                       help="drop points farther than this (m) from the point cloud")
    group.add_argument("--color-bar", action="store_true",
                       help="with --predict: add a colour bar labelled in metres below each <stem>_depth_color.png "
                            "(the per-epoch comparison images always have one)")
    # "network" or one of evaluate.BASELINES (duplicated so that --help needs no torch import)
    group.add_argument("--method", default="network", choices=("network", "nearest", "ip_basic", "scan_lines"),
                       help="with --predict: what completes --sparse: the checkpoint's network, or a classical fill "
                            "of the LiDAR alone (nearest neighbour, IP-Basic, the scan-line fill: the fills of "
                            "--baselines), which takes "
                            "no CKPT and uses --rgb, if given, for the colours only")
    group.add_argument("--zero-above-lidar", action="store_true",
                       help="with --predict: depth 0 (KITTI's 'no depth') in <stem>_depth.png, and no .ply points, "
                            "in the rows above the topmost LiDAR row (extrapolated: 0 in <stem>_valid.png)")


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    """Parse ``argv`` (default sys.argv[1:]) and resolve dependent defaults; exits on bad options."""
    parser = build_parser()
    args = parser.parse_args(_with_config(argv, parser))
    args.config_sha256 = file_sha256(args.config) if args.config is not None else None
    try:
        finalize_args(args)
    except ValueError as exc:
        parser.error(str(exc))
    return args


def option_groups() -> dict[str, set[str]]:
    """{group title ("data", "model / ablation", ...): the dests of its options}, as --help lists them."""
    parser = build_parser()
    return {group.title: {action.dest for action in group._group_actions} for group in parser._action_groups
            if group.title not in ("positional arguments", "options", "optional arguments")}


def _with_config(argv: list[str] | None, parser: argparse.ArgumentParser) -> list[str]:
    """``argv`` (default sys.argv[1:]) with the options of its ``--config`` recipe in front of it (so that
    the command line wins); a bad recipe exits through ``parser.error`` naming the file."""
    argv = sys.argv[1:] if argv is None else list(argv)
    try:
        return expand_config(argv, build_parser())
    except ConfigError as exc:
        parser.error(str(exc))


def explicit_options(argv: list[str] | None = None) -> set[str]:
    """Names (dests) of the options given explicitly on the command line ``argv`` or in its ``--config``
    recipe (both are the user's choice, so both win over a resumed or evaluated checkpoint's options)."""
    parser = build_parser()
    for action in parser._actions:  # argparse has no public API for "was this option given"
        action.default = argparse.SUPPRESS
    explicit = set(vars(parser.parse_args(_with_config(argv, parser))))
    return explicit | {"config_sha256"} if "config" in explicit else explicit


# Options that change how fast or how verbosely a run goes, not what it computes (the poses of a pose cache
# or table are the estimator's own, the loaders' randomness is seeded per sample, not per worker).
SPEED_ONLY = ("threads", "workers", "persistent_workers", "pin_memory", "pose_cache", "projection_cache",
              "no_progress", "print_freq", "no_tensorboard", "dist_timeout")


def result_argv(argv: list[str]) -> list[str]:
    """``argv`` without its ``SPEED_ONLY`` options (and their values): two command lines that agree on it
    train the same run, so a finished one can be reused (``--threads 1`` beside another job)."""
    return split_speed_options(argv)[0]


def same_run(recorded: list[str] | None, argv: list[str]) -> bool:
    """Whether a recorded main.py command line computes what ``argv`` does (they may differ in the
    ``SPEED_ONLY`` options): a finished run of it can stand for this one."""
    return recorded is not None and result_argv(list(recorded)) == result_argv(list(argv))


def split_speed_options(argv: list[str]) -> tuple[list[str], list[str]]:
    """(``argv`` without its ``SPEED_ONLY`` options, those options with their values), each in order."""
    parser = build_parser()
    n_values = {flag: (0 if action.nargs == 0 else 1) for action in parser._actions if action.dest in SPEED_ONLY
                for flag in action.option_strings}
    kept, speed, i = [], [], 0
    while i < len(argv):
        arg = argv[i]
        flag, inline_value = arg.split("=", 1)[0], "=" in arg
        if not arg.startswith("--") and arg[:2] in n_values and len(arg) > 2:  # "-w0": a short flag with its value
            flag, inline_value = arg[:2], True
        if arg.startswith("-") and flag in n_values:
            n_taken = 1 + (0 if inline_value else n_values[flag])
            speed += argv[i:i + n_taken]
            i += n_taken
            continue
        kept.append(arg)
        i += 1
    return kept, speed


# Options a resumed run takes from the command line, never from the checkpoint.
NOT_INHERITED = {"resume", "init_from", "evaluate", "predict", "start_epoch", "test", "save_pred", "baselines",
                 "device", "cpu",  # where a run continues is this machine's business
                 "keep_lidar", "eval_out", "rgb", "sparse", "intrinsics", "out"}


def merge_resumed_args(saved: dict, args: argparse.Namespace, explicit: set[str]) -> argparse.Namespace:
    """Options of a resumed run: the checkpoint's (``saved``, JSON-able) except those in ``explicit``.

    Path-valued options come back as Paths; options unknown to this version are ignored.
    """
    merged = argparse.Namespace(**vars(args))
    path_options = {a.dest for a in build_parser()._actions if a.type is Path}
    if "loss_preset" in explicit:  # a preset given again sets all its switches, as it would in a new run
        explicit = explicit | {name for preset in LOSS_PRESETS.values() for name in preset}
    for name, value in saved.items():
        if name in explicit or name in NOT_INHERITED or not hasattr(merged, name):
            continue
        if name in path_options and value is not None:
            value = Path(value)
        elif isinstance(value, list) and isinstance(getattr(args, name), tuple):
            value = tuple(value)
        setattr(merged, name, value)
    if "lr_decay" in explicit:  # a schedule given again replaces the saved one's step and factor
        for name in ("lr_step", "lr_gamma"):
            if name not in explicit:
                setattr(merged, name, getattr(args, name))
    return merged


def finalize_args(args: argparse.Namespace) -> argparse.Namespace:
    """Resolve defaults that depend on other options; ValueError naming the option when inconsistent."""
    _check_actions(args)
    if args.cpu:
        if args.device == "cuda":
            raise ValueError("--cpu and --device cuda contradict each other: give one")
        args.device = "cpu"
    args.cpu = args.device == "cpu"
    _warn_ignored_options(args)
    apply_loss_preset(args)
    _check_ranges(args)
    check_layout(args)
    if args.train_mode.endswith("photo") and "d" not in args.input:
        raise ValueError(f"--train-mode {args.train_mode} needs sparse depth in the input (PnP poses use "
                         f"it): use --input d, rgbd or gd, not --input {args.input}")
    if args.scaffold != "none" and "d" not in args.input:
        raise ValueError(f"--scaffold {args.scaffold} fills the sparse depth: needs --input d, rgbd or gd, "
                         f"not --input {args.input}")
    if (args.no_head_residual and args.scaffold_head == "residual"
            and not (getattr(args, "init_from", None) or getattr(args, "resume", None))):
        raise ValueError("--no-head-residual drops the residual of the select or lines head: give --scaffold-head "
                         "select or lines")
    if args.scaffold_head != "residual" and args.scaffold == "none":
        raise ValueError(f"--scaffold-head {args.scaffold_head} refines a scaffold: give --scaffold nearest, ipbasic or lines")
    if args.batch_size is None:
        args.batch_size = 16 if args.input == "d" else 8
    step, gamma = LR_DECAYS[args.lr_decay]
    args.lr_step = step if args.lr_step is None else args.lr_step
    args.lr_gamma = gamma if args.lr_gamma is None else args.lr_gamma
    args.activation = ACTIVATIONS[args.activation]
    if args.workers is None:
        args.workers = min(4, os.cpu_count() or 1)
    if args.cache_dir is None:
        args.cache_dir = default_cache_dir()
    return args


def default_val(layout: str) -> str:
    """--val of a layout when not given: the KITTI selection, or the held-out frames of raw / folder data."""
    return "select" if layout == "kitti" else "full"


def check_layout(args: argparse.Namespace) -> None:
    """Resolve --val for --data-layout and reject what the layout cannot do (ValueError naming the option).

    Also called by main.py after an evaluated checkpoint's data options were taken over.
    """
    if args.val is None:
        args.val = default_val(args.data_layout)
    if args.data_layout == "kitti":
        return
    layout = f"--data-layout {args.data_layout}"
    if args.val == "select":
        raise ValueError(f"--val select (depth_selection/val_selection_cropped) exists only in the official KITTI "
                         f"layout; {layout} validates on the held-out frames (--val full)")
    if args.test:
        raise ValueError(f"--test (test_depth_completion_anonymous) exists only in --data-layout kitti, not {layout}")
    if args.raw_folder is not None:
        raise ValueError(f"--raw-folder is for --data-layout kitti; with {layout} the raw data is --data-folder")
    if args.drives is not None and args.data_layout != "kitti_raw":
        raise ValueError(f"--drives selects KITTI raw drives: needs --data-layout kitti_raw, not {layout}")
    if args.evaluate is None and args.predict is None and args.train_mode.startswith("dense"):
        raise ValueError(f"--train-mode {args.train_mode} needs semi-dense ground truth, which {layout} does not "
                         "have: use sparse, photo or sparse+photo (or --data-layout kitti)")
    for name in ("val_fraction", "holdout_fraction"):
        value = getattr(args, name)
        if not 0.0 < value < 1.0:
            raise ValueError(f"--{name.replace('_', '-')} must be in (0, 1) with {layout} (validation needs "
                             f"held-out frames and points), got {value}")


PHOTO_SWITCHES = ("photo_ssim", "photo_min_reproj", "photo_automask")
PHOTO_VALUE_DEFAULTS = {"photo_region": "all", "photo_min_parallax": 0.0, "photo_automask_region": "all"}


def _warn_ignored_options(args: argparse.Namespace) -> None:
    """Name in a warning the loss options the train mode has no term for (before --loss-preset fills in its
    own switches, which are not the user's)."""
    if args.w_smooth is not None and not args.train_mode.endswith("photo") and args.evaluate is None \
            and args.predict is None:
        warnings.warn(f"--w-smooth {args.w_smooth:g} has no effect with --train-mode {args.train_mode}: only the "
                      "photometric modes (photo, sparse+photo, dense+photo) have a smoothness term", stacklevel=4)
    training = args.evaluate is None and args.predict is None and args.resume is None  # a resumed run's mode is
    # the checkpoint's, unknown here
    if training and not args.train_mode.endswith("photo"):
        unused = [name for name in PHOTO_SWITCHES if getattr(args, name)]
        unused += [name for name, default in PHOTO_VALUE_DEFAULTS.items() if getattr(args, name) != default]
        if unused:
            warnings.warn(f"{', '.join('--' + name.replace('_', '-') for name in unused)} has no effect with "
                          f"--train-mode {args.train_mode}: only the photometric modes (photo, sparse+photo, "
                          "dense+photo) have a photometric term", stacklevel=4)
    if training and args.sparse_outlier_removal and args.train_mode not in ("sparse", "sparse+photo"):
        warnings.warn(f"--sparse-outlier-removal has no effect with --train-mode {args.train_mode}: it cleans the "
                      "LiDAR target of the sparse modes (sparse, sparse+photo)", stacklevel=4)


def apply_loss_preset(args: argparse.Namespace) -> None:
    """Turn on the switches of --loss-preset (switches given individually stay on); resolve --smooth,
    --w-smooth and --drop-input-points (an explicit value wins over the preset's)."""
    preset = LOSS_PRESETS[args.loss_preset]
    for name, value in preset.items():
        if isinstance(value, bool):
            setattr(args, name, getattr(args, name) or value)
    for name, default in PRESET_VALUE_DEFAULTS.items():
        if getattr(args, name) is None:
            setattr(args, name, preset.get(name, default))


def _check_actions(args: argparse.Namespace) -> None:
    if args.evaluate is not None and args.predict is not None:
        raise ValueError("--evaluate and --predict cannot be combined")
    if args.test and args.evaluate is None:
        raise ValueError("--test needs --evaluate CKPT")
    for name in ("save_pred", "eval_out"):
        if getattr(args, name) is not None and args.evaluate is None:
            raise ValueError(f"--{name.replace('_', '-')} needs --evaluate CKPT")
    if args.baselines and args.evaluate is None:
        raise ValueError("--baselines needs --evaluate CKPT")
    if args.test and args.baselines:
        raise ValueError("--baselines scores the classical fills against the GT, which --test (KITTI's anonymous "
                         "test set) does not have: omit one")
    if args.test and args.max_val_samples is not None:
        raise ValueError("--max-val-samples would leave frames out of the --test submission (KITTI needs all "
                         "of them): omit it")
    if args.predict is None and args.ply_max_depth is not None:
        raise ValueError("--ply-max-depth is only used with --predict")
    if args.keep_lidar and args.evaluate is None and args.predict is None:
        raise ValueError("--keep-lidar needs --evaluate CKPT or --predict [CKPT]")
    if args.predict is not None and args.out is None:
        raise ValueError("--predict needs --out DIR")
    if args.predict is None:
        for name in ("rgb", "sparse", "intrinsics", "out", "calib", "lidar_to_camera"):
            if getattr(args, name) is not None:
                raise ValueError(f"--{name.replace('_', '-')} is only used with --predict")
        if args.color_bar:
            raise ValueError("--color-bar is only used with --predict")
        if args.zero_above_lidar:
            raise ValueError("--zero-above-lidar is only used with --predict")
        if args.method != "network":
            raise ValueError(f"--method {args.method} is only used with --predict")
    elif args.method != "network" and args.predict is not SHIPPED_CHECKPOINT:  # the const of a bare --predict
        raise ValueError(f"--method {args.method} fills the LiDAR without a network: give --predict without "
                         f"CKPT (got {args.predict}), or omit --method to run that checkpoint")
    if args.split is not None and args.input not in ("rgbd", "gd"):
        raise ValueError(f"--split sets the depth/image branches of conv1: needs --input rgbd or gd, "
                         f"not {args.input}")


def _check_ranges(args: argparse.Namespace) -> None:
    """Every numeric option finite and in its range (before any data work): ValueError naming the option."""
    for name, value in vars(args).items():  # nan / inf parse as floats
        if isinstance(value, float) and not math.isfinite(value):
            raise ValueError(f"--{name.replace('_', '-')} must be a finite number, got {value}")
    positive = {"epochs": args.epochs, "print_freq": args.print_freq, "near_window": args.near_window,
                "max_nonfinite": args.max_nonfinite, "dist_timeout": args.dist_timeout}
    for name in ("batch_size", "max_train_samples", "max_val_samples", "width", "lr_step", "threads"):
        if getattr(args, name) is not None:
            positive[name] = getattr(args, name)
    for name, value in positive.items():
        if value < 1:
            raise ValueError(f"--{name.replace('_', '-')} must be >= 1, got {value}")
    non_negative = {"lr": args.lr, "weight_decay": args.weight_decay, "w_photo": args.w_photo,
                    "w_smooth": args.w_smooth, "jitter": args.jitter, "save_every_steps": args.save_every_steps,
                    "vis_samples": args.vis_samples, "static_translation": args.static_translation,
                    "static_parallax": args.static_parallax}
    if args.workers is not None:
        non_negative["workers"] = args.workers
    if args.start_epoch is not None:
        non_negative["start_epoch"] = args.start_epoch
    for name, value in non_negative.items():
        if value < 0:
            raise ValueError(f"--{name.replace('_', '-')} must be >= 0, got {value}")
    if not 0.0 <= args.ema_decay < 1.0:
        raise ValueError(f"--ema-decay must be in [0, 1) (0 = off), got {args.ema_decay}")
    if not 0.0 <= args.drop_input_points < 1.0:
        raise ValueError(f"--drop-input-points must be in [0, 1), got {args.drop_input_points}")
    if args.resume is None:  # a resumed run's mode and hidden share are the checkpoint's, unknown here
        if args.drop_loss != "all" and args.train_mode not in ("sparse", "sparse+photo"):
            raise ValueError(f"--drop-loss {args.drop_loss} scores hidden LiDAR points: it needs -m sparse or "
                             f"sparse+photo, not -m {args.train_mode}")
        if args.drop_loss != "all" and args.drop_input_points == 0:
            raise ValueError(f"--drop-loss {args.drop_loss} scores the points hidden by --drop-input-points, and "
                             "none are hidden: give --drop-input-points F > 0")
        if args.drop_input_sampling != "fixed" and args.drop_input_points == 0:
            raise ValueError(f"--drop-input-sampling {args.drop_input_sampling} needs --drop-input-points F > 0")
        if args.thin_beams and args.train_mode not in ("sparse", "sparse+photo"):
            raise ValueError(f"--thin-beams scores the scan lines it drops: it needs -m sparse or sparse+photo, "
                             f"not -m {args.train_mode}")
        if args.thin_beams and args.drop_input_points > 0:
            raise ValueError("--thin-beams and --drop-input-points both choose the hidden LiDAR points: give one")
    if args.thin_beams and min(args.thin_beams) < 1:
        raise ValueError(f"--thin-beams counts must be >= 1, got {' '.join(map(str, args.thin_beams))}")
    if not args.photo_min_parallax >= 0:
        raise ValueError(f"--photo-min-parallax must be >= 0 pixels, got {args.photo_min_parallax}")
    if args.photo_automask_region != "all" and not args.photo_automask:
        raise ValueError(f"--photo-automask-region {args.photo_automask_region} needs --photo-automask")
    if args.sparsify is not None and not SPARSIFY_SPEC.match(args.sparsify):
        raise ValueError(f"--sparsify {args.sparsify!r}: expected beams:K, uniform:N or uniform_match_beams:K "
                         "(counts >= 1)")
    if args.crop is not None and min(args.crop) < 1 and list(args.crop) != [0, 0]:
        raise ValueError(f"--crop sizes must be >= 1 (or 0 0 for the default crop), got {args.crop}")
    if args.train_crop is not None and min(args.train_crop) < 1:
        raise ValueError(f"--train-crop sizes must be >= 1, got {args.train_crop}")
    if args.split is not None and min(args.split) < 1:
        raise ValueError(f"--split channels must be >= 1, got {args.split}")
    if args.photo_scales is not None and min(args.photo_scales) < 1:
        raise ValueError(f"--photo-scales must be >= 1, got {args.photo_scales}")
    if args.seed < 0:
        raise ValueError(f"--seed must be >= 0, got {args.seed}")
    if args.min_depth < 0:
        raise ValueError(f"--min-depth must be >= 0 (metres), got {args.min_depth}")
    for name in ("jitter", "dropout"):
        if not 0.0 <= getattr(args, name) < 1.0:
            raise ValueError(f"--{name.replace('_', '-')} must be in [0, 1), got {getattr(args, name)}")
    for name in ("val_fraction", "holdout_fraction"):  # check_layout narrows them to (0, 1) where they are used
        if not 0.0 <= getattr(args, name) <= 1.0:
            raise ValueError(f"--{name.replace('_', '-')} must be in (0, 1), got {getattr(args, name)}")
    for name in ("lr_gamma", "vis_max_depth", "ply_max_depth"):
        if getattr(args, name) is not None and not getattr(args, name) > 0:
            raise ValueError(f"--{name.replace('_', '-')} must be > 0, got {getattr(args, name)}")
