"""The spinning LiDAR model: beam / azimuth layout, cone culling, one sweep with range noise,
dropouts and reflectance (``Scan`` / ``lidar_scan``), nearest-return projection into a camera,
and KITTI-style semi-dense ground truth accumulated from nearby scans (``accumulate_gt``)."""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .config import GT_TOLERANCE_MAX_M, GT_TOLERANCE_MIN_M, GT_TOLERANCE_REL, LidarConfig, lidar_to_camera
from .geometry import _NEAR_Z, _dot3, _rotate
from .renderer import _HIT_SKY, View, _albedo, _cast, _expand_rects, surface_depth
from .road import Road
from .scene import Prims


@dataclass
class Scan:
    """One LiDAR sweep: hit points in world (n x 3) and velodyne (n x 3) metres, beam index (n),
    ``forward`` (n bool: azimuth within SCAN_FORWARD_DEG, the part used for depth maps) and
    reflectance (n, 0..1; only when requested)."""
    world: np.ndarray
    velo: np.ndarray
    beam: np.ndarray
    forward: np.ndarray
    reflectance: np.ndarray | None


# Only returns within +-SCAN_FORWARD_DEG of straight ahead enter the depth maps (the rest can only
# project into a camera 5 frames earlier at its extreme sides); the full sweep is cast only for
# velodyne .bin files. Noise and dropouts are drawn for the full sweep either way, so every other
# file is identical with or without .bin output.
SCAN_FORWARD_DEG = 110.0


def lidar_angles(lidar: LidarConfig, phase: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
    """Beam elevations (n_beams, radians, beam 0 on top) and azimuths (n_az, radians, 0 = ahead,
    + left) of a sweep whose firings sit ``phase`` (0..1) azimuth steps past the grid lines."""
    n_az = int(round(360.0 / lidar.az_step_deg))
    elev = np.radians(np.linspace(lidar.elev_max_deg, lidar.elev_min_deg, lidar.n_beams))
    return elev, -np.pi + (np.arange(n_az) + phase) * (2 * np.pi / n_az)


def lidar_directions(lidar: LidarConfig, phase: float = 0.5) -> np.ndarray:
    """Unit ray directions in the velodyne frame (n_beams * n_az x 3, beam-major)."""
    elev, az = lidar_angles(lidar, phase)
    e, a = np.meshgrid(elev, az, indexing="ij")
    return np.stack([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)], -1).reshape(-1, 3)


def _lidar_pairs(prims: Prims, origin: np.ndarray, R_wv: np.ndarray, lidar: LidarConfig,
                 phase: float) -> tuple[np.ndarray, np.ndarray]:
    """(sweep ray index (beam-major), primitive index) pairs for the rays inside each primitive's
    bounding-sphere cone as seen from the LiDAR, for the sweep firing at ``phase``."""
    elev, az = lidar_angles(lidar, phase)
    n_beams, n_az = len(elev), len(az)
    step = 2 * np.pi / n_az
    el_step = max(abs(elev[0] - elev[-1]) / max(n_beams - 1, 1), 1e-9)
    c = _rotate(prims.centre - origin, R_wv.T)
    r = np.linalg.norm(prims.half, axis=1)
    d_h = np.hypot(c[:, 0], c[:, 1])
    d_3 = np.linalg.norm(c, axis=1)
    alpha = np.arcsin(np.minimum(r / np.maximum(d_h, 1e-9), 1.0))
    beta = np.arcsin(np.minimum(r / np.maximum(d_3, 1e-9), 1.0))
    az_c, el_c = np.arctan2(c[:, 1], c[:, 0]), np.arctan2(c[:, 2], d_h)
    around = d_h <= r  # the LiDAR's vertical axis passes through the bounding sphere
    c0 = np.where(around, 0, np.floor((az_c - alpha + np.pi) / step - phase)).astype(np.int64)
    c1 = np.where(around, n_az - 1, np.ceil((az_c + alpha + np.pi) / step - phase)).astype(np.int64)
    c1 = np.minimum(c1, c0 + n_az - 1)
    inside = d_3 <= r
    b0 = np.where(inside, 0, np.maximum(0, np.floor((elev[0] - el_c - beta) / el_step))).astype(np.int64)
    b1 = np.ceil((elev[0] - el_c + beta) / el_step)
    b1 = np.where(inside, n_beams - 1, np.minimum(n_beams - 1, b1)).astype(np.int64)
    live = np.nonzero(d_3 - r < lidar.max_range_m)[0]
    rect, beam, col = _expand_rects(b0[live], b1[live], c0[live], c1[live])
    return beam * n_az + np.mod(col, n_az), live[rect]


