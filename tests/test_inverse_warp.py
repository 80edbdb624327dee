"""inverse_warp.py: geometry against analytic scenes, and the intrinsics / pose bookkeeping."""
import cv2
import numpy as np
import pytest
import torch
import torch.nn.functional as F

from inverse_warp import (backproject, crop_intrinsics, flip_intrinsics, flip_pose, inside_image,
                          inverse_warp, invert_pose, pixel_grid, project, relative_pose,
                          resize_intrinsics, sample_bilinear, scale_intrinsics_pooled, transform_points)

DT = torch.float64


def texture(u, v, phase=0.0):
    """Smooth analytic intensity (0..255) at pixel coordinates u, v (numpy arrays)."""
    return 128 + 50 * np.sin(2 * np.pi * u / 48 + 0.3 + phase) + 40 * np.cos(2 * np.pi * v / 40 + 1.1 + phase)


def texture_max_gradient():
    """Upper bound of |grad texture| in intensity per pixel."""
    return 50 * 2 * np.pi / 48 + 40 * 2 * np.pi / 40


def intrinsics(fx, fy, cx, cy):
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def pose_matrix(R=None, t=(0.0, 0.0, 0.0)):
    T = np.eye(4)
    if R is not None:
        T[:3, :3] = R
    T[:3, 3] = t
    return T


def rotation(rx, ry, rz):
    """Rotation matrix from angles (radians) about x, y, z (R = Rz Ry Rx)."""
    cx_, sx_, cy_, sy_, cz_, sz_ = np.cos(rx), np.sin(rx), np.cos(ry), np.sin(ry), np.cos(rz), np.sin(rz)
    Rx = np.array([[1, 0, 0], [0, cx_, -sx_], [0, sx_, cx_]])
    Ry = np.array([[cy_, 0, sy_], [0, 1, 0], [-sy_, 0, cy_]])
    Rz = np.array([[cz_, -sz_, 0], [sz_, cz_, 0], [0, 0, 1]])
    return Rz @ Ry @ Rx


def grid_uv(height, width):
    v, u = np.mgrid[0:height, 0:width].astype(np.float64)
    return u, v


def project_plane_numpy(K, T, z, height, width):
    """Where each current pixel of a fronto-parallel plane at depth z lands in the nearby image (numpy)."""
    u, v = grid_uv(height, width)
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    X = np.stack([(u - cx) / fx * z, (v - cy) / fy * z, np.full_like(u, z)]).reshape(3, -1)
    X2 = T[:3, :3] @ X + T[:3, 3:]
    u2 = (fx * X2[0] / X2[2] + cx).reshape(height, width)
    v2 = (fy * X2[1] / X2[2] + cy).reshape(height, width)
    return u2, v2


def tensor(matrix, n_batch=1):
    """numpy 3 x 3 (K) or 4 x 4 (T) -> N x 3 x 3 / N x 4 x 4 float64 tensor."""
    return torch.as_tensor(np.asarray(matrix), dtype=DT)[None].expand(n_batch, -1, -1).clone()


def image_tensor(image):
    return torch.as_tensor(image, dtype=DT)[None, None]


# --------------------------------------------------------------------------- basics

def test_pixel_grid_layout():
    grid = pixel_grid(2, 3, dtype=DT)
    expected = torch.tensor([[0, 1, 2, 0, 1, 2], [0, 0, 0, 1, 1, 1], [1, 1, 1, 1, 1, 1]], dtype=DT)
    assert torch.equal(grid, expected)


def test_backproject_then_project_is_identity():
    gen = torch.Generator().manual_seed(0)
    n_batch, height, width = 2, 7, 9
    depth = 1 + 50 * torch.rand(n_batch, 1, height, width, generator=gen, dtype=DT)
    K = torch.stack([tensor(intrinsics(120, 110, 4.3, 3.1))[0], tensor(intrinsics(90, 95, 3.9, 2.7))[0]])
    points = backproject(depth, K)
    assert points.shape == (n_batch, 3, height, width)
    assert torch.allclose(points[:, 2:3], depth)
    pixels, z = project(points, K)
    expected = pixel_grid(height, width, dtype=DT)[:2].reshape(1, 2, height, width).expand(n_batch, -1, -1, -1)
    assert torch.allclose(pixels, expected, atol=1e-10)
    assert torch.allclose(z, depth)


