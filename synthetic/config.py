"""What the synthetic generator produces and the fixed facts it builds on: the dataset constants
(image sizes, camera height, stereo baseline, GT frame margin, crop multiple, KITTI per-date
intrinsics, Velodyne axes, GT tolerances), ``LidarConfig`` and ``SyntheticConfig`` (with their
validation and identity), and the calibration helpers derived from them (per-date intrinsics,
the depth_selection crop window, LiDAR and stereo camera mounting)."""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, replace

import numpy as np

from .geometry import _rigid

GENERATOR_VERSION = "1.0.0"
KITTI_HW = (375, 1242)
DEFAULT_HW = (100, 324)
CAMERA_HEIGHT_M = 1.65
STEREO_BASELINE_M = 0.54
GT_FRAME_MARGIN = 5  # KITTI: ground truth for frames 5..N-6, accumulated from scans t-5..t+5
CROP_MULTIPLE = 32
COMPLETE_MARKER = ".synthetic_kitti_complete"

# KITTI-like rectified intrinsics (fx = fy, cx, cy) at 1242 x 375, one set per recording date.
# 2011_09_26 is KITTI's P_rect_02; the other two are the odometry calibrations recorded on those
# dates. The generator only needs them to differ slightly so that per-date calibration is exercised.
KITTI_DATE_INTRINSICS = {
    "2011_09_26": (721.5377, 609.5593, 172.854),
    "2011_09_30": (707.0912, 601.8873, 183.1104),
    "2011_10_03": (718.856, 607.1928, 185.2157),
}

# Velodyne axes (x forward, y left, z up) -> camera axes (x right, y down, z forward).
R_CAM_FROM_VELO = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])

# Semi-dense GT: a LiDAR point is kept when |z_point - z_surface| < clip(GT_REL * z, GT_MIN, GT_MAX),
# z_surface being the exact depth along the camera ray through the point.
GT_TOLERANCE_REL = 0.02
GT_TOLERANCE_MIN_M = 0.1
GT_TOLERANCE_MAX_M = 0.3


@dataclass(frozen=True)
class LidarConfig:
    """A spinning LiDAR: beams evenly spaced in elevation, a full 360 deg sweep per frame.

    ``mount_cam_xyz`` is the LiDAR origin in image_02 camera coordinates (x right, y down,
    z forward, metres): KITTI's HDL-64E sits 0.27 m behind and 0.08 m above the camera.
    """
    n_beams: int = 64
    elev_max_deg: float = 2.0
    elev_min_deg: float = -24.8
    az_step_deg: float = 0.16
    mount_cam_xyz: tuple[float, float, float] = (0.0, -0.08, -0.27)
    range_noise_m: float = 0.02
    dropout: float = 0.03
    max_range_m: float = 100.0

    def validate(self) -> None:
        """Raise ValueError naming the first bad field."""
        if self.n_beams < 1 or self.n_beams > 255:
            raise ValueError(f"LidarConfig.n_beams must be in 1..255 (uint8 beam index), got {self.n_beams}")
        if not self.elev_max_deg > self.elev_min_deg:
            raise ValueError("LidarConfig.elev_max_deg must be above elev_min_deg")
        if not 0 < self.az_step_deg < 90:
            raise ValueError(f"LidarConfig.az_step_deg must be in (0, 90), got {self.az_step_deg}")
        if not 0 <= self.dropout < 1:
            raise ValueError(f"LidarConfig.dropout must be in [0, 1), got {self.dropout}")


def kitti_lidar() -> LidarConfig:
    """KITTI's Velodyne HDL-64E: 64 beams from +2 deg to -24.8 deg, ~0.16 deg azimuth step at 10 Hz."""
    return LidarConfig()


# Sensor presets (make_synthetic_kitti.py --lidar), beams evenly spaced over each datasheet's vertical field of
# view, azimuth step at 10 Hz; mounted where KITTI's HDL-64E is. The HDL-64E's two laser blocks (1/3 and 1/2 deg
# apart) are approximated by one even spacing, as everywhere in this world.
LIDAR_PRESETS = {
    "hdl64e": LidarConfig(),  # Velodyne HDL-64E (KITTI): +2 .. -24.8 deg, 64 lines
    "hdl32e": LidarConfig(n_beams=32, elev_max_deg=10.67, elev_min_deg=-30.67, az_step_deg=0.16),  # 1.33 deg
    "vlp16": LidarConfig(n_beams=16, elev_max_deg=15.0, elev_min_deg=-15.0, az_step_deg=0.2),  # VLP-16: 2 deg
    "os1_64": LidarConfig(n_beams=64, elev_max_deg=16.6, elev_min_deg=-16.6, az_step_deg=0.35),  # Ouster OS1-64
}


def default_lidar(height: int, width: int) -> LidarConfig:
    """The LiDAR for an image of ``height x width`` pixels.

    At KITTI's size it is the HDL-64E. Smaller images get fewer beams (32 from 80 rows, else 16)
    over the same elevation range, and an azimuth step chosen so that (scan-line spacing in
    pixels) x (point spacing in pixels) equals KITTI's at full size: the sparse image then has
    KITTI's pixel density and scan lines a few pixels apart.
    """
    ref = kitti_lidar()
    if (height, width) == KITTI_HW:
        return ref
    fx_ref = KITTI_DATE_INTRINSICS["2011_09_26"][0]
    n_beams = 64 if height >= 300 else 32 if height >= 80 else 16
    elev_span = math.radians(ref.elev_max_deg - ref.elev_min_deg)
    line_px_ref = fx_ref * elev_span / (ref.n_beams - 1)
    point_px_ref = fx_ref * math.radians(ref.az_step_deg)
    fy = fx_ref * height / KITTI_HW[0]
    fx = fx_ref * width / KITTI_HW[1]
    line_px = fy * elev_span / (n_beams - 1)
    point_px = line_px_ref * point_px_ref / line_px
    az_step = round(math.degrees(point_px / fx), 4)
    return replace(ref, n_beams=n_beams, az_step_deg=az_step)


