"""criteria.py: masked depth losses, smoothness, photometric loss and the combined training loss."""
import math

import numpy as np
import pytest
import torch

from criteria import (TRAIN_MODES, DepthCompletionLoss, EdgeAwareSmoothnessLoss, MaskedBerHuLoss, MaskedL1Loss,
                      MaskedMSELoss, rows_above_lidar,
                      PhotometricLoss, SmoothnessLoss, photometric_error, remove_sparse_outliers)

DT = torch.float64
HEIGHT, WIDTH = 64, 128
PLANE_Z = 10.0
# fx * tx / z = 32 px: the true warp is a shift by a whole number of pooled pixels at every scale
# 2..32, so pooled images warp exactly and the photometric loss of the true depth is 0.
FX, TX = 320.0, 1.0


def texture(u, v, phase):
    return 128 + 50 * np.sin(2 * np.pi * u / 48 + phase) + 40 * np.cos(2 * np.pi * v / 40 + 2 * phase)


def rgb_image(u_shift=0.0, height=HEIGHT, width=WIDTH):
    """1 x 3 x H x W analytic texture sampled at (u + u_shift, v), 0..255."""
    v, u = np.mgrid[0:height, 0:width].astype(np.float64)
    return torch.as_tensor(np.stack([texture(u + u_shift, v, p) for p in (0.0, 1.0, 2.0)]))[None]


def translation(tx, n_batch=1):
    T = torch.eye(4, dtype=DT)
    T[0, 3] = tx
    return T.expand(n_batch, 4, 4).clone()


def plane_batch(n_batch=1, shift=FX * TX / PLANE_Z):
    """Two views of a textured fronto-parallel plane at PLANE_Z metres: the current view is the nearby
    image shifted by ``shift`` px, consistent with pose T_{cur->near} = translation(TX)."""
    K = torch.tensor([[FX, 0, 63.5], [0, FX, 31.5], [0, 0, 1]], dtype=DT)
    return {
        "rgb": rgb_image(shift).expand(n_batch, -1, -1, -1).clone(),
        "rgb_near": rgb_image().expand(n_batch, -1, -1, -1).clone(),
        "pose": translation(TX, n_batch),
        "K": K.expand(n_batch, 3, 3).clone(),
        "pose_valid": torch.ones(n_batch, dtype=torch.bool),
    }


def depth_map(value, n_batch=1, height=HEIGHT, width=WIDTH, requires_grad=False):
    return torch.full((n_batch, 1, height, width), value, dtype=DT, requires_grad=requires_grad)


def photo(loss, batch, pred, **kwargs):
    return loss(pred, batch["rgb"], batch["rgb_near"], batch["pose"], batch["K"], **kwargs)


# --------------------------------------------------------------------------- masked depth losses

def test_masked_losses_hand_computed():
    pred = torch.tensor([1.0, 2.0, 3.0, 4.0]).reshape(1, 1, 2, 2)
    target = torch.tensor([0.0, 1.0, 5.0, 4.0]).reshape(1, 1, 2, 2)  # differences 1, -2, 0 where valid
    assert MaskedMSELoss()(pred, target).item() == pytest.approx(5 / 3)
    assert MaskedL1Loss()(pred, target).item() == pytest.approx(1.0)
    # berHu, c = 1 m: |1| -> 1 (the L1 side at the threshold), |-2| -> (4 + 1) / 2, 0 -> 0
    assert MaskedBerHuLoss()(pred, target).item() == pytest.approx((1 + 2.5 + 0) / 3)
    assert MaskedBerHuLoss(threshold_m=4.0)(pred, target).item() == pytest.approx(1.0)  # all L1


