"""DistributedDataParallel with 2 gloo CPU processes: the Trainer under torch.multiprocessing, and the
torchrun command line. Tiny network, 2 steps per process."""
from __future__ import annotations

import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest
import torch
import torch.distributed as dist
import torch.multiprocessing as mp

import helper
import options
from trainer import Trainer
from tests.test_main import tiny_args, tiny_dataset_root

REPO_ROOT = Path(__file__).resolve().parents[1]
WORLD_SIZE = 2


@pytest.fixture(scope="session")
def tiny_root(tmp_path_factory):
    return tiny_dataset_root(tmp_path_factory)


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def _ddp_worker(rank: int, port: int, argv: list[str], out_dir: str) -> None:
    """One process of the job: train, then compare parameters and samples across processes."""
    os.environ.update(RANK=str(rank), WORLD_SIZE=str(WORLD_SIZE), LOCAL_RANK=str(rank),
                      MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port))
    torch.set_num_threads(1)
    ctx = helper.init_distributed(force_cpu=True)
    trainer = None
    try:
        trainer = Trainer(options.parse_args(argv), ctx)
        exit_code = trainer.train()
        flat = torch.cat([p.detach().flatten() for p in trainer.net.parameters()])
        gathered = [torch.zeros_like(flat) for _ in range(WORLD_SIZE)]
        dist.all_gather(gathered, flat)
        trainer.sampler.set_epoch(0)
        indices = torch.tensor([index for _, index in trainer.sampler])
        all_indices = [torch.zeros_like(indices) for _ in range(WORLD_SIZE)]
        dist.all_gather(all_indices, indices)  # tensors that outlive the process group (Trainer.comm_tensor)
        local = torch.tensor([trainer.progress.means.sums["depth"], trainer.progress.means.counts["depth"]],
                             dtype=torch.float64)  # this process's own steps
        all_local = [torch.zeros_like(local) for _ in range(WORLD_SIZE)]
        dist.all_gather(all_local, local)
        if rank == 0:
            torch.save({"exit_code": exit_code, "max_param_diff": (gathered[1] - gathered[0]).abs().max().item(),
                        "indices": [i.tolist() for i in all_indices], "step": trainer.global_step,
                        "run_dir": str(trainer.run_dir), "depth_sums": [t.tolist() for t in all_local]},
                       Path(out_dir) / "result.pt")
    finally:
        if trainer is not None:
            trainer.release_process_group()
            assert trainer.comm_tensor("stop", [0.0]) is trainer.comm_tensor("stop", [1.0])  # one tensor, reused
            torch.save({"gloo_threads": _gloo_threads() if Path("/proc/self/task").is_dir() else []},
                       Path(out_dir) / f"released_{rank}.pt")
        else:
            helper.shutdown_distributed()


def _gloo_threads() -> list[str]:
    """Names of this process's gloo threads (ProcessGroupGloo workers, the gloo TCP loop), from /proc."""
    names = []
    for task in Path("/proc/self/task").iterdir():
        try:
            name = (task / "comm").read_text().strip()
        except OSError:  # the thread ended meanwhile
            continue
        if "gloo" in name:
            names.append(name)
    return sorted(names)


def _teardown_worker(rank: int, port: int, out_dir: str) -> None:
    """Start the process group, wrap a network in DDP (which imports torch._dynamo and with it
    torch.distributed.nn.functional), shut down; record the gloo threads still running."""
    os.environ.update(RANK=str(rank), WORLD_SIZE=str(WORLD_SIZE), LOCAL_RANK=str(rank),
                      MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port))
    torch.set_num_threads(1)
    imported_before = "torch.distributed.nn.functional" in sys.modules
    ctx = helper.init_distributed(force_cpu=True)
    model = torch.nn.parallel.DistributedDataParallel(torch.nn.Linear(3, 1))
    model(torch.ones(2, 3)).sum().backward()
    running = _gloo_threads()
    del model
    helper.shutdown_distributed()
    torch.save({"imported_before": imported_before, "while_running": running, "after_shutdown": _gloo_threads(),
                "world_size": ctx.world_size}, Path(out_dir) / f"threads_{rank}.pt")


@pytest.mark.skipif(not Path("/proc/self/task").is_dir(), reason="thread names are read from /proc (Linux)")
def test_shutdown_ends_the_gloo_threads(tmp_path):
    """The cause of the rare SIGABRT at exit of torchrun runs: the process group must really end in
    shutdown_distributed, not in interpreter teardown."""
    mp.spawn(_teardown_worker, args=(_free_port(), str(tmp_path)), nprocs=WORLD_SIZE, join=True)
    for rank in range(WORLD_SIZE):
        record = torch.load(tmp_path / f"threads_{rank}.pt", weights_only=True)
        assert record["world_size"] == WORLD_SIZE and not record["imported_before"]
        assert record["while_running"], "no gloo thread seen while the process group ran: nothing was tested"
        assert record["after_shutdown"] == [], record


