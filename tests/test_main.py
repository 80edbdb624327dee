"""Tests of main.py / options.py / helper.py: options, one short training per train mode, the
end-to-end train -> evaluate -> predict path, hand-computed evaluation, and bad-input errors.

Data: a tiny synthetic KITTI set (2 drives x 14 frames at 40 x 128) generated once per session
through the generator API (``tiny_root``); networks are ResNet-18 at width 16.
"""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from torch import nn
from torch.utils.data import default_collate

import evaluate
import helper
import main
import options
import predict
import visualize
import wiring
from model import DepthCompletionNet
from trainer import NonFiniteLossError, Trainer
from dataloaders.depth_io import read_depth_png, write_depth_png, write_rgb

TINY_SYNTHETIC = dict(n_drives=2, n_frames=14, height=40, width=128, workers=1)
TRAIN_MODES = ("dense", "sparse", "photo", "sparse+photo", "dense+photo")
CPU = helper.DistContext(rank=0, world_size=1, local_rank=0, device=torch.device("cpu"))


def tiny_dataset_root(tmp_path_factory) -> Path:
    """The tiny synthetic set, generated on first use in this pytest session (shared by test files)."""
    from synthetic import SyntheticConfig, ensure_synthetic_dataset
    return ensure_synthetic_dataset(tmp_path_factory.getbasetemp() / "s2d_synthetic_cache",
                                    SyntheticConfig(**TINY_SYNTHETIC))


def tiny_args(root: Path, result_dir: Path, *extra: str) -> list[str]:
    """Command line of a tiny CPU run (ResNet-18, width 16, no workers, no progress bars)."""
    return ["--data-folder", str(root), "--result-dir", str(result_dir), "-l", "18", "--width", "16",
            "-w", "0", "--no-progress", "--threads", "1", "--cpu", *extra]


@pytest.fixture(scope="session")
def tiny_root(tmp_path_factory):
    return tiny_dataset_root(tmp_path_factory)


pytestmark = pytest.mark.usefixtures("one_thread")


# ============================================================================ options

def test_help_groups_options_by_purpose(capsys):
    parser = options.build_parser()
    titles = {group.title for group in parser._action_groups}
    assert {"paths", "data", "model / ablation", "training / optimisation", "losses", "speed", "logging",
            "evaluation / prediction"} <= titles
    with pytest.raises(SystemExit) as exit_info:
        options.parse_args(["--help"])
    assert exit_info.value.code == 0
    assert "PER PROCESS" in capsys.readouterr().out


def test_defaults_follow_the_paper():
    args = options.parse_args([])
    assert (args.lr, args.epochs, args.lr_step, args.lr_gamma) == (1e-5, 12, 5, 0.5)
    assert (args.w_photo, args.w_smooth, args.criterion) == (0.1, 0.1, "l2")
    assert options.parse_args(["-i", "rgbd"]).batch_size == 8
    assert options.parse_args(["-i", "d"]).batch_size == 16
    assert options.parse_args(["-i", "d", "-b", "3"]).batch_size == 3
    reference = options.parse_args(["--lr-decay", "reference"])
    assert (reference.lr_step, reference.lr_gamma) == (5, 0.1)


def test_w_smooth_without_a_smoothness_term_warns():
    import warnings
    for mode in ("sparse", "dense"):
        with pytest.warns(UserWarning, match=f"--w-smooth 0.5 has no effect with --train-mode {mode}"):
            options.parse_args(["-m", mode, "--w-smooth", "0.5"])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        options.parse_args(["-m", "sparse+photo", "--w-smooth", "0.5"])  # used
        options.parse_args(["-m", "sparse"])  # not given


@pytest.mark.parametrize("modality", ["rgb", "g"])
@pytest.mark.parametrize("mode", ["photo", "sparse+photo", "dense+photo"])
def test_photo_modes_refuse_inputs_without_depth(mode, modality, capsys):
    with pytest.raises(SystemExit) as exit_info:
        options.parse_args(["-m", mode, "-i", modality])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert f"--train-mode {mode}" in err and "--input" in err


def test_init_depth_option_and_auto_median(capsys):
    assert options.parse_args([]).init_depth == 0.0
    assert options.parse_args(["--init-depth", "auto"]).init_depth == "auto"
    assert options.parse_args(["--init-depth", "7.5"]).init_depth == 7.5
    for bad in ("-1", "near", "inf"):
        with pytest.raises(SystemExit):
            options.parse_args(["--init-depth", bad])
        assert "--init-depth" in capsys.readouterr().err
    d = torch.zeros(1, 4, 4)
    samples = [{"d": d.clone()} for _ in range(3)]
    samples[0]["d"][0, 0, :3] = torch.tensor([1.0, 2.0, 9.0])
    samples[2]["d"][0, 1, :2] = torch.tensor([4.0, 5.0])
    assert wiring.auto_init_depth(samples) == 4.0  # median of 1, 2, 4, 5, 9 (lower median, torch)
    with pytest.raises(wiring.InputError, match="no valid depth"):
        wiring.auto_init_depth([{"d": d}])
    with pytest.raises(ValueError, match="auto"):
        wiring.model_kwargs(options.parse_args(["--init-depth", "auto"]))


def test_drop_input_points_hides_points_from_the_input_only(capsys):
    torch.manual_seed(0)
    d = torch.rand(2, 1, 40, 50) * 20 + 1
    d[:, :, ::2] = 0  # half the pixels have no LiDAR
    batch = {"d": d, "rgb": torch.zeros(2, 3, 40, 50)}
    dropped = wiring.drop_input_points(batch, 0.3)
    assert dropped["rgb"] is batch["rgb"] and torch.equal(batch["d"], d)  # the loss target is untouched
    kept = dropped["d"] > 0
    assert torch.equal(dropped["d"][kept], d[kept])  # surviving points keep their depth
    assert not kept[d <= 0].any()
    share_dropped = 1 - kept.sum().item() / (d > 0).sum().item()
    assert 0.25 < share_dropped < 0.35
    assert torch.equal(wiring.drop_input_points(batch, 0.0)["d"], d)
    with pytest.raises(SystemExit):
        options.parse_args(["--drop-input-points", "1.0"])
    assert "--drop-input-points" in capsys.readouterr().err


