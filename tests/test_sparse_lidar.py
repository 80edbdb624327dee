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
    out = scan_line_fill(d, interpolation="depth")
    rows = np.arange(60)
    expected = 5.0 + 0.2 * np.clip(rows, 2, 56)  # linear between the first (row 2) and last (row 56) lines
    np.testing.assert_allclose(out, np.broadcast_to(expected[:, None], out.shape), rtol=1e-5)


def test_scan_line_fill_interpolates_a_plane_exactly_in_inverse_depth():
    """A plane seen by a pinhole camera has 1 / depth affine in the row (a road): the default interpolation
    reproduces it between the lines, the linear-in-depth one bows it away from the camera."""
    inverse_of_row = lambda r: 0.02 + 0.004 * r  # 50 m at row 0 .. 4 m at row 59
    d = scan(depth_of_row=lambda r: 1.0 / inverse_of_row(r))
    expected = 1.0 / inverse_of_row(np.clip(np.arange(60), 2, 56))[:, None]
    np.testing.assert_allclose(scan_line_fill(d), np.broadcast_to(expected, d.shape), rtol=1e-4)
    between = np.arange(60)[(np.arange(60) - 2) % 6 != 0][2:-4]  # rows between two lines
    assert np.all(scan_line_fill(d, interpolation="depth")[between] > expected[between] + 1e-3)
    with pytest.raises(ValueError, match="interpolation"):
        scan_line_fill(d, interpolation="cubic")
    with pytest.raises(ValueError, match="interpolation"):
        scan_line_fill_torch(torch.from_numpy(d)[None, None], interpolation="cubic")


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


@pytest.mark.parametrize("edge_ratio, interpolation", [(float("inf"), "inverse"), (0.15, "inverse"),
                                                       (float("inf"), "depth")])
def test_torch_scan_line_fill_matches_numpy(edge_ratio, interpolation):
    rng = np.random.default_rng(0)
    batch = []
    for seed in range(3):
        d = scan(height=50, width=70, gap=5 + seed, depth_of_row=lambda r: 3.0 + r)
        d[rng.random(d.shape) < 0.3] = 0
        d[(d > 0) & (rng.random(d.shape) < 0.1)] *= 4  # see-through points
        batch.append(d)
    batch.append(np.zeros((50, 70), np.float32))
    sparse = torch.from_numpy(np.stack(batch))[:, None]
    out = scan_line_fill_torch(sparse, edge_ratio=edge_ratio, interpolation=interpolation)
    for got, d in zip(out[:, 0].numpy(), batch):
        np.testing.assert_allclose(got, scan_line_fill(d, edge_ratio=edge_ratio, interpolation=interpolation),
                                   atol=1e-4)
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


