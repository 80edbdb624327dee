"""Scan-line fill: a classical completion adapted to the gap between a LiDAR's scan lines.

IP-Basic's kernels (5 x 5 dilation, 7 x 7 hole fill) are sized for KITTI's 64-beam scans, whose lines lie
4-7 pixel rows apart; a 16-beam scan leaves gaps of 16-28 rows, which IP-Basic's chain bridges only in its
31 x 31 "large hole" step. The scan-line fill instead follows the structure of a spinning LiDAR's scan in the
image: points are dense along a scan line and sparse across lines, so it

1. drops the points seen through a nearer surface (a point > 1.5 m beyond the nearest point of its 5 x 5
   neighbourhood: the LiDAR sits above and behind the camera and sees background between foreground pixels);
2. joins each line: a horizontal closer-wins dilation ``1 x line_width`` (on inverted depth, as IP-Basic),
   so a line becomes a continuous band;
3. interpolates every column between the lines above and below each pixel, linearly in inverse depth (the
   default, ``interpolation="inverse"``: on a plane 1 / depth is an affine function of the pixel's row, so a
   road or a wall between two lines is interpolated exactly, where linear depth bows it away from the camera;
   or ``"depth"``, the first version); with a finite ``edge_ratio``, two lines whose depths differ by more
   than that factor are an edge and the nearer line in rows wins instead (measured worse on the synthetic
   world at every density);
4. copies the lowest line's depth down to the image's bottom and the topmost line's depth up to its top
   (IP-Basic's extension; without it the rows above the LiDAR would be empty), and fills the columns no line
   reaches from the nearest filled column.

Nothing depends on the number of beams: the gaps are measured per column from the scan itself. The
parameters (see-through window, line width, edge ratio) were chosen on the KITTI-scale synthetic world's
validation frames at 16, 32 and 64 beams (experiments/scan_line_params.py; docs/sparse_lidar.md), the
interpolation on the held-out scan lines of the real raw drive and of the synthetic world
(experiments/scan_line_interpolation.py: no ground truth), never on real ground truth.

Depth maps are H x W float32 metres, 0 = missing (as every baseline here).
"""
from __future__ import annotations

import cv2
import numpy as np

from baselines.nearest import check_sparse_depth

SEE_THROUGH_WINDOW = 5  # pixels: a point > SEE_THROUGH_M farther than the nearest of its window is dropped
SEE_THROUGH_M = 1.5  # metres (KBNet's and criteria.remove_sparse_outliers' rule)
LINE_WIDTH = 5  # pixels of the horizontal dilation that joins a scan line's points
EDGE_RATIO = float("inf")  # interpolate between every two lines (a finite ratio: the nearer line at edges)
INTERPOLATIONS = ("inverse", "depth")  # between two lines: linear in 1 / depth (exact on planes) or in depth
INTERPOLATION = "inverse"
DENSE_GAP_ROWS = 7.0  # adaptive fill: a scan whose median gap between lines is this or less is dense: IP-Basic
INVERSION_DEPTH = 1000.0  # inversion constant of the closer-wins dilation (metres; above any LiDAR range)


def join_scan_lines(depth: np.ndarray, line_width: int = LINE_WIDTH) -> np.ndarray:
    """H x W metres (0 = none) -> H x W metres: every empty pixel within ``line_width // 2`` columns of a
    point of its row takes the nearest (in depth: closer wins) of them; points keep their depth."""
    if line_width < 1 or line_width % 2 == 0:
        raise ValueError(f"line_width must be odd and >= 1, got {line_width}")
    inv = np.where(depth > 0, INVERSION_DEPTH - depth, 0.0).astype(np.float32)
    dilated = cv2.dilate(inv, np.ones((1, line_width), np.uint8))
    joined = np.where(depth > 0, depth, np.where(dilated > 0, INVERSION_DEPTH - dilated, 0.0))
    return joined.astype(np.float32)


