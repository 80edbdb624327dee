"""KITTI depth-completion dataset (official layout + raw tree; docs/conventions.md).

``KittiDepth(root, split, config)`` yields the batch dictionary of docs/conventions.md:
``rgb`` 3 x H x W, ``g`` 1 x H x W (0..255), ``d`` / ``gt`` / ``gt_dense`` / ``beam`` 1 x H x W
(metres; beam = stored index), ``K`` 3 x 3, ``rgb_near`` 3 x H x W, ``pose`` 4 x 4 ``T_{cur->near}``,
``pose_valid`` bool, ``pose_static`` bool, ``name`` str; with ``n_near=2`` also ``rgb_near2``, ``pose2``,
``pose_valid2``, ``pose_static2``.

The per-sample pipeline (nearby-frame choice, PnP pose through the cache, static-pair check, crop,
augmentation, tensors) lives in ``FrameDataset`` so that the GT-free loaders of
``dataloaders/raw_loader.py`` share it.

Files are paired by name (drive, camera, frame), never by listing order, and every partner is
checked when the dataset is built, so a broken tree fails at once rather than mid-epoch.
"""
from __future__ import annotations

import dataclasses
import json
import os
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
from torch.utils.data import Dataset

from dataloaders.calibration import read_intrinsics
from dataloaders.depth_io import read_depth_png, read_intrinsics_txt, read_rgb
from dataloaders import transforms as T
from dataloaders.sparsify import (HDL64E_ELEVATIONS_DEG, assign_beams_by_elevation, frame_rng,
                                  lidar_from_camera, parse_sparsify, sparsify_depth)
from inverse_warp import flip_pose, translation_parallax_px

SPLITS = ("train", "val", "select", "test_completion")
MODALITIES = ("d", "rgb", "rgbd", "g", "gd")
GREY_MODALITIES = ("g", "gd")
POSE_METHODS = ("sift", "orb")
SELECTION_DIR = Path("depth_selection") / "val_selection_cropped"
TEST_DIR = Path("depth_selection") / "test_depth_completion_anonymous"
STATIC_TRANSLATION_M = 0.0  # PnP translation (m) below which a pair is static; the reference's rule is 0.1
REFERENCE_STATIC_TRANSLATION_M = 0.1  # the reference implementation's threshold (--static-translation 0.1)
STATIC_PARALLAX_PX = 1.0  # median image motion (pixels) of the LiDAR points below which a pair is static
_SELECTION_NAME = re.compile(r"^(?P<drive>.+_sync)_velodyne_raw_(?P<frame>\d{10})_(?P<camera>image_0\d)$")