def test_berhu_is_l1_below_and_quadratic_beyond_the_threshold():
    target = torch.full((1, 1, 1, 4), 10.0)
    pred = (target + torch.tensor([0.25, -0.5, 2.0, -6.0]).reshape(1, 1, 1, 4)).requires_grad_()
    MaskedBerHuLoss(threshold_m=0.5)(pred, target).backward()
    # gradient x 4 pixels: sign(x) inside, x / c outside
    assert (pred.grad.reshape(-1) * 4).tolist() == pytest.approx([1.0, -1.0, 4.0, -12.0])
    with pytest.raises(ValueError, match="threshold"):
        MaskedBerHuLoss(threshold_m=0.0)


@pytest.mark.parametrize("criterion", [MaskedMSELoss(), MaskedL1Loss(), MaskedBerHuLoss()])
def test_masked_losses_empty_mask_give_zero_with_finite_gradient(criterion):
    pred = torch.rand(2, 1, 3, 4, requires_grad=True)
    loss = criterion(pred, torch.zeros(2, 1, 3, 4))
    assert loss.item() == 0.0
    loss.backward()
    assert torch.isfinite(pred.grad).all() and (pred.grad == 0).all()


def test_masked_loss_gradient_only_on_valid_pixels_and_shape_check():
    pred = torch.zeros(1, 1, 1, 3, requires_grad=True)
    MaskedMSELoss()(pred, torch.tensor([[[[0.0, 2.0, 0.0]]]])).backward()
    assert pred.grad.reshape(-1).tolist() == [0.0, -4.0, 0.0]
    with pytest.raises(ValueError, match="same shape"):
        MaskedL1Loss()(torch.zeros(1, 1, 2, 2), torch.zeros(1, 1, 2, 3))


@pytest.mark.parametrize("criterion", [MaskedMSELoss(), MaskedL1Loss(), MaskedBerHuLoss()])
def test_masked_losses_ignore_a_non_finite_prediction_where_there_is_no_target(criterion):
    """An overflowing output off the GT pixels must not poison the step: a finite loss and a finite gradient."""
    pred = torch.tensor([[[[1.0, float("inf"), float("nan")]]]], requires_grad=True)
    loss = criterion(pred, torch.tensor([[[[2.0, 0.0, 0.0]]]]))
    loss.backward()
    assert torch.isfinite(loss) and torch.isfinite(pred.grad).all() and pred.grad[0, 0, 0, 1:].eq(0).all()


# --------------------------------------------------------------------------- smoothness

def test_second_order_smoothness_of_ramp_and_quadratic():
    v, u = torch.meshgrid(torch.arange(9, dtype=DT), torch.arange(11, dtype=DT), indexing="ij")
    ramp = (2 + 0.3 * u + 0.2 * v)[None, None]
    assert SmoothnessLoss()(ramp).item() == pytest.approx(0.0, abs=1e-12)
    a, b = 0.01, -0.02
    quadratic = (5 + a * u ** 2 + b * v ** 2)[None, None]
    assert SmoothnessLoss()(quadratic).item() == pytest.approx(2 * abs(a) + 2 * abs(b))


