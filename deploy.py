"""A checkpoint as one self-contained module for deployment: ``forward(rgb, sparse) -> depth`` with the scaffold
fill inside (a torch implementation of the nearest / IP-Basic fill, ``baselines.torch_fill``), so that the
exported program (``torch.export``, ONNX) needs neither OpenCV nor this repository.

Signature, the same for every checkpoint:
    rgb:    N x 3 x H x W float32, 0..255 (accepted and ignored by a depth-only network)
    sparse: N x 1 x H x W float32, metres, 0 = no point
    return: N x 1 x H x W float32, metres
Any H, W the network accepts (it pads to its stride internally and crops back).
"""
from __future__ import annotations

from pathlib import Path

import torch

from dataloaders.transforms import GREY_WEIGHTS
from model import DepthCompletionNet
from scaffold import keep_lidar_depths


class DeployedNet(torch.nn.Module):
    """``net`` (eval mode) with its scaffold filled in torch (``net.fill_backend``); ``keep_lidar``: the LiDAR's own depth at its
    pixels (``scaffold.keep_lidar_depths``, as ``--keep-lidar``)."""

    def __init__(self, net: DepthCompletionNet, keep_lidar: bool = False):
        super().__init__()
        self.net = net.eval()
        self.net.fill_backend = "torch"
        self.keep_lidar = bool(keep_lidar)
        self.register_buffer("grey_weights", torch.from_numpy(GREY_WEIGHTS.copy()).view(1, 3, 1, 1), persistent=False)

    def forward(self, rgb: torch.Tensor, sparse: torch.Tensor) -> torch.Tensor:
        net = self.net
        batch = {}
        if "d" in net.modality:
            batch["d"] = sparse
        if net.modality.startswith("rgb"):
            batch["rgb"] = rgb
        elif net.modality.startswith("g"):
            batch["g"] = (rgb * self.grey_weights).sum(dim=1, keepdim=True)
        depth = net(batch).float()
        if self.keep_lidar:
            depth = keep_lidar_depths(depth, sparse.float())
        return depth


def load_deployed(checkpoint: str | Path, keep_lidar: bool = False) -> DeployedNet:
    """The deployable module of a checkpoint, on the CPU, in eval mode."""
    import wiring
    net, _ = wiring.load_model(Path(checkpoint), torch.device("cpu"))
    if keep_lidar and "d" not in net.modality:
        raise ValueError(f"{checkpoint}: --keep-lidar needs a network that takes the LiDAR (input {net.modality!r})")
    return DeployedNet(net, keep_lidar).eval()


def example_inputs(height: int = 75, width: int = 123, n_batch: int = 2) -> tuple[torch.Tensor, torch.Tensor]:
    """An (rgb, sparse) pair to trace with: a batch of 2 and a size that is not a multiple of the network's
    stride (export specialises a size of 1, or one the padding leaves unchanged), scan lines every 4th row."""
    generator = torch.Generator().manual_seed(0)
    rgb = torch.rand(n_batch, 3, height, width, generator=generator) * 255
    depth = 5 + 30 * torch.rand(n_batch, 1, height, width, generator=generator)
    rows = (torch.arange(height) >= height // 3) & (torch.arange(height) % 4 == 0)
    columns = torch.arange(width) % 3 == 0
    sparse = torch.where(rows[:, None] & columns[None, :], depth, torch.zeros_like(depth))
    return rgb, sparse


def export_program(module: DeployedNet, example: tuple[torch.Tensor, torch.Tensor] | None = None):
    """``torch.export`` of ``module`` with dynamic batch, height and width."""
    from torch.export import Dim, export
    example = example_inputs() if example is None else example
    dims = {0: Dim.DYNAMIC, 2: Dim.DYNAMIC, 3: Dim.DYNAMIC}
    with torch.no_grad():
        return export(module, example, dynamic_shapes={"rgb": dims, "sparse": dims})