@dataclass
class LoaderConfig:
    """Options of ``KittiDepth`` (JSON-able: see ``to_dict`` / ``from_dict``).

    Attributes:
        modality: network input, one of MODALITIES; ``g`` is returned for 'g'/'gd', ``rgb`` always.
        raw_root: KITTI raw tree (RGB + calib); None = ``ROOT/kitti_raw``.
        crop_hw: (H, W) crop in pixels; None = 352 x 1216 when the image is that big, else the
            largest multiple of 32 per dimension. Bottom crop, centred horizontally.
        train_crop_hw: None, or (h, w): training samples (train split only) are then cut to a random
            h x w window inside the ``crop_hw`` crop (uniform position, drawn per sample and epoch):
            smaller, cheaper steps at the data's own pixel spacing; validation keeps ``crop_hw``.
        hflip: random horizontal flip (train split only).
        jitter: colour-jitter strength j (train split only): brightness, contrast and saturation
            factors each uniform in [1 - j, 1 + j]; the same jitter for rgb and rgb_near.
        with_near: also return a nearby frame and its PnP pose (photometric training).
        near_window: the nearby frame is drawn among t - w .. t + w (not t) present in the raw tree.
        n_near: nearby frames per sample, 1 or 2. With 2, ``k`` is drawn in 1..near_window and
            ``rgb_near`` / ``pose`` is frame t - k, ``rgb_near2`` / ``pose2`` frame t + k (each the
            closest present frame of its side; at a sequence end both come from the one side that
            has frames, and a sample with a single neighbour gets ``pose_valid2`` False).
        static_parallax_px: a PnP pose whose translation moves the current frame's LiDAR points by
            less than this median number of pixels (``inverse_warp.translation_parallax_px``, full-size image)
            marks a static pair (the car stood still, or moved too little for its distance to the
            scene: no parallax to learn depth from): ``pose_valid`` False, ``rgb_near`` = ``rgb``,
            ``pose`` = identity and ``pose_static`` True. 0 disables the check. Relative to the scene,
            unlike a translation threshold: 9 cm per frame towards a car 6.5 m ahead moves its points
            by ~4 px.
        static_translation_m: also a static pair when the PnP translation is shorter (metres); 0 (the
            default) disables it, 0.1 is the reference implementation's rule.
        pose_method: PnP feature type, 'sift' or 'orb'.
        pose_cache_dir: folder of the PnP pose cache; None = no cache.
        require_gt: list only samples with semi-dense GT and return ``gt``; False lists from
            velodyne_raw alone and never returns ``gt`` (self-supervised training, GT-free data).
        cameras: which cameras to list.
        max_samples: None, or keep this many samples, evenly spaced over the sorted list.
        seed: base seed of the per-sample random generator (with epoch and index).
        with_beam: also return ``beam`` (H x W, 0 = no point, k + 1 = scan line k): the synthetic set's
            beam-index images, else recovered from the points' elevations (``assign_beams_by_elevation``).
        sparsify: None, or thin the input ``d`` of every sample (dataloaders/sparsify.py):
            ``"beams:K"`` keeps K evenly spaced scan lines, ``"uniform:N"`` N uniform points,
            ``"uniform_match_beams:K"`` as many uniform points as ``beams:K`` keeps in that frame.
            Applied to the full image before the PnP pose, the crop and augmentation; fixed per
            frame (``sparsify.frame_rng``). Scan lines: the synthetic beam-index images, else
            ``assign_beams_by_elevation`` (real KITTI, calibration from the raw tree's date folder).
        n_beams_total: scan lines of the sensor for ``sparsify``; None = the synthetic set's
            (``dataset_info.json``), else the HDL-64E's 64.
    """
    modality: str = "rgbd"
    raw_root: str | None = None
    crop_hw: tuple[int, int] | None = None
    train_crop_hw: tuple[int, int] | None = None
    hflip: bool = True
    jitter: float = 0.1
    with_near: bool = False
    near_window: int = 3
    n_near: int = 1
    static_translation_m: float = STATIC_TRANSLATION_M
    static_parallax_px: float = STATIC_PARALLAX_PX
    pose_method: str = "sift"
    pose_cache_dir: str | None = None
    require_gt: bool = True
    cameras: tuple[str, ...] = ("image_02", "image_03")
    max_samples: int | None = None
    seed: int = 0
    with_beam: bool = False
    sparsify: str | None = None
    n_beams_total: int | None = None

    def __post_init__(self):
        if self.crop_hw is not None:
            self.crop_hw = tuple(int(v) for v in self.crop_hw)
            if len(self.crop_hw) != 2 or min(self.crop_hw) <= 0:
                raise ValueError(f"LoaderConfig.crop_hw must be None or (H, W) > 0, got {self.crop_hw}")
        if self.train_crop_hw is not None:
            self.train_crop_hw = tuple(int(v) for v in self.train_crop_hw)
            if len(self.train_crop_hw) != 2 or min(self.train_crop_hw) <= 0:
                raise ValueError(f"LoaderConfig.train_crop_hw must be None or (h, w) > 0, got {self.train_crop_hw}")
        if isinstance(self.cameras, str):
            self.cameras = (self.cameras,)
        self.cameras = tuple(self.cameras)
        if self.raw_root is not None:
            self.raw_root = str(self.raw_root)
        if self.pose_cache_dir is not None:
            self.pose_cache_dir = str(self.pose_cache_dir)
        if self.modality not in MODALITIES:
            raise ValueError(f"LoaderConfig.modality must be one of {MODALITIES}, got {self.modality!r}")
        if self.pose_method not in POSE_METHODS:
            raise ValueError(f"LoaderConfig.pose_method must be one of {POSE_METHODS}, got {self.pose_method!r}")
        if self.near_window < 1:
            raise ValueError(f"LoaderConfig.near_window must be >= 1, got {self.near_window}")
        if self.n_near not in (1, 2):
            raise ValueError(f"LoaderConfig.n_near must be 1 or 2, got {self.n_near}")
        if not self.static_translation_m >= 0:
            raise ValueError(f"LoaderConfig.static_translation_m must be >= 0, got {self.static_translation_m}")
        if not self.static_parallax_px >= 0:
            raise ValueError(f"LoaderConfig.static_parallax_px must be >= 0, got {self.static_parallax_px}")
        if not 0.0 <= self.jitter < 1.0:
            raise ValueError(f"LoaderConfig.jitter must be in [0, 1), got {self.jitter}")
        if self.max_samples is not None and self.max_samples < 1:
            raise ValueError(f"LoaderConfig.max_samples must be None or >= 1, got {self.max_samples}")
        if self.seed < 0:
            raise ValueError(f"LoaderConfig.seed must be >= 0, got {self.seed}")
        if not self.cameras:
            raise ValueError("LoaderConfig.cameras must name at least one camera")
        try:
            parse_sparsify(self.sparsify)
        except ValueError as exc:
            raise ValueError(f"LoaderConfig.sparsify: {exc}") from None
        if self.n_beams_total is not None and not 1 <= self.n_beams_total <= 255:
            raise ValueError(f"LoaderConfig.n_beams_total must be None or in 1..255, got {self.n_beams_total}")
        for camera in self.cameras:
            if not re.fullmatch(r"image_0[23]", camera):
                raise ValueError(f"LoaderConfig.cameras: expected 'image_02' or 'image_03', got {camera!r}")

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-serialisable dict (tuples become lists)."""
        out = dataclasses.asdict(self)
        out["cameras"] = list(self.cameras)
        out["crop_hw"] = None if self.crop_hw is None else list(self.crop_hw)
        return out

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True)

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> "LoaderConfig":
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(values) - known)
        if unknown:
            raise ValueError(f"LoaderConfig: unknown option(s) {unknown}")
        return cls(**values)


@dataclass
class SampleRecord:
    """Where one sample's files are. Paths are absolute; ``K`` is the full-image 3 x 3 intrinsics."""
    name: str
    sparse_path: Path
    rgb_path: Path
    K: np.ndarray
    gt_path: Path | None = None
    dense_path: Path | None = None
    beam_path: Path | None = None
    drive: str | None = None
    camera: str | None = None
    frame: int | None = None
    near_frames: tuple[int, ...] = ()
    raw_image_dir: Path | None = None  # where the nearby frames live

    def near_rgb_path(self, near_frame: int) -> Path:
        return self.raw_image_dir / f"{near_frame:010d}.png"


