"""Pose tables (dataloaders/pose_table.py) and scripts/precompute_poses.py.

The central check: poses computed with each frame's features detected once and reused for all of
its pairs equal, bit for bit, the per-pair path the loader runs (``PoseEstimator.estimate`` on the
same images and LiDAR), for SIFT and ORB. Then: the loader reads the tables (no PnP), falls back to
PnP for a missing pair and says so once, ignores a table of other settings, one table serves flips
and crops, and a killed precompute resumes. Tiny synthetic frames (96 x 320).
"""
import json
import warnings

import numpy as np
import pytest

from dataloaders.depth_io import read_rgb
from dataloaders.kitti_loader import KittiDepth, LoaderConfig, choose_near_frames
from dataloaders.pose_estimator import PoseEstimator
from dataloaders.pose_table import (TABLE_DIR, PoseTableWriter, compute_chunk, group_samples, plan_chunks,
                                    precompute_tables, read_table_lines, table_header, table_name)
from dataloaders.raw_loader import DepthFolder, SequenceConfig, export_generic_folder_from_synthetic
from inverse_warp import flip_pose
from scripts import precompute_poses

HW = (96, 320)
N_FRAMES = 16  # ground truth (train samples) on frames 5..10 of the train drive
FLIP = np.diag([-1.0, 1.0, 1.0, 1.0])


@pytest.fixture(scope="module")
def synthetic_root(tmp_path_factory):
    from synthetic import SyntheticConfig, generate_dataset
    root = tmp_path_factory.mktemp("synthetic") / "kitti"
    generate_dataset(root, SyntheticConfig(n_drives=2, n_frames=N_FRAMES, height=HW[0], width=HW[1], workers=1))
    return root


def photo_set(root, cache_dir, **overrides):
    values = {"with_near": True, "hflip": False, "jitter": 0.0, "require_gt": False,
              "pose_cache_dir": str(cache_dir), **overrides}
    return KittiDepth(root, "train", LoaderConfig(**values))


def per_pair_result(dataset, record, near_frame):
    """Today's per-pair path: the loader's arrays and nearby image through ``PoseEstimator.estimate``."""
    K = np.asarray(record.K, dtype=np.float64)
    arrays = dataset._sparsify_input(record, dataset._load_arrays(record), K)
    return dataset._get_pose_estimator().estimate(arrays["rgb"], arrays["d"], read_rgb(record.near_rgb_path(near_frame)),
                                                  K)


def assert_same_result(a, b):
    assert np.array_equal(a.T, b.T), (a, b)  # bit-exact
    assert (a.success, a.n_matches, a.n_inliers, a.reason) == (b.success, b.n_matches, b.n_inliers, b.reason)


def table_rows(cache_dir):
    """key -> row of every table under ``cache_dir``."""
    rows = {}
    for path in sorted((cache_dir / TABLE_DIR).glob("*.jsonl")):
        rows.update({row["key"]: row for row in read_table_lines(path)[1]})
    return rows


@pytest.mark.parametrize("method", ["sift", "orb"])
def test_reused_features_give_exactly_the_per_pair_poses(synthetic_root, tmp_path, method):
    dataset = photo_set(synthetic_root, tmp_path / "poses", pose_method=method)
    (_, indices), = group_samples(dataset).items()
    assert len(indices) == 6 and [dataset.samples[i].frame for i in indices] == list(range(5, 11))
    chunk, = plan_chunks(dataset, indices, set(), chunk_frames=len(indices))
    results, stats = compute_chunk(dataset, dataset._get_pose_estimator(), chunk)
    assert stats["n_pairs"] == len(results) == 36  # 6 frames x 6 nearby frames (window 3)
    assert stats["n_detections"] == 12  # frames 2..13, each detected once (not 2 per pair: 72)
    n_success = 0
    for (key, result, _), (index, near) in zip(results, [(i, n) for i, nears in chunk.items for n in nears]):
        record = dataset.samples[index]
        assert key == dataset.pair_key(record, near)
        assert_same_result(result, per_pair_result(dataset, record, near))
        n_success += result.success
    assert n_success >= 30  # most pairs succeed at this size, so the comparison covers real poses


