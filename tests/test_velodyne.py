"""Velodyne scan reading and projection into a camera (velodyne_raw-style depth maps)."""
import numpy as np
import pytest

from dataloaders.calibration import image_size, velo_to_image
from dataloaders.depth_io import read_depth_png
from dataloaders.velodyne import load_velodyne_bin, project_velodyne
from scripts import velodyne_to_depth
from tests.conftest import REALDATA, realdata

K = np.array([[100.0, 0.0, 20.0], [0.0, 100.0, 10.0], [0.0, 0.0, 1.0]])
P_IDENTITY = K @ np.hstack([np.eye(3), np.zeros((3, 1))])  # Velodyne frame = camera frame
HW = (24, 40)


def point_at(u, v, z):
    """Camera point (x, y, z, reflectance) that projects to pixel (u, v) with K."""
    return [(u - K[0, 2]) * z / K[0, 0], (v - K[1, 2]) * z / K[1, 1], z, 0.5]


def test_points_land_on_nearest_pixel_centre():
    points = np.array([point_at(3.0, 4.0, 5.0), point_at(7.49, 2.2, 6.0), point_at(7.5, 2.5, 7.0),
                       point_at(-0.49, 0.0, 8.0), point_at(39.51, 0.0, 9.0), point_at(0.0, 23.49, 11.0)])
    depth = project_velodyne(points, P_IDENTITY, HW)
    assert depth.shape == HW and depth.dtype == np.float32
    expected = {(4, 3): 5.0, (2, 7): 6.0, (3, 8): 7.0, (0, 0): 8.0, (23, 0): 11.0}  # (row, col)
    for (row, col), z in expected.items():
        assert depth[row, col] == pytest.approx(z)
    assert np.count_nonzero(depth) == len(expected)  # u = 39.51 lies past the last pixel edge (W - 0.5)


def test_nearest_depth_wins_in_any_order():
    points = np.array([point_at(10, 5, 20.0), point_at(10.2, 5.1, 4.0), point_at(9.9, 4.8, 12.0)])
    for order in ([0, 1, 2], [1, 0, 2], [2, 1, 0]):
        depth = project_velodyne(points[order], P_IDENTITY, HW)
        assert depth[5, 10] == pytest.approx(4.0)
        assert np.count_nonzero(depth) == 1


def test_points_behind_camera_dropped():
    in_front = point_at(12, 6, 3.0)
    behind = [-x for x in in_front[:3]] + [0.5]  # projects to the same pixel with negative depth
    grazing = point_at(5, 5, 0.05)  # in front but closer than min_depth
    depth = project_velodyne(np.array([behind, grazing]), P_IDENTITY, HW)
    assert not depth.any()
    depth = project_velodyne(np.array([behind, in_front]), P_IDENTITY, HW)
    assert depth[6, 12] == pytest.approx(3.0) and np.count_nonzero(depth) == 1


def test_depth_is_target_camera_z_with_offset_camera():
    # camera shifted 0.5 m right of the Velodyne origin: P = K [I | t], t = (-0.5, 0, 0.2)
    t = np.array([-0.5, 0.0, 0.2])
    P = K @ np.hstack([np.eye(3), t[:, None]])
    X_cam = np.array(point_at(15, 8, 6.0)[:3])
    depth = project_velodyne(np.append(X_cam - t, 1.0)[None], P, HW)
    assert depth[8, 15] == pytest.approx(6.0)


def test_bad_projection_inputs():
    with pytest.raises(ValueError, match="N x 3"):
        project_velodyne(np.zeros((5, 2)), P_IDENTITY, HW)
    with pytest.raises(ValueError, match="3 x 4"):
        project_velodyne(np.zeros((5, 4)), K, HW)


def test_load_velodyne_bin_round_trip_and_bad_size(tmp_path):
    points = np.random.default_rng(0).normal(size=(50, 4)).astype(np.float32)
    path = tmp_path / "scan.bin"
    points.tofile(path)
    np.testing.assert_array_equal(load_velodyne_bin(path), points)
    bad = tmp_path / "bad.bin"
    bad.write_bytes(points.tobytes()[:-4])
    with pytest.raises(ValueError, match="bad.bin.*multiple of 16"):
        load_velodyne_bin(bad)
    with pytest.raises(FileNotFoundError):
        load_velodyne_bin(tmp_path / "missing.bin")


def udacity_scans():
    return realdata("udacity_sfnd_kitti") / "2011_09_26" / "velodyne_points" / "data"


def same_day_calib():
    return realdata("packnet_kitti_tiny") / "2011_09_26"


def test_real_scan_density_and_range():
    calib = same_day_calib()
    P = velo_to_image(calib / "calib_cam_to_cam.txt", calib / "calib_velo_to_cam.txt", "image_02")
    hw = image_size(calib / "calib_cam_to_cam.txt", "image_02")
    assert hw == (375, 1242)
    points = load_velodyne_bin(udacity_scans() / "0000000000.bin")
    assert len(points) > 100_000
    depth = project_velodyne(points, P, hw)
    valid = depth > 0
    # the data's notes: 16,333 points of frame 0 fall inside the image (3.5 % of the pixels)
    assert 16_000 <= valid.sum() <= 16_333
    assert 0.033 < valid.mean() < 0.036
    assert 2.5 < depth[valid].min() < 4.0 and 70 < depth.max() < 82
    # an HDL-64 sees the ground below the horizon: most returns lie in the lower part of the image
    rows = np.nonzero(valid)[0]
    assert np.median(rows) > hw[0] * 0.5


