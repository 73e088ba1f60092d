"""Semi-amortised encoding: the encoder's ``z0`` of a pair, refined by a few gradient steps on the pair itself.

An amortised encoder fits all pairs with one network and undershoots the large ones: the shipped 3D model's
``ae(source, target)`` expands the ventricles of a 6.8-year AD pair by 2.25 where the follow-up has 2.55 (LDDMM
on the same pair, :func:`~monai_igg.geodesic.register`, gets 2.56). Stage 2 learns the distribution of these
latents, so every sampled future inherits the shortfall. Ten L-BFGS iterations on ``z0`` of the stage-1
registration loss along the latent path (propagate, decode, flow) bring the pair to 2.50, at the cost of about
twelve decoder and flow passes per training pair, once, before stage 2 (the latent cache keeps them). This is the
semi-amortised inference of Kim et al. (ICML 2018) applied to a registration autoencoder; nothing changes at
sampling time.

Why L-BFGS and not Adam: Adam's first steps move every element by about its step size, whatever its gradient.
Ten Adam steps of 0.05 fitted the pairs as well, but moved the latents by 77 % of their norm, most of it in
channels the decoder hardly reads (the variance across pairs grew by 60 %), and the stage-2 model trained on them
sampled a 5-year AD ratio of 1.16 after 50 epochs. L-BFGS moves along the gradients: the velocity channels by
14 % and the others by 1 %.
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
    """L-BFGS on each pair's ``z0`` of ``||s o phi_1^-1 - f||^2 / sigma^2 + energy_weight (L v0, v0)``, with
    ``phi_1`` from the autoencoder's latent path ``decode(propagate(z0))`` (what the sampler decodes).

    Each pair is refined on its own (L-BFGS's line search and curvature pairs would otherwise couple the pairs of
    a batch), so a latent does not depend on its batch. The autoencoder's weights are not changed.

    Args:
        iterations: L-BFGS iterations per pair (``torch.optim.LBFGS`` ``max_iter``, strong-Wolfe line search; 0:
            the encoder's ``z0`` as it is).
        history_size: L-BFGS curvature pairs.
        sigma: image noise level of the loss (use the stage-1 training's).
        energy_weight: weight of the metric energy of ``v0`` (use the stage-1 training's).

    Raises:
        ValueError: a negative or non-integer ``iterations`` or ``history_size < 1``, ``sigma <= 0`` or
            ``energy_weight < 0``.

    Example::

        refine = LatentRefinement(iterations=10, sigma=0.01)
        z0 = refine(autoencoder, source, target)          # (B, C, *s), from autoencoder.encode
    """

    iterations: int = 10
    history_size: int = 10
    sigma: float = 0.05
    energy_weight: float = 0.5

    def __post_init__(self) -> None:
        for name in ("iterations", "history_size"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < (0 if name == "iterations" else 1):
                raise ValueError(f"{name} must be an integer >= {0 if name == 'iterations' else 1}, got {value!r}.")
        if not self.sigma > 0:
            raise ValueError(f"sigma must be > 0, got {self.sigma!r}.")
        if not self.energy_weight >= 0:
            raise ValueError(f"energy_weight must be >= 0, got {self.energy_weight!r}.")

    def config(self) -> dict[str, Any]:
        """The settings as a plain dict (they key the latent cache)."""
        return {k: (int(v) if isinstance(v, int) else float(v)) for k, v in asdict(self).items()}

    def fingerprint(self, autoencoder_fingerprint: str) -> str:
        """The cache key of latents made by ``autoencoder_fingerprint``'s model with this refinement."""
        text = autoencoder_fingerprint + json.dumps(self.config(), sort_keys=True)
        return hashlib.sha1(text.encode()).hexdigest()

    def loss(self, autoencoder: nn.Module, source: torch.Tensor, target: torch.Tensor,
             z0: torch.Tensor) -> torch.Tensor:
        """Per-pair loss ``(B,)``, summed over voxels, of ``z0`` ``(B, C, *s)`` for ``source`` / ``target``
        ``(B, C_img, *S)``."""
        v = autoencoder.decode(autoencoder.propagate(z0))
        warped = autoencoder.flow(source, v, final_only=True)["warped"][:, 0]
        # summed over voxels (the same minimiser as the per-voxel mean): L-BFGS's stopping test is on the size
        # of the gradient, which the mean would make depend on the image size
        fn = RegistrationLoss(autoencoder.metric, sigma=self.sigma, energy_weight=self.energy_weight,
                              normalize=False, reduction="none")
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
                return torch.cat([self._refine_one(autoencoder, source[i:i + 1], target[i:i + 1], start[i:i + 1])
                                  for i in range(start.shape[0])])
        finally:
            for p in frozen:
                p.requires_grad_(True)

    def _refine_one(self, autoencoder: nn.Module, source: torch.Tensor, target: torch.Tensor,
                    start: torch.Tensor) -> torch.Tensor:
        z = start.detach().clone().requires_grad_(True)
        opt = torch.optim.LBFGS([z], lr=1.0, max_iter=self.iterations, history_size=self.history_size,
                                line_search_fn="strong_wolfe")

        def closure() -> torch.Tensor:
            opt.zero_grad(set_to_none=True)
            loss = self.loss(autoencoder, source, target, z).sum()
            loss.backward()
            return loss

        opt.step(closure)
        return z.detach()
