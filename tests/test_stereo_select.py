"""Stereo-confirmed depth targets (stereo_select.py, scripts/stereo_targets.py): the pose of a rectified
pair, the pick on a scene whose truth is known, and the script's layout on a tiny synthetic stereo set."""
from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from criteria import remove_sparse_outliers
from scaffold import scaffold_fill
from stereo_select import StereoSettings, left_right_agree, stereo_pair_targets, stereo_pose, stereo_targets

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "scripts"))
import stereo_targets as script  # noqa: E402

FX, CX, CY, BASELINE = 200.0, 100.0, 40.0, 0.54
KITTI_P2 = np.array([[721.5377, 0, 609.5593, 44.85728], [0, 721.5377, 172.854, 0.2163791], [0, 0, 1, 0.002745884]])
KITTI_P3 = np.array([[721.5377, 0, 609.5593, -339.5242], [0, 721.5377, 172.854, 2.199936], [0, 0, 1, 0.002729905]])


def test_stereo_pose_of_kitti_rectified_cameras():
    T = stereo_pose(KITTI_P2, KITTI_P3)
    np.testing.assert_allclose(T[:3, :3], np.eye(3))
    assert T[0, 3] == pytest.approx(-0.5327, abs=1e-3)  # the right camera sits 0.53 m to the right: x shrinks
    np.testing.assert_allclose(stereo_pose(KITTI_P3, KITTI_P2), np.linalg.inv(T), atol=1e-12)
    other = KITTI_P3.copy()
    other[0, 0] = 700.0
    with pytest.raises(ValueError, match="rectified"):
        stereo_pose(KITTI_P2, other)


def _texture(u: np.ndarray, v: np.ndarray, seed: int) -> np.ndarray:
    """A smooth random texture anchored on a surface (coordinates in left-image pixels), 0..255."""
    rng = np.random.default_rng(seed)
    freqs, phases = rng.uniform(0.15, 0.9, (12, 2)), rng.uniform(0, 2 * np.pi, 12)
    value = sum(np.sin(fu * u + fv * v + p) for (fu, fv), p in zip(freqs, phases))
    return 127.5 + 10.0 * value


def _scene(height: int = 80, width: int = 200, with_right: bool = False):
    """A rectified pair of a textured wall at 30 m behind a box at 6 m, and the left camera's LiDAR on
    every 5th row. Returns (left, right N x 3 x H x W, sparse N x 1 x H x W, true depth H x W, K, T);
    ``with_right``: ((left, right), (sparse left, sparse right), (depth left, depth right), K, T)."""
    z_bg, z_fg = 30.0, 6.0
    box_rows, box_cols = (22, 58), (70, 130)  # in the left image
    v, u = np.mgrid[0:height, 0:width].astype(np.float64)
    in_box_left = (v >= box_rows[0]) & (v < box_rows[1]) & (u >= box_cols[0]) & (u < box_cols[1])
    depth = np.where(in_box_left, z_fg, z_bg)
    left = np.where(in_box_left, _texture(u, v, 1), _texture(u, v, 2))
    d_bg, d_fg = FX * BASELINE / z_bg, FX * BASELINE / z_fg  # disparities: right-image u = left u - d
    in_box_right = (v >= box_rows[0]) & (v < box_rows[1]) & (u + d_fg >= box_cols[0]) & (u + d_fg < box_cols[1])
    right = np.where(in_box_right, _texture(u + d_fg, v, 1), _texture(u + d_bg, v, 2))
    sparse = np.zeros_like(depth)
    sparse[2::5, ::2] = depth[2::5, ::2]
    image = lambda grey: torch.from_numpy(np.repeat(grey[None, None], 3, axis=1).astype(np.float32))  # noqa: E731
    K = torch.tensor([[FX, 0, CX], [0, FX, CY], [0, 0, 1]], dtype=torch.float32)
    T = torch.eye(4)
    T[0, 3] = -BASELINE
    if not with_right:
        return image(left), image(right), torch.from_numpy(sparse.astype(np.float32))[None, None], depth, K, T
    depth_right = np.where(in_box_right, z_fg, z_bg)
    sparse_right = np.zeros_like(depth)
    sparse_right[2::5, ::2] = depth_right[2::5, ::2]
    as_depth = lambda d: torch.from_numpy(d.astype(np.float32))[None, None]  # noqa: E731
    return (image(left), image(right)), (as_depth(sparse), as_depth(sparse_right)), (depth, depth_right), K, T