def test_uniform_drop_sampling_draws_one_fraction_per_sample_below_f(capsys):
    torch.manual_seed(1)
    d = torch.rand(64, 1, 30, 40) * 20 + 1
    dropped = wiring.drop_input_points({"d": d}, 0.5, "uniform")["d"]
    shares = 1 - (dropped > 0).flatten(1).float().mean(dim=1)  # per sample: the fraction hidden
    assert shares.max() < 0.56 and shares.min() < 0.1 and shares.std() > 0.1  # spread over [0, 0.5)
    assert 0.2 < shares.mean() < 0.3
    assert torch.equal(dropped[dropped > 0], d[dropped > 0])
    with pytest.raises(ValueError, match="sampling"):
        wiring.drop_input_points({"d": d}, 0.5, "beta")
    with pytest.raises(SystemExit):
        options.parse_args(["--drop-input-sampling", "uniform"])
    assert "--drop-input-sampling uniform needs --drop-input-points" in capsys.readouterr().err
    assert options.parse_args(["--drop-input-points", "0.5", "--drop-input-sampling", "uniform"]).drop_input_sampling \
        == "uniform"


def test_automask_region_needs_the_automask(capsys):
    with pytest.raises(SystemExit):
        options.parse_args(["-m", "sparse+photo", "--photo-automask-region", "lidar-view"])
    assert "--photo-automask-region lidar-view needs --photo-automask" in capsys.readouterr().err
    args = options.parse_args(["-m", "sparse+photo", "--photo-automask", "--photo-automask-region", "lidar-view"])
    assert wiring.build_criterion(args).photo_automask_region == "lidar-view"


def test_train_crop_larger_than_the_crop_is_refused_before_training(tiny_root, tmp_path, capsys):
    assert main.main(tiny_args(tiny_root, tmp_path / "results", "-m", "sparse", "-i", "d",
                               "--train-crop", "32", "256")) == 2
    err = capsys.readouterr().err
    assert "--train-crop 32 256 does not fit" in err and "Traceback" not in err
    assert not (tmp_path / "results").exists() or not any((tmp_path / "results").iterdir())


def test_split_sets_the_conv1_branches():
    kwargs = wiring.model_kwargs(options.parse_args(["-i", "rgbd", "--split", "32", "32"]))
    assert kwargs["width"] == 64 and kwargs["depth_fraction"] == 0.5
    net = DepthCompletionNet(**{**kwargs, "layers": 18})
    assert net.conv1_d[0].out_channels == 32 and net.conv1_img[0].out_channels == 32


def test_resumed_run_keeps_saved_options_unless_given_again():
    saved = vars(options.parse_args(["-m", "sparse", "--epochs", "3", "--data-folder", "/data/x", "-i", "d"]))
    argv = ["--resume", "run/last.pth", "--epochs", "5"]
    merged = options.merge_resumed_args(helper.to_jsonable(saved), options.parse_args(argv),
                                        options.explicit_options(argv))
    assert merged.epochs == 5 and merged.train_mode == "sparse" and merged.input == "d"
    assert merged.data_folder == Path("/data/x") and merged.resume == Path("run/last.pth")


def test_a_loss_preset_given_again_on_resume_sets_its_switches():
    """--resume ... --loss-preset ours used to keep the saved switches (args.json said "ours", the loss was not)."""
    saved = helper.to_jsonable(vars(options.parse_args(["-m", "sparse+photo", "--photo-ssim", "--w-smooth", "0.2"])))
    argv = ["--resume", "run/last.pth", "--loss-preset", "ours"]
    merged = options.merge_resumed_args(saved, options.parse_args(argv), options.explicit_options(argv))
    assert merged.loss_preset == "ours" and merged.photo_ssim and merged.drop_input_points == 0.5
    assert merged.w_smooth == 0.5 and merged.train_mode == "sparse+photo"
    argv = ["--resume", "run/last.pth", "--loss-preset", "paper"]  # back to the paper's: its switches are off
    merged = options.merge_resumed_args(saved, options.parse_args(argv), options.explicit_options(argv))
    assert not merged.photo_ssim and merged.w_smooth == 0.1
    argv = ["--resume", "run/last.pth"]  # not given again: the saved switches
    merged = options.merge_resumed_args(saved, options.parse_args(argv), options.explicit_options(argv))
    assert merged.photo_ssim and merged.w_smooth == 0.2


# ============================================================================ training, one step at a time

def photometric_batch(root: Path, n_batch: int = 2) -> dict:
    """Consecutive synthetic frames with their true relative pose (PnP fails on 40 x 128 images):
    ``rgb_near`` = frame t + 1, ``pose`` = T_{t -> t+1} from the generator's camera poses."""
    from dataloaders.kitti_loader import KittiDepth, LoaderConfig
    from synthetic import read_poses
    from inverse_warp import relative_pose
    dataset = KittiDepth(root, "train", LoaderConfig(modality="rgbd", hflip=False, jitter=0.0))
    records = dataset.samples
    pairs = [(i, i + 1) for i in range(len(records) - 1)
             if records[i].drive == records[i + 1].drive and records[i + 1].frame == records[i].frame + 1]
    assert len(pairs) >= n_batch
    samples = []
    for cur, near in pairs[:n_batch]:
        record = records[cur]
        poses = read_poses(root / "synthetic_extras" / record.drive / f"poses_{record.camera}.txt")
        sample = dict(dataset[cur])
        sample["rgb_near"] = dataset[near]["rgb"]
        sample["pose"] = torch.as_tensor(relative_pose(poses[record.frame], poses[record.frame + 1]),
                                         dtype=torch.float32)
        sample["pose_valid"] = torch.tensor(True)
        samples.append(sample)
    return default_collate(samples)


@pytest.mark.parametrize("mode", TRAIN_MODES)
def test_loss_decreases_on_a_fixed_batch(mode, tiny_root, tmp_path):
    """train -> process_batch -> compute_losses -> optimise on one batch: the loss falls."""
    args = options.parse_args(tiny_args(tiny_root, tmp_path, "-m", mode, "-i", "rgbd", "--lr", "1e-3",
                                        "--no-tensorboard", "--max-val-samples", "1"))
    trainer = Trainer(args, CPU)
    batch = photometric_batch(tiny_root)
    if mode == "photo":
        assert trainer.compute_losses(torch.full_like(batch["d"], 10.0), batch)[1]["photo"] > 0
        # alone, the photometric loss is smallest at depth ~ 0 (no valid projection): start near 10 m
        with torch.no_grad():
            trainer.net.convtf[0].bias.fill_(10.0 / trainer.net.output_scale)
    trainer.model.train()
    losses = []
    for _ in range(8):
        _, total, parts = trainer.process_batch(batch)
        assert trainer.optimise(total)
        losses.append(parts["total"].item())
    assert all(math.isfinite(v) for v in losses)
    assert min(losses[-2:]) < 0.9 * losses[0], losses
    assert trainer.global_step == 0  # only run_epoch advances the position


