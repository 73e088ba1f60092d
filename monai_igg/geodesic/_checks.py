"""Input validation shared by the geodesic core.

Every public function of :mod:`monai_igg.geodesic` validates its tensors here so that a wrong
shape fails with a message naming the argument and the shape received, instead of an obscure
broadcasting error several calls deeper. The two exception / warning classes of the core live here
too, so that callers (the command line, engines) can tell a diverged computation from bad input.
"""

from __future__ import annotations

import torch

__all__ = [
    "NonFiniteError",
    "EnergyDriftWarning",
    "check_vector_field",
    "check_geodesic",
    "check_image",
    "check_finite",
    "all_finite",
    "check_positive",
    "compute_dtype",
]

# The FFTs of the metric have no float16 / bfloat16 kernels on CPU (and only power-of-two sizes on
# CUDA), and EPDiff in 10-bit mantissas loses the geodesic within a few steps: compute in float32.
_HALF_DTYPES = (torch.float16, torch.bfloat16)


class NonFiniteError(ValueError, FloatingPointError):
    """A computation from finite inputs produced NaN or Inf.

    A ``ValueError`` (the contract's error for bad arguments) and a ``FloatingPointError``. The message
    names the argument that most likely caused it; ``parameter`` holds that name for programmatic use
    (the command line maps it to its option).

    Args:
        message: the explanation.
        parameter: name of the argument to change, e.g. ``"num_steps"``, ``"lr"``, ``"sigma"``.
    """

    def __init__(self, message: str, parameter: str | None = None) -> None:
        super().__init__(message)
        self.parameter = parameter


class EnergyDriftWarning(RuntimeWarning):
    """A geodesic lost or gained far more kinetic energy than its integrator's error allows.

    EPDiff conserves ``(L v_t, v_t)`` exactly; a change by an order of magnitude means the time
    integration diverged although every value is still finite.
    """


def compute_dtype(dtype: torch.dtype) -> torch.dtype:
    """The dtype the core computes in for inputs of ``dtype``: float32 for float16 / bfloat16, else ``dtype``."""
    return torch.float32 if dtype in _HALF_DTYPES else dtype


def _check_nonempty_spatial(x: torch.Tensor, name: str, first: int) -> None:
    # A torus with no voxel has no Fourier grid: the FFT would fail deep inside with an MKL error.
    if any(int(n) == 0 for n in x.shape[first:]):
        raise ValueError(f"`{name}` has an empty spatial axis, shape {tuple(x.shape)}; every axis needs >= 1 voxel.")


def all_finite(x: torch.Tensor) -> bool:
    """Whether every value of ``x`` (real or complex; integer and bool tensors are always finite) is finite.

    One reduction pass, ``torch.aminmax``, which propagates NaN and keeps +-Inf: ``torch.isfinite(x).all()``
    makes four passes and a boolean temporary, and took 12x as long on a 32 x 2 x 128^2 field. The checks run
    once or twice per geodesic, so that was a tenth of an Euler shoot.
    """
    if x.is_complex():
        x = torch.view_as_real(x)
    if x.numel() == 0 or not x.is_floating_point():
        return True
    lo, hi = torch.aminmax(x.detach())
    return bool(torch.isfinite(lo) & torch.isfinite(hi))


def check_finite(x: torch.Tensor, name: str) -> None:
    """Raise ``ValueError`` if ``x`` holds NaN or Inf values."""
    if not all_finite(x):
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

    An empty batch (``B == 0``) is valid; an empty spatial axis is not.

    Returns:
        the number of spatial dimensions ``D``.

    Raises:
        ValueError: wrong type, rank, channel count, non-floating dtype, empty spatial axis or
            non-finite values.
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
    _check_nonempty_spatial(v, name, 2)
    if finite:
        check_finite(v, name)
    return dims


def check_geodesic(vs: torch.Tensor, name: str, finite: bool = True) -> int:
    """Validate a time series of vector fields ``(B, T+1, D, *S)``.

    Returns:
        the number of spatial dimensions ``D``.

    Raises:
        ValueError: wrong type, rank or component count, fewer than 2 time points, non-floating
            dtype, empty spatial axis or non-finite values.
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
    _check_nonempty_spatial(vs, name, 3)
    if finite:
        check_finite(vs, name)
    return dims


def check_image(image: torch.Tensor, name: str, spatial_shape: tuple[int, ...] | None = None) -> None:
    """Validate an image ``(B, C, *S)``; optionally require the spatial shape ``spatial_shape``.

    An empty batch is valid; no channel or an empty spatial axis is not.

    Raises:
        ValueError: wrong type or rank, ``C == 0``, an empty spatial axis, another spatial shape.
    """
    if not isinstance(image, torch.Tensor):
        raise ValueError(f"`{name}` must be a torch.Tensor, got {type(image).__name__}.")
    if image.ndim not in (4, 5):
        raise ValueError(f"`{name}` must have shape (B, C, *S) with 2 or 3 spatial dims, got {tuple(image.shape)}.")
    if image.shape[1] == 0:
        raise ValueError(f"`{name}` has no channel, shape {tuple(image.shape)}; C must be >= 1.")
    _check_nonempty_spatial(image, name, 2)
    if spatial_shape is not None and tuple(image.shape[2:]) != tuple(spatial_shape):
        raise ValueError(
            f"`{name}` has spatial shape {tuple(image.shape[2:])}, expected {tuple(spatial_shape)} "
            f"(full shape {tuple(image.shape)})."
        )
