"""Tests of the procedural KITTI-layout generator (the synthetic/ package)."""
import dataclasses
import json
import re
from pathlib import Path

import cv2
import numpy as np
import pytest

import synthetic as sk
from dataloaders.calibration import image_size, read_intrinsics, read_projection, read_rigid, velo_to_image
from dataloaders.depth_io import read_depth_png, read_intrinsics_txt, read_rgb
from inverse_warp import crop_intrinsics
from synthetic import writer
from synthetic.geometry import _rotate
from synthetic.lidar import _lidar_pairs
from synthetic.renderer import _camera_dirs, _cast, _grid_pairs, _pixel_boxes

TINY = sk.SyntheticConfig(n_drives=2, n_frames=14, height=40, width=128, seed=0, stereo=True,
                          velodyne_bin=True, workers=2)
GT_FRAMES = range(sk.GT_FRAME_MARGIN, TINY.n_frames - sk.GT_FRAME_MARGIN)


@pytest.fixture(scope="module")
def cache(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("cache")


@pytest.fixture(scope="module")
def tiny(cache) -> Path:
    """2 drives x 14 frames at 40 x 128 with stereo and .bin files, via the cached entry point."""
    return sk.ensure_synthetic_dataset(cache, TINY)


@pytest.fixture(scope="module")
def tiny_info(tiny) -> dict:
    return json.loads((tiny / "dataset_info.json").read_text())


@pytest.fixture(scope="module")
def default_drive(tmp_path_factory):
    """One drive of 12 frames at the default 100 x 324 size (GT frames 5 and 6)."""
    root = tmp_path_factory.mktemp("default")
    cfg = sk.SyntheticConfig(n_frames=12, seed=3)
    date = "2011_09_26"
    K = sk.date_intrinsics(date, (cfg.height, cfg.width))
    name = f"{date}_drive_0001_sync"
    result = sk.generate_drive(sk.DriveJob(cfg, 0, name, date, "train", tuple(map(tuple, K)), str(root)))
    return {"root": root, "cfg": cfg, "K": K, "name": name, "date": date, "result": result,
            "paths": sk.drive_paths(root, "train", date, name, 2),
            "frames": range(sk.GT_FRAME_MARGIN, cfg.n_frames - sk.GT_FRAME_MARGIN)}


def _files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def _frame(k: int) -> str:
    return f"{k:010d}.png"


# ----------------------------------------------------------------------------- layout

def test_layout_kitti_tree(tiny, tiny_info):
    drives = tiny_info["drives"]
    assert len(drives) == 2 and {d["split"] for d in drives} == {"train", "val"}
    assert len({d["date"] for d in drives}) == 2
    for d in drives:
        assert re.fullmatch(r"\d{4}_\d{2}_\d{2}_drive_\d{4}_sync", d["name"]) and d["name"].startswith(d["date"])
        for cam in (2, 3):
            p = sk.drive_paths(tiny, d["split"], d["date"], d["name"], cam)
            assert sorted(f.name for f in p["rgb"].iterdir()) == [_frame(k) for k in range(TINY.n_frames)]
            assert sorted(f.name for f in p["dense"].iterdir()) == [_frame(k) for k in range(TINY.n_frames)]
            for key in ("velodyne_raw", "groundtruth", "beam_index"):
                assert sorted(f.name for f in p[key].iterdir()) == [_frame(k) for k in GT_FRAMES], key
            poses = np.loadtxt(p["poses"])
            assert poses.shape == (TINY.n_frames, 12)
            assert read_rgb(p["rgb"] / _frame(0)).shape == (40, 128, 3)
            assert read_depth_png(p["groundtruth"] / _frame(5)).shape == (40, 128)
        bins = sorted(p["velodyne_bin"].iterdir())
        assert [f.name for f in bins] == [f"{k:010d}.bin" for k in range(TINY.n_frames)]
        assert np.fromfile(bins[0], dtype=np.float32).size % 4 == 0
    for date in {d["date"] for d in drives}:
        assert (tiny / "kitti_raw" / date / "calib_cam_to_cam.txt").is_file()
        assert (tiny / "kitti_raw" / date / "calib_velo_to_cam.txt").is_file()
    other = set(p.name for p in tiny.iterdir())
    assert other == {"data_depth_velodyne", "data_depth_annotated", "depth_selection", "kitti_raw",
                     "synthetic_extras", "dataset_info.json", sk.COMPLETE_MARKER}


def test_layout_depth_selection(tiny, tiny_info):
    val = next(d for d in tiny_info["drives"] if d["split"] == "val")
    sel = tiny / "depth_selection" / "val_selection_cropped"
    frames = [f"{k:010d}" for k in GT_FRAMES]
    expect = {"image": [f"{val['name']}_image_{f}_image_02.png" for f in frames[0::2]],
              "velodyne_raw": [f"{val['name']}_velodyne_raw_{f}_image_02.png" for f in frames[0::2]],
              "groundtruth_depth": [f"{val['name']}_groundtruth_depth_{f}_image_02.png" for f in frames[0::2]],
              "intrinsics": [f"{val['name']}_image_{f}_image_02.txt" for f in frames[0::2]],
              "dense_depth_synthetic": [f"{val['name']}_dense_depth_{f}_image_02.png" for f in frames[0::2]]}
    assert sorted(p.name for p in sel.iterdir()) == sorted(expect)
    for sub, names in expect.items():
        assert sorted(p.name for p in (sel / sub).iterdir()) == sorted(names), sub
    test = tiny / "depth_selection" / "test_depth_completion_anonymous"
    n_test = len(frames[1::2])
    assert tiny_info["n_val_selection"] == len(frames[0::2]) and tiny_info["n_test_anonymous"] == n_test
    for sub, ext in (("image", "png"), ("velodyne_raw", "png"), ("intrinsics", "txt")):
        assert sorted(p.name for p in (test / sub).iterdir()) == [f"{i:010d}.{ext}" for i in range(n_test)]
    top, left, hc, wc = sk.crop_window((40, 128))
    assert (hc % 32, wc % 32) == (0, 0) and (top, left, hc, wc) == (8, 0, 32, 128)
    assert read_rgb(sel / "image" / expect["image"][0]).shape == (hc, wc, 3)
    assert read_depth_png(test / "velodyne_raw" / "0000000000.png").shape == (hc, wc)
    # the cropped files are the bottom-centre window of the full-size frames
    p = sk.drive_paths(tiny, "val", val["date"], val["name"], 2)
    full = read_depth_png(p["groundtruth"] / _frame(GT_FRAMES[0]))
    np.testing.assert_array_equal(read_depth_png(sel / "groundtruth_depth" / expect["groundtruth_depth"][0]),
                                  full[top:top + hc, left:left + wc])
    odd = read_rgb(p["rgb"] / _frame(GT_FRAMES[1]))
    np.testing.assert_array_equal(read_rgb(test / "image" / "0000000000.png"), odd[top:top + hc, left:left + wc])


def test_default_crop_window():
    assert sk.crop_window(sk.DEFAULT_HW) == (4, 2, 96, 320)
    assert sk.crop_window(sk.KITTI_HW) == (23, 13, 352, 1216)


# ----------------------------------------------------------------------------- determinism and caching

def test_same_seed_identical_bytes_any_worker_count(tiny, tmp_path):
    other = tmp_path / "again"
    sk.generate_dataset(other, dataclasses.replace(TINY, workers=1))
    a, b = _files(tiny), _files(other)
    a.pop(sk.COMPLETE_MARKER)
    assert a.keys() == b.keys()
    assert [k for k in a if a[k] != b[k]] == []


def test_different_seed_different_scene(tiny, tmp_path, capsys):
    cfg = sk.SyntheticConfig(n_drives=2, n_frames=12, height=40, width=128, seed=1, workers=1)
    out = tmp_path / "seed1"
    sk.generate_dataset(out, cfg, progress=True)
    assert re.search(r"generating synthetic drives: 100%.*2/2", capsys.readouterr().err)  # the progress bar
    name = "2011_09_26/2011_09_26_drive_0001_sync/image_02/data/0000000000.png"
    assert (out / "kitti_raw" / name).read_bytes() != (tiny / "kitti_raw" / name).read_bytes()


def test_ensure_reuses_cached_dataset(tiny, cache, monkeypatch):
    assert sk.synthetic_dataset_status(cache, TINY) == (tiny, True)
    folder, ready = sk.synthetic_dataset_status(cache, dataclasses.replace(TINY, seed=5))
    assert not ready and folder.parent == cache and not folder.exists()

    def fail(*args, **kwargs):
        raise AssertionError("dataset regenerated although cached")
    monkeypatch.setattr(writer, "generate_dataset", fail)
    assert sk.ensure_synthetic_dataset(cache, TINY) == tiny
    assert sk.ensure_synthetic_dataset(cache, dataclasses.replace(TINY, workers=1)) == tiny
    with pytest.raises(AssertionError, match="regenerated"):
        sk.ensure_synthetic_dataset(cache, dataclasses.replace(TINY, seed=5))
    assert not [p for p in cache.iterdir() if p.name.startswith(".")]  # temp folder cleaned up


def test_bad_config_and_output_rejected(tiny):
    with pytest.raises(ValueError, match="n_drives"):
        sk.generate_dataset(tiny.parent / "x", sk.SyntheticConfig(n_drives=1))
    with pytest.raises(ValueError, match="n_frames"):
        sk.SyntheticConfig(n_frames=8).validate()
    with pytest.raises(ValueError, match="not empty"):
        sk.generate_dataset(tiny, TINY)


# ----------------------------------------------------------------------------- densities and depth maps

def test_densities_at_default_scale(default_drive):
    d = sk.measured_densities([default_drive["result"]], default_drive["cfg"])
    assert 0.03 <= d["velodyne_raw_full"] <= 0.06
    assert 0.03 <= d["velodyne_raw_crop"] <= 0.06
    assert 0.20 <= d["groundtruth_crop"] <= 0.60
    assert d["groundtruth_bottom"] > d["groundtruth_crop"]
    assert d["dense_full"] > 0.8
    assert 0.0 < d["velodyne_see_through_of_points"] < 0.05


def test_no_lidar_in_top_rows_of_crop(default_drive):
    top, left, hc, wc = sk.crop_window(sk.DEFAULT_HW)
    for k in default_drive["frames"]:
        raw = read_depth_png(default_drive["paths"]["velodyne_raw"] / _frame(k))[top:, left:left + wc]
        rows = np.nonzero(raw.any(1))[0]
        assert rows.min() > hc // 4, "LiDAR points in the top quarter of the crop"


def _neighbourhood(depth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """3 x 3 min / max of valid depths (H x W)."""
    kernel = np.ones((3, 3), np.uint8)
    lo = cv2.erode(np.where(depth > 0, depth, np.inf).astype(np.float32), kernel)
    hi = cv2.dilate(depth.astype(np.float32), kernel)
    return lo, hi


def test_groundtruth_agrees_with_dense_depth(default_drive):
    for k in default_drive["frames"]:
        gt = read_depth_png(default_drive["paths"]["groundtruth"] / _frame(k))
        dense = read_depth_png(default_drive["paths"]["dense"] / _frame(k))
        valid = gt > 0
        assert valid.mean() > 0.2
        lo, hi = _neighbourhood(dense)
        tol = sk.gt_tolerance(gt) + 0.02
        inside = (gt >= lo - tol) & (gt <= hi + tol)
        assert inside[valid].mean() > 0.99
        assert (np.abs(gt - dense) < np.maximum(tol, 0.05 * dense))[valid].mean() > 0.9


def test_velodyne_raw_follows_surface_but_keeps_see_through(default_drive):
    n_see_through = 0
    for k in default_drive["frames"]:
        raw = read_depth_png(default_drive["paths"]["velodyne_raw"] / _frame(k))
        dense = read_depth_png(default_drive["paths"]["dense"] / _frame(k))
        valid = raw > 0
        lo, hi = _neighbourhood(dense)
        on_surface = (raw >= lo - 0.1) & (raw <= hi + 0.1)
        assert on_surface[valid].mean() > 0.95
        n_see_through += np.count_nonzero(valid & (raw > hi + 0.5))
    assert n_see_through > 0, "parallax see-through points were removed"


def test_beam_index_aligned_with_velodyne_raw(default_drive):
    n_beams = default_drive["cfg"].resolved_lidar().n_beams
    rows_per_beam = {}
    for k in default_drive["frames"]:
        raw = read_depth_png(default_drive["paths"]["velodyne_raw"] / _frame(k))
        beam = cv2.imread(str(default_drive["paths"]["beam_index"] / _frame(k)), cv2.IMREAD_UNCHANGED)
        assert beam.dtype == np.uint8 and beam.shape == raw.shape
        np.testing.assert_array_equal(beam > 0, raw > 0)
        assert beam.max() <= n_beams
        v, _ = np.nonzero(beam)
        for b in np.unique(beam[beam > 0]):
            rows_per_beam.setdefault(int(b), []).extend(v[beam[beam > 0] == b].tolist())
    beams = sorted(rows_per_beam)
    median_rows = [np.median(rows_per_beam[b]) for b in beams]
    assert np.corrcoef(beams, median_rows)[0, 1] > 0.95  # beam 0 on top, rows grow downwards


# ----------------------------------------------------------------------------- poses and photometry

def _warp(near_rgb: np.ndarray, depth: np.ndarray, K: np.ndarray, T_cur_to_near: np.ndarray):
    """Sample the nearby image at the projections of the current frame's pixels."""
    h, w = depth.shape
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    pts = np.stack([(u - K[0, 2]) / K[0, 0] * depth, (v - K[1, 2]) / K[1, 1] * depth, depth], -1)
    q = pts @ T_cur_to_near[:3, :3].T + T_cur_to_near[:3, 3]
    z = np.maximum(q[..., 2], 1e-6)
    un, vn = K[0, 0] * q[..., 0] / z + K[0, 2], K[1, 1] * q[..., 1] / z + K[1, 2]
    warped = cv2.remap(near_rgb.astype(np.float32), un.astype(np.float32), vn.astype(np.float32), cv2.INTER_LINEAR)
    valid = (depth > 0) & (q[..., 2] > 0) & (un >= 0) & (un <= w - 1) & (vn >= 0) & (vn <= h - 1)
    return warped, valid, z, un, vn


def _grey(rgb):
    return rgb.astype(np.float32) @ np.array([0.299, 0.587, 0.114], np.float32)


def test_photometric_consistency_with_exact_poses(default_drive):
    p, K = default_drive["paths"], default_drive["K"]
    poses = sk.read_poses(p["poses"])
    for k in (3, 7):
        cur, near = read_rgb(p["rgb"] / _frame(k)), read_rgb(p["rgb"] / _frame(k + 1))
        depth = read_depth_png(p["dense"] / _frame(k))
        near_depth = read_depth_png(p["dense"] / _frame(k + 1))
        T = np.linalg.inv(poses[k + 1]) @ poses[k]
        warped, valid, z, un, vn = _warp(near, depth, K, T)
        # drop pixels occluded in the nearby frame
        h, w = depth.shape
        seen = near_depth[np.clip(np.round(vn), 0, h - 1).astype(int), np.clip(np.round(un), 0, w - 1).astype(int)]
        valid &= np.abs(seen - z) < 0.05 * z + 0.1
        assert valid.mean() > 0.6
        err = np.abs(_grey(warped) - _grey(cur))[valid]
        assert np.mean(err < 20) > 0.85, np.mean(err < 20)
        wrong, valid_w, *_ = _warp(near, depth, K, np.eye(4))
        err_identity = np.abs(_grey(wrong) - _grey(cur))[valid_w]
        assert np.median(err_identity) > 2 * np.median(err)


def test_stereo_camera_matches_baseline(tiny, tiny_info):
    d = tiny_info["drives"][0]
    p2, p3 = (sk.drive_paths(tiny, d["split"], d["date"], d["name"], c) for c in (2, 3))
    K = read_intrinsics(tiny / "kitti_raw" / d["date"] / "calib_cam_to_cam.txt", "image_02")
    left, right = read_rgb(p2["rgb"] / _frame(6)), read_rgb(p3["rgb"] / _frame(6))
    depth = read_depth_png(p2["dense"] / _frame(6))
    T_2_to_3 = np.linalg.inv(sk.read_poses(p3["poses"])[6]) @ sk.read_poses(p2["poses"])[6]
    np.testing.assert_allclose(T_2_to_3[:3, 3], [-sk.STEREO_BASELINE_M, 0, 0], atol=1e-6)
    warped, valid, *_ = _warp(right, depth, K, T_2_to_3)
    err = np.abs(_grey(warped) - _grey(left))[valid]
    assert np.median(err) < 10


def test_poses_are_rigid_and_drive_forward(default_drive):
    poses = sk.read_poses(default_drive["paths"]["poses"])
    R = poses[:, :3, :3]
    np.testing.assert_allclose(R @ R.transpose(0, 2, 1), np.broadcast_to(np.eye(3), R.shape), atol=1e-6)
    steps = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)
    assert np.all((steps > 0.8) & (steps < 1.25))
    np.testing.assert_allclose(poses[:, 1, 3], -sk.CAMERA_HEIGHT_M, atol=0.02)  # 1.65 m above the road
    forward = np.einsum("nij,nj->ni", np.linalg.inv(poses[:-1]), np.c_[poses[1:, :3, 3], np.ones(len(steps))])
    assert np.all(forward[:, 2] > 0.8)  # the next camera is ahead (+z)


# ----------------------------------------------------------------------------- calibration

def test_calibration_files_parse_and_match(tiny, tiny_info):
    hw = (TINY.height, TINY.width)
    top, left, _, _ = sk.crop_window(hw)
    Ks = {}
    for d in tiny_info["drives"]:
        folder = tiny / "kitti_raw" / d["date"]
        cam = folder / "calib_cam_to_cam.txt"
        K = read_intrinsics(cam, "image_02")
        np.testing.assert_allclose(K, sk.date_intrinsics(d["date"], hw), atol=1e-4)
        assert image_size(cam, "image_02") == hw
        P3 = read_projection(cam, "image_03")
        np.testing.assert_allclose(P3[0, 3], -K[0, 0] * sk.STEREO_BASELINE_M, rtol=1e-5)
        T_velo = read_rigid(folder / "calib_velo_to_cam.txt")
        np.testing.assert_allclose(T_velo, sk.lidar_to_camera(TINY.resolved_lidar()), atol=1e-6)
        Ks[d["date"]] = K
    assert not np.allclose(*Ks.values())  # per-date intrinsics differ
    val = next(d for d in tiny_info["drives"] if d["split"] == "val")
    expected = crop_intrinsics(Ks[val["date"]], top, left)
    sel = tiny / "depth_selection" / "val_selection_cropped" / "intrinsics"
    for f in sel.iterdir():
        np.testing.assert_allclose(read_intrinsics_txt(f), expected, atol=1e-4)
    test = tiny / "depth_selection" / "test_depth_completion_anonymous" / "intrinsics"
    np.testing.assert_allclose(read_intrinsics_txt(test / "0000000000.txt"), expected, atol=1e-4)


def test_velodyne_bin_projects_to_velodyne_raw(tiny, tiny_info):
    """The .bin sweep projected with the calibration files reproduces velodyne_raw."""
    d = tiny_info["drives"][1]
    folder = tiny / "kitti_raw" / d["date"]
    P = velo_to_image(folder / "calib_cam_to_cam.txt", folder / "calib_velo_to_cam.txt", "image_02")
    p = sk.drive_paths(tiny, d["split"], d["date"], d["name"], 2)
    k = GT_FRAMES[1]
    pts = np.fromfile(p["velodyne_bin"] / f"{k:010d}.bin", dtype=np.float32).reshape(-1, 4)
    front = np.abs(np.degrees(np.arctan2(pts[:, 1], pts[:, 0]))) <= sk.SCAN_FORWARD_DEG
    X = np.c_[pts[front, :3].astype(np.float64), np.ones(front.sum())]
    uvz = X @ P.T
    K = read_intrinsics(folder / "calib_cam_to_cam.txt")
    cam = np.c_[(uvz[:, 0] / uvz[:, 2] - K[0, 2]) / K[0, 0] * uvz[:, 2],
                (uvz[:, 1] / uvz[:, 2] - K[1, 2]) / K[1, 1] * uvz[:, 2], uvz[:, 2]]
    projected, _, _ = sk.project_nearest(cam, [], K, (TINY.height, TINY.width))
    raw = read_depth_png(p["velodyne_raw"] / _frame(k))
    same = np.abs(projected - raw) < 2.0 / 256
    assert same.mean() > 0.995
    assert np.all(pts[:, 3] >= 0) and np.all(pts[:, 3] <= 1)


# ----------------------------------------------------------------------------- internals

def _every_pair(n_rays: int, n_prims: int) -> tuple[np.ndarray, np.ndarray]:
    ray, prim = np.meshgrid(np.arange(n_rays), np.arange(n_prims), indexing="ij")
    return ray.ravel(), prim.ravel()


def test_culling_never_changes_hits():
    """Pixel-box and cone culling give the same nearest hits as testing every primitive."""
    hw = (40, 128)
    K = sk.date_intrinsics("2011_09_30", hw)
    lidar = sk.default_lidar(*hw)
    scene = sk.build_drive_scene([7, 0, 0], 12, 2, 120.0)
    prims, T = scene.state(4, 120.0), scene.poses[4]
    v, u = np.mgrid[0:hw[0], 0:hw[1]].astype(np.float64)
    dirs = _rotate(_camera_dirs(K, u.ravel(), v.ravel()), T[:3, :3])
    t_cull, hit_cull = _cast(T[:3, 3], dirs, prims, *_grid_pairs(_pixel_boxes(prims, T, K), hw))
    t_all, hit_all = _cast(T[:3, 3], dirs, prims, *_every_pair(len(dirs), len(prims)))
    np.testing.assert_array_equal(hit_cull, hit_all)
    assert np.count_nonzero(hit_all >= 0) > 0.3 * len(dirs)
    Tv = T @ sk.lidar_to_camera(lidar)
    for phase in (0.0, 0.37, 0.999):
        dirs_w = _rotate(sk.lidar_directions(lidar, phase), Tv[:3, :3])
        t_cull, _ = _cast(Tv[:3, 3], dirs_w, prims, *_lidar_pairs(prims, Tv[:3, 3], Tv[:3, :3], lidar, phase))
        t_all, _ = _cast(Tv[:3, 3], dirs_w, prims, *_every_pair(len(dirs_w), len(prims)))
        in_range = t_all <= lidar.max_range_m
        np.testing.assert_allclose(t_cull[in_range], t_all[in_range])


def test_surface_depth_matches_brute_force():
    """The neighbour-pixel surface query equals a cast against every primitive (almost always)."""
    hw = (100, 324)
    K = sk.date_intrinsics("2011_09_26", hw)
    scene = sk.build_drive_scene([2, 0, 0], 12, 0, 120.0)
    prims, T = scene.state(6, 120.0), scene.poses[6]
    view = sk.render_view(prims, scene.road, T, K, hw, 90.0, scene.s_cam[6])
    rng = np.random.default_rng(0)
    u, v = rng.uniform(-0.5, hw[1] - 0.5, 4000), rng.uniform(-0.5, hw[0] - 0.5, 4000)
    fast = sk.surface_depth(view, u, v)
    dirs = _rotate(_camera_dirs(K, u, v), T[:3, :3])
    exact, _ = _cast(T[:3, 3], dirs, prims, *_every_pair(len(u), len(prims)))
    same = np.isclose(fast, exact) | (np.isinf(fast) & np.isinf(exact))
    assert same.mean() > 0.995
    assert np.all(fast[~same] >= exact[~same])  # a missed thin object can only make it deeper


def test_moving_cars_move():
    scene = sk.build_drive_scene([1, 0, 0], 12, 2, 120.0)
    n_boxes = 2 * 3  # two cars of three boxes, appended after the static primitives
    a, b = scene.state(2, 120.0), scene.state(3, 120.0)
    moved = np.linalg.norm(a.centre[-n_boxes:] - b.centre[-n_boxes:], axis=1)
    assert np.all((moved > 0.3) & (moved < 2.0))
    assert len(sk.build_drive_scene([1, 0, 0], 12, 0, 120.0).state(2, 120.0)) == len(a) - n_boxes
