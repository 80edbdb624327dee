"""Tests of dataloaders/kitti_loader.py on hand-made miniatures of the official layouts (and real frames if present)."""
import json
import random
import shutil

import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

from dataloaders.calibration import write_cam_to_cam
from dataloaders.depth_io import read_depth_png, read_rgb, write_depth_png, write_intrinsics_txt, write_rgb
from dataloaders.kitti_loader import KittiDepth, LoaderConfig
from dataloaders.pose_estimator import PoseEstimator, PoseResult
from inverse_warp import flip_intrinsics, flip_pose
from tests.conftest import realdata

HW = (40, 72)  # miniature raw image size; auto crop 32 x 64 at top 8, left 4
CROP_TOP, CROP_LEFT = 8, 4
SELECTION_HW = (32, 64)
# Two dates with different calibration, to prove intrinsics are read per date.
CALIB = {"2011_09_26": {2: (50.0, 35.3, 20.7), 3: (50.0, 36.1, 20.7)},
         "2011_09_28": {2: (60.0, 34.2, 19.4), 3: (60.0, 33.6, 19.4)}}
DRIVES = {"train": ["2011_09_26_drive_0001_sync", "2011_09_28_drive_0002_sync"],
          "val": ["2011_09_26_drive_0005_sync"]}
DRIVE_INDEX = {"2011_09_26_drive_0001_sync": 0, "2011_09_28_drive_0002_sync": 1, "2011_09_26_drive_0005_sync": 2}
FRAMES = [f for f in range(10) if f != 4]  # frame 4 is absent everywhere: neighbours must skip it
CAMERAS = ("image_02", "image_03")
FAKE_POSE = np.array([[1.0, 0.0, 0.02, 0.3], [0.0, 1.0, 0.0, -0.1], [-0.02, 0.0, 1.0, -0.9], [0, 0, 0, 1]])


# ----------------------------------------------------------------------------------------------
# Miniature writer
# ----------------------------------------------------------------------------------------------
def sample_code(drive, camera, frame):
    """Depth value (metres) that identifies a (drive, camera, frame) in the miniature."""
    return 1.0 + frame + 10.0 * DRIVE_INDEX[drive] + 50.0 * (camera == "image_03")


def make_rgb(drive, camera, frame, hw=HW):
    """Channel 0 encodes the frame, channel 1 the drive and camera, channel 2 is a left-right ramp."""
    rgb = np.zeros((*hw, 3), np.uint8)
    rgb[..., 0] = 10 + 20 * frame
    rgb[..., 1] = 60 * DRIVE_INDEX[drive] + 30 * (camera == "image_03")
    rgb[..., 2] = np.arange(hw[1])[None, :] * 3
    return rgb


def make_sparse(code, hw=HW):
    v, u = np.mgrid[:hw[0], :hw[1]]
    return np.where((v % 4 == 1) & (u % 5 == 2), code, 0.0).astype(np.float32)


def make_gt(code, hw=HW):
    v, u = np.mgrid[:hw[0], :hw[1]]
    return np.where((v % 2 == 0) & (u % 2 == 1), code, 0.0).astype(np.float32)


def make_beam(hw=HW):
    """Beam index map matching make_sparse: row v carries beam v // 4 (stored + 1)."""
    v, u = np.mgrid[:hw[0], :hw[1]]
    return np.where((v % 4 == 1) & (u % 5 == 2), v // 4 + 1, 0).astype(np.uint8)


def projection(fx, cx, cy):
    return np.array([[fx, 0, cx, 0.0], [0, fx, cy, 0.0], [0, 0, 1, 0.0]])


def full_K(drive, camera):
    fx, cx, cy = CALIB[drive[:10]][int(camera[-1])]
    return np.array([[fx, 0, cx], [0, fx, cy], [0, 0, 1.0]])


def make_miniature(root, splits=("train", "val"), extras=False, selection=False, test=False, seed=0):
    """Write a tiny official-layout dataset under ``root``, files created in random order."""
    jobs = []
    for date, cams in CALIB.items():
        projections = {idx: projection(*cams[idx]) for idx in cams}
        jobs.append(lambda p=root / "kitti_raw" / date / "calib_cam_to_cam.txt", pr=projections:
                    write_cam_to_cam(p, pr, HW))
    for split in splits:
        for drive in DRIVES[split]:
            date = drive[:10]
            for camera in CAMERAS:
                for frame in FRAMES:
                    name = f"{frame:010d}.png"
                    code = sample_code(drive, camera, frame)
                    raw = root / "kitti_raw" / date / drive / camera / "data" / name
                    velo = root / "data_depth_velodyne" / split / drive / "proj_depth" / "velodyne_raw" / camera / name
                    gt = root / "data_depth_annotated" / split / drive / "proj_depth" / "groundtruth" / camera / name
                    jobs.append(lambda p=raw, x=make_rgb(drive, camera, frame): write_rgb(p, x))
                    jobs.append(lambda p=velo, x=make_sparse(code): write_depth_png(p, x))
                    jobs.append(lambda p=gt, x=make_gt(code): write_depth_png(p, x))
                    if extras:
                        base = root / "synthetic_extras" / drive
                        dense = np.full(HW, code + 0.5, np.float32)
                        jobs.append(lambda p=base / "dense_depth" / camera / name, x=dense: write_depth_png(p, x))
                        jobs.append(lambda p=base / "beam_index" / camera / name: _write_u8(p, make_beam()))
    if selection:
        jobs += _selection_jobs(root, extras)
    if test:
        jobs += _test_jobs(root)
    random.Random(seed).shuffle(jobs)
    for job in jobs:
        job()
    return root


def _write_u8(path, array):
    import cv2
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), array)