def test_the_other_camera_moves_the_fill_back_onto_the_wall():
    left, right, sparse, depth, K, T = _scene()
    fill = scaffold_fill(sparse, "ipbasic")[0, 0].numpy()
    target, shares = stereo_targets(left, right, sparse, K, T, StereoSettings(window=9))
    target = target[0, 0].numpy()
    wrong = np.abs(fill - depth) > 0.1 * depth  # where IP-Basic's dilation spread the box over the wall
    assert wrong.sum() > 100, "the scene must have fill errors to correct"
    judged = wrong & (target > 0)
    assert judged.sum() > 0.5 * wrong.sum()
    err_target, err_fill = np.abs(target - depth)[judged], np.abs(fill - depth)[judged]
    # most are put back within 10 %; the rest lie mainly in the strip left of the box that the right camera
    # cannot see (there the images cannot confirm the wall)
    assert np.median(err_target) < 0.1 * np.median(err_fill) and np.mean(err_target < 0.1 * depth[judged]) > 0.6
    assert err_target.mean() < 0.6 * err_fill.mean()
    right_fill = (target > 0) & ~wrong & (sparse[0, 0].numpy() == 0)
    assert np.mean(np.abs(target - depth)[right_fill] < 0.1 * depth[right_fill]) > 0.95  # not moved where right
    lidar = remove_sparse_outliers(sparse)[0, 0].numpy()
    np.testing.assert_array_equal(target[lidar > 0], lidar[lidar > 0])  # the LiDAR's points stay as measured
    assert shares["changed"] > 0 and abs(sum(shares[k] for k in ("lidar", "picked", "kept_fill", "none")) - 1) < 1e-6


def test_left_right_check_drops_the_picks_the_other_camera_cannot_see():
    images, sparse, (depth, depth_right), K, T = _scene(with_right=True)
    truth = torch.from_numpy(depth.astype(np.float32))[None, None]
    agree = left_right_agree(truth, torch.from_numpy(depth_right.astype(np.float32))[None, None], K, T, 0.1)[0, 0]
    wall_hidden = np.zeros_like(depth, dtype=bool)  # wall pixels left of the box that the box hides from the right camera
    d_fg, d_bg = FX * BASELINE / 6.0, FX * BASELINE / 30.0
    wall_hidden[22:58, int(np.ceil(70 - (d_fg - d_bg))):70] = True
    assert not agree[torch.from_numpy(wall_hidden)].any() and agree[torch.from_numpy(~wall_hidden)].float().mean() > 0.9
    fill = scaffold_fill(sparse[0], "ipbasic")[0, 0].numpy()
    (checked, shares), _ = stereo_pair_targets(images, sparse, K, T, StereoSettings(window=9, lr_tolerance=0.1))
    (unchecked, plain), _ = stereo_pair_targets(images, sparse, K, T, StereoSettings(window=9, lr_tolerance=0))
    checked, unchecked = checked[0, 0].numpy(), unchecked[0, 0].numpy()
    assert shares["lr_rejected"] > 0 and plain["lr_rejected"] == 0
    moved = lambda target: (target > 0) & (np.abs(target - fill) > 0.1 * fill)  # noqa: E731
    bad = lambda target: np.abs(target - depth) > 0.1 * depth  # noqa: E731
    assert (moved(checked) & bad(checked)).sum() < 0.5 * (moved(unchecked) & bad(unchecked)).sum()
    assert (moved(checked) & ~bad(checked)).sum() > 0.8 * (moved(unchecked) & ~bad(unchecked)).sum()


def test_no_target_where_the_warp_leaves_the_other_image():
    left, right, sparse, depth, K, T = _scene()
    target, shares = stereo_targets(left, right, sparse, K, T)
    # the left border: at 30 m the right camera sees 3.6 px less on this side, at 6 m 18 px
    assert (target[0, 0, :, :3] == 0).logical_or(sparse[0, 0, :, :3] > 0).all()
    assert shares["none"] > 0


def test_settings_are_checked():
    for bad in ({"window": 4}, {"window": 0}, {"spread": 0.9}, {"margin": 1.0}, {"margin": -0.1},
                {"lr_tolerance": -0.1}, {"lr_tolerance": 1.0}):
        with pytest.raises(ValueError):
            StereoSettings(**bad)


# ------------------------------------------------------------------------------------------- the script

@pytest.fixture(scope="module")
def stereo_set(tmp_path_factory) -> Path:
    from synthetic import SyntheticConfig, ensure_synthetic_dataset
    return ensure_synthetic_dataset(tmp_path_factory.mktemp("stereo_cache"),
                                    SyntheticConfig(n_drives=2, n_frames=12, height=40, width=128, seed=1,
                                                    stereo=True))


