"""Input sparsification for the sparsity study: fewer LiDAR scan lines, or fewer uniform points.

A sparsification is named by a spec string (``LoaderConfig.sparsify``, ``main.py --sparsify``):

| spec | input ``d`` keeps |
| --- | --- |
| ``beams:K`` | the points of K evenly spaced scan lines (of ``n_beams_total``) |
| ``uniform:N`` | N of the valid points, drawn uniformly |
| ``uniform_match_beams:K`` | as many uniform points as ``beams:K`` keeps in that same frame |

Scan lines come from the synthetic set's beam-index images when present; real KITTI depth maps have
none, so ``assign_beams_by_elevation`` recovers each point's laser from its elevation angle seen
from the LiDAR (the calibrated per-laser model of KITTI's HDL-64E, ``hdl64e_kitti_lasers.json``).

Depth maps are ``H x W`` float arrays in metres (0 = no point); beam-index maps are ``H x W`` uint8
with 0 = no point and ``k + 1`` = beam ``k``, beams counted from the top (docs/conventions.md).
"""
from __future__ import annotations

import json
import os
import re
import zlib
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np

from dataloaders.transforms import subsample_beams, subsample_uniform

SPARSIFY_KINDS = ("beams", "uniform", "uniform_match_beams")
_SPEC = re.compile(r"^(?P<kind>[a-z_]+):(?P<count>\d+)$")

# Velodyne HDL-64E (KITTI's LiDAR), nominal laser elevations in degrees, top to bottom: the upper
# block's 32 lasers span +2 .. -8.33 deg (1/3 deg apart), the lower block's 32 span -8.83 .. -24.33
# deg (1/2 deg apart). Each unit's calibrated angles differ by up to a few tenths of a degree.
HDL64E_ELEVATIONS_DEG = np.concatenate([2.0 - np.arange(32) / 3.0, -8.83 - 0.5 * np.arange(32)])
# KITTI's LiDAR origin in the image_02 camera frame (x right, y down, z forward), metres
# (calib_velo_to_cam.txt of 2011_09_26: T = -0.004 -0.076 -0.272).
KITTI_LIDAR_ORIGIN_CAM = (0.0, -0.076, -0.272)
# Camera axes (x right, y down, z forward) -> Velodyne axes (x forward, y left, z up).
R_VELO_FROM_CAM = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


@dataclass(frozen=True)
class SparsifySpec:
    """A parsed sparsification: ``kind`` in SPARSIFY_KINDS and its ``count`` (beams or points)."""
    kind: str
    count: int

    @property
    def needs_beams(self) -> bool:
        """Whether applying it needs each point's scan line."""
        return self.kind in ("beams", "uniform_match_beams")

    @property
    def tag(self) -> str:
        """File-name-safe name, e.g. ``beams8`` (pose-cache keys, run names)."""
        return f"{self.kind}{self.count}"

    def __str__(self) -> str:
        return f"{self.kind}:{self.count}"


def parse_sparsify(spec: str | None) -> SparsifySpec | None:
    """``"beams:8"`` -> SparsifySpec("beams", 8); None -> None. ValueError naming the spec when malformed."""
    if spec is None:
        return None
    match = _SPEC.match(str(spec).strip())
    if match is None or match["kind"] not in SPARSIFY_KINDS:
        raise ValueError(f"sparsify spec {spec!r}: expected one of "
                         f"{', '.join(k + ':COUNT' for k in SPARSIFY_KINDS)} (e.g. 'beams:8', 'uniform:2000')")
    count = int(match["count"])
    if count < 1:
        raise ValueError(f"sparsify spec {spec!r}: the count must be >= 1")
    return SparsifySpec(match["kind"], count)


def frame_rng(seed: int, name: str) -> np.random.Generator:
    """Random generator fixed per frame (``seed`` and the sample name), the same in every epoch.

    A frame's sparsified LiDAR must not change between epochs: it stands for what a sparser sensor
    measured, and the PnP poses computed from it are cached per frame.
    """
    return np.random.default_rng([int(seed), zlib.crc32(str(name).encode())])


