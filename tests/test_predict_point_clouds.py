"""``main.py --predict`` straight from LiDAR point clouds: KITTI Velodyne ``.bin`` scans with a raw date folder
or an object-benchmark calibration, and any rig's ``N x 3`` / ``N x 4`` ``.npy`` with ``--lidar-to-camera`` and
``--intrinsics``; bad point clouds and calibrations are one line (rc 2) before anything is written."""
from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

import main
from dataloaders.calibration import velo_to_image
from dataloaders.depth_io import read_depth_png, write_rgb
from dataloaders.point_clouds import point_cloud_depth, read_rig_calib
from dataloaders.velodyne import project_velodyne
from scripts import velodyne_to_depth
from tests.conftest import realdata

pytestmark = pytest.mark.usefixtures("one_thread")

# a rig: the LiDAR 0.3 m above the camera, x forward / y left / z up (the camera: x right, y down, z forward)
LIDAR_TO_CAMERA = np.array([[0, -1, 0, 0], [0, 0, -1, -0.3], [1, 0, 0, 0], [0, 0, 0, 1]], dtype=np.float64)
K_RIG = np.array([[40.0, 0, 32], [0, 40, 12], [0, 0, 1]])


def rig_points(n: int = 3000, seed: int = 0) -> np.ndarray:
    """N x 4 points in the LiDAR frame: a wall 12 m ahead and the ground, with reflectance."""
    rng = np.random.default_rng(seed)
    wall = np.column_stack([np.full(n, 12.0), rng.uniform(-10, 10, n), rng.uniform(-1.5, 3, n), rng.uniform(0, 1, n)])
    ground = np.column_stack([rng.uniform(2, 12, n), rng.uniform(-6, 6, n), np.full(n, -1.7), rng.uniform(0, 1, n)])
    return np.vstack([wall, ground])


@pytest.fixture
def rig(tmp_path):
    """A rig folder of two frames: points/<stem>.npy, images/<stem>.png, lidar_to_camera.txt, K.txt."""
    (tmp_path / "points").mkdir()
    (tmp_path / "images").mkdir()
    for i, stem in enumerate(("f0", "f1")):
        np.save(tmp_path / "points" / f"{stem}.npy", rig_points(seed=i).astype(np.float32))
        write_rgb(tmp_path / "images" / f"{stem}.png", np.full((24, 64, 3), 90 + 40 * i, np.uint8))
    (tmp_path / "lidar_to_camera.txt").write_text("\n".join(" ".join(map(str, row)) for row in LIDAR_TO_CAMERA))
    (tmp_path / "K.txt").write_text(" ".join(map(str, K_RIG.reshape(-1))))
    return tmp_path


def predict_argv(rig: Path, out: Path, *extra: str) -> list[str]:
    return ["--predict", "--method", "nearest", "--rgb", str(rig / "images"), "--sparse", str(rig / "points"),
            "--lidar-to-camera", str(rig / "lidar_to_camera.txt"), "--intrinsics", str(rig / "K.txt"),
            "--out", str(out), "--cpu", *extra]


def test_a_rig_point_cloud_is_projected_as_the_velodyne_projection_does(rig):
    projection = read_rig_calib(rig / "lidar_to_camera.txt", rig / "K.txt")
    expected = project_velodyne(rig_points(), np.hstack([K_RIG, np.zeros((3, 1))]) @ LIDAR_TO_CAMERA, (24, 64))
    depth = point_cloud_depth(rig / "points" / "f0.npy", projection, (24, 64))
    assert (depth > 0).sum() > 100 and np.array_equal(depth > 0, expected > 0)
    assert np.abs(depth - expected).max() <= 0.5 / 256 + 1e-6  # rounded to the PNG's 1/256 m steps
    assert np.array_equal(np.round(depth * 256), depth * 256)
    wall = depth[(depth > 0) & (np.arange(24)[:, None] < 12)]
    assert np.allclose(wall, 12.0, atol=1 / 256)  # the wall ahead is 12 m deep in the camera


def test_predict_from_rig_point_clouds_writes_every_frame(rig, capsys):
    out = rig / "out"
    assert main.main(predict_argv(rig, out)) == 0
    for stem in ("f0", "f1"):
        depth = read_depth_png(out / f"{stem}_depth.png")
        assert depth.shape == (24, 64) and (depth > 0).all()
        assert (out / f"{stem}.ply").is_file() and (out / f"{stem}_valid.png").is_file()
    assert "point clouds projected with --lidar-to-camera" in capsys.readouterr().out


