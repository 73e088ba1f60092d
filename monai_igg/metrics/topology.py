"""Topology metrics of deformations: Jacobian determinant minimum and folding fraction.

A diffeomorphism has ``det D phi > 0`` everywhere; voxels with ``det <= 0`` are folded (the map
is locally not invertible there). Determinants use the periodic central differences of
:func:`monai_igg.geodesic.jacobian_determinant`, consistent with the rest of the package.
Functions accept a single displacement ``(B, D, *S)`` or a sequence ``(B, T+1, D, *S)``.

A non-finite determinant is refused (``ValueError``), never scored: ``NaN <= 0`` is False, so a NaN
displacement would otherwise count as unfolded everywhere, and its minimum would be a NaN figure.
"""

from __future__ import annotations

import torch
from monai.metrics import CumulativeIterationMetric
from monai.metrics.utils import do_metric_reduction
from monai.utils import MetricReduction

from monai_igg.geodesic import jacobian_determinant

__all__ = ["detjac", "detjac_min", "folding_fraction", "TopologyMetric", "TOPOLOGY_METRICS"]

TOPOLOGY_METRICS = ("folding_fraction", "detjac_min")


def _is_sequence(ddf: torch.Tensor, sequence: bool | None) -> bool:
    """Resolve the layout: ``(B, D, *S)`` (False) or ``(B, T+1, D, *S)`` (True)."""
    if not isinstance(ddf, torch.Tensor) or ddf.ndim not in (4, 5, 6):
        shape = tuple(ddf.shape) if isinstance(ddf, torch.Tensor) else type(ddf).__name__
        raise ValueError(f"ddf must have shape (B, D, *S) or (B, T+1, D, *S), got {shape}.")
    as_field = ddf.ndim in (4, 5) and ddf.shape[1] == ddf.ndim - 2
    as_sequence = ddf.ndim in (5, 6) and ddf.shape[2] == ddf.ndim - 3
    if sequence is None:
        if as_field and as_sequence:
            raise ValueError(
                f"ddf of shape {tuple(ddf.shape)} is ambiguous (a 3D field or a 2D sequence): pass sequence=."
            )
        sequence = as_sequence
    if (sequence and not as_sequence) or (not sequence and not as_field):
        layout = "(B, T+1, D, *S)" if sequence else "(B, D, *S)"
        raise ValueError(f"ddf must have shape {layout} with D = len(S), got {tuple(ddf.shape)}.")
    return bool(sequence)


def _check_finite_det(det: torch.Tensor, ddf: torch.Tensor) -> torch.Tensor:
    """Return ``det`` if it is finite, else raise naming the cause (non-finite ``ddf`` or an overflow).

    The determinant is checked, not ``ddf``: it is the smaller tensor (one value per voxel, not ``D``), and it
    also catches a finite ``ddf`` so large that the products overflow. Only the error path looks at ``ddf``.
    """
    if bool(torch.isfinite(det).all()):
        return det
    bad = int((~torch.isfinite(ddf)).sum())
    if bad:
        raise ValueError(
            f"ddf must be finite, got {bad} NaN or Inf values of {ddf.numel()}, shape {tuple(ddf.shape)}: the "
            "Jacobian determinant of a non-finite displacement is neither folded nor unfolded."
        )
    raise ValueError(
        f"the Jacobian determinant of ddf overflows {ddf.dtype} (max |ddf| = {float(ddf.abs().max()):.3g} "
        f"voxels), shape {tuple(ddf.shape)}: pass the displacement in voxels, or in float64."
    )


def detjac(ddf: torch.Tensor, sequence: bool | None = None) -> torch.Tensor:
    """Jacobian determinant of ``id + ddf`` for a field or a sequence of fields.

    Args:
        ddf: displacement ``(B, D, *S)`` or ``(B, T+1, D, *S)`` in voxels.
        sequence: force the layout (needed only when a shape fits both, e.g. ``(B, 3, 2, H, W)``).

    Returns:
        ``(B, 1, *S)`` or ``(B, T+1, *S)``, finite.

    Raises:
        ValueError: if ``ddf`` is neither layout (``D`` must equal the number of spatial axes), holds NaN or
            Inf, or is so large that its determinant overflows.
    """
    if not _is_sequence(ddf, sequence):
        return _check_finite_det(jacobian_determinant(ddf), ddf)
    b, t = ddf.shape[:2]
    det = jacobian_determinant(ddf.reshape(b * t, *ddf.shape[2:])).reshape(b, t, *ddf.shape[3:])
    return _check_finite_det(det, ddf)