def test_script_writes_the_official_layout_and_main_trains_on_it(stereo_set, tmp_path):
    out = tmp_path / "targets"
    assert script.main(["--data-folder", str(stereo_set), "--out", str(out), "--val-frames", "1"]) == 0
    summary = json.loads((out / "stereo_targets.json").read_text())
    n_frames = summary["n_frames"]
    assert n_frames == 2 * 2 and len(summary["views"]) == 2 * n_frames  # GT frames 5, 6 of 2 drives; 2 cameras
    assert {v["split"] for v in summary["views"]} == {"train", "val"}
    targets = sorted(out.glob("data_depth_annotated/*/*/proj_depth/groundtruth/image_0[23]/*.png"))
    scans = sorted(out.glob("data_depth_velodyne/*/*/proj_depth/velodyne_raw/image_0[23]/*.png"))
    assert len(targets) == len(scans) == 2 * n_frames and all(p.is_symlink() for p in scans)
    assert not any("groundtruth" in str(p.resolve()) for p in scans)  # the input's GT is never read or linked
    from dataloaders.depth_io import read_depth_png
    assert all((read_depth_png(p) > 0).mean() > 0.3 for p in targets)
    import main
    rc = main.main(["--data-folder", str(out), "--val", "full", "-m", "dense", "-i", "rgbd", "-l", "18",
                    "--width", "8", "--scaffold", "ipbasic", "--epochs", "1", "-b", "2", "--crop", "32", "96",
                    "--result-dir", str(tmp_path / "runs"), "--run-name", "st", "-w", "0", "--cpu",
                    "--no-progress", "--no-tensorboard", "--vis-samples", "0"])
    assert rc == 0 and (tmp_path / "runs" / "st" / "last.pth").is_file()


def test_script_refuses_bad_input_in_one_line(stereo_set, tmp_path, capsys):
    cases = [(["--data-folder", str(tmp_path / "absent")], "no such folder"),
             (["--data-folder", str(tmp_path)], "no frame with both cameras"),
             (["--data-folder", str(stereo_set), "--window", "4"], "window must be an odd number"),
             (["--data-folder", str(stereo_set), "--val-frames", "-1"], "--val-frames must be >= 0")]
    busy = tmp_path / "busy"
    busy.mkdir()
    (busy / "keep.txt").write_text("x")
    cases.append((["--data-folder", str(stereo_set), "--out", str(busy)], "is not empty"))
    shrunk = tmp_path / "shrunk"  # one LiDAR map of another size: refused before anything is written
    import shutil
    shutil.copytree(stereo_set, shrunk, symlinks=True)
    scan = sorted(shrunk.glob("data_depth_velodyne/*/*/proj_depth/velodyne_raw/image_03/*.png"))[-1]
    from dataloaders.depth_io import read_depth_png, write_depth_png
    write_depth_png(scan, read_depth_png(scan)[:-2])
    cases.append((["--data-folder", str(shrunk), "--out", str(tmp_path / "never")], "must match"))
    skewed = tmp_path / "skewed"  # a later date's calibration is not a rectified pair: refused before any write
    shutil.copytree(stereo_set, skewed, symlinks=True)
    calib = sorted(skewed.glob("kitti_raw/*/calib_cam_to_cam.txt"))[-1]
    lines = [line if not line.startswith("P_rect_03:") else "P_rect_03: 999 " + " ".join(line.split()[2:])
             for line in calib.read_text().splitlines()]
    calib.write_text("\n".join(lines) + "\n")
    cases.append((["--data-folder", str(skewed), "--out", str(tmp_path / "never")], f"{calib}: the two cameras"))
    for argv, message in cases:
        if "--out" not in argv:
            argv = [*argv, "--out", str(tmp_path / "out")]
        assert script.main(argv) == 2
        err = capsys.readouterr().err.strip()
        assert message in err and len(err.splitlines()) == 1, err
    assert (busy / "keep.txt").read_text() == "x" and not (tmp_path / "never").exists()


def test_score_targets_pairs_views_with_the_gt(stereo_set, tmp_path, capsys):
    import score_targets
    out = tmp_path / "targets"
    assert script.main(["--data-folder", str(stereo_set), "--out", str(out), "--val-frames", "1"]) == 0
    capsys.readouterr()
    assert score_targets.main(["--targets", str(out), "--gt", str(stereo_set), "--out", str(tmp_path / "s.json")]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    scores = json.loads((tmp_path / "s.json").read_text())
    assert len(scores["views"]) == 8 and len(lines) == 9 and lines[-1].startswith("mean: targets cover")
    row = scores["mean"]
    assert 0.3 < row["target_coverage_of_gt"] <= 1 and row["ip_basic_rmse"] > 0
    assert all(np.isfinite(v) for v in row.values())
    assert score_targets.main(["--targets", str(out), "--gt", str(tmp_path / "absent")]) == 2
    assert "no such folder" in capsys.readouterr().err
    assert score_targets.main(["--targets", str(out), "--gt", str(tmp_path)]) == 2
    assert "has a GT in" in capsys.readouterr().err
    assert score_targets.main(["--targets", str(out), "--gt", str(stereo_set), "--out", str(tmp_path)]) == 2
    assert "is a folder" in capsys.readouterr().err