@pytest.mark.parametrize("fault, message", [
    ("no_calibration", "needs the LiDAR's calibration: --calib DATE_DIR"),
    ("truncated_bin", "is not a multiple of 16"),
    ("behind_camera", "none of its 6000 points lands in front of the camera"),
    ("non_finite_extrinsic", "the LiDAR-to-image matrix is not finite"),
    ("bad_npy", "expected N x 3 or N x 4 numbers"),
    ("png_and_bin", "are the same frame"),
    ("calib_for_pngs", "only used for point clouds"),
    ("binary_calib", "not a text calibration file"),
])
def test_bad_point_clouds_are_one_line_before_anything_is_written(rig, capsys, fault, message):
    argv = predict_argv(rig, rig / "out")
    if fault == "no_calibration":
        argv = [a for a in argv if a not in ("--lidar-to-camera", str(rig / "lidar_to_camera.txt"))]
    elif fault == "binary_calib":  # --calib given a scan: named as --calib, not as the --sparse file
        argv = [a for a in argv if a not in ("--lidar-to-camera", str(rig / "lidar_to_camera.txt"))]
        (rig / "scan.bin").write_bytes(np.array([0.0, 0.5, 1.0, 0.2], np.float32).tobytes() + bytes([0x96, 0xff]))
        argv += ["--calib", str(rig / "scan.bin")]
    elif fault == "truncated_bin":
        (rig / "points" / "f1.npy").unlink()
        (rig / "points" / "f1.bin").write_bytes(np.zeros(37, np.uint8).tobytes())
    elif fault == "behind_camera":
        flipped = LIDAR_TO_CAMERA.copy()
        flipped[2] *= -1  # the camera looks backwards
        (rig / "lidar_to_camera.txt").write_text(" ".join(map(str, flipped.reshape(-1))))
    elif fault == "non_finite_extrinsic":
        (rig / "lidar_to_camera.txt").write_text("1 0 0 0 0 1 0 0 0 0 1 nan 0 0 0 1")
    elif fault == "bad_npy":
        np.save(rig / "points" / "f1.npy", np.zeros((5, 7), np.float32))
    elif fault == "png_and_bin":
        shutil.copy(rig / "images" / "f0.png", rig / "points" / "f0.png")
    elif fault == "calib_for_pngs":
        (rig / "depth").mkdir()
        shutil.copy(rig / "images" / "f0.png", rig / "depth" / "f0.png")
        argv[argv.index(str(rig / "points"))] = str(rig / "depth")
        argv[argv.index(str(rig / "images"))] = str(rig / "images" / "f0.png")
    assert main.main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("main.py: error: ") and message in err[0], err
    assert not (rig / "out").exists()


def test_a_kitti_scan_predicts_the_png_that_velodyne_to_depth_makes_of_it(tmp_path):
    """The shipped checkpoint on a real Udacity frame: the .bin with its date folder gives the byte-identical
    depth PNG that predicting from scripts/velodyne_to_depth.py's PNG of the scan gives."""
    raw = realdata("udacity_sfnd_kitti") / "2011_09_26"
    date = realdata("packnet_kitti_tiny") / "2011_09_26"
    scan, image = raw / "velodyne_points" / "data" / "0000000000.bin", raw / "image_02" / "data" / "0000000000.png"
    assert velodyne_to_depth.main(["--bin", str(scan), "--calib-dir", str(date), "--out", str(tmp_path / "png")]) == 0
    common = ["--predict", "--rgb", str(image), "--cpu"]
    assert main.main(common + ["--sparse", str(tmp_path / "png" / "0000000000.png"), "--out", str(tmp_path / "a")]) == 0
    assert main.main(common + ["--sparse", str(scan), "--calib", str(date), "--out", str(tmp_path / "b")]) == 0
    a, b = (tmp_path / "a" / "0000000000_depth.png").read_bytes(), (tmp_path / "b" / "0000000000_depth.png").read_bytes()
    assert a == b
    assert (tmp_path / "b" / "0000000000.ply").is_file()  # K from the date folder's calibration


def test_an_object_benchmark_calibration_projects_as_the_raw_calibration(tmp_path):
    """P2 @ R0_rect @ Tr_velo_to_cam of kitti_object_000001 (2011_09_26's values) against the raw date folder's
    P_rect_02 @ R_rect_00 @ T_velo_to_cam of the same day: the same pixels, depths within 2 cm."""
    data = realdata("kitti_object_000001") / "data"
    date = realdata("packnet_kitti_tiny") / "2011_09_26"
    out = tmp_path / "out"
    assert main.main(["--predict", "--method", "nearest", "--rgb", str(data / "image_2" / "0000000001.png"), "--sparse",
                      str(data / "velodyne" / "0000000001.bin"), "--calib", str(data / "calib" / "000001.txt"),
                      "--out", str(out), "--cpu"]) == 0
    assert read_depth_png(out / "0000000001_depth.png").shape == (375, 1242)
    from dataloaders.point_clouds import read_object_calib, read_points
    points = read_points(data / "velodyne" / "0000000001.bin")
    ours = project_velodyne(points, read_object_calib(data / "calib" / "000001.txt").P, (375, 1242))
    raw = project_velodyne(points, velo_to_image(date / "calib_cam_to_cam.txt", date / "calib_velo_to_cam.txt"),
                           (375, 1242))
    both = (ours > 0) & (raw > 0)
    assert both.sum() > 0.99 * (raw > 0).sum() > 10000
    assert np.median(np.abs(ours[both] - raw[both])) < 0.02


def test_an_image_of_another_camera_than_camera_is_refused(tmp_path, capsys):
    data = realdata("kitti_object_000001") / "data"
    argv = ["--predict", "--method", "nearest", "--rgb", str(data / "image_3" / "0000000001.png"), "--sparse",
            str(data / "velodyne" / "0000000001.bin"), "--calib", str(data / "calib" / "000001.txt"),
            "--out", str(tmp_path / "out"), "--cpu"]
    assert main.main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "camera image_3 but --camera is image_02: give --camera image_03" in err[0], err
    assert not (tmp_path / "out").exists()
    assert main.main(argv + ["--camera", "image_03"]) == 0
