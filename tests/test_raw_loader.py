"""Tests of dataloaders/raw_loader.py (KITTI raw drives, generic folder, held-out validation, static pairs,
two nearby frames) and dataloaders/factory.py, on a raw-layout miniature made by the synthetic generator and
on the real frames of ../shared/realdata when present."""
import os
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

from dataloaders import raw_loader
from dataloaders.calibration import read_intrinsics
from dataloaders.depth_io import read_depth_png, read_rgb, write_depth_png, write_intrinsics_txt, write_rgb
from dataloaders.factory import build_dataset
from dataloaders.kitti_loader import KittiDepth, LoaderConfig, choose_near_frames
from dataloaders.pose_estimator import PoseEstimator, PoseResult
from dataloaders.raw_loader import (DepthFolder, KittiRawDrives, SequenceConfig,
                                    export_generic_folder_from_synthetic, n_val_frames, projection_tag)
from inverse_warp import flip_pose, translation_parallax_px
from metrics import MetricAccumulator, compute_depth_metrics
from tests.conftest import realdata

HW = (64, 224)  # the smallest size at which SIFT still finds enough features for PnP
N_FRAMES = 14
DRIVES = ("2011_09_26_drive_0001_sync", "2011_09_30_drive_0002_sync")
N_VAL = 2  # ceil(0.1 * 14)
FAKE_POSE = np.array([[1.0, 0.0, 0.02, 0.3], [0.0, 1.0, 0.0, -0.1], [-0.02, 0.0, 1.0, -0.9], [0, 0, 0, 1]])


class FakeEstimator:
    """Returns a fixed pose and records what it was given."""

    def __init__(self, success=True, T=FAKE_POSE):
        self.success, self.T, self.calls = success, np.array(T, dtype=np.float64), []

    def estimate(self, rgb_cur, depth_cur, rgb_near, K):
        self.calls.append({"rgb_cur": rgb_cur.copy(), "rgb_near": rgb_near.copy(), "depth_cur": depth_cur.copy()})
        return PoseResult(T=self.T.copy(), success=self.success, n_matches=40, n_inliers=35, reason="ok")


def plain(**overrides):
    """No augmentation, so images can be compared with the files; no near-duplicate guard, so the train
    split is the split rule alone (the guard has tests of its own)."""
    return SequenceConfig(**{"hflip": False, "jitter": 0.0, "val_guard": False, **overrides})


@pytest.fixture(scope="module")
def synthetic_root(tmp_path_factory):
    """2 drives x 14 frames at 64 x 224 with raw velodyne .bin scans (image_02 only)."""
    from synthetic import SyntheticConfig, generate_dataset
    root = tmp_path_factory.mktemp("synthetic") / "kitti"
    generate_dataset(root, SyntheticConfig(n_drives=2, n_frames=N_FRAMES, height=HW[0], width=HW[1], workers=1,
                                           velodyne_bin=True))
    return root


@pytest.fixture(scope="module")
def raw_root(synthetic_root):
    return synthetic_root / "kitti_raw"


@pytest.fixture
def cache(tmp_path):
    return str(tmp_path / "projected")


def frame_of(name):
    return int(name.rsplit("/", 1)[1])


def image_path(raw_root, drive, frame):
    return raw_root / drive[:10] / drive / "image_02" / "data" / f"{frame:010d}.png"


@pytest.fixture(scope="module")
def images(raw_root):
    """drive -> the N_FRAMES images (H x W x 3 uint8) of the miniature."""
    return {drive: [read_rgb(image_path(raw_root, drive, f)) for f in range(N_FRAMES)] for drive in DRIVES}


def which_frame(images, drive, image):
    """The frame of ``drive`` whose image equals ``image`` (3 x H x W tensor, unaugmented)."""
    image = image.permute(1, 2, 0).numpy()
    hits = [f for f, candidate in enumerate(images[drive]) if np.array_equal(candidate, image)]
    assert len(hits) == 1
    return hits[0]


# ----------------------------------------------------------------------------------------------
# KITTI raw drives: listing, projection, cache
# ----------------------------------------------------------------------------------------------
def test_raw_drive_projection_equals_the_official_velodyne_raw(raw_root, synthetic_root, cache):
    ds = KittiRawDrives(raw_root, "train", plain(projection_cache_dir=cache))
    assert [s.name for s in ds.samples] == [f"{d}/image_02/{f:010d}" for d in DRIVES for f in range(N_FRAMES - N_VAL)]
    assert ds.gt_kind is None and ds.n_frames_without_scan == 0
    n_compared = 0
    for index, record in enumerate(ds.samples):
        sample = ds[index]
        assert set(sample) == {"rgb", "d", "K", "name"}
        assert sample["rgb"].shape == (3, *HW) and sample["d"].shape == (1, *HW)
        K = read_intrinsics(raw_root / record.drive[:10] / "calib_cam_to_cam.txt", "image_02")
        assert np.allclose(sample["K"].numpy(), K, atol=1e-4)
        split = "train" if record.drive == DRIVES[0] else "val"
        official = (synthetic_root / "data_depth_velodyne" / split / record.drive / "proj_depth" / "velodyne_raw"
                    / "image_02" / f"{record.frame:010d}.png")
        if official.is_file():  # frames 5..N-6
            expected = torch.from_numpy(read_depth_png(official))
            assert torch.equal(sample["d"][0] > 0, expected > 0)
            # the generator projects camera-frame float64 points, the loader float32 scans through the
            # 6-digit calibration text: a value may round to the neighbouring 1/256 m step
            assert torch.allclose(sample["d"][0], expected, rtol=0, atol=1 / 256 + 1e-6)
            n_compared += 1
    assert n_compared == 2 * 4  # frames 5..8 of both drives are train frames


def test_projection_cache_is_written_once_and_reused(raw_root, cache, monkeypatch):
    first = KittiRawDrives(raw_root, "train", plain(projection_cache_dir=cache))
    assert first.project_all() == len(first)
    pngs = sorted(Path(cache).rglob("*.png"))
    assert len(pngs) == len(first) and not list(Path(cache).rglob("*.tmp"))
    assert all(str(r.sparse_path).startswith(cache) for r in first.samples)
    assert first.project_all() == 0
    reference = first[5]["d"]

    def no_projection(*args, **kwargs):
        raise AssertionError("the cache should have been used")

    monkeypatch.setattr(raw_loader, "project_velodyne", no_projection)
    second = KittiRawDrives(raw_root, "train", plain(projection_cache_dir=cache))
    assert second.project_all() == 0
    assert torch.equal(second[5]["d"], reference)
    assert sorted(Path(cache).rglob("*.png")) == pngs