def test_transform_points_applies_R_then_t():
    points = torch.tensor([1.0, 2.0, 3.0], dtype=DT).reshape(1, 3, 1, 1)
    T = tensor(pose_matrix(rotation(0, 0, np.pi / 2), (10.0, 0.0, 0.0)))
    out = transform_points(points, T).reshape(3)
    assert torch.allclose(out, torch.tensor([10.0 - 2.0, 1.0, 3.0], dtype=DT))


def test_bad_shapes_raise_naming_the_argument():
    depth = torch.ones(1, 1, 4, 5)
    with pytest.raises(ValueError, match="K"):
        backproject(depth, torch.eye(3)[None, :2])
    with pytest.raises(ValueError, match="depth"):
        inverse_warp(torch.ones(1, 3, 4, 5), torch.ones(1, 2, 4, 5), torch.eye(4)[None], torch.eye(3)[None])


# --------------------------------------------------------------------------- warping

@pytest.mark.parametrize("dtype,atol", [(torch.float64, 1e-8), (torch.float32, 5e-2)])
def test_identity_pose_reproduces_image(dtype, atol):
    gen = torch.Generator().manual_seed(1)
    n_batch, height, width = 2, 12, 16
    img = (255 * torch.rand(n_batch, 3, height, width, generator=gen)).to(dtype)
    depth = (0.5 + 80 * torch.rand(n_batch, 1, height, width, generator=gen)).to(dtype)
    K = tensor(intrinsics(200, 190, 7.2, 5.9), n_batch).to(dtype)
    warped, valid = inverse_warp(img, depth, torch.eye(4, dtype=dtype).expand(n_batch, 4, 4), K)
    assert valid.dtype == torch.bool and valid.shape == (n_batch, 1, height, width)
    assert valid[..., 1:-1, 1:-1].all()
    assert torch.allclose(warped[..., 1:-1, 1:-1], img[..., 1:-1, 1:-1], atol=atol, rtol=0)


def test_translation_of_fronto_parallel_plane_is_analytic_shift():
    height, width, z = 48, 96, 10.0
    K = intrinsics(123.0, 117.0, 47.3, 23.6)
    tx, ty = 0.5, 0.2
    shift_u, shift_v = K[0, 0] * tx / z, K[1, 1] * ty / z  # 6.15 px, 2.34 px
    u, v = grid_uv(height, width)
    near = image_tensor(texture(u, v))
    depth = torch.full((1, 1, height, width), z, dtype=DT)
    warped, valid = inverse_warp(near, depth, tensor(pose_matrix(t=(tx, ty, 0.0))), tensor(K))

    expected_valid = (u + shift_u <= width - 1) & (v + shift_v <= height - 1)
    assert torch.equal(valid[0, 0], torch.as_tensor(expected_valid))
    error = (warped[0, 0] - torch.as_tensor(texture(u + shift_u, v + shift_v)))[valid[0, 0]].abs()
    assert error.max() / texture_max_gradient() < 0.02  # pixel-equivalent error
    # A 0.1 px convention error would be clearly visible at this accuracy.
    off = (warped[0, 0] - torch.as_tensor(texture(u + shift_u + 0.1, v + shift_v)))[valid[0, 0]].abs()
    assert off.max() > 4 * error.max()


def test_rotation_only_matches_homography_and_ignores_depth():
    height, width = 40, 64
    K = intrinsics(80.0, 80.0, 31.7, 19.4)
    R = rotation(0.02, -0.05, 0.03)
    u, v = grid_uv(height, width)
    H = K @ R @ np.linalg.inv(K)
    p = H @ np.stack([u.ravel(), v.ravel(), np.ones(u.size)])
    u2, v2 = (p[0] / p[2]).reshape(height, width), (p[1] / p[2]).reshape(height, width)

    near = image_tensor(texture(u, v))
    T = tensor(pose_matrix(R))
    gen = torch.Generator().manual_seed(2)
    depth = 2 + 40 * torch.rand(1, 1, height, width, generator=gen, dtype=DT)
    warped, valid = inverse_warp(near, depth, T, tensor(K))
    warped_far, valid_far = inverse_warp(near, 10 * depth, T, tensor(K))

    expected_valid = (u2 >= 0) & (u2 <= width - 1) & (v2 >= 0) & (v2 <= height - 1)
    assert torch.equal(valid[0, 0], torch.as_tensor(expected_valid))
    assert valid.float().mean() > 0.5
    error = (warped[0, 0] - torch.as_tensor(texture(u2, v2)))[valid[0, 0]].abs()
    assert error.max() / texture_max_gradient() < 0.03
    assert torch.equal(valid, valid_far)
    assert torch.allclose(warped, warped_far, atol=1e-8)


