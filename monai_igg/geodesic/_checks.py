"""Input validation shared by the geodesic core.

Every public function of :mod:`monai_igg.geodesic` validates its tensors here so that a wrong
shape fails with a message naming the argument and the shape received, instead of an obscure
broadcasting error several calls deeper.
"""

from __future__ import annotations

import torch

__all__ = ["check_vector_field", "check_geodesic", "check_image", "check_finite", "check_positive"]


def check_finite(x: torch.Tensor, name: str) -> None:
    """Raise ``ValueError`` if ``x`` holds NaN or Inf values."""
    if not bool(torch.isfinite(x).all()):
        bad = int((~torch.isfinite(x)).sum())
        raise ValueError(f"`{name}` contains {bad} non-finite values (NaN or Inf); shape {tuple(x.shape)}.")


def check_positive(value: float, name: str) -> None:
    """Raise ``ValueError`` unless ``value`` is a finite number > 0."""
    try:
        ok = float(value) > 0 and float(value) < float("inf")
    except (TypeError, ValueError):
        ok = False
    if not ok:
        raise ValueError(f"`{name}` must be a finite number > 0, got {value!r}.")


def check_vector_field(v: torch.Tensor, name: str, finite: bool = True) -> int:
    """Validate a vector field ``(B, D, *S)`` with ``D == len(S)`` in {2, 3}.

    Returns:
        the number of spatial dimensions ``D``.

    Raises:
        ValueError: wrong type, rank, channel count or non-finite values.
    """
    if not isinstance(v, torch.Tensor):
        raise ValueError(f"`{name}` must be a torch.Tensor, got {type(v).__name__}.")
    if v.ndim not in (4, 5):
        raise ValueError(
            f"`{name}` must have shape (B, D, *S) with D = 2 or 3 spatial dims, got shape {tuple(v.shape)}."
        )
    dims = v.ndim - 2
    if v.shape[1] != dims:
        raise ValueError(
            f"`{name}` must have as many channels as spatial dims ({dims}), got shape {tuple(v.shape)} "
            f"with {v.shape[1]} channels."
        )
    if not v.is_floating_point():
        raise ValueError(f"`{name}` must be a floating point tensor, got dtype {v.dtype}.")
    if finite:
        check_finite(v, name)
    return dims


def check_geodesic(vs: torch.Tensor, name: str, finite: bool = True) -> int:
    """Validate a time series of vector fields ``(B, T+1, D, *S)``.

    Returns:
        the number of spatial dimensions ``D``.
    """
    if not isinstance(vs, torch.Tensor):
        raise ValueError(f"`{name}` must be a torch.Tensor, got {type(vs).__name__}.")
    if vs.ndim not in (5, 6):
        raise ValueError(f"`{name}` must have shape (B, T+1, D, *S) with D = 2 or 3, got shape {tuple(vs.shape)}.")
    dims = vs.ndim - 3
    if vs.shape[2] != dims:
        raise ValueError(
            f"`{name}` must have D = {dims} vector components in dim 2 for {dims} spatial dims, "
            f"got shape {tuple(vs.shape)}."
        )
    if vs.shape[1] < 2:
        raise ValueError(f"`{name}` needs at least 2 time points (T >= 1), got shape {tuple(vs.shape)}.")
    if not vs.is_floating_point():
        raise ValueError(f"`{name}` must be a floating point tensor, got dtype {vs.dtype}.")
    if finite:
        check_finite(vs, name)
    return dims


def check_image(image: torch.Tensor, name: str, spatial_shape: tuple[int, ...] | None = None) -> None:
    """Validate an image ``(B, C, *S)``; optionally require the spatial shape ``spatial_shape``."""
    if not isinstance(image, torch.Tensor):
        raise ValueError(f"`{name}` must be a torch.Tensor, got {type(image).__name__}.")
    if image.ndim not in (4, 5):
        raise ValueError(f"`{name}` must have shape (B, C, *S) with 2 or 3 spatial dims, got {tuple(image.shape)}.")
    if spatial_shape is not None and tuple(image.shape[2:]) != tuple(spatial_shape):
        raise ValueError(
            f"`{name}` has spatial shape {tuple(image.shape[2:])}, expected {tuple(spatial_shape)} "
            f"(full shape {tuple(image.shape)})."
        )