SELECTION_DRIVE = "2011_09_26_drive_0005_sync"
SELECTION_ITEMS = [(5, "image_02"), (6, "image_02"), (7, "image_02"), (7, "image_03")]


def selection_K(frame, camera):
    return np.array([[55.0, 0, 30.0 + frame + (camera == "image_03")], [0, 55.0, 15.5], [0, 0, 1]])


def _selection_jobs(root, extras):
    base = root / "depth_selection" / "val_selection_cropped"
    jobs = []
    for frame, camera in SELECTION_ITEMS:
        f, d = f"{frame:010d}", SELECTION_DRIVE
        code = sample_code(d, camera, frame)
        jobs.append(lambda p=base / "image" / f"{d}_image_{f}_{camera}.png",
                    x=make_rgb(d, camera, frame, SELECTION_HW): write_rgb(p, x))
        jobs.append(lambda p=base / "velodyne_raw" / f"{d}_velodyne_raw_{f}_{camera}.png",
                    x=make_sparse(code, SELECTION_HW): write_depth_png(p, x))
        jobs.append(lambda p=base / "groundtruth_depth" / f"{d}_groundtruth_depth_{f}_{camera}.png",
                    x=make_gt(code, SELECTION_HW): write_depth_png(p, x))
        jobs.append(lambda p=base / "intrinsics" / f"{d}_image_{f}_{camera}.txt", K=selection_K(frame, camera):
                    write_intrinsics_txt(p, K))
        if extras:
            jobs.append(lambda p=base / "dense_depth_synthetic" / f"{d}_dense_depth_{f}_{camera}.png",
                        x=np.full(SELECTION_HW, code + 0.5, np.float32): write_depth_png(p, x))
    return jobs


def _test_jobs(root):
    base = root / "depth_selection" / "test_depth_completion_anonymous"
    jobs = []
    for index in range(3):
        stem = f"{index:010d}"
        jobs.append(lambda p=base / "image" / f"{stem}.png",
                    x=make_rgb(SELECTION_DRIVE, "image_02", index, SELECTION_HW): write_rgb(p, x))
        jobs.append(lambda p=base / "velodyne_raw" / f"{stem}.png", x=make_sparse(5.0 + index, SELECTION_HW):
                    write_depth_png(p, x))
        jobs.append(lambda p=base / "intrinsics" / f"{stem}.txt", K=selection_K(index, "image_02"):
                    write_intrinsics_txt(p, K))
    return jobs


def velo_path(root, split, drive, camera, frame):
    return (root / "data_depth_velodyne" / split / drive / "proj_depth" / "velodyne_raw" / camera
            / f"{frame:010d}.png")


def gt_path(root, split, drive, camera, frame):
    return (root / "data_depth_annotated" / split / drive / "proj_depth" / "groundtruth" / camera
            / f"{frame:010d}.png")


def parse_name(name):
    drive, camera, frame = name.split("/")
    return drive, camera, int(frame)


def plain(**kwargs):
    """Config without random augmentation, and without the static-pair test: the miniature's depths are
    codes of 1-70 m in a 40 x 72 image (f = 50 px), where FAKE_POSE moves the points by under 1 px."""
    return LoaderConfig(**{"hflip": False, "jitter": 0.0, "static_parallax_px": 0.0, **kwargs})


class FakeEstimator:
    """Records its calls; returns a fixed PoseResult (picklable, for DataLoader workers)."""

    def __init__(self, success=True, T=FAKE_POSE):
        self.success, self.T, self.calls = success, np.array(T, dtype=np.float64), []

    def estimate(self, rgb_cur, depth_cur, rgb_near, K):
        self.calls.append({"rgb_cur": rgb_cur.copy(), "depth_cur": depth_cur.copy(),
                           "rgb_near": rgb_near.copy(), "K": np.array(K)})
        return PoseResult(T=self.T.copy(), success=self.success, n_matches=40, n_inliers=35,
                          reason="ok" if self.success else "forced failure")


@pytest.fixture(scope="module")
def mini(tmp_path_factory):
    return make_miniature(tmp_path_factory.mktemp("mini"), extras=False, selection=True, test=True)


@pytest.fixture
def mini_copy(tmp_path, mini):
    """A private copy of the miniature that a test may damage."""
    return shutil.copytree(mini, tmp_path / "mini")


def index_of(ds, drive, camera, frame):
    return [s.name for s in ds.samples].index(f"{drive}/{camera}/{frame:010d}")