def test_chunks_and_workers_do_not_change_the_poses(synthetic_root, tmp_path):
    one = photo_set(synthetic_root, tmp_path / "one")
    summary = precompute_tables(one, workers=1, chunk_frames=100, progress=False, log=lambda m: None)
    assert summary["pairs"] == summary["computed"] == 36 and summary["missing"] == 0 and summary["tables"] == 1
    assert summary["detections_per_pair"] == pytest.approx(12 / 36)
    pooled = photo_set(synthetic_root, tmp_path / "pooled")
    summary = precompute_tables(pooled, workers=2, chunk_frames=2, progress=False, log=lambda m: None)
    assert summary["computed"] == 36 and summary["detections_per_pair"] > 12 / 36  # chunk edges re-detect
    assert table_rows(tmp_path / "one") == table_rows(tmp_path / "pooled")  # floats written as repr: exact


def test_loader_reads_the_table_and_falls_back_to_pnp_once(synthetic_root, tmp_path, monkeypatch):
    cache_dir = tmp_path / "poses"
    reference = photo_set(synthetic_root, cache_dir)
    precompute_tables(reference, progress=False, log=lambda m: None)
    path = cache_dir / TABLE_DIR / table_name(reference.samples[0].drive, "image_02", "sift")
    lines = path.read_text().splitlines(keepends=True)
    dropped = [json.loads(line)["key"] for line in lines[1:3]]
    path.write_text("".join(lines[:1] + lines[3:]))  # two pairs missing from the table
    rows = table_rows(cache_dir)

    dataset = photo_set(synthetic_root, cache_dir)
    calls = []
    estimator = dataset._get_pose_estimator()
    original = estimator.estimate
    monkeypatch.setattr(estimator, "estimate", lambda *a: calls.append(a) or original(*a))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        for record in dataset.samples:
            for near in record.near_frames:
                arrays = dataset._load_arrays(record)
                result = dataset._relative_pose(record, near, arrays["rgb"], arrays["d"],
                                                read_rgb(record.near_rgb_path(near)), record.K)
                key = dataset.pair_key(record, near)
                if key in rows:
                    assert np.array_equal(result.T, np.array(rows[key]["T"]).reshape(4, 4))
                else:
                    assert key in dropped
                    assert_same_result(result, per_pair_result(reference, record, near))
    assert len(calls) == 2  # PnP only for the two missing pairs
    messages = [str(w.message) for w in caught if "pose table" in str(w.message)]
    assert len(messages) == 1 and "on the fly" in messages[0] and "precompute_poses.py" in messages[0]
    # the fallback went to the per-pair cache: a second pass needs no PnP and says nothing
    calls.clear()
    for key in dropped:
        record, near = next((r, n) for r in dataset.samples for n in r.near_frames if dataset.pair_key(r, n) == key)
        arrays = dataset._load_arrays(record)
        dataset._relative_pose(record, near, arrays["rgb"], arrays["d"], read_rgb(record.near_rgb_path(near)), record.K)
    assert not calls


def test_no_tables_folder_is_silent_and_other_settings_are_ignored(synthetic_root, tmp_path, recwarn):
    cache_dir = tmp_path / "poses"
    dataset = photo_set(synthetic_root, cache_dir)
    assert dataset[0]["pose"].shape == (4, 4)
    assert not [w for w in recwarn if "pose table" in str(w.message)]  # nothing precomputed: as before
    precompute_tables(photo_set(synthetic_root, cache_dir), progress=False, log=lambda m: None)
    other = KittiDepth(synthetic_root, "train", LoaderConfig(with_near=True, hflip=False, jitter=0.0, require_gt=False,
                                                             pose_cache_dir=str(cache_dir)),
                       pose_estimator=PoseEstimator("sift", min_inliers=20))
    with pytest.warns(UserWarning, match="made with other PnP settings"):
        other[0]
    record = dataset.samples[0]
    header = table_header(record.drive, record.camera, "sift", None, PoseEstimator("sift", ratio=0.7).settings())
    with pytest.raises(ValueError, match="other settings"):
        PoseTableWriter(cache_dir / TABLE_DIR / table_name(record.drive, record.camera, "sift"), header)