@dataclass(frozen=True)
class SyntheticConfig:
    """What to generate. ``workers`` only sets parallelism: it never changes a byte of the output."""
    n_drives: int = 10
    n_frames: int = 60
    height: int = DEFAULT_HW[0]
    width: int = DEFAULT_HW[1]
    seed: int = 0
    moving_cars: int = 0
    stereo: bool = False
    velodyne_bin: bool = False
    lidar: LidarConfig | None = None  # None: default_lidar(height, width)
    val_fraction: float = 0.2
    n_dates: int = 3
    max_depth_m: float = 90.0
    scene_range_m: float = 120.0
    workers: int = 2

    def resolved_lidar(self) -> LidarConfig:
        """``lidar``, or the default LiDAR for this image size."""
        return self.lidar if self.lidar is not None else default_lidar(self.height, self.width)

    def validate(self) -> None:
        """Raise ValueError naming the first bad field."""
        if self.n_drives < 2:
            raise ValueError(f"SyntheticConfig.n_drives must be >= 2 (train and val drives), got {self.n_drives}")
        if self.n_frames < 2 * GT_FRAME_MARGIN + 2:
            raise ValueError(f"SyntheticConfig.n_frames must be >= {2 * GT_FRAME_MARGIN + 2} "
                             f"(ground truth exists for frames 5..N-6), got {self.n_frames}")
        if self.height < CROP_MULTIPLE or self.width < CROP_MULTIPLE:
            raise ValueError(f"SyntheticConfig height/width must be >= {CROP_MULTIPLE}, "
                             f"got {self.height} x {self.width}")
        if not 0 < self.val_fraction < 1:
            raise ValueError(f"SyntheticConfig.val_fraction must be in (0, 1), got {self.val_fraction}")
        if not 1 <= self.n_dates <= len(KITTI_DATE_INTRINSICS):
            raise ValueError(f"SyntheticConfig.n_dates must be in 1..{len(KITTI_DATE_INTRINSICS)}")
        if self.moving_cars < 0:
            raise ValueError(f"SyntheticConfig.moving_cars must be >= 0, got {self.moving_cars}")
        if not 0 < self.max_depth_m <= 255:
            raise ValueError(f"SyntheticConfig.max_depth_m must be in (0, 255] (uint16 PNG), got {self.max_depth_m}")
        if self.workers < 1:
            raise ValueError(f"SyntheticConfig.workers must be >= 1, got {self.workers}")
        self.resolved_lidar().validate()

    def identity(self) -> dict:
        """Everything that determines the output bytes (not ``workers``), lidar resolved."""
        out = asdict(replace(self, lidar=self.resolved_lidar()))
        out.pop("workers")
        out["generator_version"] = GENERATOR_VERSION
        return out



def date_intrinsics(date: str, image_hw: tuple[int, int]) -> np.ndarray:
    """3 x 3 K of ``date``'s rectified camera resized from 1242 x 375 to ``image_hw`` (H, W)."""
    # Imported here: inverse_warp pulls in torch, which the spawned generator workers never need.
    from inverse_warp import resize_intrinsics
    if date not in KITTI_DATE_INTRINSICS:
        raise ValueError(f"unknown date {date!r}; known: {sorted(KITTI_DATE_INTRINSICS)}")
    f, cx, cy = KITTI_DATE_INTRINSICS[date]
    K = np.array([[f, 0.0, cx], [0.0, f, cy], [0.0, 0.0, 1.0]])
    return resize_intrinsics(K, image_hw[0] / KITTI_HW[0], image_hw[1] / KITTI_HW[1])


def crop_window(image_hw: tuple[int, int]) -> tuple[int, int, int, int]:
    """KITTI's depth_selection crop: (top, left, height, width), bottom-aligned and horizontally
    centred, height and width the largest multiples of 32 that fit."""
    h, w = image_hw
    hc, wc = (h // CROP_MULTIPLE) * CROP_MULTIPLE, (w // CROP_MULTIPLE) * CROP_MULTIPLE
    return h - hc, (w - wc) // 2, hc, wc


def lidar_to_camera(lidar: LidarConfig) -> np.ndarray:
    """4 x 4 ``T_velo_to_cam``: velodyne-frame points (x fwd, y left, z up) -> image_02 camera frame."""
    return _rigid(R_CAM_FROM_VELO, np.asarray(lidar.mount_cam_xyz, dtype=np.float64))


def camera_offset(camera: int) -> np.ndarray:
    """4 x 4 ``T_{cam02 -> cam0X}``: image_03 is STEREO_BASELINE_M to the right of image_02."""
    if camera == 2:
        return np.eye(4)
    if camera == 3:
        return _rigid(np.eye(3), [-STEREO_BASELINE_M, 0.0, 0.0])
    raise ValueError(f"camera must be 2 or 3, got {camera}")

