"""Depth targets from a rectified stereo pair and the LiDAR: at each pixel, the candidate depth of the select
head (``scaffold.local_candidates``: the fill, the farthest and nearest LiDAR depths of 5 / 9 / 15 px
windows) under which the other camera's image warps best onto this one.

Why: on real frames about 90 % of IP-Basic's squared error sits at object boundaries, where the fill
spreads the nearer surface between the scan lines, and the right depth there is almost always one of
those candidates. A single frame cannot tell which; the other camera of the same instant can, with a
known pose (the calibration's baseline, 0.54 m on KITTI: no PnP, no moving-object or static-pair
problem of a temporal pair). The photometric error (SSIM + L1, ``criteria.photometric_error``) is
averaged over a ``window`` x ``window`` patch before the candidates are compared: one pixel's error is
too noisy to decide by (on the real KITTI frame with GT, deciding per pixel made the depth 7-24 % worse
in RMSE than IP-Basic, a 9 x 9 patch 25-32 % better; on the synthetic world the picks do not help at
all: docs/self_made_targets.md).

Conventions: tensors ``N x C x H x W``; depth in metres, 0 = none; images 0..255; ``K`` the 3 x 3
pixel-centre intrinsics shared by both rectified cameras; ``T_cur_to_other`` the 4 x 4 rigid transform
of current-camera points into the other camera (for KITTI's rectified cameras a pure translation along
x: ``stereo_pose``).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from criteria import photometric_error, remove_sparse_outliers
from inverse_warp import backproject, inverse_warp, project, transform_points
from scaffold import local_candidates, scaffold_fill

MOVED_FRACTION = 0.1  # a target "moves the fill" when it is more than this fraction away from it


def stereo_pose(P_cur: np.ndarray, P_other: np.ndarray) -> np.ndarray:
    """4 x 4 ``T_cur->other`` of two rectified cameras from their 3 x 4 projection matrices
    ``P_rect_0X = K [I | t_X]`` (KITTI's ``calib_cam_to_cam.txt``): ``X_other = X_cur + t_other - t_cur``."""
    P_cur, P_other = np.asarray(P_cur, dtype=np.float64), np.asarray(P_other, dtype=np.float64)
    if not np.allclose(P_cur[:, :3], P_other[:, :3], rtol=1e-4, atol=1e-3):
        raise ValueError("the two cameras do not share K [I | t] (not a rectified pair)")
    T = np.eye(4)
    T[:3, 3] = np.linalg.solve(P_other[:, :3], P_other[:, 3]) - np.linalg.solve(P_cur[:, :3], P_cur[:, 3])
    return T


@dataclass(frozen=True)
class StereoSettings:
    """window: px, the patch the photometric error is averaged over; spread: a pixel's candidates must
    span more than this ratio (farthest / nearest) for the stereo pick to replace the fill (below it
    they agree and the fill is the target); margin: the picked candidate's patch error must be below
    ``1 - margin`` times the fill's (else no target there: the images do not tell them apart);
    lr_tolerance: with both cameras' targets (``stereo_pair_targets``), a pick that moves the fill by more
    than 10 % must land in the other camera on a target depth within this relative tolerance of its own
    (the left-right check of stereo matching: a pixel the other camera cannot see has no true match, and
    its pick is noise; 0 = no check)."""
    window: int = 9
    spread: float = 1.1
    margin: float = 0.1
    lr_tolerance: float = 0.1

    def __post_init__(self):
        if self.window < 1 or self.window % 2 == 0:
            raise ValueError(f"window must be an odd number of pixels >= 1, got {self.window}")
        if not self.spread >= 1.0:
            raise ValueError(f"spread must be >= 1, got {self.spread}")
        if not 0.0 <= self.margin < 1.0:
            raise ValueError(f"margin must be in [0, 1), got {self.margin}")
        if not 0.0 <= self.lr_tolerance < 1.0:
            raise ValueError(f"lr_tolerance must be in [0, 1) (0 = no left-right check), got {self.lr_tolerance}")


@torch.no_grad()
def stereo_targets(rgb: torch.Tensor, rgb_other: torch.Tensor, sparse: torch.Tensor, K: torch.Tensor,
                   T_cur_to_other: torch.Tensor, settings: StereoSettings = StereoSettings(),
                   scaffold: str = "ipbasic") -> tuple[torch.Tensor, dict[str, float]]:
    """Dense depth targets of the current camera.

    Args:
        rgb, rgb_other: ``N x 3 x H x W`` the current and the other camera's image, 0..255.
        sparse: ``N x 1 x H x W`` the current camera's LiDAR depth, metres (0 = none).
        K: ``N x 3 x 3`` (or 3 x 3) intrinsics; T_cur_to_other: ``N x 4 x 4`` (or 4 x 4).
    Returns:
        (target ``N x 1 x H x W`` metres, 0 where none; counts): the LiDAR's points without those it sees
        through a nearer surface (``remove_sparse_outliers``); elsewhere the stereo pick where the
        candidates disagree and the images decide, the fill where they agree; no target where the warp
        of any candidate leaves the other image (or where the images cannot decide between disagreeing
        candidates). Counts: shares of the pixels with each kind of target: "lidar", "picked" (a candidate
        other than the fill), "kept_fill" (the fill: the candidates agree, or the fill matched best),
        "none"; and "changed" (a target more than 10 % away from the fill, LiDAR points aside).
    """
    target, fill, _, has_lidar = _view_targets(rgb, rgb_other, sparse, K, T_cur_to_other, settings, scaffold)
    return target, _shares(target, fill, has_lidar)


def _view_targets(rgb, rgb_other, sparse, K, T_cur_to_other, settings, scaffold):
    """(target, fill, picked-pixel mask, LiDAR-target mask) of ``stereo_targets``, each ``N x 1 x H x W``."""
    n_batch = rgb.shape[0]
    K = torch.as_tensor(K, dtype=torch.float32, device=rgb.device).expand(n_batch, 3, 3)
    T = torch.as_tensor(T_cur_to_other, dtype=torch.float32, device=rgb.device).expand(n_batch, 4, 4)
    rgb, rgb_other, sparse = rgb.float(), rgb_other.float(), sparse.float()
    fill = scaffold_fill(sparse, scaffold)
    candidates = local_candidates(sparse, fill)  # N x 7 x H x W, candidate 0 = the fill
    errors, valid = [], torch.ones_like(sparse, dtype=torch.bool)
    for k in range(candidates.shape[1]):
        warped, inside = inverse_warp(rgb_other, candidates[:, k:k + 1], T, K)
        errors.append(photometric_error(rgb, warped, use_ssim=True))
        valid &= inside
    errors = torch.cat(errors, dim=1)
    w = settings.window
    if w > 1:
        errors = F.avg_pool2d(errors, w, stride=1, padding=w // 2, count_include_pad=False)
    best = errors.argmin(dim=1, keepdim=True)
    picked = candidates.gather(1, best)
    decided = (best == 0) | (errors.gather(1, best) < (1.0 - settings.margin) * errors[:, :1])
    disagree = candidates.amax(dim=1, keepdim=True) > settings.spread * candidates.amin(dim=1, keepdim=True)
    lidar = remove_sparse_outliers(sparse)
    has_lidar = lidar > 0
    use_pick = valid & disagree & decided & ~has_lidar
    keep_fill = valid & ~disagree & ~has_lidar
    target = torch.where(has_lidar, lidar, torch.zeros_like(lidar))
    target = torch.where(use_pick, picked, target)
    target = torch.where(keep_fill, fill, target)
    return target, fill, use_pick, has_lidar


def _moved(target, fill):
    """Pixels whose target moves the fill by more than ``MOVED_FRACTION``."""
    return (target > 0) & ((target - fill).abs() > MOVED_FRACTION * fill)


def _shares(target, fill, has_lidar) -> dict[str, float]:
    """Shares of the pixels by kind of target (see ``stereo_targets``); ``has_lidar``: the LiDAR targets."""
    n_pixels = float(target.numel())
    is_fill = (target == fill) & (target > 0) & ~has_lidar
    return {"lidar": float(has_lidar.sum()) / n_pixels,
            "picked": float(((target > 0) & ~has_lidar & ~is_fill).sum()) / n_pixels,
            "kept_fill": float(is_fill.sum()) / n_pixels, "none": float((target <= 0).sum()) / n_pixels,
            "changed": float((_moved(target, fill) & ~has_lidar).sum()) / n_pixels}


def left_right_agree(depth: torch.Tensor, depth_other: torch.Tensor, K: torch.Tensor,
                     T_cur_to_other: torch.Tensor, tolerance: float) -> torch.Tensor:
    """``N x 1 x H x W`` bool: the pixels of ``depth`` (metres, 0 = none) whose point lands, at the nearest
    pixel of the other camera, on a ``depth_other`` within ``tolerance`` (relative) of its own depth there.
    ``K`` ``N x 3 x 3`` or 3 x 3, ``T_cur_to_other`` ``N x 4 x 4`` or 4 x 4."""
    n_batch, _, height, width = depth.shape
    K = torch.as_tensor(K, dtype=depth.dtype, device=depth.device).expand(n_batch, 3, 3)
    T_cur_to_other = torch.as_tensor(T_cur_to_other, dtype=depth.dtype, device=depth.device).expand(n_batch, 4, 4)
    pixels, z = project(transform_points(backproject(depth, K), T_cur_to_other), K)
    u, v = pixels[:, :1].round().long(), pixels[:, 1:].round().long()
    inside = (depth > 0) & (z > 0) & (u >= 0) & (u < width) & (v >= 0) & (v < height)
    index = (v.clamp(0, height - 1) * width + u.clamp(0, width - 1)).reshape(n_batch, 1, -1)
    seen = depth_other.reshape(n_batch, 1, -1).gather(2, index).reshape(depth.shape)
    return inside & (seen > 0) & ((seen - z).abs() <= tolerance * z)


@torch.no_grad()
def stereo_pair_targets(rgb: tuple[torch.Tensor, torch.Tensor], sparse: tuple[torch.Tensor, torch.Tensor],
                        K: torch.Tensor, T_first_to_second: torch.Tensor,
                        settings: StereoSettings = StereoSettings(), scaffold: str = "ipbasic"
                        ) -> list[tuple[torch.Tensor, dict[str, float]]]:
    """``stereo_targets`` of both cameras of a rectified pair, each checked by the other, then the
    left-right check (``settings.lr_tolerance``): a pick that moves the fill by more than 10 % and finds
    no agreeing target in the other camera gets no target.

    Args:
        rgb, sparse: (first, second) camera's ``N x 3 x H x W`` image and ``N x 1 x H x W`` LiDAR depth.
        T_first_to_second: ``N x 4 x 4`` (or 4 x 4), first-camera points into the second camera.
    Returns:
        [(target, shares)] of the first and the second camera (shares as ``stereo_targets``, plus
        "lr_rejected": the picks the left-right check removed).
    """
    n_batch = rgb[0].shape[0]
    K = torch.as_tensor(K, dtype=torch.float32, device=rgb[0].device).expand(n_batch, 3, 3)
    T = torch.as_tensor(T_first_to_second, dtype=torch.float32, device=rgb[0].device).expand(n_batch, 4, 4)
    poses = (T, torch.linalg.inv(T))
    views = [_view_targets(rgb[i], rgb[1 - i], sparse[i], K, poses[i], settings, scaffold) for i in (0, 1)]
    out = []
    for i in (0, 1):
        target, fill, picked, has_lidar = views[i]
        rejected = torch.zeros_like(picked)
        if settings.lr_tolerance > 0:
            rejected = picked & _moved(target, fill) & ~left_right_agree(target, views[1 - i][0], K, poses[i],
                                                                          settings.lr_tolerance)
            target = torch.where(rejected, torch.zeros_like(target), target)
        shares = _shares(target, fill, has_lidar)
        out.append((target, {**shares, "lr_rejected": float(rejected.sum()) / float(target.numel())}))
    return out