def test_non_finite_loss_skips_the_step_then_stops(tiny_root, tmp_path):
    args = options.parse_args(tiny_args(tiny_root, tmp_path, "-m", "dense", "--no-tensorboard",
                                        "--max-nonfinite", "3", "--max-val-samples", "1"))
    trainer = Trainer(args, CPU)
    before = [p.detach().clone() for p in trainer.net.parameters()]
    nan_loss = next(trainer.net.parameters()).sum() * float("nan")
    with pytest.warns(UserWarning, match="non-finite loss"):
        assert not trainer.optimise(nan_loss)
        assert not trainer.optimise(nan_loss)
    assert all(torch.equal(a, b) for a, b in zip(before, trainer.net.parameters()))
    with pytest.warns(UserWarning), pytest.raises(NonFiniteLossError, match="3 non-finite"):
        trainer.optimise(nan_loss)


def test_a_step_the_grad_scaler_skips_is_not_counted_as_a_step(tiny_root, tmp_path):
    """fp16 (CUDA) training: when the GradScaler finds inf gradients it skips the step; optimise said it stepped,
    so the weight average moved and the epoch's means counted the batch."""
    args = options.parse_args(tiny_args(tiny_root, tmp_path, "-m", "dense", "--no-tensorboard", "--max-val-samples",
                                        "1", "--ema-decay", "0.9"))
    trainer = Trainer(args, CPU)
    trainer.scaler = torch.amp.GradScaler("cpu", init_scale=2.0 ** 16)  # what --amp fp16 builds on CUDA
    before = [p.detach().clone() for p in trainer.net.parameters()]
    n_updates = trainer.average.state_dict()["n_updates"]
    huge = next(trainer.net.parameters()).sum() * 1e34 + 1.0  # finite, but x 65536 in the backward: inf
    assert torch.isfinite(huge) and not trainer.optimise(huge)
    assert all(torch.equal(a, b) for a, b in zip(before, trainer.net.parameters()))
    assert trainer.average.state_dict()["n_updates"] == n_updates and trainer.scaler.get_scale() < 2.0 ** 16


# ============================================================================ end to end

def test_train_evaluate_predict_end_to_end(tiny_root, tmp_path, capsys):
    results = tmp_path / "results"
    rc = main.main(tiny_args(tiny_root, results, "-m", "sparse+photo", "-i", "rgbd", "--epochs", "2",
                             "-b", "2", "--lr", "1e-3", "--run-name", "e2e", "--vis-samples", "2"))
    assert rc == 0
    run = results / "e2e"
    for name in ("args.json", "config.json", "train.csv", "val.csv", "best.txt", "last.pth", "best.pth",
                 "images/epoch_000.png", "images/epoch_001.png"):
        assert (run / name).is_file(), name
    assert list((run / "tensorboard").glob("events.out.tfevents.*"))
    assert json.loads((run / "args.json").read_text())["train_mode"] == "sparse+photo"
    val_rows = helper.CsvLog(run / "val.csv").read()
    assert [int(r["epoch"]) for r in val_rows] == [0, 1]
    assert {"rmse", "dense_rmse", "top_rmse", "delta1"} <= set(val_rows[0])
    state = torch.load(run / "last.pth", weights_only=True)
    assert state["next_epoch"] == 2 and state["next_batch"] == 0
    assert state["model_config"]["width"] == 16 and state["args"]["train_mode"] == "sparse+photo"

    _check_evaluation(run, tmp_path, capsys)
    _check_test_submission(run, tiny_root, tmp_path)
    _check_predict(run, tiny_root, tmp_path)


def _check_evaluation(run: Path, tmp_path: Path, capsys) -> None:
    """--evaluate (data folder from the checkpoint) with --baselines and --save-pred."""
    pred_dir = tmp_path / "pred"
    rc = main.main(["--evaluate", str(run / "best.pth"), "--baselines", "--save-pred", str(pred_dir),
                    "-w", "0", "--no-progress", "--cpu"])
    assert rc == 0
    out = capsys.readouterr().out
    assert "model (semi-dense GT)" in out and "nearest (dense GT, full frame)" in out
    record = json.loads((run / "eval_best_select.json").read_text())
    assert set(record["results"]) == {"model", *evaluate.BASELINES}
    assert {"gt", "dense", "top"} <= set(record["results"]["model"])
    assert (run / "eval_best_select.md").read_text().count("|") > 20
    before = (run / "eval_best_select.json").read_text()
    assert main.main(["--evaluate", str(run / "last.pth"), "-w", "0", "--no-progress", "--cpu"]) == 0
    assert "eval_last_select.json" in capsys.readouterr().out
    assert json.loads((run / "eval_last_select.json").read_text())["checkpoint"] == str(run / "last.pth")
    assert (run / "eval_best_select.json").read_text() == before  # best.pth's metrics kept

    net, _ = wiring.load_model(run / "best.pth", torch.device("cpu"))
    args = options.parse_args(["--data-folder", str(json.loads((run / "args.json").read_text())["data_folder"])])
    dataset = wiring.build_dataset(args, "select", net.modality, args.data_folder)
    for record_ in dataset.samples:
        png = pred_dir / Path(record_.rgb_path).name  # KITTI: named like the input image
        index = dataset.samples.index(record_)
        pred = wiring.predict_batch(net, default_collate([dataset[index]]), torch.device("cpu"))[0, 0].numpy()
        assert np.abs(read_depth_png(png) - pred).max() <= 1 / 256
    assert len(list(pred_dir.glob("*.png"))) == len(dataset)
    gt_metrics = record["results"]["model"]["gt"]
    assert gt_metrics["n_images"] == len(dataset) and gt_metrics["rmse"] > 0
    # the reported metrics are the devkit's on the saved PNGs (read back, holes filled its way)
    from metrics import MetricAccumulator, devkit_fill
    on_files = MetricAccumulator()
    for index, record_ in enumerate(dataset.samples):
        saved = read_depth_png(pred_dir / Path(record_.rgb_path).name)
        on_files.add(devkit_fill(saved), dataset[index]["gt"][0].numpy())
    for key in ("rmse", "mae", "irmse", "imae"):
        assert on_files.mean()[key] == pytest.approx(gt_metrics[key], rel=1e-6), key


