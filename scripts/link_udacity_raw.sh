#!/usr/bin/env bash
# The real Udacity drive of ../shared/realdata as a KITTI raw tree (symlinks, nothing copied):
#
#   bash scripts/link_udacity_raw.sh SHARED_REALDATA OUT
#
# OUT/2011_09_26/2011_09_26_drive_0001_sync/{image_02,velodyne_points} -> udacity_sfnd_kitti (40 frames, left
# camera + Velodyne scans), OUT/2011_09_26/calib_{cam_to_cam,velo_to_cam}.txt -> packnet_kitti_tiny's
# calibration of the same day. `main.py --data-folder OUT --data-layout kitti_raw` then trains on it.
set -euo pipefail
if [ $# -ne 2 ]; then
  echo "usage: bash scripts/link_udacity_raw.sh SHARED_REALDATA OUT" >&2
  exit 2
fi
REAL=$1
OUT=$2
if [ -e "$OUT" ] && [ ! -d "$OUT" ]; then
  echo "link_udacity_raw.sh: OUT $OUT is a file, not a folder" >&2
  exit 2
fi
DAY="$OUT/2011_09_26"
DRIVE="$DAY/2011_09_26_drive_0001_sync"
for path in "$REAL/udacity_sfnd_kitti/2011_09_26/image_02" "$REAL/packnet_kitti_tiny/2011_09_26/calib_cam_to_cam.txt"; do
  [ -e "$path" ] || { echo "link_udacity_raw.sh: $path not found (SHARED_REALDATA = $REAL)" >&2; exit 2; }
done
mkdir -p "$DRIVE"
for name in calib_cam_to_cam.txt calib_velo_to_cam.txt; do
  ln -sfn "$(realpath "$REAL/packnet_kitti_tiny/2011_09_26/$name")" "$DAY/$name"
done
for name in image_02 velodyne_points; do
  ln -sfn "$(realpath "$REAL/udacity_sfnd_kitti/2011_09_26/$name")" "$DRIVE/$name"
done
