"""Accuracy and speed of the PnP pose estimator; prints a JSON summary.

Three parts, each run when its data is given:
  - ``--data-folder``: synthetic KITTI-layout set (docs/conventions.md) with exact camera-to-world poses
    in ``synthetic_extras/<drive>/poses_<camera>.txt``; pairs (frame, frame +- offset).
  - ``--realdata``: real KITTI raw frames with OXTS packets and PackNet-style LiDAR
    (``<date>/<drive>/proj_depth/velodyne/<camera>/<frame>.npz``, key ``velodyne_depth``), e.g.
    ``../shared/realdata/packnet_kitti_tiny``; pairs (frame, frame + offset) against the OXTS motion in
    the camera frame, both from the GPS fixes (KITTI devkit) and from the integrated velocities.
  - timing: median seconds per pair at 352 x 1216 (real frames cropped like the depth-completion
    benchmark), for SIFT and ORB.

Example:
    python scripts/evaluate_pose.py --data-folder /data/synthetic --realdata ../shared/realdata/packnet_kitti_tiny
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import cv2  # noqa: E402
import numpy as np  # noqa: E402

from dataloaders.calibration import read_intrinsics  # noqa: E402
from dataloaders.depth_io import read_depth_png, read_rgb  # noqa: E402
from dataloaders.oxts import (camera_poses_from_oxts, camera_poses_from_oxts_velocity,  # noqa: E402
                             oxts_packet_files)
from dataloaders.pose_estimator import (METHODS, PoseEstimator, PoseResult, pose_errors,  # noqa: E402
                                        relative_pose_from_absolute, rotation_angle_deg)
from synthetic import read_poses  # noqa: E402

SYNTHETIC_CRITERIA = {"success_rate_min": 0.95, "median_rot_err_deg_max": 0.2,
                      "median_trans_err_rel_max": 0.03}
TIMING_HW = (352, 1216)


@dataclass
class Frame:
    """Paths of one frame: rgb (PNG) and sparse depth (PNG or npz; None for a nearby frame)."""
    rgb: Path
    depth: Path | None


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data-folder", type=Path, help="synthetic KITTI-layout root")
    parser.add_argument("--raw-folder", type=Path, help="raw tree (default DATA_FOLDER/kitti_raw)")
    parser.add_argument("--realdata", type=Path, help="folder of <date>/<drive> real frames with oxts/")
    parser.add_argument("--offsets", type=int, nargs="+", default=[1, 2, 3], help="frame offsets of the pairs")
    parser.add_argument("--method", choices=METHODS, default="sift", help="feature type for the accuracy runs")
    parser.add_argument("--camera", default="image_02")
    parser.add_argument("--min-inliers", type=int, default=None,
                        help="PoseEstimator min_inliers (default: the estimator's)")
    parser.add_argument("--max-pairs", type=int, default=60, help="synthetic pairs evaluated (spread evenly)")
    parser.add_argument("--both-directions", action="store_true", help="real data: also (frame + o, frame)")
    parser.add_argument("--timing-pairs", type=int, default=6, help="pairs timed per method (0: no timing)")
    parser.add_argument("--out", type=Path, help="also write the JSON summary here")
    args = parser.parse_args(argv)
    if args.data_folder is None and args.realdata is None:
        parser.error("give --data-folder and/or --realdata")
    if any(o <= 0 for o in args.offsets):
        parser.error(f"--offsets must be positive, got {args.offsets}")
    return args


def make_estimator(method: str, args: argparse.Namespace) -> PoseEstimator:
    if args.min_inliers is None:
        return PoseEstimator(method)
    return PoseEstimator(method, min_inliers=args.min_inliers)


def read_npz_depth(path: Path) -> np.ndarray:
    """PackNet LiDAR npz (key ``velodyne_depth``) -> H x W float32 metres."""
    with np.load(path) as data:
        if "velodyne_depth" not in data:
            raise ValueError(f"{path}: no 'velodyne_depth' array (keys: {list(data.keys())})")
        return data["velodyne_depth"].astype(np.float32)


def read_depth(path: Path) -> np.ndarray:
    return read_npz_depth(path) if path.suffix == ".npz" else read_depth_png(path)


def summarise(records: list[dict], offsets: list[int]) -> dict:
    """Success rate and error statistics (over successful pairs) overall and per offset."""
    def stats(rows):
        ok = [r for r in rows if r["success"]]
        out = {"n_pairs": len(rows), "success_rate": len(ok) / len(rows) if rows else float("nan")}
        for name in ("rot_err_deg", "trans_err_m", "trans_err_rel"):
            values = np.array([r[name] for r in ok], dtype=np.float64)
            out[f"median_{name}"] = float(np.median(values)) if len(values) else float("nan")
            out[f"p90_{name}"] = float(np.percentile(values, 90)) if len(values) else float("nan")
        out["median_inliers"] = float(np.median([r["n_inliers"] for r in rows])) if rows else float("nan")
        return out

    summary = stats(records)
    summary["per_offset"] = {str(o): stats([r for r in records if abs(r["offset"]) == o]) for o in offsets}
    return summary


def estimate_pair(estimator: PoseEstimator, cur: Frame, near: Frame, K: np.ndarray) -> PoseResult:
    return estimator.estimate(read_rgb(cur.rgb), read_depth(cur.depth), read_rgb(near.rgb), K)


def error_record(result: PoseResult, T_true: np.ndarray) -> dict:
    """Outcome and errors of one estimate against the 4 x 4 ``T_true`` (``T_{cur->near}``)."""
    rot_err, trans_err, trans_rel = pose_errors(result.T, T_true)
    return {"success": result.success, "reason": result.reason, "n_matches": result.n_matches,
            "n_inliers": result.n_inliers, "rot_err_deg": rot_err, "trans_err_m": trans_err,
            "trans_err_rel": trans_rel, "true_translation_m": float(np.linalg.norm(T_true[:3, 3])),
            "true_rotation_deg": rotation_angle_deg(T_true[:3, :3]),
            "est_translation_m": float(np.linalg.norm(result.T[:3, 3]))}


# ---------------------------------------------------------------- synthetic set

def synthetic_drives(data_folder: Path, camera: str) -> list[tuple[str, Path]]:
    """(drive, velodyne_raw/<camera> folder) of every drive of every split."""
    found = sorted(data_folder.glob(f"data_depth_velodyne/*/*/proj_depth/velodyne_raw/{camera}"))
    if not found:
        raise FileNotFoundError(f"--data-folder {data_folder}: no data_depth_velodyne/*/<drive>/proj_depth/"
                                f"velodyne_raw/{camera} folders")
    return [(folder.parents[2].name, folder) for folder in found]


def synthetic_pairs(data_folder: Path, raw_folder: Path, camera: str, offsets: list[int]) -> list[dict]:
    """Every (cur, near) pair with depth at cur, an image at near and exact poses at both."""
    pairs = []
    for drive, depth_dir in synthetic_drives(data_folder, camera):
        date = drive[:10]
        image_dir = raw_folder / date / drive / camera / "data"
        poses = read_poses(data_folder / "synthetic_extras" / drive / f"poses_{camera}.txt")
        K = read_intrinsics(raw_folder / date / "calib_cam_to_cam.txt", camera)
        for depth_path in sorted(depth_dir.glob("*.png")):
            frame = int(depth_path.stem)
            for offset in offsets:
                for near in (frame - offset, frame + offset):
                    near_rgb = image_dir / f"{near:010d}.png"
                    if 0 <= near < len(poses) and frame < len(poses) and near_rgb.is_file():
                        pairs.append({"name": f"{drive}/{frame}->{near}", "offset": near - frame, "K": K,
                                      "cur": Frame(image_dir / f"{frame:010d}.png", depth_path),
                                      "near": Frame(near_rgb, None),
                                      "T_true": relative_pose_from_absolute(poses[frame], poses[near])})
    return pairs


def spread(items: list, n_max: int) -> list:
    """At most ``n_max`` items, evenly spaced over the list (deterministic)."""
    if len(items) <= n_max:
        return items
    return [items[i] for i in np.linspace(0, len(items) - 1, n_max).round().astype(int)]


def evaluate_synthetic(args: argparse.Namespace) -> dict:
    raw_folder = args.raw_folder or args.data_folder / "kitti_raw"
    pairs = spread(synthetic_pairs(args.data_folder, raw_folder, args.camera, args.offsets), args.max_pairs)
    if not pairs:
        raise FileNotFoundError(f"--data-folder {args.data_folder}: no usable frame pairs")
    estimator = make_estimator(args.method, args)
    records = []
    for pair in pairs:
        record = error_record(estimate_pair(estimator, pair["cur"], pair["near"], pair["K"]), pair["T_true"])
        record.update(name=pair["name"], offset=pair["offset"])
        records.append(record)
    summary = summarise(records, args.offsets)
    summary["criteria"] = SYNTHETIC_CRITERIA
    summary["passes"] = bool(summary["success_rate"] >= SYNTHETIC_CRITERIA["success_rate_min"]
                             and summary["median_rot_err_deg"] <= SYNTHETIC_CRITERIA["median_rot_err_deg_max"]
                             and summary["median_trans_err_rel"] <= SYNTHETIC_CRITERIA["median_trans_err_rel_max"])
    summary["failures"] = sorted({r["reason"] for r in records if not r["success"]})
    return summary


# ---------------------------------------------------------------- real frames + OXTS

def real_drives(realdata: Path, camera: str) -> list[dict]:
    """Drives under ``realdata/<date>/<drive>`` with oxts, images and LiDAR npz of ``camera``."""
    drives = []
    for drive_dir in sorted(realdata.glob("*/*_sync")):
        calib_dir = drive_dir.parent
        depth_dir = drive_dir / "proj_depth" / "velodyne" / camera
        image_dir = drive_dir / camera / "data"
        if (drive_dir / "oxts").is_dir() and depth_dir.is_dir() and image_dir.is_dir():
            drives.append({"drive": drive_dir.name, "dir": drive_dir, "calib": calib_dir,
                           "frames": sorted(int(p.stem) for p in depth_dir.glob("*.npz")),
                           "depth_dir": depth_dir, "image_dir": image_dir})
    if not drives:
        raise FileNotFoundError(f"--realdata {realdata}: no <date>/<drive>_sync folders with oxts/, "
                                f"{camera}/data and proj_depth/velodyne/{camera}")
    return drives


def real_pairs(drive: dict, offsets: list[int], both_directions: bool) -> list[tuple[int, int]]:
    frames = set(drive["frames"])
    pairs = [(f, f + o) for o in offsets for f in sorted(frames) if f + o in frames]
    return pairs + [(n, f) for f, n in pairs] if both_directions else pairs


def real_frame(drive: dict, frame: int) -> Frame:
    return Frame(drive["image_dir"] / f"{frame:010d}.png", drive["depth_dir"] / f"{frame:010d}.npz")


def per_pair_row(record: dict) -> dict:
    """The fields of a pair's record worth printing, rounded."""
    keys = ("pair", "success", "n_inliers", "rot_err_deg", "trans_err_m", "trans_err_rel",
            "true_translation_m", "est_translation_m", "true_rotation_deg")
    return {k: round(record[k], 4) if isinstance(record[k], float) else record[k] for k in keys}