def _check_test_submission(run: Path, root: Path, tmp_path: Path) -> None:
    submission = tmp_path / "submission"
    assert main.main(["--evaluate", str(run / "best.pth"), "--test", "--save-pred", str(submission),
                      "-w", "0", "--no-progress", "--cpu"]) == 0
    inputs = sorted(p.name for p in (root / "depth_selection/test_depth_completion_anonymous/velodyne_raw").glob("*.png"))
    assert sorted(p.name for p in submission.glob("*.png")) == inputs
    first = read_depth_png(submission / inputs[0])
    assert first.min() >= 0.9 - 1 / 256  # tau clipping: every pixel has a prediction


def _check_predict(run: Path, root: Path, tmp_path: Path) -> None:
    """--predict on folders (paired by stem, KITTI selection naming) and on single files."""
    selection = root / "depth_selection" / "val_selection_cropped"
    out = tmp_path / "predict"
    assert main.main(["--predict", str(run / "best.pth"), "--rgb", str(selection / "image"),
                      "--sparse", str(selection / "velodyne_raw"), "--intrinsics", str(selection / "intrinsics"),
                      "--out", str(out), "--ply", "ascii", "--cpu"]) == 0
    stems = sorted(p.stem for p in (selection / "image").glob("*.png"))
    for stem in stems:
        depth = read_depth_png(out / f"{stem}_depth.png")
        assert (out / f"{stem}_depth_color.png").is_file()
        ply = out / f"{stem}.ply"
        assert visualize.read_ply_vertex_count(ply) == depth.size  # every pixel has depth >= tau
        lines = ply.read_text().splitlines()
        assert len(lines) == lines.index("end_header") + 1 + depth.size
        x, y, z, r, g, b = lines[lines.index("end_header") + 1].split()
        assert abs(float(z) - depth[0, 0]) <= 1 / 256 and 0 <= int(r) <= 255

    # single files of any name, a 9-number K file, a depth limit on the point cloud
    stem = stems[0]
    K = np.loadtxt(selection / "intrinsics" / f"{stem}.txt").reshape(3, 3)
    single = tmp_path / "single"
    sparse = next((selection / "velodyne_raw").glob("*.png"))
    assert main.main(["--predict", str(run / "best.pth"), "--rgb", str(selection / "image" / f"{stem}.png"),
                      "--sparse", str(sparse), "--intrinsics", str(selection / "intrinsics" / f"{stem}.txt"),
                      "--out", str(single), "--ply-max-depth", "20", "--cpu"]) == 0
    net, _ = wiring.load_model(run / "best.pth", torch.device("cpu"))
    from dataloaders.depth_io import read_rgb
    depth = predict.predict_sample(net, read_rgb(selection / "image" / f"{stem}.png"), read_depth_png(sparse),
                                torch.device("cpu"))
    points, used = visualize.backproject(depth, K, max_depth=20)
    assert visualize.read_ply_vertex_count(single / f"{stem}.ply") == int(((depth > 0) & (depth <= 20)).sum())
    assert len(points) == used.sum()


# ============================================================================ evaluation, by hand

class ConstantNet(nn.Module):
    """Predicts ``value`` metres everywhere (input d)."""
    modality = "d"

    def __init__(self, value: float):
        super().__init__()
        self.value = value

    def forward(self, batch):
        return torch.full_like(batch["d"], self.value)


def test_evaluation_matches_hand_computed_metrics():
    # image 0: GT 1 m and 4 m in row 2 (rows 0-1 above it: the top region), prediction 2 m
    gt0 = torch.zeros(1, 1, 4, 5)
    gt0[0, 0, 2, 0], gt0[0, 0, 2, 1] = 1.0, 4.0
    # image 1: GT 2 m everywhere in rows 1-3 -> zero error; its top region is row 0
    gt1 = torch.zeros(1, 1, 4, 5)
    gt1[0, 0, 1:] = 2.0
    dense = torch.full((2, 1, 4, 5), 3.0)
    batch = {"d": torch.ones(2, 1, 4, 5), "gt": torch.cat([gt0, gt1]), "gt_dense": dense, "name": ["a", "b"]}
    results = evaluate.evaluate_loader(ConstantNet(2.0), [batch], torch.device("cpu"))["model"]
    rmse0 = math.sqrt((1.0 ** 2 + 2.0 ** 2) / 2) * 1000
    irmse0 = math.sqrt((500.0 ** 2 + 250.0 ** 2) / 2)  # 1/gt - 1/pred in 1/km: 500, -250
    gt = results["gt"]
    assert gt["n_images"] == 2
    assert gt["rmse"] == pytest.approx(rmse0 / 2) and gt["mae"] == pytest.approx(1500 / 2)
    assert gt["irmse"] == pytest.approx(irmse0 / 2) and gt["imae"] == pytest.approx(375 / 2)
    assert gt["delta1"] == pytest.approx((0 + 1) / 2)  # 2/1 and 4/2 both fail 1.25; image 1 is exact
    assert results["dense"]["rmse"] == pytest.approx(1000.0) and results["dense"]["n_pixels"] == 40
    top = results["top"]
    assert top["n_pixels"] == 2 * 5 + 1 * 5 and top["mae"] == pytest.approx(1000.0)


def test_top_region_mask_is_above_the_first_gt_row():
    gt = torch.zeros(3, 1, 5, 2)
    gt[0, 0, 3, 1] = 7.0
    gt[1, 0, 0, 0] = 7.0  # GT in the first row: no top region
    mask = evaluate.top_region_mask(gt)  # image 2 has no GT at all: no top region either
    assert mask.shape == gt.shape
    assert mask[0, 0, :, 0].tolist() == [True, True, True, False, False]
    assert not mask[1].any() and not mask[2].any()

def test_see_through_points_are_held_out_points_behind_a_nearer_one():
    sparse = torch.zeros(1, 1, 9, 9)
    sparse[0, 0, 4, 2] = 5.0  # a near surface
    heldout = torch.zeros(1, 1, 9, 9)
    heldout[0, 0, 4, 4] = 30.0  # 2 px from it, 25 m behind: seen through
    heldout[0, 0, 4, 8] = 30.0  # 6 px away: outside the 7 x 7 window, in view
    heldout[0, 0, 6, 2] = 6.0  # behind it by 1 m only: in view
    mask = evaluate.see_through_mask(sparse, heldout)
    assert mask.nonzero().tolist() == [[0, 0, 4, 4]]
    # the held-out points themselves count as the nearer surface too
    assert evaluate.see_through_mask(torch.zeros_like(sparse), heldout).nonzero().tolist() == [[0, 0, 4, 4]]


