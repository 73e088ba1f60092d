"""Registration loss of LDDMM by geodesic shooting (image match + metric energy of ``v0``)."""

from __future__ import annotations

import torch
from monai.utils import LossReduction
from torch.nn.modules.loss import _Loss as _TorchLoss

from monai_igg.geodesic import FluidMetric, band_energy

__all__ = ["RegistrationLoss", "reduce_loss"]


def reduce_loss(per_sample: torch.Tensor, reduction: LossReduction | str) -> torch.Tensor:
    """Apply a MONAI ``LossReduction`` (``"mean"``, ``"sum"``, ``"none"``) to a ``(B,)`` tensor."""
    reduction = LossReduction(reduction).value
    if reduction == LossReduction.MEAN.value:
        return per_sample.mean()
    if reduction == LossReduction.SUM.value:
        return per_sample.sum()
    return per_sample


class RegistrationLoss(_TorchLoss):
    """``||s o phi_1^-1 - f||^2 / sigma^2 + energy_weight * (L v0, v0)`` per pair (paper Eq. 4, first line).

    The image term is the sum of squared differences over voxels and channels and the energy
    is the metric energy summed over voxels and components (``FluidMetric.energy``); with
    ``normalize=True`` (default) *both* are divided by the number of voxels. That keeps the
    balance of the LDDMM functional, hence its minimiser, exactly as in the un-normalised form
    while making the loss value independent of the image size (so that loss weights and learning
    rates carry over between 64^2, 128^2 and 3D).

    Args:
        metric: the :class:`FluidMetric` defining ``L``.
        sigma: image noise level (intensity units), ``lambda = 1 / sigma^2`` in the paper's notation.
        energy_weight: weight of ``(L v0, v0)``; the paper's 1/2 by default.
        normalize: divide both terms by the number of voxels.
        reduction: ``"mean"`` | ``"sum"`` | ``"none"`` over the batch.

    Raises:
        ValueError: ``sigma <= 0``, ``energy_weight < 0`` or a metric that is not a FluidMetric.
    """

    def __init__(
        self,
        metric: FluidMetric,
        sigma: float = 0.05,
        energy_weight: float = 0.5,
        normalize: bool = True,
        reduction: LossReduction | str = LossReduction.MEAN,
    ) -> None:
        super().__init__(reduction=LossReduction(reduction).value)
        if not isinstance(metric, FluidMetric):
            raise ValueError(f"metric must be a FluidMetric, got {type(metric).__name__}.")
        if not sigma > 0:
            raise ValueError(f"sigma must be > 0, got {sigma}.")
        if energy_weight < 0:
            raise ValueError(f"energy_weight must be >= 0, got {energy_weight}.")
        self.metric = metric
        self.sigma = float(sigma)
        self.energy_weight = float(energy_weight)
        self.normalize = normalize

    def terms(self, warped: torch.Tensor, target: torch.Tensor, v0: torch.Tensor) -> dict[str, torch.Tensor]:
        """Per-pair terms (no reduction).

        Args:
            warped: deformed source ``s o phi_1^-1``, ``(B, C, *S)``.
            target: target image ``f``, ``(B, C, *S)``.
            v0: initial velocity ``(B, D, *S)`` on the same grid, or its band coefficients (complex
                ``(B, D, *modes)``, :func:`~monai_igg.geodesic.to_band`), whose energy is taken on the band.

        Returns:
            dict of ``(B,)`` tensors: ``"similarity"`` (``||.||^2 / sigma^2``), ``"energy"``
            (``energy_weight * (L v0, v0)``) and ``"loss"`` (their sum).

        Raises:
            ValueError: mismatched shapes of ``warped`` / ``target`` / ``v0``.
        """
        if warped.shape != target.shape:
            raise ValueError(
                f"warped and target must have the same shape, got {tuple(warped.shape)} and "
                f"{tuple(target.shape)}."
            )
        if warped.ndim not in (4, 5):
            raise ValueError(f"warped must be (B, C, *S) with 2 or 3 spatial dims, got {tuple(warped.shape)}.")
        spatial = tuple(warped.shape[2:])
        expected = (warped.shape[0], len(spatial), *spatial)
        if v0.is_complex():  # band velocity: Parseval, no full-resolution field
            if v0.shape[:2] != expected[:2] or v0.ndim != len(expected) or any(
                    m > n for m, n in zip(v0.shape[2:], spatial)):
                raise ValueError(
                    f"band v0 must have shape (B, D, *modes) = ({expected[0]}, {expected[1]}, ...) with modes <= "
                    f"{spatial} to match warped {tuple(warped.shape)}, got {tuple(v0.shape)}."
                )
        elif tuple(v0.shape) != expected:
            raise ValueError(
                f"v0 must have shape {expected} to match warped {tuple(warped.shape)}, got {tuple(v0.shape)}."
            )
        scale = float(torch.Size(spatial).numel()) if self.normalize else 1.0
        similarity = (warped - target).square().flatten(1).sum(1) / (self.sigma**2 * scale)
        e0 = band_energy(v0, self.metric, spatial) if v0.is_complex() else self.metric.energy(v0)
        energy = self.energy_weight * e0 / scale
        return {"similarity": similarity, "energy": energy, "loss": similarity + energy}

    def forward(self, warped: torch.Tensor, target: torch.Tensor, v0: torch.Tensor) -> torch.Tensor:
        """
        Args:
            warped: ``(B, C, *S)`` deformed source at t = 1.
            target: ``(B, C, *S)``.
            v0: ``(B, D, *S)``.

        Returns:
            scalar for ``reduction`` mean/sum, ``(B,)`` for ``"none"``.
        """
        return reduce_loss(self.terms(warped, target, v0)["loss"], self.reduction)
