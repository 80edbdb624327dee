"""GT-free datasets: KITTI **raw** drives and a **generic folder** of images + sparse depth.

Both yield the batch dictionary of docs/conventions.md, like ``KittiDepth`` (they share its
``FrameDataset`` pipeline: nearby frames, PnP pose cache, static pairs, crop, augmentation), but
need no semi-dense ground truth anywhere, so self-supervised training ("sparse+photo", "photo")
runs on any recording.

``KittiRawDrives(root, split, config)``
    A KITTI raw tree as downloaded: ``<root>/<date>/<drive>/image_0{2,3}/data/<frame:010d>.png``,
    ``<root>/<date>/<drive>/velodyne_points/data/<frame:010d>.bin``, ``<root>/<date>/calib_cam_to_cam.txt``
    and ``calib_velo_to_cam.txt``. ``root`` may also be one date folder, one drive folder, or a
    dataset root holding ``kitti_raw/``. Each scan is projected into each camera (``dataloaders.velodyne``) the first time it is needed
    and stored as a KITTI uint16 PNG under ``SequenceConfig.projection_cache_dir`` (atomic writes:
    safe with DataLoader workers); later epochs and runs read the PNG. The cache folder of a
    (drive, camera) is tagged with a hash of the projection matrix, image size and settings, and each map's
    name with a hash of its scan file (device, inode, size, time: ``scan_key``), so neither a changed calibration nor
    another data folder's scans sharing the cache reuse stale maps. Frames with an image but no scan (KITTI drops a
    few) are not samples but still serve as nearby frames.

``DepthFolder(root, split, config)``
    A user's own rig: ``<root>/images/<stem>.png|.jpg|.jpeg``, ``<root>/sparse_depth/<stem>.png``
    (uint16, metres x 256) or ``.npy`` / ``.npz`` (float metres; 0, negative or non-finite = none;
    an ``.npz`` holds one array or one named ``depth`` / ``velodyne_depth`` / ``sparse_depth``),
    and ``<root>/intrinsics.txt`` (the 9 numbers of the 3 x 3 K, on one line or as 3 rows).
    Images and depth maps are paired by stem; the frames are one sequence ordered by file name
    (plain string order: zero-pad frame numbers).

Splits (both layouts), chosen so validation needs no ground truth:
    * ``val``: the **last** ``ceil(val_fraction * n)`` frames (by frame order, at most ``n - 1``) of
      each drive (of the folder): a contiguous block, so only its first frame borders a training
      frame. Both cameras of a frame fall in the same split. A fixed 10 %
      (``holdout_fraction``) of each val frame's LiDAR points (after the crop) is withheld from
      ``d`` and returned as ``gt`` -- the same points every epoch and run (the generator is seeded by
      ``holdout_seed`` and a CRC32 of the sample name) -- with ``gt_is_heldout`` True and the
      dataset attribute ``gt_kind = "heldout_lidar"``, so the devkit metrics of the evaluation code
      score the prediction on real, unseen measurements. No augmentation.
    * ``train``: every other frame, except (``SequenceConfig.val_guard``, default on) the frames
      just before the val block that are near-duplicates of its first frame (``near_duplicate_frames``:
      their LiDAR, copied, predicts its held-out points better than its own points do -- a car
      creeping or standing still, where copying the last training scan would beat every model);
      they are left out and named in a warning. Nearby frames are only drawn from the training part
      of the sequence, so no val image enters training.

Static pairs (``LoaderConfig.static_parallax_px``, 1 px of median LiDAR-point parallax): see
``FrameDataset``; each sample reports ``pose_static`` (and ``pose_static2``) for the trainer to count.
"""
from __future__ import annotations

import dataclasses
import fnmatch
import hashlib
import json
import math
import os
import re
import shutil
import warnings
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterable

import cv2
import numpy as np
import torch

from dataloaders import transforms as T
from dataloaders.calibration import read_intrinsics, velo_to_image
from dataloaders.depth_io import (DEPTH_SCALE, atomic_write_bytes, depth_to_uint16, read_depth_png,
                                  read_intrinsics_txt, read_rgb, write_depth_png, write_intrinsics_txt)
from dataloaders.kitti_loader import (FrameDataset, LoaderConfig, SampleRecord, check_sizes_agree, drive_date,
                                      evenly_spaced, frame_number, png_stems)
from dataloaders.sparsify import lidar_from_camera
from dataloaders.velodyne import DEFAULT_MIN_DEPTH_M, load_velodyne_bin, project_velodyne

SEQUENCE_SPLITS = ("train", "val")
VAL_FRACTION = 0.1
HOLDOUT_FRACTION = 0.1
PROJECTION_VERSION = 1  # bump when the projection changes: old cache folders are then ignored
PROJECTION_CACHE_NAME = "velodyne_projected"  # default cache folder under the raw root
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")
SPARSE_SUFFIXES = (".png", ".npy", ".npz")
NPZ_KEYS = ("depth", "velodyne_depth", "sparse_depth")
CAMERA_DIR = re.compile(r"^image_0[23]$")
_DATE = re.compile(r"^\d{4}_\d{2}_\d{2}$")
_UNSAFE = re.compile(r"[^A-Za-z0-9._-]")


