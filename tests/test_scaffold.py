"""Scaffolded completion (--scaffold, beyond the paper), --drop-loss and --init-from."""
from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

import evaluate
import helper
import main
import options
from baselines import ip_basic_fill, nearest_fill
from dataloaders.depth_io import read_depth_png, write_depth_png
from model import DepthCompletionNet, count_parameters
from scaffold import keep_lidar_depths, n_candidates, scaffold_fill, select_depth
from tests.test_main import CPU, tiny_args, tiny_dataset_root
from trainer import Trainer

pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def tiny_root(tmp_path_factory):
    return tiny_dataset_root(tmp_path_factory)


def sparse_batch(n_batch=2, height=40, width=64, seed=0):
    """d: N x 1 x H x W metres, ~6 % valid points between 2 and 60 m."""
    gen = torch.Generator().manual_seed(seed)
    depth = 2.0 + 58.0 * torch.rand(n_batch, 1, height, width, generator=gen)
    return {"d": depth * (torch.rand(n_batch, 1, height, width, generator=gen) < 0.06)}


@pytest.mark.parametrize("kind,fill", [("nearest", nearest_fill), ("ipbasic", ip_basic_fill)])
def test_untrained_network_outputs_the_fill_exactly(kind, fill):
    batch = sparse_batch()
    expected = torch.from_numpy(np.stack([fill(d[0].numpy())[None] for d in batch["d"]]))
    assert torch.equal(scaffold_fill(batch["d"], kind), expected)
    net = DepthCompletionNet("d", 18, width=8, scaffold=kind)
    with torch.no_grad():
        assert torch.equal(net.train()(batch), expected)  # fill x exp(0), no clip in train mode
        assert torch.equal(net.eval()(batch), expected.clamp(min=net.min_depth))


def test_scaffold_none_is_the_paper_network_and_the_scaffold_adds_one_input_channel():
    paper = DepthCompletionNet("rgbd", 18, width=16)
    assert count_parameters(paper) == count_parameters(DepthCompletionNet("rgbd", 18, width=16, scaffold="none"))
    scaffolded = DepthCompletionNet("rgbd", 18, width=16, scaffold="ipbasic")
    n_depth = scaffolded.conv1_d[0].out_channels
    assert scaffolded.conv1_d[0].in_channels == 2
    assert count_parameters(scaffolded) - count_parameters(paper) == 3 * 3 * n_depth  # one more input channel
    config = scaffolded.to_config()
    assert config["scaffold"] == "ipbasic"
    assert DepthCompletionNet.from_config(json.loads(json.dumps(config))).to_config() == config
    with pytest.raises(ValueError, match="scaffold"):
        DepthCompletionNet("rgb", 18, width=16, scaffold="nearest")
    with pytest.raises(ValueError, match="scaffold"):
        DepthCompletionNet("d", 18, width=16, scaffold="bilinear")


def test_the_correction_is_learned_and_stays_finite_on_empty_lidar():
    batch = sparse_batch()
    target = batch["d"] * 1.1
    net = DepthCompletionNet("d", 18, width=8, scaffold="nearest").train()
    optimizer = torch.optim.Adam(net.parameters(), lr=1e-2)
    losses = []
    for _ in range(5):
        pred = net(batch)
        mask = target > 0
        loss = (pred[mask] - target[mask]).abs().mean()
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        losses.append(loss.item())
    assert losses[-1] < losses[0]
    with torch.no_grad():
        empty = net.eval()({"d": torch.zeros(1, 1, 40, 64)})
    assert torch.isfinite(empty).all() and (empty >= net.min_depth).all()