# ----------------------------------------------------------------------------------------------
# Listing and pairing
# ----------------------------------------------------------------------------------------------
def test_train_lists_every_sample_and_pairs_files_by_name(mini):
    ds = KittiDepth(mini, "train", plain())
    names = [s.name for s in ds.samples]
    assert len(ds) == len(DRIVES["train"]) * len(CAMERAS) * len(FRAMES)
    assert names == sorted(set(names))
    for i in range(len(ds)):
        sample = ds[i]
        drive, camera, frame = parse_name(sample["name"])
        code = sample_code(drive, camera, frame)
        d, gt, rgb = sample["d"], sample["gt"], sample["rgb"]
        assert set(torch.unique(d).tolist()) == {0.0, code}
        assert set(torch.unique(gt).tolist()) == {0.0, code}
        assert torch.all(rgb[0] == 10 + 20 * frame)
        assert torch.all(rgb[1] == 60 * DRIVE_INDEX[drive] + 30 * (camera == "image_03"))


def test_pairing_survives_unpaired_files(mini_copy):
    """A GT / RGB file without a velodyne partner must not shift the pairing of the others."""
    drive, camera = DRIVES["train"][0], "image_02"
    velo_path(mini_copy, "train", drive, camera, 2).unlink()
    ds = KittiDepth(mini_copy, "train", plain(cameras=(camera,)))
    assert len(ds) == 2 * len(FRAMES) - 1
    sample = ds[index_of(ds, drive, camera, 3)]
    code = sample_code(drive, camera, 3)
    assert set(torch.unique(sample["gt"]).tolist()) == {0.0, code}
    assert set(torch.unique(sample["d"]).tolist()) == {0.0, code}
    assert torch.all(sample["rgb"][0] == 10 + 20 * 3)


def test_intrinsics_are_read_per_date_and_camera_and_follow_the_crop(mini):
    ds = KittiDepth(mini, "train", plain())
    seen = set()
    for drive in DRIVES["train"]:
        for camera in CAMERAS:
            K = ds[index_of(ds, drive, camera, 5)]["K"].double().numpy()
            expected = full_K(drive, camera)
            expected[0, 2] -= CROP_LEFT
            expected[1, 2] -= CROP_TOP
            assert np.allclose(K, expected, atol=1e-4)
            seen.add(tuple(np.round(K.ravel(), 3)))
    assert len(seen) == 4  # two dates x two cameras, all different


def test_val_split_lists_only_val_drives(mini):
    ds = KittiDepth(mini, "val", plain(cameras=("image_02",)))
    assert {parse_name(s.name)[:2] for s in ds.samples} == {(DRIVES["val"][0], "image_02")}
    assert len(ds) == len(FRAMES)


def test_output_shapes_types_and_modalities(mini):
    for modality, has_g in [("d", False), ("rgb", False), ("rgbd", False), ("g", True), ("gd", True)]:
        sample = KittiDepth(mini, "val", plain(modality=modality))[0]
        assert ("g" in sample) == has_g
        assert sample["rgb"].shape == (3, 32, 64) and sample["rgb"].dtype == torch.float32
        assert sample["d"].shape == (1, 32, 64) and sample["gt"].shape == (1, 32, 64)
        assert sample["K"].shape == (3, 3) and sample["K"].dtype == torch.float32
        assert isinstance(sample["name"], str)
        assert "rgb_near" not in sample and "pose" not in sample
        if has_g:
            rgb = sample["rgb"]
            grey = 0.299 * rgb[0] + 0.587 * rgb[1] + 0.114 * rgb[2]
            assert torch.allclose(sample["g"][0], grey, atol=1e-3)


def test_negative_and_out_of_range_indices(mini):
    ds = KittiDepth(mini, "val", plain())
    assert ds[-1]["name"] == ds.samples[-1].name
    with pytest.raises(IndexError):
        ds[len(ds)]


def test_explicit_crop_is_bottom_and_centred(mini):
    ds = KittiDepth(mini, "val", plain(crop_hw=(24, 48)))
    sample = ds[0]
    drive, camera, _ = parse_name(sample["name"])
    top, left = HW[0] - 24, (HW[1] - 48) // 2
    assert sample["rgb"].shape == (3, 24, 48)
    assert torch.all(sample["rgb"][2, 0] == torch.arange(left, left + 48) * 3.0)
    expected = full_K(drive, camera) - np.array([[0, 0, left], [0, 0, top], [0, 0, 0]])
    assert np.allclose(sample["K"].numpy(), expected, atol=1e-4)
    with pytest.raises(ValueError, match="larger than the image"):
        KittiDepth(mini, "val", plain(crop_hw=(64, 64)))[0]


