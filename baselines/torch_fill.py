"""Torch versions of the two classical fills, for deployment next to the network and for GPUs.

``nearest_fill_torch`` and ``ip_basic_fill_torch`` reproduce ``baselines.nearest.nearest_fill`` and
``baselines.ip_basic.ip_basic_fill`` (its defaults: fast variant, extrapolation, Gaussian blur, remaining
holes filled) on an N x 1 x H x W batch, on any device. They use tensor operations only: no host round
trip, no Python loop over the batch or over data-dependent counts, and ``torch.export`` traces them with
dynamic N, H and W (every operation count is a constant, not a function of the shape).

**Nearest fill.** OpenCV's ``distanceTransformWithLabels`` (DIST_L2, DIST_MASK_5, DIST_LABEL_PIXEL) is a
two-pass raster chamfer transform: a forward pass (top to bottom, left to right) takes, at each pixel
without a measurement, the smallest of ``d(q) + w`` over the eight neighbours ``q`` of the 5 x 5 mask above
it and to its left, a backward pass (bottom to top, right to left) the same over the mirrored neighbours,
starting from the forward value. The weights are 1, 1.4 and 2.1969 pixels (axis, diagonal, knight move) in
16-bit fixed point (65536, 91750, 143976: the distances OpenCV returns are sums of these). Candidates are
compared with a strict ``<`` in a fixed order, so ties between measurements (frequent: a pixel half-way
between two LiDAR rows) go to the first candidate; an exact-Euclidean or any other tie rule disagrees with
OpenCV by more than 1 cm on 3-10 % of the pixels of a KITTI frame. This module reproduces the passes
exactly, in parallel:

1. The forward-pass distance ``F`` is the smallest cost of a path of forward moves from a measurement, the
   final distance ``D`` the smallest cost of forward moves followed by backward moves (which equals the
   chamfer distance to the nearest measurement). The cheapest path with a given displacement combines two
   neighbouring move directions of the mask (the pairs are unimodular, so every displacement of the cone is
   such a combination), so ``F`` and ``D`` are minima of compositions of two linear min-plus scans along
   rays of the lattice (``cummin`` on sheared copies of the image), exact in int32.
2. With ``F`` and ``D`` known, each pass's choice at a pixel is local: the forward parent is the first
   neighbour in OpenCV's order with ``F(q) + w == F(p)``; the backward pass keeps the forward label when
   ``F(p) == D(p)`` and otherwise takes the first backward neighbour with ``D(q) + w == D(p)``.
3. The label of a pixel is the root of its parent chain; pointer jumping (``ptr = ptr[ptr]``) finds it in
   ``ceil(log2(H + W + 2))`` steps, since every step along a chain lowers the distance by >= 1 pixel.

**IP-Basic.** Dilations, erosions and the 5 x 5 median are exact (max / min / selection networks); the
Gaussian blur differs from OpenCV's by float32 rounding only. OpenCV's borders are reproduced: dilate and
erode ignore the outside (constant -inf / +inf), the median replicates the border, the Gaussian reflects it
(BORDER_REFLECT_101, ``getGaussianKernel(5, 0)`` = [1, 4, 6, 4, 1] / 16). The repeated 31 x 31 hole fill
(``fill_holes_repeatedly``, a data-dependent number of passes) is computed in closed form: after passes of a
(2r+1)^2 dilation restricted to the holes (r = 15), a hole whose Chebyshev distance to the nearest filled
pixel is ``d`` holds the maximum of the filled pixels within Chebyshev radius ``r * ceil(d / r)`` (induction
over the passes: the pixel ``r`` steps from it towards any such filled pixel was filled one pass earlier and
holds the maximum of a box that contains that pixel; nothing farther than ``r`` per pass can reach it).
``d`` comes from exact ray scans (as above, with unit weights), the variable-size box maximum from a sparse
table of square maxima (16 look-ups), with the boxes clipped to the image covering the whole height or
width answered from per-column / per-row maxima.

Inputs: metres, values <= 0 (or NaN) are missing (the numpy versions reject negative and non-finite input
instead). Sizes: H, W >= 1 and H + W <= 7000 (int32 fixed-point costs): checked in eager mode, asserted
at run time by an exported program.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F

from baselines.ip_basic import FAR_MARGIN, MAX_DEPTH
from baselines.scan_lines import (DENSE_GAP_ROWS, EDGE_RATIO, INTERPOLATION, INVERSION_DEPTH, LINE_WIDTH,
                                  SEE_THROUGH_M, SEE_THROUGH_WINDOW, check_interpolation, interpolate_lines)

__all__ = ["adaptive_fill_torch", "ip_basic_fill_torch", "nearest_fill_torch", "scan_line_fill_torch",
           "scan_line_neighbours_torch"]

# OpenCV's DIST_L2 / DIST_MASK_5 weights (1, 1.4, 2.1969 pixels) in 16-bit fixed point.
AXIS, DIAGONAL, KNIGHT = 65536, 91750, 143976
_BIG = 2**31 - 2**18  # "no path": above every finite cost, and _BIG + KNIGHT still fits int32
MAX_SIZE_SUM = 7000  # H + W: every finite cost (two passes of <= (H + W) knight moves) stays below _BIG
_JUMPS_SYMBOLIC = 13  # pointer-jumping steps when the shape is symbolic (export): chains <= H + W + 1 < 2**13
_LEVELS_SYMBOLIC = 13  # sparse-table levels when the shape is symbolic: squares up to 4096 pixels

# Neighbours of OpenCV's two passes in the order it compares them: (row offset, column offset, weight).
FORWARD_NEIGHBOURS = ((-2, -1, KNIGHT), (-2, 1, KNIGHT), (-1, -2, KNIGHT), (-1, -1, DIAGONAL), (-1, 0, AXIS),
                      (-1, 1, DIAGONAL), (-1, 2, KNIGHT), (0, -1, AXIS))
BACKWARD_NEIGHBOURS = tuple((-dy, -dx, w) for dy, dx, w in FORWARD_NEIGHBOURS)

FILL_RADIUS = 15  # IP-Basic's 31 x 31 large-hole fill
_GAUSSIAN_5 = (0.0625, 0.25, 0.375, 0.25, 0.0625)  # cv2.getGaussianKernel(5, 0)


# ----------------------------------------------------------------------------- input checks

def _check_input(sparse: torch.Tensor, name: str = "sparse") -> None:
    if not isinstance(sparse, torch.Tensor):
        raise TypeError(f"{name}: expected a torch.Tensor, got {type(sparse).__name__}")
    if sparse.dim() != 4 or sparse.shape[1] != 1:
        raise ValueError(f"{name}: expected an N x 1 x H x W tensor, got shape {tuple(sparse.shape)}")
    if sparse.is_complex() or sparse.dtype == torch.bool:
        raise TypeError(f"{name}: expected a real-valued tensor, got {sparse.dtype}")
    height, width = sparse.shape[-2:]
    if isinstance(height, int) and isinstance(width, int):  # concrete (eager); symbolic under export
        if height < 1 or width < 1:
            raise ValueError(f"{name}: empty image, shape {tuple(sparse.shape)}")
        if height + width > MAX_SIZE_SUM:
            raise ValueError(f"{name}: H + W = {height + width} exceeds {MAX_SIZE_SUM} (int32 path costs)")
    else:  # an exported program asserts it at run time
        torch._check(height + width <= MAX_SIZE_SUM, lambda: f"{name}: H + W exceeds {MAX_SIZE_SUM}")


def _is_concrete(*sizes) -> bool:
    return all(isinstance(s, int) for s in sizes)


# ----------------------------------------------------------------------------- min-plus ray scans

def _row_ramp(x: torch.Tensor, weight: int) -> torch.Tensor:
    """L x 1: weight * row index. Subtracted before a scan down the rows and added back after it, it
    turns the min-plus scan into a plain cumulative minimum."""
    return (torch.arange(x.shape[-2], device=x.device, dtype=x.dtype) * weight).reshape(-1, 1)


def _cummin_last(x: torch.Tensor) -> torch.Tensor:
    """Cumulative minimum along the last dimension. ONNX has no CumMin: under ``torch.onnx.export`` it is a
    doubling scan (Hillis-Steele: the minimum with a copy shifted by 1, 2, 4, ... entries; 14 steps cover the
    sheared rows of any image within ``MAX_SIZE_SUM``), equal to ``torch.cummin`` on integers, and elsewhere ``torch.cummin``."""
    if not torch.onnx.is_in_onnx_export():
        return torch.cummin(x, dim=-1).values
    length = x.shape[-1]
    for shift in (1 << k for k in range((2 * MAX_SIZE_SUM).bit_length())):  # sheared rows: < 2 (H + W)
        x = torch.minimum(x, F.pad(x, (shift, 0), value=_BIG)[..., :length])
    return x


def _scan_rows(x: torch.Tensor, weight: int) -> torch.Tensor:
    """Ray (0, +1): out[i, j] = min over k >= 0 of x[i, j - k] + k * weight. x: B x H x W int32."""
    ramp = torch.arange(x.shape[-1], device=x.device, dtype=x.dtype) * weight
    return _cummin_last(x - ramp) + ramp


def _scan_columns(x: torch.Tensor, weight: int) -> torch.Tensor:
    """Ray (+1, 0): down each column (cummin is fast along the last dimension only)."""
    ramp = _row_ramp(x, weight)
    scanned = _cummin_last((x - ramp).transpose(-1, -2).contiguous())
    return scanned.transpose(-1, -2).contiguous() + ramp


def _scan_down_left(x: torch.Tensor, step: int, weight: int) -> torch.Tensor:
    """Ray (+1, -step), step 1 or 2: out[i, j] = min over k >= 0 of x[i - k, j + step k] + k weight.

    The image is sheared (row i moved right by step * i: the flattened rows, padded by ``step * L``, are
    read back with rows ``step`` shorter), so each ray becomes a column; the scan runs on the transpose.
    The padding ("no path") never beats an entry's own value, so it needs no ramp. x: B x L x M int32.
    """
    batch, length, width = x.shape
    padded = width + step * length
    ramp = _row_ramp(x, weight)
    flat = F.pad(x - ramp, (0, step * length), value=_BIG).reshape(batch, length * padded)
    sheared = flat[:, : length * (padded - step)].reshape(batch, length, padded - step)
    scanned = _cummin_last(sheared.transpose(-1, -2).contiguous()).transpose(-1, -2)
    flat = F.pad(scanned.reshape(batch, length * (padded - step)), (0, step * length), value=_BIG)
    return flat.reshape(batch, length, padded)[:, :, :width] + ramp


def _scan_knight_down_left(x: torch.Tensor, weight: int) -> torch.Tensor:
    """Ray (+2, -1), even ``weight``: with a "no path" column after every column, it is the ray (+2, -2),
    i.e. two steps of the ray (+1, -1) at weight / 2 each, whose odd steps land on the added columns.
    (Splitting the even and the odd rows instead would need H >= 4 under torch.export.)"""
    batch, height, width = x.shape
    spread = torch.stack([x, torch.full_like(x, _BIG)], dim=-1).reshape(batch, height, 2 * width)
    scanned = _scan_down_left(spread, 1, weight // 2)
    return scanned.reshape(batch, height, width, 2)[..., 0]


def _chamfer_forward_pass(x: torch.Tensor) -> torch.Tensor:
    """min over q of x[q] + (cheapest path of forward moves from q), B x H x W int32.

    Forward moves (those of OpenCV's forward pass): (1, +-2), (2, +-1), (1, +-1), (1, 0), (0, 1). The
    seven cones between neighbouring directions: (0,1)|(1,2), (1,2)|(1,1), (1,1)|(2,1), (2,1)|(1,0),
    (1,0)|(2,-1), (2,-1)|(1,-1), (1,-1)|(1,-2); the rays to the right are scanned on the mirrored image.
    """
    mirrored = x.flip(-1)
    knight_right = _scan_down_left(mirrored, 2, KNIGHT)             # (1, 2), mirrored
    tall_right = _scan_knight_down_left(mirrored, KNIGHT)           # (2, 1), mirrored
    diagonal_right = _scan_down_left(torch.minimum(knight_right, tall_right), 1, DIAGONAL).flip(-1)
    knight_right, tall_right = knight_right.flip(-1), tall_right.flip(-1)
    tall_left = _scan_knight_down_left(x, KNIGHT)                    # (2, -1)
    knight_left = _scan_down_left(x, 2, KNIGHT)                      # (1, -2)
    out = torch.minimum(_scan_rows(knight_right, AXIS), diagonal_right)
    out = torch.minimum(out, _scan_columns(torch.minimum(tall_right, tall_left), AXIS))
    return torch.minimum(out, _scan_down_left(torch.minimum(tall_left, knight_left), 1, DIAGONAL))


def _chessboard_forward_pass(x: torch.Tensor) -> torch.Tensor:
    """As ``_chamfer_forward_pass`` with the 3 x 3 unit mask: moves (1, +-1), (1, 0), (0, 1)."""
    diagonal_right = _scan_down_left(x.flip(-1), 1, 1).flip(-1)
    diagonal_left = _scan_down_left(x, 1, 1)
    return torch.minimum(_scan_rows(diagonal_right, 1),
                         _scan_columns(torch.minimum(diagonal_right, diagonal_left), 1))


def _two_passes(sources: torch.Tensor, forward_pass) -> tuple[torch.Tensor, torch.Tensor]:
    """(forward-pass distances, final distances) of B x H x W bool ``sources``; _BIG where none."""
    start = torch.where(sources, 0, _BIG).to(torch.int32)
    forward = forward_pass(start)
    final = forward_pass(forward.flip((-2, -1))).flip((-2, -1))  # backward pass = forward pass rotated 180
    return forward, final


def _chessboard_distance(filled: torch.Tensor) -> torch.Tensor:
    """Chebyshev distance of every pixel to the nearest True of B x H x W ``filled`` (int32; huge if none)."""
    return _two_passes(filled, _chessboard_forward_pass)[1]


# ----------------------------------------------------------------------------- nearest fill

def _neighbour_views(x: torch.Tensor, fill: int):
    """f(dy, dx) -> x[..., i + dy, j + dx] (``fill`` outside) for |dy|, |dx| <= 2: views of one padded copy."""
    padded = F.pad(x, (2, 2, 2, 2), value=fill)
    height, width = x.shape[-2:]
    return lambda dy, dx: padded[..., 2 + dy: 2 + dy + height, 2 + dx: 2 + dx + width]


def _pointer_jumps(height, width) -> int:
    if _is_concrete(height, width):
        return (height + width + 1).bit_length()  # 2**jumps > H + W + 1 >= the longest chain
    return _JUMPS_SYMBOLIC


@torch.no_grad()
def nearest_fill_torch(sparse: torch.Tensor) -> torch.Tensor:
    """Fill every pixel with the depth of the nearest measurement, exactly as ``nearest_fill`` (OpenCV).

    Args:
        sparse: N x 1 x H x W depth in metres (any real dtype, any device), 0 = missing.
    Returns:
        N x 1 x H x W float32 metres on ``sparse``'s device; all zeros for an image without measurements.
    """
    _check_input(sparse)
    batch, _, height, width = sparse.shape
    depth = sparse.reshape(batch, height, width).to(torch.float32)
    sources = depth > 0
    forward, final = _two_passes(sources, _chamfer_forward_pass)

    n_pixels = batch * height * width
    index = torch.arange(n_pixels, device=depth.device, dtype=torch.int32).reshape(batch, height, width)
    # Forward parent: the first neighbour, in OpenCV's order, through which the forward distance came.
    neighbour_index = _neighbour_views(index, 0)
    neighbour_forward, neighbour_final = _neighbour_views(forward, _BIG), _neighbour_views(final, _BIG)
    parent = index
    for dy, dx, weight in reversed(FORWARD_NEIGHBOURS):
        parent = torch.where(neighbour_forward(dy, dx) + weight == forward, neighbour_index(dy, dx), parent)
    forward_node = parent + n_pixels
    # Backward pass: keep the forward label unless a backward neighbour is strictly closer.
    parent = index
    for dy, dx, weight in reversed(BACKWARD_NEIGHBOURS):
        parent = torch.where(neighbour_final(dy, dx) + weight == final, neighbour_index(dy, dx), parent)
    backward_node = torch.where(forward == final, index + n_pixels, parent)
    # Nodes 0..n-1: final labels; n..2n-1: forward labels. Roots: measurements (and, in an image without
    # any, every pixel, whose value is then 0).
    pointer = torch.cat([backward_node.reshape(-1), forward_node.reshape(-1)])
    for _ in range(_pointer_jumps(height, width)):
        pointer = pointer.index_select(0, pointer)
    values = torch.cat([torch.zeros_like(depth).reshape(-1), torch.where(sources, depth, 0).reshape(-1)])
    return values.index_select(0, pointer[:n_pixels]).reshape(batch, 1, height, width)


# ----------------------------------------------------------------------------- morphology

def _shift_along(x: torch.Tensor, offset: int, dim: int, fill: float) -> torch.Tensor:
    """y[k] = x[k + offset] along ``dim`` (negative dims), ``fill`` beyond the ends."""
    size = x.shape[dim]
    pad = [0, 0] * (-dim)
    pad[2 * (-dim - 1) + (0 if offset < 0 else 1)] = abs(offset)  # F.pad lists the last dimension first
    padded = F.pad(x, pad, value=fill)
    start = max(offset, 0)
    return padded.narrow(dim, start, size)


def _window_max_1d(x: torch.Tensor, radius: int, dim: int, fill: float = float("-inf")) -> torch.Tensor:
    """Max over [k - radius, k + radius] along ``dim`` (negative), the outside never winning (``fill``).

    Doubling: runs of 2**m maxima on the padded line, then the two runs that cover each window.
    """
    if radius == 0:
        return x
    size = x.shape[dim]
    pad = [0, 0] * (-dim)
    pad[2 * (-dim - 1)] = pad[2 * (-dim - 1) + 1] = radius
    runs = F.pad(x, pad, value=fill)  # runs[k + radius] = x[k]; later runs[k] = max of that[k .. k + span - 1]
    span = 1
    while 2 * span <= 2 * radius + 1:
        runs = torch.maximum(runs, _shift_along(runs, span, dim, fill))
        span *= 2
    return torch.maximum(runs.narrow(dim, 0, size), runs.narrow(dim, 2 * radius + 1 - span, size))


def _box_max(x: torch.Tensor, radius: int) -> torch.Tensor:
    """(2 radius + 1)^2 full-kernel dilation (cv2.dilate, outside ignored)."""
    return _window_max_1d(_window_max_1d(x, radius, -2), radius, -1)


def _box_min(x: torch.Tensor, radius: int) -> torch.Tensor:
    """(2 radius + 1)^2 erosion (cv2.erode, outside ignored)."""
    return -_box_max(-x, radius)


def _diamond_max(x: torch.Tensor, radius: int) -> torch.Tensor:
    """Dilation with the diamond |dy| + |dx| <= radius: ``radius`` dilations by the 3 x 3 cross."""
    for _ in range(radius):
        x = torch.maximum(_window_max_1d(x, 1, -2), _window_max_1d(x, 1, -1))
    return x


# ----------------------------------------------------------------------------- selection networks

def _batcher_pairs(n: int) -> list[tuple[int, int]]:
    """Comparators of Batcher's odd-even merge sort of n (a power of two) wires."""
    pairs, p = [], 1
    while p < n:
        k = p
        while k >= 1:
            for j in range(k % p, n - k, 2 * k):
                for i in range(min(k, n - j - k)):
                    if (i + j) // (2 * p) == (i + j + k) // (2 * p):
                        pairs.append((i + j, i + j + k))
            k //= 2
        p *= 2
    return pairs


def _selection_network(n: int, ranks: tuple[int, ...]) -> tuple[list[tuple[str, int, int]], list[int]]:
    """min / max operations giving the order statistics ``ranks`` (0 = smallest) of n inputs.

    Batcher's network on the next power of two (extra wires = +inf), with the comparisons on +inf removed
    and the operations that no requested output depends on dropped. Node i < n is input i; node n + t is
    the result of operation t. Returns (operations, output nodes).
    """
    size = 1
    while size < n:
        size *= 2
    wires: list[int | None] = list(range(n)) + [None] * (size - n)  # None = +inf
    ops: list[tuple[str, int, int]] = []
    for a, b in _batcher_pairs(size):
        if wires[b] is None:
            continue  # min(x, inf) = x stays on a, inf on b
        if wires[a] is None:
            wires[a], wires[b] = wires[b], None
            continue
        ops.append(("min", wires[a], wires[b]))
        ops.append(("max", wires[a], wires[b]))
        wires[a], wires[b] = n + len(ops) - 2, n + len(ops) - 1
    outputs = [wires[r] for r in ranks]
    needed, stack = set(), list(outputs)
    while stack:
        node = stack.pop()
        if node >= n and node not in needed:
            needed.add(node)
            stack.extend(ops[node - n][1:])
    kept = sorted(needed)
    renumber = {old: n + t for t, old in enumerate(kept)}
    renumber.update({i: i for i in range(n)})
    return ([(ops[old - n][0], renumber[ops[old - n][1]], renumber[ops[old - n][2]]) for old in kept],
            [renumber[o] for o in outputs])


def _run_network(inputs: list[torch.Tensor], network) -> list[torch.Tensor]:
    """Apply ``_selection_network``'s operations to tensors, dropping each one after its last use."""
    ops, outputs = network
    last_use = {}
    for t, (_, a, b) in enumerate(ops):
        last_use[a] = last_use[b] = t
    last_use.update({node: len(ops) for node in outputs})
    nodes: list[torch.Tensor | None] = list(inputs)
    for t, (kind, a, b) in enumerate(ops):
        nodes.append((torch.minimum if kind == "min" else torch.maximum)(nodes[a], nodes[b]))
        for node in (a, b):
            if last_use[node] == t:
                nodes[node] = None
    return [nodes[o] for o in outputs]


_SORT_5 = _selection_network(5, (0, 1, 2, 3, 4))
# After sorting every column of a 5 x 5 window and then every row of the result, entry (r, c) has at least
# (r + 1)(c + 1) - 1 entries below it and (5 - r)(5 - c) - 1 above: the 6 entries with (5 - r)(5 - c) >= 14
# lie below the median, the 6 with (r + 1)(c + 1) >= 14 above, and the median is that of the other 13.
_MEDIAN_CANDIDATES = tuple(tuple(c for c in range(5) if (r + 1) * (c + 1) <= 13 and (5 - r) * (5 - c) <= 13)
                           for r in range(5))
_ROW_NETWORKS = tuple(_selection_network(5, cols) for cols in _MEDIAN_CANDIDATES)
_MEDIAN_13 = _selection_network(13, (6,))


def _reflect_101_index(size, pad: int, device) -> torch.Tensor:
    """Source index of positions -pad .. size - 1 + pad under BORDER_REFLECT_101 (any size >= 1)."""
    j = torch.arange(size + 2 * pad, device=device) - pad
    last = size - 1
    return torch.clamp((last - (last - j.abs()).abs()).abs(), max=last)


def _replicate_index(size, pad: int, device) -> torch.Tensor:
    return torch.clamp(torch.arange(size + 2 * pad, device=device) - pad, min=0, max=size - 1)


def _pad_by_index(x: torch.Tensor, pad: int, index_fn) -> torch.Tensor:
    height, width = x.shape[-2:]
    x = x.index_select(-2, index_fn(height, pad, x.device))
    return x.index_select(-1, index_fn(width, pad, x.device))


def _median_5x5(x: torch.Tensor) -> torch.Tensor:
    """cv2.medianBlur(x, 5) (BORDER_REPLICATE), exact: a selection network on shifted views."""
    height, width = x.shape[-2:]
    padded = _pad_by_index(x, 2, _replicate_index)
    columns = _run_network([padded[..., k: k + height, :] for k in range(5)], _SORT_5)  # sorted 5-columns
    candidates = []
    for rank, network in enumerate(_ROW_NETWORKS):
        candidates += _run_network([columns[rank][..., c: c + width] for c in range(5)], network)
    return _run_network(candidates, _MEDIAN_13)[0]


def _gaussian_5x5(x: torch.Tensor) -> torch.Tensor:
    """cv2.GaussianBlur(x, (5, 5), 0) (BORDER_REFLECT_101), up to float32 rounding."""
    height, width = x.shape[-2:]
    padded = _pad_by_index(x, 2, _reflect_101_index)
    rows = sum(w * padded[..., :, k: k + width] for k, w in enumerate(_GAUSSIAN_5))
    return sum(w * rows[..., k: k + height, :] for k, w in enumerate(_GAUSSIAN_5))


# ----------------------------------------------------------------------------- IP-Basic steps

def _extend_to_top(inv: torch.Tensor) -> torch.Tensor:
    """Empty pixels above each column's topmost filled pixel take its value (B x H x W)."""
    filled = inv > 0
    has_value = filled.any(dim=-2, keepdim=True)
    top_row = filled.to(torch.int32).argmax(dim=-2, keepdim=True)  # first filled row (first maximum)
    top_value = inv.gather(-2, top_row)
    rows = torch.arange(inv.shape[-2], device=inv.device).reshape(-1, 1)
    return torch.where((rows < top_row) & has_value, top_value, inv)


def _floor_log2(n: torch.Tensor) -> torch.Tensor:
    """floor(log2(n)) of an int tensor, 1 <= n < 2**13 (the + 0.5 keeps powers of two clear of a 1-ulp
    error of log2 either way: log2(2**m + 0.5) - m and (m + 1) - log2(2**(m + 1) - 0.5) are > 8e-5)."""
    return torch.floor(torch.log2(n.to(torch.float32) + 0.5)).to(n.dtype)


def _power_of_two(level: torch.Tensor) -> torch.Tensor:
    """2 ** level of an int tensor (``pow``, not a shift: ONNX has no left shift of integers)."""
    return torch.pow(torch.full_like(level, 2), level)


def _range_max_1d(table: torch.Tensor, start: torch.Tensor, length: torch.Tensor) -> torch.Tensor:
    """Max of [start, start + length) from a 1-D sparse table ``table`` (levels x B x L), for int32
    queries ``start`` / ``length`` (>= 1) of shape B x H x W."""
    _, batch, size = table.shape
    level = _floor_log2(length)
    batch_index = torch.arange(batch, device=table.device, dtype=torch.int32).reshape(-1, 1, 1)
    first = (level * batch + batch_index) * size + start
    last = first + length - _power_of_two(level)
    flat = table.reshape(-1)
    return torch.maximum(flat.index_select(0, first.reshape(-1)), flat.index_select(0, last.reshape(-1))
                         ).reshape(start.shape)


def _sparse_table_1d(x: torch.Tensor, levels: int) -> torch.Tensor:
    """levels x B x L: level m holds the max of [k, k + 2**m) (clipped at the end)."""
    tables = [x]
    for m in range(1, levels):
        tables.append(torch.maximum(tables[-1], _shift_along(tables[-1], 2 ** (m - 1), -1, 0.0)))
    return torch.stack(tables)


def _square_table(x: torch.Tensor, levels: int) -> torch.Tensor:
    """Flattened levels x B x H x W: level m holds the max of [i, i + 2**m) x [j, j + 2**m) (clipped)."""
    squares = [x]
    for m in range(1, levels):
        half = 2 ** (m - 1)
        grown = torch.maximum(squares[-1], _shift_along(squares[-1], half, -2, 0.0))
        squares.append(torch.maximum(grown, _shift_along(grown, half, -1, 0.0)))
    return torch.stack(squares).reshape(-1)


def _cover_starts(start: torch.Tensor, length: torch.Tensor, side: torch.Tensor) -> list[torch.Tensor]:
    """4 starts of segments of length ``side`` covering [start, start + length), side <= length < 4 side."""
    room = length - side
    return [start, start + room // 3, start + room * 2 // 3, start + room]


def _fill_remaining_holes(inv: torch.Tensor) -> torch.Tensor:
    """``fill_empty(inv, 31)`` followed by ``fill_holes_repeatedly(inv, 31, below_top_only=False)``.

    Closed form (module docstring): a hole at Chebyshev distance d from the filled pixels takes the
    maximum of ``inv`` over the box of radius R = 15 ceil(d / 15) around it, clipped to the image.
    inv: B x H x W float32 >= 0, 0 = hole. Returns B x H x W float32.
    """
    batch, height, width = inv.shape
    device = inv.device
    filled = inv > 0
    radius = (_chessboard_distance(filled).clamp(max=2**24) + (FILL_RADIUS - 1)) // FILL_RADIUS * FILL_RADIUS
    rows = torch.arange(height, device=device, dtype=torch.int32).reshape(1, -1, 1)
    cols = torch.arange(width, device=device, dtype=torch.int32).reshape(1, 1, -1)
    top, left = torch.clamp(rows - radius, min=0), torch.clamp(cols - radius, min=0)
    box_height = torch.clamp(rows + radius, max=height - 1) - top + 1
    box_width = torch.clamp(cols + radius, max=width - 1) - left + 1
    del radius
    concrete = _is_concrete(height, width)
    levels = max(height, width).bit_length() if concrete else _LEVELS_SYMBOLIC  # 2**levels > H, W

    # Boxes spanning the whole height (width): maxima of the columns (rows) over a range.
    full_height, full_width = box_height == height, box_width == width
    box = torch.where(full_height,
                      _range_max_1d(_sparse_table_1d(inv.amax(dim=-2), levels), left.expand_as(inv),
                                    box_width.expand_as(inv)),
                      _range_max_1d(_sparse_table_1d(inv.amax(dim=-1), levels), top.expand_as(inv),
                                    box_height.expand_as(inv)))
    spans_image = full_height | full_width
    del full_height, full_width

    # Other boxes: each side is >= R + 1 and <= 2 R + 1, so 4 x 4 squares of the largest power-of-two side
    # 2**m <= the shorter side cover the box.
    table = _square_table(inv, min(height, width).bit_length() if concrete else _LEVELS_SYMBOLIC)
    level = _floor_log2(torch.minimum(box_height, box_width))
    side = _power_of_two(level)
    batch_index = torch.arange(batch, device=device, dtype=torch.int32).reshape(-1, 1, 1)
    base = (level * batch + batch_index) * height
    del level
    row_bases = [(base + row) * width for row in _cover_starts(top, box_height, side)]
    del base, top, box_height
    squares = torch.zeros_like(inv)
    for col in _cover_starts(left, box_width, side):
        for row_base in row_bases:
            squares = torch.maximum(squares, table.index_select(0, (row_base + col).reshape(-1)).reshape(inv.shape))
    box = torch.where(spans_image, box, squares)
    return torch.where(filled, inv, box)


@torch.no_grad()
def ip_basic_fill_torch(sparse: torch.Tensor, *, max_depth: float = MAX_DEPTH) -> torch.Tensor:
    """IP-Basic as ``ip_basic_fill(sparse)`` with its defaults (fast, extrapolate, Gaussian, fill_remaining).

    Args:
        sparse: N x 1 x H x W depth in metres (any real dtype, any device), 0 = missing.
        max_depth: inversion constant in metres (> FAR_MARGIN).
    Returns:
        N x 1 x H x W float32 metres on ``sparse``'s device; 0 only for an image without measurements.
    """
    _check_input(sparse)
    if not max_depth > FAR_MARGIN:
        raise ValueError(f"max_depth: must be > {FAR_MARGIN} m, got {max_depth}")
    batch, _, height, width = sparse.shape
    depth = sparse.reshape(batch, height, width).to(torch.float32)
    valid = depth > 0
    inv = torch.where(valid, torch.clamp(max_depth - depth, min=FAR_MARGIN), 0.0)
    inv = _diamond_max(inv, 2)                 # 5 x 5 diamond dilation
    inv = _box_min(_box_max(inv, 2), 2)        # 5 x 5 close
    inv = torch.where(inv > 0, inv, _box_max(inv, 3))  # small hole fill, 7 x 7
    inv = _extend_to_top(inv)
    inv = _fill_remaining_holes(inv)           # 31 x 31, repeated until no hole is left
    filled = inv > 0
    window_filled = _box_min(filled.to(torch.float32), 2) > 0
    inv = torch.where(window_filled, _median_5x5(inv), inv)
    filled = inv > 0
    weight_in = filled.to(torch.float32)
    numerator, weight = _gaussian_5x5(inv * weight_in), _gaussian_5x5(weight_in)
    inv = torch.where(filled, numerator / torch.clamp(weight, min=1e-12), 0.0)
    out = torch.where(inv > 0, max_depth - inv, 0.0)
    return out.reshape(batch, 1, height, width)


# ----------------------------------------------------------------------------- scan-line fill

def _cummin_rows(x: torch.Tensor) -> torch.Tensor:
    """Cumulative minimum down the rows of B x H x W int32 ``x`` (``_cummin_last``: also under ONNX)."""
    return _cummin_last(x.transpose(-1, -2).contiguous()).transpose(-1, -2).contiguous()


def _joined_lines(depth: torch.Tensor, see_through_window: int, line_width: int) -> torch.Tensor:
    """B x H x W metres -> the joined scan lines (``baselines.scan_lines.join_scan_lines`` after
    ``remove_see_through``), B x H x W metres, 0 between the lines."""
    valid = depth > 0
    if see_through_window > 1:  # baselines.scan_lines.remove_see_through
        nearest = -_box_max(torch.where(valid, -depth, float("-inf")), see_through_window // 2)
        valid = valid & (depth <= nearest + SEE_THROUGH_M)
        depth = torch.where(valid, depth, 0.0)
    inv = torch.where(valid, INVERSION_DEPTH - depth, 0.0)
    dilated = _window_max_1d(inv, line_width // 2, dim=-1)
    return torch.where(valid, depth, torch.where(dilated > 0, INVERSION_DEPTH - dilated, 0.0))


def _lines_above_below(joined: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Rows (B x H x W int32) of the nearest filled (> 0) pixel at or above each pixel (-1 = none) and at or below
    it (H = none), per column (on the transposed map: the nearest filled columns left and right)."""
    height = joined.shape[-2]
    valid = joined > 0
    rows = torch.arange(height, device=joined.device, dtype=torch.int32).reshape(1, -1, 1).expand_as(joined)
    above = -_cummin_rows(torch.where(valid, -rows, 1))
    below = _cummin_rows(torch.where(valid, rows, height).flip(-2)).flip(-2)
    return above, below


def _depth_at_rows(joined: torch.Tensor, rows: torch.Tensor) -> torch.Tensor:
    """joined[b, rows[b, i, j], j], 0 where the row is outside the image."""
    height = joined.shape[-2]
    inside = (rows >= 0) & (rows < height)
    return torch.where(inside, torch.gather(joined, 1, rows.clamp(0, height - 1).long()), 0.0)


@torch.no_grad()
def scan_line_rows_torch(sparse: torch.Tensor, *, see_through_window: int = SEE_THROUGH_WINDOW,
                         line_width: int = LINE_WIDTH) -> tuple[torch.Tensor, torch.Tensor]:
    """The joined scan lines of the scan-line fill (N x H x W metres, 0 between lines) and, per pixel, the rows of
    the nearest line pixel above, below, of the second line above and the second below in its column:
    N x 4 x H x W int32 (-1 = none above, H = none below)."""
    _check_input(sparse)
    height = sparse.shape[-2]
    # nearest line rows at or above (-1 = none) / below (H = none)
    joined, above, below = _scan_lines_torch(sparse, see_through_window, line_width)
    # the line before the line above: the nearest line pixel at or above the row above the line's top row
    above_of_row = torch.cat([torch.full_like(above[:, :1], -1), above[:, :-1]], dim=1)
    below_of_row = torch.cat([below[:, 1:], torch.full_like(below[:, :1], height)], dim=1)
    # walk over the line the pixel's neighbour line occupies (a line is 1-2 rows high after the join)
    second_above = _gather_rows(above_of_row, _first_row_of_run(above, joined, up=True))
    second_below = _gather_rows(below_of_row, _first_row_of_run(below, joined, up=False))
    return joined, torch.stack([above, below, second_above, second_below], dim=1)


@torch.no_grad()
def scan_line_neighbours_torch(sparse: torch.Tensor, *, see_through_window: int = SEE_THROUGH_WINDOW,
                               line_width: int = LINE_WIDTH) -> torch.Tensor:
    """The depths of the two nearest scan lines above and the two below every pixel (the joined lines of the
    scan-line fill): N x 4 x H x W metres (above, below, second above, second below; 0 = none).

    A pixel between two lines belongs to one of the surfaces the lines hit (or to one just beyond): these are
    the candidates of ``--scaffold-head lines``, which picks among them where the image shows an edge."""
    joined, rows = scan_line_rows_torch(sparse, see_through_window=see_through_window, line_width=line_width)
    return torch.stack([_depth_at_rows(joined, rows[:, k]) for k in range(rows.shape[1])], dim=1)


def _first_row_of_run(rows: torch.Tensor, joined: torch.Tensor, up: bool) -> torch.Tensor:
    """For the line pixel at ``rows`` (per pixel), the outermost row of the run of line pixels it belongs to,
    going up (``up``) or down its column (runs of up to 3 rows: a joined line is 1-2 rows high)."""
    height = joined.shape[-2]
    valid = joined > 0
    out = rows
    for _ in range(2):
        step = out - 1 if up else out + 1
        inside = (step >= 0) & (step < height) & (out >= 0) & (out < height)
        on_line = inside & torch.gather(valid, 1, step.clamp(0, height - 1).long())
        out = torch.where(on_line, step, out)
    return out


def _gather_rows(index_map: torch.Tensor, rows: torch.Tensor) -> torch.Tensor:
    """index_map[b, rows[b, i, j], j] (B x H x W int32), -1 / H passed through for rows outside the image."""
    height = index_map.shape[-2]
    inside = (rows >= 0) & (rows < height)
    fill = torch.where(rows < 0, torch.full_like(rows, -1), torch.full_like(rows, height))
    return torch.where(inside, torch.gather(index_map, 1, rows.clamp(0, height - 1).long()), fill)


@torch.no_grad()
def scan_line_fill_torch(sparse: torch.Tensor, *, see_through_window: int = SEE_THROUGH_WINDOW,
                         line_width: int = LINE_WIDTH, edge_ratio: float = EDGE_RATIO,
                         interpolation: str = INTERPOLATION) -> torch.Tensor:
    """``baselines.scan_lines.scan_line_fill`` on an N x 1 x H x W batch (metres, 0 = missing), any device.

    Returns N x 1 x H x W float32 metres: equal to the numpy version up to float32 rounding.
    """
    _check_input(sparse)
    if line_width < 1 or line_width % 2 == 0:
        raise ValueError(f"line_width must be odd and >= 1, got {line_width}")
    check_interpolation(interpolation)
    batch, _, height, width = sparse.shape
    lines = _scan_lines_torch(sparse, see_through_window, line_width)
    return _fill_from_lines_torch(*lines, edge_ratio, interpolation).reshape(batch, 1, height, width)


def _scan_lines_torch(sparse: torch.Tensor, see_through_window: int = SEE_THROUGH_WINDOW,
                      line_width: int = LINE_WIDTH) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The joined lines of an N x 1 x H x W batch (N x H x W metres, 0 between them) and, per pixel, the rows of
    the nearest line pixel at or above it (-1 = none) and at or below it (H = none), N x H x W int32."""
    batch, _, height, width = sparse.shape
    depth = torch.nan_to_num(sparse.reshape(batch, height, width).to(torch.float32), nan=0.0)
    joined = _joined_lines(depth, see_through_window, line_width)
    return (joined, *_lines_above_below(joined))


def _fill_from_lines_torch(joined: torch.Tensor, above: torch.Tensor, below: torch.Tensor,
                           edge_ratio: float = EDGE_RATIO, interpolation: str = INTERPOLATION) -> torch.Tensor:
    """Steps 3-4 of the scan-line fill on ``_scan_lines_torch``' output: N x H x W float32 metres."""
    height, width = joined.shape[-2:]
    valid = joined > 0
    rows = torch.arange(height, device=joined.device, dtype=torch.int32).reshape(1, -1, 1).expand_as(joined)
    has_above, has_below = above >= 0, below < height
    z_above, z_below = _depth_at_rows(joined, above), _depth_at_rows(joined, below)
    gap = torch.clamp(below - above, min=1).to(torch.float32)
    t = torch.clamp((rows - above).to(torch.float32) / gap, 0.0, 1.0)
    if edge_ratio == float("inf"):
        same_surface = torch.ones_like(valid)
    else:
        same_surface = torch.maximum(z_above, z_below) <= (1.0 + edge_ratio) * torch.minimum(z_above, z_below)
    nearer_line = torch.where(t <= 0.5, z_above, z_below)
    between = torch.where(same_surface, interpolate_lines(z_above, z_below, t, interpolation), nearer_line)
    out = torch.where(has_above & has_below, between, torch.where(has_above, z_above, z_below))
    out = torch.where(valid, joined, out)
    # columns no line reaches: the nearest filled column's depth, row by row (left on a tie)
    filled = out > 0
    cols = torch.arange(width, device=joined.device, dtype=torch.int32).reshape(1, 1, -1).expand_as(out)
    left, right = (index.transpose(-1, -2) for index in _lines_above_below(out.transpose(-1, -2)))
    use_left = (left >= 0) & ((right >= width) | (cols - left <= right - cols))
    nearest = torch.where(use_left, torch.gather(out, 2, left.clamp(0, width - 1).long()),
                          torch.gather(out, 2, right.clamp(0, width - 1).long()))
    return torch.where(filled, out, nearest)


def _median_gap_torch(joined: torch.Tensor, above: torch.Tensor, below: torch.Tensor) -> torch.Tensor:
    """``median_line_gap_torch`` of ``_scan_lines_torch``' output: N float32 rows."""
    batch, height = joined.shape[0], joined.shape[-2]
    between = (above >= 0) & (below < height) & (joined == 0)
    gaps = torch.where(between, (below - above).to(torch.float32), torch.full_like(joined, float("inf")))
    ordered = gaps.reshape(batch, -1).sort(dim=1).values  # the gaps first, inf after them
    count = between.reshape(batch, -1).sum(dim=1, keepdim=True)
    low = torch.gather(ordered, 1, ((count - 1) // 2).clamp(min=0))
    high = torch.gather(ordered, 1, (count // 2).clamp(max=ordered.shape[1] - 1))
    median = (0.5 * (low + high)).reshape(batch)
    return torch.where(count.reshape(batch) > 0, median, torch.full_like(median, float("inf")))


@torch.no_grad()
def median_line_gap_torch(sparse: torch.Tensor) -> torch.Tensor:
    """``baselines.scan_lines.median_line_gap`` of each image of an N x 1 x H x W batch: N float32 rows (inf where
    no pixel lies between two lines), numpy's median (the mean of the two middle values for an even count), by a
    sort rather than ``nanquantile`` so that the exported program has it."""
    _check_input(sparse)
    return _median_gap_torch(*_scan_lines_torch(sparse))


@torch.no_grad()
def adaptive_fill_torch(sparse: torch.Tensor, *, dense_gap_rows: float = DENSE_GAP_ROWS) -> torch.Tensor:
    """``baselines.scan_lines.adaptive_fill`` on an N x 1 x H x W batch: per image, IP-Basic when its median line
    gap is <= ``dense_gap_rows``, else the scan-line fill (both computed: no host round trip; the lines once)."""
    _check_input(sparse)
    lines = _scan_lines_torch(sparse)
    dense = (_median_gap_torch(*lines) <= dense_gap_rows).reshape(-1, 1, 1, 1)
    return torch.where(dense, ip_basic_fill_torch(sparse), _fill_from_lines_torch(*lines).unsqueeze(1))
