"""Sparse LiDAR: the scan-line fill (numpy and torch), train-time scan-line thinning (--thin-beams), the log-depth
L1 loss, and their options."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

import options
import wiring
from baselines.scan_lines import join_scan_lines, remove_see_through, scan_line_fill
from baselines.torch_fill import scan_line_fill_torch
from criteria import MaskedLogL1Loss
from scaffold import scaffold_fill


def scan(height=60, width=80, gap=6, depth_of_row=lambda r: 5.0 + 0.2 * r, holes_every=3):
    """Scan lines every ``gap`` rows, a point every column except every ``holes_every``-th."""
    d = np.zeros((height, width), np.float32)
    for row in range(2, height, gap):
        d[row] = depth_of_row(row)
        d[row, ::holes_every] = 0
    return d


def test_scan_line_fill_interpolates_linearly_between_lines_and_extends_beyond_them():
    d = scan()
    out = scan_line_fill(d)
    rows = np.arange(60)
    expected = 5.0 + 0.2 * np.clip(rows, 2, 56)  # linear between the first (row 2) and last (row 56) lines
    np.testing.assert_allclose(out, np.broadcast_to(expected[:, None], out.shape), rtol=1e-5)


def test_scan_line_fill_drops_points_seen_through_a_nearer_surface():
    d = scan(depth_of_row=lambda r: 10.0)
    d[20, 40] = 30.0  # a background point between the points of a wall 10 m away
    assert remove_see_through(d)[20, 40] == 0
    assert np.all(np.abs(scan_line_fill(d) - 10.0) < 1e-4)
    assert np.all(join_scan_lines(d)[2::6] > 0)  # the lines' holes are joined


def test_scan_line_fill_of_an_empty_scan_is_zero_and_bad_input_is_refused():
    assert not scan_line_fill(np.zeros((8, 9))).any()
    with pytest.raises(ValueError, match="negative"):
        scan_line_fill(-np.ones((4, 4)))
    with pytest.raises(ValueError, match="line_width"):
        scan_line_fill(scan(), line_width=4)


@pytest.mark.parametrize("edge_ratio", [float("inf"), 0.15])
def test_torch_scan_line_fill_matches_numpy(edge_ratio):
    rng = np.random.default_rng(0)
    batch = []
    for seed in range(3):
        d = scan(height=50, width=70, gap=5 + seed, depth_of_row=lambda r: 3.0 + r)
        d[rng.random(d.shape) < 0.3] = 0
        d[(d > 0) & (rng.random(d.shape) < 0.1)] *= 4  # see-through points
        batch.append(d)
    batch.append(np.zeros((50, 70), np.float32))
    sparse = torch.from_numpy(np.stack(batch))[:, None]
    out = scan_line_fill_torch(sparse, edge_ratio=edge_ratio)
    for got, d in zip(out[:, 0].numpy(), batch):
        np.testing.assert_allclose(got, scan_line_fill(d, edge_ratio=edge_ratio), atol=1e-4)
    torch.testing.assert_close(scaffold_fill(sparse, "lines", backend="torch"),
                               scaffold_fill(sparse, "lines", backend="opencv"), atol=1e-4, rtol=0)


def beam_batch(n_batch=64, n_beams=64, width=3):
    beam = torch.arange(1, n_beams + 1).reshape(1, 1, n_beams, 1).repeat(n_batch, 1, 1, width)
    return {"d": torch.full(beam.shape, 7.0), "beam": beam}


@pytest.mark.parametrize("counts", [[16], [24], [8, 32]])
def test_thin_beams_keeps_evenly_spaced_lines_with_a_random_phase(counts):
    batch = beam_batch()
    out = wiring.thin_beams(batch, counts, 64, generator=torch.Generator().manual_seed(0))
    assert torch.equal(batch["d"], torch.full_like(batch["d"], 7.0))  # the target keeps every point
    kept = out["d"][:, 0, :, 0] > 0
    assert torch.equal(out["d_hidden"], (batch["d"] > 0) & ~(out["d"] > 0))
    assert set(kept.sum(1).tolist()) == set(counts)
    for lines in kept:
        rows = torch.nonzero(lines).flatten()
        stride = 64 / len(rows)
        assert torch.all((rows.diff().float() - stride).abs() < 1)  # evenly spaced
    first_rows = {int(torch.nonzero(lines)[0]) for lines in kept}
    assert len(first_rows) > 2  # the phase varies from sample to sample


def test_thin_beams_at_every_line_hides_a_quarter_of_the_points():
    out = wiring.thin_beams(beam_batch(n_batch=8, width=200), [64], 64, generator=torch.Generator().manual_seed(1))
    share = out["d_hidden"].float().mean().item()
    assert abs(share - wiring.ALL_LINES_HIDDEN_SHARE) < 0.02


def test_log_l1_is_the_mean_absolute_log_ratio_and_zero_on_an_empty_mask():
    pred = torch.tensor([[[[2.0, 10.0, 3.0]]]], requires_grad=True)
    target = torch.tensor([[[[1.0, 10.0, 0.0]]]])
    loss = MaskedLogL1Loss()(pred, target)
    assert math.isclose(loss.item(), math.log(2.0) / 2, rel_tol=1e-6)
    empty = MaskedLogL1Loss()(pred, torch.zeros_like(target))
    empty.backward()
    assert empty.item() == 0 and torch.isfinite(pred.grad).all()


@pytest.mark.parametrize("argv, message", [
    (["--thin-beams", "16", "-m", "dense"], "needs -m sparse"),
    (["--thin-beams", "16", "-m", "sparse", "--drop-input-points", "0.2"], "give one"),
    (["--thin-beams", "0", "-m", "sparse"], "must be >= 1"),
])
def test_thin_beams_option_errors(argv, message, capsys):
    with pytest.raises(SystemExit) as exit_info:
        options.parse_args(argv)
    assert exit_info.value.code == 2 and message in capsys.readouterr().err


def test_thin_beams_training_scores_only_the_dropped_lines(tmp_path, tmp_path_factory):
    """One sparse step with --thin-beams on the synthetic set: the loader carries the beam index, the network
    sees the thinned scan and the depth loss is the log-L1 at the dropped lines' points."""
    from tests.test_main import CPU, tiny_args, tiny_dataset_root
    from trainer import Trainer
    from torch.utils.data import default_collate
    root = tiny_dataset_root(tmp_path_factory)
    args = options.parse_args(tiny_args(root, tmp_path, "-m", "sparse", "--thin-beams", "4", "-c", "l1log",
                                        "--scaffold", "lines", "--no-tensorboard", "--max-val-samples", "1"))
    trainer = Trainer(args, CPU)
    batch = default_collate([trainer.train_set[i] for i in range(2)])
    assert "beam" in batch and torch.equal(batch["beam"] > 0, batch["d"] > 0)
    seen = {}
    forward = trainer.model.forward
    trainer.model.forward = lambda inputs: seen.setdefault("d", inputs["d"]) is not None and forward(inputs)
    trainer.model.train()
    pred, total, parts = trainer.process_batch(batch)
    n_lines = trainer.train_set.n_beams_total
    for beam, d in zip(batch["beam"], seen["d"]):  # each sample: at most 4 lines (the crop may miss some)
        assert 0 < len(torch.unique(beam[d > 0])) <= 4 < n_lines
    hidden = (batch["d"] > 0) & (seen["d"] <= 0)
    expected = (pred[hidden].clamp(min=1e-3).log() - batch["d"][hidden].log()).abs().mean()
    torch.testing.assert_close(parts["depth"], expected.detach())
    assert trainer.optimise(total)


