"""Periodic linear interpolation as one fused CPU loop (numba), forward and backward.

:func:`~monai_igg.geodesic.interpolation.sample_periodic` otherwise wraps the coordinates, pads the field circularly,
normalises the coordinates for ``grid_sample`` and reverses their axes: five passes over memory before the
interpolation, and the same again, plus ``grid_sample``'s own backward, under autograd. The flow of a geodesic
(:func:`~monai_igg.geodesic.integrate`) samples two or three fields per step, so this was the largest cost of
``integrate`` and of ``register``'s energy. This loop reads each coordinate once, wraps it with an integer modulo and
writes the interpolated channels; the backward loop gives both gradients in one pass.

The values are those of ``grid_sample(align_corners=True)`` on the padded field up to rounding: here the weights
come from the voxel coordinates directly, without the round trip through normalised coordinates (which costs
``N * eps`` of a voxel). At a coordinate on a grid line the gradient with respect to it is the one-sided
derivative's mean over both sides, the central difference (see ``slope`` in the kernels).

In a process forked after numba's thread pool started (a ``DataLoader`` worker: the pool does not survive a fork) a
serial build of the same loops runs, with the same values, so that a training resumed in another process repeats
the same arithmetic. numba is imported on first use. Without it, or for tensors that are not float32 / float64 CPU
tensors of one dtype, :func:`fused_sample_periodic` returns ``None`` and the caller uses ``grid_sample``.
"""

from __future__ import annotations

import torch
from torch.autograd.function import once_differentiable

from ._numba_pool import launch, launch_threads

__all__ = ["fused_sample_periodic"]

_STATE: dict = {"kernels": None, "failed": False}
# coordinates at or beyond this (and NaN / Inf ones) go to grid_sample, which wraps them by a floating remainder: a
# diverging trial geodesic of register then gives the same finite energy as before this loop, to be rejected
_LIMIT = 2.0**52


def _kernels():
    if _STATE["kernels"] is None and not _STATE["failed"]:
        try:
            from ._sampling_kernels import KERNELS
        except ImportError:  # numba is a dependency, but a trimmed environment may lack it: grid_sample then
            _STATE["failed"] = True
        else:
            _STATE["kernels"] = KERNELS
    return _STATE["kernels"]


def _flat(coords: torch.Tensor) -> torch.Tensor:
    return coords.reshape(coords.shape[0], coords.shape[1], -1)


def _forward(field: torch.Tensor, coords: torch.Tensor) -> torch.Tensor:
    out = field.new_empty((field.shape[0], field.shape[1], *coords.shape[2:]))
    launch(_STATE["kernels"], (field.ndim - 2, False), field, _flat(coords), _flat(out))
    return out


class _FusedSample(torch.autograd.Function):
    """Periodic linear interpolation by the fused loops (the backward has no backward of its own)."""

    @staticmethod
    def forward(ctx, field: torch.Tensor, coords: torch.Tensor) -> torch.Tensor:
        ctx.save_for_backward(field, coords)
        return _forward(field, coords)

    @staticmethod
    @once_differentiable
    def backward(ctx, grad: torch.Tensor):
        field, coords = ctx.saved_tensors
        want_f, want_c = ctx.needs_input_grad
        grad_f = torch.zeros_like(field) if want_f else None
        grad_c = torch.empty_like(coords) if want_c else None
        # numba compiles the kernel for arrays of fixed ranks, so a gradient that is not wanted is passed as a
        # one-element array of the same rank, which the kernel never reads or writes (want_f / want_c)
        f_arg = grad_f if want_f else field.new_empty((1,) * field.ndim)
        c_arg = _flat(grad_c) if want_c else coords.new_empty((1, 1, 1))
        parts = _scatter_parts(field.shape[0], grad.shape[2:].numel()) if want_f else 1
        # the scatter's extra copies (see the kernel); their number depends on the thread count alone, so that the
        # serial build of a forked child repeats the same sums
        extra = field.new_zeros((parts - 1, field.shape[0] * field.shape[1], field.shape[2:].numel()))
        launch(_STATE["kernels"], (field.ndim - 2, True), field, _flat(coords), _flat(grad.contiguous()), f_arg,
               c_arg, want_f, want_c, extra)
        return grad_f, grad_c


#: fewest points per run of a split scatter: a run has to repay zeroing and adding its copy of the field (a chosen
#: value, not a tuned one; 128^3 and 64^3 volumes are far above it)
MIN_POINTS_PER_PART = 2**14


def _scatter_parts(batch: int, points: int) -> int:
    """Runs per batch item of the field's gradient scatter: the threads that the batch leaves idle (at 1 thread, or
    with at least as many items as threads: 1)."""
    return max(1, min(launch_threads() // max(batch, 1), points // MIN_POINTS_PER_PART))


def fused_sample_periodic(field: torch.Tensor, coords: torch.Tensor) -> torch.Tensor | None:
    """``field`` linearly interpolated at voxel coordinates ``coords``, periodically, or ``None`` where this loop
    does not apply.

    It applies to float32 / float64 CPU tensors of one dtype: ``field`` ``(B, C, *N)`` with 2 or 3 spatial axes,
    ``coords`` ``(B, D, *S_out)`` with ``D`` the field's spatial axes and the same ``B``, every coordinate finite and
    below ``2^52`` in magnitude. Under autograd the backward
    is a fused loop too (first derivatives only).

    Args:
        field: ``(B, C, *N)``.
        coords: absolute voxel coordinates ``(B, D, *S_out)``, channel ``d`` along array axis ``d``.

    Returns:
        ``(B, C, *S_out)`` or ``None``.
    """
    dims = field.ndim - 2
    if (
        dims not in (2, 3)
        or coords.ndim != field.ndim
        or coords.shape[1] != dims
        or coords.shape[0] != field.shape[0]
        or field.device.type != "cpu"
        or coords.device.type != "cpu"
        or field.dtype not in (torch.float32, torch.float64)
        or coords.dtype != field.dtype
        or field.numel() == 0
        or coords.numel() == 0
    ):
        return None
    if _kernels() is None:
        return None
    lo, hi = torch.aminmax(coords.detach())  # one pass, against the interpolation's several
    if not bool((lo > -_LIMIT) & (hi < _LIMIT)):  # also False for NaN
        return None
    field, coords = field.contiguous(), coords.contiguous()
    if torch.is_grad_enabled() and (field.requires_grad or coords.requires_grad):
        return _FusedSample.apply(field, coords)
    return _forward(field, coords)