def test_gradients_reach_depth_and_pose():
    height, width = 10, 14
    u, v = grid_uv(height, width)
    near = image_tensor(texture(u, v))
    depth = torch.full((1, 1, height, width), 7.0, dtype=DT, requires_grad=True)
    pose = tensor(pose_matrix(rotation(0.01, 0.02, 0.0), (0.33, 0.05, 0.1))).requires_grad_(True)
    warped, valid = inverse_warp(near, depth, pose, tensor(intrinsics(50, 50, 6.6, 4.4)))
    (warped * valid).sum().backward()
    assert torch.isfinite(depth.grad).all() and torch.isfinite(pose.grad).all()
    assert depth.grad[valid].abs().min() > 0
    assert pose.grad[0, :3, 3].abs().min() > 0

    def warp_of(d, T):
        return inverse_warp(near[..., :4, :5], d, T, tensor(intrinsics(5, 5, 2.1, 1.4)))[0]
    d0 = torch.full((1, 1, 4, 5), 7.0, dtype=DT, requires_grad=True)
    T0 = tensor(pose_matrix(t=(0.37, 0.21, 0.0))).requires_grad_(True)
    assert torch.autograd.gradcheck(warp_of, (d0, T0))


def test_valid_mask_excludes_out_of_image_missing_depth_and_behind_camera():
    height, width, z = 8, 20, 5.0
    K = intrinsics(40.0, 40.0, 9.5, 3.5)
    u, _ = grid_uv(height, width)
    near = image_tensor(texture(u, u))
    depth = torch.full((1, 1, height, width), z, dtype=DT)
    depth[0, 0, 2, 3] = 0.0
    warped, valid = inverse_warp(near, depth, tensor(pose_matrix(t=(1.3, 0.0, 0.0))), tensor(K))  # 10.4 px
    expected = torch.as_tensor(u + 40.0 * 1.3 / z <= width - 1)
    expected[2, 3] = False
    # Rows 0 and H - 1 project onto the image border up to rounding: compare the rows in between.
    assert torch.equal(valid[0, 0, 1:-1], expected[1:-1])
    assert torch.isfinite(warped).all()

    # Missing depth is invalid even where its (degenerate) point would project into the image.
    _, valid_forward = inverse_warp(near, depth, tensor(pose_matrix(t=(0.0, 0.0, 1.0))), tensor(K))
    assert not valid_forward[0, 0, 2, 3] and valid_forward[0, 0, 2, 4]

    behind, valid_behind = inverse_warp(near, depth, tensor(pose_matrix(t=(0.0, 0.0, -2 * z))), tensor(K))
    assert not valid_behind.any()
    assert torch.isfinite(behind).all()


# --------------------------------------------------------------------------- intrinsics bookkeeping

def test_pooled_intrinsics_rule_is_consistent_with_pooled_warps():
    """Warping pooled images with scale_intrinsics_pooled reproduces the pooled current image; the
    reference rule cx / s does not (the 2x magnification of this pose amplifies its offset)."""
    height, width, z = 192, 256, 10.0
    K = intrinsics(180.0, 180.0, 131.3, 90.7)
    T = pose_matrix(t=(0.3, -0.1, -5.0))
    u, v = grid_uv(height, width)
    u2, v2 = project_plane_numpy(K, T, z, height, width)
    slow = lambda a, b: 128 + 50 * np.sin(2 * np.pi * a / 96 + 0.3) + 40 * np.cos(2 * np.pi * b / 80 + 1.1)
    near, cur = image_tensor(slow(u, v)), image_tensor(slow(u2, v2))
    for s in (2, 4, 8):
        near_s, cur_s = F.avg_pool2d(near, s), F.avg_pool2d(cur, s)
        depth_s = torch.full_like(cur_s, z)
        interior = torch.zeros_like(cur_s, dtype=torch.bool)
        interior[..., 2:-2, 2:-2] = True
        errors = []
        for K_s in (scale_intrinsics_pooled(K, s), intrinsics(K[0, 0] / s, K[1, 1] / s, K[0, 2] / s, K[1, 2] / s)):
            warped, valid = inverse_warp(near_s, depth_s, tensor(T), tensor(K_s))
            errors.append((warped - cur_s)[valid & interior].abs())
        assert errors[0].numel() > 0.2 * cur_s.numel()
        assert errors[0].max() < 0.5 and errors[0].mean() < 0.2, s
        assert errors[1].mean() > 10 * errors[0].mean(), s


