"""The torch fills of baselines/torch_fill.py against the numpy / OpenCV originals they reproduce."""
from __future__ import annotations

import io

import cv2
import numpy as np
import pytest
import torch

import baselines.torch_fill as torch_fill
from baselines import ip_basic_fill, nearest_fill
from baselines.ip_basic import fill_empty, fill_holes_repeatedly
from baselines.scan_lines import scan_line_fill
from baselines.torch_fill import ip_basic_fill_torch, nearest_fill_torch, scan_line_fill_torch
from tests.conftest import realdata

pytestmark = pytest.mark.usefixtures("one_thread")

FILLS = [(nearest_fill_torch, nearest_fill), (ip_basic_fill_torch, ip_basic_fill),
         (scan_line_fill_torch, scan_line_fill)]
IDS = ["nearest", "ip_basic", "scan_lines"]
IP_BASIC_TOL = 1e-3  # metres: the Gaussian blur differs from OpenCV's by float32 rounding (~3e-5 m measured)


def _torch(fill, depth: np.ndarray) -> np.ndarray:
    """H x W numpy through the N x 1 x H x W torch fill."""
    out = fill(torch.from_numpy(depth)[None, None])
    assert out.dtype == torch.float32 and out.shape == (1, 1, *depth.shape)
    return out[0, 0].numpy()


def _synthetic_maps(n: int, seed: int = 0, max_size: int = 40):
    """Sparse depth maps in metres of odd sizes: LiDAR-like rows of points (where ties between two rows
    are everywhere), uniform random points at several densities, single points far from most pixels."""
    rng = np.random.default_rng(seed)
    for i in range(n):
        height, width = (int(v) for v in rng.integers(1, max_size, 2))
        kind = i % 3
        if kind == 0:
            keep = np.zeros((height, width), bool)
            rows = rng.integers(0, height, int(rng.integers(1, 5)))
            keep[rows] = rng.random((len(rows), width)) < rng.uniform(0.2, 0.9)
        elif kind == 1:
            keep = rng.random((height, width)) < rng.choice([0.003, 0.02, 0.1, 0.4])
        else:
            keep = np.zeros((height, width), bool)
            keep[rng.integers(0, height), rng.integers(0, width)] = True
        yield np.where(keep, rng.uniform(1.0, 90.0, (height, width)), 0.0).astype(np.float32)


# ----------------------------------------------------------------------------- nearest

def test_nearest_fill_torch_equals_opencv_on_synthetic_maps():
    maps = list(_synthetic_maps(150)) + [np.zeros((1, 1), np.float32), np.zeros((37, 53), np.float32)]
    tie_sensitive = 0
    for depth in maps:
        expected = nearest_fill(depth)
        np.testing.assert_array_equal(_torch(nearest_fill_torch, depth), expected, err_msg=str(depth.shape))
        flipped = nearest_fill(np.ascontiguousarray(depth[::-1, ::-1]))[::-1, ::-1]
        tie_sensitive += int((flipped != expected).sum())
    # The maps do exercise OpenCV's tie-breaking: scanning in the opposite order picks other measurements.
    assert tie_sensitive > 500


@pytest.mark.parametrize("which", ["forward", "backward"])
def test_nearest_fill_torch_fails_with_another_tie_order(monkeypatch, which):
    """The parity above depends on OpenCV's candidate order; swapping two candidates breaks it."""
    name = "FORWARD_NEIGHBOURS" if which == "forward" else "BACKWARD_NEIGHBOURS"
    order = list(getattr(torch_fill, name))
    order[0], order[1] = order[1], order[0]  # the two knight moves two rows away
    monkeypatch.setattr(torch_fill, name, tuple(order))
    mismatches = sum(int((_torch(nearest_fill_torch, d) != nearest_fill(d)).sum()) for d in _synthetic_maps(60))
    assert mismatches > 0


