"""main.py on GT-free data: --data-layout kitti_raw / folder train self-supervised and validate on
held-out LiDAR points; option checks of the layouts and of --loss-preset.

Data: a raw-layout miniature of the synthetic KITTI set (2 drives x 14 frames at 64 x 224 with raw
Velodyne .bin scans), generated once per session; a generic folder exported from it; and the three
real KITTI raw frames of ../shared/realdata/udacity_sfnd_kitti (skipped when absent).
Networks are ResNet-18 at width 16, one torch thread, no loader workers.
"""
from __future__ import annotations

import csv
import json
from pathlib import Path

import pytest
import torch

import helper
import main
import wiring
import options
from tests.conftest import realdata

MINI_RAW = dict(n_drives=2, n_frames=14, height=64, width=224, velodyne_bin=True, workers=1)
DRIVE = "2011_09_26_drive_0001_sync"


@pytest.fixture(scope="session")
def raw_root(tmp_path_factory) -> Path:
    """Synthetic set with velodyne_points/*.bin; its ``kitti_raw/`` is a KITTI raw tree."""
    from synthetic import SyntheticConfig, ensure_synthetic_dataset
    return ensure_synthetic_dataset(tmp_path_factory.getbasetemp() / "s2d_raw_cache", SyntheticConfig(**MINI_RAW))


pytestmark = pytest.mark.usefixtures("one_thread")


def cpu_args(data_folder: Path, result_dir: Path, *extra: str) -> list[str]:
    return ["--data-folder", str(data_folder), "--result-dir", str(result_dir), "-l", "18", "--width", "16",
            "-w", "0", "--no-progress", "--no-tensorboard", "--threads", "1", "--cpu", "--lr", "1e-3", *extra]


