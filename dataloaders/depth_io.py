"""Reading and writing KITTI-format files: uint16 depth PNGs, RGB images, intrinsics text.

Depth PNGs store metres x 256 as uint16 with 0 = missing (the KITTI devkit convention).
Every reader raises a ``ValueError`` that names the offending file.
"""
from __future__ import annotations

import os
import shutil
from pathlib import Path

import cv2
import numpy as np

DEPTH_SCALE = 256.0
MAX_DEPTH_PNG = 65535 / DEPTH_SCALE  # largest depth a uint16 PNG can hold, metres


def read_depth_png(path: str | os.PathLike, expected_hw: tuple[int, int] | None = None) -> np.ndarray:
    """Read a KITTI depth PNG.

    Returns:
        H x W float32 depth in metres, 0 where the file has no measurement.
    Raises:
        FileNotFoundError if the file is missing; ValueError if it is not a 16-bit single-channel
        PNG or its size differs from ``expected_hw``.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"depth PNG not found: {path}")
    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if raw is None:
        raise ValueError(f"cannot decode depth PNG: {path}")
    if raw.dtype != np.uint16:
        raise ValueError(
            f"{path}: depth PNGs must be 16-bit (metres x 256, KITTI format), got {raw.dtype}; "
            "an 8-bit PNG cannot hold depth")
    if raw.ndim != 2:
        raise ValueError(f"{path}: depth PNG must have one channel, got shape {raw.shape}")
    if expected_hw is not None and tuple(raw.shape) != tuple(expected_hw):
        raise ValueError(f"{path}: depth PNG is {raw.shape[0]}x{raw.shape[1]} (HxW), "
                         f"expected {expected_hw[0]}x{expected_hw[1]}")
    return raw.astype(np.float32) / DEPTH_SCALE


def depth_to_uint16(depth: np.ndarray) -> np.ndarray:
    """H x W metres (float) -> H x W uint16 (metres x 256, rounded, 0 = missing, clipped)."""
    depth = np.asarray(depth, dtype=np.float64)
    depth = np.where(np.isfinite(depth) & (depth > 0), depth, 0.0)
    return np.clip(np.round(depth * DEPTH_SCALE), 0, 65535).astype(np.uint16)


def write_depth_png(path: str | os.PathLike, depth: np.ndarray, durable: bool = True) -> None:
    """Write H x W depth in metres as a KITTI uint16 PNG (atomically: temp file, fsync unless not
    ``durable``, rename)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    _atomic_imwrite(path, depth_to_uint16(depth), durable)


def read_rgb(path: str | os.PathLike, expected_hw: tuple[int, int] | None = None) -> np.ndarray:
    """Read a colour image. Returns H x W x 3 uint8 in RGB order."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"image not found: {path}")
    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise ValueError(f"cannot decode image: {path}")
    if expected_hw is not None and tuple(bgr.shape[:2]) != tuple(expected_hw):
        raise ValueError(f"{path}: image is {bgr.shape[0]}x{bgr.shape[1]} (HxW), "
                         f"expected {expected_hw[0]}x{expected_hw[1]}")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def write_rgb(path: str | os.PathLike, rgb: np.ndarray, durable: bool = True) -> None:
    """Write an H x W x 3 uint8 RGB image (atomically; fsynced unless not ``durable``)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    _atomic_imwrite(path, cv2.cvtColor(np.ascontiguousarray(rgb, dtype=np.uint8), cv2.COLOR_RGB2BGR), durable)


def write_mask_png(path: str | os.PathLike, mask: np.ndarray, durable: bool = True) -> None:
    """Write an H x W boolean mask as an 8-bit single-channel PNG, 255 = true, 0 = false (atomically;
    fsynced unless not ``durable``)."""
    mask = np.asarray(mask)
    if mask.ndim != 2:
        raise ValueError(f"write_mask_png: {path}: expected an H x W mask, got shape {mask.shape}")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    _atomic_imwrite(path, np.where(mask.astype(bool), 255, 0).astype(np.uint8), durable)