@dataclass
class SequenceConfig(LoaderConfig):
    """``LoaderConfig`` plus the options of the GT-free layouts (``kitti_raw``, ``folder``).

    Attributes (beyond LoaderConfig's; ``require_gt`` defaults to False here: True is only possible
    on the val split, where the held-out LiDAR points are the ground truth):
        drives: None = every drive; else names or shell patterns (``fnmatch``) of the raw drives to
            use, e.g. ``("2011_09_26_drive_00*",)``; each must match at least one drive.
        val_fraction: share of each drive's frames (its last ones) that form the val split; 0 = none.
        holdout_fraction: share of each val frame's LiDAR points withheld from ``d`` as ``gt``;
            0 = val without ``gt``.
        holdout_seed: seed of the (per-frame, fixed) held-out choice.
        val_guard: leave out of the train split the training frames next to a sequence's val block
            that are near-duplicates of its first val frame (``near_duplicate_frames``: a slow or
            standing car), with one warning naming them; False skips the check.
        projection_cache_dir: folder of the projected scans (kitti_raw); None = ``<root>/velodyne_projected``.
    """
    require_gt: bool = False
    drives: tuple[str, ...] | None = None
    val_fraction: float = VAL_FRACTION
    holdout_fraction: float = HOLDOUT_FRACTION
    holdout_seed: int = 0
    val_guard: bool = True
    projection_cache_dir: str | None = None

    def __post_init__(self):
        super().__post_init__()
        if isinstance(self.drives, str):
            self.drives = (self.drives,)
        if self.drives is not None:
            self.drives = tuple(str(d) for d in self.drives)
            if not self.drives:
                raise ValueError("SequenceConfig.drives must be None or name at least one drive")
        if self.projection_cache_dir is not None:
            self.projection_cache_dir = str(self.projection_cache_dir)
        if not 0.0 <= self.val_fraction < 1.0:
            raise ValueError(f"SequenceConfig.val_fraction must be in [0, 1), got {self.val_fraction}")
        if not 0.0 <= self.holdout_fraction < 1.0:
            raise ValueError(f"SequenceConfig.holdout_fraction must be in [0, 1), got {self.holdout_fraction}")
        if self.holdout_seed < 0:
            raise ValueError(f"SequenceConfig.holdout_seed must be >= 0, got {self.holdout_seed}")

    def to_dict(self) -> dict[str, Any]:
        out = super().to_dict()
        out["drives"] = None if self.drives is None else list(self.drives)
        return out

    @classmethod
    def from_loader_config(cls, config: LoaderConfig, **overrides: Any) -> "SequenceConfig":
        """A SequenceConfig with ``config``'s values (and its own where ``config`` is a plain LoaderConfig)."""
        values = {f.name: getattr(config, f.name) for f in dataclasses.fields(config)}
        return cls(**{**values, **overrides})


@dataclass
class RawSampleRecord(SampleRecord):
    """A raw-drive sample: ``sparse_path`` is its projection-cache PNG, made from ``scan_path``."""
    scan_path: Path | None = None
    P_velo_to_img: np.ndarray | None = None  # 3 x 4
    image_hw: tuple[int, int] | None = None
    frame_paths: dict[int, Path] | None = None  # frame -> image of this drive and camera

    def near_rgb_path(self, near_frame: int) -> Path:
        return self.frame_paths[near_frame]


@dataclass
class FolderRecord(SampleRecord):
    """A generic-folder sample; ``frame`` is its index in ``frame_paths`` (the sorted image list)."""
    frame_paths: tuple[Path, ...] = ()
    stem: str = ""

    def near_rgb_path(self, near_frame: int) -> Path:
        return self.frame_paths[near_frame]


# ----------------------------------------------------------------------------------------------
# Splits and held-out points
# ----------------------------------------------------------------------------------------------
def n_val_frames(n_frames: int, val_fraction: float) -> int:
    """Frames of a sequence of ``n_frames`` that go to val: ``ceil(val_fraction * n)``, at most ``n - 1``."""
    if val_fraction <= 0 or n_frames < 2:
        return 0
    return min(n_frames - 1, math.ceil(val_fraction * n_frames - 1e-9))


def split_frames(frames: list[int], split: str, val_fraction: float) -> tuple[list[int], int | None]:
    """The frames (sorted numbers) of ``split`` and the first val frame (None when val is empty)."""
    frames = sorted(frames)
    n_val = n_val_frames(len(frames), val_fraction)
    boundary = frames[-n_val] if n_val else None
    chosen = frames[len(frames) - n_val:] if split == "val" else frames[:len(frames) - n_val]
    return chosen, boundary


def holdout_rng(seed: int, name: str) -> np.random.Generator:
    """The fixed generator of a val sample's held-out points (the same every epoch, run and worker)."""
    return np.random.default_rng([seed, zlib.crc32(name.encode("utf-8"))])