def evaluate_real(args: argparse.Namespace) -> dict:
    estimator = make_estimator(args.method, args)
    out = {}
    for drive in real_drives(args.realdata, args.camera):
        K = read_intrinsics(drive["calib"] / "calib_cam_to_cam.txt", args.camera)
        references = {"oxts_gps": camera_poses_from_oxts(drive["dir"] / "oxts", drive["calib"], args.camera),
                      "oxts_velocity": camera_poses_from_oxts_velocity(drive["dir"] / "oxts", drive["calib"],
                                                                       args.camera)}
        index = {int(path.stem): i for i, path in enumerate(oxts_packet_files(drive["dir"] / "oxts"))}
        records = {name: [] for name in references}
        pairs = [(c, n) for c, n in real_pairs(drive, args.offsets, args.both_directions)
                 if c in index and n in index]
        for cur, near in pairs:
            result = estimate_pair(estimator, real_frame(drive, cur), real_frame(drive, near), K)
            for name, T_wc in references.items():
                T_true = relative_pose_from_absolute(T_wc[index[cur]], T_wc[index[near]])
                records[name].append(dict(error_record(result, T_true), pair=f"{cur}->{near}", offset=near - cur))
        drive_summary = {"method": args.method, "n_pairs": len(pairs)}
        for name, rows in records.items():
            drive_summary[name] = summarise(rows, args.offsets)
            drive_summary[name]["per_pair"] = [per_pair_row(r) for r in rows]
        out[drive["drive"]] = drive_summary
    return out


