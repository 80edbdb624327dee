"""Scaffolds: a classical fill of the sparse LiDAR that a network refines (beyond the paper).

With ``--scaffold nearest|ipbasic`` the network sees the fill of the LiDAR points it is given as a
second depth channel and predicts a correction of it in log depth:

    depth = scaffold x exp(r),   r = the network's last 1 x 1 conv, initialised to 0,

so the untrained network outputs the scaffold exactly (VOICED, Wong et al. 2020, and KBNet use a
scaffold the same way). Why multiplicative: depth errors of a fill grow with depth (a 1 px edge
mistake is centimetres at 5 m and metres at 60 m), so one residual ``r`` means the same relative
correction near and far, the output stays positive, and a change of scene scale (the synthetic
world vs a real drive) leaves ``r`` unchanged; an additive residual in metres would have to learn
a different output range for every depth.

The fill runs under ``no_grad``, with OpenCV on the CPU or in torch on an accelerator (``scaffold_fill``); the
scaffold is a function of the input alone,
so training with ``--drop-input-points`` builds it from the points kept, as at test time.
"""
from __future__ import annotations

import numpy as np

SCAFFOLDS = ("none", "nearest", "ipbasic", "lines", "adaptive")


def fill_numpy(depth: np.ndarray, kind: str) -> np.ndarray:
    """Fill of one H x W sparse depth map (metres, 0 = none) -> H x W float32 metres (0 = unfilled)."""
    if kind == "nearest":
        from baselines.nearest import nearest_fill
        return nearest_fill(depth)
    if kind == "ipbasic":
        from baselines.ip_basic import ip_basic_fill
        return ip_basic_fill(depth)
    if kind == "lines":
        from baselines.scan_lines import scan_line_fill
        return scan_line_fill(depth)
    if kind == "adaptive":
        from baselines.scan_lines import adaptive_fill
        return adaptive_fill(depth)
    raise ValueError(f"scaffold must be one of {SCAFFOLDS[1:]} here, got {kind!r}")


FILL_BACKENDS = ("auto", "opencv", "torch")


def scaffold_fill(sparse, kind: str, backend: str = "auto"):
    """Scaffold of a batch.

    Args:
        sparse: N x 1 x H x W sparse depth, metres (0 = no point), any device and float dtype.
        kind: "nearest", "ipbasic", "lines" or "adaptive" (``baselines``: nearest-neighbour fill, IP-Basic fast
            with extrapolation to the top and Gaussian blur, the scan-line fill, or per image IP-Basic for a dense
            scan and the scan-line fill for a sparser one).
        backend: "opencv" (``baselines.nearest`` / ``baselines.ip_basic`` on the CPU, image by image: every
            figure of this project), "torch" (``baselines.torch_fill``: batched, on ``sparse``'s device, traceable
            by torch.export; equal to OpenCV's within 1 cm on >= 99.9 % of the pixels of real frames), or "auto":
            torch on an accelerator (no copy to the host and back, no graph break under torch.compile), OpenCV on
            the CPU.
    Returns:
        N x 1 x H x W float32 metres on ``sparse``'s device; 0 where nothing could be filled
        (an image without any point).
    """
    import torch  # options.py reads SCAFFOLDS without importing torch
    if backend not in FILL_BACKENDS:
        raise ValueError(f"backend must be one of {FILL_BACKENDS}, got {backend!r}")
    if backend == "torch" or (backend == "auto" and sparse.device.type != "cpu"):
        from baselines import torch_fill
        fill = {"nearest": torch_fill.nearest_fill_torch, "ipbasic": torch_fill.ip_basic_fill_torch,
                "lines": torch_fill.scan_line_fill_torch, "adaptive": torch_fill.adaptive_fill_torch}.get(kind)
        if fill is None:
            raise ValueError(f"scaffold must be one of {SCAFFOLDS[1:]} here, got {kind!r}")
        return fill(finite_depth(sparse.detach().float()))
    depth = sparse.detach().float().cpu().numpy()
    filled = np.stack([fill_numpy(np.nan_to_num(image[0], nan=0.0, posinf=0.0, neginf=0.0).clip(min=0), kind)[None]
                       for image in depth])
    return torch.from_numpy(filled).to(sparse.device)


# ------------------------------------------------------------------------------------------------
# The select head (--scaffold-head select): the network also chooses among the LiDAR depths near
# each pixel. On real KITTI frames ~90 % of IP-Basic's squared error sits in the 1 % of pixels at
# object boundaries, where its dilation spreads the near object over the background; an oracle that
# picks, per pixel, the LiDAR depth of its 9 x 9 window closest to the GT cuts IP-Basic's RMSE by a
# third. A multiplicative residual has to move such a pixel by a factor 2-5, which the L1-trained
# residual networks here did not learn to do; choosing the far (or near) depth of its window is one
# softmax away. (Measured: it trains, but at the budgets of this project it has not beaten the
# residual head; docs/scaffold.md.)
#
#   m     = sum_k w_k c_k,            w = softmax(z) over K candidates, c_0 = the scaffold
#   depth = (s + g (m - s)) x exp(r), g = clamp(g_raw, 0, 1) with a straight-through gradient
#
# With the last conv zero-initialised, g = r = 0 and the untrained network outputs the scaffold
# exactly; the straight-through clamp keeps every pixel's gate trainable (a plain clamp would
# freeze those that step below 0 on the first update).