def test_pooled_intrinsics_values():
    K = intrinsics(100.0, 80.0, 50.0, 30.0)
    K4 = scale_intrinsics_pooled(K, 4)
    assert np.allclose(K4, intrinsics(25.0, 20.0, 50.5 / 4 - 0.5, 30.5 / 4 - 0.5))
    assert np.allclose(scale_intrinsics_pooled(K, 1), K)
    for bad in (0, 2.5, -2, True):
        with pytest.raises(ValueError, match="s must be"):
            scale_intrinsics_pooled(K, bad)


def test_resize_intrinsics_matches_cv2_resize():
    height, width = 30, 40
    K = intrinsics(60.0, 55.0, 18.3, 13.9)
    u, v = grid_uv(height, width)
    image = texture(u, v).astype(np.float32)
    gen = np.random.default_rng(3)
    points = np.stack([gen.uniform(-2, 2, 50), gen.uniform(-1, 1, 50), gen.uniform(6, 9, 50)])

    def sample(img, K_):
        p = K_ @ points
        pix = torch.as_tensor(np.stack([p[0] / p[2], p[1] / p[2]]), dtype=DT).reshape(1, 2, 1, -1)
        return sample_bilinear(image_tensor(img), pix).reshape(-1)

    for size in ((2 * width, 2 * height), (3 * width, 2 * height)):
        resized = cv2.resize(image, size, interpolation=cv2.INTER_LINEAR)
        K_r = resize_intrinsics(K, size[1] / height, size[0] / width)
        assert torch.allclose(sample(resized, K_r), sample(image, K), atol=0.3)
    # Same points seen at the wrong principal point would differ by far more.
    K_bad = resize_intrinsics(K, 2.0, 2.0)
    K_bad[0, 2] += 0.5
    assert (sample(cv2.resize(image, (2 * width, 2 * height)), K_bad) - sample(image, K)).abs().max() > 1.0


def test_crop_and_flip_intrinsics_match_cropped_and_flipped_images():
    height, width = 24, 32
    K = intrinsics(40.0, 38.0, 15.2, 11.8)
    gen = torch.Generator().manual_seed(4)
    image = 255 * torch.rand(1, 3, height, width, generator=gen, dtype=DT)
    top, left = 5, 3
    rng = np.random.default_rng(5)
    pix = np.stack([rng.uniform(left + 1, width - 2, 40), rng.uniform(top + 1, height - 2, 40), np.ones(40)])
    points = np.linalg.inv(K) @ pix * rng.uniform(4, 6, 40)  # all inside the cropped image

    def sample(img, K_, pts):
        p = K_ @ pts
        pix = torch.as_tensor(np.stack([p[0] / p[2], p[1] / p[2]]), dtype=DT).reshape(1, 2, 1, -1)
        return sample_bilinear(img, pix)

    cropped = image[..., top:, left:]
    K_c = crop_intrinsics(K, top, left)
    assert np.allclose(K_c, intrinsics(40.0, 38.0, 12.2, 6.8))
    assert torch.allclose(sample(cropped, K_c, points), sample(image, K, points), atol=1e-9)

    flipped = image.flip(-1)
    K_f = flip_intrinsics(K, width)
    assert np.allclose(K_f, intrinsics(40.0, 38.0, width - 1 - 15.2, 11.8))
    mirrored = points * np.array([[-1.0], [1.0], [1.0]])
    assert torch.allclose(sample(flipped, K_f, mirrored), sample(image, K, points), atol=1e-9)


def test_flip_pose_gives_flipped_warp():
    height, width = 20, 28
    gen = torch.Generator().manual_seed(6)
    K = intrinsics(30.0, 31.0, 11.3, 9.1)
    near = 255 * torch.rand(1, 3, height, width, generator=gen, dtype=DT)
    depth = 4 + 3 * torch.rand(1, 1, height, width, generator=gen, dtype=DT)
    T = pose_matrix(rotation(0.03, -0.04, 0.02), (0.2, -0.05, 0.3))
    warped, valid = inverse_warp(near, depth, tensor(T), tensor(K))
    warped_f, valid_f = inverse_warp(near.flip(-1), depth.flip(-1), tensor(flip_pose(T)),
                                     tensor(flip_intrinsics(K, width)))
    assert 0.3 < valid.float().mean() < 1.0
    assert torch.equal(valid_f, valid.flip(-1))
    mask = valid_f.expand_as(warped_f)
    assert torch.allclose(warped_f[mask], warped.flip(-1)[mask], atol=1e-8)
    F_ = np.diag([-1.0, 1, 1, 1])
    assert np.allclose(flip_pose(T), F_ @ T @ F_)