# ---------------------------------------------------------------- timing

def crop_for_timing(rgb: np.ndarray, depth: np.ndarray, K: np.ndarray, hw=TIMING_HW):
    """Bottom-centre crop (as the depth-completion benchmark) to ``hw``; K shifted accordingly."""
    height, width = depth.shape
    if height < hw[0] or width < hw[1]:
        raise ValueError(f"frames of {height}x{width} are smaller than the timing size {hw}")
    top, left = height - hw[0], (width - hw[1]) // 2
    K = K.copy()
    K[0, 2] -= left
    K[1, 2] -= top
    return rgb[top:top + hw[0], left:left + hw[1]], depth[top:top + hw[0], left:left + hw[1]], K


def timing_inputs(args: argparse.Namespace) -> tuple[list[tuple], str]:
    """Offset-1 frame pairs cropped to 352 x 1216: list of (rgb_cur, depth_cur, rgb_near, K), source."""
    if args.realdata is not None:
        drive = real_drives(args.realdata, args.camera)[0]
        K = read_intrinsics(drive["calib"] / "calib_cam_to_cam.txt", args.camera)
        pairs, source = real_pairs(drive, [1], False), f"real {drive['drive']}"
        frames = [(real_frame(drive, c), real_frame(drive, n), K) for c, n in pairs]
    else:
        raw_folder = args.raw_folder or args.data_folder / "kitti_raw"
        synthetic = [p for p in synthetic_pairs(args.data_folder, raw_folder, args.camera, [1])
                     if p["offset"] == 1]
        frames, source = [(p["cur"], p["near"], p["K"]) for p in synthetic], "synthetic"
    inputs = []
    for cur, near, K in frames[:args.timing_pairs]:
        rgb_cur, rgb_near = read_rgb(cur.rgb), read_rgb(near.rgb)
        if rgb_cur.shape[0] < TIMING_HW[0] or rgb_cur.shape[1] < TIMING_HW[1]:
            break  # frames smaller than the benchmark crop: nothing representative to time
        rgb_cur, depth_cur, K_crop = crop_for_timing(rgb_cur, read_depth(cur.depth), K)
        rgb_near = crop_for_timing(rgb_near, np.zeros(rgb_near.shape[:2], np.float32), K)[0]
        inputs.append((rgb_cur, depth_cur, rgb_near, K_crop))
    return inputs, source


