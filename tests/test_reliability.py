"""Reliability faults of issue 12: no silent wrong result, no lost epoch, no corrupt run.

Each test reproduces one fault the way a user meets it (tiny synthetic set, ResNet-18 width 8, batch 1,
4 training steps per epoch, CPU) and checks the behaviour docs/training.md ("What survives what") promises.
"""
from __future__ import annotations

import contextlib
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import time
import warnings
import zipfile
from pathlib import Path

import numpy as np
import pytest
import torch
from torch.utils.data import default_collate

import helper
import main
import options
import visualize
import wiring
from dataloaders.depth_io import read_rgb, write_depth_png, write_rgb
from dataloaders.kitti_loader import KittiDepth, LoaderConfig
from dataloaders.pose_estimator import PoseCache, PoseResult
from model import DepthCompletionNet
from synthetic import SyntheticConfig, ensure_synthetic_dataset
from synthetic.writer import remove_stale_temp_folders
from tests.test_main import TINY_SYNTHETIC, tiny_args, tiny_dataset_root
from trainer import NonFiniteWeightsError, Trainer

REPO_ROOT = Path(__file__).resolve().parents[1]
CPU = helper.DistContext(rank=0, world_size=1, local_rank=0, device=torch.device("cpu"))
STEPS_PER_EPOCH = 4  # 4 training frames, batch 1
ROW_KEYS = ("epoch", "step", "lr", "n_steps", "total", "depth", "rmse", "mae")  # train.csv, not timings

pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="session")
def tiny_root(tmp_path_factory):
    return tiny_dataset_root(tmp_path_factory)


def train_argv(root: Path, results: Path, *extra: str) -> list[str]:
    """A deterministic tiny run (no flips, no jitter: a resumed run repeats the uninterrupted one)."""
    return tiny_args(root, results, "-m", "dense", "-i", "d", "--width", "8", "-b", "1", "--lr", "1e-3",
                     "--max-val-samples", "1", "--no-tensorboard", "--run-name", "run", "--no-hflip",
                     "--jitter", "0", "--epochs", "1", *extra)


@pytest.fixture(scope="module")
def clean_run(tiny_root, tmp_path_factory) -> Path:
    """One uninterrupted epoch: the reference the other runs are compared with (copy it before changing)."""
    results = tmp_path_factory.mktemp("clean")
    assert main.main(train_argv(tiny_root, results)) == 0
    return results / "run"


def copy_run(run: Path, tmp_path: Path) -> Path:
    target = tmp_path / "results" / "run"
    shutil.copytree(run, target)
    return target


def copy_dataset(root: Path, tmp_path: Path) -> Path:
    target = tmp_path / "data"
    shutil.copytree(root, target)
    return target


def rows(path: Path) -> list[dict[str, str]]:
    return helper.CsvLog(path).read()


def row_values(row: dict[str, str]) -> dict[str, float]:
    return {key: float(row[key]) for key in ROW_KEYS}


def error_line(capsys) -> str:
    """stderr of a main.main call: exactly one "main.py: error:" line, no traceback."""
    err = capsys.readouterr().err
    assert "Traceback" not in err, err
    lines = [line for line in err.splitlines() if line.startswith("main.py: error:")]
    assert len(lines) == 1, err
    return lines[0]


def run_main(argv: list[str]) -> int:
    """main.main's exit code, also for the option errors argparse exits with."""
    try:
        return main.main(argv)
    except SystemExit as exc:
        return exc.code


