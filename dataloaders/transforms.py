"""Per-sample numpy transforms for depth-completion samples, keeping the intrinsics consistent.

Arrays are ``H x W`` (depth, metres; beam index) or ``H x W x C`` (images, 0..255). Every geometric
transform also returns the intrinsics (and, for the flip, the relative pose) of the transformed
image; the bookkeeping itself lives in ``inverse_warp`` (docs/conventions.md) and is only called here.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping, Sequence

import numpy as np

from inverse_warp import crop_intrinsics, flip_intrinsics, flip_pose

KITTI_CROP_HW = (352, 1216)  # the crop every KITTI depth-completion method trains and evaluates on
CROP_MULTIPLE = 32  # encoder-decoder networks halve the resolution five times
GREY_WEIGHTS = np.array([0.299, 0.587, 0.114], dtype=np.float32)  # ITU-R BT.601 luma, R G B


# ----------------------------------------------------------------------------------------------
# Crops
# ----------------------------------------------------------------------------------------------
def auto_crop_hw(image_hw: tuple[int, int]) -> tuple[int, int]:
    """The default crop size of an ``H x W`` image (pixels).

    352 x 1216 (KITTI's) when the image is at least that big, otherwise the largest multiple of 32
    in each dimension.
    """
    h, w = (int(v) for v in image_hw)
    if h >= KITTI_CROP_HW[0] and w >= KITTI_CROP_HW[1]:
        return KITTI_CROP_HW
    crop = (h // CROP_MULTIPLE * CROP_MULTIPLE, w // CROP_MULTIPLE * CROP_MULTIPLE)
    if min(crop) == 0:
        raise ValueError(f"image of {h}x{w} (HxW) is smaller than {CROP_MULTIPLE} pixels in a dimension; "
                         "cannot crop to a multiple of 32")
    return crop


def _check_crop_fits(image_hw: tuple[int, int], crop_hw: tuple[int, int]) -> None:
    if crop_hw[0] <= 0 or crop_hw[1] <= 0:
        raise ValueError(f"crop size must be positive, got {crop_hw}")
    if crop_hw[0] > image_hw[0] or crop_hw[1] > image_hw[1]:
        raise ValueError(f"crop {crop_hw[0]}x{crop_hw[1]} (HxW) is larger than the image "
                         f"{image_hw[0]}x{image_hw[1]}")


def bottom_crop_box(image_hw: tuple[int, int], crop_hw: tuple[int, int]) -> tuple[int, int]:
    """Top-left corner ``(top, left)`` (pixels) of a crop touching the bottom edge, centred horizontally.

    The bottom of KITTI images holds the road that the LiDAR sees; the top is mostly sky.
    """
    _check_crop_fits(image_hw, crop_hw)
    return image_hw[0] - crop_hw[0], (image_hw[1] - crop_hw[1]) // 2


def random_crop_box(image_hw: tuple[int, int], crop_hw: tuple[int, int],
                    rng: np.random.Generator) -> tuple[int, int]:
    """Top-left corner ``(top, left)`` (pixels) of a crop at a uniformly random position."""
    _check_crop_fits(image_hw, crop_hw)
    return (int(rng.integers(0, image_hw[0] - crop_hw[0] + 1)), int(rng.integers(0, image_hw[1] - crop_hw[1] + 1)))


def centre_crop_box(image_hw: tuple[int, int], crop_hw: tuple[int, int]) -> tuple[int, int]:
    """Top-left corner ``(top, left)`` (pixels) of a crop centred in both directions."""
    _check_crop_fits(image_hw, crop_hw)
    return (image_hw[0] - crop_hw[0]) // 2, (image_hw[1] - crop_hw[1]) // 2


def crop_array(array: np.ndarray, top: int, left: int, crop_hw: tuple[int, int]) -> np.ndarray:
    """Crop an ``H x W`` or ``H x W x C`` array to ``crop_hw`` with top-left corner ``(top, left)``."""
    h, w = crop_hw
    if top < 0 or left < 0 or top + h > array.shape[0] or left + w > array.shape[1]:
        raise ValueError(f"crop box top={top} left={left} size {h}x{w} leaves the "
                         f"{array.shape[0]}x{array.shape[1]} array")
    return array[top:top + h, left:left + w]


def crop_sample(arrays: Mapping[str, np.ndarray], K: np.ndarray, top: int, left: int,
                crop_hw: tuple[int, int]) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """Crop every array of a sample with one box.

    Args:
        arrays: name -> ``H x W`` or ``H x W x C`` array, all of the same ``H x W``.
        K: 3 x 3 intrinsics of the uncropped image (pixels).
    Returns:
        (cropped arrays, 3 x 3 intrinsics of the crop: principal point shifted by ``(left, top)``).
    """
    _check_same_hw(arrays)
    out = {key: crop_array(value, top, left, crop_hw) for key, value in arrays.items()}
    return out, np.asarray(crop_intrinsics(np.asarray(K, dtype=np.float64), top, left))


def _check_same_hw(arrays: Mapping[str, np.ndarray]) -> None:
    sizes = {key: tuple(value.shape[:2]) for key, value in arrays.items()}
    if len(set(sizes.values())) > 1:
        raise ValueError(f"sample arrays differ in size (HxW): {sizes}")


# ----------------------------------------------------------------------------------------------
# Horizontal flip
# ----------------------------------------------------------------------------------------------
def hflip_array(array: np.ndarray) -> np.ndarray:
    """Mirror an ``H x W`` or ``H x W x C`` array left-right (column ``u`` -> ``W - 1 - u``)."""
    return array[:, ::-1]


def hflip_sample(arrays: Mapping[str, np.ndarray], K: np.ndarray, pose: np.ndarray | None = None
                 ) -> tuple[dict[str, np.ndarray], np.ndarray, np.ndarray | None]:
    """Mirror every array of a sample; return the mirrored camera's intrinsics and relative pose.

    Args:
        arrays: name -> ``H x W`` or ``H x W x C`` array, all of the same ``H x W``.
        K: 3 x 3 intrinsics of the unflipped image (pixels).
        pose: optional 4 x 4 ``T_{cur->near}`` (metres) between the unflipped cameras.
    Returns:
        (flipped arrays, 3 x 3 K with ``cx' = W - 1 - cx``, 4 x 4 ``F T F`` or None).
    """
    _check_same_hw(arrays)
    if not arrays:
        raise ValueError("hflip_sample needs at least one array to know the image width")
    width = next(iter(arrays.values())).shape[1]
    out = {key: hflip_array(value) for key, value in arrays.items()}
    K_flipped = np.asarray(flip_intrinsics(np.asarray(K, dtype=np.float64), width))
    pose_flipped = None if pose is None else np.asarray(flip_pose(np.asarray(pose, dtype=np.float64)))
    return out, K_flipped, pose_flipped


# ----------------------------------------------------------------------------------------------
# Colour
# ----------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class JitterParams:
    """Multiplicative colour-jitter factors (1 = unchanged)."""
    brightness: float
    contrast: float
    saturation: float


def sample_jitter(rng: np.random.Generator, strength: float) -> JitterParams:
    """Draw brightness, contrast and saturation factors, each uniform in ``[1 - strength, 1 + strength]``."""
    if not 0.0 <= strength < 1.0:
        raise ValueError(f"jitter strength must be in [0, 1), got {strength}")
    low, high = 1.0 - strength, 1.0 + strength
    b, c, s = rng.uniform(low, high, size=3)
    return JitterParams(float(b), float(c), float(s))


def rgb_to_grey(rgb: np.ndarray) -> np.ndarray:
    """``H x W x 3`` RGB (0..255) -> ``H x W x 1`` float32 ITU-R 601 luma (0..255)."""
    if rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ValueError(f"rgb_to_grey expects H x W x 3, got shape {rgb.shape}")
    return (rgb.astype(np.float32) @ GREY_WEIGHTS)[..., None]


def apply_jitter(images: Sequence[np.ndarray], params: JitterParams) -> list[np.ndarray]:
    """Apply one colour jitter to several ``H x W x 3`` RGB images (0..255).

    Brightness, then contrast, then saturation. The contrast pivot (mean grey level) is taken from
    the FIRST image and reused for the others, so every image goes through the identical per-pixel
    colour map -- the photometric loss then compares like with like.

    Returns:
        list of ``H x W x 3`` float32 images, clipped to 0..255.
    """
    if not images:
        return []
    out = [np.clip(np.asarray(im, dtype=np.float32) * params.brightness, 0.0, 255.0) for im in images]
    pivot = float(rgb_to_grey(out[0]).mean())
    out = [np.clip((im - pivot) * params.contrast + pivot, 0.0, 255.0) for im in out]
    out = [np.clip(grey + (im - grey) * params.saturation, 0.0, 255.0)
           for im, grey in ((im, rgb_to_grey(im)) for im in out)]
    return [im.astype(np.float32) for im in out]


# ----------------------------------------------------------------------------------------------
# Sparsity tools (sparsity study, GT-free validation)
# ----------------------------------------------------------------------------------------------
def subsample_beams(d: np.ndarray, beam: np.ndarray, keep_beams: int, n_beams_total: int) -> np.ndarray:
    """Keep the LiDAR points of ``keep_beams`` evenly spaced scan lines out of ``n_beams_total``.

    Args:
        d: depth of any shape (e.g. ``H x W``), metres, 0 = none.
        beam: same shape, the synthetic_extras encoding: 0 = no point, ``k + 1`` = beam ``k``.
        keep_beams: number of beams to keep (``n_beams_total / keep_beams`` = the step, e.g. 64 -> 16
            keeps every 4th beam, beams 0, 4, 8, ...).
    Returns:
        depth of the same shape, zero except at the kept beams' points.
    """
    d = np.asarray(d)
    beam = np.asarray(beam)
    if d.shape != beam.shape:
        raise ValueError(f"depth {d.shape} and beam index {beam.shape} must have the same shape")
    if not 1 <= keep_beams <= n_beams_total:
        raise ValueError(f"keep_beams must be in 1..n_beams_total={n_beams_total}, got {keep_beams}")
    if beam.size and int(beam.max()) > n_beams_total:
        raise ValueError(f"beam index holds beam {int(beam.max()) - 1}, but n_beams_total={n_beams_total}")
    kept = np.floor(np.arange(keep_beams) * (n_beams_total / keep_beams)).astype(np.int64)
    keep = np.isin(beam.astype(np.int64) - 1, kept) & (beam > 0)
    return np.where(keep, d, 0).astype(d.dtype)


def subsample_uniform(d: np.ndarray, n_points: int, rng: np.random.Generator) -> np.ndarray:
    """Keep ``n_points`` of the valid (``> 0``) depth points, drawn uniformly without replacement.

    Args:
        d: depth of any shape, metres, 0 = none.
    Returns:
        depth of the same shape; all points kept when ``n_points`` >= the number of valid points.
    """
    if n_points < 0:
        raise ValueError(f"n_points must be >= 0, got {n_points}")
    d = np.asarray(d)
    valid = np.flatnonzero(d > 0)
    if n_points >= valid.size:
        return d.copy()
    chosen = rng.choice(valid, size=n_points, replace=False)
    out = np.zeros_like(d)
    out.flat[chosen] = d.flat[chosen]
    return out


def holdout_points(d: np.ndarray, fraction: float, rng: np.random.Generator
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Split the valid depth points into an input set and a held-out set (for GT-free validation).

    Args:
        d: depth of any shape, metres, 0 = none.
        fraction: share of the valid points held out, in [0, 1] (rounded to a whole number of points).
    Returns:
        ``(d_input, d_heldout)``, both the shape of ``d``; disjoint supports whose union is ``d``'s.
    """
    if not 0.0 <= fraction <= 1.0:
        raise ValueError(f"holdout fraction must be in [0, 1], got {fraction}")
    d = np.asarray(d)
    valid = np.flatnonzero(d > 0)
    n_held = int(round(fraction * valid.size))
    held = rng.choice(valid, size=n_held, replace=False)
    d_heldout = np.zeros_like(d)
    d_heldout.flat[held] = d.flat[held]
    d_input = d.copy()
    d_input.flat[held] = 0
    return d_input, d_heldout