def test_chamfer_distances_equal_opencvs():
    """The parallel passes give OpenCV's distances (DIST_L2 / DIST_MASK_5) exactly, in 1/65536 pixels."""
    for depth in _synthetic_maps(60, seed=3):
        if not (depth > 0).any():
            continue
        distance, _ = cv2.distanceTransformWithLabels((depth == 0).astype(np.uint8), cv2.DIST_L2,
                                                      cv2.DIST_MASK_5, labelType=cv2.DIST_LABEL_PIXEL)
        _, final = torch_fill._two_passes(torch.from_numpy(depth > 0)[None], torch_fill._chamfer_forward_pass)
        np.testing.assert_array_equal(final[0].numpy() / 65536.0, distance)


def test_nearest_fill_torch_hand_example():
    sparse = np.zeros((5, 7), np.float32)
    sparse[0, 0], sparse[0, 5], sparse[3, 0], sparse[3, 5] = 5.0, 2.0, 8.0, 3.0
    expected = np.array([[5, 5, 5, 2, 2, 2, 2], [5, 5, 5, 2, 2, 2, 2], [8, 8, 8, 3, 3, 3, 3],
                         [8, 8, 8, 3, 3, 3, 3], [8, 8, 8, 3, 3, 3, 3]], np.float32)
    np.testing.assert_array_equal(_torch(nearest_fill_torch, sparse), expected)


# ----------------------------------------------------------------------------- IP-Basic

def _assert_ip_basic_close(out, expected, label=""):
    np.testing.assert_array_equal(out > 0, expected > 0, err_msg=label)
    np.testing.assert_allclose(out, expected, rtol=0, atol=IP_BASIC_TOL, err_msg=label)


def test_ip_basic_fill_torch_matches_opencv_on_synthetic_maps():
    for depth in _synthetic_maps(90, seed=1, max_size=70):
        _assert_ip_basic_close(_torch(ip_basic_fill_torch, depth), ip_basic_fill(depth), str(depth.shape))


def test_ip_basic_fill_torch_reproduces_many_hole_fill_passes():
    """One point in a wide image: its column is extended to the top, everything else needs the 31 x 31
    fill repeated (200 columns away: 14 passes); one pass (fill_remaining=False) would leave holes."""
    depth = np.zeros((37, 213), np.float32)
    depth[30, 3] = 12.5
    expected = ip_basic_fill(depth)
    assert (ip_basic_fill(depth, fill_remaining=False) == 0).sum() > 1000 and (expected > 0).all()
    _assert_ip_basic_close(_torch(ip_basic_fill_torch, depth), expected)


@pytest.mark.parametrize("shape", [(37, 53), (3, 200), (200, 3), (61, 61), (1, 1), (1, 40), (40, 1)])
def test_closed_form_hole_fill_equals_the_repeated_loop(shape):
    """fill_empty(31) then fill_holes_repeatedly(31) (numpy loop) == the closed form, exactly, including
    boxes clipped by one or both image borders."""
    rng = np.random.default_rng(sum(shape))
    for density in (0.0005, 0.003, 0.02, 0.2):
        inv = np.where(rng.random(shape) < density, rng.uniform(0.01, 99.0, shape), 0.0).astype(np.float32)
        expected = fill_holes_repeatedly(fill_empty(inv, 31), 31, below_top_only=False)
        out = torch_fill._fill_remaining_holes(torch.from_numpy(inv)[None])[0].numpy()
        np.testing.assert_array_equal(out, expected, err_msg=f"{shape} {density}")


@pytest.mark.parametrize("shape", [(1, 1), (1, 4), (2, 2), (3, 7), (5, 5), (37, 53)])
def test_blurs_match_opencv_with_its_borders(shape):
    x = np.random.default_rng(3).uniform(0.0, 99.0, shape).astype(np.float32)
    t = torch.from_numpy(x)[None]
    np.testing.assert_array_equal(torch_fill._median_5x5(t)[0].numpy(), cv2.medianBlur(x, 5))
    np.testing.assert_allclose(torch_fill._gaussian_5x5(t)[0].numpy(), cv2.GaussianBlur(x, (5, 5), 0),
                               rtol=1e-6, atol=1e-4)


# ----------------------------------------------------------------------------- both fills