def test_held_out_lidar_is_also_scored_in_view_and_seen_through():
    sparse = torch.zeros(1, 1, 9, 9)
    sparse[0, 0, 4, 2] = 5.0
    heldout = torch.zeros(1, 1, 9, 9)
    heldout[0, 0, 4, 4], heldout[0, 0, 4, 8] = 30.0, 8.0
    batch = {"d": sparse, "gt": heldout, "name": ["a"]}
    results = evaluate.evaluate_loader(ConstantNet(6.0), [batch], torch.device("cpu"), split_see_through=True)
    model = results["model"]
    assert model["see_through"]["n_pixels"] == 1 and model["see_through"]["mae"] == pytest.approx(24000.0)
    assert model["in_view"]["n_pixels"] == 1 and model["in_view"]["mae"] == pytest.approx(2000.0)
    assert model["gt"]["n_pixels"] == 2 and model["gt"]["mae"] == pytest.approx(13000.0)
    assert set(evaluate.evaluate_loader(ConstantNet(6.0), [batch], torch.device("cpu"))["model"]) == {"gt"}



def test_save_pred_png_round_trip(tmp_path):
    prediction = torch.tensor([[[[0.9, 12.3456], [80.0, 255.9]]]])
    batch = {"d": torch.ones(1, 1, 2, 2), "name": ["drive/image_02/0000000005"]}

    class Fixed(ConstantNet):
        def forward(self, b):
            return prediction.clone()

    evaluate.evaluate_loader(Fixed(0), [batch], torch.device("cpu"), save_pred=tmp_path, with_metrics=False)
    saved = read_depth_png(tmp_path / "drive/image_02/0000000005.png")
    assert np.abs(saved - prediction[0, 0].numpy()).max() <= 1 / 512 + 1e-6


# ============================================================================ bad input

def test_missing_checkpoint_is_named(tmp_path, capsys):
    missing = tmp_path / "nowhere" / "best.pth"
    for argv in (["--evaluate", str(missing)],
                 ["--predict", str(missing), "--rgb", "x.png", "--out", str(tmp_path)],
                 ["--resume", str(missing)]):
        assert main.main(argv) == 2
        assert str(missing) in capsys.readouterr().err


def test_not_a_checkpoint_is_refused(tmp_path, capsys):
    bogus = tmp_path / "bogus.pth"
    torch.save({"weights": torch.zeros(2)}, bogus)
    assert main.main(["--evaluate", str(bogus)]) == 2
    assert "not a checkpoint" in capsys.readouterr().err


def test_predict_rejects_mismatched_inputs(tmp_path, capsys):
    net = DepthCompletionNet("rgbd", 18, width=16)
    ckpt = tmp_path / "net.pth"
    helper.save_checkpoint(ckpt, {"model": net.state_dict(), "model_config": net.to_config()})
    write_rgb(tmp_path / "a.png", np.zeros((8, 12, 3), np.uint8))
    write_depth_png(tmp_path / "a_lidar.png", np.ones((8, 10), np.float32))
    (tmp_path / "K.txt").write_text("10 0 6 0 10 4 0 0 1\n")
    base = ["--predict", str(ckpt), "--out", str(tmp_path / "out"), "--intrinsics", str(tmp_path / "K.txt")]
    assert main.main(base + ["--rgb", str(tmp_path / "a.png"), "--sparse", str(tmp_path / "a_lidar.png")]) == 2
    err = capsys.readouterr().err
    assert "a.png" in err and "a_lidar.png" in err and "must match" in err
    assert main.main(base + ["--rgb", str(tmp_path / "a.png")]) == 2  # rgbd network, no --sparse
    assert "--sparse" in capsys.readouterr().err


def test_predict_pads_odd_sizes(tmp_path):
    net = DepthCompletionNet("d", 18, width=8)
    sparse = np.zeros((37, 53), np.float32)
    sparse[::5, ::7] = 10.0
    depth = predict.predict_sample(net.eval(), None, sparse, torch.device("cpu"))
    assert depth.shape == (37, 53) and depth.min() >= 0.9 - 1e-6


def test_predict_intrinsics_sources(tmp_path):
    from dataloaders.calibration import write_cam_to_cam
    P = np.array([[700.0, 0, 600.5, 45.0], [0, 700.0, 170.2, 0], [0, 0, 1, 0]])
    calib = tmp_path / "calib_cam_to_cam.txt"
    write_cam_to_cam(calib, {0: P, 2: P}, (375, 1242))
    assert np.allclose(predict.read_predict_intrinsics(calib, "any", "image_02"), P[:, :3])
    folder = tmp_path / "intrinsics"
    folder.mkdir()
    (folder / "frame7.txt").write_text("5 0 3 0 6 2 0 0 1\n")
    assert predict.read_predict_intrinsics(folder, "frame7", "image_02")[1, 1] == 6
    with pytest.raises(wiring.InputError, match="frame8.txt"):
        predict.read_predict_intrinsics(folder, "frame8", "image_02")


def test_bare_predict_uses_the_shipped_checkpoint(tmp_path, capsys):
    """--predict without CKPT: the shipped LiDAR-only checkpoint, whatever the working folder."""
    assert options.SHIPPED_CHECKPOINT.is_file()
    args = options.parse_args(["--predict", "--sparse", "x.png", "--out", "out"])
    assert args.predict == options.SHIPPED_CHECKPOINT
    sparse = np.zeros((24, 40), np.float32)
    sparse[::4, ::3] = 12.0
    write_depth_png(tmp_path / "a_lidar.png", sparse)
    assert main.main(["--predict", "--sparse", str(tmp_path / "a_lidar.png"), "--out", str(tmp_path / "out"),
                      "--cpu"]) == 0
    depth = read_depth_png(tmp_path / "out" / "a_lidar_depth.png")
    assert depth.shape == (24, 40) and np.all(np.abs(depth - 12.0) < 0.5)  # a plane stays a plane
    assert main.main(["--predict", "--out", str(tmp_path / "out")]) == 2
    assert "takes input 'd': give --sparse" in capsys.readouterr().err


