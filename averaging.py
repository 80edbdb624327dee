"""Exponential moving average (EMA) of a network's weights, for validation, checkpoints and the final model.

Self-supervised runs on the small CPU budgets swing 2-5 % in validation RMSE from one epoch to the next
(the photometric gradient of a batch is noisy); an average of the recent weights scores the trend, not
the last batch's step. The averaged network is what ``validate``, ``best.pth`` / ``last.pth``'s
"model" and everything loading them (``--evaluate``, ``--predict``, ``--init-from``) see; the trained
weights travel beside them in the checkpoint (key "train_model") so that ``--resume`` continues training
the network the optimiser knows.

Update after optimiser step t (1-based): ``avg = d_t * avg + (1 - d_t) * weights`` with
``d_t = min(decay, (1 + t) / (10 + t))`` (the warm-up keeps the first steps from being dominated by the
initial weights; it stays below 0.99 until t = 890, so short runs average about their last t / 9 steps
whatever ``decay`` is). Buffers (BatchNorm running statistics, step counts) are copied, not averaged.
"""

from __future__ import annotations

import copy
from typing import Any, Mapping

import torch


class WeightAverage:
    """An EMA copy of ``net`` (same class, same device, always in eval mode)."""

    def __init__(self, net: torch.nn.Module, decay: float):
        if not 0.0 < decay < 1.0:
            raise ValueError(f"--ema-decay must be in (0, 1) (0 = off), got {decay}")
        self.decay = float(decay)
        self.net = copy.deepcopy(net).eval()
        for param in self.net.parameters():
            param.requires_grad_(False)
        self.n_updates = 0

    def decay_at(self, n_updates: int) -> float:
        """The decay used for update number ``n_updates`` (1-based), with its warm-up."""
        return min(self.decay, (1.0 + n_updates) / (10.0 + n_updates))

    @torch.no_grad()
    def update(self, net: torch.nn.Module) -> None:
        """Fold the weights of ``net`` (just stepped) into the average."""
        self.n_updates += 1
        decay = self.decay_at(self.n_updates)
        for mine, theirs in zip(self.net.parameters(), net.parameters()):
            mine.lerp_(theirs.detach(), 1.0 - decay)
        for mine, theirs in zip(self.net.buffers(), net.buffers()):
            mine.copy_(theirs)

    def state_dict(self) -> dict[str, Any]:
        return {"decay": self.decay, "n_updates": self.n_updates}

    def load(self, weights: Mapping[str, torch.Tensor], state: Mapping[str, Any] | None) -> None:
        """Restore the averaged weights and the update count (a resumed run)."""
        self.net.load_state_dict(weights)
        self.n_updates = int((state or {}).get("n_updates", 0))
