"""Deployment: ``scripts/export_model.py`` writes a ``torch.export`` program (and, with requirements-export.txt,
an ONNX model) whose ``forward(rgb, sparse)`` includes the scaffold fill, and that equals ``main.py --predict``
on real KITTI frames (|diff| <= 1 cm on >= 99.9 % of the pixels) at their own sizes, for each shipped checkpoint.
"""
from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest
import torch

import deploy
import helper
import main
from dataloaders.depth_io import read_depth_png, read_rgb, write_depth_png, write_rgb
from model import DepthCompletionNet
from scripts import export_model
from tests.conftest import REPO_ROOT, realdata

pytestmark = pytest.mark.usefixtures("one_thread")

CHECKPOINTS = sorted((REPO_ROOT / "checkpoints").glob("*.pth"))
HAVE_ONNX = all(importlib.util.find_spec(name) for name in ("onnx", "onnxscript", "onnxruntime"))


def tiny_checkpoint(path: Path, modality: str = "gd", scaffold: str = "nearest", **kwargs) -> Path:
    torch.manual_seed(0)
    net = DepthCompletionNet(modality, 18, width=8, init_std=0.1, scaffold=scaffold, **kwargs)
    with torch.no_grad():
        net.convtf[0].weight.normal_(0, 0.05)  # a network that moves off its scaffold
    helper.save_checkpoint(path, {"model": net.state_dict(), "model_config": net.to_config()})
    return path