def test_train_crop_is_a_random_window_of_the_crop_in_training_only(mini):
    config = plain(crop_hw=(24, 48), train_crop_hw=(16, 32))
    ds = KittiDepth(mini, "train", config)
    corners = set()
    for epoch in (0, 1):
        ds.set_epoch(epoch)
        for index in range(len(ds)):
            sample = ds[index]
            drive, camera, _ = parse_name(sample["name"])
            assert sample["rgb"].shape == (3, 16, 32) and sample["d"].shape == (1, 16, 32)
            left = int(sample["rgb"][2, 0, 0]) // 3  # the miniature's blue channel encodes the column
            top = int(round(full_K(drive, camera)[1, 2] - float(sample["K"][1, 2])))
            assert HW[0] - 24 <= top <= HW[0] - 16 and (HW[1] - 48) // 2 <= left <= (HW[1] - 48) // 2 + 16
            assert float(sample["K"][0, 2]) == pytest.approx(full_K(drive, camera)[0, 2] - left, abs=1e-4)
            corners.add((top, left))
    assert len(corners) > 3  # the windows move
    ds.set_epoch(0)
    assert torch.equal(ds[0]["d"], KittiDepth(mini, "train", config)[0]["d"])  # reproducible
    assert KittiDepth(mini, "val", config)[0]["rgb"].shape == (3, 24, 48)  # validation keeps the crop


def test_max_samples_is_an_evenly_spaced_subset(mini):
    all_names = [s.name for s in KittiDepth(mini, "train", plain()).samples]
    names = [s.name for s in KittiDepth(mini, "train", plain(max_samples=5)).samples]
    assert names == [all_names[i] for i in np.round(np.linspace(0, len(all_names) - 1, 5)).astype(int)]


def test_config_round_trips_through_json():
    config = LoaderConfig(modality="gd", crop_hw=(32, 64), with_near=True, cameras=("image_03",),
                          pose_cache_dir="/tmp/x", max_samples=7, seed=4)
    assert LoaderConfig.from_dict(json.loads(config.to_json())) == config
    with pytest.raises(ValueError, match="unknown option"):
        LoaderConfig.from_dict({"modalty": "d"})
    with pytest.raises(ValueError, match="modality"):
        LoaderConfig(modality="rgbdd")
    with pytest.raises(ValueError, match="cameras"):
        LoaderConfig(cameras=("image_05",))


# ----------------------------------------------------------------------------------------------
# Broken trees: clear errors
# ----------------------------------------------------------------------------------------------
def test_missing_ground_truth_names_both_files(mini_copy):
    drive, camera, frame = DRIVES["train"][1], "image_03", 6
    missing = gt_path(mini_copy, "train", drive, camera, frame)
    missing.unlink()
    with pytest.raises(FileNotFoundError) as info:
        KittiDepth(mini_copy, "train", plain())
    assert str(missing) in str(info.value)
    assert str(velo_path(mini_copy, "train", drive, camera, frame)) in str(info.value)
    ds = KittiDepth(mini_copy, "train", plain(require_gt=False))
    assert len(ds) == 36 and "gt" not in ds[0]


def test_missing_rgb_names_both_files(mini_copy):
    drive, camera, frame = DRIVES["train"][0], "image_02", 7
    missing = mini_copy / "kitti_raw" / drive[:10] / drive / camera / "data" / f"{frame:010d}.png"
    missing.unlink()
    with pytest.raises(FileNotFoundError) as info:
        KittiDepth(mini_copy, "train", plain(require_gt=False))
    assert str(missing) in str(info.value)
    assert str(velo_path(mini_copy, "train", drive, camera, frame)) in str(info.value)


def test_missing_calibration_names_calib_file_and_sample(mini_copy):
    calib = mini_copy / "kitti_raw" / "2011_09_28" / "calib_cam_to_cam.txt"
    calib.unlink()
    with pytest.raises(FileNotFoundError) as info:
        KittiDepth(mini_copy, "train", plain())
    assert str(calib) in str(info.value) and "2011_09_28_drive_0002_sync" in str(info.value)


def test_empty_split_names_the_folder(tmp_path, mini):
    (tmp_path / "data_depth_velodyne" / "train").mkdir(parents=True)
    (tmp_path / "kitti_raw").mkdir()
    with pytest.raises(FileNotFoundError, match=str(tmp_path / "data_depth_velodyne" / "train")):
        KittiDepth(tmp_path, "train", plain())
    with pytest.raises(FileNotFoundError, match=str(tmp_path / "data_depth_velodyne" / "val")):
        KittiDepth(tmp_path, "val", plain())
    with pytest.raises(FileNotFoundError, match="split 'select'"):
        KittiDepth(tmp_path, "select", plain())
    with pytest.raises(ValueError, match="split must be one of"):
        KittiDepth(mini, "training", plain())


def test_8bit_depth_png_is_rejected(mini_copy):
    import cv2
    drive, camera, frame = DRIVES["val"][0], "image_02", 2
    path = velo_path(mini_copy, "val", drive, camera, frame)
    assert cv2.imwrite(str(path), np.full(HW, 7, np.uint8))
    ds = KittiDepth(mini_copy, "val", plain())
    with pytest.raises(ValueError, match="16-bit") as info:
        ds[index_of(ds, drive, camera, frame)]
    assert str(path) in str(info.value)