def near_duplicate_frames(val_input: np.ndarray, val_heldout: np.ndarray,
                          candidates: Iterable[tuple[int, Callable[[], np.ndarray]]]) -> tuple[list[int], dict]:
    """The training frames next to a val frame that are near-duplicates of it.

    A training frame is a near-duplicate when its LiDAR, copied as it is (nearest-neighbour fill of
    its points), predicts the val frame's held-out points with a lower RMSE than the nearest-neighbour
    fill of the val frame's own input points: a model can then score on that val frame by recalling
    the training frame rather than by completing depth (the car crept or stood still). On the real
    Udacity drive (2011_09_26, 9-10 cm per frame at the end) the three frames before the val block
    are; at KITTI's usual ~1 m per frame the frame before is not.

    Args:
        val_input, val_heldout: H x W metres (0 = none), the val frame's input and held-out points.
        candidates: ``(frame, read its H x W LiDAR)`` pairs from the frame next to the val block
            backwards; read lazily: the walk stops at the first frame that is not a near-duplicate.
    Returns:
        (the near-duplicate frames in walk order, {"own_rmse_m": float, "copy_rmse_m": {frame: float}}
        with every frame read, the first non-duplicate included); no frames when nothing is held out.
    """
    from baselines.nearest import nearest_fill
    held = val_heldout > 0
    scores: dict[str, Any] = {"own_rmse_m": None, "copy_rmse_m": {}}
    if not held.any() or not (val_input > 0).any():
        return [], scores

    def rmse(pred: np.ndarray) -> float:
        return float(np.sqrt(np.mean((pred[held].astype(np.float64) - val_heldout[held]) ** 2)))

    own = scores["own_rmse_m"] = rmse(nearest_fill(val_input))
    duplicates = []
    for frame, read in candidates:
        depth = read()
        copy = rmse(nearest_fill(depth)) if (depth > 0).any() else math.inf
        scores["copy_rmse_m"][frame] = copy
        if not copy < own:
            break
        duplicates.append(frame)
    return duplicates, scores


def _near_candidates(frame: int, available: set[int], window: int) -> tuple[int, ...]:
    return tuple(frame + off for off in range(-window, window + 1) if off != 0 and frame + off in available)