SCAFFOLD_HEADS = ("residual", "select", "lines")
MAX_LOG_RESIDUAL = 5.0  # |r| clamp: a factor e^5 ~ 150 either way, keeps exp finite in any dtype


def apply_residual(base, residual):
    """``base x exp(r)``: N x 1 x H x W metres from the base depth and the log-depth correction ``r``."""
    import torch
    return base * torch.exp(residual.clamp(-MAX_LOG_RESIDUAL, MAX_LOG_RESIDUAL))
SELECT_WINDOWS = (5, 9, 15)  # pixels: the windows whose farthest and nearest LiDAR depths are candidates


def n_candidates(windows: tuple[int, ...] = SELECT_WINDOWS) -> int:
    """K: the scaffold plus a far and a near depth per window."""
    return 1 + 2 * len(windows)


def head_candidates(head: str) -> int:
    """K of a scaffold head: 0 (residual), the select head's ``n_candidates()``, or 5 for the lines head (the
    scaffold and the two scan lines above and the two below each pixel)."""
    return {"residual": 0, "select": n_candidates(), "lines": 5}[head]


def line_candidates(sparse, scaffold):
    """The lines head's candidates: N x 5 x H x W metres, the scaffold, then the depths of the nearest scan line
    above, below, the second above and the second below each pixel (``torch_fill.scan_line_neighbours_torch``;
    the scaffold where there is none). At 16 beams a per-pixel oracle choosing among the first three cuts the
    scan-line fill's RMSE by ~45 % on the synthetic world: the image can tell which surface a pixel belongs to."""
    import torch
    from baselines.torch_fill import scan_line_neighbours_torch
    neighbours = scan_line_neighbours_torch(finite_depth(sparse.detach().float())).to(scaffold.dtype)
    return torch.cat([scaffold, torch.where(neighbours > 0, neighbours, scaffold)], dim=1)


def finite_depth(sparse):
    """The sparse depth (N x 1 x H x W metres) as the fill reads it: NaN, inf and negative values are no point (0)."""
    import torch
    return torch.nan_to_num(sparse, nan=0.0, posinf=0.0, neginf=0.0).clamp(min=0)


def local_candidates(sparse, scaffold, windows: tuple[int, ...] = SELECT_WINDOWS):
    """Candidate depths of every pixel.

    Args:
        sparse: N x 1 x H x W sparse depth, metres (0 = no point).
        scaffold: N x 1 x H x W metres, the fill (its base where a window holds no point).
        windows: odd window sizes in pixels.
    Returns:
        N x K x H x W metres, K = ``n_candidates(windows)``: the scaffold, then for each window the
        farthest and the nearest LiDAR depth within it (the scaffold where it holds none).
    """
    import torch
    import torch.nn.functional as F
    sparse = finite_depth(sparse.to(scaffold.dtype))
    inverse = torch.where(sparse > 0, 1.0 / sparse.clamp(min=1e-3), torch.zeros_like(sparse))
    out = [scaffold]
    for size in windows:
        far = F.max_pool2d(sparse, size, stride=1, padding=size // 2)
        near_inverse = F.max_pool2d(inverse, size, stride=1, padding=size // 2)
        near = torch.where(near_inverse > 0, 1.0 / near_inverse.clamp(min=1e-6), scaffold)
        out += [torch.where(far > 0, far, scaffold), near]
    return torch.cat(out, dim=1)


def select_depth(scaffold, candidates, raw, residual: bool = True):
    """The select head's depth.

    Args:
        scaffold: N x 1 x H x W metres (> 0).
        candidates: N x K x H x W metres (``local_candidates``).
        raw: N x (K + 2) x H x W network output: r (log-depth residual), g_raw (gate), z (K logits).
        residual: False ignores r (the gated blend alone).
    Returns:
        N x 1 x H x W metres.
    """
    import torch
    log_residual, gate_raw, logits = raw[:, :1], raw[:, 1:2], raw[:, 2:]
    gate = gate_raw + (gate_raw.clamp(0.0, 1.0) - gate_raw).detach()
    mixed = (torch.softmax(logits, dim=1) * candidates).sum(dim=1, keepdim=True)
    blended = scaffold + gate * (mixed - scaffold)
    return apply_residual(blended, log_residual) if residual else blended


def keep_lidar_depths(pred, sparse):
    """``--keep-lidar``: the LiDAR's own depth at its pixels, the prediction elsewhere.

    A fill or a network moves the depth at the LiDAR's pixels (IP-Basic's dilation and blur, a learned
    correction), where the sensor itself is the best estimate, except at the points it sees through a
    nearer object beside the camera: those are dropped first (``criteria.remove_sparse_outliers``, KBNet's
    rule: > 1.5 m beyond the nearest point of their 7 x 7 window) and keep the prediction.

    Args:
        pred: N x 1 x H x W predicted depth, metres.
        sparse: N x 1 x H x W input LiDAR depth, metres (0 = no point), same device.
    Returns:
        N x 1 x H x W metres, dtype of ``pred``.
    """
    from criteria import remove_sparse_outliers
    if pred.shape != sparse.shape:
        raise ValueError(f"pred {tuple(pred.shape)} and sparse {tuple(sparse.shape)} must have the same shape")
    kept = remove_sparse_outliers(finite_depth(sparse.float()))
    return pred.where(kept <= 0, kept.to(pred.dtype))