def sparsify_depth(d: np.ndarray, spec: SparsifySpec, rng: np.random.Generator, beam: np.ndarray | None = None,
                   n_beams_total: int | None = None) -> np.ndarray:
    """Apply ``spec`` to one depth map.

    Args:
        d: H x W depth, metres, 0 = none.
        spec: the sparsification.
        rng: generator of the uniform draws (``frame_rng``).
        beam: H x W uint8 beam index (0 = none, k + 1 = beam k); needed by the beam kinds.
        n_beams_total: scan lines of the sensor (the beam index counts up to it); needed by the beam kinds.
    Returns:
        H x W depth (metres), a subset of ``d``'s points.
    """
    d = np.asarray(d)
    if spec.kind == "uniform":
        return subsample_uniform(d, spec.count, rng)
    if beam is None or n_beams_total is None:
        raise ValueError(f"sparsify {spec}: needs the beam index of every point and the sensor's beam count")
    if spec.count > n_beams_total:
        raise ValueError(f"sparsify {spec}: the sensor has only {n_beams_total} beams")
    beam = np.where(d > 0, beam, 0)  # a beam label without a depth is no point
    by_beams = subsample_beams(d, beam, spec.count, n_beams_total)
    if spec.kind == "beams":
        return by_beams
    return subsample_uniform(d, int(np.count_nonzero(by_beams > 0)), rng)


def default_lidar_from_camera(origin_cam=KITTI_LIDAR_ORIGIN_CAM) -> np.ndarray:
    """4 x 4 ``T_{lidar<-cam}`` of a LiDAR at ``origin_cam`` (camera frame, metres), axes level with the camera."""
    T = np.eye(4)
    T[:3, :3] = R_VELO_FROM_CAM
    T[:3, 3] = -R_VELO_FROM_CAM @ np.asarray(origin_cam, dtype=np.float64)
    return T


def lidar_from_camera(cam_to_cam: str | os.PathLike, velo_to_cam: str | os.PathLike,
                      camera: str = "image_02") -> np.ndarray:
    """4 x 4 ``T_{lidar<-cam}`` from KITTI calibration files: rectified ``camera`` frame -> Velodyne frame.

    ``X_rect = R_rect_00 (R X_velo + T) + b``, with ``b = K^-1 P_rect[:, 3]`` the rectified camera's
    offset from camera 0 (stereo baseline); this returns the inverse map.
    """
    from dataloaders.calibration import read_projection, read_rect_00, read_rigid
    P = read_projection(cam_to_cam, camera)
    cam_from_velo = read_rect_00(cam_to_cam) @ read_rigid(velo_to_cam)
    cam_from_velo[:3, 3] += np.linalg.solve(P[:, :3], P[:, 3])
    return np.linalg.inv(cam_from_velo)


