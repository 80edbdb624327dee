"""Checkpoints, atomic files, CSV logs, RNG states; Ctrl-C and SIGKILL of a real training process."""
from __future__ import annotations

import os
import random
import shlex
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

import helper
from tests.test_main import tiny_args, tiny_dataset_root

REPO_ROOT = Path(__file__).resolve().parents[1]
STEPS_PER_EPOCH = 4  # the tiny set has 4 training frames; batch 1


@pytest.fixture(scope="session")
def tiny_root(tmp_path_factory):
    return tiny_dataset_root(tmp_path_factory)


# ============================================================================ units

def test_checkpoint_round_trip_with_weights_only(tmp_path):
    net = torch.nn.Sequential(torch.nn.Conv2d(1, 2, 3), torch.nn.BatchNorm2d(2))
    optimizer = torch.optim.Adam(net.parameters(), lr=1e-3)
    net(torch.rand(2, 1, 5, 5)).sum().backward()
    optimizer.step()
    scheduler = torch.optim.lr_scheduler.StepLR(optimizer, 5, 0.5)
    state = {"model": net.state_dict(), "optimizer": optimizer.state_dict(), "scheduler": scheduler.state_dict(),
             "rng": helper.get_rng_state(), "args": helper.to_jsonable({"data_folder": Path("/x"), "scales": (2, 4)}),
             "next_epoch": 3, "next_batch": 7, "step": 40}
    path = helper.save_checkpoint(tmp_path / "last.pth", state)
    loaded = torch.load(path, weights_only=True)  # what load_checkpoint does, spelled out
    assert loaded["args"] == {"data_folder": "/x", "scales": [2, 4]}
    assert (loaded["next_epoch"], loaded["next_batch"], loaded["step"]) == (3, 7, 40)
    restored = torch.nn.Sequential(torch.nn.Conv2d(1, 2, 3), torch.nn.BatchNorm2d(2))
    restored.load_state_dict(loaded["model"])
    assert all(torch.equal(a, b) for a, b in zip(net.state_dict().values(), restored.state_dict().values()))
    torch.optim.Adam(restored.parameters()).load_state_dict(loaded["optimizer"])
    assert helper.load_checkpoint(path)["step"] == 40
    assert not list(tmp_path.glob(".*.tmp"))


def test_rng_state_round_trip():
    state = helper.get_rng_state()
    expected = (torch.rand(3), np.random.rand(3), [random.random() for _ in range(3)])
    saved = torch.load(_saved(state), weights_only=True)
    torch.manual_seed(123), np.random.seed(123), random.seed(123)
    helper.set_rng_state(saved)
    assert torch.equal(torch.rand(3), expected[0])
    assert np.array_equal(np.random.rand(3), expected[1])
    assert [random.random() for _ in range(3)] == expected[2]


def _saved(obj):
    import io
    buffer = io.BytesIO()
    torch.save(obj, buffer)
    buffer.seek(0)
    return buffer


def test_atomic_write_keeps_the_old_file_when_writing_fails(tmp_path):
    target = tmp_path / "last.pth"
    helper.save_checkpoint(target, {"step": 1})

    def crash(handle):
        handle.write(b"half a checkpoint")
        raise OSError("disk full")

    with pytest.raises(OSError, match="disk full"):
        helper.atomic_write(target, crash)
    assert helper.load_checkpoint(target)["step"] == 1
    assert not list(tmp_path.glob(".*.tmp"))


def test_load_checkpoint_errors_name_the_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="missing.pth"):
        helper.load_checkpoint(tmp_path / "missing.pth")
    garbage = tmp_path / "garbage.pth"
    garbage.write_bytes(b"\x00not a zip")
    with pytest.raises(ValueError, match="garbage.pth"):
        helper.load_checkpoint(garbage)


def test_csv_log_grows_its_header_and_drops_epochs(tmp_path):
    log = helper.CsvLog(tmp_path / "val.csv")
    log.append({"epoch": 0, "rmse": 1.5})
    log.append({"epoch": 1, "rmse": 1.25, "mae": 0.5})  # new column: the file is rewritten
    log.append({"epoch": 2, "rmse": 1.0})
    assert log.header() == ["epoch", "rmse", "mae"]
    assert [(r["epoch"], r["rmse"], r["mae"]) for r in log.read()] == [("0", "1.5", ""), ("1", "1.25", "0.5"),
                                                                       ("2", "1", "")]
    with open(log.path, "a") as handle:  # a row cut short by a kill
        handle.write("3,0.9")
    assert log.drop_epochs_from(2) == 2
    assert [r["epoch"] for r in log.read()] == ["0", "1"]