def test_size_mismatch_names_the_files(mini_copy):
    drive, camera, frame = DRIVES["val"][0], "image_03", 3
    path = gt_path(mini_copy, "val", drive, camera, frame)
    write_depth_png(path, np.ones((HW[0], HW[1] - 2), np.float32))
    ds = KittiDepth(mini_copy, "val", plain())
    with pytest.raises(ValueError, match="differ in size") as info:
        ds[index_of(ds, drive, camera, frame)]
    assert str(path) in str(info.value) and str(velo_path(mini_copy, "val", drive, camera, frame)) in str(info.value)


# ----------------------------------------------------------------------------------------------
# Nearby frames and poses
# ----------------------------------------------------------------------------------------------
def near_frame_of(sample):
    """The nearby frame, decoded from channel 0 of an unjittered rgb_near."""
    value = float(sample["rgb_near"][0, 0, 0])
    assert torch.all(sample["rgb_near"][0] == value)
    return int(round((value - 10) / 20))


@pytest.mark.parametrize("frame, expected", [(0, {1, 2, 3}), (3, {0, 1, 2, 5, 6}), (5, {2, 3, 6, 7, 8}),
                                             (9, {6, 7, 8})])
def test_nearby_frame_within_window_same_drive_and_camera(mini, frame, expected):
    estimator = FakeEstimator()
    ds = KittiDepth(mini, "train", plain(with_near=True), pose_estimator=estimator)
    drive, camera = DRIVES["train"][1], "image_03"
    index = index_of(ds, drive, camera, frame)
    chosen = set()
    for epoch in range(30):
        ds.set_epoch(epoch)
        sample = ds[index]
        chosen.add(near_frame_of(sample))
        assert torch.all(sample["rgb_near"][1] == sample["rgb"][1])  # same drive and camera
        assert bool(sample["pose_valid"])
        assert np.allclose(sample["pose"].numpy(), FAKE_POSE, atol=1e-6)
    assert chosen == expected


def test_pose_is_estimated_on_uncropped_unflipped_frames_with_full_K(mini):
    estimator = FakeEstimator()
    drive, camera, frame = DRIVES["train"][0], "image_02", 5
    ds = KittiDepth(mini, "train", LoaderConfig(with_near=True, hflip=True, jitter=0.1),
                    pose_estimator=estimator)
    index = index_of(ds, drive, camera, frame)
    for epoch in range(6):
        ds.set_epoch(epoch)
        ds[index]
    for call in estimator.calls:
        assert call["rgb_cur"].shape == (*HW, 3) and call["rgb_cur"].dtype == np.uint8
        assert np.array_equal(call["rgb_cur"], make_rgb(drive, camera, frame))
        assert np.allclose(call["depth_cur"], make_sparse(sample_code(drive, camera, frame)), atol=1 / 256)
        assert np.allclose(call["K"], full_K(drive, camera))


def test_flip_mirrors_images_depth_intrinsics_and_pose(mini):
    drive, camera, frame = DRIVES["train"][0], "image_03", 6
    flat = KittiDepth(mini, "train", plain(with_near=True), pose_estimator=FakeEstimator())
    flipping = KittiDepth(mini, "train", plain(with_near=True, hflip=True), pose_estimator=FakeEstimator())
    index = index_of(flat, drive, camera, frame)
    reference = flat[index]
    outcomes = set()
    for epoch in range(12):
        flat.set_epoch(epoch)
        flipping.set_epoch(epoch)
        reference, sample = flat[index], flipping[index]
        flipped = not torch.equal(sample["rgb"], reference["rgb"])
        outcomes.add(flipped)
        if not flipped:
            continue
        for key in ("rgb", "d", "gt", "rgb_near"):
            assert torch.equal(sample[key], torch.flip(reference[key], dims=[2])), key
        assert np.allclose(sample["K"].numpy(), flip_intrinsics(reference["K"].numpy(), 64), atol=1e-5)
        assert np.allclose(sample["pose"].numpy(), flip_pose(FAKE_POSE), atol=1e-6)
    assert outcomes == {True, False}


def test_pnp_failure_gives_identity_and_current_image(mini):
    bad = FAKE_POSE.copy()
    ds = KittiDepth(mini, "train", LoaderConfig(with_near=True, hflip=True, jitter=0.1),
                    pose_estimator=FakeEstimator(success=False, T=bad))
    for index in (0, 7, 20):
        sample = ds[index]
        assert not bool(sample["pose_valid"])
        assert torch.equal(sample["pose"], torch.eye(4))
        assert torch.equal(sample["rgb_near"], sample["rgb"])
    non_finite = FAKE_POSE.copy()
    non_finite[0, 3] = np.nan
    ds = KittiDepth(mini, "train", plain(with_near=True), pose_estimator=FakeEstimator(True, non_finite))
    sample = ds[3]
    assert not bool(sample["pose_valid"]) and torch.equal(sample["pose"], torch.eye(4))