def remove_see_through(depth: np.ndarray, window: int = SEE_THROUGH_WINDOW,
                       margin_m: float = SEE_THROUGH_M) -> np.ndarray:
    """H x W metres -> H x W metres without the points seen through a nearer surface: a point more than
    ``margin_m`` farther than the nearest point of its ``window x window`` neighbourhood is dropped (the
    LiDAR sits above and behind the camera, so it sees background between the camera's foreground pixels);
    ``window`` 1 = keep all."""
    if window < 1 or window % 2 == 0:
        raise ValueError(f"window must be odd and >= 1, got {window}")
    if window == 1:
        return depth
    nearest = cv2.erode(np.where(depth > 0, depth, np.inf).astype(np.float32), np.ones((window, window), np.uint8))
    return np.where((depth > 0) & (depth <= nearest + margin_m), depth, 0.0).astype(np.float32)


def _neighbour_rows(valid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For every pixel of an H x W bool map, the row of the nearest valid pixel at or above it in its column
    (-1 = none) and at or below it (H = none): two H x W int64 arrays."""
    H = valid.shape[0]
    rows = np.arange(H)[:, None]
    above = np.maximum.accumulate(np.where(valid, rows, -1), axis=0)
    below = np.minimum.accumulate(np.where(valid, rows, H)[::-1], axis=0)[::-1]
    return above, below


def check_interpolation(interpolation: str) -> None:
    """ValueError naming ``interpolation`` unless it is one of INTERPOLATIONS."""
    if interpolation not in INTERPOLATIONS:
        raise ValueError(f"interpolation must be one of {INTERPOLATIONS}, got {interpolation!r}")


def interpolate_lines(z_above, z_below, t, interpolation: str = INTERPOLATION):
    """Depth at the fraction ``t`` (0 = the line above, 1 = the line below) of the way between two lines of
    depths ``z_above`` and ``z_below`` (metres, > 0; numpy arrays or torch tensors alike)."""
    if interpolation == "depth":
        return (1.0 - t) * z_above + t * z_below
    # 1 / z linear in t; the lines' depths are > 0 wherever the result is used, the floor keeps the rest finite
    return 1.0 / ((1.0 - t) / (z_above + 1e-6) + t / (z_below + 1e-6))


def scan_line_fill(sparse, *, see_through_window: int = SEE_THROUGH_WINDOW, line_width: int = LINE_WIDTH,
                   edge_ratio: float = EDGE_RATIO, interpolation: str = INTERPOLATION) -> np.ndarray:
    """Complete a sparse LiDAR depth map along and between its scan lines (module docstring).

    Args:
        sparse: H x W depth in metres, 0 = missing (finite, >= 0).
        see_through_window: odd window of ``remove_see_through`` (1 = keep every point).
        line_width: odd width in pixels of the horizontal dilation that joins a line's points.
        edge_ratio: two lines' depths with ``max / min > 1 + edge_ratio`` are an edge: the nearer line wins.
        interpolation: "inverse" (linear in 1 / depth between two lines) or "depth" (linear in depth).
    Returns:
        H x W float32 metres; every pixel filled (columns with no point within ``line_width // 2`` columns
        take the nearest filled column's depth, row by row), all zeros when ``sparse`` has no valid pixel.
    """
    depth = check_sparse_depth(sparse, "sparse")
    if not edge_ratio >= 0:
        raise ValueError(f"edge_ratio must be >= 0, got {edge_ratio}")
    check_interpolation(interpolation)
    return _fill_from_lines(*_scan_lines(depth, see_through_window, line_width), edge_ratio, interpolation)


def _scan_lines(depth: np.ndarray, see_through_window: int = SEE_THROUGH_WINDOW,
                line_width: int = LINE_WIDTH) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The joined lines of an H x W depth map (metres, 0 between them) and, per pixel, the rows of the nearest
    line pixel at or above it (-1 = none) and at or below it (H = none)."""
    joined = join_scan_lines(remove_see_through(depth, see_through_window), line_width)
    return (joined, *_neighbour_rows(joined > 0))


def _fill_from_lines(joined: np.ndarray, above: np.ndarray, below: np.ndarray, edge_ratio: float = EDGE_RATIO,
                     interpolation: str = INTERPOLATION) -> np.ndarray:
    """Steps 3-4 of the fill on ``_scan_lines``' output: H x W float32 metres (zeros without any line)."""
    valid = joined > 0
    if not valid.any():
        return np.zeros_like(joined)
    H, W = joined.shape
    cols = np.broadcast_to(np.arange(W)[None, :], (H, W))
    has_above, has_below = above >= 0, below < H
    z_above = np.where(has_above, joined[np.clip(above, 0, H - 1), cols], 0.0)
    z_below = np.where(has_below, joined[np.clip(below, 0, H - 1), cols], 0.0)
    rows = np.arange(H)[:, None].astype(np.float32)
    gap = np.maximum(below - above, 1).astype(np.float32)
    t = np.clip((rows - above) / gap, 0.0, 1.0)  # 0 at the line above, 1 at the line below
    if np.isinf(edge_ratio):
        same_surface = np.ones(joined.shape, dtype=bool)
    else:
        same_surface = np.maximum(z_above, z_below) <= (1.0 + edge_ratio) * np.minimum(z_above, z_below)
    nearer_line = np.where(t <= 0.5, z_above, z_below)
    between = np.where(same_surface, interpolate_lines(z_above, z_below, t, interpolation), nearer_line)
    out = np.where(has_above & has_below, between, np.where(has_above, z_above, z_below))
    out = np.where(valid, joined, out).astype(np.float32)
    return _fill_empty_columns(out)


def _fill_empty_columns(depth: np.ndarray) -> np.ndarray:
    """H x W metres whose empty columns (no scan-line point near them) take, row by row, the nearest filled
    column's depth (the left one on a tie)."""
    filled = depth > 0
    if filled.all() or not filled.any():
        return depth
    W = depth.shape[1]
    left, right = (index.T for index in _neighbour_rows(filled.T))
    rows = np.arange(depth.shape[0])[:, None]
    use_left = (left >= 0) & ((right >= W) | (np.arange(W)[None, :] - left <= right - np.arange(W)[None, :]))
    nearest = np.where(use_left, depth[rows, np.clip(left, 0, W - 1)], depth[rows, np.clip(right, 0, W - 1)])
    return np.where(filled, depth, nearest).astype(np.float32)


def _median_gap(joined: np.ndarray, above: np.ndarray, below: np.ndarray) -> float:
    """``median_line_gap`` of ``_scan_lines``' output."""
    between = (above >= 0) & (below < joined.shape[0]) & (joined <= 0)
    return float(np.median(below[between] - above[between])) if between.any() else float("inf")


def median_line_gap(sparse) -> float:
    """The median, over the pixels between two joined scan lines, of the rows between those lines (inf when no
    pixel lies between two lines): about 6 for KITTI's 64-line scans at 352 x 1216, 12 at 32 lines, 22 at 16."""
    return _median_gap(*_scan_lines(check_sparse_depth(sparse, "sparse")))


def adaptive_fill(sparse, *, dense_gap_rows: float = DENSE_GAP_ROWS) -> np.ndarray:
    """IP-Basic for a dense scan (median line gap <= ``dense_gap_rows``), the scan-line fill for a sparser one.

    Why: at KITTI's 64 lines, whose gaps IP-Basic's 5 x 5 dilation bridges, IP-Basic scores better than the
    scan-line fill on the held-out points of real drives and on the synthetic world, and no worse on the real
    frames with GT taken together; from 48 lines down the scan-line fill wins everywhere
    (``scripts/heldout_lines.py``; docs/sparse_lidar.md). H x W metres in and out, as the other fills."""
    from baselines.ip_basic import ip_basic_fill
    depth = check_sparse_depth(sparse, "sparse")
    lines = _scan_lines(depth)  # the lines are found once: for the gap and, when sparse, for the fill
    return ip_basic_fill(depth) if _median_gap(*lines) <= dense_gap_rows else _fill_from_lines(*lines)