# ----------------------------------------------------------------------------------------------
# Listing
# ----------------------------------------------------------------------------------------------
def png_stems(folder: Path) -> dict[str, Path]:
    """stem -> path of the ``.png`` files directly in ``folder`` (empty when it does not exist)."""
    if not folder.is_dir():
        return {}
    with os.scandir(folder) as entries:
        return {e.name[:-4]: Path(e.path) for e in entries if e.name.endswith(".png") and e.is_file()}


def frame_number(path: Path) -> int:
    if not path.stem.isdigit():
        raise ValueError(f"{path}: KITTI frame files are named <frame:010d>.png")
    return int(path.stem)


def drive_date(drive: str, where: Path) -> str:
    date = drive[:10]
    if not re.fullmatch(r"\d{4}_\d{2}_\d{2}", date):
        raise ValueError(f"{where}: drive folder {drive!r} does not start with a date (YYYY_MM_DD)")
    return date


class RawTree:
    """Per-date calibration and per-(drive, camera) frame listings of the raw tree, read once."""

    def __init__(self, raw_root: Path):
        if not raw_root.is_dir():
            raise FileNotFoundError(f"KITTI raw tree (RGB images and calibration) not found: {raw_root} "
                                    "(LoaderConfig.raw_root)")
        self.raw_root = raw_root
        self._K: dict[tuple[str, str], np.ndarray] = {}
        self._frames: dict[tuple[str, str], dict[int, Path]] = {}

    def intrinsics(self, date: str, camera: str, needed_by: Path) -> np.ndarray:
        key = (date, camera)
        if key not in self._K:
            calib = self.raw_root / date / "calib_cam_to_cam.txt"
            if not calib.is_file():
                raise FileNotFoundError(f"calibration file {calib} not found (needed by {needed_by})")
            self._K[key] = read_intrinsics(calib, camera)
        return self._K[key]

    def image_dir(self, drive: str, camera: str) -> Path:
        return self.raw_root / drive[:10] / drive / camera / "data"

    def frames(self, drive: str, camera: str) -> dict[int, Path]:
        key = (drive, camera)
        if key not in self._frames:
            self._frames[key] = {frame_number(p): p for p in png_stems(self.image_dir(drive, camera)).values()}
        return self._frames[key]


def _synthetic_extra(root: Path, drive: str, kind: str, camera: str, frame: int) -> Path:
    return root / "synthetic_extras" / drive / kind / camera / f"{frame:010d}.png"


def _list_raw_split(root: Path, split: str, config: LoaderConfig) -> list[SampleRecord]:
    """Samples of the train/val split: velodyne_raw PNGs paired by name with GT, RGB and calib."""
    velo_root = root / "data_depth_velodyne" / split
    gt_root = root / "data_depth_annotated" / split
    raw = RawTree(Path(config.raw_root) if config.raw_root else root / "kitti_raw")
    if not velo_root.is_dir():
        raise FileNotFoundError(f"split {split!r}: folder {velo_root} not found")
    records = []
    for drive in sorted(p.name for p in velo_root.iterdir() if p.is_dir()):
        date = drive_date(drive, velo_root / drive)
        for camera in config.cameras:
            sparse = png_stems(velo_root / drive / "proj_depth" / "velodyne_raw" / camera)
            if not sparse:
                continue
            gt_dir = gt_root / drive / "proj_depth" / "groundtruth" / camera
            gts = png_stems(gt_dir) if config.require_gt else {}
            rgbs = raw.frames(drive, camera)
            # a drive split between train and val (scripts/accumulate_lidar.py's targets): the other split's
            # frames are no nearby frames, or training would see the validation images through the photometric term
            other = root / "data_depth_velodyne" / ("val" if split == "train" else "train") / drive / "proj_depth" \
                / "velodyne_raw" / camera
            other_frames = {frame_number(path) for path in png_stems(other).values()}
            nearby = {frame: path for frame, path in rgbs.items() if frame not in other_frames}
            for stem in sorted(sparse):
                sparse_path = sparse[stem]
                frame = frame_number(sparse_path)
                gt_path = None
                if config.require_gt:
                    gt_path = gts.get(stem)
                    if gt_path is None:
                        raise FileNotFoundError(f"no ground truth {gt_dir / (stem + '.png')} for {sparse_path} "
                                                "(set require_gt=False to list without GT)")
                if frame not in rgbs:
                    raise FileNotFoundError(f"no RGB image {raw.image_dir(drive, camera) / (stem + '.png')} "
                                            f"for {sparse_path}")
                record = SampleRecord(
                    name=f"{drive}/{camera}/{stem}", sparse_path=sparse_path, rgb_path=rgbs[frame],
                    K=raw.intrinsics(date, camera, sparse_path), gt_path=gt_path, drive=drive,
                    camera=camera, frame=frame, raw_image_dir=raw.image_dir(drive, camera))
                if config.with_near:
                    record.near_frames = near_frames_of(frame, nearby, config.near_window, record)
                _attach_synthetic_extras(record, root, config)
                records.append(record)
    if not records:
        raise FileNotFoundError(f"split {split!r}: no velodyne_raw PNGs for cameras {list(config.cameras)} "
                                f"under {velo_root}/<drive>/proj_depth/velodyne_raw/")
    return records


