"""--ema-decay: the exponential moving average of the weights (averaging.py) and how training uses it."""
from __future__ import annotations

import pytest
import torch

import main
from averaging import WeightAverage
from helper import load_checkpoint
from tests.test_main import tiny_args, tiny_dataset_root

pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="session")
def tiny_root(tmp_path_factory):
    return tiny_dataset_root(tmp_path_factory)


def test_average_follows_the_formula_and_copies_buffers():
    net = torch.nn.Sequential(torch.nn.Linear(2, 1), torch.nn.BatchNorm1d(1))
    average = WeightAverage(net, decay=0.5)
    start = net[0].weight.detach().clone()
    with torch.no_grad():
        net[0].weight.add_(1.0)
        net[1].running_mean.fill_(3.0)
    average.update(net)  # update 1: warm-up decay (1 + 1) / (10 + 1) < 0.5
    d1 = 2.0 / 11.0
    assert average.decay_at(1) == pytest.approx(d1) and average.decay_at(100) == 0.5
    assert torch.allclose(average.net[0].weight, d1 * start + (1 - d1) * (start + 1))
    assert float(average.net[1].running_mean) == 3.0
    assert not average.net.training and not any(p.requires_grad for p in average.net.parameters())
    with torch.no_grad():
        net[0].weight.add_(1.0)
    before = average.net[0].weight.detach().clone()
    for _ in range(50):
        average.update(net)
    assert average.n_updates == 51
    assert torch.allclose(average.net[0].weight, start + 2, atol=1e-6)  # converges to constant weights
    assert not torch.allclose(before, start + 2)


def test_decay_outside_the_range_is_refused(capsys):
    with pytest.raises(ValueError, match="--ema-decay"):
        WeightAverage(torch.nn.Linear(1, 1), decay=1.0)
    with pytest.raises(SystemExit) as exit_info:
        main.main(["--ema-decay", "1", "--cpu"])
    assert exit_info.value.code == 2
    assert "--ema-decay must be in [0, 1)" in capsys.readouterr().err


def test_training_saves_the_average_and_resume_continues_the_raw_weights(tiny_root, tmp_path):
    results = tmp_path / "results"
    common = ("-m", "sparse", "-i", "d", "-b", "2", "--train-crop", "32", "64", "--max-train-samples", "4", "--max-val-samples", "2",
              "--lr", "1e-3", "--no-tensorboard", "--run-name", "ema")
    assert main.main(tiny_args(tiny_root, results, *common, "--epochs", "1", "--ema-decay", "0.9")) == 0
    state = load_checkpoint(results / "ema" / "last.pth")
    assert state["args"]["train_crop"] == [32, 64]  # (--train-crop rides along: tests/test_kitti_loader.py)
    assert state["ema"] == {"decay": 0.9, "n_updates": 2}
    model, trained = state["model"], state["train_model"]
    weights = [k for k in model if "running" not in k and "num_batches" not in k]
    assert any(not torch.equal(model[k], trained[k]) for k in weights)  # the average lags the trained weights
    assert all(torch.equal(model[k], trained[k]) for k in model if k not in weights)  # buffers copied

    assert main.main(tiny_args(tiny_root, results, *common, "--epochs", "2",
                               "--resume", str(results / "ema" / "last.pth"))) == 0
    resumed = load_checkpoint(results / "ema" / "last.pth")
    assert resumed["ema"]["n_updates"] == 4 and resumed["step"] == 4
    # the average continued from the saved one: it is not the weights trained in epoch 2 alone
    assert any(not torch.equal(resumed["model"][k], resumed["train_model"][k]) for k in weights)
    evaluated = tmp_path / "eval"
    assert main.main(["--evaluate", str(results / "ema" / "best.pth"), "--data-folder", str(tiny_root),
                      "--eval-out", str(evaluated), "--no-progress", "--max-val-samples", "2", "--cpu"]) == 0