class _SequenceDataset(FrameDataset):
    """Split rule, held-out validation and config checks shared by the GT-free layouts."""

    layout = ""

    def __init__(self, root: str | os.PathLike, split: str, config: LoaderConfig | None,
                 pose_estimator: Any):
        if config is None:
            config = SequenceConfig()
        elif not isinstance(config, SequenceConfig):
            config = SequenceConfig.from_loader_config(config)
        if split not in SEQUENCE_SPLITS:
            raise ValueError(f"layout {self.layout!r}: split must be one of {SEQUENCE_SPLITS}, got {split!r} "
                             "(the 'select' / 'test_completion' splits exist only in the official KITTI layout)")
        if config.require_gt and split == "train":
            raise ValueError(f"layout {self.layout!r} has no ground truth: require_gt=True (dense train modes) "
                             "needs the official KITTI layout; train with 'sparse', 'photo' or 'sparse+photo'")
        if config.require_gt and config.holdout_fraction == 0:
            raise ValueError(f"layout {self.layout!r}: require_gt=True on val needs holdout_fraction > 0 "
                             "(the held-out LiDAR points are the ground truth)")
        self.root = Path(root)
        if not self.root.is_dir():
            raise FileNotFoundError(f"dataset root not found: {self.root}")
        super().__init__(split, config, pose_estimator)
        self.heldout = split == "val" and config.holdout_fraction > 0
        self.gt_kind = "heldout_lidar" if self.heldout else None
        # train split: sequence -> the training frames found to be near-duplicates of its val frames
        self.near_duplicates: dict[str, dict[str, Any]] = {}

    def _finish_arrays(self, record: SampleRecord, arrays: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """Val: withhold ``holdout_fraction`` of the cropped ``d``'s points as ``gt`` (H x W metres)."""
        if not self.heldout:
            return arrays
        rng = holdout_rng(self.config.holdout_seed, record.name)
        d_input, d_heldout = T.holdout_points(arrays["d"], self.config.holdout_fraction, rng)
        return {**arrays, "d": d_input, "gt": d_heldout}

    def _extra_items(self, record: SampleRecord) -> dict[str, Any]:
        return {"gt_is_heldout": torch.tensor(True)} if self.heldout else {}

    def _cropped_input(self, record: SampleRecord) -> np.ndarray:
        """A frame's input LiDAR as its sample's ``d`` before any hold-out: sparsified, cropped (h x w metres)."""
        arrays = self._sparsify_input(record, self._load_arrays(record), np.asarray(record.K, dtype=np.float64))
        top, left, crop_hw = self._crop_box(arrays["d"].shape[:2])
        return T.crop_array(arrays["d"], top, left, crop_hw)

    def _guard_train_frames(self, sequence: str, train_frames: list[int], val_frames: list[int],
                            record_of: Callable[[int], SampleRecord]) -> set[int]:
        """Train split with ``SequenceConfig.val_guard``: the training frames of one sequence to leave out as
        near-duplicates of its first val frame (``near_duplicate_frames``), recorded in ``self.near_duplicates``
        (``_finish_listing`` names them in one warning).

        Args:
            train_frames, val_frames: the sequence's frame numbers of each split.
            record_of: frame -> its record (the val frame's record names its held-out points).
        """
        cfg = self.config
        if (self.split != "train" or not cfg.val_guard or not train_frames or not val_frames
                or cfg.holdout_fraction <= 0):
            return set()
        first_val = record_of(min(val_frames))
        d_input, d_heldout = T.holdout_points(self._cropped_input(first_val), cfg.holdout_fraction,
                                              holdout_rng(cfg.holdout_seed, first_val.name))
        candidates = ((f, lambda f=f: self._cropped_input(record_of(f))) for f in sorted(train_frames, reverse=True))
        duplicates, scores = near_duplicate_frames(d_input, d_heldout, candidates)
        if duplicates:
            self.near_duplicates[sequence] = {"val_frame": first_val.name,
                                              "frames": [record_of(f).name for f in sorted(duplicates)],
                                              "n_train_left": len(train_frames) - len(duplicates), **scores}
        return set(duplicates)

    def _warn_near_duplicates(self) -> None:
        """One warning naming the training frames the guard left out (the first sequences in full)."""
        if not self.near_duplicates:
            return
        parts = []
        for sequence, found in list(self.near_duplicates.items())[:4]:
            frames, own = found["frames"], found["own_rmse_m"]
            best = min(found["copy_rmse_m"].values())
            span = frames[0] if len(frames) == 1 else f"{frames[0]} .. {frames[-1]}"
            parts.append(f"{sequence}: {len(frames)} frame(s) {span} before {found['val_frame']} (copying one "
                         f"predicts its held-out points with RMSE "
                         f"{best:.2f} m, its own points {own:.2f} m)")
        more = len(self.near_duplicates) - len(parts)
        n_frames = sum(len(found["frames"]) for found in self.near_duplicates.values())
        warnings.warn(f"{n_frames} training frame(s) left out as near-duplicates of the first validation frame of "
                      f"their sequence: each one's LiDAR, copied as it is, predicts that frame's held-out points "
                      f"better than the frame's own points do, so a model could score there by recalling a "
                      f"training scan (a car that moves little, or a coarse image where the fill of the frame's "
                      f"own points is poor; --no-val-guard keeps them): "
                      + "; ".join(parts) + (f"; and {more} more sequence(s)" if more > 0 else ""), stacklevel=4)

    def _finish_listing(self, records: list[SampleRecord], where: str) -> None:
        self._warn_near_duplicates()
        if not records:
            raise FileNotFoundError(f"layout {self.layout!r}, split {self.split!r}: no samples in {where}"
                                    + (" (val_fraction is 0)" if self.split == "val" and
                                       self.config.val_fraction == 0 else "")
                                    + (" (every training frame is a near-duplicate of the validation frames: "
                                       "a longer recording, or --no-val-guard)" if self.near_duplicates else ""))
        self.samples = evenly_spaced(records, self.config.max_samples)


# ----------------------------------------------------------------------------------------------
# KITTI raw drives
# ----------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class RawDrive:
    """One drive folder of a raw tree and the date folder holding its calibration."""
    name: str
    folder: Path
    calib_dir: Path


def _is_drive_folder(folder: Path) -> bool:
    return folder.is_dir() and any(CAMERA_DIR.match(p.name) and (p / "data").is_dir() for p in folder.iterdir()
                                   if p.is_dir())


def find_raw_drives(root: str | os.PathLike) -> list[RawDrive]:
    """Drives under ``root``: a raw tree (``<date>/<drive>/``; also ``root/kitti_raw``), one date folder,
    or one drive folder.

    A drive folder holds ``image_0X/data/``; its calibration lives in its parent (date) folder.
    """
    root = Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f"KITTI raw folder not found: {root}")
    if _is_drive_folder(root):
        drive_date(root.name, root)
        return [RawDrive(root.name, root, root.parent)]
    if _DATE.match(root.name) or (root / "calib_cam_to_cam.txt").is_file():
        date_dirs = [root]
    else:
        date_dirs = sorted(p for p in root.iterdir() if p.is_dir() and _DATE.match(p.name))
        if not date_dirs and (root / "kitti_raw").is_dir():  # the official layout's ROOT/kitti_raw
            return find_raw_drives(root / "kitti_raw")
    drives = [RawDrive(p.name, p, date_dir) for date_dir in date_dirs for p in sorted(date_dir.iterdir())
              if p.name.startswith(date_dir.name) and _is_drive_folder(p)]
    if not drives:
        raise FileNotFoundError(f"no KITTI raw drive under {root}: expected <date>/<date>_drive_<NNNN>_sync/"
                                "image_0X/data/ (or a date / drive folder itself)")
    return drives


def select_drives(drives: list[RawDrive], patterns: tuple[str, ...] | None, root: Path) -> list[RawDrive]:
    """The drives matching any of ``patterns`` (fnmatch); every pattern must match one."""
    if patterns is None:
        return drives
    names = [d.name for d in drives]
    for pattern in patterns:
        if not fnmatch.filter(names, pattern):
            raise FileNotFoundError(f"drive {pattern!r} (SequenceConfig.drives) not found under {root}; "
                                    f"available: {names}")
    return [d for d in drives if any(fnmatch.fnmatchcase(d.name, p) for p in patterns)]