def near_frames_of(frame: int, available: dict[int, Path], window: int, record: SampleRecord) -> tuple[int, ...]:
    near = tuple(frame + off for off in range(-window, window + 1) if off != 0 and frame + off in available)
    if not near:
        raise FileNotFoundError(f"{record.sparse_path}: no nearby frame within +-{window} of frame {frame} "
                                f"in {record.raw_image_dir}")
    return near


def _attach_synthetic_extras(record: SampleRecord, root: Path, config: LoaderConfig) -> None:
    dense = _synthetic_extra(root, record.drive, "dense_depth", record.camera, record.frame)
    if dense.is_file():
        record.dense_path = dense
    spec = parse_sparsify(config.sparsify)
    beam = _synthetic_extra(root, record.drive, "beam_index", record.camera, record.frame)
    if spec is not None and spec.needs_beams and beam.is_file():
        record.beam_path = beam
    if config.with_beam and (root / "synthetic_extras").is_dir():  # a real set: from the elevations (__getitem__)
        if not beam.is_file():
            raise FileNotFoundError(f"with_beam=True but beam index {beam} for {record.sparse_path} is missing")
        record.beam_path = beam


def _list_selection(root: Path, config: LoaderConfig) -> list[SampleRecord]:
    """Samples of depth_selection/val_selection_cropped, paired by the selection file names."""
    base = root / SELECTION_DIR
    sparse = png_stems(base / "velodyne_raw")
    if not sparse:
        raise FileNotFoundError(f"split 'select': no PNGs in {base / 'velodyne_raw'}")
    images, gts = png_stems(base / "image"), png_stems(base / "groundtruth_depth")
    denses = png_stems(base / "dense_depth_synthetic")
    records = []
    for stem in sorted(sparse):
        match = _SELECTION_NAME.match(stem)
        if match is None:
            raise ValueError(f"{sparse[stem]}: selection files are named "
                             "<drive>_velodyne_raw_<frame>_image_0X.png")
        if match["camera"] not in config.cameras:
            continue
        drive, frame, camera = match["drive"], match["frame"], match["camera"]
        image_stem = f"{drive}_image_{frame}_{camera}"
        if image_stem not in images:
            raise FileNotFoundError(f"no image {base / 'image' / (image_stem + '.png')} for {sparse[stem]}")
        K_path = base / "intrinsics" / f"{image_stem}.txt"
        if not K_path.is_file():
            raise FileNotFoundError(f"no intrinsics {K_path} for {sparse[stem]}")
        gt_path = None
        if config.require_gt:
            gt_stem = f"{drive}_groundtruth_depth_{frame}_{camera}"
            gt_path = gts.get(gt_stem)
            if gt_path is None:
                raise FileNotFoundError(f"no ground truth {base / 'groundtruth_depth' / (gt_stem + '.png')} "
                                        f"for {sparse[stem]}")
        records.append(SampleRecord(
            name=stem, sparse_path=sparse[stem], rgb_path=images[image_stem], K=read_intrinsics_txt(K_path),
            gt_path=gt_path, dense_path=denses.get(f"{drive}_dense_depth_{frame}_{camera}"),
            drive=drive, camera=camera, frame=int(frame)))
    if not records:
        raise FileNotFoundError(f"split 'select': no files for cameras {list(config.cameras)} "
                                f"in {base / 'velodyne_raw'}")
    return records


def _list_test(root: Path) -> list[SampleRecord]:
    """Samples of depth_selection/test_depth_completion_anonymous (no ground truth)."""
    base = root / TEST_DIR
    sparse = png_stems(base / "velodyne_raw")
    if not sparse:
        raise FileNotFoundError(f"split 'test_completion': no PNGs in {base / 'velodyne_raw'}")
    images = png_stems(base / "image")
    records = []
    for stem in sorted(sparse):
        if stem not in images:
            raise FileNotFoundError(f"no image {base / 'image' / (stem + '.png')} for {sparse[stem]}")
        K_path = base / "intrinsics" / f"{stem}.txt"
        if not K_path.is_file():
            raise FileNotFoundError(f"no intrinsics {K_path} for {sparse[stem]}")
        records.append(SampleRecord(name=stem, sparse_path=sparse[stem], rgb_path=images[stem],
                                    K=read_intrinsics_txt(K_path)))
    return records


def evenly_spaced(records: list[SampleRecord], max_samples: int | None) -> list[SampleRecord]:
    if max_samples is None or max_samples >= len(records):
        return records
    picks = np.unique(np.round(np.linspace(0, len(records) - 1, max_samples)).astype(np.int64))
    return [records[i] for i in picks]


def _check_dense_complete(records: list[SampleRecord]) -> None:
    """gt_dense must be present for all samples or none, so batches have the same keys."""
    have = [r.dense_path is not None for r in records]
    if any(have) and not all(have):
        missing = records[have.index(False)]
        raise FileNotFoundError(f"synthetic dense depth exists for some samples but not for {missing.sparse_path} "
                                f"(sample {missing.name})")


# ----------------------------------------------------------------------------------------------
# Nearby frames
# ----------------------------------------------------------------------------------------------
# Batch keys of the nearby-frame slots: (image, pose, pose valid, static pair).
NEAR_KEYS = (("rgb_near", "pose", "pose_valid", "pose_static"),
             ("rgb_near2", "pose2", "pose_valid2", "pose_static2"))


