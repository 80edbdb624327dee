"""Small rigid-geometry helpers of the synthetic generator: rotations about the world and camera
axes, 4 x 4 rigid transforms and their inverse, row-wise rotation / dot products of point arrays,
and the near plane shared by the camera projections (``_NEAR_Z``)."""
from __future__ import annotations

import math

import numpy as np

_NEAR_Z = 0.05  # metres: near plane for pixel-box culling and projections


def _rot_y(angle: np.ndarray) -> np.ndarray:
    """... x 3 x 3 rotation about the world's vertical (y) axis by ``angle`` radians."""
    c, s = np.cos(angle), np.sin(angle)
    o, z = np.ones_like(c), np.zeros_like(c)
    return np.stack([np.stack([c, z, s], -1), np.stack([z, o, z], -1), np.stack([-s, z, c], -1)], -2)


def _rot_x(angle: float) -> np.ndarray:
    """3 x 3 rotation about the camera x axis (pitch) by ``angle`` radians."""
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _rot_z(angle: float) -> np.ndarray:
    """3 x 3 rotation about the optical (z) axis (roll) by ``angle`` radians."""
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _rigid(R: np.ndarray, t) -> np.ndarray:
    """4 x 4 transform from a 3 x 3 rotation and a translation (metres)."""
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


def _rotate(points: np.ndarray, R: np.ndarray) -> np.ndarray:
    """``R`` (3 x 3) applied to every point of ``points`` (... x 3): ... x 3."""
    # explicit columns: BLAS matmul on n x 3 is slow for non-contiguous R and its threads spin
    # on a shared CPU
    x, y, z = points[..., 0], points[..., 1], points[..., 2]
    return np.stack([R[i, 0] * x + R[i, 1] * y + R[i, 2] * z for i in range(3)], -1)


def _dot3(points: np.ndarray, vec) -> np.ndarray:
    """Row-wise dot product of n x 3 ``points`` with a 3-vector: n."""
    return points[:, 0] * vec[0] + points[:, 1] * vec[1] + points[:, 2] * vec[2]


def _inv_rigid(T: np.ndarray) -> np.ndarray:
    """Inverse of a 4 x 4 rigid transform."""
    R = T[:3, :3]
    return _rigid(R.T, -R.T @ T[:3, 3])

