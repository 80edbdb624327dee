"""Training losses of self-supervised sparse-to-dense depth completion (Ma et al., ICRA 2019).

Conventions (docs/conventions.md): depth in metres (0 = no measurement), images float 0..255 RGB,
tensors ``N x C x H x W``, relative poses ``T_{cur->near}``, pixel-centre intrinsics. Every loss
returns a scalar tensor; an empty set of valid pixels gives ``0`` that still carries a (zero)
gradient, never NaN.

Photometric loss (``PhotometricLoss``), the paper's multi-scale term, for each pooling factor ``s``
in ``scales`` (default ``(2, 4, 8, 16, 32)``, as the reference implementation):

* the predicted depth, the current image, the nearby image(s) and the pixel mask are
  average-pooled by ``s`` (``F.avg_pool2d``, the remainder rows / columns are dropped) and the
  intrinsics become ``scale_intrinsics_pooled(K, s)``; scales whose pooled image would be smaller
  than 2 x 2 pixels are skipped;
* the nearby image is inverse-warped into the current frame with the pooled depth and the pose;
* the per-pixel error is the L1 difference **summed over the colour channels, in 0..255 units**
  (``photo_ssim``: see ``photometric_error``);
* a pooled pixel counts when the warp is valid (``inverse_warp``: depth > 0, in front of the
  nearby camera, inside the nearby image), its sample's pose is valid, and **more than half of its
  full-resolution sub-pixels are in the caller's mask** (``mask_threshold = 0.5``; the reference
  keeps a pooled pixel only when *all* its sub-pixels are in the mask: it truncates the pooled
  float mask with ``.byte()``, so 0.75 becomes 0);
* the scale's value is the mean error over the counted pixels of the whole batch, weighted by
  ``1 / s``, as in the paper and the reference code (which weights its pyramid, listed coarsest
  first, by ``2 ** (i - 5)``: 1/32 for s = 32 ... 1/2 for s = 2). A sample whose pose is not valid
  (PnP failed, or a static pair) counts no pixel; the reference warps the current image by the
  identity for it and keeps those pixels, with zero error, in the mean, which scales its
  photometric term down by the share of such samples in the batch.

The value is the sum over scales.
"""
from __future__ import annotations

from collections.abc import Mapping, Sequence

import torch
import torch.nn as nn
import torch.nn.functional as F

from inverse_warp import inverse_warp, parallax_px, scale_intrinsics_pooled

TRAIN_MODES = ("dense", "sparse", "photo", "sparse+photo", "dense+photo")
SMOOTHNESS_KINDS = ("second", "edge1")
AUTOMASK_REGIONS = ("all", "lidar-view")
# The SSIM error lives in [0, 1] (images / 255, channel mean); times 3 x 255 it spans the same
# range [0, 765] as the default error (channel sum of |difference| in 0..255 units).
SSIM_ERROR_SCALE = 3 * 255.0


def zero_with_grad(reference: torch.Tensor) -> torch.Tensor:
    """Scalar ``0`` attached to ``reference``'s graph (so ``backward`` works and gives zeros)."""
    return (reference * 0).sum()


def _check_same_shape(pred: torch.Tensor, target: torch.Tensor) -> None:
    if pred.shape != target.shape:
        raise ValueError(f"pred {tuple(pred.shape)} and target {tuple(target.shape)} must have the same shape")


