"""Probe: can per-pixel image cues, learned from a real drive's held-out scan lines, pick the right scan line?

    python experiments/guided_choice_probe.py --raw RAW_DRIVES --data-folder KITTI_WITH_GT
        [--train-levels 16] [--steps 3000] [--threads 1]

Between two scan lines the fill interpolates; an oracle that picks, per pixel, among the fill, the two lines
above, the two below and the inverse-depth extrapolations of the pair above and the pair below cuts the fill's
error by half or more (printed as ``oracle``). This probe asks how much of that hand-made per-pixel features can
learn without ground truth: a small per-pixel network (two hidden layers of 64, a softmax over the 7 candidates
and a small bounded log-depth residual, initialised to output the fill) reads the position between the lines,
the candidates' log ratios to the fill, the colour differences between the pixel and each line's pixel of its
column (at 3, 7 and 15 px blur), the summed image gradient along the column towards each line, and the colour.
It is trained on the held-out lines' points of RAW_DRIVES' training frames (kept lines ``--train-levels``,
see-through points removed, L1 of the log depth) and scored on KITTI_WITH_GT's frames, splits val and select,
at 16 and 32 lines and as recorded. A throwaway network, not a project model: docs/sparse_lidar.md has the
result and why it is not shipped.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "scripts"))
from baselines.torch_fill import _depth_at_rows, scan_line_fill_torch, scan_line_rows_torch  # noqa: E402
from criteria import remove_sparse_outliers  # noqa: E402
from wiring import thin_beams  # noqa: E402

N_CANDIDATES = 7  # the fill, 2 lines above, 2 below, the extrapolations from above and from below


def guidance(sparse: torch.Tensor, rgb: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Candidates, features and the between-lines mask of a batch.

    Args:
        sparse: N x 1 x H x W metres (0 = none); rgb: N x 3 x H x W, 0..255.
    Returns:
        candidates N x 7 x H x W metres, features N x F x H x W, between N x 1 x H x W bool (a pixel between two
        joined lines, not on one).
    """
    joined, rows = scan_line_rows_torch(sparse)
    fill = scan_line_fill_torch(sparse)
    height = sparse.shape[-2]
    lines = [_depth_at_rows(joined, rows[:, k])[:, None] for k in range(4)]  # above, below, 2nd above, 2nd below
    present = [line > 0 for line in lines]
    lines = [torch.where(ok, line, fill) for line, ok in zip(lines, present)]
    line_rows = [rows[:, k:k + 1].float() for k in range(4)]
    y = torch.arange(height, dtype=torch.float32).reshape(1, 1, -1, 1).expand_as(fill)
    inv = [1.0 / line.clamp(min=0.5) for line in lines]
    up = inv[0] + (inv[0] - inv[2]) * (y - line_rows[0]) / (line_rows[0] - line_rows[2]).clamp(min=1)
    down = inv[1] + (inv[1] - inv[3]) * (line_rows[1] - y) / (line_rows[3] - line_rows[1]).clamp(min=1)
    up = torch.where(present[0] & present[2], 1.0 / up.clamp(min=1 / 150.0, max=2.0), fill)
    down = torch.where(present[1] & present[3], 1.0 / down.clamp(min=1 / 150.0, max=2.0), fill)
    candidates = torch.cat([fill, *lines, up, down], dim=1)
    log_fill = torch.log(fill.clamp(min=0.5))
    gap = (line_rows[1] - line_rows[0]).clamp(min=1)
    t = ((y - line_rows[0]) / gap).clamp(0, 1)
    diffs = []
    for size in (3, 7, 15):
        image = F.avg_pool2d(rgb.float(), size, 1, size // 2) / 255.0
        for row in (line_rows if size == 3 else line_rows[:2]):
            at_row = torch.gather(image, 2, row.clamp(0, height - 1).long().expand(-1, 3, -1, -1))
            diffs.append((image - at_row).abs().mean(1, keepdim=True))
    image = F.avg_pool2d(rgb.float(), 3, 1, 1) / 255.0
    grad = (image[:, :, 1:] - image[:, :, :-1]).abs().mean(1, keepdim=True)
    cumulative = torch.cat([torch.zeros_like(grad[:, :, :1]), grad.cumsum(2)], 2)  # sum of rows above y
    at = lambda row: torch.gather(cumulative, 2, row.clamp(0, height - 1).long())  # noqa: E731
    cost_up, cost_down = cumulative - at(line_rows[0]), at(line_rows[1]) - cumulative
    features = torch.cat([t, gap / 20.0, log_fill / 4.0, (torch.log(candidates[:, 1:].clamp(min=0.5)) - log_fill) * 5,
                          torch.cat(diffs, 1) * 5, cost_up, cost_down, cost_up - cost_down, image,
                          torch.cat([ok.float() for ok in present], 1)], dim=1)
    between = (joined[:, None] == 0) & present[0] & present[1]
    return candidates, features, between


class PixelChoice(torch.nn.Module):
    """Features (N x F x H x W) -> a blend of the candidates (N x 7 x H x W metres) -> N x 1 x H x W metres."""

    def __init__(self, n_features: int, hidden: int = 64):
        super().__init__()
        self.net = torch.nn.Sequential(torch.nn.Conv2d(n_features, hidden, 1), torch.nn.ReLU(),
                                       torch.nn.Conv2d(hidden, hidden, 1), torch.nn.ReLU(),
                                       torch.nn.Conv2d(hidden, N_CANDIDATES + 1, 1))
        torch.nn.init.zeros_(self.net[-1].weight)
        torch.nn.init.zeros_(self.net[-1].bias)
        with torch.no_grad():
            self.net[-1].bias[0] = 4.0  # the softmax starts on the fill (98 %)

    def forward(self, candidates: torch.Tensor, features: torch.Tensor) -> torch.Tensor:
        out = self.net(features)
        weights = torch.softmax(out[:, :N_CANDIDATES], dim=1)
        return (weights * candidates).sum(1, keepdim=True) * torch.exp(0.1 * out[:, -1:].clamp(-1, 1))


def training_pixels(raw_root: Path, levels: list[int], repeats: int = 2, seed: int = 0):
    """(features P x F, candidates P x 7, targets P metres) at the dropped lines' points of the raw drive's
    training frames (each frame thinned ``repeats`` times per level, a random phase)."""
    from torch.utils.data import default_collate
    from heldout_lines import lines_dataset
    dataset = lines_dataset(raw_root, "train")
    generator = torch.Generator().manual_seed(seed)
    xs, cs, ts = [], [], []
    for _ in range(repeats):
        for index in range(len(dataset)):
            batch = default_collate([dataset[index]])
            target = remove_sparse_outliers(batch["d"].float())
            for level in levels:
                thinned = thin_beams(batch, [level], 64, generator)
                candidates, features, _ = guidance(thinned["d"], batch["rgb"])
                mask = (thinned["d_hidden"] & (target > 0))[:, 0]
                xs.append(features.permute(0, 2, 3, 1)[mask])
                cs.append(candidates.permute(0, 2, 3, 1)[mask])
                ts.append(target[:, 0][mask])
    return torch.cat(xs), torch.cat(cs), torch.cat(ts)


def fit(features, candidates, targets, steps: int, seed: int = 0) -> PixelChoice:
    """Adam (lr 1e-3), 8192 pixels a step, L1 of the log depth."""
    torch.manual_seed(seed)
    model = PixelChoice(features.shape[1])
    optimiser = torch.optim.Adam(model.parameters(), 1e-3)
    for _ in range(steps):
        index = torch.randint(len(features), (8192,))
        pred = model(candidates[index][:, :, None, None], features[index][:, :, None, None])[:, 0, 0, 0]
        loss = (torch.log(pred.clamp(min=0.1)) - torch.log(targets[index])).abs().mean()
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
    return model


@torch.no_grad()
def score(model: PixelChoice, root: Path, split: str, spec: str | None) -> dict[str, tuple[float, float]]:
    """{"fill", "learned", "oracle"}: (RMSE mm, MAE mm) on the GT frames of ``root``'s ``split``."""
    from torch.utils.data import default_collate
    from dataloaders.kitti_loader import KittiDepth, LoaderConfig
    dataset = KittiDepth(root, split, LoaderConfig(modality="rgbd", sparsify=spec, hflip=False, jitter=0.0))
    sums = {name: np.zeros(3) for name in ("fill", "learned", "oracle")}
    for index in range(len(dataset)):
        batch = default_collate([dataset[index]])
        gt, mask = batch["gt"], batch["gt"] > 0
        candidates, features, between = guidance(batch["d"], batch["rgb"])
        preds = {"fill": candidates[:, :1],
                 "learned": torch.where(between, model(candidates, features), candidates[:, :1]),
                 "oracle": candidates.gather(1, (candidates - gt).abs().argmin(1, keepdim=True))}
        for name, pred in preds.items():
            error = (pred[mask] - gt[mask]) * 1000.0
            sums[name] += [float((error ** 2).sum()), float(error.abs().sum()), int(mask.sum())]
    return {name: (float(np.sqrt(s[0] / s[2])), s[1] / s[2]) for name, s in sums.items()}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--raw", type=Path, required=True, help="KITTI raw tree of a real drive (training)")
    parser.add_argument("--data-folder", type=Path, required=True, help="KITTI layout with semi-dense GT (scoring)")
    parser.add_argument("--train-levels", type=int, nargs="+", default=[16])
    parser.add_argument("--steps", type=int, default=3000)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args(argv)
    for flag, path in (("--raw", args.raw), ("--data-folder", args.data_folder)):
        if not path.is_dir():
            print(f"guided_choice_probe.py: {flag} {path} is not a folder", file=sys.stderr)
            return 2
    torch.set_num_threads(args.threads)
    start = time.time()
    model = fit(*training_pixels(args.raw, args.train_levels), steps=args.steps)
    print(f"trained on held-out lines of {args.raw} at {args.train_levels} lines in {time.time() - start:.0f} s")
    print("| split | input | fill | learned choice | oracle of the 7 candidates |")
    print("| --- | --- | ---: | ---: | ---: |")
    for split in ("val", "select"):
        for spec in ("beams:16", "beams:32", None):
            s = score(model, args.data_folder, split, spec)
            print(f"| {split} | {spec or 'as recorded'} | " + " | ".join(f"{r:.0f} / {m:.0f}" for r, m in s.values())
                  + " |", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
