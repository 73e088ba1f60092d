"""The combined stage-1 (NeurEPDiff) objective of IGG, paper Eq. 4.

``lambda ||s o phi_1^-1 - f||^2 + 1/2 (L v0, v0) + eta ||D(G(z0)) - v_hat||^2 + Reg``

``lambda = 1 / sigma^2``; ``Reg`` is the weight decay of the optimiser (Adam, 1e-4 in the
paper), so it does not appear here. Which terms are active depends on the training stage:

- ``"autoencoder"``: similarity + energy (the engine deforms with the *numerical* geodesic shot
  from the decoded ``v0``, differentiably, so encoder and decoder learn amortised LDDMM);
- ``"propagator"``: ``eta`` * geodesic term only (encoder and decoder frozen);
- ``"joint"``: all three. The image term deforms with the EPDiff flow of the decoded ``v0`` when
  the network output carries it (``path="both"``, the paper's form: ``phi_1(theta_v)`` depends on
  encoder and decoder only, so the propagator is shaped by the geodesic term alone), otherwise
  with the learned latent path.
"""

from __future__ import annotations

from collections.abc import Mapping

import torch
from monai.utils import LossReduction
from torch.nn.modules.loss import _Loss

from monai_igg.geodesic import FluidMetric
from monai_igg.losses.geodesic import GeodesicLoss
from monai_igg.losses.registration import RegistrationLoss, reduce_loss

__all__ = ["Stage1Loss", "STAGES"]

#: training stages of the NeurEPDiff schedule, in the paper's order
STAGES = ("autoencoder", "propagator", "joint")

_ACTIVE = {
    "autoencoder": ("similarity", "energy"),
    "propagator": ("geodesic",),
    "joint": ("similarity", "energy", "geodesic"),
}


class Stage1Loss(_Loss):
    """Stage-dependent sum of :class:`RegistrationLoss` and ``eta`` * :class:`GeodesicLoss`.

    Args:
        metric: :class:`FluidMetric` of the geodesics.
        sigma: image noise level, ``lambda = 1 / sigma^2``.
        energy_weight: weight of ``(L v0, v0)`` (paper: 1/2).
        eta: weight of the geodesic term (per-voxel MSE in voxels^2, small numbers): 100 balanced
            registration and geodesic accuracy on the 64^2 brain benchmark; 1e4 let the geodesic term
            override registration there.
        geodesic_method: shooting scheme of the EPDiff reference (``"euler"`` | ``"rk4"`` | ``"lagrangian"``, or
            ``"flash"`` for band paths: :meth:`NeurEPDiffAutoencoder.forward` ``(band=True)``).
        mse_weight, relative_weight: weights inside the geodesic term (see :class:`GeodesicLoss`).
        normalize: per-voxel normalisation of the registration terms (see :class:`RegistrationLoss`).
        reduction: ``"mean"`` | ``"sum"`` | ``"none"`` over the batch.

    Raises:
        ValueError: ``eta < 0`` or invalid arguments of the component losses.
    """

    def __init__(
        self,
        metric: FluidMetric,
        sigma: float = 0.05,
        energy_weight: float = 0.5,
        eta: float = 100.0,
        geodesic_method: str = "rk4",
        mse_weight: float = 1.0,
        relative_weight: float = 0.0,
        normalize: bool = True,
        reduction: LossReduction | str = LossReduction.MEAN,
    ) -> None:
        super().__init__(reduction=LossReduction(reduction).value)
        if eta < 0:
            raise ValueError(f"eta must be >= 0, got {eta}.")
        self.eta = float(eta)
        self.registration = RegistrationLoss(
            metric, sigma=sigma, energy_weight=energy_weight, normalize=normalize, reduction="none"
        )
        self.geodesic = GeodesicLoss(
            metric, method=geodesic_method, mse_weight=mse_weight, relative_weight=relative_weight, reduction="none"
        )

    def terms(
        self,
        output: Mapping[str, torch.Tensor],
        target: torch.Tensor,
        stage: str = "joint",
        reference: torch.Tensor | None = None,
    ) -> dict[str, torch.Tensor]:
        """Per-pair weighted terms of the active stage.

        Args:
            output: dict as returned by :meth:`NeurEPDiffAutoencoder.forward`: ``"velocities"``
                ``(B, T+1, D, *S)`` or a band path (complex ``(B, T+1, D, *modes)``, ``band=True``); ``[:, 0]``
                is the decoded ``v0`` of the energy term, the whole is the learned path of the geodesic term;
                and, for stages with an image term, ``"warped"`` or ``"numerical_warped"`` ``(B, T+1, C, *S)``.
                When ``"numerical_warped"`` is present (``path="both"``) the image term uses it: the paper's
                ``phi_1(theta_v)`` is the EPDiff flow of the decoded ``v0``, which depends on encoder and decoder
                only.
                ``"numerical_velocities"``, if present, is the geodesic target (detached).
            target: target images ``(B, C, *S)``.
            stage: ``"autoencoder"``, ``"propagator"`` or ``"joint"``.
            reference: optional precomputed EPDiff path for the geodesic term (overrides
                ``output["numerical_velocities"]``).

        Returns:
            dict of ``(B,)`` tensors: the active ones of ``"similarity"``, ``"energy"``,
            ``"geodesic"`` (already multiplied by ``eta``), and ``"loss"`` (their sum); when the
            geodesic term is active also ``"reference"`` (the numerical path, detached).

        Raises:
            ValueError: unknown ``stage`` or missing keys in ``output``.
        """
        if stage not in _ACTIVE:
            raise ValueError(f"stage must be one of {STAGES}, got {stage!r}.")
        active = _ACTIVE[stage]
        if "velocities" not in output:
            raise ValueError(f"output needs a 'velocities' entry, got keys {sorted(output)}.")
        velocities = output["velocities"]
        out: dict[str, torch.Tensor] = {}
        if "similarity" in active:
            warped = output.get("numerical_warped", output.get("warped"))
            if warped is None:
                raise ValueError(
                    f"stage {stage!r} needs output['warped'] or output['numerical_warped'], got keys {sorted(output)}."
                )
            reg = self.registration.terms(warped[:, -1], target, velocities[:, 0])
            out["similarity"], out["energy"] = reg["similarity"], reg["energy"]
        if "geodesic" in active:
            if reference is None:
                reference = output.get("numerical_velocities")
            geo = self.geodesic.terms(velocities, reference, spatial_shape=tuple(target.shape[2:]))
            out["geodesic"] = self.eta * geo["loss"]
            out["reference"] = geo["reference"]
        out["loss"] = sum(out[k] for k in active)
        return out

    def forward(
        self,
        output: Mapping[str, torch.Tensor],
        target: torch.Tensor,
        stage: str = "joint",
        reference: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Reduced objective; arguments as for :meth:`terms`."""
        return reduce_loss(self.terms(output, target, stage, reference)["loss"], self.reduction)