def test_scan_line_interpolation_experiment_scores_both_on_held_out_lines(tmp_path_factory, capsys):
    """experiments/scan_line_interpolation.py on the tiny synthetic set: both interpolations are scored at the
    dropped lines' points (finite, > 0), and a missing folder is a one-line rc 2."""
    import importlib.util
    from pathlib import Path
    from tests.test_main import tiny_dataset_root
    path = Path(__file__).resolve().parents[1] / "experiments" / "scan_line_interpolation.py"
    spec = importlib.util.spec_from_file_location("scan_line_interpolation", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    root = tiny_dataset_root(tmp_path_factory)
    scores = module.score_interpolations(module.lines_dataset(root, "train", 3, layout="kitti"), [16])[16]
    assert set(scores) == {"inverse", "depth"}
    assert all(np.isfinite(value) and value > 0 for triple in scores.values() for value in triple)
    assert module.main(["--raw", str(root / "missing")]) == 2
    assert "--raw" in capsys.readouterr().err


def test_lines_head_without_residual_outputs_the_gated_blend_and_trains_from_a_checkpoint(tmp_path, tmp_path_factory):
    """--no-head-residual: the lines head's r channel is ignored (the output is the gated blend of its candidates,
    exactly); it can be switched off when fine-tuning a checkpoint that had it (--init-from), as the fill can be
    swapped for another (not for none), and it is refused for the plain residual head."""
    from main import main as main_entry
    from model import DepthCompletionNet
    from scaffold import select_depth
    from tests.test_main import tiny_args, tiny_dataset_root
    torch.manual_seed(0)
    net = DepthCompletionNet(modality="rgbd", layers=18, width=8, scaffold="lines", scaffold_head="lines",
                             head_residual=False).eval()
    torch.nn.init.normal_(net.convtf[0].weight, 0.0, 0.5)  # a trained-looking head: r, gate and logits all move
    d = torch.from_numpy(scan(height=40, width=64, gap=5))[None, None]
    batch = {"d": d, "rgb": torch.rand(1, 3, 40, 64) * 255}
    with torch.no_grad():
        scaffold = net.fill(batch)
        candidates = net.candidates(batch, scaffold)
        raw = net.raw_output(batch, scaffold, candidates)
        blend = select_depth(net.base(scaffold), candidates, raw, residual=False)
        torch.testing.assert_close(net(batch), blend.clamp(min=net.min_depth))
        assert not torch.allclose(blend, select_depth(net.base(scaffold), candidates, raw))  # r would move it
    root = tiny_dataset_root(tmp_path_factory)
    common = ("--epochs", "1", "--max-train-samples", "2", "--max-val-samples", "1", "--thin-beams", "4",
              "-m", "sparse", "-c", "l1log")
    assert main_entry(tiny_args(root, tmp_path / "a", *common, "--scaffold", "lines", "--scaffold-head", "lines")) == 0
    first = next((tmp_path / "a").rglob("last.pth"))
    assert main_entry(tiny_args(root, tmp_path / "b", *common, "--init-from", str(first), "--no-head-residual",
                                "--scaffold", "adaptive")) == 0
    state = torch.load(next((tmp_path / "b").rglob("last.pth")), weights_only=True)
    assert state["model_config"]["head_residual"] is False and state["model_config"]["scaffold_head"] == "lines"
    assert state["model_config"]["scaffold"] == "adaptive"  # one fill may replace another when fine-tuning
    assert main_entry(tiny_args(root, tmp_path / "c", *common, "--init-from", str(first), "--scaffold", "none")) == 2
    with pytest.raises(SystemExit) as exc:
        options.parse_args(["--scaffold", "lines", "--no-head-residual"])
    assert exc.value.code == 2


def _experiment(name):
    import importlib.util
    from pathlib import Path
    path = Path(__file__).resolve().parents[1] / "experiments" / f"{name}.py"
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_lines_head_parts_of_an_untrained_head_are_the_fill(tmp_path_factory, tmp_path, capsys):
    """experiments/lines_head_parts.py: an untrained lines head's blend and output are its fill exactly (gate 0,
    r 0) on the tiny set's GT frames; a checkpoint without a select / lines head is a one-line rc 2."""
    from model import DepthCompletionNet
    from dataloaders.kitti_loader import KittiDepth, LoaderConfig
    from tests.test_main import tiny_dataset_root
    parts = _experiment("lines_head_parts")
    root = tiny_dataset_root(tmp_path_factory)
    net = DepthCompletionNet(modality="rgbd", layers=18, width=8, scaffold="lines", scaffold_head="lines").eval()
    scores = parts.score_parts(net, KittiDepth(root, "val", LoaderConfig(modality="rgbd", max_samples=1)))
    assert scores["fill_rmse"] > 0 and scores["gate"] == 0 and scores["abs_r"] == 0
    assert scores["blend_rmse"] == pytest.approx(scores["fill_rmse"]) == pytest.approx(scores["output_rmse"])
    plain = tmp_path / "plain.pth"
    from helper import save_checkpoint
    save_checkpoint(plain, {"model_config": DepthCompletionNet(modality="d", layers=18, width=8).to_config(),
                            "model": DepthCompletionNet(modality="d", layers=18, width=8).state_dict()})
    assert parts.main([str(plain), "--data-folder", str(root)]) == 2
    assert "no select or lines head" in capsys.readouterr().err


def test_guided_choice_probe_candidates_start_with_the_fill_and_skip_line_pixels():
    """experiments/guided_choice_probe.py: 7 candidates, the first the scan-line fill; the between mask holds
    pixels between two lines only; on a plane (1 / depth affine in the row) both extrapolations are exact."""
    probe = _experiment("guided_choice_probe")
    inverse_of_row = lambda r: 0.02 + 0.004 * r  # noqa: E731
    d = torch.from_numpy(scan(height=40, width=64, gap=5, depth_of_row=lambda r: 1.0 / inverse_of_row(r),
                              holes_every=1000))[None, None]
    candidates, features, between = probe.guidance(d, torch.full((1, 3, 40, 64), 128.0))
    assert candidates.shape == (1, probe.N_CANDIDATES, 40, 64) and features.shape[-2:] == (40, 64)
    torch.testing.assert_close(candidates[:, :1], scan_line_fill_torch(d))
    assert not between[d > 0].any() and between[0, 0, 3:7].all()
    rows = torch.arange(40, dtype=torch.float32).reshape(1, 1, -1, 1)
    inside = between & (rows > 12) & (rows < 32)  # two lines on each side
    expected = (1.0 / inverse_of_row(rows)).expand_as(d)
    for k in (5, 6):
        torch.testing.assert_close(candidates[:, k:k + 1][inside], expected[inside], rtol=1e-4, atol=1e-4)
    model = probe.PixelChoice(features.shape[1])
    out = model(candidates, features)
    assert out.shape == (1, 1, 40, 64) and torch.isfinite(out).all()


def test_heldout_lines_scores_between_the_kept_lines_and_chooses_by_the_rule(tmp_path_factory, tmp_path, capsys):
    """scripts/heldout_lines.py: an untrained lines head scores as its fill at the dropped lines' points, a
    predictor that returns its thinned input is worse, the rule picks the checkpoint closer to the fill, and a
    missing folder is a one-line rc 2."""
    import sys
    from pathlib import Path
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "scripts"))
    import heldout_lines
    from model import DepthCompletionNet
    from tests.test_main import tiny_dataset_root
    root = tiny_dataset_root(tmp_path_factory)
    dataset = heldout_lines.lines_dataset(root, "train", 2, layout="kitti")
    net = DepthCompletionNet(modality="rgbd", layers=18, width=8, scaffold="lines", scaffold_head="lines").eval()
    predictors = {"scan_lines": heldout_lines.fill_predictor("scan_lines"),
                  "net": heldout_lines.network_predictor(net),
                  "spy": lambda batch: batch["d"].clamp(min=1.0)}  # 1 m at every dropped point
    scores = heldout_lines.score_heldout_lines(dataset, predictors, [4])[4]
    assert scores["net"]["rmse"] == pytest.approx(scores["scan_lines"]["rmse"], rel=1e-5)
    assert scores["net"]["n_points"] > 0 and scores["spy"]["rmse"] > scores["scan_lines"]["rmse"]
    results = {4: {**scores, "worse": {"rmse": 2 * scores["net"]["rmse"], "mae": 2 * scores["net"]["mae"]}}}
    assert heldout_lines.choose(results, ["worse", "net"], [4]) == "net"
    assert heldout_lines.main(["--raw", str(tmp_path / "missing")]) == 2
    assert "--raw" in capsys.readouterr().err