def test_a_shared_projection_cache_never_serves_another_folders_scans(raw_root, cache, tmp_path):
    """Two data folders with the same drive names and calibration but other scans share --projection-cache:
    each gets the projection of its own scans (keyed by drive, camera and calibration only, the second
    read the first's maps)."""
    import shutil
    first = KittiRawDrives(raw_root, "train", plain(projection_cache_dir=cache))
    reference = first[0]["d"]
    other = tmp_path / "other"
    shutil.copytree(raw_root, other, symlinks=False)
    scan = Path(str(first.samples[0].scan_path).replace(str(raw_root), str(other)))
    points = np.fromfile(scan, dtype="<f4").reshape(-1, 4)
    points[:, :3] *= 1.25  # the same frame of another recording: every point farther
    points.tofile(scan)
    second = KittiRawDrives(other, "train", plain(projection_cache_dir=cache))
    moved = second[0]["d"]
    valid = (moved > 0) & (reference > 0)
    assert valid.any() and not torch.equal(moved, reference)
    assert torch.equal(second[1]["d"], first[1]["d"])  # an unchanged scan's map is still the same


def test_fresh_projection_equals_what_the_cache_returns_later(raw_root, cache):
    ds = KittiRawDrives(raw_root, "train", plain(projection_cache_dir=cache))
    projected, made = ds.sparse_depth(ds.samples[3])
    cached, made_again = ds.sparse_depth(ds.samples[3])
    assert made and not made_again and np.array_equal(projected, cached)


def test_unreadable_cache_entry_is_reprojected(raw_root, cache):
    ds = KittiRawDrives(raw_root, "train", plain(projection_cache_dir=cache))
    good = ds[2]["d"]
    ds.samples[2].sparse_path.write_bytes(b"not a png")
    with pytest.warns(UserWarning, match="re-projecting"):
        again = ds[2]["d"]
    assert torch.equal(again, good)
    assert torch.equal(ds[2]["d"], good)  # repaired


def test_cache_folder_follows_the_calibration():
    P = np.hstack([np.eye(3), np.zeros((3, 1))])
    moved = P.copy()
    moved[0, 3] = 0.01
    assert projection_tag(P, HW, 0.1) == projection_tag(P.copy(), HW, 0.1)
    assert len({projection_tag(P, HW, 0.1), projection_tag(moved, HW, 0.1), projection_tag(P, (64, 192), 0.1),
                projection_tag(P, HW, 0.2)}) == 4


def test_default_cache_folder_is_under_the_raw_root(tmp_path, raw_root):
    root = tmp_path / "raw"
    shutil.copytree(raw_root / "2011_09_26", root / "2011_09_26")
    ds = KittiRawDrives(root, "train", plain())
    assert ds.project_all() == len(ds) == N_FRAMES - N_VAL
    assert len(list((root / raw_loader.PROJECTION_CACHE_NAME).rglob("*.png"))) == len(ds)


def test_drive_selection_and_date_or_drive_folder_roots(raw_root, cache):
    only = KittiRawDrives(raw_root, "train", plain(projection_cache_dir=cache, drives=("*_0002_sync",)))
    assert {r.drive for r in only.samples} == {DRIVES[1]}
    both = KittiRawDrives(raw_root, "train", plain(projection_cache_dir=cache, drives=list(DRIVES)))
    assert len(both) == 2 * (N_FRAMES - N_VAL)
    with pytest.raises(FileNotFoundError, match="2011_09_26_drive_0009_sync") as info:
        KittiRawDrives(raw_root, "train", plain(projection_cache_dir=cache, drives=("2011_09_26_drive_0009_sync",)))
    assert DRIVES[0] in str(info.value)  # the available drives are listed
    date = KittiRawDrives(raw_root / "2011_09_30", "train", plain(projection_cache_dir=cache))
    drive = KittiRawDrives(raw_root / "2011_09_30" / DRIVES[1], "train", plain(projection_cache_dir=cache))
    assert [r.name for r in date.samples] == [r.name for r in drive.samples] == [r.name for r in only.samples]
    via_dataset_root = KittiRawDrives(raw_root.parent, "train", plain(projection_cache_dir=cache))
    assert len(via_dataset_root) == len(both)
    with pytest.raises(FileNotFoundError, match="no KITTI raw drive"):
        KittiRawDrives(raw_root.parent / "data_depth_velodyne", "train", plain(projection_cache_dir=cache))


def test_missing_calibration_names_the_file_and_drive(tmp_path, raw_root):
    root = tmp_path / "raw"
    shutil.copytree(raw_root / "2011_09_26", root / "2011_09_26")
    (root / "2011_09_26" / "calib_velo_to_cam.txt").unlink()
    with pytest.raises(FileNotFoundError) as info:
        KittiRawDrives(root, "train", plain(projection_cache_dir=str(tmp_path / "c")))
    assert "calib_velo_to_cam.txt" in str(info.value) and DRIVES[0] in str(info.value)


def test_frames_without_a_scan_are_near_frames_only(tmp_path, raw_root):
    root = tmp_path / "raw"
    shutil.copytree(raw_root / "2011_09_26", root / "2011_09_26")
    (root / "2011_09_26" / DRIVES[0] / "velodyne_points" / "data" / "0000000004.bin").unlink()
    ds = KittiRawDrives(root, "train", plain(projection_cache_dir=str(tmp_path / "c"), with_near=True,
                                             near_window=1), pose_estimator=FakeEstimator())
    assert 4 not in [r.frame for r in ds.samples] and ds.n_frames_without_scan == 1
    assert ds.samples[[r.frame for r in ds.samples].index(3)].near_frames == (2, 4)


