"""At most 2 host synchronisations per training step (the loss's finiteness before the step, the weights'
after it), counted on the CPU by a proxy: the calls that read a tensor back to Python (``item``, ``tolist``,
``cpu``, ``numpy``, ``__bool__``, ``__float__``, ``__int__``, ``__index__``, ``__format__``) from this project's
code in the main process, between two steps that do not log (``-p``). The loader's own work (``dataloaders/``,
run by worker processes in a real run) and torch's internals (Adam's CPU step counter) are not counted. The
scaffold is filled in torch, as on a GPU (on the CPU the default is OpenCV, image by image)."""
from __future__ import annotations

import traceback

import pytest
import torch

import helper
import model
import options
from tests.test_main import tiny_args, tiny_root  # noqa: F401  (the session's tiny set)
from trainer import Trainer

READS = ("item", "tolist", "cpu", "numpy", "__bool__", "__float__", "__int__", "__index__", "__format__")
REPO = str(helper.Path(__file__).resolve().parents[1])

pytestmark = pytest.mark.usefixtures("one_thread")


def counted_frame() -> str | None:
    """'file:line' of the project code that called the read, or None when it is not counted."""
    frames = traceback.extract_stack()[:-2]  # without this function and the wrapper: the caller is last
    if not frames or not frames[-1].filename.startswith(REPO) or "/.venv/" in frames[-1].filename:
        return None  # torch's (or another library's) own bookkeeping
    caller = frames[-1].filename[len(REPO) + 1:]
    if caller.startswith(("dataloaders/", "synthetic/", "tests/")):
        return None
    return f"{caller}:{frames[-1].lineno}"


def reads_per_step(args, monkeypatch) -> list[list[str]]:
    """The counted reads of each training step of one epoch (the steps after a logging step)."""
    per_step: list[list[str]] = []
    current: list[str] = []
    active = [False]
    for name in READS:
        original = getattr(torch.Tensor, name)

        def wrapper(self, *a, _original=original, _name=name, **k):
            if active[0]:
                where = counted_frame()
                if where is not None:
                    current.append(f"{where} {_name}")
            return _original(self, *a, **k)
        monkeypatch.setattr(torch.Tensor, name, wrapper)
    trainer = Trainer(args, helper.init_distributed(True))
    original_log = trainer.log_step

    def log_step(*a, **k):  # the boundary between two steps; the logging itself is not counted
        active[0] = False
        per_step.append(list(current))
        current.clear()
        original_log(*a, **k)
        active[0] = True

    trainer.log_step = log_step
    active[0] = True
    trainer.run_epoch()
    active[0] = False
    trainer.run_lock.release()
    return per_step[1:-1]  # the first step logs (images); the last is cut by the epoch's end


@pytest.mark.parametrize("mode, extra", [
    ("sparse+photo", ["--scaffold", "ipbasic"]),
    ("sparse+photo", []),
    ("dense", []),
    ("dense", ["--scaffold", "nearest", "--drop-input-points", "0.3"]),
    ("sparse+photo", ["--scaffold", "ipbasic", "--scaffold-head", "select", "--ema-decay", "0.99", "--photo-ssim",
                      "--photo-min-reproj", "--photo-automask", "--drop-input-points", "0.5", "--drop-loss", "dropped"]),
])
def test_a_training_step_reads_the_host_at_most_twice(mode, extra, tiny_root, tmp_path, monkeypatch):
    monkeypatch.setattr(model.DepthCompletionNet, "fill_backend", "torch")  # as on a GPU
    args = options.parse_args(tiny_args(tiny_root, tmp_path / "r", "-m", mode, "-i", "rgbd", "-b", "1", "--width",
                                        "8", "--max-train-samples", "5", "--epochs", "1", "-p", "1000",
                                        "--no-tensorboard", *extra))
    steps = reads_per_step(args, monkeypatch)
    assert len(steps) >= 2
    worst = max(steps, key=len)
    assert len(worst) <= 2, worst
