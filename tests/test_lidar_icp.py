"""Point-to-plane ICP (dataloaders/lidar_icp.py) and the PnP-against-LiDAR check (scripts/check_pose_lidar.py)."""
import json
import os

import numpy as np
import pytest

from dataloaders.lidar_icp import icp_point_to_plane, range_filter
from dataloaders.pose_estimator import pose_from_rvec
from scripts import check_pose_lidar
from tests.conftest import realdata


def sample_room(rng: np.random.Generator, n_per_plane: int = 3000) -> np.ndarray:
    """Points on the walls, floor and ceiling of a 30 x 12 x 5 m box and two pillars (metres)."""
    planes = []
    u, v = rng.uniform(0, 1, (2, n_per_plane))
    planes.append(np.stack([30 * u - 5, np.full_like(u, -6), 5 * v - 1.7], 1))   # side walls
    planes.append(np.stack([30 * u - 5, np.full_like(u, 6), 5 * v - 1.7], 1))
    planes.append(np.stack([np.full_like(u, 25), 12 * u - 6, 5 * v - 1.7], 1))   # end wall
    planes.append(np.stack([30 * u - 5, 12 * v - 6, np.full_like(u, 3.3)], 1))   # ceiling
    for x, y in ((8.0, 2.0), (14.0, -3.0)):                                        # pillar faces
        planes.append(np.stack([np.full_like(u, x), y + u, 5 * v - 1.7], 1))
        planes.append(np.stack([x + u, np.full_like(u, y), 5 * v - 1.7], 1))
    return np.concatenate(planes)


def rigid(rotation_vector, translation) -> np.ndarray:
    return pose_from_rvec(np.asarray(rotation_vector, dtype=np.float64), np.asarray(translation, dtype=np.float64))


def test_icp_recovers_a_known_motion_from_independent_samples():
    rng = np.random.default_rng(0)
    T_true = rigid(np.radians([0.3, -0.5, 1.0]), [0.9, 0.12, -0.04])  # source -> target
    world = sample_room(rng)
    target = world + rng.normal(0, 0.01, world.shape)                  # 1 cm noise
    source_world = sample_room(rng)                                     # other points on the same surfaces
    source = (source_world - T_true[:3, 3]) @ T_true[:3, :3]            # T_true^-1 applied
    result = icp_point_to_plane(source, target, rigid([0, 0, 0], [0.7, 0.0, 0.0]))
    assert result.converged and result.n_pairs > 10000
    assert np.abs(result.T[:3, 3] - T_true[:3, 3]).max() < 3e-3
    assert np.abs(result.T[:3, :3] - T_true[:3, :3]).max() < 1e-4
    assert result.rms_m < 0.02


def test_icp_refuses_scans_that_do_not_overlap():
    rng = np.random.default_rng(1)
    room = sample_room(rng, 200)
    with pytest.raises(ValueError, match="point pairs"):
        icp_point_to_plane(room, room + 100.0)


def test_range_filter_drops_near_far_and_ground():
    points = np.array([[1.0, 0, 0, 0], [10, 0, 0, 0], [60, 0, 0, 0], [10, 0, -1.6, 0]], np.float32)
    assert range_filter(points).tolist() == [[10.0, 0.0, 0.0]]
    assert len(range_filter(points, min_z=None)) == 2


def test_check_pose_lidar_refuses_bad_input_in_one_line(tmp_path, capsys):
    with pytest.raises(SystemExit) as exit_info:
        check_pose_lidar.main(["--raw-folder", str(tmp_path / "missing")])
    assert exit_info.value.code == 2 and "--raw-folder" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exit_info:
        check_pose_lidar.main(["--raw-folder", str(tmp_path), "--window", "10", "--step", "3"])
    assert exit_info.value.code == 2 and "--window (10) must be a positive multiple of --step (3)" in capsys.readouterr().err
    drive = tmp_path / "2011_09_26" / "2011_09_26_drive_0001_sync"
    (drive / "image_02" / "data").mkdir(parents=True)
    assert check_pose_lidar.main(["--raw-folder", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "velodyne_points" in err and str(drive) in err


def test_real_drive_pnp_chain_matches_the_lidar(tmp_path, capsys):
    """Frames 0-6 of the real Udacity drive: the chained PnP translation over 6 frames (~1.5 m) agrees
    with ICP of the two scans within 2 %, the rotations within 0.3 degrees."""
    frames, calib = realdata("udacity_sfnd_kitti") / "2011_09_26", realdata("packnet_kitti_tiny") / "2011_09_26"
    drive = tmp_path / "raw" / "2011_09_26" / "2011_09_26_drive_0001_sync"
    for sub, suffix in (("image_02/data", ".png"), ("velodyne_points/data", ".bin")):
        (drive / sub).mkdir(parents=True)
        for frame in range(7):
            os.symlink(frames / sub / f"{frame:010d}{suffix}", drive / sub / f"{frame:010d}{suffix}")
    for name in ("calib_cam_to_cam.txt", "calib_velo_to_cam.txt"):
        os.symlink(calib / name, drive.parent / name)
    out = tmp_path / "check.json"
    assert check_pose_lidar.main(["--raw-folder", str(tmp_path / "raw"), "--window", "6", "--step", "3",
                                  "--stride", "10", "--out", str(out)]) == 0
    summary = json.loads(out.read_text())["drives"]["2011_09_26_drive_0001_sync"]
    (window,) = summary["windows"]
    assert window["start"] == 0 and window["end"] == 6 and not window["pnp_failed"]
    assert 1.2 < window["icp_translation_m"] < 1.8
    assert abs(window["ratio_pnp_to_icp"] - 1) < 0.02 and window["rotation_difference_deg"] < 0.3
    assert json.loads(capsys.readouterr().out) == json.loads(out.read_text())


def test_summary_counts_failed_windows_apart():
    ok = {"pnp_failed": False, "ratio_pnp_to_icp": 1.02, "rotation_difference_deg": 0.1,
          "step_pnp_translation_m": 0.6, "step_icp_translation_m": 0.5}
    rows = [{"pnp_failed": True}, {"pnp_failed": False, "icp_failed": "no overlap"}, ok, dict(ok, ratio_pnp_to_icp=0.98)]
    summary = check_pose_lidar.summarise(rows)
    assert (summary["n_windows"], summary["n_pnp_failed"], summary["n_icp_failed"]) == (4, 1, 1)
    assert summary["median_ratio_pnp_to_icp"] == pytest.approx(1.0) and summary["median_step_ratio_pnp_to_icp"] == 1.2
    assert check_pose_lidar.summarise(rows[:2]) == {"n_windows": 2, "n_pnp_failed": 1, "n_icp_failed": 1}
