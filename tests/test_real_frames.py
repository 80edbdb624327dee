"""The shipped checkpoint on real KITTI frames (skips when ../shared/realdata is absent)."""
from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

import main
from tests.conftest import realdata

REPO = Path(__file__).resolve().parents[1]
SHIPPED = REPO / "checkpoints" / "real_kitti_rgbd_ipbasic.pth"
KITTI_SCALE = REPO / "checkpoints" / "synthetic_kitti_scale_d_select.pth"
sys.path.insert(0, str(REPO / "scripts"))

pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.mark.parametrize("path,modality,head", [(SHIPPED, "rgbd", "residual"), (KITTI_SCALE, "d", "select")])
def test_shipped_checkpoints_are_small_and_weights_only(path, modality, head):
    assert path.is_file() and path.stat().st_size <= 20e6
    state = torch.load(path, map_location="cpu", weights_only=True)
    assert set(state) >= {"model", "model_config", "note", "trained_on"} and "optimizer" not in state
    config = state["model_config"]
    assert config["scaffold"] == "ipbasic" and config["modality"] == modality
    assert config.get("scaffold_head", "residual") == head
    assert "crop" not in state["args"] and "data_folder" not in state["args"]  # nothing to inherit


def test_shipped_checkpoint_on_the_real_frames_with_semi_dense_gt():
    """Measured when shipped (docs/results/real/real_frames.md): within a hair of IP-Basic or better, and not
    the scaffold itself; a regression in the network, the fill or the loader moves these numbers."""
    import evaluate_real
    data = realdata("kitti_dc_gt")
    for val in ("full", "select"):
        results = evaluate_real.evaluate_split([SHIPPED], data, val, threads=1)
        model, ip_basic = results[SHIPPED.stem], results["ip_basic"]
        assert model["n_images"] == 2 and all(math.isfinite(model[k]) for k in ("rmse", "mae", "irmse", "imae"))
        assert model["rmse"] <= 1.01 * ip_basic["rmse"] and model["mae"] <= 1.03 * ip_basic["mae"]
        assert model["rmse"] < 0.9 * results["nearest"]["rmse"]
        assert model["rmse"] != ip_basic["rmse"]


def test_kitti_scale_checkpoint_beats_ip_basic_on_the_real_frames():
    """Measured when shipped (docs/real_frames.md): trained on the KITTI-scale synthetic world only, it is below IP-Basic
    in RMSE and MAE on both splits (by 0.1-2 %: a regression guard, not the issue's 5 % target). With
    --keep-lidar its MAE falls further (-3.9 / -2.2 % vs IP-Basic), and stays below IP-Basic's with the LiDAR
    kept too, at the same RMSE."""
    import evaluate_real
    data = realdata("kitti_dc_gt")
    for val in ("full", "select"):
        results = evaluate_real.evaluate_split([KITTI_SCALE], data, val, threads=1, keep_lidar=True)
        model, ip_basic = results[KITTI_SCALE.stem], results["ip_basic"]
        assert model["rmse"] < ip_basic["rmse"] and model["mae"] < ip_basic["mae"], (val, model, ip_basic)
        kept = results[f"{KITTI_SCALE.stem} + LiDAR kept"]
        assert kept["mae"] < 0.99 * model["mae"] and kept["mae"] < results["ip_basic_kept"]["mae"] < ip_basic["mae"]
        assert kept["rmse"] < 1.001 * model["rmse"], (val, kept, model)


@pytest.mark.parametrize("checkpoint", [SHIPPED, KITTI_SCALE], ids=["rgbd", "d"])
def test_predict_on_a_real_raw_frame_agrees_with_its_lidar(tmp_path, checkpoint):
    """--predict with the shipped weights on a real frame the network never saw in training
    (udacity frame 39, the val block), the LiDAR projected with the same day's calibration."""
    from dataloaders.calibration import image_size, velo_to_image
    from dataloaders.depth_io import read_depth_png, write_depth_png
    from dataloaders.velodyne import load_velodyne_bin, project_velodyne
    frames, calib = realdata("udacity_sfnd_kitti") / "2011_09_26", realdata("packnet_kitti_tiny") / "2011_09_26"
    cam_to_cam = calib / "calib_cam_to_cam.txt"
    P = velo_to_image(cam_to_cam, calib / "calib_velo_to_cam.txt", "image_02")
    sparse = project_velodyne(load_velodyne_bin(frames / "velodyne_points" / "data" / "0000000039.bin"), P,
                              image_size(cam_to_cam, "image_02"))
    write_depth_png(tmp_path / "lidar.png", sparse)
    rgb = ["--rgb", str(frames / "image_02" / "data" / "0000000039.png")] if checkpoint == SHIPPED else []
    assert main.main(["--predict", str(checkpoint), *rgb, "--sparse", str(tmp_path / "lidar.png"),
                      "--intrinsics", str(cam_to_cam), "--out", str(tmp_path / "out"), "--cpu"]) == 0
    depth = read_depth_png(tmp_path / "out" / f"{'0000000039' if rgb else 'lidar'}_depth.png")  # named after its input
    lidar = read_depth_png(tmp_path / "lidar.png")
    valid = lidar > 0
    assert depth.shape == lidar.shape and (depth > 0).all()
    assert np.median(np.abs(depth[valid] - lidar[valid])) < 0.1  # metres (the quick-start net: 3.3 m)


def test_checkpoints_sharing_a_stem_get_their_own_rows():
    import evaluate_real
    names = evaluate_real.checkpoint_names([Path("runs/a/last.pth"), Path("runs/b/last.pth"), Path("x/best.pth")])
    assert names == ["a/last", "b/last", "best"]
    deeper = [Path("w/ck/best.pth"), Path("x/ck/best.pth"), Path("y/best.pth")]  # the parents' names coincide too
    assert evaluate_real.checkpoint_names(deeper) == ["w/ck/best", "x/ck/best", "y/best"]


def test_evaluate_real_refuses_bad_input_in_one_line_before_scoring(tmp_path, capsys):
    """Without the real frames too: the script checks its arguments before any frame is read."""
    import evaluate_real
    a_file = tmp_path / "a_file"
    a_file.write_text("x")
    frames = tmp_path / "frames"
    frames.mkdir()
    shipped = str(REPO / "checkpoints" / "synthetic_kitti_scale_d_select.pth")
    for argv, message in (([shipped, "--data-folder", str(frames), "--out", str(a_file)], "--out: cannot write in"),
                          ([shipped, "--data-folder", str(frames), "--threads", "0"], "--threads must be >= 1"),
                          ([shipped, shipped, "--data-folder", str(frames)], "is given twice"),
                          ([str(a_file), "--data-folder", str(frames)], "cannot read checkpoint"),
                          ([shipped, "--data-folder", str(frames)], "--data-folder")):
        with pytest.raises(SystemExit) as exit_info:
            evaluate_real.main(argv)
        err = capsys.readouterr().err
        assert exit_info.value.code == 2 and message in err and "Traceback" not in err, argv