@dataclass
class NearFrame:
    """One nearby frame of a sample, before crop and augmentation.

    Attributes:
        rgb: H x W x 3 image (the current image when ``valid`` is False).
        pose: 4 x 4 ``T_{cur->near}`` (metres); identity when ``valid`` is False.
        valid: PnP succeeded and the pair is not static.
        static: PnP succeeded but the pair is static (``LoaderConfig.static_parallax_px`` /
            ``static_translation_m``).
    """
    rgb: np.ndarray
    pose: np.ndarray
    valid: bool
    static: bool = False


def _closest(frames: list[int], target: int, frame: int) -> int | None:
    """The member of ``frames`` nearest to ``target`` (ties: the one nearer to ``frame``); None if empty."""
    if not frames:
        return None
    return min(frames, key=lambda f: (abs(f - target), abs(f - frame)))


def choose_near_frames(frame: int, candidates: tuple[int, ...], n_near: int, window: int,
                       rng: np.random.Generator) -> list[int | None]:
    """Frame numbers of the nearby frames of ``frame`` (see ``LoaderConfig.n_near``).

    Args:
        candidates: the present frames within ``frame +- window`` (not ``frame``), non-empty.
    Returns:
        ``[near]`` for ``n_near=1`` (uniform among the candidates); ``[t - k side, t + k side]`` for 2,
        the second None when ``frame`` has a single candidate.
    """
    if n_near == 1:
        return [int(candidates[rng.integers(len(candidates))])]
    k = int(rng.integers(1, window + 1))
    before = sorted(f for f in candidates if f < frame)
    after = sorted(f for f in candidates if f > frame)
    first, second = _closest(before, frame - k, frame), _closest(after, frame + k, frame)
    if first is None:  # sequence start: both frames from the later side
        first, second = second, _closest([f for f in after if f != second], frame + k, frame)
    elif second is None:  # sequence end: both from the earlier side
        second = _closest([f for f in before if f != first], frame - k, frame)
    return [first, second]


