"""Inverse warping of a nearby frame into the current frame, and intrinsics / pose bookkeeping.

Conventions (docs/conventions.md), used by every function here:

* Pixel ``(u, v)`` = (column, row); **integer coordinates are pixel centres**, so an image of
  width ``W`` spans ``u in [-0.5, W - 0.5]``. ``K`` maps camera points (x right, y down,
  z forward, metres) to these coordinates: ``u = fx x / z + cx``. Bilinear sampling uses
  ``grid_sample(..., align_corners=True)`` with ``x_n = 2 u / (W - 1) - 1``,
  ``y_n = 2 v / (H - 1) - 1``, which is the same convention (``u = 0 -> -1``, ``u = W - 1 -> +1``).
* A relative pose ``T_{cur->near}`` (4 x 4, ``N x 4 x 4`` in batches) maps a point of the current
  camera frame into the nearby camera frame: ``X_near = R X_cur + t`` (metres).
* Depth is z in metres, ``0`` = no measurement.

The intrinsics / pose helpers (``scale_intrinsics_pooled``, ``resize_intrinsics``,
``crop_intrinsics``, ``flip_intrinsics``, ``flip_pose``, ``invert_pose``, ``relative_pose``) accept a
numpy array or a torch tensor, single (``3 x 3`` / ``4 x 4``) or batched (``N x 3 x 3`` /
``N x 4 x 4``), return the same kind, and never modify their input. ``translation_parallax_px``
(numpy) measures how far a pose's translation moves the points of a depth map (static pairs).
"""
from __future__ import annotations

import numbers

import numpy as np
import torch
import torch.nn.functional as F

Array = np.ndarray | torch.Tensor


# --------------------------------------------------------------------------- geometry (torch)

