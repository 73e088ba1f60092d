"""Per-time-step error of a learned geodesic against the numerical EPDiff solution (paper Fig. 2, right).

All functions take sequences sampled at ``t_k = k / T`` with time in dim 1 and return
``(B, T+1)`` tensors, one value per pair and time step:

- :func:`velocity_mae`        mean absolute error of the velocity components (voxels / unit time);
- :func:`velocity_relative_l2` ``||v_t - v_hat_t||_2 / ||v_hat_t||_2``;
- :func:`deformation_error`   mean Euclidean distance between the two maps ``phi_t`` (voxels);
- :func:`image_error`         mean absolute difference of the deformed templates ``s o phi_t^-1``.

:func:`geodesic_errors` computes all four from two velocity paths (integrating and warping as
needed) and :class:`GeodesicErrorMetric` is the MONAI ``CumulativeIterationMetric`` form for
evaluators.
"""

from __future__ import annotations

import torch
from monai.metrics import CumulativeIterationMetric
from monai.metrics.utils import do_metric_reduction
from monai.utils import MetricReduction

from monai_igg.geodesic import integrate, warp

__all__ = [
    "GEODESIC_ERRORS",
    "velocity_mae",
    "velocity_relative_l2",
    "deformation_error",
    "image_error",
    "geodesic_errors",
    "GeodesicErrorMetric",
]

GEODESIC_ERRORS = ("velocity_mae", "velocity_relative_l2", "deformation_error", "image_error")


def _check_pair(pred: torch.Tensor, ref: torch.Tensor, layout: str, vector: bool) -> None:
    for name, x in (("y_pred", pred), ("y", ref)):
        if not isinstance(x, torch.Tensor) or x.ndim not in (5, 6):
            shape = tuple(x.shape) if isinstance(x, torch.Tensor) else type(x).__name__
            raise ValueError(f"{name} must have shape {layout} with 2 or 3 spatial dims, got {shape}.")
        if vector and x.shape[2] != x.ndim - 3:
            raise ValueError(f"{name} must have shape {layout} with D = len(S) components, got {tuple(x.shape)}.")
    if pred.shape != ref.shape:
        raise ValueError(f"y_pred and y must have the same shape, got {tuple(pred.shape)} and {tuple(ref.shape)}.")


def velocity_mae(pred: torch.Tensor, ref: torch.Tensor) -> torch.Tensor:
    """Mean absolute velocity error per step.

    Args:
        pred: learned velocities ``(B, T+1, D, *S)``.
        ref: numerical velocities, same shape.

    Returns:
        ``(B, T+1)``.

    Raises:
        ValueError: mismatched or malformed shapes.
    """
    _check_pair(pred, ref, "(B, T+1, D, *S)", vector=True)
    return (pred - ref).abs().flatten(2).mean(2)


def velocity_relative_l2(pred: torch.Tensor, ref: torch.Tensor, eps: float = 1e-8) -> torch.Tensor:
    """Relative L2 velocity error ``||pred_t - ref_t|| / (||ref_t|| + eps)`` per step.

    Args:
        pred: ``(B, T+1, D, *S)``.
        ref: same shape.
        eps: guards a zero reference.

    Returns:
        ``(B, T+1)``.
    """
    _check_pair(pred, ref, "(B, T+1, D, *S)", vector=True)
    return (pred - ref).flatten(2).norm(dim=2) / (ref.flatten(2).norm(dim=2) + eps)


def deformation_error(pred_phi: torch.Tensor, ref_phi: torch.Tensor) -> torch.Tensor:
    """Mean Euclidean distance (voxels) between two deformations given as displacements.

    Args:
        pred_phi: displacements ``(B, T+1, D, *S)`` (e.g. ``phi`` from :func:`integrate`).
        ref_phi: same shape.

    Returns:
        ``(B, T+1)``.
    """
    _check_pair(pred_phi, ref_phi, "(B, T+1, D, *S)", vector=True)
    return (pred_phi - ref_phi).square().sum(2).sqrt().flatten(2).mean(2)


def image_error(pred_images: torch.Tensor, ref_images: torch.Tensor) -> torch.Tensor:
    """Mean absolute intensity difference per step.

    Args:
        pred_images: image sequence ``(B, T+1, C, *S)``.
        ref_images: same shape.

    Returns:
        ``(B, T+1)``.
    """
    _check_pair(pred_images, ref_images, "(B, T+1, C, *S)", vector=False)
    return (pred_images - ref_images).abs().flatten(2).mean(2)


