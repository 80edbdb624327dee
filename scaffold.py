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

The fill runs on the CPU (OpenCV) under ``no_grad``; the scaffold is a function of the input alone,
so training with ``--drop-input-points`` builds it from the points kept, as at test time.
"""
from __future__ import annotations

import numpy as np

SCAFFOLDS = ("none", "nearest", "ipbasic")


def fill_numpy(depth: np.ndarray, kind: str) -> np.ndarray:
    """Fill of one H x W sparse depth map (metres, 0 = none) -> H x W float32 metres (0 = unfilled)."""
    if kind == "nearest":
        from baselines.nearest import nearest_fill
        return nearest_fill(depth)
    if kind == "ipbasic":
        from baselines.ip_basic import ip_basic_fill
        return ip_basic_fill(depth)
    raise ValueError(f"scaffold must be one of {SCAFFOLDS[1:]} here, got {kind!r}")


def scaffold_fill(sparse, kind: str):
    """Scaffold of a batch.

    Args:
        sparse: N x 1 x H x W sparse depth, metres (0 = no point), any device and float dtype.
        kind: "nearest" or "ipbasic" (``baselines``: nearest-neighbour fill, IP-Basic fast with
            extrapolation to the top and Gaussian blur).
    Returns:
        N x 1 x H x W float32 metres on ``sparse``'s device; 0 where nothing could be filled
        (an image without any point).
    """
    import torch  # options.py reads SCAFFOLDS without importing torch
    depth = sparse.detach().float().cpu().numpy()
    filled = np.stack([fill_numpy(np.nan_to_num(image[0], nan=0.0, posinf=0.0, neginf=0.0).clip(min=0), kind)[None]
                       for image in depth])
    return torch.from_numpy(filled).to(sparse.device)