def test_bookkeeping_accepts_numpy_and_torch_single_and_batched_without_modifying_input():
    K = intrinsics(100.0, 90.0, 40.0, 30.0)
    T = pose_matrix(rotation(0.1, 0.2, 0.3), (1.0, 2.0, 3.0))
    calls = [
        (lambda k: scale_intrinsics_pooled(k, 2), K),
        (lambda k: resize_intrinsics(k, 0.5, 0.25), K),
        (lambda k: crop_intrinsics(k, 7, 3), K),
        (lambda k: flip_intrinsics(k, 81), K),
        (flip_pose, T),
        (invert_pose, T),
    ]
    for fn, matrix in calls:
        reference = fn(matrix)
        assert isinstance(reference, np.ndarray)
        for given in (matrix.copy(), np.stack([matrix, matrix]), torch.tensor(matrix),
                      torch.tensor(np.stack([matrix, matrix]), dtype=torch.float32)):
            before = given.copy() if isinstance(given, np.ndarray) else given.clone()
            out = fn(given)
            assert type(out) is type(given) and out.shape == given.shape
            assert out is not given
            assert (np.array_equal(given, before) if isinstance(given, np.ndarray) else torch.equal(given, before))
            out_np = out.numpy() if isinstance(out, torch.Tensor) else out
            assert np.allclose(out_np, np.broadcast_to(reference, out_np.shape), atol=1e-5)
    assert scale_intrinsics_pooled(K.astype(np.int64), 2).dtype == np.float64
    with pytest.raises(ValueError, match="K must be 3 x 3"):
        crop_intrinsics(np.eye(4), 1, 1)
    with pytest.raises(ValueError, match="T must be 4 x 4"):
        invert_pose(np.eye(3))


def test_invert_and_relative_pose():
    T = pose_matrix(rotation(0.3, -0.2, 0.1), (1.0, -2.0, 0.5))
    assert np.allclose(T @ invert_pose(T), np.eye(4))
    Tt = torch.tensor(np.stack([T, invert_pose(T)]), requires_grad=True)
    assert torch.allclose(invert_pose(Tt) @ Tt, torch.eye(4, dtype=DT).expand(2, 4, 4))
    invert_pose(Tt).sum().backward()
    assert torch.isfinite(Tt.grad).all()

    T_wc_cur = pose_matrix(rotation(0.0, 0.1, 0.0), (0.0, 0.0, 1.0))
    T_wc_near = pose_matrix(rotation(0.05, 0.0, 0.0), (0.5, 0.0, 3.0))
    X_cur = np.array([0.3, -0.2, 8.0, 1.0])
    X_world = T_wc_cur @ X_cur
    assert np.allclose(relative_pose(T_wc_cur, T_wc_near) @ X_cur, np.linalg.inv(T_wc_near) @ X_world)


def test_inside_image_bounds_are_outer_pixel_centres():
    pixels = torch.tensor([[0.0, -1e-6, 4.0, 4.0 + 1e-6], [0.0, 0.0, 2.0, 2.0]], dtype=DT).reshape(1, 2, 1, 4)
    assert inside_image(pixels, 3, 5).reshape(-1).tolist() == [True, False, True, False]


def test_translation_parallax_is_the_median_image_motion_of_the_points():
    from inverse_warp import translation_parallax_px
    K = np.array([[100.0, 0, 0], [0, 100.0, 0], [0, 0, 1]])
    depth = np.zeros((4, 60))
    depth[0, 0] = 10.0  # the principal point: x = y = 0
    depth[0, 50] = 10.0  # x = 5 m
    # lateral 1 m: f * t / z = 10 px at both points
    assert translation_parallax_px(depth, K, [1.0, 0, 0]) == pytest.approx(10.0)
    # towards the scene by 2 m: 0 px at the principal point, 100 * 5 / 8 - 50 = 12.5 px off it
    assert translation_parallax_px(depth, K, [0, 0, -2.0]) == pytest.approx(12.5 / 2)
    depth[0, 40] = 20.0  # x = 8 m: 100 * 8 / 18 - 40 = 4.44 px, the median of 0, 4.44, 12.5
    assert translation_parallax_px(depth, K, [0, 0, -2.0]) == pytest.approx(100 * 8 / 18 - 40)
    assert translation_parallax_px(depth, K, [0, 0, -15.0]) == float("inf")  # two of three carried behind the camera
    assert translation_parallax_px(np.zeros((3, 3)), K, [1.0, 0, 0]) == 0.0