def test_ddp_two_gloo_processes_stay_in_sync(tiny_root, tmp_path):
    results = tmp_path / "results"
    argv = tiny_args(tiny_root, results, "-m", "sparse", "-i", "d", "--width", "8", "-b", "2", "--epochs", "1",
                     "--lr", "1e-3", "--max-val-samples", "1", "--no-tensorboard", "--run-name", "ddp",
                     "--ema-decay", "0.9")
    mp.spawn(_ddp_worker, args=(_free_port(), argv, str(tmp_path)), nprocs=WORLD_SIZE, join=True)
    result = torch.load(tmp_path / "result.pt", weights_only=True)
    assert result["exit_code"] == 0
    assert result["max_param_diff"] == 0.0  # DDP averaged the gradients: identical weights
    first, second = result["indices"]
    assert len(first) == len(second) == 2 and not set(first) & set(second)  # 4 frames, sharded
    assert result["step"] == 1  # 2 samples per process, batch 2
    assert [p.name for p in results.iterdir()] == ["ddp"]  # I/O on rank 0 only
    state = torch.load(results / "ddp" / "last.pth", weights_only=True)
    assert state["world_size"] == WORLD_SIZE and state["next_epoch"] == 1
    assert state["ema"]["n_updates"] == 1 and set(state["train_model"]) == set(state["model"])  # --ema-decay
    # train.csv: the mean over both processes' steps (it used to be rank 0's alone)
    (sum0, n0), (sum1, n1) = result["depth_sums"]
    assert n0 == n1 == 1 and sum0 != sum1
    row = helper.CsvLog(results / "ddp" / "train.csv").read()[0]
    assert float(row["depth"]) == pytest.approx((sum0 + sum1) / (n0 + n1), rel=1e-6)
    for rank in range(WORLD_SIZE):  # the group ended in release_process_group, with the trainer still alive
        assert torch.load(tmp_path / f"released_{rank}.pt", weights_only=True)["gloo_threads"] == []


def test_torchrun_command_line(tiny_root, tmp_path):
    results = tmp_path / "results"
    command = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", str(WORLD_SIZE),
               "--master_port", str(_free_port()), "main.py",
               *tiny_args(tiny_root, results, "-m", "dense", "-i", "d", "--width", "8", "-b", "1", "--epochs", "1",
                          "--max-val-samples", "1", "--no-tensorboard", "--run-name", "torchrun")]
    done = subprocess.run(command, cwd=REPO_ROOT, env={**os.environ, "OMP_NUM_THREADS": "1"},
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stdout + done.stderr
    assert "2 process(es), batch 1 per process" in done.stdout
    rows = helper.CsvLog(results / "torchrun" / "train.csv").read()
    assert len(rows) == 1 and int(rows[0]["n_steps"]) == 2  # 4 frames / (2 processes x batch 1)
    assert helper.load_checkpoint(results / "torchrun" / "last.pth")["step"] == 2


def test_the_process_group_waits_dist_timeout_minutes(monkeypatch):
    """Rank 0 validates alone while the others wait at a barrier: NCCL's default 10 min would end a run
    whose validation takes longer; --dist-timeout (default 60 min) sets the wait."""
    seen = {}
    monkeypatch.setattr(dist, "is_initialized", lambda: False)
    monkeypatch.setattr(dist, "init_process_group", lambda **kwargs: seen.update(kwargs))
    monkeypatch.setenv("WORLD_SIZE", "2")
    monkeypatch.setenv("RANK", "1")
    helper.init_distributed(force_cpu=True, timeout_min=90)
    assert seen["timeout"].total_seconds() == 90 * 60 and seen["backend"] == "gloo" and seen["rank"] == 1
    assert options.parse_args([]).dist_timeout == 60


def test_training_hands_dist_timeout_to_the_process_group(tiny_root, tmp_path, monkeypatch):
    import trainer

    class Started(Exception):
        pass

    def record(force_cpu, timeout_min):
        raise Started(timeout_min)
    monkeypatch.setattr(trainer.helper, "init_distributed", record)
    argv = tiny_args(tiny_root, tmp_path, "--dist-timeout", "90", "-m", "dense", "-i", "d", "--epochs", "1")
    with pytest.raises(Started) as started:
        trainer.run_training(options.parse_args(argv), argv)
    assert started.value.args == (90.0,)
