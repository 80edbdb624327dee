"""LiDAR point clouds as inputs of ``--predict``: KITTI Velodyne ``.bin`` scans and ``N x 3`` / ``N x 4`` ``.npy``
arrays (x, y, z [, reflectance] in metres, the LiDAR's frame), projected into the camera as sparse depth maps.

Three calibrations give the 3 x 4 matrix ``P`` from homogeneous LiDAR points to homogeneous pixels (its third
row gives the point's depth in the camera, ``dataloaders.velodyne``):

- a KITTI raw date folder (``calib_cam_to_cam.txt`` + ``calib_velo_to_cam.txt``):
  ``P = P_rect_0X @ R_rect_00 @ T_velo_to_cam`` (the image size is ``S_rect_0X``);
- a KITTI object-benchmark file (``P0..P3``, ``R0_rect``, ``Tr_velo_to_cam``): ``P = P_X @ R0_rect @ Tr_velo_to_cam``;
- any rig: a 4 x 4 (or 3 x 4) LiDAR-to-camera transform ``T`` and the camera's K: ``P = K [I | 0] @ T``.

The projection is ``dataloaders.velodyne.project_velodyne`` (nearest point per pixel), and the depth is rounded
to the 1/256 m steps of a KITTI depth PNG, so that a scan predicts exactly what the PNG that
``scripts/velodyne_to_depth.py`` writes of it predicts.
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dataloaders.calibration import (_require, camera_index, image_size, read_calib_file, read_intrinsics,
                                     velo_to_image)
from dataloaders.depth_io import DEPTH_SCALE, depth_to_uint16, read_intrinsics_txt
from dataloaders.velodyne import load_velodyne_bin, project_velodyne

POINT_SUFFIXES = (".bin", ".npy")


@dataclass(frozen=True)
class LidarProjection:
    """How the points of a LiDAR land in one camera."""
    P: np.ndarray  # 3 x 4: homogeneous LiDAR point (metres) -> homogeneous pixel; third row = camera depth
    K: np.ndarray  # 3 x 3 intrinsics of that camera (for the point clouds --predict writes)
    image_hw: tuple[int, int] | None  # (H, W) the calibration states, else None (take the image's)
    source: str  # the calibration, for messages


def is_point_cloud(path: str | os.PathLike) -> bool:
    return Path(path).suffix.lower() in POINT_SUFFIXES


def _checked(P: np.ndarray, K: np.ndarray, image_hw, source: str) -> LidarProjection:
    if not (np.all(np.isfinite(P)) and np.all(np.isfinite(K))):
        raise ValueError(f"{source}: the LiDAR-to-image matrix is not finite: {np.asarray(P).round(6).tolist()}")
    if not (K[0, 0] > 0 and K[1, 1] > 0):
        raise ValueError(f"{source}: the camera's fx, fy must be > 0, got K = {np.asarray(K).tolist()}")
    return LidarProjection(np.asarray(P, dtype=np.float64), np.asarray(K, dtype=np.float64), image_hw, source)


def read_object_calib(path: str | os.PathLike, camera: str = "image_02") -> LidarProjection:
    """A KITTI object-benchmark calibration file: ``P = P_X @ R0_rect @ Tr_velo_to_cam`` of camera ``image_0X``."""
    try:
        calib = read_calib_file(path)
    except UnicodeDecodeError:
        raise ValueError(f"--calib {path}: not a text calibration file (KITTI object benchmark: P2, R0_rect, "
                         "Tr_velo_to_cam)") from None
    key = f"P{camera_index(camera)}"
    P_cam = _require(calib, key, 12, path).reshape(3, 4)
    rect = np.eye(4)
    rect[:3, :3] = _require(calib, "R0_rect", 9, path).reshape(3, 3)
    velo_to_cam = np.eye(4)
    velo_to_cam[:3, :] = _require(calib, "Tr_velo_to_cam", 12, path).reshape(3, 4)
    return _checked(P_cam @ rect @ velo_to_cam, P_cam[:, :3], None, f"--calib {path} ({key})")


def read_date_calib(folder: str | os.PathLike, camera: str = "image_02") -> LidarProjection:
    """A KITTI raw date folder: ``calib_cam_to_cam.txt`` and ``calib_velo_to_cam.txt``."""
    folder = Path(folder)
    cam_to_cam, velo_to_cam = folder / "calib_cam_to_cam.txt", folder / "calib_velo_to_cam.txt"
    for path in (cam_to_cam, velo_to_cam):
        if not path.is_file():
            raise FileNotFoundError(f"--calib {folder}: no {path.name} (a KITTI raw date folder has "
                                    "calib_cam_to_cam.txt and calib_velo_to_cam.txt)")
    P = velo_to_image(cam_to_cam, velo_to_cam, camera)
    return _checked(P, read_intrinsics(cam_to_cam, camera), image_size(cam_to_cam, camera),
                    f"--calib {folder} ({camera})")


def read_rig_calib(lidar_to_camera: str | os.PathLike, intrinsics: str | os.PathLike) -> LidarProjection:
    """A 4 x 4 (or 3 x 4) LiDAR-to-camera transform in a text file and a 9-number K file."""
    path = Path(lidar_to_camera)
    if not path.is_file():
        raise FileNotFoundError(f"--lidar-to-camera {path}: no such file")
    try:
        values = np.array(path.read_text().split(), dtype=np.float64)
    except (ValueError, UnicodeDecodeError):
        raise ValueError(f"--lidar-to-camera {path}: expected 16 (4 x 4) or 12 (3 x 4) numbers") from None
    if values.size not in (12, 16):
        raise ValueError(f"--lidar-to-camera {path}: expected 16 (4 x 4) or 12 (3 x 4) numbers, found {values.size}")
    T = np.eye(4)
    T[:3, :] = values.reshape(-1, 4)[:3]
    if values.size == 16 and not np.allclose(values.reshape(4, 4)[3], [0, 0, 0, 1]):
        raise ValueError(f"--lidar-to-camera {path}: the last row of a 4 x 4 transform must be 0 0 0 1, "
                         f"got {values.reshape(4, 4)[3].tolist()}")
    K = read_intrinsics_txt(intrinsics)
    return _checked(np.hstack([K, np.zeros((3, 1))]) @ T, K, None, f"--lidar-to-camera {path}")


def lidar_projection(calib: Path | None, lidar_to_camera: Path | None, intrinsics: Path | None,
                     camera: str) -> LidarProjection:
    """The projection the options name (``--calib DATE_DIR|FILE`` or ``--lidar-to-camera FILE --intrinsics K``);
    ValueError / FileNotFoundError naming the option and the file."""
    if calib is not None and lidar_to_camera is not None:
        raise ValueError("--calib and --lidar-to-camera both give the LiDAR's calibration: give one")
    try:
        camera_index(camera)
    except ValueError:
        raise ValueError(f"--camera {camera}: expected image_02 or image_03 (image_00 .. image_03)") from None
    if calib is not None:
        calib = Path(calib)
        if calib.is_dir():
            return read_date_calib(calib, camera)
        if not calib.is_file():
            raise FileNotFoundError(f"--calib {calib}: no such file or folder")
        return read_object_calib(calib, camera)
    if lidar_to_camera is not None:
        if intrinsics is None:
            raise ValueError("--lidar-to-camera needs --intrinsics: the camera's 9-number K file")
        if Path(intrinsics).is_dir():
            raise ValueError(f"--intrinsics {intrinsics}: with --lidar-to-camera, one 9-number K file (not a folder)")
        return read_rig_calib(lidar_to_camera, intrinsics)
    raise ValueError("a point cloud (.bin / .npy) in --sparse needs the LiDAR's calibration: --calib DATE_DIR "
                     "(KITTI raw), --calib FILE (KITTI object benchmark), or --lidar-to-camera FILE with --intrinsics")


def read_points(path: str | os.PathLike) -> np.ndarray:
    """N x 3 / N x 4 float64 points of a ``.bin`` scan or an ``.npy`` array; non-finite points are dropped."""
    path = Path(path)
    if path.suffix.lower() == ".bin":
        points = load_velodyne_bin(path).astype(np.float64)
    else:
        try:
            points = np.load(path, allow_pickle=False)
        except (ValueError, OSError) as exc:
            raise ValueError(f"{path}: not a readable .npy array ({exc})") from None
        real = np.issubdtype(points.dtype, np.floating) or np.issubdtype(points.dtype, np.integer)
        if points.ndim != 2 or points.shape[1] not in (3, 4) or not real:
            raise ValueError(f"{path}: expected N x 3 or N x 4 numbers (x, y, z [, reflectance] in metres), "
                             f"got {points.dtype} of shape {points.shape}")
        points = points.astype(np.float64)
    return points[np.isfinite(points[:, :3]).all(axis=1)]


def point_cloud_depth(path: str | os.PathLike, projection: LidarProjection, image_hw: tuple[int, int]) -> np.ndarray:
    """The sparse depth map of the point cloud ``path`` in an ``image_hw`` image: H x W float32 metres (0 = no
    point), in the 1/256 m steps of a KITTI depth PNG. ValueError when no point lands in the image."""
    points = read_points(path)
    depth = project_velodyne(points, projection.P, image_hw)
    if not (depth > 0).any():
        raise ValueError(f"{path}: none of its {len(points)} points lands in front of the camera inside the "
                         f"{image_hw[0]} x {image_hw[1]} image with {projection.source} (the wrong calibration, "
                         "or an inverted transform?)")
    return depth_to_uint16(depth).astype(np.float32) / DEPTH_SCALE  # as read_depth_png reads the PNG
