"""Point-to-plane ICP between two LiDAR scans: a metric motion reference for drives without OXTS.

Used by ``scripts/check_pose_lidar.py`` to check the PnP poses (``dataloaders/pose_estimator.py``) of a
raw drive against the LiDAR itself. Conventions: points are N x 3 float metres in one sensor frame;
``T`` is the 4 x 4 rigid transform taking source-scan points into the target scan's frame,
``X_target = R X_source + t`` (so with source = the current frame's scan and target = the nearby
frame's, it is ``T_{cur->near}`` in that sensor's frame; docs/conventions.md).

Why the check uses windows of several frames: between consecutive scans of a slow drive the
Velodyne's scan rings sit at nearly the same place relative to the sensor, so nearest-neighbour
pairs partly match a ring to itself and ICP under-estimates the motion (on the Udacity drive, about a
fifth short over one frame, 4-5 % over three). Over 12 frames (1-3 m) the rings no longer line up and the
estimate settles (``scripts/check_pose_lidar.py``, docs/poses.md).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from dataloaders.pose_estimator import pose_from_rvec


@dataclass
class IcpResult:
    """Outcome of ``icp_point_to_plane``.

    Attributes:
        T: 4 x 4 float64 source -> target transform (metres).
        n_pairs: point pairs used in the last iteration.
        rms_m: root mean square point-to-plane distance of those pairs, metres.
        n_iterations: iterations run.
        converged: the last update moved less than the tolerance.
    """
    T: np.ndarray
    n_pairs: int
    rms_m: float
    n_iterations: int
    converged: bool


def range_filter(points: np.ndarray, min_range: float = 3.0, max_range: float = 50.0,
                 min_z: float | None = -1.3) -> np.ndarray:
    """The points of an N x 3 (or N x 4) scan worth aligning, as M x 3 float64.

    Near returns hit the car itself, far ones are sparse; ``min_z`` (metres, sensor frame) drops the
    ground, whose scan rings move with the sensor and pull ICP towards no motion. None keeps it.
    """
    points = np.asarray(points, dtype=np.float64)[:, :3]
    distance = np.linalg.norm(points, axis=1)
    keep = (distance > min_range) & (distance < max_range)
    if min_z is not None:
        keep &= points[:, 2] > min_z
    return points[keep]


def point_normals(points: np.ndarray, tree: cKDTree, n_neighbours: int = 10,
                  planarity: float = 4.0) -> tuple[np.ndarray, np.ndarray]:
    """Unit normals of an N x 3 cloud from its ``n_neighbours`` nearest points.

    Returns:
        (N x 3 normals, N bool ``planar``: the middle eigenvalue of the neighbourhood's covariance is
        at least ``planarity`` x the smallest, i.e. the normal is well defined).
    """
    _, index = tree.query(points, k=n_neighbours)
    neighbours = points[index] - points[index].mean(axis=1, keepdims=True)
    covariance = np.einsum("nki,nkj->nij", neighbours, neighbours)
    eigenvalues, eigenvectors = np.linalg.eigh(covariance)
    return eigenvectors[:, :, 0], eigenvalues[:, 1] > planarity * eigenvalues[:, 0]


def icp_point_to_plane(source: np.ndarray, target: np.ndarray, T_init: np.ndarray | None = None,
                       max_iterations: int = 50, max_distance: float = 0.5, huber_m: float = 0.05,
                       tolerance: float = 1e-7) -> IcpResult:
    """Align ``source`` to ``target`` by Gauss-Newton on point-to-plane distances.

    Args:
        source: N x 3 metres (source frame).
        target: M x 3 metres (target frame).
        T_init: 4 x 4 starting source -> target transform (identity if None).
        max_iterations: Gauss-Newton steps at most.
        max_distance: pairs farther apart than this (metres) after the current transform are ignored.
        huber_m: Huber scale of the point-to-plane residuals, metres (robust to moving objects).
        tolerance: stop when the update (rotation vector, translation) has a smaller norm.
    Returns:
        IcpResult. Raises ValueError when fewer than 6 pairs remain (no rigid motion is defined).
    """
    source = np.asarray(source, dtype=np.float64)
    target = np.asarray(target, dtype=np.float64)
    tree = cKDTree(target)
    normals, planar = point_normals(target, tree)
    T = np.eye(4) if T_init is None else np.array(T_init, dtype=np.float64)
    converged, residual, iteration = False, np.zeros(0), 0
    for iteration in range(1, max_iterations + 1):
        moved = source @ T[:3, :3].T + T[:3, 3]
        distance, index = tree.query(moved, distance_upper_bound=max_distance)
        pair = np.isfinite(distance)
        pair[pair] = planar[index[pair]]
        if pair.sum() < 6:
            raise ValueError(f"ICP: {int(pair.sum())} point pairs within {max_distance} m; the scans do not "
                             "overlap at this starting pose")
        p, q, n = moved[pair], target[index[pair]], normals[index[pair]]
        residual = np.einsum("ni,ni->n", p - q, n)
        jacobian = np.hstack([np.cross(p, n), n])  # d residual / d (rotation vector, translation)
        weight = 1.0 / np.maximum(1.0, np.abs(residual) / huber_m)
        hessian = jacobian.T @ (jacobian * weight[:, None])
        update = -np.linalg.solve(hessian, jacobian.T @ (weight * residual))
        T = pose_from_rvec(update[:3], update[3:]) @ T
        if np.linalg.norm(update) < tolerance:
            converged = True
            break
    return IcpResult(T=T, n_pairs=int(len(residual)), rms_m=float(np.sqrt(np.mean(residual ** 2))),
                     n_iterations=iteration, converged=converged)