def test_select_head_starts_at_the_fill_and_can_pick_the_far_side_of_an_edge():
    # A near object (10 m) left of column 30 in front of a far wall (40 m); IP-Basic's dilation spreads
    # the near depth over the wall's first pixels, the select head's far candidates hold the wall.
    height, width = 32, 64
    target = torch.full((1, 1, height, width), 40.0)
    target[..., :30] = 10.0
    sparse = torch.zeros_like(target)
    sparse[..., ::4, ::3] = target[..., ::4, ::3]
    batch = {"d": sparse}
    torch.manual_seed(0)
    net = DepthCompletionNet("d", 18, width=8, scaffold="ipbasic", scaffold_head="select").train()
    fill = scaffold_fill(sparse, "ipbasic")
    pred = net(batch)
    assert torch.equal(pred.detach(), fill)  # untrained: exactly the fill
    (pred - target).abs().mean().backward()
    gradient = net.convtf[0].weight.grad.abs().sum(dim=(1, 2, 3))  # per output channel: r, gate, K logits
    assert gradient[0] > 0 and gradient[1] > 0  # the correction and the gate learn from the first step
    candidates = net.candidates(batch, fill)
    assert candidates.shape == (1, n_candidates(), height, width) and torch.equal(candidates[:, :1], fill)
    assert (candidates[:, 1::2] >= candidates[:, 2::2]).all()  # far >= near in every window
    edge = (slice(None), slice(None), slice(None), slice(30, 32))
    assert (fill[edge] - target[edge]).abs().mean() > 3.0  # the fill's smeared boundary
    far_9 = candidates[:, 3:4]
    assert torch.equal(far_9[edge], target[edge])  # the 9 px window's far depth is the wall

    def head(gate, pick):  # raw output: r = 0, gate, logits that pick candidate ``pick``
        raw = torch.zeros(1, n_candidates() + 2, height, width)
        raw[:, 1], raw[:, 2 + pick] = gate, 50.0
        return raw.requires_grad_()
    assert torch.allclose(select_depth(fill, candidates, head(1.0, 3)), far_9)
    assert torch.equal(select_depth(fill, candidates, head(0.0, 3)), fill)
    closed = head(-0.3, 3)  # below 0: the gate is shut in the forward pass, yet it still learns
    out = select_depth(fill, candidates, closed)
    assert torch.equal(out, fill)
    out[edge].sum().backward()
    assert torch.allclose(closed.grad[:, 1:2][edge], (far_9 - fill)[edge], atol=1e-3)  # d depth / d gate = m - fill
    assert count_parameters(net) > count_parameters(DepthCompletionNet("d", 18, width=8, scaffold="ipbasic"))
    config = net.to_config()
    assert config["scaffold_head"] == "select" and DepthCompletionNet.from_config(config).to_config() == config
    with pytest.raises(ValueError, match="scaffold_head"):
        DepthCompletionNet("d", 18, width=8, scaffold_head="select")  # no scaffold to refine


def test_scaffold_is_built_from_the_points_kept_and_drop_loss_scores_the_hidden_ones(tiny_root, tmp_path):
    argv = tiny_args(tiny_root, tmp_path, "-m", "sparse", "-i", "d", "--scaffold", "nearest", "-c", "l1",
                     "--drop-input-points", "0.5", "--drop-loss", "dropped", "--max-train-samples", "2",
                     "--lr", "0")
    trainer = Trainer(options.parse_args(argv), CPU)
    batch = sparse_batch(height=32, width=96)
    torch.manual_seed(3)
    pred, total, _ = trainer.process_batch(batch)
    torch.manual_seed(3)
    keep = torch.rand(batch["d"].shape) >= 0.5  # the draw of wiring.drop_input_points
    kept = torch.where(keep, batch["d"], torch.zeros_like(batch["d"]))
    fill = scaffold_fill(kept, "nearest")
    assert torch.equal(pred.detach(), fill)  # untrained: exactly the fill of the kept points
    hidden = (~keep) & (batch["d"] > 0)
    assert total.item() == pytest.approx((fill[hidden] - batch["d"][hidden]).abs().mean().item(), rel=1e-5)