def pixel_grid(height: int, width: int, device: torch.device | str | None = None,
               dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """Homogeneous pixel-centre coordinates of an ``height x width`` image.

    Returns:
        ``3 x (H*W)`` tensor of rows ``(u, v, 1)``, pixels in row-major order (index ``v * W + u``).
    """
    if height < 1 or width < 1:
        raise ValueError(f"pixel_grid: height and width must be >= 1, got {height} x {width}")
    v, u = torch.meshgrid(torch.arange(height, device=device, dtype=dtype),
                          torch.arange(width, device=device, dtype=dtype), indexing="ij")
    return torch.stack([u.reshape(-1), v.reshape(-1), torch.ones_like(u).reshape(-1)])


def _check_shape(name: str, tensor: torch.Tensor, ndim: int, dims: dict[int, int]) -> None:
    if not isinstance(tensor, torch.Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(tensor).__name__}")
    if tensor.dim() != ndim or any(tensor.shape[i] != size for i, size in dims.items()):
        want = ["N", "C", "H", "W"][:ndim] if ndim == 4 else ["N"] + ["?"] * (ndim - 1)
        for i, size in dims.items():
            want[i] = str(size)
        raise ValueError(f"{name} must be {' x '.join(want)}, got {tuple(tensor.shape)}")


def invert_intrinsics(K: torch.Tensor) -> torch.Tensor:
    """``K^-1`` of ``N x 3 x 3`` intrinsics ``[[fx, s, cx], [0, fy, cy], [0, 0, 1]]``. On an accelerator in closed
    form (``torch.linalg.inv`` checks for singular matrices and so waits for the GPU every call); on the CPU
    ``torch.linalg.inv``, as every figure of this project was computed."""
    if K.device.type == "cpu":
        return torch.linalg.inv(K)
    fx, s, cx = K[:, 0, 0], K[:, 0, 1], K[:, 0, 2]
    fy, cy = K[:, 1, 1], K[:, 1, 2]
    zero, one = torch.zeros_like(fx), torch.ones_like(fx)
    rows = [torch.stack([1 / fx, -s / (fx * fy), (s * cy - cx * fy) / (fx * fy)], dim=-1),
            torch.stack([zero, 1 / fy, -cy / fy], dim=-1),
            torch.stack([zero, zero, one], dim=-1)]
    return torch.stack(rows, dim=1)


def backproject(depth: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """Camera points ``K^-1 [u, v, 1]^T * depth`` of every pixel.

    Args:
        depth: ``N x 1 x H x W`` metres (z).
        K: ``N x 3 x 3`` intrinsics of this image.
    Returns:
        ``N x 3 x H x W`` points (x, y, z) in metres, camera frame.
    """
    _check_shape("depth", depth, 4, {1: 1})
    _check_shape("K", K, 3, {0: depth.shape[0], 1: 3, 2: 3})
    n_batch, _, height, width = depth.shape
    pixels = pixel_grid(height, width, depth.device, depth.dtype)
    rays = invert_intrinsics(K.to(depth.dtype)) @ pixels  # N x 3 x HW
    return rays.reshape(n_batch, 3, height, width) * depth


def transform_points(points: torch.Tensor, T: torch.Tensor) -> torch.Tensor:
    """Rigid transform ``R X + t`` of a point map.

    Args:
        points: ``N x 3 x H x W`` metres.
        T: ``N x 4 x 4`` rigid transform (e.g. ``T_{cur->near}``).
    Returns:
        ``N x 3 x H x W`` transformed points, metres.
    """
    _check_shape("points", points, 4, {1: 3})
    _check_shape("T", T, 3, {0: points.shape[0], 1: 4, 2: 4})
    n_batch = points.shape[0]
    T = T.to(points.dtype)
    flat = points.reshape(n_batch, 3, -1)
    return (T[:, :3, :3] @ flat + T[:, :3, 3:]).reshape(points.shape)


def project(points: torch.Tensor, K: torch.Tensor, eps: float = 1e-3) -> tuple[torch.Tensor, torch.Tensor]:
    """Perspective projection ``K X / z``.

    Args:
        points: ``N x 3 x H x W`` camera points, metres.
        K: ``N x 3 x 3`` intrinsics.
        eps: z is clamped to ``>= eps`` (metres) for the division only, so points behind the
            camera give finite (meaningless) pixels; callers flag them with ``z``.
    Returns:
        pixels: ``N x 2 x H x W`` (u, v) in pixel-centre coordinates;
        z: ``N x 1 x H x W`` depth of the points, metres (not clamped).
    """
    _check_shape("points", points, 4, {1: 3})
    _check_shape("K", K, 3, {0: points.shape[0], 1: 3, 2: 3})
    n_batch = points.shape[0]
    homog = (K.to(points.dtype) @ points.reshape(n_batch, 3, -1)).reshape(points.shape)
    z = homog[:, 2:3]
    pixels = homog[:, :2] / z.clamp(min=eps)
    return pixels, z


def parallax_px(depth: torch.Tensor, pose: torch.Tensor, K: torch.Tensor, eps: float = 1e-3) -> torch.Tensor:
    """Image motion that the translation of ``pose`` causes at each pixel (its parallax), in pixels.

    The rotation moves a pixel the same way whatever its depth; only the translation's share of
    the motion, ``|project(R X + t) - project(R X)|``, depends on the depth, so it bounds what a
    photometric comparison of the two frames can say about that depth (a depth error of 10 %
    moves the warp by ~10 % of this).

    Args:
        depth: ``N x 1 x H x W`` metres of the current frame.
        pose: ``N x 4 x 4`` ``T_{cur->near}``.
        K: ``N x 3 x 3`` intrinsics of this image.
        eps: minimum projected depth (metres); a point carried to ``z <= eps`` (and a pixel of depth
            0) gets infinite parallax.
    Returns:
        ``N x 1 x H x W`` pixels (no gradient).
    """
    with torch.no_grad():
        points = backproject(depth.detach(), K)
        rotated = transform_points(points, _rotation_only(pose))
        moved, z = project(transform_points(points, pose), K, eps)
        turned, _ = project(rotated, K, eps)
        motion = (moved - turned).norm(dim=1, keepdim=True)
        return torch.where((depth > 0) & (z > eps), motion, torch.full_like(motion, float("inf")))


def _rotation_only(pose: torch.Tensor) -> torch.Tensor:
    """``N x 4 x 4`` pose with its translation set to 0."""
    rotation = pose.clone()
    rotation[:, :3, 3] = 0
    return rotation


def pixels_to_grid(pixels: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """Normalise pixel coordinates for ``grid_sample(align_corners=True)``.

    Args:
        pixels: ``N x 2 x H' x W'`` (u, v) pixel coordinates in an image of ``height x width``.
    Returns:
        ``N x H' x W' x 2`` grid, ``x_n = 2 u / (W - 1) - 1``, ``y_n = 2 v / (H - 1) - 1``.
    """
    _check_shape("pixels", pixels, 4, {1: 2})
    if height < 2 or width < 2:
        raise ValueError(f"pixels_to_grid: the sampled image must be at least 2 x 2, got {height} x {width}")
    u_n = 2.0 * pixels[:, 0] / (width - 1) - 1.0
    v_n = 2.0 * pixels[:, 1] / (height - 1) - 1.0
    return torch.stack([u_n, v_n], dim=-1)


def sample_bilinear(image: torch.Tensor, pixels: torch.Tensor) -> torch.Tensor:
    """Bilinear sampling of ``image`` at pixel-centre coordinates (border values outside).

    Args:
        image: ``N x C x H x W``.
        pixels: ``N x 2 x H' x W'`` (u, v) coordinates in ``image``.
    Returns:
        ``N x C x H' x W'``.
    """
    _check_shape("image", image, 4, {})
    grid = pixels_to_grid(pixels, image.shape[2], image.shape[3]).to(image.dtype)
    # "border" keeps values (and gradients) finite for out-of-image samples; they are masked anyway.
    return F.grid_sample(image, grid, mode="bilinear", padding_mode="border", align_corners=True)


def inside_image(pixels: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """``N x 1 x H' x W'`` bool: ``(u, v)`` lies in ``[0, W - 1] x [0, H - 1]`` (between outer pixel centres)."""
    _check_shape("pixels", pixels, 4, {1: 2})
    u, v = pixels[:, 0:1], pixels[:, 1:2]
    return (u >= 0) & (u <= width - 1) & (v >= 0) & (v <= height - 1)


def inverse_warp(img_near: torch.Tensor, depth: torch.Tensor, pose: torch.Tensor, K: torch.Tensor,
                 eps: float = 1e-3) -> tuple[torch.Tensor, torch.Tensor]:
    """Synthesise the current frame by sampling the nearby image where each current pixel lands.

    Differentiable with respect to ``depth``, ``pose`` and ``img_near``.

    Args:
        img_near: ``N x C x H x W`` nearby image (any units, e.g. 0..255).
        depth: ``N x 1 x H x W`` depth of the **current** frame, metres (0 = unknown).
        pose: ``N x 4 x 4`` ``T_{cur->near}``.
        K: ``N x 3 x 3`` intrinsics, shared by both frames (same camera, same image size).
        eps: minimum depth in the nearby frame (metres) for a projection to count.
    Returns:
        warped: ``N x C x H x W`` the nearby image seen from the current frame;
        valid: ``N x 1 x H x W`` bool, ``depth > 0`` and projected ``z > eps`` and the projection
        lies inside the nearby image (``[0, W - 1] x [0, H - 1]``).
    """
    _check_shape("img_near", img_near, 4, {})
    _check_shape("depth", depth, 4, {0: img_near.shape[0], 1: 1})
    if depth.shape[2:] != img_near.shape[2:]:
        raise ValueError(f"depth {tuple(depth.shape)} and img_near {tuple(img_near.shape)} must have the same H x W")
    points_near = transform_points(backproject(depth, K), pose)
    pixels, z = project(points_near, K, eps)
    height, width = img_near.shape[2:]
    warped = sample_bilinear(img_near, pixels.to(img_near.dtype))
    valid = (depth > 0) & (z > eps) & inside_image(pixels, height, width)
    return warped, valid


# --------------------------------------------------------------------------- bookkeeping (numpy or torch)

def _float_copy(matrix, name: str, size: int) -> Array:
    """A float copy of a ``size x size`` or ``N x size x size`` matrix, same library as the input."""
    if isinstance(matrix, torch.Tensor):
        out = matrix.clone() if matrix.is_floating_point() else matrix.to(torch.get_default_dtype())
    else:
        arr = np.asarray(matrix)
        out = arr.astype(arr.dtype if np.issubdtype(arr.dtype, np.floating) else np.float64, copy=True)
    if out.ndim not in (2, 3) or tuple(out.shape[-2:]) != (size, size):
        raise ValueError(f"{name} must be {size} x {size} or N x {size} x {size}, got {tuple(out.shape)}")
    return out


def _affine_pixels(K, name: str, a_u: float, b_u: float, a_v: float, b_v: float) -> Array:
    """``A K`` for the pixel map ``u' = a_u u + b_u``, ``v' = a_v v + b_v`` (copy)."""
    out = _float_copy(K, name, 3)
    last = out[..., 2, :]
    out[..., 0, :] = a_u * out[..., 0, :] + b_u * last
    out[..., 1, :] = a_v * out[..., 1, :] + b_v * last
    return out


def resize_intrinsics(K, sy: float, sx: float) -> Array:
    """Intrinsics after resizing the whole image by factors ``(sy, sx)`` (new size = old size x factor).

    Pixel centres map as ``u' = (u + 0.5) sx - 0.5`` (cv2.resize convention), so
    ``fx' = fx sx``, ``cx' = (cx + 0.5) sx - 0.5`` (same for y).
    """
    if sy <= 0 or sx <= 0:
        raise ValueError(f"resize_intrinsics: factors must be > 0, got sy={sy}, sx={sx}")
    return _affine_pixels(K, "K", sx, 0.5 * sx - 0.5, sy, 0.5 * sy - 0.5)


def scale_intrinsics_pooled(K, s: int) -> Array:
    """Intrinsics of an image average-pooled by an integer factor ``s`` (pooled pixel ``i`` covers
    pixels ``s i .. s i + s - 1``): ``fx' = fx / s``, ``cx' = (cx + 0.5) / s - 0.5`` (same for y).
    """
    if isinstance(s, bool) or not isinstance(s, numbers.Integral) or s < 1:
        raise ValueError(f"scale_intrinsics_pooled: s must be an integer >= 1, got {s!r}")
    return resize_intrinsics(K, 1.0 / int(s), 1.0 / int(s))


def crop_intrinsics(K, top: float, left: float) -> Array:
    """Intrinsics after cropping with top-left corner ``(top, left)``: ``cx -= left``, ``cy -= top``."""
    return _affine_pixels(K, "K", 1.0, -float(left), 1.0, -float(top))


def flip_intrinsics(K, width: int) -> Array:
    """Intrinsics of the horizontally flipped image of width ``width`` (the mirrored camera, which
    sees ``(x, y, z)`` at ``(-x, y, z)``): ``cx' = W - 1 - cx``, ``fx`` unchanged (skew negated)."""
    if width < 1:
        raise ValueError(f"flip_intrinsics: width must be >= 1, got {width}")
    out = _float_copy(K, "K", 3)
    out[..., 0, 2] = (width - 1) * out[..., 2, 2] - out[..., 0, 2]
    out[..., 0, 1] = -out[..., 0, 1]
    return out


def flip_pose(T) -> Array:
    """Relative pose between mirrored cameras: ``F T F`` with ``F = diag(-1, 1, 1, 1)``."""
    out = _float_copy(T, "T", 4)
    f = [-1.0, 1.0, 1.0, 1.0]
    signs = np.outer(f, f)
    if isinstance(out, torch.Tensor):
        return out * torch.as_tensor(signs, dtype=out.dtype, device=out.device)
    return out * signs.astype(out.dtype)


def invert_pose(T) -> Array:
    """Inverse of a rigid transform: ``[R^T, -R^T t; 0, 1]`` (R assumed orthonormal)."""
    T = _float_copy(T, "T", 4)
    if isinstance(T, torch.Tensor):
        R_t = T[..., :3, :3].transpose(-1, -2)
        top = torch.cat([R_t, -R_t @ T[..., :3, 3:]], dim=-1)
        bottom = torch.zeros_like(T[..., 3:, :])
        bottom[..., 3] = 1.0
        return torch.cat([top, bottom], dim=-2)
    R_t = np.swapaxes(T[..., :3, :3], -1, -2)
    out = np.zeros_like(T)
    out[..., :3, :3] = R_t
    out[..., :3, 3:] = -R_t @ T[..., :3, 3:]
    out[..., 3, 3] = 1.0
    return out


def relative_pose(T_wc_cur, T_wc_near) -> Array:
    """``T_{cur->near} = inv(T_wc_near) @ T_wc_cur`` from camera-to-world poses (4 x 4 or N x 4 x 4)."""
    T_wc_cur = _float_copy(T_wc_cur, "T_wc_cur", 4)
    return invert_pose(T_wc_near) @ T_wc_cur


def translation_parallax_px(depth: np.ndarray, K: np.ndarray, translation) -> float:
    """Median image motion (pixels) that a camera translation alone causes at the points of a depth map.

    Rotation moves every pixel independently of its depth, so only the translation's share of the
    motion carries depth information (parallax): the static-pair test of the loaders
    (``LoaderConfig.static_parallax_px``).

    Args:
        depth: H x W metres of the current frame (0 = no point), e.g. its LiDAR (numpy).
        K: 3 x 3 intrinsics of that image.
        translation: 3-vector ``t`` of ``T_{cur->near}`` (metres): a point ``X`` of the current frame
            is seen at ``X + t`` (rotation left out).
    Returns:
        the median over the points of ``|project(X + t) - project(X)|`` (a point carried behind the
        camera counts as infinite motion); 0 without points.
    """
    depth = np.asarray(depth, dtype=np.float64)
    v, u = np.nonzero(np.isfinite(depth) & (depth > 0))
    if v.size == 0:
        return 0.0
    K = np.asarray(K, dtype=np.float64)
    z = depth[v, u]
    x, y = (u - K[0, 2]) * z / K[0, 0], (v - K[1, 2]) * z / K[1, 1]
    tx, ty, tz = (float(c) for c in np.asarray(translation, dtype=np.float64).reshape(3))
    z_near = z + tz
    ahead = z_near > 1e-3
    z_safe = np.where(ahead, z_near, 1.0)
    du = K[0, 0] * (x + tx) / z_safe + K[0, 2] - u
    dv = K[1, 1] * (y + ty) / z_safe + K[1, 2] - v
    return float(np.median(np.where(ahead, np.hypot(du, dv), np.inf)))