# ----------------------------------------------------------------------------------------------
# Dataset
# ----------------------------------------------------------------------------------------------
class FrameDataset(Dataset):
    """The per-sample pipeline shared by every loader (KITTI official layout, raw drives, folders).

    A subclass fills ``self.samples`` (``SampleRecord`` list) and implements ``_load_arrays``
    (full-size ``rgb`` H x W x 3 uint8 and ``d`` H x W metres, plus any other H x W arrays).
    ``__getitem__`` then: nearby frame(s) + PnP pose through the pose cache (on the uncropped,
    unflipped images with the full-image K), static-pair check, crop (``crop_hw``, bottom-centred),
    train-split flip + colour jitter, the ``_finish_arrays`` hook (after the crop), grey image,
    tensors (``C x H x W`` float32), ``K`` 3 x 3, pose keys (``NEAR_KEYS``), ``_extra_items``, ``name``.

    Randomness (nearby frame, flip, jitter) comes from a generator seeded by
    ``(config.seed, epoch, index)``; call ``set_epoch`` before each epoch (with non-persistent
    DataLoader workers, which receive a fresh copy of the dataset every epoch).

    Attributes:
        gt_kind: what ``batch["gt"]`` holds: "semi_dense" (KITTI annotations), "heldout_lidar"
            (LiDAR points withheld from the input), or None (no ``gt``).
    """
    gt_kind: str | None = None

    def __init__(self, split: str, config: LoaderConfig, pose_estimator: Any = None):
        self.split = split
        self.config = config
        self.is_train = split == "train"
        self.epoch = 0
        self._pose_estimator = pose_estimator
        self._pose_cache = None
        self._pose_tables = None  # dataloaders.pose_table.PoseTables, built on first use
        self._sparsify = parse_sparsify(config.sparsify)
        self._lidar_calib: dict[tuple[str, str], np.ndarray | None] = {}
        self.n_beams_total = config.n_beams_total or len(HDL64E_ELEVATIONS_DEG)
        self.samples: list[SampleRecord] = []

    def __len__(self) -> int:
        return len(self.samples)

    def check_sparsify(self) -> None:
        """Raise ValueError (naming the spec) if ``config.sparsify`` asks for more scan lines than the sensor
        has, before any sample is read (it would otherwise fail on the first one, mid-run)."""
        spec = self._sparsify
        if spec is not None and spec.needs_beams and spec.count > self.n_beams_total:
            raise ValueError(f"sparsify {spec}: the LiDAR of this data has only {self.n_beams_total} scan lines")

    def set_epoch(self, epoch: int) -> None:
        """Select the epoch that seeds the per-sample random generators (>= 0)."""
        if epoch < 0:
            raise ValueError(f"epoch must be >= 0, got {epoch}")
        self.epoch = int(epoch)

    def rng_for(self, index: int) -> np.random.Generator:
        """The random generator of sample ``index`` in the current epoch."""
        return np.random.default_rng([self.config.seed, self.epoch, index])

    def __getitem__(self, index: int) -> dict[str, Any]:
        index = range(len(self.samples))[index]  # negative indices; IndexError past the end
        record = self.samples[index]
        rng = self.rng_for(index)
        arrays = self._load_arrays(record)
        K = np.asarray(record.K, dtype=np.float64)
        arrays = self._sparsify_input(record, arrays, K)
        if self.config.with_beam and "beam" not in arrays:  # a real scan: its lasers from the elevations
            arrays["beam"] = assign_beams_by_elevation(arrays["d"], K, self._lidar_from_camera(record))
        nears = self._load_nears(record, arrays, K, rng) if self.config.with_near else []
        for keys, near in zip(NEAR_KEYS, nears):
            arrays[keys[0]] = near.rgb

        top, left, crop_hw = self._crop_box(arrays["rgb"].shape[:2])
        if self.is_train and self.config.train_crop_hw is not None:  # a window of that crop, cut in one go
            window_top, window_left = T.random_crop_box(crop_hw, self.config.train_crop_hw, rng)
            top, left, crop_hw = top + window_top, left + window_left, self.config.train_crop_hw
        arrays, K = T.crop_sample(arrays, K, top, left, crop_hw)
        poses = [near.pose for near in nears]
        if self.is_train:
            arrays, K, poses = self._augment(arrays, K, poses, rng)
        arrays = self._finish_arrays(record, arrays)
        if self.config.modality in GREY_MODALITIES:
            arrays["g"] = T.rgb_to_grey(arrays["rgb"])

        sample = {key: to_chw_tensor(value) for key, value in arrays.items()}
        sample["K"] = torch.from_numpy(K.astype(np.float32))
        for keys, near, pose in zip(NEAR_KEYS, nears, poses):
            sample[keys[1]] = torch.from_numpy(np.asarray(pose, dtype=np.float32))
            sample[keys[2]] = torch.tensor(bool(near.valid))
            sample[keys[3]] = torch.tensor(bool(near.static))
        sample.update(self._extra_items(record))
        sample["name"] = record.name
        return sample

    def input_depth(self, index: int) -> np.ndarray:
        """The input LiDAR ``d`` of sample ``index`` as ``__getitem__`` crops it (h x w metres, 0 = none),
        without the nearby frames, their PnP poses or augmentation (a flip keeps its values)."""
        record = self.samples[range(len(self.samples))[index]]
        arrays = self._sparsify_input(record, self._load_arrays(record), np.asarray(record.K, dtype=np.float64))
        top, left, crop_hw = self._crop_box(arrays["d"].shape[:2])
        return T.crop_array(arrays["d"], top, left, crop_hw)

    def _crop_box(self, image_hw: tuple[int, int]) -> tuple[int, int, tuple[int, int]]:
        """(top, left, crop h x w) of the bottom-centred crop of a full-size image of ``image_hw``."""
        crop_hw = self.config.crop_hw or T.auto_crop_hw(image_hw)
        top, left = T.bottom_crop_box(image_hw, crop_hw)
        return top, left, crop_hw

    # -- hooks -----------------------------------------------------------------------------------
    def _load_arrays(self, record: SampleRecord) -> dict[str, np.ndarray]:
        """Full-size arrays of a sample: at least ``rgb`` (H x W x 3 uint8) and ``d`` (H x W metres)."""
        raise NotImplementedError(f"{type(self).__name__} must implement _load_arrays")

    def _finish_arrays(self, record: SampleRecord, arrays: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """Last change to the cropped, augmented arrays (e.g. withholding LiDAR points); default none."""
        return arrays

    def _extra_items(self, record: SampleRecord) -> dict[str, Any]:
        """Extra batch entries of a sample; default none."""
        return {}

    # -- sparsification (sparsity study) ------------------------------------------------------
    def _sparsify_input(self, record: SampleRecord, arrays: dict[str, np.ndarray], K: np.ndarray
                        ) -> dict[str, np.ndarray]:
        """``config.sparsify`` applied to the full-size ``d`` (H x W metres); the beam index keeps only
        the surviving points and is dropped unless ``config.with_beam``."""
        spec = self._sparsify
        if spec is None:
            return arrays
        beam = arrays.get("beam")
        if spec.needs_beams and beam is None:
            beam = assign_beams_by_elevation(arrays["d"], K, self._lidar_from_camera(record))
            if self.config.with_beam:  # kept (for the surviving points) rather than assigned again afterwards
                arrays = {**arrays, "beam": beam}
        d = sparsify_depth(arrays["d"], spec, frame_rng(self.config.seed, record.name), beam, self.n_beams_total)
        out = {**arrays, "d": d}
        if "beam" in out:
            if self.config.with_beam:
                out["beam"] = np.where(d > 0, out["beam"], 0).astype(out["beam"].dtype)
            else:
                del out["beam"]
        return out

    def _lidar_from_camera(self, record: SampleRecord) -> np.ndarray | None:
        """4 x 4 camera -> Velodyne transform of a real sample from the raw tree's calibration
        (``<raw>/<date>/calib_{cam_to_cam,velo_to_cam}.txt``); None (KITTI's nominal mounting) without."""
        raw_root = self._raw_root()
        if raw_root is None or record.drive is None or record.camera is None:
            return None
        key = (record.drive[:10], record.camera)
        if key not in self._lidar_calib:
            folder = raw_root / key[0]
            cam, velo = folder / "calib_cam_to_cam.txt", folder / "calib_velo_to_cam.txt"
            self._lidar_calib[key] = (lidar_from_camera(cam, velo, record.camera)
                                      if cam.is_file() and velo.is_file() else None)
        return self._lidar_calib[key]

    def _raw_root(self) -> Path | None:
        """The KITTI raw tree holding the calibration files, if known."""
        return Path(self.config.raw_root) if self.config.raw_root else None

    # -- augmentation ----------------------------------------------------------------------------
    def _augment(self, arrays: dict[str, np.ndarray], K: np.ndarray, poses: list[np.ndarray],
                 rng: np.random.Generator) -> tuple[dict[str, np.ndarray], np.ndarray, list[np.ndarray]]:
        """Random flip (arrays, 3 x 3 K, 4 x 4 poses) then one colour jitter shared by all the images."""
        if self.config.hflip and rng.random() < 0.5:
            arrays, K, _ = T.hflip_sample(arrays, K)
            poses = [np.asarray(flip_pose(np.asarray(pose, dtype=np.float64))) for pose in poses]
        if self.config.jitter > 0:
            params = T.sample_jitter(rng, self.config.jitter)
            keys = [k for k in ("rgb", "rgb_near", "rgb_near2") if k in arrays]
            arrays = {**arrays, **dict(zip(keys, T.apply_jitter([arrays[k] for k in keys], params)))}
        return arrays, K, poses

    # -- nearby frames ---------------------------------------------------------------------------
    def _load_nears(self, record: SampleRecord, arrays: dict[str, np.ndarray], K: np.ndarray,
                    rng: np.random.Generator) -> list[NearFrame]:
        """``config.n_near`` nearby frames (an empty slot: the current image, identity, not valid)."""
        chosen = choose_near_frames(record.frame, record.near_frames, self.config.n_near,
                                    self.config.near_window, rng)
        return [NearFrame(arrays["rgb"].copy(), np.eye(4), False) if frame is None
                else self._load_near(record, frame, arrays, K) for frame in chosen]

    def _load_near(self, record: SampleRecord, near_frame: int, arrays: dict[str, np.ndarray],
                   K: np.ndarray) -> NearFrame:
        """Nearby RGB (H x W x 3) and ``T_{cur->near}``; on PnP failure or a static pair the current RGB + identity."""
        near_path = record.near_rgb_path(near_frame)
        rgb_near = read_rgb(near_path)
        check_sizes_agree({"rgb": arrays["rgb"], "rgb_near": rgb_near},
                          {"rgb": record.rgb_path, "rgb_near": near_path})
        result = self._relative_pose(record, near_frame, arrays["rgb"], arrays["d"], rgb_near, K)
        pose = np.asarray(result.T, dtype=np.float64) if result.success else None
        if pose is None or pose.shape != (4, 4) or not np.all(np.isfinite(pose)):
            return NearFrame(arrays["rgb"].copy(), np.eye(4), False)
        if self.is_static_pair(pose, arrays["d"], K):
            return NearFrame(arrays["rgb"].copy(), np.eye(4), False, static=True)
        return NearFrame(rgb_near, pose, True)

    def is_static_pair(self, pose: np.ndarray, d: np.ndarray, K: np.ndarray) -> bool:
        """Whether a PnP pose ``T_{cur->near}`` (4 x 4) makes a static pair, for the current frame's
        full-size LiDAR ``d`` (H x W metres) and K: too little parallax, or (when set) too short a translation."""
        t = np.asarray(pose, dtype=np.float64)[:3, 3]
        if float(np.linalg.norm(t)) < self.config.static_translation_m:
            return True
        return (self.config.static_parallax_px > 0
                and translation_parallax_px(d, K, t) < self.config.static_parallax_px)

    def _relative_pose(self, record: SampleRecord, near_frame: int, rgb: np.ndarray, d: np.ndarray,
                       rgb_near: np.ndarray, K: np.ndarray):
        """PnP pose of the uncropped, unflipped pair: from the precomputed pose table of its drive and
        camera (``dataloaders/pose_table.py``), else the per-pair pose cache, else PnP now (cached)."""
        cache, key = self._get_pose_cache(), None
        if cache is not None:
            key = self.pair_key(record, near_frame)
            tables = self._get_pose_tables()
            tabled = None if tables is None else tables.lookup(record.drive, record.camera, key)
            if tabled is not None:
                return tabled
            cached = cache.get(key)
            if cached is not None:
                return cached
        result = self._get_pose_estimator().estimate(rgb, d, rgb_near, K)
        if cache is not None:
            cache.put(key, result)
        return result

    def _pose_key(self, cache, record: SampleRecord, near_frame: int) -> str:
        """Pose-cache key of the pair (record, near_frame)."""
        return cache.make_key(record.drive, record.camera, record.frame, near_frame, self.config.pose_method)

    @property
    def sparsify_tag(self) -> str | None:
        """Names the thinned LiDAR in pose keys and table names (its PnP poses are other poses): the spec's
        tag, with the seed for the random kinds (``frame_rng(seed, name)`` draws their points)."""
        spec = self._sparsify
        if spec is None:
            return None
        return spec.tag + (f"_seed{self.config.seed}" if spec.kind.startswith("uniform") and self.config.seed else "")

    def pair_key(self, record: SampleRecord, near_frame: int) -> str:
        """Key of the pair (record, near_frame) in the pose cache and the pose tables."""
        from dataloaders.pose_estimator import PoseCache
        key = self._pose_key(PoseCache, record, near_frame)
        return key if self._sparsify is None else f"{key}__{self.sparsify_tag}"  # thinned LiDAR: other poses

    def _get_pose_tables(self):
        """The precomputed pose tables under the pose cache folder (None without a cache folder, or
        with an estimator that is not a ``PoseEstimator``: the tables hold PoseEstimator poses)."""
        if self.config.pose_cache_dir is None:
            return None
        if self._pose_tables is None:
            estimator = self._get_pose_estimator()
            if not hasattr(estimator, "settings"):
                return None
            from dataloaders.pose_table import PoseTables
            self._pose_tables = PoseTables(self.config.pose_cache_dir, self.config.pose_method,
                                           self.sparsify_tag, estimator.settings())
        return self._pose_tables

    def _get_pose_estimator(self):
        if self._pose_estimator is None:
            from dataloaders.pose_estimator import PoseEstimator
            self._pose_estimator = PoseEstimator(method=self.config.pose_method)
        return self._pose_estimator

    def _get_pose_cache(self):
        if self.config.pose_cache_dir is None:
            return None
        if self._pose_cache is None:
            from dataloaders.pose_estimator import PoseCache
            self._pose_cache = PoseCache(self.config.pose_cache_dir)
        return self._pose_cache


class KittiDepth(FrameDataset):
    """KITTI depth completion (official layout), one sample per (drive, camera, frame).

    Args:
        root: dataset root (docs/conventions.md layout).
        split: 'train', 'val', 'select' or 'test_completion'.
        config: LoaderConfig.
        pose_estimator: object with ``estimate(rgb_cur, depth_cur, rgb_near, K) -> PoseResult``;
            None = ``PoseEstimator(config.pose_method)`` built on first use (once per worker).

    Sample pipeline and randomness: ``FrameDataset``.
    """

    def __init__(self, root: str | os.PathLike, split: str, config: LoaderConfig | None = None,
                 pose_estimator: Any = None):
        config = LoaderConfig() if config is None else config
        if split not in SPLITS:
            raise ValueError(f"split must be one of {SPLITS}, got {split!r}")
        self.root = Path(root)
        if not self.root.is_dir():
            raise FileNotFoundError(f"dataset root not found: {self.root}")
        if config.with_near and split in ("select", "test_completion"):
            raise ValueError(f"with_near needs the raw sequences; split {split!r} has single cropped frames")
        if config.with_beam and split in ("select", "test_completion"):
            raise ValueError(f"with_beam needs the train/val splits' full frames, not {split!r}")
        super().__init__(split, config, pose_estimator)
        self._synthetic_beams = synthetic_beam_count(self.root)
        if config.n_beams_total is None:
            self.n_beams_total = self._synthetic_beams or self.n_beams_total
        spec = self._sparsify
        if spec is not None and spec.needs_beams and self._synthetic_beams and split not in ("train", "val"):
            raise ValueError(f"sparsify {spec} on the synthetic set needs its beam-index images, which only the "
                             f"train/val splits have, not {split!r} (use the full val split: main.py --val full)")
        if split in ("train", "val"):
            records = _list_raw_split(self.root, split, config)
        elif split == "select":
            records = _list_selection(self.root, config)
        else:
            records = _list_test(self.root)
        _check_dense_complete(records)
        self.samples = evenly_spaced(records, config.max_samples)
        self.gt_kind = "semi_dense" if any(r.gt_path is not None for r in self.samples) else None

    def _raw_root(self) -> Path:
        return Path(self.config.raw_root) if self.config.raw_root else self.root / "kitti_raw"

    def _load_arrays(self, record: SampleRecord) -> dict[str, np.ndarray]:
        """Full-size arrays: rgb H x W x 3 uint8, d/gt/gt_dense H x W metres, beam H x W."""
        arrays = {"rgb": read_rgb(record.rgb_path), "d": read_depth_png(record.sparse_path)}
        paths = {"rgb": record.rgb_path, "d": record.sparse_path}
        if record.gt_path is not None:
            arrays["gt"], paths["gt"] = read_depth_png(record.gt_path), record.gt_path
        if record.dense_path is not None:
            arrays["gt_dense"], paths["gt_dense"] = read_depth_png(record.dense_path), record.dense_path
        if record.beam_path is not None:
            arrays["beam"], paths["beam"] = _read_beam_png(record.beam_path), record.beam_path
        check_sizes_agree(arrays, paths)
        return arrays


def synthetic_beam_count(root: Path) -> int | None:
    """LiDAR beams of a synthetic set (``ROOT/dataset_info.json``), None for other datasets."""
    info = root / "dataset_info.json"
    if not info.is_file():
        return None
    try:
        return int(json.loads(info.read_text())["lidar"]["n_beams"])
    except (ValueError, KeyError, TypeError) as exc:
        raise ValueError(f"{info}: cannot read lidar.n_beams ({exc})") from None


def _read_beam_png(path: Path) -> np.ndarray:
    """H x W uint8 beam index (0 = no point, k + 1 = beam k)."""
    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if raw is None:
        raise ValueError(f"cannot decode beam index PNG: {path}")
    if raw.dtype != np.uint8 or raw.ndim != 2:
        raise ValueError(f"{path}: beam index must be a single-channel 8-bit PNG, got {raw.dtype} {raw.shape}")
    return raw


def check_sizes_agree(arrays: dict[str, np.ndarray], paths: dict[str, Path]) -> None:
    sizes = {key: tuple(arrays[key].shape[:2]) for key in arrays}
    if len(set(sizes.values())) > 1:
        detail = ", ".join(f"{paths[k]} is {h}x{w}" for k, (h, w) in sizes.items())
        raise ValueError(f"sample files differ in size (HxW): {detail}")


def to_chw_tensor(array: np.ndarray) -> torch.Tensor:
    """H x W or H x W x C array -> C x H x W float32 tensor."""
    if array.ndim == 2:
        array = array[..., None]
    return torch.from_numpy(np.ascontiguousarray(array.transpose(2, 0, 1), dtype=np.float32))
