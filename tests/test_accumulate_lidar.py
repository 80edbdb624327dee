"""scripts/accumulate_lidar.py: nearby scans moved into a frame, checked against its own scan."""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "scripts"))
import accumulate_lidar as acc  # noqa: E402
from tests.conftest import realdata  # noqa: E402

K = np.array([[100.0, 0.0, 31.5], [0.0, 100.0, 19.5], [0.0, 0.0, 1.0]])


def test_identity_pose_moves_every_point_onto_itself():
    depth = np.zeros((40, 64), np.float32)
    rng = np.random.default_rng(0)
    rows, cols = rng.integers(0, 40, 60), rng.integers(0, 64, 60)
    depth[rows, cols] = rng.uniform(2, 50, 60)
    assert np.allclose(acc.move_scan(depth, np.eye(4), K), depth, atol=1e-5)


def test_a_forward_move_brings_points_closer_and_spreads_them():
    """The nearby camera 1 m ahead (T_cur->near: X_near = X_cur - (0, 0, 1)): a point at 10 m there is
    at 11 m here, and nearer the principal point."""
    depth = np.zeros((40, 64), np.float32)
    depth[35, 60] = 10.0
    T = np.eye(4)
    T[2, 3] = -1.0
    moved = acc.move_scan(depth, T, K)
    v, u = np.nonzero(moved)
    assert moved[v, u] == pytest.approx([11.0])
    assert abs(u[0] - K[0, 2]) < abs(60 - K[0, 2]) and abs(v[0] - K[1, 2]) < abs(35 - K[1, 2])


def test_consistency_keeps_confirmed_points_only():
    scan = np.zeros((20, 20), np.float32)
    scan[10, 10] = 10.0
    moved = np.zeros_like(scan)
    moved[11, 12] = 10.3   # confirmed: 2 px away, 3 % off
    moved[10, 5] = 10.0    # 5 px away: outside radius 3
    moved[9, 9] = 14.0     # close by but 40 % farther: an occluded point
    keep = acc.consistent_with(moved, scan, radius=3, tolerance=0.05)
    assert keep[11, 12] and not keep[10, 5] and not keep[9, 9] and keep.sum() == 1


def test_only_the_frames_own_scan_confirms_moved_points():
    """A point 3 px from the frame's own point is confirmed; one 3 px beyond that (6 px from anything the
    frame measured) is not, even though the first was added before it (it used to be: a chain)."""
    confirmed = np.zeros((20, 30), np.float32)
    confirmed[10, 10] = 10.0
    first, second = np.zeros_like(confirmed), np.zeros_like(confirmed)
    first[10, 13] = 10.1
    second[10, 16] = 10.2
    target, n_moved, n_kept = acc.merge_moved_scans(confirmed, [first, second], radius=3, tolerance=0.05,
                                                    photo_ok=lambda depth: depth > 0)
    assert target[10, 13] == pytest.approx(10.1) and target[10, 16] == 0 and target[10, 10] == 10.0
    assert (n_moved, n_kept) == (2, 1)


def test_real_drive_gives_denser_targets_in_the_official_layout(tmp_path):
    frames = realdata("udacity_sfnd_kitti") / "2011_09_26"
    calib = realdata("packnet_kitti_tiny") / "2011_09_26"
    drive = tmp_path / "raw" / "2011_09_26" / "2011_09_26_drive_0001_sync"
    for sub, suffix in (("image_02/data", ".png"), ("velodyne_points/data", ".bin")):
        (drive / sub).mkdir(parents=True)
        for path in sorted((frames / sub).glob(f"*{suffix}"))[:4]:
            (drive / sub / path.name).symlink_to(path)
    out = tmp_path / "acc"
    assert acc.main(["--drive", str(drive), "--calib-dir", str(calib), "--out", str(out), "--window", "1",
                     "--val-frames", "1"]) == 0
    from dataloaders.depth_io import read_depth_png
    from dataloaders.kitti_loader import KittiDepth, LoaderConfig
    base = "2011_09_26_drive_0001_sync/proj_depth"
    scan = read_depth_png(out / "data_depth_velodyne" / "train" / base / "velodyne_raw/image_02/0000000001.png")
    target = read_depth_png(out / "data_depth_annotated" / "train" / base / "groundtruth/image_02/0000000001.png")
    kept = (scan > 0) & (target == scan)  # the frame's own points that pass the checks keep their depth
    assert 0.7 < kept.sum() / (scan > 0).sum() < 1.0  # a few (seen through objects, moving) are dropped
    assert (target > 0).sum() > 1.1 * (scan > 0).sum()
    import json
    summary = json.loads((out / "accumulation.json").read_text())
    assert summary["n_frames"] == 4 and summary["density_gain"] > 1.1 and 0.7 < summary["scan_kept"] < 1.0
    train = KittiDepth(out, "train", LoaderConfig(modality="d", require_gt=True))
    val = KittiDepth(out, "val", LoaderConfig(modality="d", require_gt=True))
    assert len(train) == 3 and len(val) == 1 and train[0]["gt"].shape == (1, 352, 1216)
    # the drive is in both splits: a training frame's nearby frames (the photometric term's) are training frames
    near = KittiDepth(out, "train", LoaderConfig(modality="rgbd", require_gt=True, with_near=True, near_window=3))
    assert [record.near_frames for record in near.samples] == [(1, 2), (0, 2), (0, 1)]  # never frame 3 (val)
