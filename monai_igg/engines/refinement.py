"""Semi-amortised encoding: the encoder's ``z0`` of a pair, refined by a few gradient steps on the pair itself.

An amortised encoder fits all pairs with one network and undershoots the large ones: the shipped 3D model's
``ae(source, target)`` expands the ventricles of a 6.8-year AD pair by 2.25 where the follow-up has 2.55 (LDDMM
on the same pair, :func:`~monai_igg.geodesic.register`, gets 2.56). Stage 2 learns the distribution of these
latents, so every sampled future inherits the shortfall. Ten Adam steps on ``z0`` of the stage-1 registration
loss along the latent path (propagate, decode, flow) bring the pair to 2.51, at the cost of ten decoder and
flow passes per training pair, once, before stage 2 (the latent cache keeps them). This is the semi-amortised
inference of Kim et al. (ICML 2018) applied to a registration autoencoder; nothing changes at sampling time.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass
from typing import Any

import torch
from torch import nn

from monai_igg.losses.registration import RegistrationLoss

__all__ = ["LatentRefinement"]


@dataclass(frozen=True)
class LatentRefinement:
    """A few Adam steps on each pair's ``z0`` of ``||s o phi_1^-1 - f||^2 / sigma^2 + energy_weight (L v0, v0)``,
    with ``phi_1`` from the autoencoder's latent path ``decode(propagate(z0))`` (what the sampler decodes).

    The loss is summed over the batch, so each pair's steps do not depend on the other pairs of its batch (Adam
    scales every element on its own). The autoencoder's weights are not changed.

    Args:
        iterations: Adam steps per pair (0: the encoder's ``z0`` as it is).
        lr: Adam step size, in latent units (each element moves by about ``lr`` per step at most).
        sigma: image noise level of the loss (use the stage-1 training's).
        energy_weight: weight of the metric energy of ``v0`` (use the stage-1 training's).

    Raises:
        ValueError: a negative or non-integer ``iterations``, ``lr <= 0``, ``sigma <= 0`` or ``energy_weight < 0``.

    Example::

        refine = LatentRefinement(iterations=10, lr=0.05, sigma=0.01)
        z0 = refine(autoencoder, source, target)          # (B, C, *s), from autoencoder.encode
    """

    iterations: int = 10
    lr: float = 0.05
    sigma: float = 0.05
    energy_weight: float = 0.5

    def __post_init__(self) -> None:
        if isinstance(self.iterations, bool) or not isinstance(self.iterations, int) or self.iterations < 0:
            raise ValueError(f"iterations must be an integer >= 0, got {self.iterations!r}.")
        if not self.lr > 0:
            raise ValueError(f"lr must be > 0, got {self.lr!r}.")
        if not self.sigma > 0:
            raise ValueError(f"sigma must be > 0, got {self.sigma!r}.")
        if not self.energy_weight >= 0:
            raise ValueError(f"energy_weight must be >= 0, got {self.energy_weight!r}.")

    def config(self) -> dict[str, Any]:
        """The settings as a plain dict (they key the latent cache)."""
        return {k: (float(v) if k != "iterations" else int(v)) for k, v in asdict(self).items()}

    def fingerprint(self, autoencoder_fingerprint: str) -> str:
        """The cache key of latents made by ``autoencoder_fingerprint``'s model with this refinement."""
        text = autoencoder_fingerprint + json.dumps(self.config(), sort_keys=True)
        return hashlib.sha1(text.encode()).hexdigest()

    def loss(self, autoencoder: nn.Module, source: torch.Tensor, target: torch.Tensor,
             z0: torch.Tensor) -> torch.Tensor:
        """Per-pair loss ``(B,)`` of ``z0`` ``(B, C, *s)`` for ``source`` / ``target`` ``(B, C_img, *S)``."""
        v = autoencoder.decode(autoencoder.propagate(z0))
        warped = autoencoder.flow(source, v, final_only=True)["warped"][:, 0]
        fn = RegistrationLoss(autoencoder.metric, sigma=self.sigma, energy_weight=self.energy_weight,
                              reduction="none")
        return fn(warped, target, v[:, 0])

    def __call__(self, autoencoder: nn.Module, source: torch.Tensor, target: torch.Tensor,
                 z0: torch.Tensor | None = None) -> torch.Tensor:
        """Refined ``z0`` of the pairs.

        Args:
            autoencoder: a :class:`~monai_igg.networks.NeurEPDiffAutoencoder` (its weights are left as they are).
            source, target: ``(B, C_img, *S)``.
            z0: the start ``(B, C, *s)`` (default ``autoencoder.encode(source, target)``).

        Returns:
            ``(B, C, *s)``, detached.
        """
        with torch.no_grad():
            start = autoencoder.encode(source, target) if z0 is None else z0
        if self.iterations == 0:
            return start.detach()
        frozen = [p for p in autoencoder.parameters() if p.requires_grad]
        for p in frozen:
            p.requires_grad_(False)
        try:
            with torch.enable_grad():
                z = start.detach().clone().requires_grad_(True)
                opt = torch.optim.Adam([z], lr=self.lr)
                for _ in range(self.iterations):
                    opt.zero_grad(set_to_none=True)
                    self.loss(autoencoder, source, target, z).sum().backward()
                    opt.step()
        finally:
            for p in frozen:
                p.requires_grad_(True)
        return z.detach()