# ----------------------------------------------------------------------------------------------
# Train / val split and held-out validation
# ----------------------------------------------------------------------------------------------
def test_val_is_the_tail_of_each_drive_and_never_enters_training(raw_root, cache):
    train = KittiRawDrives(raw_root, "train", plain(projection_cache_dir=cache, with_near=True, near_window=3),
                           pose_estimator=FakeEstimator())
    val = KittiRawDrives(raw_root, "val", plain(projection_cache_dir=cache))
    assert [r.name for r in val.samples] == [f"{d}/image_02/{f:010d}" for d in DRIVES for f in (12, 13)]
    assert not {r.name for r in train.samples} & {r.name for r in val.samples}
    assert all(max(r.near_frames) < N_FRAMES - N_VAL for r in train.samples)
    assert [n_val_frames(n, 0.1) for n in (1, 2, 9, 10, 11, 14)] == [0, 1, 1, 1, 2, 2]
    everything = KittiRawDrives(raw_root, "train", plain(projection_cache_dir=cache, val_fraction=0.0))
    assert len(everything) == 2 * N_FRAMES
    with pytest.raises(FileNotFoundError, match="val_fraction is 0"):
        KittiRawDrives(raw_root, "val", plain(projection_cache_dir=cache, val_fraction=0.0))


def test_heldout_points_are_ten_percent_disjoint_fixed_and_scored_like_by_hand(raw_root, cache):
    val = KittiRawDrives(raw_root, "val", SequenceConfig(projection_cache_dir=cache, require_gt=True))
    full = KittiRawDrives(raw_root, "val", SequenceConfig(projection_cache_dir=cache, holdout_fraction=0.0))
    assert val.gt_kind == "heldout_lidar" and full.gt_kind is None
    assert "gt" not in full[0] and "gt_is_heldout" not in full[0]
    patterns = []
    for index in range(len(val)):
        sample, whole = val[index], full[index]["d"]
        d, gt = sample["d"], sample["gt"]
        n_points = int((whole > 0).sum())
        assert int((gt > 0).sum()) == round(0.1 * n_points) > 0
        assert not torch.any((d > 0) & (gt > 0))
        assert torch.equal(d + gt, whole)
        assert bool(sample["gt_is_heldout"])
        val.set_epoch(index + 3)
        assert torch.equal(val[index]["gt"], gt)  # the same points every epoch ...
        again = KittiRawDrives(raw_root, "val", SequenceConfig(projection_cache_dir=cache))
        assert torch.equal(again[index]["gt"], gt)  # ... and every run
        patterns.append((gt > 0).flatten())
    assert not torch.equal(patterns[0], patterns[1])
    other_seed = KittiRawDrives(raw_root, "val", SequenceConfig(projection_cache_dir=cache, holdout_seed=1))
    assert not torch.equal(other_seed[0]["gt"], val[0]["gt"])

    # metrics on the held-out points, by hand: a prediction 2 % too far everywhere
    batch = next(iter(DataLoader(val, batch_size=len(val))))
    assert batch["gt_is_heldout"].dtype == torch.bool and bool(batch["gt_is_heldout"].all())
    pred = 1.02 * full[0]["d"].new_full(batch["gt"].shape, 20.0)
    pred[batch["gt"] > 0] = 1.02 * batch["gt"][batch["gt"] > 0]
    accumulator = MetricAccumulator()
    per_image = accumulator.add(pred, batch["gt"])
    for i, metrics in enumerate(per_image):
        gt_i, pred_i = batch["gt"][i, 0].double().numpy(), pred[i, 0].double().numpy()
        valid = gt_i > 0
        err = pred_i[valid] - gt_i[valid]
        assert metrics["n_pixels"] == valid.sum()
        assert metrics["rmse"] == pytest.approx(1000 * np.sqrt(np.mean(err ** 2)), rel=1e-6)
        assert metrics["mae"] == pytest.approx(1000 * np.mean(np.abs(err)), rel=1e-6)
        inv = 1000 * (1 / gt_i[valid] - 1 / pred_i[valid])
        assert metrics["irmse"] == pytest.approx(np.sqrt(np.mean(inv ** 2)), rel=1e-5)
        assert metrics == pytest.approx(compute_depth_metrics(pred[i], batch["gt"][i]))
    assert accumulator.mean()["rmse"] == pytest.approx(np.mean([m["rmse"] for m in per_image]))


def test_dataloader_workers_project_and_hold_out_like_one_process(raw_root, tmp_path):
    """Workers project the scans into a fresh cache concurrently and hold out the same points."""
    config = SequenceConfig(projection_cache_dir=str(tmp_path / "fresh"), val_fraction=0.3)
    parallel = list(DataLoader(KittiRawDrives(raw_root, "val", config), batch_size=3, num_workers=2))
    serial = list(DataLoader(KittiRawDrives(raw_root, "val", config), batch_size=3, num_workers=0))
    assert len(serial) == 4  # 2 drives x ceil(0.3 * 14) = 10 frames
    for a, b in zip(serial, parallel):
        assert a["name"] == b["name"]
        assert torch.equal(a["d"], b["d"]) and torch.equal(a["gt"], b["gt"])
    assert len(list((tmp_path / "fresh").rglob("*.png"))) == 10 and not list((tmp_path / "fresh").rglob("*.tmp"))


def test_dense_training_on_a_gt_free_layout_is_refused(raw_root, cache):
    with pytest.raises(ValueError, match="no ground truth"):
        KittiRawDrives(raw_root, "train", SequenceConfig(projection_cache_dir=cache, require_gt=True))
    with pytest.raises(ValueError, match="holdout_fraction"):
        KittiRawDrives(raw_root, "val", SequenceConfig(projection_cache_dir=cache, require_gt=True,
                                                       holdout_fraction=0.0))
    with pytest.raises(ValueError, match="split"):
        KittiRawDrives(raw_root, "select", SequenceConfig(projection_cache_dir=cache))


# ----------------------------------------------------------------------------------------------
# Nearby frames: PnP, two sides, static pairs
# ----------------------------------------------------------------------------------------------
def test_pnp_poses_are_valid_for_most_pairs_and_match_the_true_motion(raw_root, synthetic_root, images, cache):
    from dataloaders.pose_estimator import pose_errors, relative_pose_from_absolute
    from synthetic import read_poses
    ds = KittiRawDrives(raw_root, "train", plain(projection_cache_dir=cache, with_near=True, near_window=1),
                        pose_estimator=PoseEstimator(method="sift", min_inliers=12))
    n_valid = 0
    for index, record in enumerate(ds.samples):
        sample = ds[index]
        assert not bool(sample["pose_static"])
        if not bool(sample["pose_valid"]):
            continue
        n_valid += 1
        near = which_frame(images, record.drive, sample["rgb_near"])
        poses = read_poses(synthetic_root / "synthetic_extras" / record.drive / "poses_image_02.txt")
        rot_err, trans_err, _ = pose_errors(sample["pose"].double().numpy(),
                                            relative_pose_from_absolute(poses[record.frame], poses[near]))
        assert rot_err < 1.0 and trans_err < 0.3
    assert n_valid >= 0.8 * len(ds)


