"""How often the elevation-based scan-line index of real KITTI scans is wrong (dataloaders/sparsify.py).

    python experiments/beam_assignment.py --drive ../shared/realdata/udacity_sfnd_kitti/2011_09_26 \
        --calib ../shared/realdata/packnet_kitti_tiny/2011_09_26

``--sparsify beams:K`` and ``--thin-beams`` on real frames need each projected point's laser, which a depth map
does not store: ``assign_beams_by_elevation`` recovers it from the point's elevation seen from the LiDAR (the
fitted per-laser model below; ``--nominal``: the 1-D k-means from the datasheet's angles it replaced). A raw ``.bin`` sweep does hold it implicitly: KITTI's Velodyne
driver writes the points laser by laser, each laser's points in azimuth order, so a new laser starts wherever the
azimuth wraps from +180 deg back to -180 deg (a sweep starting mid-turn splits its last laser's run in two).
This script takes that sequence order as the truth (lasers ranked by their median elevation, top first), projects the sweep into the camera as the loaders do (the nearest point
per pixel), and counts the pixels whose elevation-based index differs: by one laser (a neighbour) or more.

    python experiments/beam_assignment.py --drive DRIVE --calib DATE --fit dataloaders/hdl64e_kitti_lasers.json

fits the per-laser elevation model that ``assign_beams_by_elevation`` uses for KITTI's HDL-64E (its default):
each laser's elevation seen from the Velodyne origin as ``e0 + a cos(azimuth) + b sin(azimuth) + c / range``
(the lasers' own vertical offsets from the origin, up to ~0.2 m, make the c / range term; the a, b terms are
each laser's tilt), by least squares over the sweeps' points ahead (x > 1 m), and writes its 64 x 4 table.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from dataloaders.calibration import read_projection, velo_to_image  # noqa: E402
from dataloaders.sparsify import (HDL64E_ELEVATIONS_DEG, assign_beams_by_elevation, laser_model_terms,  # noqa: E402
                                  lidar_from_camera)
from dataloaders.velodyne import load_velodyne_bin  # noqa: E402

IMAGE_HW = (375, 1242)


def lasers_from_sequence(points: np.ndarray) -> np.ndarray | None:
    """Laser index (0 = top) of every point of a KITTI sweep from its storage order; None if the sweep does
    not split into 64 azimuth runs (a sweep not in the driver's order)."""
    azimuth = np.arctan2(points[:, 1], points[:, 0])
    starts = np.flatnonzero(np.diff(azimuth) < -np.pi) + 1  # azimuth runs up within a laser, then wraps
    run = np.zeros(len(points), dtype=np.int64)
    run[starts] = 1
    run = np.cumsum(run)
    if run[-1] + 1 not in (64, 65):
        return None
    run = np.minimum(run, 63)  # a sweep that starts mid-turn ends with the last laser's run cut at +-180 deg
    elevation = np.degrees(np.arctan2(points[:, 2], np.hypot(points[:, 0], points[:, 1])))
    medians = np.array([np.median(elevation[run == k]) for k in range(64)])
    rank = np.empty(64, dtype=np.int64)
    rank[np.argsort(-medians)] = np.arange(64)
    return rank[run]


def fit_laser_model(scans: list[Path], out: Path) -> int:
    """Least-squares fit of each laser's elevation model (``laser_model_terms``) over the sweeps; writes JSON."""
    terms, elevations, lasers = [], [], []
    for path in scans:
        points = load_velodyne_bin(path)
        laser = lasers_from_sequence(points)
        if laser is None:
            continue
        ahead = points[:, 0] > 1.0
        design, elevation = laser_model_terms(points[ahead, :3].T)
        terms.append(design), elevations.append(elevation), lasers.append(laser[ahead])
    if not terms:
        print(f"no sweep in the driver's order among {len(scans)} scans")
        return 1
    design, elevation, laser = np.concatenate(terms), np.concatenate(elevations), np.concatenate(lasers)
    table = [np.linalg.lstsq(design[laser == k], elevation[laser == k], rcond=None)[0].round(5).tolist()
             for k in range(64)]
    rows = ",\n".join("  [" + ", ".join(f"{value:.5f}" for value in row) + "]" for row in table)
    header = {"model": "elevation_deg = e0 + a cos(azimuth) + b sin(azimuth) + c / range_m",
              "columns": ["e0", "a", "b", "c"], "n_sweeps": len(terms),
              "source": f"the raw sweeps of {scans[0].parent}, lasers from the sweep order",
              "fitted_by": "experiments/beam_assignment.py --fit"}
    body = ",\n".join(f" {json.dumps(key)}: {json.dumps(value)}" for key, value in header.items())
    out.write_text("{\n" + body + ',\n "lasers": [\n' + rows + "\n ]\n}\n")
    print(f"wrote {out}: 64 lasers fitted on {len(terms)} sweeps ({len(laser)} points)")
    return 0


def project_with_labels(points: np.ndarray, labels: np.ndarray, P: np.ndarray, hw=IMAGE_HW):
    """(H x W depth metres, H x W laser + 1) of the nearest point per pixel, as project_velodyne."""
    projected = points[:, :3].astype(np.float64) @ P[:, :3].T + P[:, 3]
    z = projected[:, 2]
    front = z > 0.1
    u = np.floor(projected[front, 0] / z[front] + 0.5)
    v = np.floor(projected[front, 1] / z[front] + 0.5)
    inside = (u >= 0) & (u < hw[1]) & (v >= 0) & (v < hw[0])
    flat = (v[inside] * hw[1] + u[inside]).astype(np.int64)
    depth_in, label_in = z[front][inside], labels[front][inside]
    order = np.lexsort((depth_in, flat))  # by pixel, then nearest first
    flat, depth_in, label_in = flat[order], depth_in[order], label_in[order]
    first = np.ones(len(flat), dtype=bool)
    first[1:] = flat[1:] != flat[:-1]
    depth = np.zeros(hw[0] * hw[1], np.float32)
    beam = np.zeros(hw[0] * hw[1], np.uint8)
    depth[flat[first]] = depth_in[first]
    beam[flat[first]] = label_in[first] + 1
    return depth.reshape(hw), beam.reshape(hw)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--drive", type=Path, required=True, help="folder with velodyne_points/data/*.bin")
    parser.add_argument("--calib", type=Path, required=True, help="date folder with calib_{cam_to_cam,velo_to_cam}.txt")
    parser.add_argument("--camera", default="image_02")
    parser.add_argument("--fit", type=Path, default=None, metavar="FILE.json",
                        help="fit the per-laser elevation model on these sweeps and write it here")
    parser.add_argument("--nominal", action="store_true",
                        help="score the k-means from the datasheet's nominal angles instead of the fitted model")
    args = parser.parse_args(argv)
    cam_to_cam, velo_to_cam = args.calib / "calib_cam_to_cam.txt", args.calib / "calib_velo_to_cam.txt"
    P = velo_to_image(cam_to_cam, velo_to_cam, args.camera)
    K = read_projection(cam_to_cam, args.camera)[:, :3]
    T = lidar_from_camera(cam_to_cam, velo_to_cam, args.camera)
    scans = sorted((args.drive / "velodyne_points" / "data").glob("*.bin"))
    if args.fit is not None:
        return fit_laser_model(scans, args.fit)
    totals = np.zeros(3, dtype=np.int64)  # points, off by one, off by more
    skipped = 0
    for path in scans:
        points = load_velodyne_bin(path)
        lasers = lasers_from_sequence(points)
        if lasers is None:
            skipped += 1
            continue
        depth, truth = project_with_labels(points, lasers, P)
        guess = assign_beams_by_elevation(depth, K, T, nominal_deg=HDL64E_ELEVATIONS_DEG if args.nominal else None)
        valid = depth > 0
        error = np.abs(guess[valid].astype(np.int64) - truth[valid].astype(np.int64))
        totals += [valid.sum(), (error == 1).sum(), (error > 1).sum()]
    if totals[0] == 0:
        print(f"no sweep in the driver's order among {len(scans)} scans")
        return 1
    n, one, more = totals
    print(f"{len(scans) - skipped} sweeps ({skipped} not in sequence order), {n} projected points: "
          f"elevation-based laser wrong at {100 * (one + more) / n:.2f} % of them "
          f"({100 * one / n:.2f} % a neighbouring laser, {100 * more / n:.2f} % farther)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