def _scan_files(folder: Path) -> dict[int, Path]:
    """frame -> path of the ``<frame>.bin`` scans in ``folder`` (empty when absent)."""
    if not folder.is_dir():
        return {}
    with os.scandir(folder) as entries:
        return {frame_number(Path(e.path)): Path(e.path) for e in entries if e.name.endswith(".bin") and e.is_file()}


def _image_hw(path: Path) -> tuple[int, int]:
    return tuple(read_rgb(path).shape[:2])


def projection_tag(P_velo_to_img: np.ndarray, image_hw: tuple[int, int], min_depth: float) -> str:
    """Short hash naming a projection-cache folder: changes with the 3 x 4 matrix, the size or the settings."""
    identity = {"P": np.round(np.asarray(P_velo_to_img, dtype=np.float64), 9).reshape(-1).tolist(),
                "hw": [int(v) for v in image_hw], "min_depth": float(min_depth), "version": PROJECTION_VERSION}
    return hashlib.sha1(json.dumps(identity, sort_keys=True).encode()).hexdigest()[:12]


def scan_key(scan_path: Path) -> str:
    """Short hash of a scan file's identity (device, inode, size, modification time): part of its cached
    projection's name, so that two data folders sharing a --projection-cache (same drive names, same
    calibration, other scans) or a scan rewritten in place never read another scan's projection."""
    stat = os.stat(scan_path)  # follows a symlink: the file's own device, inode, size and time (no resolve())
    identity = f"{stat.st_dev}|{stat.st_ino}|{stat.st_size}|{stat.st_mtime_ns}"
    return hashlib.sha1(identity.encode()).hexdigest()[:8]


def write_depth_png_atomic(path: Path, depth: np.ndarray) -> np.ndarray:
    """H x W metres -> KITTI uint16 PNG via a private temporary file + rename (concurrent writers are safe).

    Returns:
        the H x W uint16 values written (metres x 256).
    """
    stored = depth_to_uint16(depth)
    ok, encoded = cv2.imencode(".png", stored)
    if not ok:
        raise OSError(f"cannot encode depth PNG for {path}")
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(path, encoded.tobytes(), durable=False)  # a cache: a lost map is projected again
    return stored


def _default_cache_dir(root: Path) -> Path:
    cache = root / PROJECTION_CACHE_NAME
    try:
        cache.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise PermissionError(f"cannot create the projection cache {cache} ({exc}); set "
                              "SequenceConfig.projection_cache_dir to a writable folder") from None
    return cache