def test_scaffold_run_evaluate_predict_and_fine_tune_from_its_weights(tiny_root, tmp_path, capsys):
    result_dir = tmp_path / "runs"
    argv = tiny_args(tiny_root, result_dir, "-m", "sparse", "-i", "d", "--scaffold", "ipbasic", "-c", "l1",
                     "--drop-input-points", "0.3", "--drop-loss", "dropped", "--epochs", "1", "-b", "2",
                     "--max-train-samples", "4", "--max-val-samples", "3", "--lr", "1e-3", "--run-name", "pre")
    assert main.main(argv) == 0
    best = result_dir / "pre" / "best.pth"
    assert json.loads((result_dir / "pre" / "config.json").read_text())["model"]["scaffold"] == "ipbasic"

    out = tmp_path / "eval"
    assert main.main(["--evaluate", str(best), "--baselines", "--save-pred", str(out / "pred"), "--eval-out",
                      str(out), "--no-progress", "--max-val-samples", "3", "--cpu"]) == 0
    record = json.loads((out / "eval_best_select.json").read_text())
    assert {"model", "nearest", "ip_basic"} <= set(record["results"])
    assert len(list((out / "pred").iterdir())) == record["n_samples"] == 2

    sparse = sparse_batch(1, 40, 128)["d"][0, 0].numpy()
    write_depth_png(tmp_path / "in" / "frame.png", sparse)
    assert main.main(["--predict", str(best), "--sparse", str(tmp_path / "in" / "frame.png"),
                      "--intrinsics", str(_k_file(tmp_path)), "--out", str(tmp_path / "pred"), "--cpu"]) == 0
    depth = read_depth_png(tmp_path / "pred" / "frame_depth.png")
    assert depth.shape == sparse.shape and (depth > 0).all()

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "scripts"))
    import export_checkpoint
    slim = tmp_path / "slim.pth"
    assert export_checkpoint.main([str(best), str(slim), "--note", "tiny synthetic"]) == 0
    state = torch.load(slim, map_location="cpu", weights_only=True)
    assert "optimizer" not in state and state["note"] == "tiny synthetic" and "data_folder" in state["trained_on"]
    assert main.main(["--evaluate", str(slim), "--data-folder", str(tiny_root), "--eval-out", str(tmp_path / "e2"),
                      "--no-progress", "--max-val-samples", "2", "--cpu"]) == 0

    capsys.readouterr()
    tune = tiny_args(tiny_root, result_dir, "-m", "sparse+photo", "--init-from", str(best), "--epochs", "1",
                     "-b", "2", "--max-train-samples", "2", "--max-val-samples", "2", "--lr", "0",
                     "--run-name", "tune")
    assert main.main(tune) == 0
    tuned = json.loads((result_dir / "tune" / "args.json").read_text())
    assert tuned["input"] == "d" and tuned["scaffold"] == "ipbasic" and tuned["init_from"] == str(best)
    from helper import load_checkpoint
    start, end = load_checkpoint(best)["model"], load_checkpoint(result_dir / "tune" / "last.pth")["model"]
    assert all(torch.equal(start[k], end[k]) for k in start if "running" not in k and "num_batches" not in k)

    assert main.main(tiny_args(tiny_root, result_dir, "--init-from", str(best), "-i", "rgbd")) == 2
    assert "--input rgbd disagrees with --init-from" in capsys.readouterr().err
    for extra, message in ((["--pairs", "3"], "--pairs disagrees with --init-from"),
                           (["--maxpool"], "--maxpool disagrees with --init-from"),
                           (["--activation", "relu"], "--activation disagrees with --init-from"),
                           (["--init-depth", "5"], "omit --init-depth")):  # once silently ignored
        assert main.main(tiny_args(tiny_root, result_dir, "--init-from", str(best), *extra)) == 2, extra
        assert message in capsys.readouterr().err
    # weight-free options may change in a fine-tuning run, and the run's network and args.json say so
    assert main.main(tune[:-1] + ["tune_dropout", "--dropout", "0.3", "--min-depth", "2", "--activation", "leaky",
                                  "--pairs", "5"]) == 0
    assert load_checkpoint(result_dir / "tune_dropout" / "last.pth")["model_config"]["dropout"] == 0.3
    assert load_checkpoint(result_dir / "tune_dropout" / "last.pth")["model_config"]["min_depth"] == 2.0
    assert json.loads((result_dir / "tune_dropout" / "args.json").read_text())["dropout"] == 0.3
    assert load_checkpoint(result_dir / "tune" / "last.pth")["model_config"]["dropout"] == 0.0
    assert main.main(["--resume", str(slim), "--no-progress"]) == 2  # exported: weights only (a KeyError once)
    assert f"--init-from {slim}" in capsys.readouterr().err
    # --resume continues the checkpoint's network: a disagreeing network option is refused, not ignored
    assert main.main(["--resume", str(result_dir / "tune" / "last.pth"), "--pairs", "2", "--no-progress"]) == 2
    assert "--pairs disagrees with --resume" in capsys.readouterr().err
    assert main.main(["--resume", str(result_dir / "tune" / "last.pth"), "--dropout", "0.5", "--no-progress"]) == 2
    assert "--dropout 0.5 disagrees with --resume" in capsys.readouterr().err
    assert main.main(tiny_args(tiny_root, result_dir, "--init-from", str(tmp_path / "none.pth"))) == 2
    with pytest.raises(SystemExit) as exit_info:
        main.main(tiny_args(tiny_root, result_dir, "-i", "rgb", "--scaffold", "nearest"))
    assert exit_info.value.code == 2 and "--scaffold nearest" in capsys.readouterr().err


def _k_file(tmp_path: Path) -> Path:
    path = tmp_path / "K.txt"
    path.write_text("100 0 64\n0 100 20\n0 0 1\n")
    return path


def test_keep_lidar_keeps_the_points_in_view_and_not_those_seen_through():
    sparse = torch.zeros(1, 1, 20, 30)
    sparse[0, 0, 5, 5], sparse[0, 0, 5, 7] = 4.0, 25.0  # 25 m seen through beside a 4 m point (2 px apart)
    sparse[0, 0, 15, 22] = 30.0  # alone in its window: kept
    pred = torch.full((1, 1, 20, 30), 9.0)
    out = keep_lidar_depths(pred, sparse)
    assert out[0, 0, 5, 5] == 4.0 and out[0, 0, 15, 22] == 30.0 and out[0, 0, 5, 7] == 9.0
    assert (out == 9.0).sum() == 20 * 30 - 2 and (sparse[0, 0, 5, 7] == 25.0)  # the input is untouched
    with pytest.raises(ValueError, match="same shape"):
        keep_lidar_depths(pred[..., :10], sparse)
    sparse[0, 0, 10, 2], sparse[0, 0, 18, 28], sparse[0, 0, 2, 27] = float("nan"), float("inf"), -3.0
    out = keep_lidar_depths(pred, sparse)  # a corrupt point keeps the prediction, as the fill ignores it
    assert torch.isfinite(out).all() and out[0, 0, 10, 2] == out[0, 0, 18, 28] == out[0, 0, 2, 27] == 9.0