def truncate(path: Path) -> bytes:
    """Cut ``path`` to half its size (a copy cut short); returns the original bytes."""
    data = path.read_bytes()
    path.write_bytes(data[:len(data) // 2])
    return data


def stopped_after_one_step(argv: list[str]) -> Path:
    """A run stopped the way Ctrl-C stops it (``GracefulInterrupt.requested``) after its first step,
    with the mid-epoch last.pth that writes; returns the run folder."""
    trainer = Trainer(options.parse_args(argv), CPU)
    trainer.stop = helper.GracefulInterrupt()
    trainer.stop.requested = True  # what the SIGINT handler sets
    trainer.run_epoch()
    assert trainer.stop_now and trainer.batch_in_epoch == 1
    trainer.save_last()
    trainer.run_lock.release()
    return trainer.run_dir


# ============================================================================ 1. options given again on --resume

def test_resume_applies_lr_given_again(clean_run, tiny_root, tmp_path):
    run = copy_run(clean_run, tmp_path)
    before = helper.load_checkpoint(run / "last.pth")
    argv = train_argv(tiny_root, run.parent, "--resume", str(run / "last.pth"), "--epochs", "2", "--lr", "0")
    assert main.main(argv) == 0
    after = helper.load_checkpoint(run / "last.pth")
    for name, value in before["model"].items():  # lr 0: Adam leaves every weight where it was
        if name.endswith(("weight", "bias")) and "bn" not in name:
            assert torch.equal(after["model"][name], value), name
    assert [group["lr"] for group in after["optimizer"]["param_groups"]] == [0.0]
    assert float(rows(run / "train.csv")[1]["lr"]) == 0.0
    assert json.loads((run / "args.json").read_text())["lr"] == 0.0


def test_resume_applies_schedule_and_weight_decay_given_again(clean_run, tiny_root, tmp_path):
    run = copy_run(clean_run, tmp_path)
    argv = train_argv(tiny_root, run.parent, "--resume", str(run / "last.pth"), "--epochs", "2", "--lr", "1e-2",
                      "--lr-step", "1", "--lr-gamma", "0.25", "--weight-decay", "0.5")
    assert main.main(argv) == 0
    assert float(rows(run / "train.csv")[1]["lr"]) == pytest.approx(1e-2 * 0.25)  # epoch 1: one decay
    state = helper.load_checkpoint(run / "last.pth")
    group = state["optimizer"]["param_groups"][0]
    assert group["weight_decay"] == 0.5 and group["lr"] == pytest.approx(1e-2 * 0.25 ** 2)
    assert (state["scheduler"]["step_size"], state["scheduler"]["gamma"]) == (1, 0.25)


# ============================================================================ 2, 3. a bad file, a stop mid-epoch

def test_bad_validation_file_keeps_the_trained_epoch(clean_run, tiny_root, tmp_path, capsys):
    """Validation fails after the epoch trained (as a kill during validation would stop it): the epoch's
    training is in last.pth, and resuming rebuilds its train.csv row exactly (not blank)."""
    data = copy_dataset(tiny_root, tmp_path)
    selection = sorted((data / "depth_selection/val_selection_cropped/velodyne_raw").glob("*.png"))
    originals = {path: truncate(path) for path in selection}
    results = tmp_path / "results"
    assert main.main(train_argv(data, results, "--save-every-steps", str(STEPS_PER_EPOCH))) == 2
    line = error_line(capsys)
    assert "validation sample" in line and ".png" in line and "--resume" in line
    run = results / "run"
    state = helper.load_checkpoint(run / "last.pth")
    assert (state["next_epoch"], state["next_batch"], state["step"]) == (0, STEPS_PER_EPOCH, STEPS_PER_EPOCH)
    for path, content in originals.items():
        path.write_bytes(content)
    assert main.main(train_argv(data, results, "--resume", str(run / "last.pth"))) == 0
    (row,) = rows(run / "train.csv")
    assert row_values(row) == row_values(rows(clean_run / "train.csv")[0])
    assert [r["epoch"] for r in rows(run / "val.csv")] == ["0"]


@pytest.mark.parametrize("workers", ["0", "1"])  # 1: the error comes from a DataLoader worker process
def test_bad_training_file_saves_where_it_stopped(workers, clean_run, tiny_root, tmp_path, capsys):
    data = copy_dataset(tiny_root, tmp_path)
    results = tmp_path / "results"
    argv = train_argv(data, results, "-w", workers)
    train_set = wiring.build_dataset(options.parse_args(argv), "train", "d", data)
    sampler = helper.ResumableSampler(train_set, num_replicas=1, rank=0, seed=0)
    sampler.set_epoch(0)
    third = train_set.samples[[index for _, index in sampler][2]].sparse_path  # read by step 3
    original = truncate(Path(third))
    assert main.main(argv) == 2
    line = error_line(capsys)
    assert "training sample" in line and Path(third).name in line and "--resume" in line
    state = helper.load_checkpoint(results / "run" / "last.pth")
    assert (state["next_epoch"], state["next_batch"], state["step"]) == (0, 2, 2)
    Path(third).write_bytes(original)
    assert main.main(train_argv(data, results, "--resume", str(results / "run" / "last.pth"))) == 0
    (row,) = rows(results / "run" / "train.csv")
    assert row_values(row) == row_values(rows(clean_run / "train.csv")[0])  # means over all 4 steps


def test_mid_epoch_resume_logs_the_whole_epoch(clean_run, tiny_root, tmp_path):
    results = tmp_path / "results"
    run = stopped_after_one_step(train_argv(tiny_root, results))
    assert main.main(train_argv(tiny_root, results, "--resume", str(run / "last.pth"))) == 0
    (row,) = rows(run / "train.csv")
    assert row_values(row) == row_values(rows(clean_run / "train.csv")[0])


# ============================================================================ 4. concurrent runs

def test_second_process_on_a_run_folder_is_refused(clean_run, tiny_root, tmp_path, capsys):
    run = copy_run(clean_run, tmp_path)
    hold = "import helper, sys, time\nlock = helper.RunLock(sys.argv[1])\nprint('locked', flush=True)\ntime.sleep(120)"
    holder = subprocess.Popen([sys.executable, "-c", hold, str(run)], cwd=REPO_ROOT, stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "locked"
        logs = {name: (run / name).read_bytes() for name in ("train.csv", "val.csv", "args.json", "last.pth")}
        argv = train_argv(tiny_root, run.parent, "--resume", str(run / "last.pth"), "--epochs", "2")
        assert main.main(argv) == 2
        line = error_line(capsys)
        assert f"process {holder.pid}" in line and str(run) in line
        assert {name: (run / name).read_bytes() for name in logs} == logs
    finally:
        holder.kill()
        holder.wait(timeout=30)
    helper.RunLock(run).release()  # the kernel dropped the killed holder's lock: never stale


def test_a_training_run_holds_its_folder(tiny_root, tmp_path):
    trainer = Trainer(options.parse_args(train_argv(tiny_root, tmp_path / "results")), CPU)
    try:
        with pytest.raises(helper.RunFolderBusy, match=f"process {os.getpid()}"):
            helper.RunLock(trainer.run_dir)
    finally:
        trainer.run_lock.release()


def test_forked_worker_does_not_keep_the_lock(tmp_path):
    """A DataLoader worker (a forked child) outliving its trainer must not keep the run folder locked."""
    import multiprocessing
    context = multiprocessing.get_context("fork")
    lock, started = helper.RunLock(tmp_path), context.Event()

    def work():  # runs once the child is set up, as a worker's loop does
        started.set()
        time.sleep(60)

    worker = context.Process(target=work)
    worker.start()
    try:
        assert started.wait(timeout=30)
        lock.release()
        helper.RunLock(tmp_path).release()  # free although the child is still alive
    finally:
        worker.kill()
        worker.join(timeout=30)


def test_image_temp_files_are_unique(tmp_path):
    """A concurrent writer's temporary file (the old fixed name) is not touched by another write."""
    target = tmp_path / "images" / "epoch_004.png"
    target.parent.mkdir()
    other = target.with_name("epoch_004.tmp.png")
    other.write_bytes(b"another process's image, half written")
    image = np.arange(4 * 6 * 3, dtype=np.uint8).reshape(4, 6, 3)
    visualize.save_image(target, image)
    assert other.read_bytes() == b"another process's image, half written"
    assert np.array_equal(read_rgb(target), image)
    assert sorted(p.name for p in target.parent.iterdir()) == ["epoch_004.png", "epoch_004.tmp.png"]


# ============================================================================ 5, 6. damaged checkpoints

def flip_inside_largest_tensor(path: Path, n_bytes: int = 4096) -> None:
    with zipfile.ZipFile(path) as archive:
        info = max(archive.infolist(), key=lambda i: i.file_size)
    with open(path, "r+b") as handle:
        handle.seek(info.header_offset + 26)
        name_len, extra_len = np.frombuffer(handle.read(4), dtype="<u2")
        start = info.header_offset + 30 + int(name_len) + int(extra_len) + info.file_size // 4
        assert info.file_size // 4 + n_bytes < info.file_size
        handle.seek(start)
        data = bytes(b ^ 0xFF for b in handle.read(n_bytes))
        handle.seek(start)
        handle.write(data)


def test_damaged_checkpoint_is_refused(clean_run, tiny_root, tmp_path, capsys):
    run = copy_run(clean_run, tmp_path)
    flip_inside_largest_tensor(run / "last.pth")
    torch.load(run / "last.pth", weights_only=True)  # torch itself does not notice
    best = (run / "best.pth").read_bytes()
    assert main.main(train_argv(tiny_root, run.parent, "--resume", str(run / "last.pth"), "--epochs", "2")) == 2
    line = error_line(capsys)
    assert str(run / "last.pth") in line and "damaged" in line and "weights_only" not in line
    assert (run / "best.pth").read_bytes() == best
    assert main.main(["--evaluate", str(run / "last.pth"), "--cpu"]) == 2
    assert "damaged" in error_line(capsys)


def test_weights_are_checked_after_each_step(tiny_root, tmp_path):
    trainer = Trainer(options.parse_args(train_argv(tiny_root, tmp_path / "results")), CPU)
    trainer.run_lock.release()
    batch = default_collate([trainer.train_set[0]])
    _, total, _ = trainer.process_batch(batch)
    assert trainer.optimise(total)
    for state in trainer.optimizer.state.values():  # a corrupt Adam state: the next step makes NaN weights
        state["exp_avg_sq"].fill_(-1.0)
    _, total, _ = trainer.process_batch(batch)
    with pytest.raises(NonFiniteWeightsError, match="non-finite"):
        trainer.optimise(total)
    assert trainer.save_emergency() is None and not (trainer.run_dir / "last.pth").exists()


class NotWeights:
    """A Python object a weights-only checkpoint cannot hold."""


@pytest.mark.parametrize("content", ["empty", "random", "zip", "object"])
def test_unreadable_checkpoint_says_why_and_never_suggests_unpickling(content, tmp_path):
    path = tmp_path / "last.pth"
    if content == "empty":
        path.write_bytes(b"")
    elif content == "random":
        path.write_bytes(np.random.default_rng(0).bytes(5000))
    elif content == "zip":
        with zipfile.ZipFile(path, "w") as archive:
            archive.writestr("notes.txt", "not a checkpoint")
    else:
        torch.save({"format": helper.CHECKPOINT_FORMAT, "extra": NotWeights()}, path)
    with pytest.raises(ValueError) as error:
        helper.load_checkpoint(path)
    message = str(error.value)
    reason = message.split(f"{path}: ", 1)[1]
    assert reason.strip() and "\n" not in message and "weights_only" not in message.lower()
    if content == "empty":
        assert "empty" in reason
    if content == "object":
        assert "NotWeights" in reason


# ============================================================================ 7. numeric options

@pytest.mark.parametrize("option, value", [
    ("--lr", "inf"), ("--lr", "nan"), ("--w-photo", "nan"), ("--w-smooth", "nan"), ("--min-depth", "-5"),
    ("--dropout", "2"), ("--weight-decay", "inf"), ("--lr-gamma", "nan"), ("--lr-gamma", "0"),
    ("--jitter", "1.5"), ("--seed", "-1"), ("--vis-max-depth", "0"), ("--holdout-fraction", "nan"),
    ("--static-translation", "nan")])
def test_numeric_options_are_checked_before_any_data_work(option, value, tmp_path, capsys):
    missing = tmp_path / "no_data_here"  # reaching the data would report this folder instead
    assert run_main(["--data-folder", str(missing), "--cache-dir", str(tmp_path / "cache"), option, value]) == 2
    err = capsys.readouterr().err
    assert f"{option} must be" in err and str(missing) not in err and "Traceback" not in err
    assert not (tmp_path / "cache").exists()


# ============================================================================ 8. read-only or full result folder

@contextlib.contextmanager
def read_only(folder: Path):
    """``folder`` refuses new entries, also for root (immutable attribute) where chmod would not."""
    if os.geteuid() == 0:
        if subprocess.run(["chattr", "+i", str(folder)], capture_output=True, check=False).returncode != 0:
            pytest.skip("cannot make a folder read-only as root here (chattr +i)")
        try:
            yield
        finally:
            subprocess.run(["chattr", "-i", str(folder)], check=True)
    else:
        folder.chmod(0o555)
        try:
            yield
        finally:
            folder.chmod(0o755)


def test_read_only_result_folder(clean_run, tiny_root, tmp_path, capsys):
    results = tmp_path / "readonly"
    results.mkdir()
    missing = tmp_path / "no_data_here"  # reaching the data would report this folder instead
    with read_only(results):
        assert main.main(train_argv(missing, results)) == 2
    line = error_line(capsys)
    assert str(results) in line and ("not permitted" in line or "denied" in line) and str(missing) not in line
    run = copy_run(clean_run, tmp_path)
    before = files_of(run)
    with read_only(run):
        assert main.main(train_argv(tiny_root, run.parent, "--resume", str(run / "last.pth"), "--epochs", "2")) == 2
    line = error_line(capsys)
    assert str(run) in line and ("not permitted" in line or "denied" in line)
    assert files_of(run) == before


def files_of(run: Path) -> dict[str, bytes]:
    """The run folder's files and their bytes (the lock file records its latest holder: not compared)."""
    return {p.name: p.read_bytes() for p in run.iterdir() if p.is_file() and p.name != helper.RunLock.NAME}


def _file_size_limit(n_bytes: int):
    def apply():  # writes beyond n_bytes fail with EFBIG ("File too large"), as on a full disk
        import resource
        resource.setrlimit(resource.RLIMIT_FSIZE, (n_bytes, n_bytes))
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    return apply


def test_full_disk_stops_in_one_line_and_damages_nothing(clean_run, tiny_root, tmp_path):
    run = copy_run(clean_run, tmp_path)
    checkpoints = {name: (run / name).read_bytes() for name in ("last.pth", "best.pth")}
    assert min(len(data) for data in checkpoints.values()) > 200_000
    argv = train_argv(tiny_root, run.parent, "--resume", str(run / "last.pth"), "--epochs", "2")
    done = subprocess.run([sys.executable, "main.py", *argv], cwd=REPO_ROOT, capture_output=True, text=True,
                          env={**os.environ, "OMP_NUM_THREADS": "1"}, preexec_fn=_file_size_limit(200_000),
                          timeout=120, check=False)
    assert done.returncode == 2, done.stderr
    assert "Traceback" not in done.stderr
    assert done.stderr.strip().splitlines()[-1] == f"main.py: error: cannot write {run / 'last.pth'}: File too large"
    assert {name: (run / name).read_bytes() for name in checkpoints} == checkpoints
    assert not list(run.glob(".*.tmp"))
    assert main.main(argv) == 0  # space again: the resume completes, each epoch logged once
    assert [r["epoch"] for r in rows(run / "train.csv")] == ["0", "1"]
    assert [r["epoch"] for r in rows(run / "val.csv")] == ["0", "1"]


# ============================================================================ 9, 10. --predict inputs

@pytest.fixture
def predict_files(tmp_path):
    """A checkpoint and a folder of 3 consistent inputs (rgb, uint16 sparse depth, 9-number K)."""
    net = DepthCompletionNet("rgbd", 18, width=8)
    ckpt = tmp_path / "net.pth"
    helper.save_checkpoint(ckpt, {"model": net.state_dict(), "model_config": net.to_config()})
    folders = {name: tmp_path / name for name in ("rgb", "sparse", "K")}
    for folder in folders.values():
        folder.mkdir()
    for stem in ("a", "b", "c"):
        write_rgb(folders["rgb"] / f"{stem}.png", np.full((16, 24, 3), 100, np.uint8))
        sparse = np.zeros((16, 24), np.float32)
        sparse[::4, ::5] = 7.0
        write_depth_png(folders["sparse"] / f"{stem}.png", sparse)
        (folders["K"] / f"{stem}.txt").write_text("20 0 12 0 20 8 0 0 1\n")
    return ckpt, folders, tmp_path / "out"


def _predict(ckpt, folders, out) -> int:
    return main.main(["--predict", str(ckpt), "--rgb", str(folders["rgb"]), "--sparse", str(folders["sparse"]),
                      "--intrinsics", str(folders["K"]), "--out", str(out), "--cpu"])


@pytest.mark.parametrize("fault", ["not_an_image", "8bit_sparse", "malformed_K", "zero_K", "nan_K", "missing_K",
                                   "binary_calib", "garbage_calib"])
def test_predict_checks_every_input_before_writing(fault, predict_files, capsys):
    ckpt, folders, out = predict_files
    bad = {"not_an_image": folders["rgb"] / "c.png", "8bit_sparse": folders["sparse"] / "c.png"}.get(
        fault, folders["K"] / "c.txt")
    if fault == "not_an_image":
        bad.write_text("this is a text file\n")
    elif fault == "8bit_sparse":
        import cv2
        cv2.imwrite(str(bad), np.full((16, 24), 7, np.uint8))
    elif fault == "missing_K":
        bad.unlink()
    else:
        bad.write_bytes({"malformed_K": b"1 2 3\n", "zero_K": b"0 0 0 0 0 0 0 0 1\n",
                         "nan_K": b"nan 0 12 0 20 8 0 0 1\n",
                         "binary_calib": b"P_rect_02: \x00\xff\xfe garbage\n\x89PNG",
                         "garbage_calib": b"calib_time: x\nP_rect_02: 1 2 three\n"}[fault])
    assert _predict(ckpt, folders, out) == 2
    assert "c." in error_line(capsys)
    assert not out.exists() or not list(out.iterdir())  # nothing written for a and b either


def test_predict_still_writes_every_output(predict_files):
    ckpt, folders, out = predict_files
    assert _predict(ckpt, folders, out) == 0
    assert sorted(p.name for p in out.iterdir()) == sorted(
        f"{stem}{suffix}" for stem in "abc" for suffix in ("_depth.png", "_depth_color.png", "_valid.png", ".ply"))


# ============================================================================ 11. pose cache

def test_non_finite_cached_pose_is_recomputed(tiny_root, tmp_path):
    cache_dir = tmp_path / "pose_cache"
    dataset = KittiDepth(tiny_root, "train", LoaderConfig(modality="rgbd", with_near=True, pose_cache_dir=str(cache_dir)))
    record = dataset.samples[0]
    cache = PoseCache(cache_dir)
    nan_pose = PoseResult(T=np.full((4, 4), np.nan), success=True, n_matches=50, n_inliers=40, reason="ok")
    keys = [cache.make_key(record.drive, record.camera, record.frame, near, "sift") for near in record.near_frames]
    for key in keys:
        cache.put(key, nan_pose)
    with pytest.warns(UserWarning, match="non-finite pose"):
        dataset[0]
    assert dataset._get_pose_cache().n_nonfinite == 1
    entries = [json.loads((cache_dir / f"{key}.json").read_text())["T"] for key in keys]
    assert sum(all(math.isfinite(v) for v in T) for T in entries) == 1  # recomputed and stored again
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the recomputed entry is read back without complaint
        dataset[0]


# ============================================================================ 12. mid-epoch resume, changed set

@pytest.mark.parametrize("change", [("--max-train-samples", "2"), ("-b", "2")])
def test_mid_epoch_resume_refuses_a_changed_training_set(change, tiny_root, tmp_path, capsys):
    results = tmp_path / "results"
    run = stopped_after_one_step(train_argv(tiny_root, results))
    logs = {name: (run / name).read_bytes() for name in ("args.json", "last.pth")}
    resume = train_argv(tiny_root, results, "--resume", str(run / "last.pth"))
    assert main.main(resume + list(change)) == 2
    line = error_line(capsys)
    assert "--max-train-samples" in line and "--start-epoch 0" in line
    assert {name: (run / name).read_bytes() for name in logs} == logs
    assert main.main(resume + list(change) + ["--start-epoch", "0"]) == 0  # the way out the message names
    assert [r["epoch"] for r in rows(run / "train.csv")] == ["0"]


# ============================================================================ 13, 14. options the run ignored or misnamed

def test_sync_bn_is_refused_in_a_single_process(tiny_root, tmp_path, capsys):
    results = tmp_path / "results"
    assert main.main(train_argv(tiny_root, results, "--sync-bn")) == 2
    assert "--sync-bn" in error_line(capsys)
    assert not (results / "run").exists()


@pytest.mark.parametrize("layout", ["kitti", "kitti_raw", "folder"])
def test_empty_or_wrong_data_folder_names_the_flags(layout, tiny_root, tmp_path, capsys):
    empty = tmp_path / "empty"
    empty.mkdir()
    mode = "dense" if layout == "kitti" else "sparse"
    assert main.main(tiny_args(empty, tmp_path, "--data-layout", layout, "-m", mode)) == 2
    line = error_line(capsys)
    assert "LoaderConfig" not in line and "SequenceConfig" not in line
    assert "--data-layout" in line and (layout != "kitti" or "--raw-folder" in line)
    if layout == "kitti_raw":  # a drive pattern that matches nothing
        assert main.main(tiny_args(tiny_root, tmp_path, "--data-layout", layout, "-m", mode, "--drives", "nope")) == 2
        line = error_line(capsys)
        assert "--drives" in line and "SequenceConfig" not in line


# ============================================================================ 15. synthetic generation killed

GENERATE = ("import sys\nfrom synthetic import SyntheticConfig, ensure_synthetic_dataset\n"
            "ensure_synthetic_dataset(sys.argv[1], SyntheticConfig(n_drives=2, n_frames=60, height=40, width=128, "
            "workers=1))")


def _generating(cache: Path, timeout_s: float = 60) -> subprocess.Popen:
    """A generation in a child process, returned once its temporary folder holds data."""
    child = subprocess.Popen([sys.executable, "-c", GENERATE, str(cache)], cwd=REPO_ROOT,
                             env={**os.environ, "OMP_NUM_THREADS": "1"})
    deadline = time.monotonic() + timeout_s
    while not any((p / "kitti_raw").is_dir() for p in cache.glob(".synthetic_kitti_*")):
        if child.poll() is not None or time.monotonic() > deadline:
            child.kill()
            pytest.fail(f"generation did not start (exit code {child.poll()})")
        time.sleep(0.01)
    return child


def test_sigterm_during_generation_leaves_no_temp_folder(tmp_path):
    cache = tmp_path / "cache"
    child = _generating(cache)
    child.send_signal(signal.SIGTERM)
    assert child.wait(timeout=60) == 128 + signal.SIGTERM
    assert list(cache.iterdir()) == []


def test_temp_folder_of_a_killed_generation_is_removed_next_time(tmp_path):
    cache = tmp_path / "cache"
    child = _generating(cache)
    try:
        assert remove_stale_temp_folders(cache) == []  # a live generation's folder is kept
    finally:
        child.kill()
        child.wait(timeout=30)
    assert len(list(cache.glob(".synthetic_kitti_*"))) == 1  # SIGKILL: nothing could clean up
    root = ensure_synthetic_dataset(cache, SyntheticConfig(**TINY_SYNTHETIC))
    assert list(cache.iterdir()) == [root]


# ============================================================================ resume: the schedule, the rank metric

def test_resume_with_an_earlier_start_epoch_goes_back_on_the_schedule(tiny_root, tmp_path):
    """--start-epoch before the checkpoint's epoch: the learning rate of that epoch (it kept the later one)."""
    results = tmp_path / "results"
    argv = train_argv(tiny_root, results, "--max-train-samples", "1", "--lr-step", "1", "--lr-gamma", "0.5")
    argv[argv.index("--epochs") + 1] = "3"
    assert main.main(argv) == 0
    run = results / "run"
    assert [float(r["lr"]) for r in rows(run / "train.csv")] == [1e-3, 5e-4, 2.5e-4]
    assert main.main(["--resume", str(run / "last.pth"), "--start-epoch", "1", "--epochs", "2", "--no-progress"]) == 0
    assert [float(r["lr"]) for r in rows(run / "train.csv")] == [1e-3, 5e-4]  # epoch 1 again, at its own rate


def test_mid_epoch_resume_refuses_another_seed(tiny_root, tmp_path, capsys):
    results = tmp_path / "results"
    run = stopped_after_one_step(train_argv(tiny_root, results))
    resume = train_argv(tiny_root, results, "--resume", str(run / "last.pth"))
    assert main.main(resume + ["--seed", "7"]) == 2
    line = error_line(capsys)
    assert "--seed 0" in line and "--start-epoch 0" in line
    assert main.main(resume + ["--seed", "7", "--start-epoch", "0"]) == 0


def test_another_rank_metric_on_resume_starts_a_new_best(clean_run, tmp_path, capsys):
    """The old best's value is of another metric: compared with it, delta1 (higher is better) never beat an
    RMSE, so best.pth froze; the next validation now becomes best.pth."""
    run = copy_run(clean_run, tmp_path)
    before = torch.load(run / "best.pth", weights_only=True)["best"]
    assert before["metric"] == "rmse"
    assert main.main(["--resume", str(run / "last.pth"), "--epochs", "2", "--rank-metric", "delta1",
                      "--no-progress"]) == 0
    assert "--rank-metric delta1 replaces rmse" in capsys.readouterr().out
    after = torch.load(run / "best.pth", weights_only=True)["best"]
    assert after["metric"] == "delta1" and after["epoch"] == 1