def test_parallax_px_is_the_translations_share_of_the_motion_per_pixel():
    from inverse_warp import parallax_px
    K = torch.tensor([[[100.0, 0, 0], [0, 100.0, 0], [0, 0, 1]]], dtype=DT)
    depth = torch.zeros(1, 1, 1, 60, dtype=DT)
    depth[0, 0, 0, 0], depth[0, 0, 0, 50], depth[0, 0, 0, 40] = 10.0, 10.0, 20.0
    forward = torch.eye(4, dtype=DT)[None].clone()
    forward[0, 2, 3] = -2.0  # towards the scene by 2 m, as in the median test above
    motion = parallax_px(depth, forward, K)[0, 0, 0]
    assert motion[0].item() == pytest.approx(0.0, abs=1e-9)  # the principal point: on the epipole
    assert motion[50].item() == pytest.approx(12.5) and motion[40].item() == pytest.approx(100 * 8 / 18 - 40)
    # A rotation moves pixels whatever their depth: it adds no parallax, with or without a translation.
    turn = torch.tensor(rotation(0.0, 0.1, 0.0), dtype=DT)
    turned = forward.clone()
    turned[0, :3, :3] = turn
    rotation_only = torch.eye(4, dtype=DT)[None].clone()
    rotation_only[0, :3, :3] = turn
    at_points = parallax_px(depth, rotation_only, K)[depth > 0]
    assert at_points.abs().max().item() == pytest.approx(0.0, abs=1e-9)
    assert parallax_px(depth, rotation_only, K)[0, 0, 0, 1].item() == float("inf")  # no depth: no point
    lateral = torch.eye(4, dtype=DT)[None].clone()
    lateral[0, 0, 3] = 1.0
    assert parallax_px(depth, lateral, K)[0, 0, 0, 50].item() == pytest.approx(10.0)  # f t / z
    assert parallax_px(depth * 2, lateral, K)[0, 0, 0, 50].item() == pytest.approx(5.0)  # twice as far: half
    behind = forward.clone()
    behind[0, 2, 3] = -15.0  # carries the 10 m points behind the camera
    assert parallax_px(depth, behind, K)[0, 0, 0, 50].item() == float("inf")
    backwards = lateral.clone()
    backwards[0, 2, 3] = 0.5  # the camera's origin lands 0.5 m ahead of the nearby camera: still no point
    assert parallax_px(depth, backwards, K)[0, 0, 0, 1].item() == float("inf")
    X = np.array([8.0, 0.0, 20.0])  # the pixel u = 40 at 20 m
    RX = rotation(0.0, 0.1, 0.0) @ X
    moved, kept = RX + np.array([0.0, 0.0, -2.0]), RX
    expected = 100 * np.hypot(*(moved[:2] / moved[2] - kept[:2] / kept[2]))
    assert parallax_px(depth, turned, K)[0, 0, 0, 40].item() == pytest.approx(expected)


def test_the_closed_form_inverse_of_the_intrinsics_equals_linalg_inv(monkeypatch):
    """On an accelerator K^-1 is computed in closed form (no wait for the GPU); faked here with a tensor whose
    device type says cuda."""
    from inverse_warp import invert_intrinsics
    K = torch.tensor([[[721.5, 0.3, 609.6], [0.0, 718.9, 172.9], [0.0, 0.0, 1.0]],
                      [[360.0, 0.0, 161.5], [0.0, 350.0, 47.5], [0.0, 0.0, 1.0]]], dtype=torch.float64)
    expected = torch.linalg.inv(K)

    class FakeDevice:
        type = "cuda"

    monkeypatch.setattr(torch.Tensor, "device", property(lambda self: FakeDevice()))
    closed = invert_intrinsics(K)
    monkeypatch.undo()
    assert torch.allclose(closed, expected, rtol=1e-12, atol=1e-15)
    assert torch.equal(invert_intrinsics(K), expected)  # the CPU: linalg.inv itself