@pytest.mark.parametrize("fill,reference", FILLS, ids=IDS)
def test_batch_of_two_equals_per_image_results(fill, reference):
    rng = np.random.default_rng(4)
    first = np.zeros((37, 53), np.float32)
    first[[5, 9, 20, 33]] = np.where(rng.random((4, 53)) < 0.6, rng.uniform(2, 80, (4, 53)), 0)
    second = np.where(rng.random((37, 53)) < 0.05, rng.uniform(2, 80, (37, 53)), 0).astype(np.float32)
    empty = np.zeros((37, 53), np.float32)
    batch = torch.from_numpy(np.stack([first, second, empty]))[:, None]
    out = fill(batch)
    assert out.shape == batch.shape and out.dtype == torch.float32
    for i, depth in enumerate((first, second, empty)):
        assert torch.equal(out[i, 0], torch.from_numpy(_torch(fill, depth)))
    assert not torch.equal(out[0], out[1])


@pytest.mark.parametrize("fill,reference", FILLS, ids=IDS)
def test_all_empty_images_give_zeros(fill, reference):
    out = fill(torch.zeros(2, 1, 37, 53))
    assert out.shape == (2, 1, 37, 53) and out.dtype == torch.float32
    assert torch.isfinite(out).all() and (out == 0).all()


@pytest.mark.parametrize("fill,reference", FILLS, ids=IDS)
@pytest.mark.parametrize("shape", [(37, 53), (53, 37), (1, 1), (1, 9), (9, 1), (2, 2)])
def test_odd_shapes(fill, reference, shape):
    rng = np.random.default_rng(shape[0] * 100 + shape[1])
    depth = np.where(rng.random(shape) < 0.1, rng.uniform(1, 80, shape), 0.0).astype(np.float32)
    depth.flat[int(rng.integers(depth.size))] = 7.0
    out, expected = _torch(fill, depth), reference(depth)
    if fill is nearest_fill_torch:
        np.testing.assert_array_equal(out, expected)
    else:
        _assert_ip_basic_close(out, expected)


@pytest.mark.parametrize("fill,reference", FILLS, ids=IDS)
def test_input_types_and_checks(fill, reference):
    depth = next(_synthetic_maps(1, seed=2))
    base = fill(torch.from_numpy(depth)[None, None])
    as_double = fill(torch.from_numpy(depth).double()[None, None])
    assert as_double.dtype == torch.float32 and torch.equal(as_double, base)
    with torch.enable_grad():
        x = torch.from_numpy(depth)[None, None].requires_grad_()
        assert not fill(x).requires_grad
    for bad in (torch.zeros(4, 5), torch.zeros(1, 4, 5), torch.zeros(1, 2, 4, 5), torch.zeros(1, 1, 0, 5)):
        with pytest.raises(ValueError):
            fill(bad)
    with pytest.raises(TypeError):
        fill(depth)
    with pytest.raises(ValueError, match="H \\+ W"):
        fill(torch.zeros(1, 1, 1, torch_fill.MAX_SIZE_SUM))


@pytest.mark.parametrize("fill,reference", FILLS, ids=IDS)
def test_torch_export_with_dynamic_shapes_round_trip(fill, reference):
    """torch.export with dynamic N, H, W, saved and loaded: same output as eager at two other sizes (and
    the OpenCV result), i.e. nothing in the fill depends on the example's shape or needs the host."""

    class Wrapped(torch.nn.Module):
        def forward(self, sparse):
            return fill(sparse)

    example = torch.zeros(2, 1, 37, 53)
    example[0, 0, 3, 4], example[1, 0, 30, 40] = 5.0, 9.0
    dims = {0: torch.export.Dim("batch", min=1, max=64), 2: torch.export.Dim("height", min=2, max=2048),
            3: torch.export.Dim("width", min=2, max=4096)}
    program = torch.export.export(Wrapped(), (example,), dynamic_shapes=(dims,))
    buffer = io.BytesIO()
    torch.export.save(program, buffer)
    buffer.seek(0)
    loaded = torch.export.load(buffer).module()
    for seed, shape in ((1, (3, 64, 90)), (2, (1, 29, 151))):
        rng = np.random.default_rng(seed)
        depth = np.where(rng.random(shape) < 0.04, rng.uniform(1, 80, shape), 0.0).astype(np.float32)
        sparse = torch.from_numpy(depth)[:, None]
        exported, eager = loaded(sparse), fill(sparse)
        assert exported.shape == sparse.shape and torch.equal(exported, eager), shape
        expected = reference(depth[0])
        if fill is nearest_fill_torch:
            np.testing.assert_array_equal(exported[0, 0].numpy(), expected)
        else:
            _assert_ip_basic_close(exported[0, 0].numpy(), expected)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