def test_jitter_is_shared_by_rgb_and_rgb_near(mini):
    """With the nearby frame = a copy of the current one (PnP failure), jittered images stay equal and differ
    from the unjittered ones."""
    ds = KittiDepth(mini, "train", LoaderConfig(with_near=True, hflip=False, jitter=0.1),
                    pose_estimator=FakeEstimator(success=False))
    ref = KittiDepth(mini, "train", plain(with_near=True), pose_estimator=FakeEstimator(success=False))
    sample, unjittered = ds[4], ref[4]
    assert torch.equal(sample["rgb"], sample["rgb_near"])
    assert not torch.allclose(sample["rgb"], unjittered["rgb"], atol=0.5)


def test_pose_cache_is_used_on_second_access(tmp_path, mini):
    config = plain(with_near=True, pose_cache_dir=str(tmp_path / "poses"))
    estimator = FakeEstimator()
    ds = KittiDepth(mini, "train", config, pose_estimator=estimator)
    first = ds[2]
    second = ds[2]
    assert len(estimator.calls) == 1
    assert torch.equal(first["pose"], second["pose"]) and torch.equal(first["rgb_near"], second["rgb_near"])
    assert len(list((tmp_path / "poses").glob("*.json"))) == 1
    fresh = FakeEstimator()
    again = KittiDepth(mini, "train", config, pose_estimator=fresh)[2]
    assert fresh.calls == [] and torch.equal(again["pose"], first["pose"])


def test_failed_pose_is_cached_too(tmp_path, mini):
    config = plain(with_near=True, pose_cache_dir=str(tmp_path / "poses"))
    KittiDepth(mini, "train", config, pose_estimator=FakeEstimator(success=False))[5]
    counter = FakeEstimator(success=True)
    sample = KittiDepth(mini, "train", config, pose_estimator=counter)[5]
    assert counter.calls == [] and not bool(sample["pose_valid"])


# ----------------------------------------------------------------------------------------------
# Reproducibility
# ----------------------------------------------------------------------------------------------
def assert_samples_equal(a, b):
    assert a.keys() == b.keys()
    for key in a:
        if isinstance(a[key], torch.Tensor):
            assert torch.equal(a[key], b[key]), key
        else:
            assert a[key] == b[key]


def test_same_seed_and_epoch_give_identical_samples(mini):
    config = LoaderConfig(with_near=True, hflip=True, jitter=0.1, seed=3)
    a = KittiDepth(mini, "train", config, pose_estimator=FakeEstimator())
    b = KittiDepth(mini, "train", config, pose_estimator=FakeEstimator())
    indices = range(0, 36, 5)
    first = [a[i] for i in indices]
    for i, sample in zip(indices, first):
        assert_samples_equal(sample, b[i])
    a.set_epoch(1)
    assert any(not torch.equal(a[i]["rgb"], s["rgb"]) for i, s in zip(indices, first))
    other_seed = KittiDepth(mini, "train", LoaderConfig(with_near=True, seed=4), pose_estimator=FakeEstimator())
    assert any(not torch.equal(other_seed[i]["rgb"], s["rgb"]) for i, s in zip(indices, first))


def test_augmentation_differs_between_samples_of_one_epoch(mini):
    ds = KittiDepth(mini, "train", LoaderConfig(hflip=True, jitter=0.1))
    flipped = [bool(ds[i]["K"][0, 2] != ds.samples[i].K[0, 2] - CROP_LEFT) for i in range(12)]
    assert any(flipped) and not all(flipped)


def test_dataloader_workers_reproduce_the_single_process_batches(mini):
    config = LoaderConfig(with_near=True, hflip=True, jitter=0.1, seed=1, max_samples=8)
    ds = KittiDepth(mini, "train", config, pose_estimator=FakeEstimator())
    ds.set_epoch(2)
    serial = list(DataLoader(ds, batch_size=4, num_workers=0))
    parallel = list(DataLoader(ds, batch_size=4, num_workers=2))
    assert len(serial) == 2
    for a, b in zip(serial, parallel):
        assert_samples_equal(a, b)
    assert serial[0]["pose_valid"].dtype == torch.bool and serial[0]["pose"].shape == (4, 4, 4)


# ----------------------------------------------------------------------------------------------
# Synthetic extras, selection and test splits
# ----------------------------------------------------------------------------------------------
def test_synthetic_dense_depth_and_beam_follow_crop_and_flip(tmp_path):
    root = make_miniature(tmp_path / "extras", splits=("train",), extras=True)
    ds = KittiDepth(root, "train", LoaderConfig(with_beam=True, hflip=True, jitter=0.0, seed=2))
    flat = KittiDepth(root, "train", plain(with_beam=True))
    for epoch in range(6):
        ds.set_epoch(epoch)
        sample, ref = ds[9], flat[9]
        drive, camera, frame = parse_name(sample["name"])
        assert torch.all(sample["gt_dense"] == sample_code(drive, camera, frame) + 0.5)
        assert sample["beam"].shape == (1, 32, 64)
        flipped = not torch.equal(sample["rgb"], ref["rgb"])
        expect = torch.flip(ref["beam"], dims=[2]) if flipped else ref["beam"]
        assert torch.equal(sample["beam"], expect)
        assert torch.equal(sample["beam"] > 0, sample["d"] > 0)
    expected_beam = make_beam()[CROP_TOP:CROP_TOP + 32, CROP_LEFT:CROP_LEFT + 64]
    assert np.array_equal(flat[0]["beam"][0].numpy(), expected_beam)
    assert "beam" not in KittiDepth(root, "train", plain())[0]


