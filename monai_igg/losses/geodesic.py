"""Geodesic loss: distance of a predicted velocity path to the EPDiff geodesic shot from its own v0."""

from __future__ import annotations

import torch
from monai.utils import LossReduction
from torch.nn.modules.loss import _Loss

from monai_igg.geodesic import (
    BAND_SHOOTING_METHODS,
    FLASH_MODEL_DERIVATIVE,
    SHOOTING_METHODS,
    FluidMetric,
    shoot,
    shoot_band,
)
from monai_igg.losses.registration import reduce_loss

__all__ = ["GeodesicLoss"]


class GeodesicLoss(_Loss):
    """``mse_weight * MSE + relative_weight * relL2`` between a predicted path and the EPDiff solution.

    The reference ``v_hat`` is shot from ``velocities[:, 0]`` (the decoded ``v0``) with the same
    number of steps ``T`` as the prediction, under ``torch.no_grad`` (a target: no gradient flows
    through the solver). Index t of the prediction is compared with step t of the solution for
    t = 1 .. T; t = 0 is excluded because ``v_hat_0 = v_0`` by construction, so v0 enters exactly
    once (the authors' code compared a path shifted by one step: v0 twice, the last step missing).

    Per pair: ``MSE = mean over (t, components, voxels) |v_t - v_hat_t|^2`` (voxels^2) and
    ``relL2 = mean over t of ||v_t - v_hat_t|| / ||v_hat_t||``.

    Band paths (complex ``(B, T+1, D, *modes)``, e.g. :meth:`NeurEPDiffAutoencoder.decode` ``(band=True)``)
    are compared on the band: by Parseval the same numbers as for their full-resolution fields, without
    making them. Their reference is shot on the band (FLASH, :func:`~monai_igg.geodesic.shoot_band`, with
    the central-difference symbols of the full-resolution integrators) and needs ``method="flash"``.

    Args:
        metric: :class:`FluidMetric` of the geodesic.
        method: shooting scheme of the reference, ``"euler"`` (the paper's), ``"rk4"``, ``"lagrangian"``, or
            ``"flash"`` (band paths only).
        mse_weight: weight of the MSE term (the paper's squared L2 distance, per voxel).
        relative_weight: weight of the relative L2 term (scale-free, so small and large
            deformations count alike); 0 by default because in joint training a scale-free
            penalty rewards shrinking the whole geodesic (its relative nonlinearity vanishes with
            ``|v0|``) more strongly than the image term can resist.
        eps: added to ``||v_hat_t||`` to avoid 0 / 0 for a zero path.
        reduction: ``"mean"`` | ``"sum"`` | ``"none"`` over the batch.

    Raises:
        ValueError: unknown ``method``, negative weights, a metric that is not a FluidMetric.
    """

    def __init__(
        self,
        metric: FluidMetric,
        method: str = "rk4",
        mse_weight: float = 1.0,
        relative_weight: float = 0.0,
        eps: float = 1e-6,
        reduction: LossReduction | str = LossReduction.MEAN,
    ) -> None:
        super().__init__(reduction=LossReduction(reduction).value)
        if not isinstance(metric, FluidMetric):
            raise ValueError(f"metric must be a FluidMetric, got {type(metric).__name__}.")
        if method not in SHOOTING_METHODS + BAND_SHOOTING_METHODS:
            raise ValueError(f"method must be one of {SHOOTING_METHODS + BAND_SHOOTING_METHODS}, got {method!r}.")
        if mse_weight < 0 or relative_weight < 0 or mse_weight + relative_weight == 0:
            raise ValueError(
                f"mse_weight and relative_weight must be >= 0 and not both 0, got {mse_weight}, {relative_weight}."
            )
        self.metric = metric
        self.method = method
        self.mse_weight = float(mse_weight)
        self.relative_weight = float(relative_weight)
        self.eps = float(eps)

    @staticmethod
    def _check_path(velocities: torch.Tensor, name: str) -> None:
        if not isinstance(velocities, torch.Tensor) or velocities.ndim not in (5, 6):
            shape = tuple(velocities.shape) if isinstance(velocities, torch.Tensor) else type(velocities).__name__
            raise ValueError(f"{name} must have shape (B, T+1, D, *S) with D = 2 or 3, got {shape}.")
        if velocities.shape[2] != velocities.ndim - 3 or velocities.shape[1] < 2:
            raise ValueError(
                f"{name} must have shape (B, T+1, D, *S) with D = len(S) and T >= 1, got {tuple(velocities.shape)}."
            )

    def reference(self, velocities: torch.Tensor, spatial_shape: tuple[int, ...] | None = None) -> torch.Tensor:
        """Numerical EPDiff geodesic from ``velocities[:, 0]`` with the same T, no gradient.

        Args:
            velocities: ``(B, T+1, D, *S)``, or a band path ``(B, T+1, D, *modes)`` (complex).
            spatial_shape: the grid ``S`` of a band path (its modes' frequencies); required for one.

        Returns:
            the same shape, ``[:, 0]`` equal to ``velocities[:, 0]``.

        Raises:
            ValueError: a band path without ``spatial_shape`` or with a method other than ``"flash"``, or a
                full-resolution path with ``"flash"`` (which needs the band its velocities live in).
        """
        self._check_path(velocities, "velocities")
        band = velocities.is_complex()
        if band != (self.method in BAND_SHOOTING_METHODS):
            raise ValueError(
                f"method {self.method!r} shoots {'full-resolution' if not band else 'band'} paths; got "
                f"{'a band' if band else 'a full-resolution'} path: use method='flash' for band paths (complex "
                "velocities) and another method for full-resolution ones."
            )
        if band and spatial_shape is None:
            raise ValueError("a band path (complex velocities) needs `spatial_shape`, the grid of its modes.")
        with torch.no_grad():
            v0, steps = velocities[:, 0].detach(), velocities.shape[1] - 1
            if band:
                return shoot_band(v0, self.metric, spatial_shape, num_steps=steps, derivative=FLASH_MODEL_DERIVATIVE)
            return shoot(v0, self.metric, num_steps=steps, method=self.method)

    def terms(
        self, velocities: torch.Tensor, reference: torch.Tensor | None = None,
        spatial_shape: tuple[int, ...] | None = None,
    ) -> dict[str, torch.Tensor]:
        """Per-pair terms (no reduction).

        Args:
            velocities: predicted path ``(B, T+1, D, *S)``, or a band path (complex ``(B, T+1, D, *modes)``).
            reference: optional precomputed numerical path of the same shape (e.g. to reuse one
                shooting for loss and metrics); shot from ``velocities[:, 0]`` if omitted.
            spatial_shape: the grid ``S`` of a band path without ``reference`` (see :meth:`reference`).

        Returns:
            dict of ``(B,)`` tensors ``"mse"``, ``"relative_l2"`` and ``"loss"`` (weighted sum), plus
            ``"reference"`` (the target path, detached).

        Raises:
            ValueError: wrong shapes, or ``reference`` of a different shape or kind (band / full resolution).
        """
        self._check_path(velocities, "velocities")
        if reference is None:
            reference = self.reference(velocities, spatial_shape)
        elif reference.shape != velocities.shape or reference.is_complex() != velocities.is_complex():
            raise ValueError(
                f"reference must have the shape and kind of velocities {tuple(velocities.shape)} "
                f"({velocities.dtype}), got {tuple(reference.shape)} ({reference.dtype})."
            )
        reference = reference.detach()
        diff = velocities[:, 1:] - reference[:, 1:]
        if diff.is_complex():
            # Parseval with series coefficients: mean over voxels of |v|^2 is the sum over modes of |c|^2
            sq = lambda x: (x.real.square() + x.imag.square()).flatten(3).sum(3)  # noqa: E731  (B, T, D)
            d2, r2 = sq(diff), sq(reference[:, 1:])
            mse = d2.mean(2).mean(1)
            rel = (d2.sum(2).sqrt() / (r2.sum(2).sqrt() + self.eps)).mean(1)  # eps on the RMS, not the norm
        else:
            mse = diff.square().flatten(2).mean(2).mean(1)
            rel = (diff.flatten(2).norm(dim=2) / (reference[:, 1:].flatten(2).norm(dim=2) + self.eps)).mean(1)
        return {
            "mse": mse,
            "relative_l2": rel,
            "loss": self.mse_weight * mse + self.relative_weight * rel,
            "reference": reference,
        }

    def forward(self, velocities: torch.Tensor, reference: torch.Tensor | None = None) -> torch.Tensor:
        """
        Args:
            velocities: predicted path ``(B, T+1, D, *S)``.
            reference: optional numerical path (see :meth:`terms`).

        Returns:
            scalar for ``reduction`` mean/sum, ``(B,)`` for ``"none"``.
        """
        return reduce_loss(self.terms(velocities, reference)["loss"], self.reduction)