def _masked_mean(values: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean of ``values`` over ``mask`` (same shape, bool); 0 with gradient when the mask is empty."""
    total = torch.where(mask, values, torch.zeros_like(values)).sum()
    return total / mask.sum().clamp(min=1)


def _masked_error(pred: torch.Tensor, target: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``(pred - target, target > 0)``, the difference zeroed off the mask *before* any square or abs:
    an infinite prediction where there is no target would otherwise give a finite loss with a NaN
    gradient (inf x 0 in the backward pass of the square)."""
    mask = (target > 0).detach()
    return torch.where(mask, pred - target, torch.zeros_like(pred)), mask


class MaskedMSELoss(nn.Module):
    """Mean of ``(pred - target)^2`` (metres^2) over the pixels where ``target > 0``."""

    def forward(self, pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        """pred, target: ``N x 1 x H x W`` metres. Returns a scalar."""
        _check_same_shape(pred, target)
        error, mask = _masked_error(pred, target)
        return _masked_mean(error ** 2, mask)


class MaskedL1Loss(nn.Module):
    """Mean of ``|pred - target|`` (metres) over the pixels where ``target > 0``."""

    def forward(self, pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        """pred, target: ``N x 1 x H x W`` metres. Returns a scalar."""
        _check_same_shape(pred, target)
        error, mask = _masked_error(pred, target)
        return _masked_mean(error.abs(), mask)


class MaskedBerHuLoss(nn.Module):
    """Mean of the reverse Huber (berHu, Laina et al. 2016) of ``pred - target`` over the pixels where
    ``target > 0``: ``|x|`` for ``|x| <= c``, ``(x^2 + c^2) / (2 c)`` beyond (metres; continuous at ``c``).

    L1 where the depth is nearly right (the many pixels a fill already gets, which set the MAE), L2
    for the errors beyond ``c`` (the few boundary pixels off by metres, which set the RMSE). ``c`` is
    fixed in metres here (Laina et al. use a fifth of the batch's largest error, which with a fill's
    occasional 50 m outliers would make almost everything L1).
    """

    def __init__(self, threshold_m: float = 1.0):
        super().__init__()
        if not threshold_m > 0:
            raise ValueError(f"berHu threshold must be > 0 metres, got {threshold_m}")
        self.threshold_m = float(threshold_m)

    def forward(self, pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        """pred, target: ``N x 1 x H x W`` metres. Returns a scalar."""
        _check_same_shape(pred, target)
        c = self.threshold_m
        error, mask = _masked_error(pred, target)
        error = error.abs()
        berhu = torch.where(error <= c, error, (error ** 2 + c * c) / (2 * c))
        return _masked_mean(berhu, mask)


class MaskedLogL1Loss(nn.Module):
    """Mean of ``|log pred - log target|`` over the pixels where ``target > 0`` (a relative error: a 10 %
    miss weighs the same at 5 m and at 80 m, so the far points seen through gaps, which a LiDAR target holds
    and the image does not show, do not outweigh the near field as they do in metres)."""

    def __init__(self, min_depth_m: float = 1e-3):
        super().__init__()
        self.min_depth_m = float(min_depth_m)

    def forward(self, pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        """pred, target: ``N x 1 x H x W`` metres (pred clamped to ``min_depth_m`` before the log). Returns a scalar."""
        _check_same_shape(pred, target)
        mask = (target > 0).detach()
        safe_target = torch.where(mask, target, torch.ones_like(target))
        error = torch.log(pred.clamp(min=self.min_depth_m)) - torch.log(safe_target)
        return _masked_mean(torch.where(mask, error, torch.zeros_like(error)).abs(), mask)


PHOTO_REGIONS = ("all", "above-lidar")


def rows_above_lidar(d: torch.Tensor) -> torch.Tensor:
    """``N x 1 x H x W`` bool: the rows above each sample's first row with a LiDAR point (``d > 0``, metres);
    every row for a sample without points. The band the LiDAR does not see, where only the photometric
    term can say anything about the depth."""
    has_point = (d > 0).any(dim=3, keepdim=True)  # N x 1 x H x 1
    height = d.shape[2]
    rows = torch.arange(height, device=d.device).view(1, 1, height, 1)
    first = torch.where(has_point, rows, torch.full_like(rows, height)).amin(dim=2, keepdim=True)  # N x 1 x 1 x 1
    return (rows < first).expand_as(d)


def _check_depth_map(name: str, depth: torch.Tensor, min_size: int) -> None:
    if depth.dim() != 4 or depth.shape[1] != 1:
        raise ValueError(f"{name} must be N x 1 x H x W, got {tuple(depth.shape)}")
    if depth.shape[2] < min_size or depth.shape[3] < min_size:
        raise ValueError(f"{name} must be at least {min_size} x {min_size} pixels, got {tuple(depth.shape)}")


class SmoothnessLoss(nn.Module):
    """The paper's second-order smoothness: mean over interior pixels of
    ``|2 d - d_left - d_right| + |2 d - d_up - d_down|`` (metres)."""

    def forward(self, depth: torch.Tensor) -> torch.Tensor:
        """depth: ``N x 1 x H x W`` metres, H, W >= 3. Returns a scalar."""
        _check_depth_map("depth", depth, 3)
        centre = depth[:, :, 1:-1, 1:-1]
        horizontal = 2 * centre - depth[:, :, 1:-1, :-2] - depth[:, :, 1:-1, 2:]
        vertical = 2 * centre - depth[:, :, :-2, 1:-1] - depth[:, :, 2:, 1:-1]
        return (horizontal.abs() + vertical.abs()).mean()


class EdgeAwareSmoothnessLoss(nn.Module):
    """First-order edge-aware smoothness (monodepth2 style) of the mean-normalised inverse depth.

    ``q = (1 / d) / mean(1 / d)`` per sample (dimensionless; ``d`` clamped to ``>= min_depth``
    metres first), and the loss is ``mean(|dq/du| exp(-|dI/du|)) + mean(|dq/dv| exp(-|dI/dv|))``
    with ``|dI|`` the channel mean of the image gradient on images scaled to 0..1.
    """

    def __init__(self, min_depth: float = 0.01):
        super().__init__()
        if min_depth <= 0:
            raise ValueError(f"min_depth must be > 0 metres, got {min_depth}")
        self.min_depth = min_depth

    def forward(self, depth: torch.Tensor, image: torch.Tensor) -> torch.Tensor:
        """depth: ``N x 1 x H x W`` metres; image: ``N x C x H x W`` 0..255. Returns a scalar."""
        _check_depth_map("depth", depth, 2)
        if image.dim() != 4 or image.shape[0] != depth.shape[0] or image.shape[2:] != depth.shape[2:]:
            raise ValueError(f"image {tuple(image.shape)} must be N x C x H x W matching depth {tuple(depth.shape)}")
        inv = 1.0 / depth.clamp(min=self.min_depth)
        q = inv / inv.mean(dim=(1, 2, 3), keepdim=True)
        img = image.to(depth.dtype) / 255.0
        weight_u = torch.exp(-(img[..., 1:] - img[..., :-1]).abs().mean(1, keepdim=True))
        weight_v = torch.exp(-(img[..., 1:, :] - img[..., :-1, :]).abs().mean(1, keepdim=True))
        grad_u = (q[..., 1:] - q[..., :-1]).abs()
        grad_v = (q[..., 1:, :] - q[..., :-1, :]).abs()
        return (grad_u * weight_u).mean() + (grad_v * weight_v).mean()


def ssim_dissimilarity(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """Per-pixel ``(1 - SSIM) / 2`` with 3 x 3 windows (reflection padding), per channel.

    Args:
        x, y: ``N x C x H x W`` images scaled to 0..1 (the SSIM constants assume it), H, W >= 2.
    Returns:
        ``N x C x H x W`` in [0, 1].
    """
    c1, c2 = 0.01 ** 2, 0.03 ** 2
    x, y = F.pad(x, (1, 1, 1, 1), mode="reflect"), F.pad(y, (1, 1, 1, 1), mode="reflect")
    pool = lambda t: F.avg_pool2d(t, 3, stride=1)
    mu_x, mu_y = pool(x), pool(y)
    var_x = pool(x * x) - mu_x ** 2
    var_y = pool(y * y) - mu_y ** 2
    cov = pool(x * y) - mu_x * mu_y
    ssim = ((2 * mu_x * mu_y + c1) * (2 * cov + c2)) / ((mu_x ** 2 + mu_y ** 2 + c1) * (var_x + var_y + c2))
    return ((1 - ssim) / 2).clamp(0, 1)


def photometric_error(target: torch.Tensor, recon: torch.Tensor, use_ssim: bool = False,
                      w_ssim: float = 0.85) -> torch.Tensor:
    """Per-pixel photometric error between two images.

    Args:
        target, recon: ``N x C x H x W`` images, 0..255.
        use_ssim: False: ``sum_c |target - recon|`` (0..255 units, range [0, 255 C]).
            True: ``SSIM_ERROR_SCALE * (w_ssim * mean_c (1 - SSIM) / 2 + (1 - w_ssim) * mean_c |diff| / 255)``,
            i.e. the monodepth2 / KBNet error on 0..1 images (range [0, 1]) rescaled to [0, 765]
            so that, for RGB, both errors span the same range.
    Returns:
        ``N x 1 x H x W``.
    """
    if not use_ssim:
        return (target - recon).abs().sum(dim=1, keepdim=True)
    x, y = target / 255.0, recon / 255.0
    error = (w_ssim * ssim_dissimilarity(x, y).mean(1, keepdim=True)
             + (1 - w_ssim) * (x - y).abs().mean(1, keepdim=True))
    return SSIM_ERROR_SCALE * error


def _as_list(value) -> list:
    if value is None:
        return []
    if isinstance(value, torch.Tensor):
        return [value]
    return list(value)


def _pose_valid_tensor(pose_valid, n_batch: int, device: torch.device) -> torch.Tensor:
    """``N x 1 x 1 x 1`` bool from None (all valid), a bool, a list or an ``N`` tensor."""
    if pose_valid is None:
        return torch.ones(n_batch, 1, 1, 1, dtype=torch.bool, device=device)
    flags = torch.as_tensor(pose_valid, device=device).reshape(-1).bool()
    if flags.numel() == 1:
        flags = flags.expand(n_batch)
    if flags.numel() != n_batch:
        raise ValueError(f"pose_valid must have one flag per sample ({n_batch}), got {flags.numel()}")
    return flags.reshape(n_batch, 1, 1, 1)


def _nearby_frames(rgb_near, pose, pose_valid) -> tuple[list, list, list]:
    """Lists (one entry per nearby frame) of images, poses and pose-valid flags (see ``PhotometricLoss``)."""
    several = not isinstance(rgb_near, torch.Tensor)
    nears, poses = _as_list(rgb_near), _as_list(pose)
    flags = [pose_valid] * len(nears) if pose_valid is None or not several else list(pose_valid)
    if not nears or len(poses) != len(nears) or len(flags) != len(nears):
        raise ValueError(f"rgb_near ({len(nears)}), pose ({len(poses)}) and pose_valid ({len(flags)}) "
                         "must describe the same, non-zero number of nearby frames")
    return nears, poses, flags


def _check_photometric_inputs(pred: torch.Tensor, rgb: torch.Tensor, nears: list, mask) -> None:
    _check_depth_map("pred", pred, 1)
    for name, image in [("rgb", rgb)] + [(f"rgb_near[{i}]", near) for i, near in enumerate(nears)]:
        if image.dim() != 4 or image.shape[0] != pred.shape[0] or image.shape[2:] != pred.shape[2:]:
            raise ValueError(f"{name} {tuple(image.shape)} must be N x C x H x W matching pred {tuple(pred.shape)}")
    if mask is not None and mask.shape != pred.shape:
        raise ValueError(f"mask {tuple(mask.shape)} must match pred {tuple(pred.shape)}")


def _pool(tensor: torch.Tensor, s: int, dtype: torch.dtype) -> torch.Tensor:
    """``N x C x H x W`` -> ``N x C x H//s x W//s`` average pooling (remainder dropped), as ``dtype``."""
    return F.avg_pool2d(tensor.to(dtype), s)


def _erode(mask: torch.Tensor) -> torch.Tensor:
    """``N x 1 x H x W`` bool: pixels whose whole 3 x 3 neighbourhood is in ``mask`` (outside the image counts as in)."""
    outside = F.max_pool2d((~mask).to(torch.float32), 3, stride=1, padding=1) > 0
    return mask & ~outside


class PhotometricLoss(nn.Module):
    """The paper's multi-scale photometric loss, with optional monodepth2-style extensions.

    See the module docstring for the per-scale recipe. Extensions (all off by default):

    * ``use_ssim``: per-pixel error ``0.85 (1 - SSIM) / 2 + 0.15 L1`` (``photometric_error``); as
      the 3 x 3 SSIM window reads the neighbours, a pixel counts only if its whole 3 x 3
      neighbourhood warps validly.
    * several nearby frames: with ``min_reproj`` the per-pixel error is the minimum over the frames
      whose warp is valid there (monodepth2's minimum reprojection); without it, the mean over them.
    * ``automask``: a pixel is dropped when the error of the **unwarped** nearby image(s) (minimum
      over the frames with a valid pose) is lower than the warped error, i.e. pixels that look static
      relative to the camera (objects moving with it, a camera at rest) -- monodepth2's auto-masking,
      except that masked pixels are excluded from the mean instead of kept at their identity error.
      ``forward(automask_exempt=...)`` names pixels the auto-mask never drops (``DepthCompletionLoss``
      with ``photo_automask_region="lidar-view"``: the rows above the LiDAR, whose fill starts too near;
      there the unwarped frame always wins at first, so the auto-mask would keep the depth where it is).
    * ``min_parallax_px``: a nearby frame counts at a pixel only where its translation moves that pixel
      (at the predicted depth, ``inverse_warp.parallax_px``) by at least this many full-resolution
      pixels (``min_parallax_px / s`` at scale ``s``). Where it moves less, the comparison hardly
      depends on the depth (a 10 % depth error moves the warp by a tenth of the parallax), so the
      pose's error rather than the depth sets where its minimum lies (the far field and the
      pixels near the focus of expansion of a slow forward drive).
    """

    def __init__(self, scales: Sequence[int] = (2, 4, 8, 16, 32), use_ssim: bool = False,
                 min_reproj: bool = False, automask: bool = False, mask_threshold: float = 0.5,
                 min_parallax_px: float = 0.0):
        super().__init__()
        scales = tuple(scales)
        if not scales or any(isinstance(s, bool) or not isinstance(s, int) or s < 1 for s in scales):
            raise ValueError(f"scales must be a non-empty sequence of integers >= 1, got {scales!r}")
        if not 0 <= mask_threshold < 1:
            raise ValueError(f"mask_threshold must be in [0, 1), got {mask_threshold}")
        if not min_parallax_px >= 0:
            raise ValueError(f"min_parallax_px must be >= 0 pixels, got {min_parallax_px}")
        self.scales = scales
        self.min_parallax_px = float(min_parallax_px)
        self.use_ssim = use_ssim
        self.min_reproj = min_reproj
        self.automask = automask
        self.mask_threshold = mask_threshold

    def forward(self, pred: torch.Tensor, rgb: torch.Tensor, rgb_near, pose, K: torch.Tensor,
                mask: torch.Tensor | None = None, pose_valid=None,
                automask_exempt: torch.Tensor | None = None) -> torch.Tensor:
        """Photometric loss of the predicted depth.

        Args:
            pred: ``N x 1 x H x W`` predicted depth of the current frame, metres.
            rgb: ``N x 3 x H x W`` current image, 0..255.
            rgb_near: ``N x 3 x H x W`` nearby image, or a list of them (several nearby frames).
            pose: ``N x 4 x 4`` ``T_{cur->near}``, or a list matching ``rgb_near``.
            K: ``N x 3 x 3`` intrinsics of the full-resolution images.
            mask: optional ``N x 1 x H x W`` (bool or 0/1): pixels the loss may use (e.g. pixels
                without LiDAR); None = every pixel.
            pose_valid: optional ``N`` bools; when ``rgb_near`` is a list, a list of them (entries may
                be None = all valid) matching it. Samples whose pose is not valid contribute nothing.
            automask_exempt: optional ``N x 1 x H x W`` bool, pixels the auto-mask never drops (a pooled
                pixel is exempt when more than half of its sub-pixels are); ignored without ``automask``.
        Returns:
            scalar, the sum over scales of ``mean error / s``.
        """
        nears, poses, flags = _nearby_frames(rgb_near, pose, pose_valid)
        _check_photometric_inputs(pred, rgb, nears, mask)
        n_batch, _, height, width = pred.shape
        dtype = pred.dtype
        flags = [_pose_valid_tensor(f, n_batch, pred.device) for f in flags]
        total = zero_with_grad(pred)
        for s in self.scales:
            if height // s < 2 or width // s < 2:
                continue
            counted = torch.ones_like(_pool(pred, s, dtype), dtype=torch.bool)
            if mask is not None:
                counted = _pool(mask, s, dtype) > self.mask_threshold
            exempt = None
            if self.automask and automask_exempt is not None:
                exempt = _pool(automask_exempt, s, dtype) > self.mask_threshold
            K_s = torch.as_tensor(scale_intrinsics_pooled(K, s), dtype=dtype)
            error, valid = self._scale_error(_pool(pred, s, dtype), _pool(rgb, s, dtype),
                                             [_pool(n, s, dtype) for n in nears], [p.to(dtype) for p in poses],
                                             flags, K_s, exempt, self.min_parallax_px / s)
            total = total + _masked_mean(error, valid & counted) / s
        return total

    def _scale_error(self, pred, rgb, nears, poses, flags, K, exempt=None, min_parallax=0.0):
        """Per-pixel error ``N x 1 x h x w`` and its validity (bool) at one scale; ``exempt``: ``N x 1 x h x w``
        bool pixels the auto-mask keeps, or None; ``min_parallax``: pixels of this scale."""
        errors, valids, identity = [], [], []
        for near, T, flag in zip(nears, poses, flags):
            warped, valid = inverse_warp(near, pred, T, K)
            if self.use_ssim:
                valid = _erode(valid)
            if min_parallax > 0:
                valid = valid & (parallax_px(pred, T, K) >= min_parallax)
            errors.append(photometric_error(rgb, warped, self.use_ssim))
            valids.append(valid & flag)
            if self.automask:
                identity.append(photometric_error(rgb, near, self.use_ssim).detach())
        errors, valids = torch.stack(errors), torch.stack(valids)  # F x N x 1 x h x w
        any_valid = valids.any(dim=0)
        if self.min_reproj:
            # Invalid frames get a finite value above every error, so they never win the minimum.
            ceiling = errors.detach().max() + 1
            error = torch.where(valids, errors, ceiling).min(dim=0).values
        else:
            weights = valids.to(errors.dtype)
            error = (errors * weights).sum(0) / weights.sum(0).clamp(min=1)
        if self.automask:
            flags_ = torch.stack([f.expand_as(any_valid) for f in flags])
            identity = torch.stack(identity)
            ceiling = identity.max() + error.detach().max() + 1
            best_identity = torch.where(flags_, identity, ceiling).min(dim=0).values
            static = best_identity < error.detach()
            if exempt is not None:
                static = static & ~exempt
            any_valid = any_valid & ~static
        return error, any_valid


def remove_sparse_outliers(d: torch.Tensor, kernel: int = 7, threshold: float = 1.5) -> torch.Tensor:
    """Drop sparse depth points seen through foreground objects (LiDAR-camera parallax).

    A point is an outlier when it is more than ``threshold`` metres farther than the nearest valid
    point in the ``kernel x kernel`` window around it (KBNet's rule); outliers become 0.

    Args:
        d: ``N x 1 x H x W`` sparse depth, metres, 0 = none.
        kernel: odd window size in pixels.
        threshold: metres.
    Returns:
        new ``N x 1 x H x W`` tensor (the input is not modified); no gradient flows through the test.
    """
    if d.dim() != 4 or d.shape[1] != 1:
        raise ValueError(f"d must be N x 1 x H x W, got {tuple(d.shape)}")
    if isinstance(kernel, bool) or not isinstance(kernel, int) or kernel < 1 or kernel % 2 == 0:
        raise ValueError(f"kernel must be an odd integer >= 1, got {kernel!r}")
    if threshold < 0:
        raise ValueError(f"threshold must be >= 0 metres, got {threshold}")
    valid = d > 0
    filled = torch.where(valid, d, torch.full_like(d, float("inf")))
    # max_pool2d pads with -inf, i.e. +inf for this minimum: the padding never wins.
    window_min = -F.max_pool2d(-filled, kernel, stride=1, padding=kernel // 2)
    outlier = valid & (d > window_min + threshold)
    return torch.where(outlier, torch.zeros_like(d), d)


def _require(batch: Mapping, key: str, mode: str):
    if key not in batch:
        raise KeyError(f"train mode {mode!r} needs batch[{key!r}] (batch has {sorted(batch)})")
    return batch[key]


class DepthCompletionLoss(nn.Module):
    """The combined training loss: ``depth + w_photo * photo + w_smooth * smooth``.

    Train modes:

    * ``dense``: masked L2 / L1 of ``pred`` vs ``batch["gt"]``.
    * ``sparse``: the same vs ``batch["d"]``.
    * ``photo``: photometric (every pixel) + smoothness.
    * ``sparse+photo``: depth loss vs ``batch["d"]`` + photometric on pixels without LiDAR + smoothness.
    * ``dense+photo``: depth loss vs ``batch["gt"]`` + photometric on pixels without GT + smoothness.

    Photometric modes need ``rgb``, ``rgb_near``, ``pose``, ``K`` (and use ``pose_valid`` if present);
    with ``photo_min_reproj`` also ``rgb_near2``, ``pose2`` (and ``pose_valid2`` if present).
    Switches beyond the paper (off by default): ``photo_ssim``, ``photo_min_reproj``,
    ``photo_automask`` (see ``PhotometricLoss``; ``photo_automask_region="lidar-view"`` applies it only from
    each sample's first LiDAR row down), ``photo_min_parallax`` (``PhotometricLoss.min_parallax_px``),
    ``smooth="edge1"`` (``EdgeAwareSmoothnessLoss``, uses ``batch["rgb"]``) instead of the paper's
    ``"second"``, and ``sparse_outlier_removal``
    (``remove_sparse_outliers`` applied to ``batch["d"]`` before the depth loss; the removed points
    then also count as "without LiDAR" for the photometric mask). A term whose weight is 0 is not
    computed.
    """

    def __init__(self, train_mode: str, criterion: str = "l2", w_photo: float = 0.1, w_smooth: float = 0.1,
                 photo_scales: Sequence[int] = (2, 4, 8, 16, 32), *, photo_ssim: bool = False,
                 photo_min_reproj: bool = False, photo_automask: bool = False, smooth: str = "second",
                 sparse_outlier_removal: bool = False, outlier_kernel: int = 7, outlier_threshold: float = 1.5,
                 photo_mask_threshold: float = 0.5, photo_region: str = "all", photo_automask_region: str = "all",
                 photo_min_parallax: float = 0.0):
        super().__init__()
        if train_mode not in TRAIN_MODES:
            raise ValueError(f"unknown train_mode {train_mode!r}; valid modes: {', '.join(TRAIN_MODES)}")
        criteria = {"l2": MaskedMSELoss, "l1": MaskedL1Loss, "berhu": MaskedBerHuLoss, "l1log": MaskedLogL1Loss}
        if criterion not in criteria:
            raise ValueError(f"unknown criterion {criterion!r}; valid: {', '.join(criteria)}")
        if smooth not in SMOOTHNESS_KINDS:
            raise ValueError(f"unknown smooth {smooth!r}; valid: {', '.join(SMOOTHNESS_KINDS)}")
        if photo_region not in PHOTO_REGIONS:
            raise ValueError(f"unknown photo_region {photo_region!r}; valid: {', '.join(PHOTO_REGIONS)}")
        if photo_automask_region not in AUTOMASK_REGIONS:
            raise ValueError(f"unknown photo_automask_region {photo_automask_region!r}; valid: "
                             f"{', '.join(AUTOMASK_REGIONS)}")
        if w_photo < 0 or w_smooth < 0:
            raise ValueError(f"loss weights must be >= 0, got w_photo={w_photo}, w_smooth={w_smooth}")
        self.train_mode = train_mode
        self.w_photo, self.w_smooth = w_photo, w_smooth
        self.depth_criterion = criteria[criterion]()
        self.photometric = PhotometricLoss(photo_scales, use_ssim=photo_ssim, min_reproj=photo_min_reproj,
                                           automask=photo_automask, mask_threshold=photo_mask_threshold,
                                           min_parallax_px=photo_min_parallax)
        self.photo_region = photo_region
        self.photo_automask_region = photo_automask_region
        self.smooth_kind = smooth
        self.smoothness = SmoothnessLoss() if smooth == "second" else EdgeAwareSmoothnessLoss()
        self.sparse_outlier_removal = sparse_outlier_removal
        self.outlier_kernel, self.outlier_threshold = outlier_kernel, outlier_threshold
        if sparse_outlier_removal:  # validate the settings now rather than at the first batch
            remove_sparse_outliers(torch.zeros(1, 1, 1, 1), outlier_kernel, outlier_threshold)

    def _supervision(self, batch: Mapping) -> torch.Tensor | None:
        """The depth this mode is supervised with (``N x 1 x H x W`` metres, 0 = none), or None for ``photo``:
        the GT, or the whole LiDAR scan (see-through points removed with ``sparse_outlier_removal``). The
        photometric term skips its pixels."""
        mode = self.train_mode
        if mode in ("dense", "dense+photo"):
            return _require(batch, "gt", mode)
        if mode in ("sparse", "sparse+photo"):
            d = _require(batch, "d", mode)
            if self.sparse_outlier_removal:
                d = remove_sparse_outliers(d, self.outlier_kernel, self.outlier_threshold)
            return d
        return None

    @staticmethod
    def _depth_target(supervision: torch.Tensor | None, batch: Mapping) -> torch.Tensor | None:
        """The depth the depth loss scores: ``supervision``, or with ``batch["d_hidden"]`` (``N x 1 x H x W``
        bool, --drop-loss dropped) only its points hidden from the network's input."""
        hidden = batch.get("d_hidden")
        if supervision is None or hidden is None:
            return supervision
        return torch.where(hidden, supervision, torch.zeros_like(supervision))

    def _photometric(self, pred: torch.Tensor, batch: Mapping, supervision: torch.Tensor | None) -> torch.Tensor:
        mode = self.train_mode
        nears = [_require(batch, "rgb_near", mode)]
        poses = [_require(batch, "pose", mode)]
        flags = [batch.get("pose_valid")]
        if self.photometric.min_reproj:
            nears.append(_require(batch, "rgb_near2", mode + " with photo_min_reproj"))
            poses.append(_require(batch, "pose2", mode + " with photo_min_reproj"))
            flags.append(batch.get("pose_valid2"))
        mask = None if supervision is None else (supervision <= 0)
        region_above = self.photo_region == "above-lidar"
        exempt_above = self.photometric.automask and self.photo_automask_region == "lidar-view"
        above = None
        if region_above or exempt_above:  # one band for both switches
            above = rows_above_lidar(_require(batch, "d", mode + " with photo_region above-lidar or "
                                              "photo_automask_region lidar-view"))
        if region_above:
            mask = above if mask is None else mask & above
        exempt = above if exempt_above else None
        return self.photometric(pred, _require(batch, "rgb", mode), nears, poses, _require(batch, "K", mode),
                                mask=mask, pose_valid=flags, automask_exempt=exempt)

    def forward(self, pred: torch.Tensor, batch: Mapping) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """pred: ``N x 1 x H x W`` predicted depth, metres; batch: the loader's dict (docs/conventions.md).

        Returns:
            (total scalar tensor, {"depth", "photo", "smooth", "total"} as detached 0-dim tensors; unused terms are 0).
        """
        zero = zero_with_grad(pred)
        supervision = self._supervision(batch)
        target = self._depth_target(supervision, batch)
        depth_loss = self.depth_criterion(pred, target) if target is not None else zero
        photo = smooth = zero
        if "photo" in self.train_mode:
            if self.w_photo > 0:
                photo = self._photometric(pred, batch, supervision)
            if self.w_smooth > 0:
                smooth = (self.smoothness(pred) if self.smooth_kind == "second"
                          else self.smoothness(pred, _require(batch, "rgb", self.train_mode)))
        total = depth_loss + self.w_photo * photo + self.w_smooth * smooth
        # 0-dim tensors on the loss's device, not floats: reading them (.item()) is a host synchronisation on a
        # GPU, so the trainer accumulates them there and reads them at logging steps and at the epoch's end.
        parts = {"depth": depth_loss.detach(), "photo": photo.detach(), "smooth": smooth.detach(),
                 "total": total.detach()}
        return total, parts