class KittiRawDrives(_SequenceDataset):
    """KITTI raw drive(s) as downloaded, one sample per (drive, camera, frame with image and scan).

    Args:
        root: raw tree, date folder or drive folder (see ``find_raw_drives``).
        split: 'train' or 'val' (module docstring).
        config: SequenceConfig (a plain LoaderConfig gets the SequenceConfig defaults).
        pose_estimator: as for ``KittiDepth``.

    Attributes:
        n_frames_without_scan: image frames of the selected drives and cameras without a scan (not samples).
    """

    layout = "kitti_raw"

    def __init__(self, root: str | os.PathLike, split: str = "train", config: LoaderConfig | None = None,
                 pose_estimator: Any = None):
        super().__init__(root, split, config, pose_estimator)
        cfg = self.config
        self.cache_dir = Path(cfg.projection_cache_dir) if cfg.projection_cache_dir else _default_cache_dir(self.root)
        self.drives = select_drives(find_raw_drives(self.root), cfg.drives, self.root)
        self.n_frames_without_scan = 0
        self.missing_cameras: dict[str, list[str]] = {}  # drive -> cameras of cfg.cameras it lacks
        records = [r for drive in self.drives for r in self._list_drive(drive)]
        if self.missing_cameras:
            cameras = sorted({cam for found in self.missing_cameras.values() for cam in found})
            kept = [cam for cam in cfg.cameras if cam not in cameras]
            example = next(iter(self.missing_cameras))
            warnings.warn(f"camera(s) {', '.join(cameras)} not found in {len(self.missing_cameras)} of "
                          f"{len(self.drives)} drive(s) under {self.root} (e.g. {example}: no "
                          f"{self.missing_cameras[example][0]}/data/*.png): those drives use the other camera(s)"
                          + (f" (--cameras {' '.join(kept)} says so and silences this)" if kept else ""), stacklevel=2)
        self._finish_listing(records, f"{self.root} (drives {[d.name for d in self.drives]}, "
                                      f"cameras {list(cfg.cameras)})")

    def _lidar_from_camera(self, record: SampleRecord) -> np.ndarray | None:
        """4 x 4 camera -> Velodyne transform of ``record``'s camera from its drive's date calibration (the
        beam assignment of ``--sparsify`` / ``--thin-beams``)."""
        key = (record.drive, record.camera)
        if key not in self._lidar_calib:
            drive = next(d for d in self.drives if d.name == record.drive)
            self._lidar_calib[key] = lidar_from_camera(drive.calib_dir / "calib_cam_to_cam.txt",
                                                       drive.calib_dir / "calib_velo_to_cam.txt", record.camera)
        return self._lidar_calib[key]

    def _calibration(self, drive: RawDrive, camera: str) -> tuple[np.ndarray, np.ndarray]:
        """(3 x 3 K, 3 x 4 velodyne -> pixel matrix) of ``camera`` on ``drive``'s date."""
        cam_to_cam, velo_to_cam = drive.calib_dir / "calib_cam_to_cam.txt", drive.calib_dir / "calib_velo_to_cam.txt"
        for path in (cam_to_cam, velo_to_cam):
            if not path.is_file():
                raise FileNotFoundError(f"calibration file {path} not found (needed by drive {drive.folder})")
        return read_intrinsics(cam_to_cam, camera), velo_to_image(cam_to_cam, velo_to_cam, camera)

    def _list_drive(self, drive: RawDrive) -> list[RawSampleRecord]:
        cfg = self.config
        scans = _scan_files(drive.folder / "velodyne_points" / "data")
        images = {cam: {frame_number(p): p for p in png_stems(drive.folder / cam / "data").values()}
                  for cam in cfg.cameras}
        missing = [cam for cam, frames in images.items() if not frames]
        images = {cam: frames for cam, frames in images.items() if frames}
        if missing and images:
            self.missing_cameras[drive.name] = missing
        # one split boundary per drive (over every camera), so both images of a frame share a split
        sample_frames = sorted({f for frames in images.values() for f in frames if f in scans})
        chosen, boundary = split_frames(sample_frames, self.split, cfg.val_fraction)
        calibration = {camera: self._calibration(drive, camera) for camera in images}
        sizes = {camera: _image_hw(frames[min(frames)]) for camera, frames in images.items()}
        scan_keys: dict[int, str] = {}  # one stat per scan, whatever the number of cameras

        def record_of(camera: str, frame: int) -> RawSampleRecord:
            K, P = calibration[camera]
            frames = images[camera]
            cache = self.cache_dir / drive.name / camera / projection_tag(P, sizes[camera], DEFAULT_MIN_DEPTH_M)
            if frame not in scan_keys:
                scan_keys[frame] = scan_key(scans[frame])
            return RawSampleRecord(
                name=f"{drive.name}/{camera}/{frame:010d}",
                sparse_path=cache / f"{frame:010d}_{scan_keys[frame]}.png",
                rgb_path=frames[frame], K=K, drive=drive.name, camera=camera, frame=frame,
                raw_image_dir=drive.folder / camera / "data", scan_path=scans[frame], P_velo_to_img=P,
                image_hw=sizes[camera], frame_paths=frames)

        guarded: set[int] = set()
        if images:  # the guard reads the first camera: both images of a frame move together
            guard_camera = next(iter(images))
            with_scan = [f for f in sample_frames if f in images[guard_camera]]
            val_frames = [f for f in with_scan if boundary is not None and f >= boundary]
            guarded = self._guard_train_frames(drive.name, [f for f in with_scan if f not in val_frames], val_frames,
                                               lambda f: record_of(guard_camera, f))
        chosen = set(chosen) - guarded
        records = []
        for camera, frames in images.items():
            self.n_frames_without_scan += sum(1 for f in frames if f not in scans)
            in_split = {f for f in frames if (boundary is None or f < boundary) == (self.split == "train")}
            in_split -= guarded
            for frame in sorted(f for f in frames if f in chosen):
                record = record_of(camera, frame)
                if cfg.with_near:
                    record.near_frames = _near_candidates(frame, in_split, cfg.near_window)
                    if not record.near_frames:
                        raise FileNotFoundError(f"{frames[frame]}: no nearby frame of the {self.split} split within "
                                                f"+-{cfg.near_window} in {record.raw_image_dir}")
                records.append(record)
        return records

    # -- sparse depth ----------------------------------------------------------------------------
    def sparse_depth(self, record: RawSampleRecord) -> tuple[np.ndarray, bool]:
        """The projected scan of ``record``: (H x W float32 metres, whether it was projected now).

        Reads the cache PNG; projects and stores it when absent (or unreadable, with a warning).
        """
        if record.sparse_path.is_file():
            try:
                return read_depth_png(record.sparse_path, expected_hw=record.image_hw), False
            except ValueError as exc:
                warnings.warn(f"re-projecting {record.scan_path}: unreadable cache entry ({exc})")
        depth = project_velodyne(load_velodyne_bin(record.scan_path), record.P_velo_to_img, record.image_hw)
        stored = write_depth_png_atomic(record.sparse_path, depth)
        return stored.astype(np.float32) / DEPTH_SCALE, True  # exactly what a later cache read gives

    def project_all(self) -> int:
        """Project every sample's scan that is not cached yet; returns how many were projected."""
        return sum(self.sparse_depth(record)[1] for record in self.samples)

    def _load_arrays(self, record: RawSampleRecord) -> dict[str, np.ndarray]:
        arrays = {"rgb": read_rgb(record.rgb_path), "d": self.sparse_depth(record)[0]}
        check_sizes_agree(arrays, {"rgb": record.rgb_path, "d": record.sparse_path})
        return arrays


# ----------------------------------------------------------------------------------------------
# Generic folder
# ----------------------------------------------------------------------------------------------
def _files_by_stem(folder: Path, suffixes: tuple[str, ...], what: str) -> dict[str, Path]:
    """stem -> file with one of ``suffixes`` (case-insensitive) in ``folder``; two files of one stem are an error."""
    if not folder.is_dir():
        raise FileNotFoundError(f"generic folder: {what} folder {folder} not found")
    found: dict[str, Path] = {}
    for path in sorted(folder.iterdir()):
        if not path.is_file() or path.suffix.lower() not in suffixes:
            continue
        if path.stem in found:
            raise ValueError(f"generic folder: two {what} files for frame {path.stem!r}: {found[path.stem]} and {path}")
        found[path.stem] = path
    return found


