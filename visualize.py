"""Pictures and point clouds: colourised depth with a labelled colour bar (metres), the per-epoch
comparison grid, PNG writing that reports a full disk in one line, and PLY point clouds.

Imports only numpy, OpenCV, torch, ``dataloaders.depth_io`` and ``helper``'s write errors.
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

import cv2
import numpy as np
import torch

from dataloaders.depth_io import write_depth_png, write_mask_png, write_rgb
from helper import WriteError, atomic_write, write_failure

COLORMAP_IDS = {"turbo": cv2.COLORMAP_TURBO, "jet": cv2.COLORMAP_JET, "magma": cv2.COLORMAP_MAGMA,
                "inferno": cv2.COLORMAP_INFERNO, "plasma": cv2.COLORMAP_PLASMA,
                "viridis": cv2.COLORMAP_VIRIDIS}


# ============================================================================ visualisation

def colorize_depth(depth: np.ndarray, max_depth: float, colormap: str = "turbo") -> np.ndarray:
    """H x W metres (0 = none) -> H x W x 3 uint8 RGB; near = the hot end of the map, 0 m..max_depth
    spans the map, missing pixels are black."""
    if colormap not in COLORMAP_IDS:
        raise ValueError(f"colormap must be one of {sorted(COLORMAP_IDS)}, got {colormap!r}")
    if not max_depth > 0:
        raise ValueError(f"max_depth must be > 0, got {max_depth}")
    depth = np.asarray(depth, dtype=np.float32)
    valid = np.isfinite(depth) & (depth > 0)
    scaled = np.clip(1.0 - np.where(valid, depth, 0) / max_depth, 0.0, 1.0)
    bgr = cv2.applyColorMap(np.round(scaled * 255).astype(np.uint8), COLORMAP_IDS[colormap])
    rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
    rgb[~valid] = 0
    return rgb


def colorize_error(error: np.ndarray, max_error: float | None = None) -> np.ndarray:
    """H x W non-negative error -> H x W x 3 uint8 (magma; max_error default: 99th percentile)."""
    error = np.nan_to_num(np.asarray(error, dtype=np.float32), nan=0.0)
    if max_error is None:
        max_error = float(np.percentile(error, 99)) if error.size else 1.0
    scaled = np.clip(error / max(max_error, 1e-6), 0.0, 1.0)
    bgr = cv2.applyColorMap(np.round(scaled * 255).astype(np.uint8), cv2.COLORMAP_MAGMA)
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def image_to_uint8(image: torch.Tensor | np.ndarray) -> np.ndarray:
    """3 x H x W or 1 x H x W float 0..255 (tensor or array) -> H x W x 3 uint8 RGB."""
    array = image.detach().float().cpu().numpy() if isinstance(image, torch.Tensor) else np.asarray(image)
    array = np.clip(np.round(array), 0, 255).astype(np.uint8)
    if array.shape[0] == 1:
        array = np.repeat(array, 3, axis=0)
    return np.ascontiguousarray(array.transpose(1, 2, 0))


def depth_to_numpy(depth: torch.Tensor | np.ndarray) -> np.ndarray:
    """1 x H x W or H x W depth -> H x W float32 numpy."""
    array = depth.detach().float().cpu().numpy() if isinstance(depth, torch.Tensor) else np.asarray(depth)
    return array.reshape(array.shape[-2:]).astype(np.float32)


def dilate_sparse(depth: np.ndarray, size: int = 3) -> np.ndarray:
    """Enlarge isolated LiDAR points (H x W metres) so that they are visible in a figure."""
    return cv2.dilate(depth, np.ones((size, size), np.uint8)) if size > 1 else depth


def _text_scale(height_px: int) -> tuple[float, int]:
    """cv2.FONT_HERSHEY_SIMPLEX scale and thickness whose capital letters are about ``height_px`` tall."""
    return height_px / 22.0, 1


def _put_text(image: np.ndarray, text: str, x: int, baseline: int, height_px: int) -> None:
    scale, thickness = _text_scale(height_px)
    cv2.putText(image, text, (int(x), int(baseline)), cv2.FONT_HERSHEY_SIMPLEX, scale, (0, 0, 0), thickness,
                cv2.LINE_AA)


def _text_width(text: str, height_px: int) -> int:
    scale, thickness = _text_scale(height_px)
    return cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, scale, thickness)[0][0]


def color_bar(width: int, max_depth: float, colormap: str = "turbo", text_px: int = 10) -> np.ndarray:
    """A labelled depth colour bar, ``width`` pixels wide: the map of ``colorize_depth`` from 0 m (left,
    the hot end: near) to ``max_depth`` (right: far), ticks labelled in metres, on white.

    Returns:
        h x width x 3 uint8 RGB, h = about 3.2 x ``text_px`` (the bar, then the labels).
    """
    if width < 8:
        raise ValueError(f"color_bar: width must be >= 8 pixels, got {width}")
    margin = max(2, text_px // 2)
    bar_h, label_h = max(4, text_px), text_px + margin
    out = np.full((margin + bar_h + label_h + margin // 2, width, 3), 255, np.uint8)
    inner = width - 2 * margin
    depths = np.linspace(1e-6, max_depth, max(inner, 2), dtype=np.float32)[None, :]
    strip = colorize_depth(np.repeat(depths, bar_h, axis=0), max_depth, colormap)
    out[margin:margin + bar_h, margin:margin + strip.shape[1]] = strip[:, :inner]
    unit = f"{max_depth:g} m"
    n_ticks = 5 if inner >= 5 * (_text_width(unit, text_px) + margin) else 2
    baseline = margin + bar_h + label_h - margin // 2
    for k in range(n_ticks):
        value = max_depth * k / (n_ticks - 1)
        label = f"{value:.3g} m" if k == n_ticks - 1 else f"{value:.3g}"
        x = margin + round(k * (inner - 1) / (n_ticks - 1))
        out[margin + bar_h:margin + bar_h + margin // 2 + 1, x] = 0  # tick
        text_w = _text_width(label, text_px)
        _put_text(out, label, min(max(0, x - text_w // 2), width - text_w), baseline, text_px)
    return out


def with_color_bar(image: np.ndarray, max_depth: float, colormap: str = "turbo") -> np.ndarray:
    """``image`` (H x W x 3 uint8, a colourised depth map) with ``color_bar`` below it."""
    text_px = int(np.clip(image.shape[1] // 40, 8, 16))
    return np.concatenate([image, color_bar(image.shape[1], max_depth, colormap, text_px)], axis=0)


GRID_TITLES = ("image", "LiDAR (input)", "prediction", "GT")


def comparison_grid(rows: Iterable[Mapping[str, Any]], max_depth: float, colormap: str = "turbo",
                    gap: int = 2, titles: tuple[str, str, str, str] = GRID_TITLES) -> np.ndarray:
    """Column titles, one row per sample: rgb | sparse | prediction | GT (GT black where absent), then a
    colour bar labelled in metres (``color_bar``: the scale of the three depth columns).

    Args:
        rows: dicts with "rgb" (3 x H x W, 0..255), "d", "pred", optional "gt" (1 x H x W metres).
        titles: the four column titles (say which GT the last column shows).
    Returns:
        H_total x W_total x 3 uint8 RGB image with ``gap``-pixel white separators.
    """
    tile_rows = []
    for row in rows:
        pred = depth_to_numpy(row["pred"])
        gt = depth_to_numpy(row["gt"]) if row.get("gt") is not None else np.zeros_like(pred)
        tile_rows.append([image_to_uint8(row["rgb"]),
                          colorize_depth(dilate_sparse(depth_to_numpy(row["d"])), max_depth, colormap),
                          colorize_depth(pred, max_depth, colormap),
                          colorize_depth(gt, max_depth, colormap)])
    return titled_grid(tile_rows, titles, max_depth, colormap, gap)


def titled_grid(tile_rows: Sequence[Sequence[np.ndarray]], titles: Sequence[str], max_depth: float,
                colormap: str = "turbo", gap: int = 2) -> np.ndarray:
    """Tiles (H x W x 3 uint8, one list per row, as many per row as ``titles``) under a header of column titles
    (shortened to fit) and above the colour bar of the depth columns' scale (0 .. ``max_depth`` metres)."""
    if not tile_rows:
        raise ValueError("titled_grid needs at least one row")
    rendered = [_hstack(list(tiles), gap) for tiles in tile_rows]
    n_columns = len(titles)
    tile_w = (rendered[0].shape[1] - (n_columns - 1) * gap) // n_columns
    text_px = int(np.clip(tile_w // 16, 8, 16))
    header = np.full((text_px * 2, rendered[0].shape[1], 3), 255, np.uint8)
    for index, title in enumerate(titles):
        while len(title) > 1 and _text_width(title, text_px) > tile_w - 2:
            title = title[:-2] + "."
        left = index * (tile_w + gap)
        _put_text(header, title, left + max(0, (tile_w - _text_width(title, text_px)) // 2), text_px * 3 // 2,
                  text_px)
    bar = color_bar(rendered[0].shape[1], max_depth, colormap, text_px)
    return np.concatenate([header, _vstack(rendered, gap), bar], axis=0)


def tile_mosaic(tiles: Sequence[np.ndarray], titles: Sequence[str], n_columns: int, max_depth: float,
                colormap: str = "turbo", gap: int = 2) -> np.ndarray:
    """Equal-size tiles (H x W x 3 uint8), each under its own title, ``n_columns`` per row (the last row padded
    white), above the colour bar of the depth tiles' scale (0 .. ``max_depth`` metres)."""
    if not tiles or len(tiles) != len(titles):
        raise ValueError(f"tile_mosaic needs one title per tile, got {len(tiles)} tiles and {len(titles)} titles")
    tile_h, tile_w = tiles[0].shape[:2]
    text_px = int(np.clip(tile_w // 24, 8, 16))
    titled = []
    for tile, title in zip(tiles, titles):
        header = np.full((text_px * 2, tile_w, 3), 255, np.uint8)
        while len(title) > 1 and _text_width(title, text_px) > tile_w - 2:
            title = title[:-2] + "."
        _put_text(header, title, max(0, (tile_w - _text_width(title, text_px)) // 2), text_px * 3 // 2, text_px)
        titled.append(np.concatenate([header, tile], axis=0))
    blank = np.full_like(titled[0], 255)
    titled += [blank] * (-len(titled) % n_columns)
    rows = [_hstack(titled[i:i + n_columns], gap) for i in range(0, len(titled), n_columns)]
    return np.concatenate([_vstack(rows, gap), color_bar(rows[0].shape[1], max_depth, colormap, text_px)], axis=0)


def _hstack(tiles: list[np.ndarray], gap: int) -> np.ndarray:
    sep = np.full((tiles[0].shape[0], gap, 3), 255, np.uint8)
    out = [tiles[0]]
    for tile in tiles[1:]:
        out += [sep, tile]
    return np.concatenate(out, axis=1)


def _vstack(tiles: list[np.ndarray], gap: int) -> np.ndarray:
    sep = np.full((gap, tiles[0].shape[1], 3), 255, np.uint8)
    out = [tiles[0]]
    for tile in tiles[1:]:
        out += [sep, tile]
    return np.concatenate(out, axis=0)


def save_image(path: str | os.PathLike, image: np.ndarray) -> None:
    """H x W x 3 uint8 RGB -> PNG (atomic; ``WriteError`` when it cannot be written)."""
    _write_png(write_rgb, path, image)


def save_mask(path: str | os.PathLike, mask: np.ndarray) -> None:
    """H x W bool -> 8-bit single-channel PNG, 255 = true, 0 = false (atomic; ``WriteError`` when it cannot
    be written)."""
    _write_png(write_mask_png, path, mask)


def save_depth_png(path: str | os.PathLike, depth: np.ndarray) -> None:
    """H x W metres -> KITTI uint16 depth PNG (atomic; ``WriteError`` when it cannot be written)."""
    _write_png(write_depth_png, path, depth)


def _write_png(write, path: str | os.PathLike, array: np.ndarray) -> None:
    """``write(path, array)``, its OSError turned into a one-line ``WriteError`` naming ``path``."""
    try:
        write(path, array)
    except OSError as exc:
        if exc.errno:
            raise write_failure(path, exc) from None
        raise WriteError(f"cannot write {path}: the PNG encoder failed (full disk or read-only folder?)") from None


# ============================================================================ point clouds

def backproject(depth: np.ndarray, K: np.ndarray, max_depth: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Camera-frame points of the pixels with depth (pixel-centre convention, docs/conventions.md).

    Args:
        depth: H x W metres (0 = none); K: 3 x 3 intrinsics; max_depth: drop farther pixels.
    Returns:
        (M x 3 float32 points x, y, z in metres, H x W bool mask of the pixels used, row-major order).
    """
    depth = np.asarray(depth, dtype=np.float64)
    K = np.asarray(K, dtype=np.float64)
    if depth.ndim != 2 or K.shape != (3, 3):
        raise ValueError(f"backproject: depth must be H x W and K 3 x 3, got {depth.shape} and {K.shape}")
    valid = np.isfinite(depth) & (depth > 0)
    if max_depth is not None:
        valid &= depth <= max_depth
    v, u = np.nonzero(valid)
    z = depth[v, u]
    x = (u - K[0, 2]) * z / K[0, 0]
    y = (v - K[1, 2]) * z / K[1, 1]
    return np.stack([x, y, z], axis=1).astype(np.float32), valid


def write_ply(path: str | os.PathLike, points: np.ndarray, colors: np.ndarray, binary: bool = True) -> Path:
    """Coloured point cloud: points M x 3 float (metres), colors M x 3 uint8 RGB (atomic)."""
    points = np.asarray(points, dtype=np.float32).reshape(-1, 3)
    colors = np.asarray(colors, dtype=np.uint8).reshape(-1, 3)
    if len(points) != len(colors):
        raise ValueError(f"write_ply: {len(points)} points but {len(colors)} colours")
    fmt = "binary_little_endian" if binary else "ascii"
    header = (f"ply\nformat {fmt} 1.0\nelement vertex {len(points)}\n"
              "property float x\nproperty float y\nproperty float z\n"
              "property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n")
    if binary:
        vertex = np.empty(len(points), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"),
                                              ("r", "u1"), ("g", "u1"), ("b", "u1")])
        vertex["x"], vertex["y"], vertex["z"] = points[:, 0], points[:, 1], points[:, 2]
        vertex["r"], vertex["g"], vertex["b"] = colors[:, 0], colors[:, 1], colors[:, 2]
        body = vertex.tobytes()
    else:
        body = "".join(f"{p[0]:.5f} {p[1]:.5f} {p[2]:.5f} {c[0]} {c[1]} {c[2]}\n"
                       for p, c in zip(points.tolist(), colors.tolist())).encode("ascii")
    return atomic_write(path, lambda handle: handle.write(header.encode("ascii") + body))


def read_ply_vertex_count(path: str | os.PathLike) -> int:
    """Vertex count declared in a PLY header."""
    with open(path, "rb") as handle:
        for raw in handle:
            line = raw.decode("ascii", errors="replace").strip()
            if line.startswith("element vertex"):
                return int(line.split()[2])
            if line == "end_header":
                break
    raise ValueError(f"{path}: no 'element vertex' line in the PLY header")