def test_resumable_sampler_skips_exactly_the_seen_samples():
    data = list(range(10))
    full = helper.ResumableSampler(data, num_replicas=1, rank=0, seed=3)
    full.set_epoch(2)
    order = [index for _, index in full]
    assert sorted(order) == data and order != data
    resumed = helper.ResumableSampler(data, num_replicas=1, rank=0, seed=3)
    resumed.set_epoch(2)
    resumed.skip_first(4)
    assert len(resumed) == 6 and [index for _, index in resumed] == order[4:]
    assert {epoch for epoch, _ in resumed} == {2}
    shards = [helper.ResumableSampler(data, num_replicas=2, rank=r, seed=3) for r in (0, 1)]
    seen = [index for shard in shards for _, index in shard]
    assert sorted(seen) == data


# ============================================================================ real processes

def _train_command(root: Path, results: Path, *extra: str) -> list[str]:
    return [sys.executable, "main.py", *tiny_args(root, results, "-m", "dense", "-i", "d", "--width", "8",
                                                    "-b", "1", "--lr", "1e-4", "--max-val-samples", "1",
                                                    "--no-tensorboard", "--run-name", "run", *extra)]


def _start(command: list[str], tmp_path: Path) -> subprocess.Popen:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1"}
    return subprocess.Popen(command, cwd=REPO_ROOT, env=env, stdout=open(tmp_path / "stdout.txt", "ab"),
                            stderr=subprocess.STDOUT)


def _wait_for_step(checkpoint: Path, process: subprocess.Popen, min_step: int, timeout_s: float = 60) -> int:
    """Poll until ``checkpoint`` exists with step >= min_step; returns the step."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if process.poll() is not None:
            pytest.fail(f"training exited early with {process.returncode}")
        if checkpoint.is_file():
            step = helper.load_checkpoint(checkpoint)["step"]
            if step >= min_step:
                return step
        time.sleep(0.05)
    process.kill()
    pytest.fail("training made no progress")


def _check_finished_run(run: Path, n_epochs: int) -> None:
    """Every step done exactly once, every epoch logged exactly once, nothing left half-written."""
    state = helper.load_checkpoint(run / "last.pth")
    assert (state["next_epoch"], state["next_batch"]) == (n_epochs, 0)
    assert state["step"] == n_epochs * STEPS_PER_EPOCH
    for name in ("train.csv", "val.csv"):
        assert [int(r["epoch"]) for r in helper.CsvLog(run / name).read()] == list(range(n_epochs)), name
    assert not list(run.glob(".*.tmp"))
    torch.load(run / "best.pth", weights_only=True)


def test_sigkill_mid_epoch_then_resume(tiny_root, tmp_path):
    results = tmp_path / "results"
    run = results / "run"
    process = _start(_train_command(tiny_root, results, "--epochs", "3", "--save-every-steps", "1"), tmp_path)
    _wait_for_step(run / "last.pth", process, min_step=STEPS_PER_EPOCH + 1)
    process.send_signal(signal.SIGKILL)
    process.wait(timeout=30)
    state = helper.load_checkpoint(run / "last.pth")  # intact despite the kill
    assert state["step"] >= STEPS_PER_EPOCH + 1
    resumed = subprocess.run(_train_command(tiny_root, results, "--resume", str(run / "last.pth")),
                             cwd=REPO_ROOT, env={**os.environ, "OMP_NUM_THREADS": "1"}, capture_output=True,
                             text=True, timeout=120)
    assert resumed.returncode == 0, resumed.stdout + resumed.stderr
    _check_finished_run(run, n_epochs=3)


def test_ctrl_c_saves_a_resumable_checkpoint(tiny_root, tmp_path):
    results = tmp_path / "results"
    run = results / "run"
    # --save-every-steps only tells the test that training is under way
    process = _start(_train_command(tiny_root, results, "--epochs", "2", "--save-every-steps", "1"), tmp_path)
    _wait_for_step(run / "last.pth", process, min_step=1)
    process.send_signal(signal.SIGINT)
    assert process.wait(timeout=60) == 130
    output = (tmp_path / "stdout.txt").read_text()
    assert "--resume" in output and "Traceback" not in output
    # the line it prints can be pasted: this interpreter (a virtualenv's), not a bare "python"
    pasted = shlex.split([line for line in output.splitlines() if "--resume" in line][-1])
    assert pasted[0] in (sys.executable, os.path.relpath(sys.executable, REPO_ROOT)) and pasted[1] == "main.py"
    state = torch.load(run / "last.pth", weights_only=True)
    done = state["next_epoch"] * STEPS_PER_EPOCH + state["next_batch"]
    assert done == state["step"] and 1 <= done < 2 * STEPS_PER_EPOCH
    resumed = subprocess.run(pasted,
                             cwd=REPO_ROOT, env={**os.environ, "OMP_NUM_THREADS": "1"}, capture_output=True,
                             text=True, timeout=120)
    assert resumed.returncode == 0, resumed.stdout + resumed.stderr
    _check_finished_run(run, n_epochs=2)