def time_methods(args: argparse.Namespace) -> dict:
    """Median wall and CPU time (all threads) per pair of each method.

    On a shared machine the wall time depends on the load (reported); the CPU time much less.
    """
    inputs, source = timing_inputs(args)
    out = {"image_hw": list(TIMING_HW), "source": source, "n_pairs": len(inputs),
           "opencv_threads": cv2.getNumThreads(), "load_average_1min": os.getloadavg()[0]}
    if not inputs:
        out["skipped"] = f"no {source} offset-1 pairs of at least {TIMING_HW[0]} x {TIMING_HW[1]} pixels"
        return out
    for method in METHODS:
        estimator = make_estimator(method, args)
        estimator.estimate(*inputs[0])  # warm-up: creates the detector
        seconds, cpu_seconds, successes = [], [], 0
        for pair in inputs:
            start, start_cpu = time.perf_counter(), time.process_time()
            successes += estimator.estimate(*pair).success
            seconds.append(time.perf_counter() - start)
            cpu_seconds.append(time.process_time() - start_cpu)
        out[method] = {"median_s_per_pair": float(np.median(seconds)), "min_s": float(np.min(seconds)),
                       "median_cpu_s_per_pair": float(np.median(cpu_seconds)),
                       "success_rate": successes / len(inputs)}
    return out


def finite_or_none(value):
    """The summary with NaN / inf floats replaced by None, so that it is strict JSON."""
    if isinstance(value, dict):
        return {k: finite_or_none(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [finite_or_none(v) for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def main(argv: list[str] | None = None) -> int:
    """Bad input (a missing folder, a folder without the synthetic poses, --max-pairs < 1, an --out that cannot
    be written) is one line, rc 2; the folders and --out are checked before any pose is estimated."""
    import helper
    args = parse_args(argv)
    summary = {"method": args.method, "offsets": args.offsets}
    try:
        for name in ("data_folder", "realdata"):
            folder = getattr(args, name)
            if folder is not None and not Path(folder).is_dir():
                raise ValueError(f"--{name.replace('_', '-')} {folder}: no such folder")
        for name in ("max_pairs", "timing_pairs"):
            value = getattr(args, name, None)
            least = 1 if name == "max_pairs" else 0
            if value is not None and value < least:
                raise ValueError(f"--{name.replace('_', '-')} must be >= {least}, got {value}")
        if args.out is not None:
            helper.check_writable(Path(args.out).parent)
            if Path(args.out).is_dir():
                raise ValueError(f"--out {args.out} is a folder; give a .json file name")
        if args.data_folder is not None:
            summary["synthetic"] = evaluate_synthetic(args)
        if args.realdata is not None:
            summary["real"] = evaluate_real(args)
        if args.timing_pairs > 0:
            summary["timing"] = time_methods(args)
    except (ValueError, OSError, KeyError) as exc:
        print(f"evaluate_pose.py: error: {helper.one_line(exc)}",
              file=sys.stderr)
        return 2
    text = json.dumps(finite_or_none(summary), indent=2, allow_nan=False)
    print(text)
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
