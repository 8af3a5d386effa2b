"""Exponential moving average of the weights (written here: a few lines, and it must survive
deepcopy/state_dict round trips, which rules out wrappers built on weight_norm)."""
from __future__ import annotations

import copy

import torch


class EMA:
    def __init__(self, model: torch.nn.Module, decay: float):
        self.decay = decay
        self.model = copy.deepcopy(model).eval().requires_grad_(False)

    def decay_at(self, step: int) -> float:
        """The decay of update number ``step`` (0-based): min(decay, (1 + step) / (10 + step)).

        The warm-up (as in timm's and diffusers' EMA) matters for short runs: with a constant
        0.999, 0.999^1500 = 22% of the random initial weights would still be in the average
        after 1500 steps, and samples drawn with the EMA weights would be much worse than the
        trained model (measured in the ambiguity experiment, docs/ambiguity.md)."""
        return min(self.decay, (1.0 + step) / (10.0 + step))

    @torch.no_grad()
    def update(self, model: torch.nn.Module, step: int) -> None:
        """Fold in the weights after optimiser step number ``step`` (0-based; the checkpoint's
        step count, so a resumed run continues the same schedule)."""
        decay = self.decay_at(step)
        for ema_p, p in zip(self.model.parameters(), model.parameters()):
            ema_p.lerp_(p.detach(), 1.0 - decay)
        for ema_b, b in zip(self.model.buffers(), model.buffers()):
            ema_b.copy_(b)

    def state_dict(self) -> dict:
        return self.model.state_dict()

    def load_state_dict(self, state: dict) -> None:
        self.model.load_state_dict(state)