def geodesic_errors(
    pred_velocities: torch.Tensor,
    ref_velocities: torch.Tensor,
    source: torch.Tensor | None = None,
    pred_phi: torch.Tensor | None = None,
    pred_phi_inv: torch.Tensor | None = None,
) -> dict[str, torch.Tensor]:
    """All four per-step errors of a learned path against the numerical one.

    Args:
        pred_velocities: learned path ``(B, T+1, D, *S)``.
        ref_velocities: numerical path, same shape.
        source: template ``(B, C, *S)``; if given, ``"image_error"`` compares ``s o phi_t^-1`` of both paths.
        pred_phi, pred_phi_inv: flow of the learned path if already computed (saves one integration).

    Returns:
        dict ``name -> (B, T+1)`` with keys of :data:`GEODESIC_ERRORS` (``"image_error"`` only with ``source``).

    Raises:
        ValueError: mismatched shapes.
    """
    _check_pair(pred_velocities, ref_velocities, "(B, T+1, D, *S)", vector=True)
    with torch.no_grad():
        if pred_phi is None or (source is not None and pred_phi_inv is None):
            pred_phi, pred_phi_inv = integrate(pred_velocities)
        ref_phi, ref_phi_inv = integrate(ref_velocities)
        out = {
            "velocity_mae": velocity_mae(pred_velocities, ref_velocities),
            "velocity_relative_l2": velocity_relative_l2(pred_velocities, ref_velocities),
            "deformation_error": deformation_error(pred_phi, ref_phi),
        }
        if source is not None:
            b, t = ref_phi_inv.shape[:2]
            src = source.to(ref_phi_inv.dtype).unsqueeze(1).expand(b, t, *source.shape[1:])
            src = src.reshape(b * t, *source.shape[1:])
            w_pred = warp(src, pred_phi_inv.reshape(b * t, *pred_phi_inv.shape[2:])).reshape(b, t, *source.shape[1:])
            w_ref = warp(src, ref_phi_inv.reshape(b * t, *ref_phi_inv.shape[2:])).reshape(b, t, *source.shape[1:])
            out["image_error"] = image_error(w_pred, w_ref)
    return out


_FUNCTIONS = {
    "velocity_mae": velocity_mae,
    "velocity_relative_l2": velocity_relative_l2,
    "deformation_error": deformation_error,
    "image_error": image_error,
}


class GeodesicErrorMetric(CumulativeIterationMetric):
    """Cumulative per-step geodesic error, MONAI metric style.

    ``metric(y_pred, y)`` takes two sequences with time in dim 1 -- velocities for
    ``"velocity_mae"`` / ``"velocity_relative_l2"``, displacements for ``"deformation_error"``,
    images for ``"image_error"`` -- and buffers the ``(B, T+1)`` values; :meth:`aggregate` reduces them.

    Args:
        error: one of :data:`GEODESIC_ERRORS`.
        skip_first: drop t = 0 (where the numerical path starts from the learned v0 and the error is
            0 by construction), so that a mean over steps is not diluted.
        reduction: MONAI ``MetricReduction``: ``"mean"`` gives one number, ``"mean_batch"`` the
            per-step curve ``(T+1,)`` (or ``(T,)`` with ``skip_first``), ``"none"`` the raw values.
        get_not_nans: also return the count of non-NaN values.

    Raises:
        ValueError: unknown ``error``.
    """

    def __init__(
        self,
        error: str = "velocity_relative_l2",
        skip_first: bool = True,
        reduction: MetricReduction | str = MetricReduction.MEAN,
        get_not_nans: bool = False,
    ) -> None:
        super().__init__()
        if error not in _FUNCTIONS:
            raise ValueError(f"error must be one of {GEODESIC_ERRORS}, got {error!r}.")
        self.error = error
        self.skip_first = skip_first
        self.reduction = reduction
        self.get_not_nans = get_not_nans

    def _compute_tensor(self, y_pred: torch.Tensor, y: torch.Tensor | None = None, **kwargs) -> torch.Tensor:
        if y is None:
            raise ValueError(f"{type(self).__name__} needs the reference sequence y, got None.")
        values = _FUNCTIONS[self.error](y_pred, y)
        return values[:, 1:] if self.skip_first else values

    def aggregate(self, reduction: MetricReduction | str | None = None):
        """Reduce the buffered ``(N, steps)`` values with ``reduction`` (default: the constructor's)."""
        data = self.get_buffer()
        if not isinstance(data, torch.Tensor):
            raise ValueError(f"the data to aggregate must be a PyTorch Tensor, got {type(data)}.")
        f, not_nans = do_metric_reduction(data, reduction or self.reduction)
        return (f, not_nans) if self.get_not_nans else f
