"""Exponential moving average of a network's weights (the weights IGG samples with)."""

from __future__ import annotations

import copy
from typing import Any

import torch
from torch import nn

__all__ = ["ExponentialMovingAverage"]


class ExponentialMovingAverage(nn.Module):
    """A frozen copy of ``model`` whose parameters track ``p_ema <- d p_ema + (1 - d) p``.

    Buffers (e.g. the latent normalisation of :class:`LatentGeodesicDiffusion`) are copied, not
    averaged. With ``warmup=True`` the decay used at update ``n`` is ``min(decay, (1 + n) / (10 + n))``
    so the average is not dominated by the random initialisation in short runs.

    Args:
        model: the network being trained.
        decay: target decay ``d`` in [0, 1).
        warmup: use the warm-up decay above.
        update_every: average only every this many calls of :meth:`update`.

    Raises:
        ValueError: ``decay`` outside [0, 1) or ``update_every`` < 1.
    """

    def __init__(self, model: nn.Module, decay: float = 0.999, warmup: bool = True, update_every: int = 1):
        super().__init__()
        if not 0.0 <= decay < 1.0:
            raise ValueError(f"decay must be in [0, 1), got {decay}.")
        if update_every < 1:
            raise ValueError(f"update_every must be >= 1, got {update_every}.")
        self.decay = float(decay)
        self.warmup = bool(warmup)
        self.update_every = int(update_every)
        self.module = copy.deepcopy(model).eval()
        self.module.requires_grad_(False)
        self.register_buffer("num_updates", torch.zeros((), dtype=torch.long))
        self.register_buffer("num_calls", torch.zeros((), dtype=torch.long))

    def current_decay(self) -> float:
        n = int(self.num_updates)
        return min(self.decay, (1.0 + n) / (10.0 + n)) if self.warmup else self.decay

    @torch.no_grad()
    def update(self, model: nn.Module) -> None:
        """Move the average towards ``model``'s current weights.

        Raises:
            ValueError: ``model`` does not have the parameters of the averaged copy.
        """
        self.num_calls += 1
        if int(self.num_calls) % self.update_every != 0:
            return
        d = self.current_decay()
        src = dict(model.named_parameters())
        for name, p in self.module.named_parameters():
            if name not in src or src[name].shape != p.shape:
                raise ValueError(f"model has no parameter {name!r} of shape {tuple(p.shape)}.")
            p.lerp_(src[name].detach().to(p), 1.0 - d)
        src_buf = dict(model.named_buffers())
        for name, b in self.module.named_buffers():
            if name in src_buf:
                b.copy_(src_buf[name])
        self.num_updates += 1

    @torch.no_grad()
    def copy_to(self, model: nn.Module) -> None:
        """Load the averaged weights into ``model``."""
        model.load_state_dict(self.module.state_dict())

    def train(self, mode: bool = True) -> ExponentialMovingAverage:
        # the averaged copy always stays in eval mode (no conditioning dropout, no dropout layers)
        super().train(mode)
        self.module.eval()
        return self

    def forward(self, *args: Any, **kwargs: Any) -> Any:
        return self.module(*args, **kwargs)
