"""Procedural street scenes written in the official KITTI depth-completion layout.

The generator ray-casts analytic primitives (ground plane, yaw-oriented boxes, vertical
cylinders, spheres) with numpy: a street that follows a smooth centreline curve, sidewalk slabs
whose road-facing side is the curb, building facades at varying setbacks, parked cars, poles,
signs and trees under open sky. Every surface carries a texture anchored to the world (or to its
object), built from hashed value noise over several octaves plus box-filtered structured patterns
(windows, bricks, paving, lane markings), and Lambertian shading from a fixed sun. Textures are
pre-filtered by the pixel footprint (octaves finer than ~2 pixels fade to their mean), so
consecutive frames stay photometrically consistent.

A spinning LiDAR is cast from its own origin into the same scene, its hits are projected into the
camera with nearest-return-per-pixel (parallax "see-through" points are kept, as in KITTI), and
the semi-dense ground truth accumulates the 11 scans t-5..t+5 into frame t, keeping only points
whose depth agrees with the visible surface along the camera ray through the point.

Layout, units and conventions: docs/conventions.md. Depth maps are clipped to
``SyntheticConfig.max_depth_m`` (90 m by default; KITTI's ground truth maxes near 85 m).
World frame of the poses: x, z horizontal, y down (ground plane y = 0), the drive starting near the
origin; cameras and LiDAR are rigidly mounted (the car pitches and rolls slightly).
Beam index ``k`` counts LiDAR beams from the top (``k = 0`` at ``elev_max_deg``) downwards.

Modules (one job each):

- ``config``: constants, ``LidarConfig``, ``SyntheticConfig``, intrinsics / crop / mounting helpers
- ``geometry``: rotations, rigid transforms, point-array helpers
- ``noise``: hashed value noise, footprint-filtered fbm, box-filtered stripes and bands
- ``road``: the street centreline (``Road``)
- ``materials``: surface colours of every material and of the ground
- ``scene``: primitives, street furniture, cars, ego trajectory, ``DriveScene``
- ``renderer``: ray casting, culling, shading, ``render_view``, ``surface_depth``
- ``lidar``: the LiDAR sweep model, projection, semi-dense GT accumulation
- ``writer``: the KITTI layout writer, ``generate_dataset``, ``ensure_synthetic_dataset``, ``read_poses``

This package re-exports the public names of those modules.
"""
from .config import (CAMERA_HEIGHT_M, COMPLETE_MARKER, CROP_MULTIPLE, DEFAULT_HW, GENERATOR_VERSION, GT_FRAME_MARGIN,
                     GT_TOLERANCE_MAX_M, GT_TOLERANCE_MIN_M, GT_TOLERANCE_REL, KITTI_DATE_INTRINSICS, KITTI_HW,
                     R_CAM_FROM_VELO, STEREO_BASELINE_M, LidarConfig, SyntheticConfig, camera_offset, crop_window,
                     date_intrinsics, default_lidar, kitti_lidar, lidar_to_camera)
from .lidar import (SCAN_FORWARD_DEG, Scan, accumulate_gt, gt_tolerance, lidar_angles, lidar_directions, lidar_scan,
                    project_nearest)
from .renderer import View, render_view, surface_depth
from .road import Road
from .scene import DriveScene, Prims, build_drive_scene
from .writer import (DriveJob, config_hash, count_see_through, drive_paths, drive_plan, ensure_synthetic_dataset,
                     generate_dataset, generate_drive, measured_densities, read_poses, synthetic_dataset_status)

__all__ = [
    # config
    "CAMERA_HEIGHT_M", "COMPLETE_MARKER", "CROP_MULTIPLE", "DEFAULT_HW", "GENERATOR_VERSION", "GT_FRAME_MARGIN",
    "GT_TOLERANCE_MAX_M", "GT_TOLERANCE_MIN_M", "GT_TOLERANCE_REL", "KITTI_DATE_INTRINSICS", "KITTI_HW",
    "R_CAM_FROM_VELO", "STEREO_BASELINE_M", "LidarConfig", "SyntheticConfig", "camera_offset", "crop_window",
    "date_intrinsics", "default_lidar", "kitti_lidar", "lidar_to_camera",
    # lidar
    "SCAN_FORWARD_DEG", "Scan", "accumulate_gt", "gt_tolerance", "lidar_angles", "lidar_directions", "lidar_scan",
    "project_nearest",
    # renderer, road, scene
    "View", "render_view", "surface_depth", "Road", "DriveScene", "Prims", "build_drive_scene",
    # writer
    "DriveJob", "config_hash", "count_see_through", "drive_paths", "drive_plan", "ensure_synthetic_dataset",
    "generate_dataset", "generate_drive", "measured_densities", "read_poses", "synthetic_dataset_status",
]