def test_choose_near_frames_rules():
    rng = np.random.default_rng(0)
    assert choose_near_frames(5, (4, 6), 2, 1, rng) == [4, 6]
    for _ in range(20):
        first, second = choose_near_frames(5, (2, 3, 4, 6, 7, 8), 2, 3, rng)
        assert first < 5 < second and 5 - first == second - 5
    assert choose_near_frames(5, (3, 6, 7, 8), 2, 1, rng) == [3, 6]  # t - 1 missing: nearest earlier frame
    assert sorted(choose_near_frames(0, (1, 2), 2, 2, rng)) == [1, 2]  # sequence start: both later
    assert sorted(choose_near_frames(9, (7, 8), 2, 2, rng)) == [7, 8]  # sequence end: both earlier
    assert choose_near_frames(0, (1,), 2, 3, rng) == [1, None]
    assert {choose_near_frames(5, (4, 6), 1, 1, np.random.default_rng(s))[0] for s in range(20)} == {4, 6}


@pytest.mark.parametrize("layout", ["kitti_raw", "kitti"])
def test_two_nearby_frames_lie_on_opposite_sides(layout, raw_root, synthetic_root, images, cache):
    config = plain(with_near=True, n_near=2, near_window=3, projection_cache_dir=cache)
    if layout == "kitti":
        ds = KittiDepth(synthetic_root, "train", LoaderConfig(with_near=True, n_near=2, near_window=3,
                                                              hflip=False, jitter=0.0, require_gt=False),
                        pose_estimator=FakeEstimator())
    else:
        ds = KittiRawDrives(raw_root, "train", config, pose_estimator=FakeEstimator())
    offsets = set()
    for index, record in enumerate(ds.samples):
        for epoch in range(6):
            ds.set_epoch(epoch)
            sample = ds[index]
            first = which_frame(images, record.drive, sample["rgb_near"])
            second = which_frame(images, record.drive, sample["rgb_near2"])
            assert bool(sample["pose_valid"]) and bool(sample["pose_valid2"])
            assert np.allclose(sample["pose2"].numpy(), FAKE_POSE, atol=1e-6)
            assert first != second and first in record.near_frames and second in record.near_frames
            if 3 <= record.frame <= 8:  # both sides present within the window
                assert first < record.frame < second and record.frame - first == second - record.frame
                offsets.add(second - record.frame)
    assert offsets == {1, 2, 3}


def test_two_nearby_frames_flip_and_jitter_together(raw_root, cache):
    flat = KittiRawDrives(raw_root, "train", plain(with_near=True, n_near=2, projection_cache_dir=cache),
                          pose_estimator=FakeEstimator())
    ds = KittiRawDrives(raw_root, "train", SequenceConfig(with_near=True, n_near=2, projection_cache_dir=cache,
                                                          hflip=True, jitter=0.0), pose_estimator=FakeEstimator())
    outcomes = set()
    for epoch in range(8):
        flat.set_epoch(epoch)
        ds.set_epoch(epoch)
        reference, sample = flat[6], ds[6]
        flipped = not torch.equal(sample["rgb"], reference["rgb"])
        outcomes.add(flipped)
        if flipped:
            assert torch.equal(sample["rgb_near2"], torch.flip(reference["rgb_near2"], dims=[2]))
            assert np.allclose(sample["pose"].numpy(), flip_pose(FAKE_POSE), atol=1e-6)
            assert np.allclose(sample["pose2"].numpy(), flip_pose(FAKE_POSE), atol=1e-6)
    assert outcomes == {True, False}
    failing = KittiRawDrives(raw_root, "train", SequenceConfig(with_near=True, n_near=2, projection_cache_dir=cache,
                                                               jitter=0.2), pose_estimator=FakeEstimator(False))
    sample = failing[4]
    assert torch.equal(sample["rgb_near"], sample["rgb"]) and torch.equal(sample["rgb_near2"], sample["rgb"])
    assert not bool(sample["pose_valid2"]) and torch.equal(sample["pose2"], torch.eye(4))
    single = KittiRawDrives(raw_root, "train", plain(with_near=True, n_near=2, near_window=1,
                                                     projection_cache_dir=cache), pose_estimator=FakeEstimator())
    first = single[0]  # frame 0, window 1: one neighbour only
    assert bool(first["pose_valid"]) and not bool(first["pose_valid2"])
    assert torch.equal(first["rgb_near2"], first["rgb"])


def test_static_pairs_are_skipped_and_reported(raw_root, cache, monkeypatch):
    T_still = np.eye(4)
    T_still[2, 3] = -0.04  # 4 cm: the car stands still
    T_moving = np.eye(4)
    T_moving[2, 3] = -0.5

    def fake_estimate(T):
        return lambda self, rgb_cur, depth_cur, rgb_near, K: PoseResult(T=T.copy(), success=True, n_matches=50,
                                                                         n_inliers=40, reason="ok")

    config = SequenceConfig(with_near=True, n_near=2, projection_cache_dir=cache, jitter=0.1)
    monkeypatch.setattr(PoseEstimator, "estimate", fake_estimate(T_still))
    ds = KittiRawDrives(raw_root, "train", config)  # its own PoseEstimator, patched
    batch = next(iter(DataLoader(ds, batch_size=6)))
    assert batch["pose_static"].dtype == torch.bool and int(batch["pose_static"].sum()) == 6
    assert int(batch["pose_static2"].sum()) == 6
    assert not batch["pose_valid"].any() and not batch["pose_valid2"].any()
    assert torch.equal(batch["rgb_near"], batch["rgb"]) and torch.equal(batch["pose"], torch.eye(4).expand(6, 4, 4))
    off = KittiRawDrives(raw_root, "train", SequenceConfig(with_near=True, projection_cache_dir=cache,
                                                           static_parallax_px=0.0))
    assert bool(off[0]["pose_valid"]) and not bool(off[0]["pose_static"])
    reference_rule = KittiRawDrives(raw_root, "train", SequenceConfig(with_near=True, projection_cache_dir=cache,
                                                                      static_parallax_px=0.0, static_translation_m=0.1))
    assert bool(reference_rule[0]["pose_static"]) and not bool(reference_rule[0]["pose_valid"])
    monkeypatch.setattr(PoseEstimator, "estimate", fake_estimate(T_moving))
    moving = KittiRawDrives(raw_root, "train", config)[3]
    assert bool(moving["pose_valid"]) and not bool(moving["pose_static"])