def test_partial_synthetic_extras_are_errors(tmp_path):
    root = make_miniature(tmp_path / "extras", splits=("train",), extras=True)
    drive, camera = DRIVES["train"][0], "image_02"
    (root / "synthetic_extras" / drive / "beam_index" / camera / "0000000003.png").unlink()
    with pytest.raises(FileNotFoundError, match="beam index"):
        KittiDepth(root, "train", plain(with_beam=True))
    (root / "synthetic_extras" / drive / "dense_depth" / camera / "0000000003.png").unlink()
    with pytest.raises(FileNotFoundError, match="dense depth"):
        KittiDepth(root, "train", plain())


def test_real_scans_get_their_beam_index_from_the_elevations(tmp_path):
    """A set without synthetic extras (real KITTI): with_beam assigns each point its laser by elevation."""
    from dataloaders.sparsify import assign_beams_by_elevation
    root = make_miniature(tmp_path / "plain", splits=("train",))
    flat = KittiDepth(root, "train", plain(with_beam=True))
    sample = flat[0]
    d, beam = sample["d"][0].numpy(), sample["beam"][0].numpy()
    assert np.array_equal(beam > 0, d > 0)
    record = flat.samples[0]
    full = read_depth_png(record.sparse_path)
    expected = assign_beams_by_elevation(full, np.asarray(record.K), None)
    assert np.array_equal(beam, expected[CROP_TOP:CROP_TOP + 32, CROP_LEFT:CROP_LEFT + 64])


def test_selection_split_pairs_by_name_with_own_intrinsics(tmp_path):
    root = make_miniature(tmp_path / "sel", splits=(), selection=True, extras=True)
    ds = KittiDepth(root, "select", plain())
    assert len(ds) == len(SELECTION_ITEMS)
    ds = KittiDepth(root, "select", plain(cameras=("image_02",)))
    assert len(ds) == 3
    for i in range(len(ds)):
        sample = ds[i]
        frame = int(sample["name"].split("_velodyne_raw_")[1][:10])
        assert sample["name"] == f"{SELECTION_DRIVE}_velodyne_raw_{frame:010d}_image_02"
        code = sample_code(SELECTION_DRIVE, "image_02", frame)
        assert sample["rgb"].shape == (3, *SELECTION_HW)
        assert set(torch.unique(sample["d"]).tolist()) == {0.0, code}
        assert set(torch.unique(sample["gt"]).tolist()) == {0.0, code}
        assert torch.all(sample["rgb"][0] == 10 + 20 * frame)
        assert torch.all(sample["gt_dense"] == code + 0.5)
        assert np.allclose(sample["K"].numpy(), selection_K(frame, "image_02"), atol=1e-4)
    with pytest.raises(ValueError, match="with_near"):
        KittiDepth(root, "select", plain(with_near=True))


def test_selection_missing_intrinsics_names_both_files(mini_copy):
    base = mini_copy / "depth_selection" / "val_selection_cropped"
    missing = base / "intrinsics" / f"{SELECTION_DRIVE}_image_0000000006_image_02.txt"
    missing.unlink()
    with pytest.raises(FileNotFoundError) as info:
        KittiDepth(mini_copy, "select", plain())
    assert str(missing) in str(info.value)
    assert str(base / "velodyne_raw" / f"{SELECTION_DRIVE}_velodyne_raw_0000000006_image_02.png") in str(info.value)


def test_test_completion_split_has_no_ground_truth(mini):
    ds = KittiDepth(mini, "test_completion", plain())
    assert [s.name for s in ds.samples] == ["0000000000", "0000000001", "0000000002"]
    sample = ds[1]
    assert "gt" not in sample
    assert set(torch.unique(sample["d"]).tolist()) == {0.0, 6.0}
    assert np.allclose(sample["K"].numpy(), selection_K(1, "image_02"), atol=1e-4)