def _alternatives(folder: Path, stem: str, suffixes: tuple[str, ...]) -> str:
    return str(folder / stem) + "{" + ",".join(suffixes) + "}"


def read_sparse_depth(path: str | os.PathLike) -> np.ndarray:
    """A generic-folder depth map: uint16 PNG (metres x 256) or ``.npy`` / ``.npz`` float metres.

    Returns:
        H x W float32 metres; 0 where there is no measurement (0, negative or non-finite values).
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".png":
        return read_depth_png(path)
    if suffix == ".npy":
        depth = np.load(path, allow_pickle=False)
    elif suffix == ".npz":
        with np.load(path, allow_pickle=False) as data:
            keys = data.files if len(data.files) == 1 else [k for k in NPZ_KEYS if k in data.files]
            if len(keys) != 1:
                raise ValueError(f"{path}: an .npz depth map must hold one array or one of the keys {list(NPZ_KEYS)}, "
                                 f"found {data.files}")
            depth = data[keys[0]]
    else:
        raise ValueError(f"{path}: sparse depth must be .png, .npy or .npz")
    depth = np.asarray(depth)
    if depth.ndim == 3 and depth.shape[2] == 1:
        depth = depth[..., 0]
    if depth.ndim != 2 or not np.issubdtype(depth.dtype, np.floating):
        raise ValueError(f"{path}: expected an H x W float array of metres, got {depth.dtype} {depth.shape}")
    depth = depth.astype(np.float32)
    return np.where(np.isfinite(depth) & (depth > 0), depth, 0.0).astype(np.float32)


def _safe_key_part(text: str) -> str:
    """``text`` usable in a pose-cache key (a hash suffix keeps sanitised names distinct)."""
    safe = _UNSAFE.sub("_", text)
    return safe if safe == text else f"{safe}-{zlib.crc32(text.encode('utf-8')):08x}"


class DepthFolder(_SequenceDataset):
    """A generic folder (module docstring): one sequence of images with sparse depth and one K.

    Args:
        root: folder with ``images/``, ``sparse_depth/`` and ``intrinsics.txt``.
        split: 'train' or 'val' (the val frames are the sequence's last ``val_fraction``).
        config: SequenceConfig (``cameras`` and ``drives`` do not apply).
        pose_estimator: as for ``KittiDepth``.
    """

    layout = "folder"

    def __init__(self, root: str | os.PathLike, split: str = "train", config: LoaderConfig | None = None,
                 pose_estimator: Any = None):
        super().__init__(root, split, config, pose_estimator)
        if self.config.drives is not None:
            raise ValueError("SequenceConfig.drives does not apply to the generic folder layout")
        image_dir, sparse_dir, K_path = self.root / "images", self.root / "sparse_depth", self.root / "intrinsics.txt"
        images = _files_by_stem(image_dir, IMAGE_SUFFIXES, "image")
        sparse = _files_by_stem(sparse_dir, SPARSE_SUFFIXES, "sparse depth")
        for stem in sorted(images):
            if stem not in sparse:
                raise FileNotFoundError(f"no sparse depth {_alternatives(sparse_dir, stem, SPARSE_SUFFIXES)} "
                                        f"for image {images[stem]}")
        for stem in sorted(sparse):
            if stem not in images:
                raise FileNotFoundError(f"no image {_alternatives(image_dir, stem, IMAGE_SUFFIXES)} "
                                        f"for sparse depth {sparse[stem]}")
        if not K_path.is_file():
            raise FileNotFoundError(f"generic folder: intrinsics file {K_path} not found (9 numbers of the 3 x 3 K)")
        K = read_intrinsics_txt(K_path)
        stems = sorted(images)
        frame_paths = tuple(images[s] for s in stems)
        chosen, boundary = split_frames(list(range(len(stems))), split, self.config.val_fraction)
        in_split = {i for i in range(len(stems)) if (boundary is None or i < boundary) == (split == "train")}
        self.sequence = _safe_key_part(self.root.resolve().name or "folder")

        def record_of(index: int) -> FolderRecord:
            return FolderRecord(name=stems[index], sparse_path=sparse[stems[index]], rgb_path=images[stems[index]],
                                K=K, drive=self.sequence, camera="images", frame=index, frame_paths=frame_paths,
                                stem=stems[index])

        val_frames = [] if boundary is None else list(range(boundary, len(stems)))
        guarded = self._guard_train_frames(str(self.root), [i for i in range(len(stems)) if i not in val_frames],
                                           val_frames, record_of)
        in_split -= guarded
        records = []
        for index in chosen:
            if index in guarded:
                continue
            record = record_of(index)
            if self.config.with_near:
                record.near_frames = _near_candidates(index, in_split, self.config.near_window)
                if not record.near_frames:
                    raise FileNotFoundError(f"{record.rgb_path}: no nearby frame of the {split} split within "
                                            f"+-{self.config.near_window} frames in {image_dir}")
            records.append(record)
        self._finish_listing(records, str(self.root))

    def _load_arrays(self, record: FolderRecord) -> dict[str, np.ndarray]:
        arrays = {"rgb": read_rgb(record.rgb_path), "d": read_sparse_depth(record.sparse_path)}
        check_sizes_agree(arrays, {"rgb": record.rgb_path, "d": record.sparse_path})
        return arrays

    def _pose_key(self, cache, record: FolderRecord, near_frame: int) -> str:
        near_stem = record.frame_paths[near_frame].stem
        return cache.make_key(record.drive, record.camera, _safe_key_part(record.stem), _safe_key_part(near_stem),
                              self.config.pose_method)


# ----------------------------------------------------------------------------------------------
# Example folder from the synthetic set
# ----------------------------------------------------------------------------------------------
def _synthetic_velodyne_raw(root: Path, drive: str, camera: str) -> dict[int, Path]:
    for split in ("train", "val"):
        found = png_stems(root / "data_depth_velodyne" / split / drive / "proj_depth" / "velodyne_raw" / camera)
        if found:
            return {int(stem): path for stem, path in found.items()}
    return {}


def _write_sparse(path_stem: Path, depth: np.ndarray, sparse_format: str) -> Path:
    """Write H x W metres as ``<stem>.png`` (uint16), ``.npy`` or ``.npz`` (key ``depth``); returns the path."""
    path = path_stem.with_name(f"{path_stem.name}.{sparse_format}")
    path.parent.mkdir(parents=True, exist_ok=True)
    if sparse_format == "png":
        write_depth_png(path, depth)
    elif sparse_format == "npy":
        np.save(path, depth.astype(np.float32))
    else:
        np.savez_compressed(path, depth=depth.astype(np.float32))
    return path


def export_generic_folder_from_synthetic(synthetic_root: str | os.PathLike, drive: str, out_dir: str | os.PathLike,
                                         camera: str = "image_02", sparse_format: str = "png") -> dict[str, Any]:
    """Write one synthetic drive as a generic folder (``images/``, ``sparse_depth/``, ``intrinsics.txt``).

    The sparse depth is the projection of the raw ``.bin`` scans when the set was generated with
    ``velodyne_bin=True`` (every frame), else the ``velodyne_raw`` PNGs (frames 5..N-6 only; the
    other frames are left out).

    Args:
        synthetic_root: a dataset written by ``synthetic.generate_dataset``.
        drive: its drive name, e.g. ``2011_09_26_drive_0001_sync``.
        out_dir: the folder to create (absent or empty).
        camera: 'image_02' or 'image_03' (the latter needs a stereo set).
        sparse_format: 'png' (uint16 metres x 256), 'npy' or 'npz' (float32 metres).
    Returns:
        {"out_dir", "n_frames", "source": "velodyne_bin" | "velodyne_raw", "image_hw"}.
    """
    if sparse_format not in ("png", "npy", "npz"):
        raise ValueError(f"sparse_format must be 'png', 'npy' or 'npz', got {sparse_format!r}")
    synthetic_root, out_dir = Path(synthetic_root), Path(out_dir)
    date = drive_date(drive, synthetic_root)
    drive_dir = synthetic_root / "kitti_raw" / date / drive
    images = {frame_number(p): p for p in png_stems(drive_dir / camera / "data").values()}
    if not images:
        raise FileNotFoundError(f"no images {drive_dir / camera / 'data'}/*.png in the synthetic set {synthetic_root}")
    if out_dir.exists() and any(out_dir.iterdir()):
        raise ValueError(f"output folder {out_dir} is not empty; choose a new folder")
    calib = synthetic_root / "kitti_raw" / date
    scans = _scan_files(drive_dir / "velodyne_points" / "data")
    hw = _image_hw(images[min(images)])
    if scans:
        P = velo_to_image(calib / "calib_cam_to_cam.txt", calib / "calib_velo_to_cam.txt", camera)
        frames = sorted(f for f in images if f in scans)
        depth_of = lambda f: project_velodyne(load_velodyne_bin(scans[f]), P, hw)  # noqa: E731
        source = "velodyne_bin"
    else:
        raw = _synthetic_velodyne_raw(synthetic_root, drive, camera)
        frames = sorted(f for f in images if f in raw)
        depth_of = lambda f: read_depth_png(raw[f])  # noqa: E731
        source = "velodyne_raw"
    if not frames:
        raise FileNotFoundError(f"no sparse depth (velodyne .bin or velodyne_raw PNG) for {drive} {camera} "
                                f"in {synthetic_root}")
    for frame in frames:
        name = f"{frame:010d}"
        (out_dir / "images").mkdir(parents=True, exist_ok=True)
        shutil.copyfile(images[frame], out_dir / "images" / f"{name}.png")
        _write_sparse(out_dir / "sparse_depth" / name, depth_of(frame), sparse_format)
    write_intrinsics_txt(out_dir / "intrinsics.txt", read_intrinsics(calib / "calib_cam_to_cam.txt", camera))
    return {"out_dir": str(out_dir), "n_frames": len(frames), "source": source, "image_hw": list(hw)}