def test_static_pairs_in_the_official_layout_too(synthetic_root):
    T_still = np.eye(4)
    T_still[0, 3] = 0.05
    ds = KittiDepth(synthetic_root, "train", LoaderConfig(with_near=True, require_gt=False),
                    pose_estimator=FakeEstimator(T=T_still))
    sample = ds[0]
    assert bool(sample["pose_static"]) and not bool(sample["pose_valid"])
    assert torch.equal(sample["rgb_near"], sample["rgb"])


# ----------------------------------------------------------------------------------------------
# Training on the raw miniature
# ----------------------------------------------------------------------------------------------
def train_steps(dataset, n_steps, n_batch, train_mode, lr=1e-3):
    """Plain gradient steps of a small network (torch.optim would import torch._dynamo: seconds);
    returns (the loss parts of every step, largest parameter change)."""
    from criteria import DepthCompletionLoss
    from model import DepthCompletionNet
    torch.manual_seed(0)
    net = DepthCompletionNet(modality="rgbd", layers=18, width=16)
    criterion = DepthCompletionLoss(train_mode)
    before = [p.detach().clone() for p in net.parameters()]
    losses = []
    loader = DataLoader(dataset, batch_size=n_batch, shuffle=True, generator=torch.Generator().manual_seed(0))
    for step, batch in zip(range(n_steps), loader):
        total, parts = criterion(net(batch), batch)
        net.zero_grad()
        total.backward()
        with torch.no_grad():
            for param in net.parameters():
                if param.grad is not None:
                    param -= lr * param.grad
        losses.append(parts)
    change = max(float((p.detach() - b).abs().max()) for p, b in zip(net.parameters(), before))
    return losses, change


def test_training_steps_on_the_raw_miniature(raw_root, tmp_path, cache):
    # a 64 x 128 crop keeps the steps cheap (PnP still sees the whole 64 x 224 frames)
    config = SequenceConfig(with_near=True, near_window=2, projection_cache_dir=cache,
                            pose_cache_dir=str(tmp_path / "poses"), crop_hw=(64, 128))
    ds = KittiRawDrives(raw_root, "train", config, pose_estimator=PoseEstimator(method="sift", min_inliers=12))
    losses, change = train_steps(ds, 2, 2, "sparse+photo")
    assert len(losses) == 2 and change > 0
    for parts in losses:
        assert np.isfinite(parts["total"]) and parts["depth"] > 0 and parts["photo"] > 0


def test_two_nearby_frames_feed_the_minimum_reprojection_loss(raw_root, tmp_path, cache):
    from criteria import DepthCompletionLoss
    config = SequenceConfig(with_near=True, n_near=2, near_window=2, projection_cache_dir=cache,
                            pose_cache_dir=str(tmp_path / "poses"), crop_hw=(64, 128))
    ds = KittiRawDrives(raw_root, "train", config, pose_estimator=PoseEstimator(method="sift", min_inliers=12))
    batch = next(iter(DataLoader(ds, batch_size=2)))
    assert batch["pose_valid"].all() and batch["pose_valid2"].all()
    # a plausible depth (an untrained network's output warps mostly behind the camera)
    pred = torch.full((2, 1, 64, 128), 12.0, requires_grad=True)
    both, parts = DepthCompletionLoss("photo", photo_min_reproj=True)(pred, batch)
    one, _ = DepthCompletionLoss("photo")(pred, batch)
    assert torch.isfinite(both) and parts["depth"] == 0 and parts["photo"] > 0
    assert both.item() < one.item()  # the per-pixel minimum over both frames beats the first frame alone
    both.backward()
    assert torch.isfinite(pred.grad).all() and pred.grad.abs().sum() > 0


# ----------------------------------------------------------------------------------------------
# Generic folder
# ----------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def folder(synthetic_root, tmp_path_factory):
    out = tmp_path_factory.mktemp("generic") / "rig"
    summary = export_generic_folder_from_synthetic(synthetic_root, DRIVES[0], out)
    assert summary == {"out_dir": str(out), "n_frames": N_FRAMES, "source": "velodyne_bin", "image_hw": list(HW)}
    return out


def test_generic_folder_matches_the_raw_drive(folder, raw_root, cache):
    ds = DepthFolder(folder, "train", plain())
    raw = KittiRawDrives(raw_root, "train", plain(projection_cache_dir=cache, drives=(DRIVES[0],)))
    assert [s.name for s in ds.samples] == [f"{f:010d}" for f in range(N_FRAMES - N_VAL)]
    for index in (0, 7):
        a, b = ds[index], raw[index]
        assert a["name"] == b["name"].rsplit("/", 1)[1]
        for key in ("rgb", "d", "K"):
            assert torch.equal(a[key], b[key]), key
    val = DepthFolder(folder, "val", SequenceConfig())
    assert [s.name for s in val.samples] == ["0000000012", "0000000013"] and val.gt_kind == "heldout_lidar"
    assert int((val[0]["gt"] > 0).sum()) == round(0.1 * int(((val[0]["gt"] + val[0]["d"]) > 0).sum()))


@pytest.mark.parametrize("sparse_format", ["npy", "npz"])
def test_generic_folder_float_depth_files(sparse_format, folder, synthetic_root, tmp_path):
    out = tmp_path / "rig"
    export_generic_folder_from_synthetic(synthetic_root, DRIVES[0], out, sparse_format=sparse_format)
    assert len(list((out / "sparse_depth").glob(f"*.{sparse_format}"))) == N_FRAMES
    floats, pngs = DepthFolder(out, "train", plain()), DepthFolder(folder, "train", plain())
    d_float, d_png = floats[4]["d"], pngs[4]["d"]
    assert torch.equal(d_float > 0, d_png > 0)
    assert torch.allclose(d_float, d_png, atol=0.5 / 256)