def test_one_table_serves_flips_and_crops(synthetic_root, tmp_path):
    cache_dir = tmp_path / "poses"
    precompute_tables(photo_set(synthetic_root, cache_dir), progress=False, log=lambda m: None)
    rows = table_rows(cache_dir)
    dataset = photo_set(synthetic_root, cache_dir, hflip=True, crop_hw=(64, 256), seed=1)
    flips = []
    for index, record in enumerate(dataset.samples):
        sample = dataset[index]
        rng = dataset.rng_for(index)  # the sample's draws: nearby frame, then the flip
        near, = choose_near_frames(record.frame, record.near_frames, 1, 3, rng)
        flipped = rng.random() < 0.5
        T = np.array(rows[dataset.pair_key(record, near)]["T"]).reshape(4, 4)
        assert bool(sample["pose_valid"]) and sample["rgb"].shape[-2:] == (64, 256)
        np.testing.assert_allclose(sample["pose"].double().numpy(), flip_pose(T) if flipped else T, atol=1e-6)
        flips.append(flipped)
    assert 0 < sum(flips) < len(flips)


def test_killed_precompute_resumes_where_it_stopped(synthetic_root, tmp_path):
    full_dir, cut_dir = tmp_path / "full", tmp_path / "cut"
    precompute_tables(photo_set(synthetic_root, full_dir), progress=False, log=lambda m: None)
    (path,) = (full_dir / TABLE_DIR).glob("*.jsonl")
    text = path.read_bytes()
    lines = text.splitlines(keepends=True)
    cut = cut_dir / TABLE_DIR / path.name
    cut.parent.mkdir(parents=True)
    cut.write_bytes(b"".join(lines[:11]) + lines[11][:25])  # header, 10 pairs, then a half-written line
    summary = precompute_tables(photo_set(synthetic_root, cut_dir), progress=False, log=lambda m: None)
    assert summary["already_tabled"] == 10 and summary["computed"] == 26 and summary["missing"] == 0
    assert table_rows(cut_dir) == table_rows(full_dir)
    assert all(line.endswith(b"\n") and json.loads(line) for line in cut.read_bytes().splitlines(keepends=True))
    again = precompute_tables(photo_set(synthetic_root, cut_dir), progress=False, log=lambda m: None)
    assert again["computed"] == 0 and again["already_tabled"] == 36 and again["success_rate"] > 0.8


def test_generic_folder_tables_are_read_without_pnp(synthetic_root, tmp_path):
    folder = tmp_path / "rig"
    export_generic_folder_from_synthetic(synthetic_root, "2011_09_26_drive_0001_sync", folder)
    config = SequenceConfig(with_near=True, near_window=2, hflip=False, jitter=0.0, pose_cache_dir=str(tmp_path / "p"),
                            holdout_fraction=0.0)  # no held-out points: every frame before the val one trains
    summary = precompute_tables(DepthFolder(folder, "train", config), progress=False, log=lambda m: None)
    assert summary["computed"] == summary["pairs"] > 0

    class NoPnP(PoseEstimator):
        def estimate(self, *args):
            raise AssertionError("the table should have served this pair")

    dataset = DepthFolder(folder, "train", config, pose_estimator=NoPnP("sift"))
    assert all(dataset[i]["pose"].shape == (4, 4) for i in range(len(dataset)))


# ---------------------------------------------------------------- the script

def test_script_writes_tables_summarises_and_resumes(synthetic_root, tmp_path, capsys):
    argv = ["--data-folder", str(synthetic_root), "--pose-cache", str(tmp_path / "poses"), "--workers", "2",
            "--chunk-frames", "3", "--no-progress", "--json-out", str(tmp_path / "summary.json")]
    assert precompute_poses.main(argv) == 0
    out = capsys.readouterr()
    assert "36 pairs in 1 tables" in out.out and "success" in out.out and "pairs/s" in out.out
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["computed"] == 36 and summary["workers"] == 2 and summary["near_window"] == 3
    assert 0 <= summary["static_pairs"] <= 36 and summary["pairs_per_s"] > 0
    assert precompute_poses.main(argv) == 0
    assert "computed now 0, already tabled 36" in capsys.readouterr().out


@pytest.mark.parametrize("extra, message", [
    (["--data-folder", "/nonexistent/kitti"], "is not a folder"),
    (["--near-window", "0"], "--near-window must be >= 1"),
    (["--data-layout", "folder"], "generic folder"),
])
def test_script_bad_input_is_one_line_rc2(synthetic_root, tmp_path, capsys, extra, message):
    argv = ["--data-folder", str(synthetic_root), "--pose-cache", str(tmp_path / "p"), "--no-progress", *extra]
    assert precompute_poses.main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("precompute_poses.py: error:") and message in err and "\n" not in err


