"""The PnP poses of a raw drive checked against its own LiDAR (for drives without OXTS); prints JSON.

For windows of ``--window`` frames (start, start + window) on each drive of a KITTI raw tree
(``<date>/<drive>_sync/{image_0X,velodyne_points}/data`` + the date's calibration, as
``main.py --data-layout kitti_raw`` reads it):
  - ``pnp``: the PnP poses of the steps start -> start + step -> ... -> start + window (the training
    loader's estimator and settings, on each frame's projected LiDAR), chained;
  - ``icp``: point-to-plane ICP of the start scan onto the end scan (``dataloaders/lidar_icp.py``,
    ground and points beyond 50 m left out), started from the chained PnP pose;
  - their translation lengths, ratio and rotation difference; and ICP over a single step for
    comparison (at a short baseline the scan rings line up and ICP itself comes out short).
A chained PnP translation that is consistently longer or shorter than ICP's over the windows is a
scale error of the poses that the photometric loss would turn into a depth error of the same size.

Example (the Udacity drive as a raw tree RAW; ~1 min):
    python scripts/check_pose_lidar.py --raw-folder RAW --window 12 --step 3 --stride 4
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

from dataloaders.calibration import (read_intrinsics, read_projection, read_rect_00, read_rigid,  # noqa: E402
                                     velo_to_image)
from dataloaders.depth_io import read_rgb  # noqa: E402
from dataloaders.lidar_icp import icp_point_to_plane, range_filter  # noqa: E402
from dataloaders.pose_estimator import METHODS, PoseEstimator, rotation_angle_deg  # noqa: E402
from dataloaders.raw_loader import find_raw_drives  # noqa: E402
from dataloaders.velodyne import load_velodyne_bin, project_velodyne  # noqa: E402
from scripts.evaluate_pose import finite_or_none  # noqa: E402
from scripts.experiment_utils import write_json  # noqa: E402


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--raw-folder", type=Path, required=True, help="KITTI raw tree, date folder or drive folder")
    parser.add_argument("--camera", default="image_02")
    parser.add_argument("--method", choices=METHODS, default="sift", help="PnP feature type")
    parser.add_argument("--window", type=int, default=12, help="frames between a window's two scans")
    parser.add_argument("--step", type=int, default=3, help="frames per chained PnP pose (the loader's pairs: 1-3)")
    parser.add_argument("--stride", type=int, default=4, help="frames between window starts")
    parser.add_argument("--out", type=Path, help="also write the JSON summary here")
    args = parser.parse_args(argv)
    if args.out is not None:  # before the windows are computed, not after
        import helper
        try:
            helper.check_output_file(args.out, "--out")
        except helper.WriteError as exc:
            parser.error(str(exc))
    if args.step < 1 or args.window < args.step or args.window % args.step:
        parser.error(f"--window ({args.window}) must be a positive multiple of --step ({args.step})")
    if args.stride < 1:
        parser.error(f"--stride must be >= 1, got {args.stride}")
    if not args.raw_folder.is_dir():
        parser.error(f"--raw-folder {args.raw_folder}: no such folder")
    return args


def camera_from_velodyne(calib_dir: Path, camera: str) -> np.ndarray:
    """4 x 4 ``T_cam_velo``: Velodyne point -> the rectified ``camera``'s frame (metres).

    ``P_rect_0X = K [I | K^-1 p]``, so the rectified camera sits at ``K^-1 p`` from rectified camera 0.
    """
    cam_to_cam = calib_dir / "calib_cam_to_cam.txt"
    P = read_projection(cam_to_cam, camera)
    offset = np.eye(4)
    offset[:3, 3] = np.linalg.solve(P[:, :3], P[:, 3])
    return offset @ read_rect_00(cam_to_cam) @ read_rigid(calib_dir / "calib_velo_to_cam.txt")


class DriveFrames:
    """Images, scans and projected LiDAR of one raw drive, read on demand."""

    def __init__(self, drive, camera: str):
        self.image_dir = drive.folder / camera / "data"
        self.scan_dir = drive.folder / "velodyne_points" / "data"
        if not self.scan_dir.is_dir():
            raise FileNotFoundError(f"{self.scan_dir}: no Velodyne scans (the check needs velodyne_points/data)")
        images = {int(p.stem) for p in self.image_dir.glob("*.png")}
        self.frames = sorted(images & {int(p.stem) for p in self.scan_dir.glob("*.bin")})
        cam_to_cam = drive.calib_dir / "calib_cam_to_cam.txt"
        self.K = read_intrinsics(cam_to_cam, camera)
        self.T_cam_velo = camera_from_velodyne(drive.calib_dir, camera)
        self.P_velo_to_img = velo_to_image(cam_to_cam, drive.calib_dir / "calib_velo_to_cam.txt", camera)  # the loader's
        self._step_poses: dict[tuple[int, int], np.ndarray | None] = {}

    def scan(self, frame: int) -> np.ndarray:
        return load_velodyne_bin(self.scan_dir / f"{frame:010d}.bin")

    def rgb(self, frame: int) -> np.ndarray:
        return read_rgb(self.image_dir / f"{frame:010d}.png")

    def depth(self, frame: int, image_hw: tuple[int, int]) -> np.ndarray:
        return project_velodyne(self.scan(frame), self.P_velo_to_img, image_hw)

    def pnp(self, estimator: PoseEstimator, cur: int, near: int) -> np.ndarray | None:
        """PnP ``T_{cur->near}`` (camera frame), None on failure; computed once per pair (windows overlap)."""
        if (cur, near) not in self._step_poses:
            rgb = self.rgb(cur)
            result = estimator.estimate(rgb, self.depth(cur, rgb.shape[:2]), self.rgb(near), self.K)
            self._step_poses[cur, near] = result.T if result.success else None
        return self._step_poses[cur, near]


def step_poses(frames: DriveFrames, estimator: PoseEstimator, start: int, window: int,
               step: int) -> list[np.ndarray] | None:
    """The PnP poses ``T_{f->f+step}`` (camera frame) for f = start, start + step, ..; None if one failed."""
    poses = [frames.pnp(estimator, cur, cur + step) for cur in range(start, start + window, step)]
    return None if any(T is None for T in poses) else poses


def icp_camera(frames: DriveFrames, source: int, target: int, T_init_cam: np.ndarray):
    """ICP of scan ``source`` onto scan ``target`` in the Velodyne frame, returned in the camera frame."""
    A = frames.T_cam_velo
    result = icp_point_to_plane(range_filter(frames.scan(source)), range_filter(frames.scan(target)),
                                np.linalg.inv(A) @ T_init_cam @ A)
    return A @ result.T @ np.linalg.inv(A), result


def check_drive(frames: DriveFrames, estimator: PoseEstimator, args: argparse.Namespace) -> list[dict]:
    available = set(frames.frames)
    rows = []
    for start in frames.frames[::args.stride]:
        if not all(f in available for f in range(start, start + args.window + 1, args.step)):
            continue
        poses = step_poses(frames, estimator, start, args.window, args.step)
        if poses is None:
            rows.append({"start": start, "end": start + args.window, "pnp_failed": True})
            continue
        T_pnp = np.linalg.multi_dot([np.eye(4)] + poses[::-1])  # T_{n-1} ... T_1 T_0
        try:
            T_icp, icp = icp_camera(frames, start, start + args.window, T_pnp)
            T_icp_step, _ = icp_camera(frames, start, start + args.step, poses[0])
        except ValueError as error:  # the scans do not overlap at the PnP pose: PnP is far off
            rows.append({"start": start, "end": start + args.window, "pnp_failed": False, "icp_failed": str(error)})
            continue
        pnp_m, icp_m = float(np.linalg.norm(T_pnp[:3, 3])), float(np.linalg.norm(T_icp[:3, 3]))
        rows.append({"start": start, "end": start + args.window, "pnp_failed": False,
                     "pnp_translation_m": pnp_m, "icp_translation_m": icp_m,
                     "ratio_pnp_to_icp": pnp_m / icp_m if icp_m > 0 else float("nan"),
                     "rotation_difference_deg": rotation_angle_deg(T_pnp[:3, :3] @ T_icp[:3, :3].T),
                     "icp_rms_m": icp.rms_m, "icp_pairs": icp.n_pairs, "icp_converged": icp.converged,
                     "step_pnp_translation_m": float(np.linalg.norm(poses[0][:3, 3])),
                     "step_icp_translation_m": float(np.linalg.norm(T_icp_step[:3, 3]))})
    return rows


def summarise(rows: list[dict]) -> dict:
    ok = [r for r in rows if not r["pnp_failed"] and "icp_failed" not in r]
    ratios = np.array([r["ratio_pnp_to_icp"] for r in ok])
    step_ratios = np.array([r["step_pnp_translation_m"] / r["step_icp_translation_m"] for r in ok])
    counts = {"n_windows": len(rows), "n_pnp_failed": sum(r["pnp_failed"] for r in rows),
              "n_icp_failed": sum("icp_failed" in r for r in rows)}
    if not len(ratios):
        return counts
    return {**counts,
            "median_ratio_pnp_to_icp": float(np.median(ratios)),
            "min_ratio": float(ratios.min()), "max_ratio": float(ratios.max()),
            "median_rotation_difference_deg": float(np.median([r["rotation_difference_deg"] for r in ok])),
            "median_step_ratio_pnp_to_icp": float(np.median(step_ratios))}


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    try:
        drives = find_raw_drives(args.raw_folder)
        estimator = PoseEstimator(args.method)
        summary = {"window": args.window, "step": args.step, "method": args.method, "drives": {}}
        for drive in drives:
            frames = DriveFrames(drive, args.camera)
            rows = check_drive(frames, estimator, args)
            summary["drives"][drive.name] = dict(summarise(rows), windows=rows)
    except (FileNotFoundError, ValueError) as error:
        print(f"check_pose_lidar.py: error: {error}", file=sys.stderr)
        return 2
    summary = finite_or_none(summary)
    print(json.dumps(summary, indent=2, allow_nan=False))
    if args.out is not None:
        write_json(args.out, summary)
    return 0


if __name__ == "__main__":
    sys.exit(main())