def test_keep_lidar_in_evaluate_and_predict(tiny_root, tmp_path, capsys):
    """The untrained scaffold network outputs IP-Basic exactly, so with --keep-lidar it scores as IP-Basic with
    the LiDAR kept ("ip_basic_kept"), under its own metrics file; --predict writes the LiDAR's depth at its pixels."""
    net = DepthCompletionNet("d", 18, width=8, scaffold="ipbasic")
    ckpt = tmp_path / "net.pth"
    helper.save_checkpoint(ckpt, {"model": net.state_dict(), "model_config": net.to_config()})
    common = ["--data-folder", str(tiny_root), "--eval-out", str(tmp_path), "--baselines", "--no-progress",
              "--max-val-samples", "3", "-w", "0", "--cpu"]
    assert main.main(["--evaluate", str(ckpt), *common]) == 0
    assert main.main(["--evaluate", str(ckpt), "--keep-lidar", *common]) == 0
    assert "the LiDAR's depth kept at its pixels" in capsys.readouterr().out
    plain = json.loads((tmp_path / "eval_net_select.json").read_text())["results"]
    kept = json.loads((tmp_path / "eval_net_select_keep_lidar.json").read_text())
    assert kept["keep_lidar"] and set(kept["results"]) == {"model", *evaluate.BASELINES, "ip_basic_kept"}
    kept = kept["results"]
    assert plain["model"]["gt"]["mae"] == pytest.approx(plain["ip_basic"]["gt"]["mae"], rel=1e-6)
    assert kept["model"]["gt"]["mae"] == pytest.approx(kept["ip_basic_kept"]["gt"]["mae"], rel=1e-6)
    assert kept["model"]["gt"]["mae"] != pytest.approx(plain["model"]["gt"]["mae"], rel=1e-6)

    sparse = sparse_batch(1, 40, 128)["d"][0, 0].numpy()
    write_depth_png(tmp_path / "in" / "frame.png", sparse)
    assert main.main(["--predict", str(ckpt), "--sparse", str(tmp_path / "in" / "frame.png"), "--keep-lidar",
                      "--out", str(tmp_path / "pred"), "--cpu"]) == 0
    depth, lidar = read_depth_png(tmp_path / "pred" / "frame_depth.png"), read_depth_png(tmp_path / "in" / "frame.png")
    in_view = keep_lidar_depths(torch.zeros(1, 1, 40, 128), torch.from_numpy(lidar)[None, None])[0, 0].numpy() > 0
    assert in_view.sum() > 100 and np.abs(depth - lidar)[in_view].max() <= 1 / 256

    rgb_net = tmp_path / "rgb.pth"
    rgb_only = DepthCompletionNet("rgb", 18, width=8)
    helper.save_checkpoint(rgb_net, {"model": rgb_only.state_dict(), "model_config": rgb_only.to_config()})
    capsys.readouterr()
    assert main.main(["--evaluate", str(rgb_net), "--keep-lidar", *common]) == 2
    assert f"--keep-lidar: {rgb_net} takes input 'rgb'" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exit_info:
        main.main(["--keep-lidar", "--data-folder", str(tiny_root)])
    assert exit_info.value.code == 2 and "--keep-lidar needs --evaluate" in capsys.readouterr().err


def test_the_fill_backends_agree_and_auto_is_opencv_on_the_cpu():
    """On an accelerator the scaffold is filled in torch (no host round trip); on the CPU, OpenCV as measured."""
    from scaffold import fill_numpy
    generator = torch.Generator().manual_seed(3)
    sparse = torch.zeros(2, 1, 40, 60)
    sparse[:, :, 10::3, ::4] = torch.rand(2, 1, 10, 15, generator=generator) * 30 + 2
    for kind in ("nearest", "ipbasic"):
        auto = scaffold_fill(sparse, kind)
        assert torch.equal(auto[1, 0], torch.from_numpy(fill_numpy(sparse[1, 0].numpy(), kind)))
        assert (scaffold_fill(sparse, kind, backend="torch") - auto).abs().max() < 1e-3
    with pytest.raises(ValueError, match="backend must be one of"):
        scaffold_fill(sparse, "nearest", backend="cuda")