def detjac_min(ddf: torch.Tensor, sequence: bool | None = None) -> torch.Tensor:
    """Minimum Jacobian determinant per map.

    Args:
        ddf: ``(B, D, *S)`` or ``(B, T+1, D, *S)``.
        sequence: see :func:`detjac`.

    Returns:
        ``(B, 1)`` or ``(B, T+1)``; values <= 0 mean folding.

    Raises:
        ValueError: as :func:`detjac` (a bad layout, NaN or Inf in ``ddf``).
    """
    return detjac(ddf, sequence).flatten(2).amin(-1)


def folding_fraction(ddf: torch.Tensor, threshold: float = 0.0, sequence: bool | None = None) -> torch.Tensor:
    """Fraction of voxels with ``det(I + D ddf) <= threshold``.

    Args:
        ddf: ``(B, D, *S)`` or ``(B, T+1, D, *S)``.
        threshold: determinant at or below which a voxel counts as folded (0 by definition).
        sequence: see :func:`detjac`.

    Returns:
        ``(B, 1)`` or ``(B, T+1)`` in [0, 1].

    Raises:
        ValueError: as :func:`detjac` (a bad layout, NaN or Inf in ``ddf``), or a NaN ``threshold``.
    """
    if threshold != threshold:  # NaN: every comparison is False, so nothing would count as folded
        raise ValueError(f"threshold must be a number, got {threshold!r}.")
    return (detjac(ddf, sequence).flatten(2) <= threshold).to(ddf.dtype).mean(-1)


class TopologyMetric(CumulativeIterationMetric):
    """Cumulative folding fraction or DetJac minimum of predicted deformations.

    ``metric(y_pred)`` with ``y_pred`` a displacement ``(B, D, *S)`` or a sequence
    ``(B, T+1, D, *S)`` (``y`` is ignored); values ``(B, 1)`` / ``(B, T+1)`` are buffered.

    Args:
        kind: ``"folding_fraction"`` or ``"detjac_min"``.
        sequence: layout of ``y_pred`` (see :func:`detjac`); inferred when ``None``.
        reduction: MONAI ``MetricReduction`` for :meth:`aggregate` (``"mean"`` default; use
            ``"mean_batch"`` for per-step values). For ``"detjac_min"`` the worst case over a
            data set is ``aggregate("none").min()``.
        get_not_nans: also return the count of non-NaN values.

    Raises:
        ValueError: unknown ``kind``; when called, a ``y_pred`` that :func:`detjac` refuses (bad layout,
            NaN or Inf).
    """

    def __init__(
        self,
        kind: str = "folding_fraction",
        sequence: bool | None = None,
        reduction: MetricReduction | str = MetricReduction.MEAN,
        get_not_nans: bool = False,
    ) -> None:
        super().__init__()
        if kind not in TOPOLOGY_METRICS:
            raise ValueError(f"kind must be one of {TOPOLOGY_METRICS}, got {kind!r}.")
        self.kind = kind
        self.sequence = sequence
        self.reduction = reduction
        self.get_not_nans = get_not_nans

    def _compute_tensor(self, y_pred: torch.Tensor, y: torch.Tensor | None = None, **kwargs) -> torch.Tensor:
        if self.kind == "folding_fraction":
            return folding_fraction(y_pred, sequence=self.sequence)
        return detjac_min(y_pred, sequence=self.sequence)

    def aggregate(self, reduction: MetricReduction | str | None = None):
        """Reduce the buffered values with ``reduction`` (default: the constructor's)."""
        data = self.get_buffer()
        if not isinstance(data, torch.Tensor):
            raise ValueError(f"the data to aggregate must be a PyTorch Tensor, got {type(data)}.")
        f, not_nans = do_metric_reduction(data, reduction or self.reduction)
        return (f, not_nans) if self.get_not_nans else f