@pytest.mark.parametrize("fill,reference", FILLS, ids=IDS)
def test_cuda_equals_cpu(fill, reference):
    maps = [np.pad(m, ((0, 64 - m.shape[0]), (0, 96 - m.shape[1]))) for m in _synthetic_maps(4, seed=9, max_size=60)]
    depth = torch.from_numpy(np.stack(maps))[:, None]
    on_gpu = fill(depth.cuda())
    assert on_gpu.device.type == "cuda"
    assert torch.allclose(on_gpu.cpu(), fill(depth), rtol=0, atol=0 if fill is nearest_fill_torch else 1e-4)


# ----------------------------------------------------------------------------- real frames

def real_frames() -> dict[str, np.ndarray]:
    """The real sparse LiDAR frames of ../shared/realdata (skips when absent), H x W metres by name:
    kitti_dc_gt's velodyne_raw PNGs (val and val_selection_cropped), udacity_sfnd_kitti's 40 raw scans
    projected into image_02 with packnet_kitti_tiny's calibration of the same day, and packnet_kitti_tiny's
    own projected scans (npz)."""
    from dataloaders.calibration import image_size, velo_to_image
    from dataloaders.depth_io import read_depth_png
    from dataloaders.velodyne import load_velodyne_bin, project_velodyne
    frames = {}
    kitti = realdata("kitti_dc_gt")
    for path in sorted(kitti.rglob("*.png")):
        if "velodyne_raw" in path.parts:
            frames[f"kitti_dc_gt/{path.relative_to(kitti).as_posix()}"] = read_depth_png(path)
    calib = realdata("packnet_kitti_tiny") / "2011_09_26"
    cam_to_cam = calib / "calib_cam_to_cam.txt"
    projection = velo_to_image(cam_to_cam, calib / "calib_velo_to_cam.txt", "image_02")
    scans = realdata("udacity_sfnd_kitti") / "2011_09_26" / "velodyne_points" / "data"
    for scan in sorted(scans.glob("*.bin")):
        frames[f"udacity_sfnd_kitti/{scan.stem}"] = project_velodyne(load_velodyne_bin(scan), projection,
                                                                     image_size(cam_to_cam, "image_02"))
    for npz in sorted(calib.rglob("*.npz")):
        with np.load(npz) as data:
            frames[f"packnet_kitti_tiny/{npz.parent.name}/{npz.stem}"] = data["velodyne_depth"].astype(np.float32)
    return frames


def test_fills_on_the_real_frames():
    """The issue's requirement: within 1 cm of OpenCV on >= 99.9 % of every real frame's pixels. Measured
    when written: the nearest fill equal on every pixel, IP-Basic within 3.1e-5 m everywhere."""
    frames = real_frames()
    assert len(frames) >= 44
    by_shape: dict[tuple, list[str]] = {}
    for name, depth in frames.items():
        by_shape.setdefault(depth.shape, []).append(name)
    failures = []
    for names in by_shape.values():
        for start in range(0, len(names), 4):  # batches of up to 4 frames of one size
            chunk = names[start: start + 4]
            sparse = torch.from_numpy(np.stack([frames[n] for n in chunk]))[:, None]
            for fill, reference in FILLS:
                out = fill(sparse)[:, 0].numpy()
                for name, got in zip(chunk, out):
                    error = np.abs(got - reference(frames[name]))
                    share, worst = float((error <= 0.01).mean()), float(error.max())
                    limit = 0.0 if fill is nearest_fill_torch else IP_BASIC_TOL
                    if share < 0.999 or worst > limit:
                        failures.append((fill.__name__, name, share, worst))
    assert not failures, failures