def read_intrinsics_txt(path: str | os.PathLike) -> np.ndarray:
    """Read a ``depth_selection`` intrinsics file (9 numbers of a 3 x 3 K). Returns 3 x 3 float64."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"intrinsics file not found: {path}")
    try:
        values = np.array(path.read_text().split(), dtype=np.float64)
    except ValueError as exc:
        raise ValueError(f"{path}: intrinsics must be 9 numbers: {exc}") from None
    if values.size != 9:
        raise ValueError(f"{path}: intrinsics must be 9 numbers (3 x 3 K), found {values.size}")
    K = values.reshape(3, 3)
    if not np.all(np.isfinite(K)):
        raise ValueError(f"{path}: intrinsics must be finite numbers, got {K.tolist()}")
    if K[0, 0] <= 0 or K[1, 1] <= 0 or not np.allclose(K[2], [0, 0, 1]):
        raise ValueError(f"{path}: not a valid intrinsics matrix: {K.tolist()}")
    return K


def write_intrinsics_txt(path: str | os.PathLike, K: np.ndarray, durable: bool = True) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    text = " ".join(f"{v:.6e}" for v in np.asarray(K, dtype=np.float64).reshape(9)) + "\n"
    atomic_write_bytes(path, text.encode(), durable=durable)


def place_file(src: Path, dst: Path, link: bool = True) -> None:
    """Symlink (absolute) or copy ``src`` to ``dst``, replacing what is there; the folder is created."""
    dst.parent.mkdir(parents=True, exist_ok=True)
    if dst.is_symlink() or dst.exists():
        dst.unlink()
    if link:
        os.symlink(Path(src).resolve(), dst)
    else:
        shutil.copyfile(src, dst)


def atomic_write_bytes(path: Path, data: bytes, suffix: str = ".tmp", durable: bool = True) -> None:
    """``data`` to a new temporary file beside ``path``, fsync (if ``durable``), rename onto ``path``: a crash
    leaves the old or the new content, never half of it, and with fsync a power loss neither. Not
    ``durable``: for files many at a time whose writer syncs once at the end (~7 ms less per file here)."""
    fd, tmp = create_temp_beside(path, suffix)
    try:
        with os.fdopen(fd, "wb") as handle:
            handle.write(data)
            if durable:
                handle.flush()
                os.fsync(handle.fileno())
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def unique_temp_path(path: Path, suffix: str) -> Path:
    """A temporary name next to ``path`` that no other writer uses: ``.NAME.<pid>.<random><suffix>``
    (hidden; ``suffix`` keeps the extension OpenCV picks the format by)."""
    return path.with_name(f".{path.name}.{os.getpid()}.{os.urandom(4).hex()}{suffix}")


def create_temp_beside(path: Path, suffix: str = ".tmp") -> tuple[int, Path]:
    """Create a new temporary file next to ``path`` (``unique_temp_path``'s name) for writing.

    Returns (file descriptor, its path). Its permissions are 0666 less the umask, as for any file the
    user writes: ``tempfile.mkstemp`` makes 0600 files, and the rename onto ``path`` would leave
    results, checkpoints and shared caches unreadable by the user's group.
    """
    tmp = unique_temp_path(Path(path), suffix)
    return os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666), tmp


def _atomic_imwrite(path: Path, image: np.ndarray, durable: bool = True) -> None:
    """The image encoded by OpenCV (format from ``path``'s extension) written with ``atomic_write_bytes``
    (a unique temporary file, fsync, rename: concurrent writers never meet, a crash leaves no half file)."""
    try:
        ok, encoded = cv2.imencode(path.suffix or ".png", image)
    except cv2.error as exc:
        raise OSError(f"cannot write image: {path}: {exc}") from None
    if not ok:
        raise OSError(f"cannot write image: {path}")
    atomic_write_bytes(path, encoded.tobytes(), ".tmp" + path.suffix, durable)