def test_line_neighbours_are_the_two_scan_lines_above_and_below():
    from baselines.torch_fill import scan_line_neighbours_torch
    d = torch.zeros(1, 1, 30, 5)
    for row, depth in [(3, 10.0), (10, 20.0), (11, 20.0), (18, 30.0), (25, 40.0)]:  # rows 10-11: one line
        d[0, 0, row] = depth
    neighbours = scan_line_neighbours_torch(d)[0, :, :, 2]
    expected = {0: [0, 10, 0, 20], 5: [10, 20, 0, 30], 10: [20, 20, 10, 30], 12: [20, 30, 10, 40],
                20: [30, 40, 20, 0], 29: [40, 0, 30, 0]}
    for row, values in expected.items():
        assert neighbours[:, row].tolist() == values, row


def test_untrained_lines_head_outputs_the_scan_line_fill_and_trains():
    from model import DepthCompletionNet
    net = DepthCompletionNet("rgbd", 18, width=8, scaffold="lines", scaffold_head="lines")
    batch = {"rgb": torch.rand(2, 3, 48, 80) * 255, "d": torch.zeros(2, 1, 48, 80)}
    batch["d"][:, :, 2::7] = torch.rand(2, 1, 7, 80) * 30 + 2
    torch.testing.assert_close(net(batch), scaffold_fill(batch["d"], "lines"))
    candidates = net.candidates(batch, net.fill(batch))
    assert candidates.shape == (2, 5, 48, 80)
    DepthCompletionNet.from_config(net.to_config())  # the head is part of the checkpoint's config
    loss = (net(batch) - 10).abs().mean()
    loss.backward()
    assert net.convtf[0].weight.grad.abs().sum() > 0


def test_sparse_lidar_study_scores_the_fills_and_a_checkpoint_and_draws_the_frame(tmp_path, tmp_path_factory):
    """scripts/sparse_lidar_study.py on the tiny synthetic set (split full at its size): the targets table names
    the best classical fill per metric and the checkpoint's gain over it; the json, plot and frame picture exist."""
    import importlib.util
    import json
    from pathlib import Path
    from tests.test_main import tiny_args, tiny_dataset_root
    root = tiny_dataset_root(tmp_path_factory)
    script = Path(__file__).resolve().parents[1] / "scripts" / "sparse_lidar_study.py"
    spec = importlib.util.spec_from_file_location("sparse_lidar_study", script)
    study = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(study)
    from main import main as main_entry
    assert main_entry(tiny_args(root, tmp_path, "--epochs", "1", "--max-train-samples", "2", "--max-val-samples", "1",
                                "-m", "sparse", "--scaffold", "lines", "--scaffold-head", "lines", "--run-name", "r",
                                "--no-tensorboard")) == 0
    out = tmp_path / "study"
    assert study.main(["--data-folder", str(root), "--checkpoints", str(tmp_path / "r" / "last.pth"),
                       "--levels", "16", "64", "--splits", "full", "--crop", "32", "128", "--out", str(out),
                       "--picture-beams", "16"]) == 0
    text = (out / "sparse_lidar.md").read_text()
    assert "best classical" in text and "last" in text
    results = json.loads((out / "sparse_lidar.json").read_text())["results"]["full"]
    cell = results["beams"]["16"]
    assert set(cell) >= {"nearest", "ip_basic", "scan_lines", "last", "points"}
    assert all(cell[name]["rmse"] > 0 for name in ("nearest", "ip_basic", "scan_lines", "last"))
    assert (out / "sparse_lidar_frame.png").stat().st_size > 0
    with pytest.raises(SystemExit) as exit_info:
        study.main(["--data-folder", str(tmp_path / "nowhere"), "--out", str(out)])
    assert exit_info.value.code == 2