def test_a_tiny_export_equals_predict_at_two_sizes(tmp_path):
    """A grey + depth network with the nearest-fill scaffold: the exported program at two sizes it was not
    traced at equals main.py --predict's depth PNG (OpenCV fill) on the same files."""
    checkpoint = tiny_checkpoint(tmp_path / "net.pth")
    assert export_model.main([str(checkpoint), "--out", str(tmp_path / "m.pt2")]) == 0
    program = torch.export.load(str(tmp_path / "m.pt2")).module()
    rng = np.random.default_rng(0)
    for height, width in ((48, 160), (61, 99)):
        sparse = np.where(rng.random((height, width)) < 0.08, rng.uniform(3, 40, (height, width)), 0).astype(np.float32)
        sparse[: height // 4] = 0  # rows above the LiDAR
        rgb = rng.integers(0, 255, (height, width, 3), dtype=np.uint8)
        write_depth_png(tmp_path / f"s{height}.png", sparse)
        write_rgb(tmp_path / f"i{height}.png", rgb)
        sparse = read_depth_png(tmp_path / f"s{height}.png")
        out = tmp_path / f"out{height}"
        assert main.main(["--predict", str(checkpoint), "--rgb", str(tmp_path / f"i{height}.png"), "--sparse",
                          str(tmp_path / f"s{height}.png"), "--out", str(out), "--cpu"]) == 0
        predicted = read_depth_png(out / f"i{height}_depth.png")
        with torch.no_grad():
            exported = program(torch.from_numpy(rgb.transpose(2, 0, 1).astype(np.float32))[None],
                               torch.from_numpy(sparse)[None, None])[0, 0].numpy()
        assert exported.shape == (height, width)
        assert np.abs(exported - predicted).max() <= 0.5 / 256 + 1e-3  # the PNG's rounding


def test_an_export_takes_a_batch_and_ignores_the_image_of_a_depth_network(tmp_path):
    checkpoint = tiny_checkpoint(tmp_path / "d.pth", modality="d", scaffold="ipbasic", scaffold_head="select")
    module = deploy.load_deployed(checkpoint)
    program = deploy.export_program(module).module()
    rgb, sparse = deploy.example_inputs(50, 70, n_batch=3)
    with torch.no_grad():
        assert torch.equal(program(rgb, sparse), module(rgb, sparse))
        assert torch.equal(program(torch.zeros_like(rgb), sparse), program(rgb, sparse))
        one = program(rgb[1:2], sparse[1:2])
    assert torch.allclose(one, module(rgb, sparse)[1:2], atol=1e-5)


def test_bad_export_arguments_are_one_line(tmp_path, capsys):
    assert export_model.main([str(tmp_path / "none.pth"), "--out", str(tmp_path / "m.pt2")]) == 2
    assert "none.pth" in capsys.readouterr().err
    (tmp_path / "folder").mkdir()
    assert export_model.main([str(CHECKPOINTS[0]), "--out", str(tmp_path / "folder")]) == 2
    assert "is a folder" in capsys.readouterr().err
    keep = tiny_checkpoint(tmp_path / "rgb.pth", modality="rgb", scaffold="none")
    assert export_model.main([str(keep), "--out", str(tmp_path / "m.pt2"), "--keep-lidar"]) == 2
    assert "--keep-lidar needs a network that takes the LiDAR" in capsys.readouterr().err
    assert not (tmp_path / "m.pt2").exists()


def _real_frames():
    """(rgb path, sparse path) of a 352 x 1216 val_selection crop and a full 375 x 1242 val frame."""
    root = realdata("kitti_dc_gt")
    crop = root / "depth_selection" / "val_selection_cropped"
    sparse_crop = sorted((crop / "velodyne_raw").glob("*.png"))[0]
    image_crop = crop / "image" / sparse_crop.name.replace("_velodyne_raw_", "_image_")
    sparse_full = sorted((root / "data_depth_velodyne" / "val").glob("*/proj_depth/velodyne_raw/image_02/*.png"))[0]
    drive = sparse_full.parts[-5]
    date = drive[:10]
    image_full = (root / "kitti_raw" / date / drive / "image_02" / "data" / sparse_full.name)
    return [(image_crop, sparse_crop), (image_full, sparse_full)]


def _agreement(program, checkpoint: Path, frames, tmp_path: Path, keep_lidar: bool) -> list[float]:
    """Per frame: the share of pixels where the program and main.py --predict agree within 1 cm."""
    shares = []
    for index, (image, sparse_path) in enumerate(frames):
        out = tmp_path / f"pred{index}"
        argv = ["--predict", str(checkpoint), "--rgb", str(image), "--sparse", str(sparse_path), "--out", str(out),
                "--cpu"] + (["--keep-lidar"] if keep_lidar else [])
        assert main.main(argv) == 0
        predicted = read_depth_png(out / f"{image.stem}_depth.png")
        rgb, sparse = read_rgb(image), read_depth_png(sparse_path)
        with torch.no_grad():
            exported = program(torch.from_numpy(rgb.transpose(2, 0, 1).astype(np.float32))[None],
                               torch.from_numpy(sparse)[None, None])
        exported = np.asarray(exported)[0, 0]
        assert exported.shape == predicted.shape == sparse.shape
        shares.append(float(np.mean(np.abs(exported - predicted) <= 0.01)))
    return shares


@pytest.mark.parametrize("checkpoint", CHECKPOINTS, ids=lambda path: path.stem)
def test_the_exported_shipped_checkpoint_equals_predict_on_real_frames(checkpoint, tmp_path):
    frames = _real_frames()
    keep_lidar = checkpoint.stem.startswith("synthetic_kitti_scale")  # the README's recommended use
    out = tmp_path / "m.pt2"
    argv = [str(checkpoint), "--out", str(out)] + (["--keep-lidar"] if keep_lidar else [])
    assert export_model.main(argv) == 0
    program = torch.export.load(str(out)).module()
    shares = _agreement(program, checkpoint, frames, tmp_path, keep_lidar)
    assert min(shares) >= 0.999, shares


@pytest.mark.skipif(not HAVE_ONNX, reason="the ONNX packages are optional: pip install -r requirements-export.txt")
@pytest.mark.parametrize("checkpoint", CHECKPOINTS, ids=lambda path: path.stem)
def test_onnx_runtime_equals_predict_on_real_frames(checkpoint, tmp_path):
    frames = _real_frames()
    keep_lidar = checkpoint.stem.startswith("synthetic_kitti_scale")  # the README's recommended use
    out = tmp_path / "m.onnx"
    argv = [str(checkpoint), "--format", "onnx", "--out", str(out)] + (["--keep-lidar"] if keep_lidar else [])
    assert export_model.main(argv) == 0
    run = export_model.onnx_runner(out)
    shares = _agreement(run, checkpoint, frames, tmp_path, keep_lidar)
    assert min(shares) >= 0.999, shares