def test_predict_without_intrinsics_writes_the_depth_pngs(tmp_path, capsys):
    net = DepthCompletionNet("rgbd", 18, width=8)
    ckpt = tmp_path / "net.pth"
    helper.save_checkpoint(ckpt, {"model": net.state_dict(), "model_config": net.to_config()})
    write_rgb(tmp_path / "a.png", np.full((24, 40, 3), 90, np.uint8))
    sparse = np.zeros((24, 40), np.float32)
    sparse[::4, ::3] = 12.0
    write_depth_png(tmp_path / "a_lidar.png", sparse)
    out = tmp_path / "out"
    assert main.main(["--predict", str(ckpt), "--rgb", str(tmp_path / "a.png"),
                      "--sparse", str(tmp_path / "a_lidar.png"), "--out", str(out), "--color-bar", "--cpu"]) == 0
    printed = capsys.readouterr().out
    assert "no --intrinsics" in printed and "colour 0-12 m" in printed
    assert read_depth_png(out / "a_depth.png").shape == (24, 40)
    assert not list(out.glob("*.ply"))
    from dataloaders.depth_io import read_rgb
    coloured = read_rgb(out / "a_depth_color.png")
    assert coloured.shape[1] == 40 and coloured.shape[0] > 24  # the colour bar below the image
    with pytest.raises(SystemExit) as exit_info:
        main.main(["--evaluate", str(ckpt), "--color-bar"])  # --predict only
    assert exit_info.value.code == 2 and "--color-bar is only used with --predict" in capsys.readouterr().err


@pytest.mark.parametrize("argv, message", [
    (["--evaluate", "x.pth", "--test", "--baselines"], "--baselines scores the classical fills against the GT"),
    (["--evaluate", "x.pth", "--test", "--max-val-samples", "3"], "--max-val-samples would leave frames out"),
    (["--ply-max-depth", "40"], "--ply-max-depth is only used with --predict"),
    (["-m", "sparse", "--drop-loss", "dropped"], "--drop-loss dropped scores the points hidden by --drop-input-points"),
    (["-m", "dense+photo", "--drop-input-points", "0.3", "--drop-loss", "dropped"], "it needs -m sparse or sparse+photo"),
])
def test_options_that_would_be_silently_ignored_are_refused(argv, message, capsys):
    with pytest.raises(SystemExit) as exit_info:
        options.parse_args(argv)
    assert exit_info.value.code == 2 and message in capsys.readouterr().err


def test_photometric_switches_without_a_photometric_term_warn():
    with pytest.warns(UserWarning, match="--photo-ssim, --photo-automask has no effect with --train-mode dense"):
        options.parse_args(["-m", "dense", "--photo-ssim", "--photo-automask"])
    with pytest.warns(UserWarning, match="--photo-region, --photo-min-parallax has no effect with --train-mode sparse"):
        options.parse_args(["-m", "sparse", "--photo-region", "above-lidar", "--photo-min-parallax", "2"])
    with pytest.warns(UserWarning, match="--sparse-outlier-removal has no effect with --train-mode dense"):
        options.parse_args(["-m", "dense", "--sparse-outlier-removal"])
    args = options.parse_args(["-m", "sparse", "--drop-input-points", "0.3", "--drop-loss", "dropped"])
    assert args.drop_loss == "dropped"


def test_predict_honours_amp_and_channels_last(tmp_path, capsys):
    """--amp / --channels-last were accepted by --predict and ignored: bf16 now changes the result a little."""
    torch.manual_seed(0)
    net = DepthCompletionNet("d", 18, width=8, init_std=0.1)
    ckpt = tmp_path / "net.pth"
    helper.save_checkpoint(ckpt, {"model": net.state_dict(), "model_config": net.to_config()})
    sparse = np.zeros((24, 40), np.float32)
    sparse[::4, ::3] = 12.0
    write_depth_png(tmp_path / "a_lidar.png", sparse)
    depths = []
    for name, extra in (("plain", []), ("bf16", ["--amp", "bf16", "--channels-last"])):
        assert main.main(["--predict", str(ckpt), "--sparse", str(tmp_path / "a_lidar.png"), "--out",
                          str(tmp_path / name), "--cpu", *extra]) == 0
        depths.append(read_depth_png(tmp_path / name / "a_lidar_depth.png"))
    assert not np.array_equal(*depths) and np.abs(depths[0] - depths[1]).max() < 0.05 * depths[0].max()
    capsys.readouterr()
    assert main.main(["--predict", str(ckpt), "--sparse", str(tmp_path / "a_lidar.png"), "--out",
                      str(tmp_path / "fp16"), "--cpu", "--amp", "fp16"]) == 2
    assert "--amp fp16 needs CUDA" in capsys.readouterr().err and not (tmp_path / "fp16").exists()


def test_evaluate_bad_data_and_output_folders_are_one_line_errors(tiny_root, tmp_path, capsys):
    """A corrupt data file (8-bit GT, truncated LiDAR PNG, garbage intrinsics) and an output path that is a file
    stop --evaluate with one line naming it (rc 2), the output folders before the evaluation runs."""
    import shutil
    net = DepthCompletionNet("d", 18, width=8, scaffold="ipbasic")
    ckpt = tmp_path / "net.pth"
    helper.save_checkpoint(ckpt, {"model": net.state_dict(), "model_config": net.to_config()})
    selection = "depth_selection/val_selection_cropped"
    base = ["--evaluate", str(ckpt), "--no-progress", "--cpu", "-w", "0", "--eval-out", str(tmp_path / "ev")]
    cases = {"gt": ("groundtruth_depth", lambda f: write_rgb(f, np.zeros((8, 8, 3), np.uint8)), "must be 16-bit"),
             "lidar": ("velodyne_raw", lambda f: f.write_bytes(f.read_bytes()[:40]), "cannot decode depth PNG"),
             "K": ("intrinsics", lambda f: f.write_text("garbage 1 2"), "intrinsics must be 9 numbers")}
    for name, (folder, damage, message) in cases.items():
        root = tmp_path / name
        shutil.copytree(tiny_root, root)
        victim = sorted((root / selection / folder).iterdir())[-1]
        damage(victim)
        capsys.readouterr()
        assert main.main(base + ["--data-folder", str(root)]) == 2, name
        err = capsys.readouterr().err.strip()
        assert message in err and victim.name in err and len(err.splitlines()) == 1 and "Traceback" not in err
    a_file = tmp_path / "a_file"
    a_file.write_text("keep me")
    for flag in ("--eval-out", "--save-pred"):
        assert main.main(base + ["--data-folder", str(tiny_root), flag, str(a_file)]) == 2
        captured = capsys.readouterr()
        assert f"cannot write in {a_file}" in captured.err and "evaluating" not in captured.out
    assert a_file.read_text() == "keep me"