def test_export_from_a_set_without_scans_uses_velodyne_raw(synthetic_root, tmp_path):
    root = tmp_path / "noscans"
    date, drive = DRIVES[0][:10], DRIVES[0]
    (root / "kitti_raw" / date / drive).mkdir(parents=True)
    for name in ("calib_cam_to_cam.txt", "calib_velo_to_cam.txt"):
        os.symlink(synthetic_root / "kitti_raw" / date / name, root / "kitti_raw" / date / name)
    os.symlink(synthetic_root / "kitti_raw" / date / drive / "image_02", root / "kitti_raw" / date / drive / "image_02")
    os.symlink(synthetic_root / "data_depth_velodyne", root / "data_depth_velodyne")
    summary = export_generic_folder_from_synthetic(root, drive, tmp_path / "rig")
    assert summary["source"] == "velodyne_raw" and summary["n_frames"] == N_FRAMES - 10  # frames 5..N-6
    assert sorted(p.stem for p in (tmp_path / "rig" / "images").iterdir()) == [f"{f:010d}" for f in range(5, 9)]
    with pytest.raises(ValueError, match="not empty"):
        export_generic_folder_from_synthetic(root, drive, tmp_path / "rig")


def test_make_generic_folder_cli(synthetic_root, tmp_path, capsys):
    from scripts.make_generic_folder import main
    out = tmp_path / "rig"
    assert main(["--synthetic-root", str(synthetic_root), "--out", str(out), "--format", "npz"]) == 0
    assert f"{N_FRAMES} frames of {DRIVES[0]}" in capsys.readouterr().out
    assert len(DepthFolder(out, "train", plain())) == N_FRAMES - N_VAL
    assert main(["--synthetic-root", str(synthetic_root), "--out", str(out)]) == 2
    assert "not empty" in capsys.readouterr().err
    assert main(["--synthetic-root", str(tmp_path / "none"), "--out", str(tmp_path / "x")]) == 2


def make_folder(root, stems=("a", "b", "c"), hw=(32, 64)):
    """A tiny generic folder: images a/b/c.png, sparse_depth/*.png, intrinsics.txt."""
    for i, stem in enumerate(stems):
        write_rgb(root / "images" / f"{stem}.png", np.full((*hw, 3), 20 * i, np.uint8))
        depth = np.zeros(hw, np.float32)
        depth[::4, ::5] = 5.0 + i
        write_depth_png(root / "sparse_depth" / f"{stem}.png", depth)
    write_intrinsics_txt(root / "intrinsics.txt", np.array([[50.0, 0, 31.5], [0, 50.0, 15.5], [0, 0, 1]]))
    return root


def test_generic_folder_missing_partners_name_both_files(tmp_path):
    root = make_folder(tmp_path / "f")
    (root / "sparse_depth" / "b.png").unlink()
    with pytest.raises(FileNotFoundError) as info:
        DepthFolder(root, "train", plain())
    assert str(root / "images" / "b.png") in str(info.value) and str(root / "sparse_depth" / "b") in str(info.value)
    root = make_folder(tmp_path / "g")
    (root / "images" / "c.png").unlink()
    with pytest.raises(FileNotFoundError) as info:
        DepthFolder(root, "train", plain())
    assert str(root / "sparse_depth" / "c.png") in str(info.value) and str(root / "images" / "c") in str(info.value)


def test_generic_folder_bad_inputs_are_clear_errors(tmp_path):
    root = make_folder(tmp_path / "f")
    write_rgb(root / "images" / "a.jpg", np.zeros((32, 64, 3), np.uint8))
    with pytest.raises(ValueError) as info:
        DepthFolder(root, "train", plain())
    assert str(root / "images" / "a.jpg") in str(info.value) and str(root / "images" / "a.png") in str(info.value)
    (root / "images" / "a.jpg").unlink()

    (root / "intrinsics.txt").write_text("50 0 31.5\n0 50 15.5\n0 0 1\n")  # 3 x 3 layout is fine
    assert np.allclose(DepthFolder(root, "train", plain(val_fraction=0.0))[0]["K"].numpy(),
                       [[50, 0, 31.5], [0, 50, 15.5], [0, 0, 1]])
    (root / "intrinsics.txt").write_text("50 0 31.5 0 50 15.5 0 0\n")
    with pytest.raises(ValueError, match="intrinsics.txt"):
        DepthFolder(root, "train", plain())
    (root / "intrinsics.txt").unlink()
    with pytest.raises(FileNotFoundError, match="intrinsics.txt"):
        DepthFolder(root, "train", plain())

    root = make_folder(tmp_path / "g")
    (root / "sparse_depth" / "b.png").unlink()
    np.savez(root / "sparse_depth" / "b.npz", x=np.zeros((32, 64)), y=np.zeros((32, 64)))
    with pytest.raises(ValueError, match="b.npz"):
        DepthFolder(root, "train", plain(val_fraction=0.0))[1]
    np.save(root / "sparse_depth" / "c.npy", np.zeros((32, 64), np.int32))
    (root / "sparse_depth" / "c.png").unlink()
    with pytest.raises(ValueError, match="c.npy"):
        DepthFolder(root, "train", plain(val_fraction=0.0))[2]

    root = make_folder(tmp_path / "h")
    write_depth_png(root / "sparse_depth" / "a.png", np.zeros((16, 64), np.float32))
    with pytest.raises(ValueError) as info:
        DepthFolder(root, "train", plain())[0]
    assert str(root / "sparse_depth" / "a.png") in str(info.value) and str(root / "images" / "a.png") in str(info.value)
    import cv2
    cv2.imwrite(str(root / "sparse_depth" / "a.png"), np.zeros((32, 64), np.uint8))
    with pytest.raises(ValueError, match="16-bit"):
        DepthFolder(root, "train", plain())[0]
    with pytest.raises(FileNotFoundError, match="images"):
        DepthFolder(tmp_path, "train", plain())