def lidar_scan(prims: Prims, road: Road, T_wc: np.ndarray, lidar: LidarConfig, rng: np.random.Generator,
               full_sweep: bool, s_guess: float) -> Scan:
    """Cast one sweep from the LiDAR origin (mounted per ``lidar.mount_cam_xyz`` on the camera
    with pose ``T_wc``): Gaussian range noise, random dropouts, no return from the sky or beyond
    max range. Without ``full_sweep`` only the forward part (SCAN_FORWARD_DEG) is cast and no
    reflectance is computed."""
    T_wv = T_wc @ lidar_to_camera(lidar)
    origin, R_wv = T_wv[:3, 3], T_wv[:3, :3]
    # the spin is not locked to the frame clock: each sweep fires at its own azimuth phase, so
    # accumulated scans fill the columns between firings (as KITTI's do)
    phase = float(rng.random())
    elev, az = lidar_angles(lidar, phase)
    n_az = len(az)
    dirs_v = lidar_directions(lidar, phase)
    noise = rng.normal(0.0, lidar.range_noise_m, len(dirs_v))
    dropped = rng.random(len(dirs_v)) < lidar.dropout
    forward_cols = np.abs(az) <= math.radians(SCAN_FORWARD_DEG)
    columns = np.arange(n_az) if full_sweep else np.nonzero(forward_cols)[0]
    rays = (np.arange(len(elev))[:, None] * n_az + columns[None, :]).ravel()
    pair_ray, pair_prim = _lidar_pairs(prims, origin, R_wv, lidar, phase)
    lookup = np.full(len(dirs_v), -1)  # sweep ray index -> index among the rays cast
    lookup[rays] = np.arange(len(rays))
    pair_ray = lookup[pair_ray]
    cast = np.nonzero(pair_ray >= 0)[0]
    dirs_w = _rotate(dirs_v[rays], R_wv)
    t, hit = _cast(origin, dirs_w, prims, pair_ray[cast], pair_prim[cast])
    keep = np.nonzero((hit != _HIT_SKY) & (t <= lidar.max_range_m) & ~dropped[rays])[0]
    ray_id = rays[keep]
    rng_m = t[keep] + noise[ray_id]
    velo = dirs_v[ray_id] * rng_m[:, None]
    reflectance = None
    if full_sweep:
        P = origin + dirs_w[keep] * t[keep, None]
        foot = t[keep] * math.radians(lidar.az_step_deg)
        reflectance = _dot3(_albedo(P, hit[keep], prims, road, foot, s_guess), (0.299, 0.587, 0.114))
    return Scan(origin + dirs_w[keep] * rng_m[:, None], velo, ray_id // n_az, forward_cols[ray_id % n_az], reflectance)


def project_nearest(points_cam: np.ndarray, values: list[np.ndarray], K: np.ndarray,
                    image_hw: tuple[int, int]) -> tuple[np.ndarray, list[np.ndarray], np.ndarray]:
    """Project camera-frame points (n x 3 metres) with nearest return per pixel.

    Returns the depth image (H x W metres, 0 = none), the per-pixel value of the winning point for
    each array in ``values`` (H x W each, 0 where none) and the indices of the winning points.
    """
    h, w = image_hw
    z = points_cam[:, 2]
    front = np.nonzero(z > _NEAR_Z)[0]
    zf = z[front]
    ui = np.floor(K[0, 0] * points_cam[front, 0] / zf + K[0, 2] + 0.5).astype(np.int64)
    vi = np.floor(K[1, 1] * points_cam[front, 1] / zf + K[1, 2] + 0.5).astype(np.int64)
    inside = (ui >= 0) & (ui < w) & (vi >= 0) & (vi < h)
    front, zf, lin = front[inside], zf[inside], (vi * w + ui)[inside]
    order = np.lexsort((zf, lin))
    _, first = np.unique(lin[order], return_index=True)
    win = front[order[first]]
    pix = lin[order[first]]
    depth = np.zeros(h * w)
    depth[pix] = z[win]
    maps = []
    for val in values:
        m = np.zeros(h * w, dtype=val.dtype)
        m[pix] = val[win]
        maps.append(m.reshape(h, w))
    return depth.reshape(h, w), maps, win


def gt_tolerance(z: np.ndarray) -> np.ndarray:
    """Largest |z_point - z_surface| (metres) for a LiDAR point to enter the semi-dense GT."""
    return np.clip(GT_TOLERANCE_REL * z, GT_TOLERANCE_MIN_M, GT_TOLERANCE_MAX_M)


def accumulate_gt(scans: list[Scan], view: View, max_depth_m: float) -> np.ndarray:
    """KITTI-style semi-dense GT (H x W metres): the scans' points seen from the camera of
    ``view``, kept where they agree with the exact visible surface along the camera ray through
    them, nearest per pixel, clipped to ``max_depth_m``."""
    h, w = view.depth.shape
    T_wc, K = view.T_wc, view.K
    pts = np.concatenate([s.world[s.forward] for s in scans])
    cam = _rotate(pts - T_wc[:3, 3], T_wc[:3, :3].T)
    z = cam[:, 2]
    front = z > _NEAR_Z
    cam, z = cam[front], z[front]
    u = K[0, 0] * cam[:, 0] / z + K[0, 2]
    v = K[1, 1] * cam[:, 1] / z + K[1, 2]
    inside = (u > -0.5) & (u < w - 0.5) & (v > -0.5) & (v < h - 0.5) & (z <= max_depth_m)
    cam, z, u, v = cam[inside], z[inside], u[inside], v[inside]
    z_surf = surface_depth(view, u, v)
    agree = np.abs(z - z_surf) < gt_tolerance(z_surf)
    depth, _, _ = project_nearest(cam[agree], [], K, (h, w))
    return depth