# ----------------------------------------------------------------------------------------------
# Real KITTI frames (PackNet's KITTI_tiny, drive 2011_09_26_drive_0023_sync)
# ----------------------------------------------------------------------------------------------
def test_real_kitti_frames_load_crop_and_give_a_pnp_pose(tmp_path):
    from dataloaders.packnet_adapter import convert_packnet_tiny
    src = realdata("packnet_kitti_tiny")
    root = convert_packnet_tiny(src, tmp_path / "kitti")
    config = LoaderConfig(require_gt=False, with_near=True, cameras=("image_02",), near_window=1)
    recorder = RecordingPoseEstimator()
    ds = KittiDepth(root, "val", config, pose_estimator=recorder)
    assert len(ds) == 7 and all(s.gt_path is None for s in ds.samples)
    index = 3
    sample = ds[index]
    assert sample["rgb"].shape == (3, 352, 1216) and sample["d"].shape == (1, 352, 1216)
    assert "gt" not in sample
    K = sample["K"].double().numpy()
    assert np.allclose(K[0, 2], 609.5593 - (1242 - 1216) // 2, atol=1e-3)
    assert np.allclose(K[1, 2], 172.854 - (375 - 352), atol=1e-3)
    assert np.allclose(K[0, 0], 721.5377, atol=1e-3)
    valid = (sample["d"] > 0).float().mean()
    assert 0.02 < valid < 0.08  # about 4 % of the pixels carry LiDAR
    # which neighbour was drawn (t - 1 or t + 1): identify it from the estimator's input
    frame_dir = src / "2011_09_26" / "2011_09_26_drive_0023_sync" / "image_02" / "data"
    near = [f for f in (2, 4) if np.array_equal(recorder.last_near, read_rgb(frame_dir / f"{f:010d}.png"))]
    assert len(near) == 1
    assert bool(sample["pose_valid"])
    t = sample["pose"][:3, 3].double().numpy()
    # the car drives forward about 0.9 m per frame (OXTS vf ~ 8.8 m/s at 10 Hz): scene points move by -dt * 0.9 m in z
    dt = near[0] - 3
    assert -dt * t[2] > 0.7 and abs(t[2]) < 1.1 and np.linalg.norm(t[:2]) < 0.15


class RecordingPoseEstimator:
    """A real PnP estimator, remembering the last nearby image it was given."""

    def __init__(self, inner=None):
        self.inner, self.last_near = inner or PoseEstimator(method="sift"), None

    def estimate(self, rgb_cur, depth_cur, rgb_near, K):
        self.last_near = rgb_near.copy()
        return self.inner.estimate(rgb_cur, depth_cur, rgb_near, K)


# ----------------------------------------------------------------------------------------------
# End to end on a tiny generated synthetic set
# ----------------------------------------------------------------------------------------------
SYNTH_HW = (64, 224)  # the smallest size at which SIFT still finds enough features for PnP


@pytest.fixture(scope="module")
def synthetic_root(tmp_path_factory):
    from synthetic import SyntheticConfig, generate_dataset
    root = tmp_path_factory.mktemp("synthetic") / "kitti"
    generate_dataset(root, SyntheticConfig(n_drives=2, n_frames=14, height=SYNTH_HW[0], width=SYNTH_HW[1],
                                           workers=1))
    return root


def test_synthetic_set_loads_in_every_split(synthetic_root):
    from dataloaders.depth_io import read_depth_png
    for split in ("train", "val", "select", "test_completion"):
        ds = KittiDepth(synthetic_root, split, plain(with_beam=split in ("train", "val")))
        assert len(ds) > 0
        sample = ds[0]
        assert sample["rgb"].shape == (3, *SYNTH_HW) and sample["d"].shape == (1, *SYNTH_HW)
        assert ("gt" in sample) == (split != "test_completion")
        assert ("gt_dense" in sample) == (split != "test_completion")
        if split in ("train", "val"):
            record = ds.samples[0]
            assert torch.equal(sample["beam"] > 0, sample["d"] > 0)
            assert torch.equal(sample["gt_dense"][0], torch.from_numpy(read_depth_png(record.dense_path)))


def test_synthetic_pnp_pose_matches_the_true_motion_and_warps_photometrically(synthetic_root):
    from synthetic import read_poses
    from dataloaders.pose_estimator import pose_errors, relative_pose_from_absolute
    from inverse_warp import inverse_warp
    # a 64 x 224 image yields ~20-40 depth-carrying SIFT matches: fewer inliers than the default 30
    recorder = RecordingPoseEstimator(PoseEstimator(method="sift", min_inliers=12))
    config = LoaderConfig(with_near=True, near_window=1, hflip=False, jitter=0.1, seed=5)
    ds = KittiDepth(synthetic_root, "train", config, pose_estimator=recorder)
    n_valid = 0
    for index in range(len(ds)):
        sample, record = ds[index], ds.samples[index]
        if not bool(sample["pose_valid"]):
            assert torch.equal(sample["rgb_near"], sample["rgb"])
            continue
        n_valid += 1
        near = [f for f in record.near_frames if np.array_equal(recorder.last_near, read_rgb(record.near_rgb_path(f)))]
        assert len(near) == 1
        poses = read_poses(synthetic_root / "synthetic_extras" / record.drive / f"poses_{record.camera}.txt")
        true_pose = relative_pose_from_absolute(poses[record.frame], poses[near[0]])
        rot_err, trans_err, _ = pose_errors(sample["pose"].double().numpy(), true_pose)
        assert rot_err < 1.0 and trans_err < 0.3
        args = (sample["rgb_near"][None], sample["gt_dense"][None])
        warped, valid = inverse_warp(*args, sample["pose"][None], sample["K"][None])
        still, valid_still = inverse_warp(*args, torch.eye(4)[None], sample["K"][None])
        error = (warped - sample["rgb"][None]).abs().mean(1, keepdim=True)[valid].mean()
        error_still = (still - sample["rgb"][None]).abs().mean(1, keepdim=True)[valid_still].mean()
        assert valid.float().mean() > 0.5 and error < 0.5 * error_still
    assert n_valid >= len(ds) // 2