def _velodyne_points(d: np.ndarray, K: np.ndarray, T_lidar_from_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(flat indices of the valid pixels of H x W depth ``d``, their 3 x n positions in the Velodyne frame, m)."""
    d = np.asarray(d, dtype=np.float64)
    flat = np.flatnonzero(d > 0)
    v, u = np.divmod(flat, d.shape[1])
    z = d.flat[flat]
    K = np.asarray(K, dtype=np.float64)
    cam = np.stack([(u - K[0, 2]) * z / K[0, 0], (v - K[1, 2]) * z / K[1, 1], z])
    return flat, T_lidar_from_cam[:3, :3] @ cam + T_lidar_from_cam[:3, 3:4]


def point_elevations(d: np.ndarray, K: np.ndarray, T_lidar_from_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Elevation angles of a depth map's points seen from the LiDAR.

    Args:
        d: H x W depth, metres, 0 = none.
        K: 3 x 3 intrinsics of ``d`` (pixels; pixel-centre convention).
        T_lidar_from_cam: 4 x 4, camera frame -> Velodyne frame (x forward, y left, z up), metres.
    Returns:
        (flat indices of the valid pixels into ``d``, their elevations in degrees, + = up).
    """
    flat, velo = _velodyne_points(d, K, T_lidar_from_cam)
    return flat, np.degrees(np.arctan2(velo[2], np.hypot(velo[0], velo[1])))


def laser_model_terms(velo: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(n x 4 design [1, cos azimuth, sin azimuth, 1 / range], n elevations in degrees) of 3 x n Velodyne points."""
    azimuth = np.arctan2(velo[1], velo[0])
    ground_range = np.maximum(np.hypot(velo[0], velo[1]), 0.5)
    design = np.stack([np.ones_like(azimuth), np.cos(azimuth), np.sin(azimuth), 1.0 / ground_range], axis=1)
    return design, np.degrees(np.arctan2(velo[2], ground_range))


_LASER_MODEL_FILE = Path(__file__).with_name("hdl64e_kitti_lasers.json")


@lru_cache(maxsize=1)
def kitti_laser_model() -> np.ndarray:
    """64 x 4 per-laser elevation model of KITTI's HDL-64E (top laser first; ``laser_model_terms``' columns),
    fitted on real KITTI sweeps by experiments/beam_assignment.py --fit."""
    table = np.asarray(json.loads(_LASER_MODEL_FILE.read_text())["lasers"], dtype=np.float64)
    if table.shape != (64, 4):
        raise ValueError(f"{_LASER_MODEL_FILE}: expected 64 x 4 laser coefficients, got {table.shape}")
    return table


def assign_beams_by_elevation(d: np.ndarray, K: np.ndarray, T_lidar_from_cam: np.ndarray | None = None,
                              nominal_deg: np.ndarray | None = None, n_iter: int = 10) -> np.ndarray:
    """Scan line of every LiDAR point of a real depth map, from its elevation angle.

    Each laser of a spinning LiDAR sweeps a cone of nearly fixed elevation, seen from the LiDAR origin (not the
    camera: the 0.08 m height offset alone moves a point 5 m away by ~1 deg, more than two lasers' spacing).

    * Default (KITTI's HDL-64E): each laser's calibrated elevation model ``kitti_laser_model()``:
      ``e0 + a cos(az) + b sin(az) + c / range`` (the lasers sit up to ~0.2 m above the Velodyne origin, so
      near points appear several tenths of a degree higher; each laser is tilted a little), and every point
      takes the laser whose model is closest. Measured on a held-out real drive against the lasers recorded in
      the raw sweep's order: ~5 % of the points get a neighbouring laser, < 1 % one farther away
      (experiments/beam_assignment.py); plain clustering of the elevations got ~50 % wrong.
    * ``nominal_deg`` given (another sensor, e.g. a synthetic one with even spacing): 1-D k-means of the
      elevations started at those angles (sorted, it keeps their order; lasers that see nothing in the image
      keep their nominal angle).

    Args:
        d: H x W depth, metres, 0 = none.
        K: 3 x 3 intrinsics of ``d``.
        T_lidar_from_cam: 4 x 4 camera -> Velodyne frame (``lidar_from_camera``); None =
            ``default_lidar_from_camera()`` (KITTI's mounting, no rotation).
        nominal_deg: None (KITTI's calibrated lasers), or the lasers' nominal elevations (degrees), top first;
            at most 255.
        n_iter: k-means iterations.
    Returns:
        H x W uint8: 0 = no point, k + 1 = beam k (k = 0 is the top laser).
    """
    T = default_lidar_from_camera() if T_lidar_from_cam is None else np.asarray(T_lidar_from_cam, dtype=np.float64)
    beam = np.zeros(np.shape(d), dtype=np.uint8)
    if nominal_deg is None:
        flat, velo = _velodyne_points(d, K, T)
        design, elevation = laser_model_terms(velo)
        predicted = design @ kitti_laser_model().T  # n x 64 degrees
        beam.flat[flat] = (np.argmin(np.abs(predicted - elevation[:, None]), axis=1) + 1).astype(np.uint8)
        return beam
    nominal = np.asarray(nominal_deg, dtype=np.float64)
    if nominal.ndim != 1 or not 1 <= nominal.size <= 255 or np.any(np.diff(nominal) >= 0):
        raise ValueError("nominal_deg must be 1..255 strictly decreasing elevations (top laser first)")
    flat, elevation = point_elevations(d, K, T)
    centres = nominal[::-1].copy()  # ascending for searchsorted
    labels = np.zeros(0, dtype=np.int64)
    for _ in range(max(1, n_iter)):
        labels = np.searchsorted((centres[1:] + centres[:-1]) / 2.0, elevation)
        sums = np.bincount(labels, weights=elevation, minlength=centres.size)
        counts = np.bincount(labels, minlength=centres.size)
        centres = np.where(counts > 0, sums / np.maximum(counts, 1), centres)
    beam.flat[flat] = (centres.size - labels).astype(np.uint8)  # ascending index -> top-first k, plus 1
    return beam