def test_predict_and_evaluate_refuse_the_options_they_would_ignore(tiny_root, tmp_path, capsys):
    """A network option that disagrees with the checkpoint, or a dataset / training option with --predict, was
    accepted and ignored; now one line names it (rc 2) before anything is written."""
    net = DepthCompletionNet("d", 18, width=8, scaffold="ipbasic")
    ckpt = tmp_path / "net.pth"
    helper.save_checkpoint(ckpt, {"model": net.state_dict(), "model_config": net.to_config()})
    sparse = np.zeros((24, 40), np.float32)
    sparse[::4, ::3] = 12.0
    write_depth_png(tmp_path / "a_lidar.png", sparse)
    predict_argv = ["--predict", str(ckpt), "--sparse", str(tmp_path / "a_lidar.png"), "--out", str(tmp_path / "out"),
                    "--cpu"]
    for extra, message in ((["-i", "rgbd"], "--input rgbd disagrees with --predict"),
                           (["--width", "16"], "--width 16 disagrees with --predict"),
                           (["--scaffold", "none"], "--scaffold none disagrees"),
                           (["--min-depth", "5"], "--min-depth 5.0 disagrees"),
                           (["--data-folder", str(tiny_root)], "--data-folder: not used by --predict"),
                           (["--resume", str(ckpt)], "--resume: not used by --predict"),
                           (["-c", "l1", "--w-photo", "10"], "--criterion, --w-photo: not used by --predict")):
        assert main.main(predict_argv + extra) == 2, extra
        assert message in capsys.readouterr().err
    assert not (tmp_path / "out").exists()
    assert main.main(predict_argv + ["--width", "8", "-i", "d", "--layers", "18"]) == 0  # agreeing: fine
    evaluate_argv = ["--evaluate", str(ckpt), "--data-folder", str(tiny_root), "--cpu", "--no-progress", "-w", "0",
                     "--eval-out", str(tmp_path / "ev")]
    assert main.main(evaluate_argv + ["--width", "64"]) == 2
    assert "--width 64 disagrees with --evaluate" in capsys.readouterr().err and not (tmp_path / "ev").exists()


def test_predict_refuses_unpaired_lidar_and_a_calibration_of_another_image_size(tmp_path, capsys):
    net = DepthCompletionNet("d", 18, width=8, scaffold="ipbasic")
    ckpt = tmp_path / "net.pth"
    helper.save_checkpoint(ckpt, {"model": net.state_dict(), "model_config": net.to_config()})
    rgb, lidar = tmp_path / "rgb", tmp_path / "lidar"
    rgb.mkdir()
    lidar.mkdir()
    sparse = np.zeros((24, 40), np.float32)
    sparse[::4, ::3] = 12.0
    for name in ("a", "b"):
        write_rgb(rgb / f"{name}.png", np.full((24, 40, 3), 90, np.uint8))
        write_depth_png(lidar / f"{name}.png", sparse)
    write_depth_png(lidar / "c.png", sparse)  # no image: it used to be left out without a word
    argv = ["--predict", str(ckpt), "--rgb", str(rgb), "--sparse", str(lidar), "--out", str(tmp_path / "out"), "--cpu"]
    assert main.main(argv) == 2
    assert f"--sparse {lidar / 'c.png'} has no image with the same name" in capsys.readouterr().err
    (lidar / "c.png").unlink()
    assert main.main(["--predict", str(ckpt), "--rgb", str(lidar / "a.png"), "--sparse", str(lidar / "b.png"),
                      "--out", str(tmp_path / "out"), "--cpu"]) == 2  # the two mixed up
    assert "a depth map rather than a camera image" in capsys.readouterr().err
    from dataloaders.calibration import write_cam_to_cam
    K = np.array([[30.0, 0, 20], [0, 30, 12], [0, 0, 1]])
    calib = tmp_path / "calib_cam_to_cam.txt"
    write_cam_to_cam(calib, {2: np.hstack([K, np.zeros((3, 1))])}, (48, 80))  # the uncropped image: 48 x 80
    assert main.main(argv + ["--intrinsics", str(calib), "--camera", "image_02"]) == 2
    assert "its image_02 image is 48x80 (S_rect), but" in capsys.readouterr().err
    write_cam_to_cam(calib, {2: np.hstack([K, np.zeros((3, 1))])}, (24, 40))
    write_depth_png(lidar / "b.png", np.zeros((24, 40), np.float32))
    assert main.main(argv + ["--intrinsics", str(calib), "--camera", "image_02"]) == 0
    captured = capsys.readouterr()
    assert f"warning: {lidar / 'b.png'} holds no LiDAR point" in captured.err
    assert (tmp_path / "out" / "a.ply").is_file() and (tmp_path / "out" / "b_depth.png").is_file()