@pytest.mark.parametrize("gap, dense", [(4, True), (12, False)])
def test_adaptive_fill_is_ip_basic_for_a_dense_scan_and_the_scan_line_fill_for_a_sparse_one(gap, dense):
    """The adaptive fill (--scaffold adaptive) switches per image on the median gap between scan lines, numpy and
    torch alike, in one batch of a dense and a sparse scan."""
    from baselines import ip_basic_fill
    from baselines.scan_lines import adaptive_fill, median_line_gap
    from baselines.torch_fill import adaptive_fill_torch, median_line_gap_torch
    d = scan(height=60, width=80, gap=gap, depth_of_row=lambda r: 1.0 / (0.02 + 0.004 * r))
    assert median_line_gap(d) == gap
    expected = ip_basic_fill(d) if dense else scan_line_fill(d)
    np.testing.assert_allclose(adaptive_fill(d), expected, atol=1e-5)
    other = scan(height=60, width=80, gap=16 - gap)
    batch = torch.from_numpy(np.stack([d, other]))[:, None]
    torch.testing.assert_close(median_line_gap_torch(batch), torch.tensor([float(gap), float(16 - gap)]))
    out = adaptive_fill_torch(batch)
    np.testing.assert_allclose(out[0, 0].numpy(), expected, atol=1e-3)
    np.testing.assert_allclose(out[1, 0].numpy(), adaptive_fill(other), atol=1e-3)
    torch.testing.assert_close(scaffold_fill(batch, "adaptive", backend="torch"),
                               scaffold_fill(batch, "adaptive", backend="opencv"), atol=1e-3, rtol=0)
    assert median_line_gap(np.zeros((8, 9))) == float("inf")
    assert median_line_gap_torch(torch.zeros(1, 1, 8, 9)).item() == float("inf")