def test_cli_writes_velodyne_raw_pngs(tmp_path):
    calib = same_day_calib()
    scans = tmp_path / "scans"  # a folder of the first 3 real scans (the shared folder has 40)
    scans.mkdir()
    for path in sorted(udacity_scans().iterdir())[:3]:
        (scans / path.name).symlink_to(path)
    out = tmp_path / "out"
    assert velodyne_to_depth.main(["--bin", str(scans), "--calib-dir", str(calib), "--out", str(out)]) == 0
    written = sorted(p.name for p in out.iterdir())
    assert written == [f"{i:010d}.png" for i in range(3)]
    P = velo_to_image(calib / "calib_cam_to_cam.txt", calib / "calib_velo_to_cam.txt", "image_02")
    expected = project_velodyne(load_velodyne_bin(scans / "0000000001.bin"), P, (375, 1242))
    on_disk = read_depth_png(out / "0000000001.png", expected_hw=(375, 1242))
    np.testing.assert_allclose(on_disk, expected, atol=0.5 / 256 + 1e-6)
    np.testing.assert_array_equal(on_disk > 0, expected > 0)

    small = tmp_path / "small"
    velodyne_to_depth.main(["--bin", str(scans / "0000000000.bin"), "--calib-dir", str(calib),
                            "--camera", "image_03", "--out", str(small), "--image-hw", "200", "600"])
    assert read_depth_png(small / "0000000000.png").shape == (200, 600)


def test_cli_bad_input_is_one_line_rc2_before_any_png(tmp_path, capsys):
    """Every bad input: one line naming it, rc 2 (it used to be a traceback), and no PNG written first."""
    scans = tmp_path / "scans"
    scans.mkdir()
    (scans / "0000000000.bin").write_bytes(np.zeros((10, 4), "<f4").tobytes())
    (scans / "0000000001.bin").write_bytes(b"\0" * 17)  # truncated: the second of the folder
    calib = tmp_path / "calib"
    calib.mkdir()
    a_file = tmp_path / "a_file"
    a_file.write_text("x")
    out = tmp_path / "out"
    cases = [(["--bin", str(tmp_path / "nope"), "--calib-dir", str(calib)], "--bin"),
             (["--bin", str(scans), "--calib-dir", str(calib)], "calib_cam_to_cam.txt")]
    good_calib = REALDATA / "packnet_kitti_tiny" / "2011_09_26"
    if good_calib.is_dir():  # the same-day calibration of ../shared (absent from users' clones)
        cases += [(["--bin", str(scans), "--calib-dir", str(good_calib)], "0000000001.bin: size 17 bytes"),
                  (["--bin", str(scans / "0000000000.bin"), "--calib-dir", str(good_calib), "--camera", "image_05"],
                   "P_rect_05"),
                  (["--bin", str(scans / "0000000000.bin"), "--calib-dir", str(good_calib), "--out", str(a_file)],
                   "cannot write in")]
    for argv, message in cases:
        argv = argv if "--out" in argv else argv + ["--out", str(out)]
        assert velodyne_to_depth.main(argv) == 2, argv
        err = capsys.readouterr().err.strip()
        assert err.startswith("velodyne_to_depth.py: error:") and message in err and len(err.splitlines()) == 1
        assert not out.exists() or not list(out.iterdir())


def test_matches_synthetic_generator_velodyne_raw(tmp_path):
    """Projecting the generator's full-sweep .bin scans reproduces its velodyne_raw PNGs pixel for pixel."""
    synthetic = pytest.importorskip("synthetic")
    root = tmp_path / "synthetic"
    synthetic.generate_dataset(root, synthetic.SyntheticConfig(n_drives=2, n_frames=12, height=64, width=208,
                                                               velodyne_bin=True, workers=1))
    date_dir = root / "kitti_raw" / "2011_09_26"
    drive = "2011_09_26_drive_0001_sync"
    raw_pngs = sorted((root / "data_depth_velodyne").glob(f"*/{drive}/proj_depth/velodyne_raw/image_02/*.png"))
    assert raw_pngs
    P = velo_to_image(date_dir / "calib_cam_to_cam.txt", date_dir / "calib_velo_to_cam.txt", "image_02")
    for png in raw_pngs:
        scan = date_dir / drive / "velodyne_points" / "data" / f"{png.stem}.bin"
        ours = project_velodyne(load_velodyne_bin(scan), P, (64, 208))
        theirs = read_depth_png(png)
        np.testing.assert_array_equal(ours > 0, theirs > 0)
        np.testing.assert_allclose(ours[ours > 0], theirs[theirs > 0], atol=0.5 / 256 + 1e-6)


def test_cli_help_keeps_the_example_on_two_lines(capsys):
    with pytest.raises(SystemExit):
        velodyne_to_depth.parse_args(["--help"])
    assert "--calib-dir DATE_DIR \\\n        --camera image_02 --out OUT_DIR" in capsys.readouterr().out