def test_generic_folder_float_depth_cleaning_and_odd_stems_in_the_pose_cache(tmp_path):
    root = make_folder(tmp_path / "my rig", stems=("frame 1", "frame 2", "frame 3"))
    depth = np.full((32, 64), np.nan, np.float32)
    depth[0, :3] = [-1.0, 0.0, 7.5]
    (root / "sparse_depth" / "frame 2.png").unlink()
    np.save(root / "sparse_depth" / "frame 2.npy", depth)
    config = plain(with_near=True, near_window=1, val_fraction=0.0, pose_cache_dir=str(tmp_path / "poses"),
                   crop_hw=(32, 64))
    estimator = FakeEstimator()
    ds = DepthFolder(root, "train", config, pose_estimator=estimator)
    d = ds[1]["d"][0]
    assert int((d > 0).sum()) == 1 and float(d[0, 2]) == 7.5
    n_calls = len(estimator.calls)
    assert n_calls == 1 and len(list((tmp_path / "poses").glob("*.json"))) == 1
    fresh = FakeEstimator()
    DepthFolder(root, "train", config, pose_estimator=fresh)[1]
    assert fresh.calls == []


# ----------------------------------------------------------------------------------------------
# Factory
# ----------------------------------------------------------------------------------------------
def test_factory_builds_every_layout(synthetic_root, raw_root, folder, cache):
    assert isinstance(build_dataset("kitti", synthetic_root, "val", LoaderConfig()), KittiDepth)
    raw = build_dataset("kitti_raw", raw_root, "val", SequenceConfig(projection_cache_dir=cache))
    assert isinstance(raw, KittiRawDrives) and raw.gt_kind == "heldout_lidar"
    plain_config = LoaderConfig(require_gt=False, hflip=False)  # a LoaderConfig gets the sequence defaults
    assert isinstance(build_dataset("folder", folder, "train", plain_config), DepthFolder)
    with pytest.raises(ValueError, match="unknown data layout"):
        build_dataset("nuscenes", raw_root, "train")
    with pytest.raises(ValueError, match="select"):
        build_dataset("folder", folder, "select")
    with pytest.raises(ValueError, match="drives"):
        build_dataset("kitti", synthetic_root, "train", SequenceConfig(drives=("x",)))
    config = SequenceConfig(n_near=2, drives=("x",))
    assert SequenceConfig.from_dict(config.to_dict()) == config


# ----------------------------------------------------------------------------------------------
# Real KITTI frames
# ----------------------------------------------------------------------------------------------
def link_tree(pairs):
    for src, dst in pairs:
        dst.parent.mkdir(parents=True, exist_ok=True)
        os.symlink(src, dst)


def test_real_raw_scans_load_project_and_train(tmp_path):
    """The first 3 of Udacity's raw KITTI frames + scans (2011_09_26 calibration from packnet_kitti_tiny) as a
    raw drive; trained at a 128 x 384 bottom crop to stay fast."""
    scans, calib = realdata("udacity_sfnd_kitti") / "2011_09_26", realdata("packnet_kitti_tiny") / "2011_09_26"
    drive = tmp_path / "raw" / "2011_09_26" / "2011_09_26_drive_udacity_sync"
    link_tree([(f, drive / sub / f.name) for sub in ("image_02/data", "velodyne_points/data")
               for f in sorted((scans / sub).iterdir())[:3]])
    link_tree([(calib / name, drive.parent / name) for name in ("calib_cam_to_cam.txt", "calib_velo_to_cam.txt")])
    # no near-duplicate guard: at ~0.25 m per frame both training frames predict the val frame's held-out
    # points better than its own points do (test_real_slow_drive_guard_and_static_pairs tests the guard)
    config = SequenceConfig(with_near=True, near_window=1, crop_hw=(128, 384), projection_cache_dir=str(tmp_path / "c"),
                            pose_cache_dir=str(tmp_path / "poses"), cameras=("image_02",), val_guard=False)
    ds = KittiRawDrives(tmp_path / "raw", "train", config, pose_estimator=PoseEstimator(method="sift"))
    assert [r.frame for r in ds.samples] == [0, 1]  # frame 2 is the val frame
    assert ds.project_all() == 2
    full = read_depth_png(ds.samples[0].sparse_path)
    assert full.shape == (375, 1242) and 0.025 < (full > 0).mean() < 0.045  # ~3.5 % of the pixels
    assert 3.0 < full[full > 0].min() and full.max() < 90.0
    for index in range(2):
        sample = ds[index]
        assert sample["rgb"].shape == (3, 128, 384) and bool(sample["pose_valid"])
        assert not bool(sample["pose_static"])
        t = sample["pose"][:3, 3].double().numpy()
        near = 1 - index  # window 1 within the train frames 0..1
        assert (near - index) * t[2] < -0.15 and np.linalg.norm(t[:2]) < 0.05  # driving forward ~0.25 m/frame
    losses, change = train_steps(ds, 1, 2, "sparse+photo")
    assert np.isfinite(losses[0]["total"]) and losses[0]["photo"] > 0 and change > 0


def test_real_packnet_frames_through_the_generic_folder(tmp_path):
    """packnet_kitti_tiny's image_02 frames, their .npz LiDAR maps and cam.txt (3 x 3) as a generic folder."""
    src = realdata("packnet_kitti_tiny") / "2011_09_26" / "2011_09_26_drive_0023_sync"
    root = tmp_path / "rig"
    link_tree([(f, root / "images" / f.name) for f in sorted((src / "image_02" / "data").iterdir())])
    link_tree([(f, root / "sparse_depth" / f.name)
               for f in sorted((src / "proj_depth" / "velodyne" / "image_02").iterdir())])
    link_tree([(src / "image_02" / "cam.txt", root / "intrinsics.txt")])
    config = SequenceConfig(with_near=True, near_window=1, hflip=False, jitter=0.0)
    with pytest.warns(UserWarning, match="1 training frame"):
        ds = DepthFolder(root, "train", config, pose_estimator=PoseEstimator(method="sift"))
    # frame 6 is val; at 0.9 m per frame, copying frame 5's LiDAR still predicts frame 6's held-out points a
    # little better than frame 6's own points do (RMSE 4.62 vs 4.82 m), so the guard leaves frame 5 out
    assert [s.name for s in ds.samples] == [f"{f:010d}" for f in range(5)]
    found = ds.near_duplicates[str(root)]
    assert found["frames"] == ["0000000005"] and found["copy_rmse_m"][5] < found["own_rmse_m"] < found["copy_rmse_m"][4]
    sample = ds[3]
    assert sample["rgb"].shape == (3, 352, 1216)
    with np.load(src / "proj_depth" / "velodyne" / "image_02" / "0000000003.npz") as data:
        expected = data["velodyne_depth"][375 - 352:, 13:13 + 1216]
    assert torch.equal(sample["d"][0], torch.from_numpy(expected))
    assert np.allclose(sample["K"].numpy(), [[721.5377, 0, 609.5593 - 13], [0, 721.5377, 172.854 - 23], [0, 0, 1]],
                       atol=1e-3)
    assert bool(sample["pose_valid"])
    t = sample["pose"][:3, 3].double().numpy()
    near = [f for f in (2, 4) if np.array_equal(sample["rgb_near"].permute(1, 2, 0).numpy(),
                                                read_rgb(root / "images" / f"{f:010d}.png")[375 - 352:, 13:13 + 1216])]
    assert len(near) == 1
    assert -(near[0] - 3) * t[2] > 0.7 and abs(t[2]) < 1.1  # ~0.9 m per frame (OXTS)
    val = DepthFolder(root, "val", SequenceConfig())
    assert [s.name for s in val.samples] == ["0000000006"] and bool(val[0]["gt_is_heldout"])


