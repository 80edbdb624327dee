"""The CUDA paths that a CPU machine can check with the CUDA calls faked: one process per GPU under torchrun,
the --amp choice where bf16 would be emulated, checkpoints that hold CPU tensors only."""
from __future__ import annotations

import pytest
import torch

import helper
import wiring


def test_more_local_processes_than_gpus_is_refused(monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 1)
    monkeypatch.setenv("LOCAL_WORLD_SIZE", "2")
    monkeypatch.setenv("LOCAL_RANK", "1")
    with pytest.raises(ValueError, match=r"started 2 processes on this machine but it has 1 GPU\(s\): use "
                                         r"--nproc_per_node=1"):
        helper.init_distributed(force_cpu=False)
    monkeypatch.setenv("LOCAL_WORLD_SIZE", "2")
    assert helper.init_distributed(force_cpu=True).device.type == "cpu"  # --cpu: no GPU is asked for


def test_a_refused_torchrun_is_one_line_before_any_work(monkeypatch, tmp_path, capsys):
    import main
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 1)
    monkeypatch.setenv("LOCAL_WORLD_SIZE", "4")
    assert main.main(["-m", "dense", "--data-folder", str(tmp_path), "--result-dir", str(tmp_path / "r")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "4 processes on this machine but it has 1 GPU" in err[0]
    assert not (tmp_path / "r").exists()


@pytest.mark.parametrize("native_bf16, expected", [(True, (torch.bfloat16, False)), (False, (torch.float16, True))])
def test_amp_auto_uses_fp16_with_a_scaler_where_bf16_would_be_emulated(monkeypatch, native_bf16, expected):
    asked = {}

    def is_bf16_supported(including_emulation=True):
        asked["including_emulation"] = including_emulation
        return native_bf16 or including_emulation  # an older GPU: only emulated bf16

    monkeypatch.setattr(torch.cuda, "is_bf16_supported", is_bf16_supported)
    assert wiring.amp_settings("auto", torch.device("cuda")) == expected
    assert asked == {"including_emulation": False}
    assert wiring.amp_settings("bf16", torch.device("cuda")) == (torch.bfloat16, False)  # asked for: as asked


def test_checkpoints_hold_cpu_tensors_only(tmp_path, monkeypatch):
    moved = []
    original = torch.Tensor.cpu

    def recording_cpu(self, *args, **kwargs):  # what a CUDA tensor goes through
        moved.append(tuple(self.shape))
        return original(self, *args, **kwargs)

    monkeypatch.setattr(torch.Tensor, "cpu", recording_cpu)
    weight = torch.ones(3, 2, requires_grad=True)
    state = {"model": {"w": weight}, "optimizer": {"state": {0: {"exp_avg": torch.zeros(3, 2)}}},
             "history": [torch.tensor(1.0), (torch.tensor([2, 3]), "x")], "epoch": 4}
    helper.save_checkpoint(tmp_path / "c.pth", state)
    assert sorted(moved) == sorted([(3, 2), (3, 2), (), (2,)])
    loaded = torch.load(tmp_path / "c.pth", weights_only=True)
    assert torch.equal(loaded["model"]["w"], weight.detach()) and not loaded["model"]["w"].requires_grad
    assert loaded["history"][1][1] == "x" and isinstance(loaded["history"][1], tuple) and loaded["epoch"] == 4


def test_device_cuda_without_cuda_is_one_line(monkeypatch, tmp_path, capsys):
    import main
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    monkeypatch.setattr(torch.version, "cuda", None)
    assert main.main(["-m", "dense", "--device", "cuda", "--data-folder", str(tmp_path), "--result-dir",
                      str(tmp_path / "r")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--device cuda: this torch is a CPU build" in err[0]
    assert not (tmp_path / "r").exists()
    with pytest.raises(SystemExit):
        main.main(["--cpu", "--device", "cuda"])
    assert "--cpu and --device cuda contradict each other" in capsys.readouterr().err


def test_cpu_is_device_cpu_and_a_resumed_run_does_not_inherit_it():
    import options
    assert options.parse_args(["--cpu"]).device == "cpu" and options.parse_args(["--device", "cpu"]).cpu
    args = options.parse_args([])
    assert (args.device, args.cpu) == ("auto", False)
    merged = options.merge_resumed_args({"device": "cpu", "cpu": True, "lr": 0.5}, args, set())
    assert (merged.device, merged.cpu, merged.lr) == ("auto", False, 0.5)  # a GPU machine may take it over


def test_auto_picks_cuda_when_there_is_a_gpu(monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    assert helper.cuda_wanted("auto") and helper.cuda_wanted("cuda") and not helper.cuda_wanted("cpu")
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    assert not helper.cuda_wanted("auto")


@pytest.mark.parametrize("deterministic", [False, True])
def test_cudnn_autotunes_unless_deterministic(deterministic, monkeypatch):
    monkeypatch.setattr(torch.backends.cudnn, "benchmark", False)
    monkeypatch.setattr(torch.backends.cudnn, "deterministic", False)
    monkeypatch.delenv("CUBLAS_WORKSPACE_CONFIG", raising=False)
    before = torch.are_deterministic_algorithms_enabled()
    try:
        wiring.configure_backends(torch.device("cuda"), deterministic)
        assert torch.backends.cudnn.benchmark is (not deterministic)
        assert torch.backends.cudnn.deterministic is deterministic
        assert torch.are_deterministic_algorithms_enabled() is deterministic
        assert ("CUBLAS_WORKSPACE_CONFIG" in __import__("os").environ) is deterministic
    finally:
        torch.use_deterministic_algorithms(before)


def test_the_fp32_head_has_no_tf32_on_cuda(monkeypatch):
    """The last conv's context turns cuDNN's TF32 off for CUDA tensors and is a no-op on the CPU."""
    import contextlib

    import model
    assert isinstance(model._no_tf32(torch.zeros(1)), contextlib.nullcontext)
    monkeypatch.setattr(torch.Tensor, "is_cuda", property(lambda self: True))
    with model._no_tf32(torch.zeros(1)):
        assert torch.backends.cudnn.allow_tf32 is False
    assert torch.backends.cudnn.allow_tf32 is True