def test_edge_aware_smoothness():
    height, width = 12, 16
    edge_loss = EdgeAwareSmoothnessLoss()
    flat_image = torch.zeros(1, 3, height, width)
    assert edge_loss(torch.full((1, 1, height, width), 7.0), flat_image).item() == pytest.approx(0.0, abs=1e-7)
    depth = torch.full((1, 1, height, width), 5.0)
    depth[..., width // 2:] = 20.0
    edge_image = flat_image.clone()
    edge_image[..., width // 2:] = 255.0
    at_edge, no_edge = edge_loss(depth, edge_image), edge_loss(depth, flat_image)
    assert 0 < at_edge < 0.5 * no_edge
    # Normalised inverse depth: the same scene at another scale costs the same.
    assert edge_loss(3 * depth, edge_image).item() == pytest.approx(at_edge.item(), rel=1e-5)


# --------------------------------------------------------------------------- photometric loss

@pytest.mark.parametrize("use_ssim", [False, True])
def test_photometric_zero_for_true_depth_and_larger_for_wrong_depth(use_ssim):
    batch = plane_batch()
    loss = PhotometricLoss(use_ssim=use_ssim)
    true = depth_map(PLANE_Z, requires_grad=True)
    perfect = photo(loss, batch, true)
    assert perfect.item() == pytest.approx(0.0, abs=1e-6)
    wrong = photo(loss, batch, depth_map(12.0))
    assert wrong.item() > 5.0
    perfect.backward()
    assert torch.isfinite(true.grad).all()

    wrong_depth = depth_map(12.0, requires_grad=True)
    photo(loss, batch, wrong_depth).backward()
    assert torch.isfinite(wrong_depth.grad).all() and wrong_depth.grad.abs().sum() > 0


def test_photometric_float32_true_depth_is_small():
    batch = {k: v.float() if v.is_floating_point() else v for k, v in plane_batch().items()}
    loss = PhotometricLoss()
    assert photo(loss, batch, depth_map(PLANE_Z).float()).item() < 0.02 * photo(loss, batch, depth_map(12.0).float())


def test_photometric_hand_computed_constant_offset_per_scale_weights():
    """Identity pose and a near image = current + (3, -6, 9): every pixel's error is 18, so scales
    (2, 4) give 18 / 2 + 18 / 4; with SSIM on constant images the error is the closed form below."""
    n_batch, height, width = 2, 16, 24
    K = torch.tensor([[20.0, 0, 11.5], [0, 20.0, 7.5], [0, 0, 1]], dtype=DT).expand(n_batch, 3, 3)
    rgb = rgb_image(height=height, width=width).expand(n_batch, -1, -1, -1)
    offset = torch.tensor([3.0, -6.0, 9.0], dtype=DT).reshape(1, 3, 1, 1)
    identity = torch.eye(4, dtype=DT).expand(n_batch, 4, 4)
    depth = depth_map(4.0, n_batch, height, width)
    value = PhotometricLoss(scales=(2, 4))(depth, rgb, rgb + offset, identity, K)
    assert value.item() == pytest.approx(18 / 2 + 18 / 4, rel=1e-9)

    a = torch.tensor([40.0, 120.0, 200.0], dtype=DT).reshape(1, 3, 1, 1)
    b = a + offset
    const_a = a.expand(n_batch, 3, height, width)
    const_b = b.expand(n_batch, 3, height, width)
    x, y = a.reshape(-1) / 255, b.reshape(-1) / 255
    c1 = 0.01 ** 2
    ssim = (2 * x * y + c1) / (x ** 2 + y ** 2 + c1)
    expected = 765 * (0.85 * ((1 - ssim) / 2).mean() + 0.15 * (x - y).abs().mean())
    value = PhotometricLoss(scales=(2,), use_ssim=True)(depth, const_a, const_b, identity, K)
    assert value.item() == pytest.approx(expected.item() / 2, rel=1e-9)
    assert photometric_error(const_a, const_b, use_ssim=False)[0, 0, 0, 0].item() == pytest.approx(18.0)


def test_photometric_pose_valid_false_contributes_nothing():
    batch = plane_batch(n_batch=2)
    batch["rgb_near"][1] = torch.rand(3, HEIGHT, WIDTH, dtype=DT) * 255  # garbage for sample 1
    loss = PhotometricLoss()
    pred = depth_map(PLANE_Z, n_batch=2)
    assert photo(loss, batch, pred).item() > 5.0
    assert photo(loss, batch, pred, pose_valid=torch.tensor([True, False])).item() == pytest.approx(0.0, abs=1e-6)
    nothing = photo(loss, batch, depth_map(3.0, n_batch=2, requires_grad=True), pose_valid=[False, False])
    assert nothing.item() == 0.0
    nothing.backward()


def test_photometric_mask_is_respected_with_majority_rule():
    batch = plane_batch()
    batch["rgb"][..., :, :64] += 30.0  # the current image disagrees on its left half only
    loss = PhotometricLoss()
    pred = depth_map(PLANE_Z)
    left = torch.zeros(1, 1, HEIGHT, WIDTH, dtype=torch.bool)
    left[..., :64] = True
    assert photo(loss, batch, pred, mask=~left).item() == pytest.approx(0.0, abs=1e-6)
    everywhere = photo(loss, batch, pred).item()
    left_only = photo(loss, batch, pred, mask=left).item()
    assert left_only > everywhere > 0
    # One sub-pixel in four is not a majority: no pooled pixel counts; three in four are.
    quarter = left & (torch.arange(HEIGHT)[:, None] % 2 == 0) & (torch.arange(WIDTH) % 2 == 0)
    assert photo(loss, batch, pred, mask=quarter).item() == 0.0
    three_quarters = left & ~quarter
    assert photo(loss, batch, pred, mask=three_quarters).item() == pytest.approx(left_only, rel=1e-9)


def test_photometric_skips_scales_below_two_pixels():
    """16 x 16 images: scales 16 and 32 would pool to 1 x 1 and 0 x 0 pixels and are skipped."""
    size = 16
    K = torch.tensor([[20.0, 0, 7.5], [0, 20.0, 7.5], [0, 0, 1]], dtype=DT)[None]
    rgb = rgb_image(height=size, width=size)
    identity = torch.eye(4, dtype=DT)[None]
    pred = depth_map(5.0, height=size, width=size, requires_grad=True)
    all_scales = PhotometricLoss()(pred, rgb, rgb + 10.0, identity, K)
    assert all_scales.item() == pytest.approx(30 * (1 / 2 + 1 / 4 + 1 / 8))
    none_left = PhotometricLoss(scales=(16, 32))(pred, rgb, rgb + 10.0, identity, K)
    assert none_left.item() == 0.0
    none_left.backward()
    assert torch.isfinite(pred.grad).all()


def test_min_reprojection_picks_the_smaller_error_per_pixel():
    batch = plane_batch()
    good = batch["rgb_near"]
    garbage = 255 * torch.rand(good.shape, generator=torch.Generator().manual_seed(0), dtype=DT)
    near_top_good, near_bottom_good = good.clone(), good.clone()
    near_top_good[..., HEIGHT // 2:, :] = garbage[..., HEIGHT // 2:, :]
    near_bottom_good[..., :HEIGHT // 2, :] = garbage[..., :HEIGHT // 2, :]
    pred, K, pose = depth_map(PLANE_Z), batch["K"], batch["pose"]
    single_top = PhotometricLoss()(pred, batch["rgb"], near_top_good, pose, K)
    single_bottom = PhotometricLoss()(pred, batch["rgb"], near_bottom_good, pose, K)
    mean_two = PhotometricLoss()(pred, batch["rgb"], [near_top_good, near_bottom_good], [pose, pose], K)
    min_two = PhotometricLoss(min_reproj=True)(pred, batch["rgb"], [near_top_good, near_bottom_good],
                                                [pose, pose], K)
    assert single_top > 5 and single_bottom > 5 and mean_two > 5
    assert min_two.item() == pytest.approx(0.0, abs=1e-6)
    # A frame whose pose is invalid never wins the minimum.
    only_top = PhotometricLoss(min_reproj=True)(pred, batch["rgb"], [near_top_good, near_bottom_good],
                                                 [pose, pose], K, pose_valid=[None, torch.tensor([False])])
    assert only_top.item() == pytest.approx(single_top.item(), rel=1e-9)


def test_automask_drops_static_pixels_only():
    batch = plane_batch()
    static = batch["rgb_near"].clone()
    static[..., HEIGHT // 2:, :] = batch["rgb"][..., HEIGHT // 2:, :]  # bottom half moves with the camera
    pred = depth_map(PLANE_Z)
    args = (pred, batch["rgb"], static, batch["pose"], batch["K"])
    plain, masked = PhotometricLoss()(*args), PhotometricLoss(automask=True)(*args)
    assert plain.item() > 5.0
    assert masked.item() == pytest.approx(0.0, abs=1e-6)
    # Without static pixels auto-masking keeps (almost) everything: a slightly wrong depth costs
    # about the same, since warping still beats not warping.
    slightly_wrong = depth_map(PLANE_Z * 1.03)
    plain = photo(PhotometricLoss(), batch, slightly_wrong)
    masked = photo(PhotometricLoss(automask=True), batch, slightly_wrong)
    assert masked.item() == pytest.approx(plain.item(), rel=0.1)


def test_min_parallax_drops_frames_that_move_a_pixel_too_little():
    # TX = 1 m moves a plane at z metres by FX / z px at full resolution (FX / z / s at scale s):
    # 26.7 px at 12 m, 35.6 px at 9 m
    batch = plane_batch()
    far = depth_map(PLANE_Z * 1.2, requires_grad=True)
    plain = photo(PhotometricLoss(), batch, far)
    assert plain.item() > 1.0
    kept = photo(PhotometricLoss(min_parallax_px=26.0), batch, far)
    assert kept.item() == pytest.approx(plain.item(), rel=1e-12)  # at every scale
    dropped = photo(PhotometricLoss(min_parallax_px=27.0), batch, far)
    dropped.backward()
    assert dropped.item() == 0.0 and far.grad.abs().max().item() == 0.0
    # the predicted depth decides: with the same threshold a nearer (also wrong) depth is scored
    near = depth_map(PLANE_Z * 0.9)
    assert photo(PhotometricLoss(min_parallax_px=27.0), batch, near).item() == pytest.approx(
        photo(PhotometricLoss(), batch, near).item(), rel=1e-12)
    assert photo(PhotometricLoss(), batch, near).item() > 1.0
    with pytest.raises(ValueError, match="min_parallax_px"):
        PhotometricLoss(min_parallax_px=-1.0)


# --------------------------------------------------------------------------- sparse outliers

def test_remove_sparse_outliers_drops_see_through_points():
    d = torch.zeros(1, 1, 20, 30)
    d[..., 2:12:2, 2:12:2] = 5.0  # a near surface sampled every 2 px
    d[..., 6, 7] = 30.0  # seen through it
    d[..., 8, 9] = 6.0  # within the threshold of its neighbours
    d[..., 15, 25] = 30.0  # isolated far point, nothing nearer around it
    before = d.clone()
    clean = remove_sparse_outliers(d, kernel=7, threshold=1.5)
    assert torch.equal(d, before)
    assert clean[0, 0, 6, 7] == 0
    assert clean[0, 0, 8, 9] == 6.0 and clean[0, 0, 15, 25] == 30.0
    assert torch.equal(clean[..., 2:12:2, 2:12:2] > 0, torch.ones(1, 1, 5, 5, dtype=torch.bool))
    assert (clean > 0).sum() == (d > 0).sum() - 1
    with pytest.raises(ValueError, match="kernel"):
        remove_sparse_outliers(d, kernel=6)


# --------------------------------------------------------------------------- combined loss

def full_batch(n_batch=1):
    batch = plane_batch(n_batch)
    gen = torch.Generator().manual_seed(1)
    lidar = torch.rand(n_batch, 1, HEIGHT, WIDTH, generator=gen, dtype=DT) < 0.05
    dense = torch.rand(n_batch, 1, HEIGHT, WIDTH, generator=gen, dtype=DT) < 0.3
    batch["d"] = torch.where(lidar, 8.0, 0.0).to(DT)
    batch["gt"] = torch.where(dense, 11.0, 0.0).to(DT)
    return batch


def test_rows_above_lidar_per_sample():
    d = torch.zeros(3, 1, 6, 4)
    d[0, 0, 2, 1] = 5.0  # first point in row 2
    d[1, 0, 4, 3], d[1, 0, 5, 0] = 7.0, 3.0  # first in row 4
    above = rows_above_lidar(d)  # sample 2 has no point: every row
    assert above.shape == d.shape and above.dtype == torch.bool
    assert above[0, 0, :, 0].tolist() == [True, True, False, False, False, False]
    assert above[1, 0, :, 2].tolist() == [True] * 4 + [False] * 2
    assert above[2].all() and (above == above[:, :, :, :1]).all()  # whole rows


def test_photo_region_above_lidar_leaves_the_lidar_rows_to_the_sparse_term():
    batch = full_batch()
    batch["d"] = torch.zeros_like(batch["d"])
    batch["d"][:, :, HEIGHT // 2:, ::7] = 8.0  # LiDAR from the middle row down
    grads = {}
    for region in ("all", "above-lidar"):
        pred = depth_map(PLANE_Z * 1.2, requires_grad=True)
        loss = DepthCompletionLoss("sparse+photo", w_smooth=0.0, photo_scales=(2,), photo_region=region)
        loss._photometric(pred, batch, batch["d"]).backward()  # the photometric term alone
        grads[region] = pred.grad[0, 0]
    top, bottom = slice(0, HEIGHT // 2 - 2), slice(HEIGHT // 2 + 2, HEIGHT)
    assert grads["all"][bottom].abs().sum() > 0 and grads["above-lidar"][bottom].abs().sum() == 0
    assert grads["above-lidar"][top].abs().sum() > 0
    with pytest.raises(ValueError, match="photo_region"):
        DepthCompletionLoss("photo", photo_region="left")


def test_drop_loss_dropped_scores_the_hidden_points_and_masks_the_photometric_term_with_the_whole_scan():
    """--drop-loss dropped (batch["d_hidden"]): the depth loss sees only the hidden points, but the photometric
    mask, the band above the LiDAR and the outlier removal see the whole scan (they used to see the hidden
    points only: the kept LiDAR pixels got the photometric term, a see-through point could come back)."""
    batch = full_batch()
    d = torch.zeros_like(batch["d"])
    d[:, :, HEIGHT // 2:, ::3] = 8.0
    d[:, :, HEIGHT // 2 + 2, 4] = 30.0  # seen through the 8 m points around it
    batch["d"] = d
    hidden = torch.zeros_like(d, dtype=torch.bool)
    hidden[:, :, HEIGHT // 2 + 2, :] = True  # the row of the see-through point
    loss = DepthCompletionLoss("sparse+photo", w_smooth=0.0, photo_scales=(1,), sparse_outlier_removal=True,
                               photo_region="above-lidar")
    supervision = loss._supervision({**batch, "d_hidden": hidden})
    target = loss._depth_target(supervision, {**batch, "d_hidden": hidden})
    assert supervision[0, 0, HEIGHT // 2 + 2, 4] == 0 and target[0, 0, HEIGHT // 2 + 2, 4] == 0
    assert torch.equal(target > 0, hidden & (supervision > 0))
    pred = depth_map(PLANE_Z * 1.2, requires_grad=True)
    loss._photometric(pred, {**batch, "d_hidden": hidden}, supervision).backward()
    assert pred.grad[0, 0, HEIGHT // 2:].abs().sum() == 0  # the band ends where the whole scan begins
    assert pred.grad[0, 0, : HEIGHT // 2 - 2].abs().sum() > 0
    total, parts = loss(depth_map(PLANE_Z, requires_grad=True), {**batch, "d_hidden": hidden})
    parts = {key: value.item() for key, value in parts.items()}
    assert parts["depth"] > 0 and math.isfinite(total.item())


def test_automask_region_lidar_view_keeps_the_rows_above_the_lidar():
    """A static nearby frame (camera at rest): the auto-mask drops every pixel, except, with
    ``lidar-view``, the rows above the first LiDAR row, which keep their photometric gradient."""
    batch = full_batch()
    batch["rgb_near"] = batch["rgb"].clone()  # the unwarped frame explains every pixel
    batch["d"] = torch.zeros_like(batch["d"])
    batch["d"][:, :, HEIGHT // 2:, ::7] = 8.0  # LiDAR from the middle row down
    grads = {}
    for region in ("all", "lidar-view"):
        pred = depth_map(PLANE_Z * 1.2, requires_grad=True)
        loss = DepthCompletionLoss("sparse+photo", w_smooth=0.0, photo_scales=(2,), photo_automask=True,
                                   photo_automask_region=region)
        loss._photometric(pred, batch, batch["d"]).backward()
        grads[region] = pred.grad[0, 0]
    top, bottom = slice(0, HEIGHT // 2 - 2), slice(HEIGHT // 2 + 2, HEIGHT)
    assert grads["all"].abs().sum() == 0
    assert grads["lidar-view"][top].abs().sum() > 0 and grads["lidar-view"][bottom].abs().sum() == 0
    with pytest.raises(ValueError, match="photo_automask_region"):
        DepthCompletionLoss("photo", photo_automask=True, photo_automask_region="above")


def test_unknown_mode_and_options_raise():
    with pytest.raises(ValueError) as info:
        DepthCompletionLoss("semi")
    assert all(mode in str(info.value) for mode in TRAIN_MODES)
    with pytest.raises(ValueError, match="criterion"):
        DepthCompletionLoss("dense", criterion="huber")
    with pytest.raises(ValueError, match="smooth"):
        DepthCompletionLoss("photo", smooth="third")


@pytest.mark.parametrize("criterion,reference", [("l2", MaskedMSELoss()), ("l1", MaskedL1Loss()),
                                                 ("berhu", MaskedBerHuLoss())])
def test_depth_only_modes_use_their_target(criterion, reference):
    batch = full_batch()
    pred = depth_map(PLANE_Z, requires_grad=True)
    minimal = {"gt": batch["gt"]}  # no photometric keys needed
    total, parts = DepthCompletionLoss("dense", criterion)(pred, minimal)
    assert all(value.dim() == 0 and not value.requires_grad for value in parts.values())
    parts = {key: value.item() for key, value in parts.items()}
    assert parts["depth"] == pytest.approx(reference(pred, batch["gt"]).item()) and parts["depth"] > 0
    assert parts["photo"] == parts["smooth"] == 0 and parts["total"] == pytest.approx(parts["depth"])
    total.backward()
    _, parts = DepthCompletionLoss("sparse", criterion)(pred, {"d": batch["d"]})
    parts = {key: value.item() for key, value in parts.items()}
    assert parts["depth"] == pytest.approx(reference(pred, batch["d"]).item())
    assert parts["depth"] != pytest.approx(reference(pred, batch["gt"]).item())


def test_photo_mode_uses_photometric_over_all_pixels_and_smoothness():
    batch = full_batch()
    pred = depth_map(12.0) + 0.001 * torch.arange(WIDTH, dtype=DT) ** 2
    pred.requires_grad_(True)
    total, parts = DepthCompletionLoss("photo", w_photo=0.2, w_smooth=0.3)(pred, batch)
    parts = {key: value.item() for key, value in parts.items()}
    expected_photo = photo(PhotometricLoss(), batch, pred).item()
    expected_smooth = SmoothnessLoss()(pred).item()
    assert parts["depth"] == 0
    assert parts["photo"] == pytest.approx(expected_photo) and parts["photo"] > 0
    assert parts["smooth"] == pytest.approx(expected_smooth) and parts["smooth"] > 0
    assert total.item() == pytest.approx(0.2 * expected_photo + 0.3 * expected_smooth)
    total.backward()
    assert torch.isfinite(pred.grad).all()


@pytest.mark.parametrize("mode,key", [("sparse+photo", "d"), ("dense+photo", "gt")])
def test_mixed_modes_mask_photometric_to_pixels_without_depth(mode, key):
    batch = full_batch()
    pred = depth_map(12.0, requires_grad=True)
    total, parts = DepthCompletionLoss(mode)(pred, batch)
    parts = {name: value.item() for name, value in parts.items()}
    assert parts["depth"] == pytest.approx(MaskedMSELoss()(pred, batch[key]).item())
    masked = photo(PhotometricLoss(), batch, pred, mask=batch[key] <= 0).item()
    assert parts["photo"] == pytest.approx(masked)
    other = "gt" if key == "d" else "d"
    assert parts["photo"] != pytest.approx(photo(PhotometricLoss(), batch, pred, mask=batch[other] <= 0).item())
    assert parts["total"] == pytest.approx(parts["depth"] + 0.1 * parts["photo"] + 0.1 * parts["smooth"])
    total.backward()
    assert torch.isfinite(pred.grad).all()


def test_combined_pose_valid_false_and_missing_keys():
    batch = full_batch(n_batch=2)
    batch["pose_valid"] = torch.tensor([False, False])
    _, parts = DepthCompletionLoss("photo")(depth_map(12.0, n_batch=2), batch)
    assert parts["photo"] == 0.0
    del batch["rgb_near"]
    with pytest.raises(KeyError, match="rgb_near"):
        DepthCompletionLoss("sparse+photo")(depth_map(12.0, n_batch=2), batch)


def test_combined_switches_change_the_value_as_intended():
    batch = full_batch()
    pred = depth_map(12.0) + 0.5 * torch.rand(1, 1, HEIGHT, WIDTH, generator=torch.Generator().manual_seed(2),
                                              dtype=DT)
    _, base = DepthCompletionLoss("photo")(pred, batch)

    _, ssim = DepthCompletionLoss("photo", photo_ssim=True)(pred, batch)
    assert ssim["photo"] == pytest.approx(photo(PhotometricLoss(use_ssim=True), batch, pred).item())
    assert ssim["photo"] != pytest.approx(base["photo"]) and ssim["smooth"] == base["smooth"]

    _, edge = DepthCompletionLoss("photo", smooth="edge1")(pred, batch)
    assert edge["smooth"] == pytest.approx(EdgeAwareSmoothnessLoss()(pred, batch["rgb"]).item())
    assert edge["smooth"] != pytest.approx(base["smooth"]) and edge["photo"] == base["photo"]

    with pytest.raises(KeyError, match="rgb_near2"):
        DepthCompletionLoss("photo", photo_min_reproj=True)(pred, batch)
    batch["rgb_near2"] = 255 * torch.rand(batch["rgb"].shape, dtype=DT)  # a useless second frame
    batch["pose2"] = batch["pose"]
    _, minimum = DepthCompletionLoss("photo", photo_min_reproj=True)(pred, batch)
    assert minimum["photo"] < base["photo"]
    _, ignored = DepthCompletionLoss("photo")(pred, batch)  # the second frame is used only with min-reproj
    assert ignored["photo"] == base["photo"]

    _, automask = DepthCompletionLoss("photo", photo_automask=True)(depth_map(3.0), batch)
    _, no_automask = DepthCompletionLoss("photo")(depth_map(3.0), batch)
    assert automask["photo"] < no_automask["photo"]


def test_combined_sparse_outlier_removal():
    batch = full_batch()
    d = torch.zeros(1, 1, HEIGHT, WIDTH, dtype=DT)
    d[..., 10:20:2, 10:20:2] = PLANE_Z
    d[..., 14, 15] = 40.0  # parallax point behind the plane
    batch["d"] = d
    pred = depth_map(PLANE_Z)
    _, kept = DepthCompletionLoss("sparse")(pred, batch)
    _, removed = DepthCompletionLoss("sparse", sparse_outlier_removal=True)(pred, batch)
    assert kept["depth"] > 1.0
    assert removed["depth"] == 0.0
    assert torch.equal(batch["d"], d)
    _, photo_parts = DepthCompletionLoss("sparse+photo", sparse_outlier_removal=True)(pred, batch)
    assert photo_parts["depth"] == 0.0