def test_comparison_grid_has_titles_and_a_colour_bar_in_metres():
    rows = [{"rgb": torch.full((3, 32, 96), 128.0), "d": torch.zeros(1, 32, 96),
             "pred": torch.full((1, 32, 96), 5.0), "gt": None}]
    grid = visualize.comparison_grid(rows, 40.0, titles=("image", "LiDAR", "prediction", "dense GT"))
    plain = visualize.colorize_depth(np.full((32, 96), 5.0, np.float32), 40.0)
    assert grid.shape[1] == 4 * 96 + 3 * 2 and grid.shape[0] > 32 + 16  # a title row above, a colour bar below
    body = [y for y in range(grid.shape[0]) if np.array_equal(grid[y, 2 * 98:2 * 98 + 96], plain[0])]
    assert len(body) == 32  # the prediction tile, unchanged
    bar = visualize.color_bar(200, 40.0)
    row = bar[bar.shape[0] // 4 + 2]  # a row through the strip
    near, far = visualize.colorize_depth(np.array([[0.1, 39.9]], np.float32), 40.0)[0]
    strip = row[(row != 255).any(axis=1)]
    assert np.abs(strip[0].astype(int) - near).max() <= 20 and np.abs(strip[-1].astype(int) - far).max() <= 20
    assert (bar[-bar.shape[0] // 2:] < 128).any()  # the labels below


def test_data_setup_says_whether_it_generates_or_reuses(tmp_path, monkeypatch, capsys):
    import synthetic
    calls = []
    monkeypatch.setattr(synthetic, "ensure_synthetic_dataset",
                        lambda cache_dir, progress=False: calls.append(progress) or tmp_path / "set")
    args = options.parse_args(["--cache-dir", str(tmp_path)])
    for ready, expected in ((False, "generating it now"), (True, "reusing it")):
        monkeypatch.setattr(synthetic, "synthetic_dataset_status", lambda cache_dir: (tmp_path / "set", ready))
        assert wiring.resolve_data_folder(args) == tmp_path / "set"
        out = capsys.readouterr().out
        assert expected in out and str(tmp_path / "set") in out
    assert calls == [True, False]  # a progress bar only while generating


def test_a_crop_larger_than_the_images_is_refused_before_training(tiny_root, tmp_path, capsys):
    results = tmp_path / "results"
    assert main.main(tiny_args(tiny_root, results, "-m", "dense", "-i", "d", "--width", "8", "--epochs", "1",
                               "--crop", "40", "64", "--no-tensorboard", "--run-name", "big")) == 2
    err = capsys.readouterr().err
    assert "--crop 40 64: the select image" in err and "is 32 x 128 pixels" in err
    assert not (results / "big" / "last.pth").exists()


def test_final_eval_scores_the_split_and_the_thinned_lidar_that_val_csv_scored(tiny_root, tmp_path, capsys):
    """A run validated on --val full with --sparsify: --final-eval and a plain --evaluate score the same frames
    with the same thinned LiDAR (they used to score the selection with the whole scan)."""
    results = tmp_path / "results"
    assert main.main(tiny_args(tiny_root, results, "-m", "dense", "-i", "d", "--width", "8", "--epochs", "1",
                               "-b", "2", "--max-train-samples", "2", "--max-val-samples", "2", "--val", "full",
                               "--sparsify", "beams:4", "--scaffold", "ipbasic", "--no-tensorboard", "--run-name", "thin",
                               "--final-eval", "best")) == 0
    run = results / "thin"
    val_rmse = float(helper.CsvLog(run / "val.csv").read()[-1]["rmse"])
    record = json.loads((run / "eval_best_val.json").read_text())
    assert record["split"] == "val" and record["results"]["model"]["gt"]["rmse"] == pytest.approx(val_rmse, rel=1e-4)
    assert not (run / "eval_best_select.json").exists()
    capsys.readouterr()
    evaluate_argv = ["--evaluate", str(run / "best.pth"), "-w", "0", "--no-progress", "--cpu", "--max-val-samples", "2"]
    assert main.main(evaluate_argv + ["--sparsify", "beams:16"]) == 0  # given explicitly: wins (all 16 lines)
    assert json.loads((run / "eval_best_val.json").read_text())["results"]["model"]["gt"]["rmse"] != \
        pytest.approx(val_rmse, rel=1e-4)
    capsys.readouterr()
    before = (run / "eval_best_val.json").read_text()
    assert main.main(evaluate_argv + ["--sparsify", "beams:64"]) == 2  # more lines than the tiny world's LiDAR
    err = capsys.readouterr().err
    assert "--sparsify beams:64: the LiDAR of this data has only 16 scan lines" in err and "Traceback" not in err
    assert (run / "eval_best_val.json").read_text() == before


def test_final_eval_and_evaluate_inherit_the_crop(tiny_root, tmp_path, capsys):
    results = tmp_path / "results"
    assert main.main(tiny_args(tiny_root, results, "-m", "dense", "-i", "d", "--width", "8", "--epochs", "1",
                               "-b", "2", "--max-train-samples", "2", "--max-val-samples", "2", "--crop", "32", "64",
                               "--no-tensorboard", "--run-name", "crop", "--final-eval", "best")) == 0
    assert not (results / "crop" / "eval_last_select.json").exists()
    out = capsys.readouterr().out
    record = json.loads((results / "crop" / "eval_best_select.json").read_text())
    assert record["image_size"] == "32 x 64 pixels" and "devkit metrics on select, 32 x 64 pixels" in out
    evaluate_argv = ["--evaluate", str(results / "crop" / "best.pth"), "-w", "0", "--no-progress", "--cpu",
                     "--max-val-samples", "2"]
    assert main.main(evaluate_argv) == 0
    assert json.loads((results / "crop" / "eval_best_select.json").read_text())["image_size"] == "32 x 64 pixels"
    assert main.main(evaluate_argv + ["--crop", "32", "96"]) == 0  # given explicitly: wins
    assert json.loads((results / "crop" / "eval_best_select.json").read_text())["image_size"] == "32 x 96 pixels"
    assert main.main(evaluate_argv + ["--crop", "0", "0"]) == 0  # the loader's default: the whole 32 x 128 frame
    assert json.loads((results / "crop" / "eval_best_select.json").read_text())["image_size"] == "32 x 128 pixels"
    with pytest.raises(SystemExit):
        main.main(evaluate_argv + ["--crop", "0", "64"])
    assert "--crop sizes must be >= 1" in capsys.readouterr().err


def test_options_of_a_resumed_run_are_checked_against_its_mode_not_the_defaults():
    """-m is the checkpoint's on --resume: --drop-loss dropped (a sparse run's) is not refused for -m dense."""
    args = options.parse_args(["--resume", "r/last.pth", "--drop-loss", "dropped"])
    assert args.drop_loss == "dropped"
    import warnings
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        options.parse_args(["--resume", "r/last.pth", "--photo-min-reproj"])  # no "no effect with dense" warning


def test_evaluate_keeps_the_val_split_of_a_run_on_the_embedded_synthetic_set():
    """No --data-folder (the embedded set): the run's --val full is still its own data's split."""
    saved = helper.to_jsonable(vars(options.parse_args(["-m", "sparse+photo", "--val", "full", "--seed", "3"])))
    argv = ["--evaluate", "x.pth", "--baselines"]
    merged = evaluate._inherit_data_options(options.parse_args(argv), saved, options.explicit_options(argv))
    assert merged.val == "full" and merged.seed == 3
    argv = ["--evaluate", "x.pth", "--data-folder", "/data/kitti"]  # other data: the layout's default split
    merged = evaluate._inherit_data_options(options.parse_args(argv), saved, options.explicit_options(argv))
    assert merged.val == "select"


def test_a_warning_is_one_line(tmp_path):
    """Python's default format prints the source line of the call after the message."""
    import subprocess
    import sys
    done = subprocess.run([sys.executable, "main.py", "-m", "dense", "--w-smooth", "0.5", "--cpu", "--data-folder",
                           str(tmp_path / "none")], cwd=Path(__file__).resolve().parents[1], capture_output=True,
                          text=True, timeout=120)
    lines = done.stderr.strip().splitlines()
    assert done.returncode == 2 and len(lines) == 2, done.stderr
    assert "UserWarning: --w-smooth 0.5 has no effect with --train-mode dense" in lines[0]
    assert lines[1].startswith("main.py: error: --data-folder")