def test_real_slow_drive_guard_and_static_pairs(tmp_path):
    """The 40 Udacity frames (the car slows from ~0.25 to ~0.09 m per frame): the frames just before the val
    block are near-duplicates of it and are left out of training; a 9 cm pair is not static by parallax
    (its points move ~4 px) although the reference's 0.1 m rule calls it static."""
    scans, calib = realdata("udacity_sfnd_kitti") / "2011_09_26", realdata("packnet_kitti_tiny") / "2011_09_26"
    drive = tmp_path / "raw" / "2011_09_26" / "2011_09_26_drive_udacity_sync"
    link_tree([(f, drive / sub / f.name) for sub in ("image_02/data", "velodyne_points/data")
               for f in sorted((scans / sub).iterdir())])
    link_tree([(calib / name, drive.parent / name) for name in ("calib_cam_to_cam.txt", "calib_velo_to_cam.txt")])
    config = SequenceConfig(cameras=("image_02",), projection_cache_dir=str(tmp_path / "c"))
    with pytest.warns(UserWarning, match="near-duplicates of the first validation frame"):
        train = KittiRawDrives(tmp_path / "raw", "train", config)
    val = KittiRawDrives(tmp_path / "raw", "val", config)
    assert [r.frame for r in val.samples] == [36, 37, 38, 39]  # ceil(0.1 * 40) = 4
    found = train.near_duplicates[drive.name]
    left_out = sorted(int(name.rsplit("/", 1)[1]) for name in found["frames"])
    assert left_out == [33, 34, 35]  # copied onto frame 36: RMSE 1.65, 2.75, 3.07 m; its own points 3.62 m
    assert [r.frame for r in train.samples] == list(range(33))
    # the first frame kept no longer predicts the val frame's held-out points better than its own points do
    assert found["copy_rmse_m"][left_out[0] - 1] >= found["own_rmse_m"] > max(found["copy_rmse_m"][f] for f in left_out)
    unguarded = KittiRawDrives(tmp_path / "raw", "train", SequenceConfig(cameras=("image_02",), val_guard=False,
                                                                         projection_cache_dir=str(tmp_path / "c")))
    assert [r.frame for r in unguarded.samples] == list(range(36)) and unguarded.near_duplicates == {}

    record = val.samples[2]  # frame 38; its PnP pose to frame 39
    d, rgb = val.sparse_depth(record)[0], read_rgb(record.rgb_path)
    K = np.asarray(record.K)
    result = PoseEstimator(method="sift").estimate(rgb, d, read_rgb(record.frame_paths[39]), K)
    assert result.success and 0.07 < np.linalg.norm(result.T[:3, 3]) < 0.1  # creeping at ~9 cm per frame
    parallax = translation_parallax_px(d, K, result.T[:3, 3])
    assert 2.0 < parallax < 8.0
    assert not val.is_static_pair(result.T, d, K)  # default: 1 px of parallax
    reference = KittiRawDrives(tmp_path / "raw", "val", SequenceConfig(cameras=("image_02",), static_translation_m=0.1,
                                                                       projection_cache_dir=str(tmp_path / "c")))
    assert reference.is_static_pair(result.T, d, K)
    still = np.eye(4)
    still[2, 3] = -0.01  # 1 cm: standing still, PnP noise
    assert val.is_static_pair(still, d, K)


def test_a_missing_default_camera_is_named_once(raw_root, cache):
    import warnings
    with pytest.warns(UserWarning, match="camera.*image_03 not found in 2 of 2 drive") as caught:
        ds = KittiRawDrives(raw_root, "train", plain(projection_cache_dir=cache))  # default cameras: image_02, image_03
    assert sum("image_03 not found" in str(w.message) for w in caught) == 1  # one warning for the dataset
    assert "--cameras image_02" in str(caught[0].message) and ds.missing_cameras == {d: ["image_03"] for d in DRIVES}
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # asked for image_02 only: nothing to say
        KittiRawDrives(raw_root, "train", plain(projection_cache_dir=cache, cameras=("image_02",)))


def test_val_guard_leaves_out_near_duplicates_of_the_val_block(raw_root, cache):
    """On the miniature (64 x 224, ~1 m per frame) the frame before a drive's val block can predict the block's
    first frame better than its own points: the guard leaves such frames out and names them."""
    with pytest.warns(UserWarning, match="left out as near-duplicates"):
        guarded = KittiRawDrives(raw_root, "train", SequenceConfig(projection_cache_dir=cache, cameras=("image_02",)))
    unguarded = KittiRawDrives(raw_root, "train", plain(projection_cache_dir=cache, cameras=("image_02",)))
    assert guarded.near_duplicates and unguarded.near_duplicates == {}
    kept = {r.name for r in guarded.samples}
    for drive, found in guarded.near_duplicates.items():
        frames = sorted(frame_of(name) for name in found["frames"])
        assert frames == list(range(frames[0], N_FRAMES - N_VAL))  # the run just before the val block
        assert not kept & set(found["frames"])
        assert all(found["copy_rmse_m"][f] < found["own_rmse_m"] for f in frames)
        if frames[0] > 0:  # the walk stopped at a frame that is not a near-duplicate
            assert found["copy_rmse_m"][frames[0] - 1] >= found["own_rmse_m"]
    assert kept | {n for found in guarded.near_duplicates.values() for n in found["frames"]} == \
        {r.name for r in unguarded.samples}