def test_script_rejects_bad_worker_counts():
    with pytest.raises(SystemExit) as exit_info:
        precompute_poses.parse_args(["--workers", "0"])
    assert exit_info.value.code == 2


def test_real_frames_tables_equal_the_per_pair_path(tmp_path):
    """The first 4 real udacity frames (375 x 1242, Velodyne scans, 2011_09_26 calibration) as a raw drive."""
    from dataloaders.raw_loader import KittiRawDrives
    from tests.conftest import realdata
    frames, calib = realdata("udacity_sfnd_kitti") / "2011_09_26", realdata("packnet_kitti_tiny") / "2011_09_26"
    drive = tmp_path / "raw" / "2011_09_26" / "2011_09_26_drive_0000_sync"
    for sub in ("image_02/data", "velodyne_points/data"):
        (drive / sub).mkdir(parents=True)
        for path in sorted((frames / sub).iterdir())[:4]:
            (drive / sub / path.name).symlink_to(path)
    for name in ("calib_cam_to_cam.txt", "calib_velo_to_cam.txt"):
        (drive.parent / name).symlink_to(calib / name)
    config = SequenceConfig(with_near=True, near_window=1, cameras=("image_02",), pose_cache_dir=str(tmp_path / "p"),
                            projection_cache_dir=str(tmp_path / "proj"), holdout_fraction=0.0)
    dataset = KittiRawDrives(tmp_path / "raw", "train", config)
    summary = precompute_tables(dataset, progress=False, log=lambda m: None)
    assert summary["pairs"] == 4 and summary["success_rate"] == 1.0 and summary["detections_per_pair"] == 0.75
    rows = table_rows(tmp_path / "p")
    for record in dataset.samples:
        for near in record.near_frames:
            row = rows[dataset.pair_key(record, near)]
            expected = per_pair_result(dataset, record, near)
            assert np.array_equal(np.array(row["T"]).reshape(4, 4), expected.T) and row["n_inliers"] == expected.n_inliers


def test_non_finite_or_garbled_table_lines_count_as_missing(synthetic_root, tmp_path):
    cache_dir = tmp_path / "poses"
    precompute_tables(photo_set(synthetic_root, cache_dir), progress=False, log=lambda m: None)
    (path,) = (cache_dir / TABLE_DIR).glob("*.jsonl")
    lines = path.read_text().splitlines(keepends=True)
    bad = json.loads(lines[1])
    bad["T"][3] = float("nan")
    lines[1] = json.dumps(bad) + "\n"
    lines[2] = "{not json\n"
    path.write_text("".join(lines))
    with pytest.warns(UserWarning, match="skipping unreadable line"):
        summary = precompute_tables(photo_set(synthetic_root, cache_dir), progress=False, log=lambda m: None)
    assert summary["computed"] == 2 and summary["missing"] == 0  # both pairs solved again
    header, rows, _, skipped = read_table_lines(path)  # and the bad lines are gone
    assert skipped == 0 and len(rows) == 36 and header["method"] == "sift"


def test_a_random_thinning_of_another_seed_has_its_own_poses(synthetic_root, tmp_path):
    """--sparsify uniform:N draws its points from --seed, so its PnP poses differ per seed: the seed is part
    of the pose keys and table names (seed 1 read the tables of seed 0's points); the beam kinds are not random."""
    tags = {(spec, seed): photo_set(synthetic_root, tmp_path, sparsify=spec, seed=seed).sparsify_tag
            for spec in ("uniform:700", "beams:8") for seed in (0, 1)}
    assert tags[("uniform:700", 0)] == "uniform700" and tags[("uniform:700", 1)] == "uniform700_seed1"
    assert tags[("beams:8", 0)] == tags[("beams:8", 1)] == "beams8"
    dataset = photo_set(synthetic_root, tmp_path, sparsify="uniform:700", seed=1)
    record = dataset.samples[0]
    assert dataset.pair_key(record, record.near_frames[0]).endswith("__uniform700_seed1")
    assert photo_set(synthetic_root, tmp_path).sparsify_tag is None