def read_csv(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as handle:
        return list(csv.DictReader(handle))


def only_run_dir(result_dir: Path) -> Path:
    runs = [p for p in result_dir.iterdir() if p.is_dir() and (p / "args.json").is_file()]
    assert len(runs) == 1, runs
    return runs[0]


def assert_heldout_validation(run_dir: Path) -> dict[str, str]:
    """val.csv / best.txt / checkpoint say the val GT is held-out LiDAR and hold a finite RMSE (mm)."""
    val = read_csv(run_dir / "val.csv")
    assert val and all(row["gt_kind"] == "heldout_lidar" for row in val)
    rmse = float(val[-1]["rmse"])
    assert 0 < rmse < 1e6 and int(float(val[-1]["n_images"])) >= 1
    assert "gt_kind=heldout_lidar" in (run_dir / "best.txt").read_text().splitlines()
    assert helper.load_checkpoint(run_dir / "last.pth")["gt_kind"] == "heldout_lidar"
    return val[-1]


# ============================================================================ kitti_raw (synthetic miniature)

def test_raw_drives_train_sparse_photo_and_validate_on_heldout_points(raw_root, tmp_path, capsys):
    result_dir = tmp_path / "runs"
    argv = cpu_args(raw_root, result_dir, "--data-layout", "kitti_raw", "-m", "sparse+photo", "--epochs", "1",
                    "-b", "4", "--max-train-samples", "8", "--static-translation", "0.5")
    assert main.main(argv) == 0
    out = capsys.readouterr().out
    assert "held-out LiDAR (10 %)" in out and "layout kitti_raw" in out
    run_dir = only_run_dir(result_dir)
    assert_heldout_validation(run_dir)
    # the scans were projected once, into DATA/velodyne_projected (writable data folder)
    assert list((raw_root / "velodyne_projected").rglob("*.png"))
    train = read_csv(run_dir / "train.csv")[-1]
    n_static, n_pairs = int(train["static_pairs"]), int(train["n_pairs"])
    assert n_pairs == 8 and 0 <= n_static <= n_pairs
    # the synthetic car drives ~1 m per frame: with a 0.5 m threshold no pair is static ...
    assert n_static == 0
    # ... and the photometric term was active (PnP succeeded on these small frames)
    assert float(train["photo"]) > 0
    config = json.loads((run_dir / "config.json").read_text())
    assert config["val_loader"]["holdout_fraction"] == 0.1 and config["val_loader"]["require_gt"] is True

    # --evaluate takes the layout (and held-out split) over from the checkpoint
    assert main.main(["--evaluate", str(run_dir / "best.pth"), "--cpu", "-w", "0", "--no-progress",
                      "--baselines"]) == 0
    out = capsys.readouterr().out
    assert "model (held-out LiDAR (10 %))" in out and "nearest (held-out LiDAR (10 %))" in out
    assert "model (held-out LiDAR in view)" in out and "ip_basic (held-out LiDAR seen through)" in out
    record = json.loads((run_dir / "eval_best_val.json").read_text())
    assert record["data_layout"] == "kitti_raw" and record["gt_kind"] == "heldout_lidar"
    in_view, through = record["results"]["model"]["in_view"], record["results"]["model"]["see_through"]
    assert in_view["n_pixels"] + through["n_pixels"] == record["results"]["model"]["gt"]["n_pixels"]
    assert record["n_samples"] == 4  # last ceil(0.1 * 14) = 2 frames of each of the 2 drives


def test_static_threshold_marks_every_pair_static(raw_root, tmp_path):
    """A threshold above the ~1 m inter-frame motion makes every PnP-successful pair static."""
    result_dir = tmp_path / "runs"
    argv = cpu_args(raw_root, result_dir, "--data-layout", "kitti_raw", "-m", "sparse+photo", "--epochs", "1",
                    "-b", "4", "--max-train-samples", "4", "--static-translation", "100", "--drives", "*0001_sync",
                    "--photo-min-reproj")
    assert main.main(argv) == 0
    train = read_csv(only_run_dir(result_dir) / "train.csv")[-1]
    assert int(train["n_pairs"]) == 8  # two nearby frames per sample with --photo-min-reproj
    assert int(train["static_pairs"]) >= 6  # all but (rare) PnP failures
    assert float(train["photo"]) == 0  # static pairs carry no photometric loss


# ============================================================================ generic folder

def test_generic_folder_trains_and_validates_on_heldout_points(raw_root, tmp_path):
    from dataloaders.raw_loader import export_generic_folder_from_synthetic
    folder = tmp_path / "rig"
    info = export_generic_folder_from_synthetic(raw_root, DRIVE, folder, sparse_format="npz")
    assert info["n_frames"] == 14 and info["source"] == "velodyne_bin"
    result_dir = tmp_path / "runs"
    argv = cpu_args(folder, result_dir, "--data-layout", "folder", "-m", "sparse+photo", "--epochs", "1",
                    "-b", "4", "--max-train-samples", "4", "--val-fraction", "0.2", "--holdout-fraction", "0.3")
    assert main.main(argv) == 0
    run_dir = only_run_dir(result_dir)
    assert_heldout_validation(run_dir)
    assert int(read_csv(run_dir / "train.csv")[-1]["n_pairs"]) == 4
    assert (folder / "pose_cache").is_dir()  # PnP poses persist next to the data


# ============================================================================ real KITTI raw frames

def real_raw_tree(tmp_path: Path, n_frames: int = 3) -> Path:
    """A raw tree of the first ``n_frames`` Udacity frames (date folder 2011_09_26, unnamed drive) with symlinks."""
    frames = realdata("udacity_sfnd_kitti") / "2011_09_26"
    calib = realdata("packnet_kitti_tiny") / "2011_09_26"
    date_dir = tmp_path / "raw" / "2011_09_26"
    drive_dir = date_dir / "2011_09_26_drive_0000_sync"
    drive_dir.mkdir(parents=True)
    for name in ("calib_cam_to_cam.txt", "calib_velo_to_cam.txt"):
        (date_dir / name).symlink_to(calib / name)
    for name in ("image_02", "velodyne_points"):
        (drive_dir / name / "data").mkdir(parents=True)
        for path in sorted((frames / name / "data").iterdir())[:n_frames]:
            (drive_dir / name / "data" / path.name).symlink_to(path)
    return tmp_path / "raw"


def test_real_kitti_raw_frames_train_one_step(tmp_path, capsys):
    raw = real_raw_tree(tmp_path)
    result_dir = tmp_path / "runs"
    argv = cpu_args(raw, result_dir, "--data-layout", "kitti_raw", "-m", "sparse+photo", "--epochs", "1",
                    "-b", "2", "--cameras", "image_02", "--near-window", "1", "--vis-samples", "0",
                    "--crop", "160", "608",  # bottom-centred crop of the 375 x 1242 frames: a cheap step
                    "--no-val-guard")  # 3 frames 0.25 m apart: both training frames are near-duplicates of the val frame
    assert main.main(argv) == 0
    run_dir = only_run_dir(result_dir)
    train = read_csv(run_dir / "train.csv")[-1]
    assert int(train["n_steps"]) == 1 and int(train["n_pairs"]) == 2  # frames 0, 1 train; frame 2 is val
    val = assert_heldout_validation(run_dir)
    assert int(float(val["n_images"])) == 1
    # the tree is writable: the projected scans land in DATA/velodyne_projected
    assert len(list((raw / "velodyne_projected").rglob("*.png"))) == 3
    assert "held-out LiDAR (10 %)" in capsys.readouterr().out


# ============================================================================ option checks

@pytest.mark.parametrize("extra, message", [
    (["-m", "dense"], "needs semi-dense ground truth"),
    (["-m", "dense+photo"], "needs semi-dense ground truth"),
    (["-m", "sparse", "--val", "select"], "--val select"),
    (["-m", "sparse", "--holdout-fraction", "0"], "--holdout-fraction must be in (0, 1)"),
    (["-m", "sparse", "--val-fraction", "1"], "--val-fraction must be in (0, 1)"),
    (["-m", "sparse", "--raw-folder", "x"], "--raw-folder is for --data-layout kitti"),
    (["-m", "sparse", "--static-translation", "-1"], "--static-translation must be >= 0"),
])
def test_layout_options_reject_what_raw_data_cannot_do(extra, message, capsys):
    with pytest.raises(SystemExit) as exit_info:
        options.parse_args(["--data-layout", "kitti_raw", *extra])
    assert exit_info.value.code == 2
    assert message in capsys.readouterr().err


def test_drives_need_the_raw_layout_and_test_needs_kitti(capsys):
    with pytest.raises(SystemExit):
        options.parse_args(["--data-layout", "folder", "-m", "sparse", "--drives", "x"])
    assert "--drives selects KITTI raw drives" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        options.parse_args(["--data-layout", "folder", "--evaluate", "x.pth", "--test"])
    assert "--test" in capsys.readouterr().err


def test_val_defaults_per_layout():
    assert options.parse_args([]).val == "select"
    assert options.parse_args(["--data-layout", "kitti_raw", "-m", "sparse"]).val == "full"
    assert options.parse_args(["--data-layout", "kitti", "--val", "full"]).val == "full"


def test_raw_layout_needs_a_data_folder(tmp_path, capsys):
    argv = ["--data-layout", "kitti_raw", "-m", "sparse", "--result-dir", str(tmp_path), "--cpu", "-w", "0"]
    assert main.main(argv) == 2
    assert "--data-layout kitti_raw needs --data-folder" in capsys.readouterr().err


def test_missing_drive_is_named(raw_root, tmp_path, capsys):
    argv = cpu_args(raw_root, tmp_path, "--data-layout", "kitti_raw", "-m", "sparse", "--drives", "nope_*")
    assert main.main(argv) == 2
    err = capsys.readouterr().err
    assert "'nope_*'" in err and DRIVE in err


def test_loss_presets():
    paper = options.parse_args(["-m", "sparse+photo"])
    assert (paper.photo_ssim, paper.photo_min_reproj, paper.photo_automask, paper.smooth,
            paper.sparse_outlier_removal) == (False, False, False, "second", False)
    ours = options.parse_args(["-m", "sparse+photo", "--loss-preset", "ours"])
    for name, value in options.LOSS_PRESETS["ours"].items():
        assert getattr(ours, name) == value
    assert options.LOSS_PRESETS["ours"], "the 'ours' preset must switch something on"
    # an explicit switch is added to the preset; an explicit --smooth wins over it
    mixed = options.parse_args(["--loss-preset", "ours", "--sparse-outlier-removal", "--smooth", "second"])
    assert mixed.sparse_outlier_removal and mixed.smooth == "second"
    criterion = wiring.build_criterion(ours)
    assert criterion.photometric.use_ssim == ours.photo_ssim and criterion.smooth_kind == ours.smooth
