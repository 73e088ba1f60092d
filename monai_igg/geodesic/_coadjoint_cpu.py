"""The full-resolution EPDiff coadjoint ``2 ad*_v m`` as one fused CPU loop (numba), and its gradient.

The eager kernel (:func:`monai_igg.geodesic.epdiff._coadjoint_eager`) makes one pass over memory per central
difference, product and sum, and the step is memory bound: on one thread it took 1.5-2 FFT round trips of the same
field by itself. This loop reads the two fields and their six (2D: four) neighbours once per voxel and writes the
result once: 0.6 ms against 8.3 ms for 32 fields of 128^2, 0.9 ms against 5.7 ms for one 64^3 field, one thread.
``torch.compile`` was tried first: its CPU code for the wrapped shifts stayed within 1.3x of eager.

The arithmetic is that of the eager kernel (periodic central differences without the 1/2, which the callers fold
into ``K``; the same sums), so the two agree to rounding. Dimension ``d`` of the velocity is its component along
spatial axis ``d`` (MONAI ``ddf`` convention).

Under autograd its backward is a second fused loop (the adjoint of a periodic central difference is minus itself).
Like the forward it reads each neighbour's three fields once and writes each gradient once, with every axis's terms
written out so that the interior loop vectorises: forward and backward together took 1.8 ms against 40.4 ms for the
eager kernel's on 32 fields of 128^2, 3.0 ms against 43.2 ms on one 64^3 field, one thread. (A first version that
looped over axes and components inside the voxel took 9.0 and 17.5 ms: its loops did not vectorise.)

numba is imported on first use. Without it, or for a tensor that is not a float32 / float64 CPU tensor,
:func:`fused_coadjoint` returns ``None`` and the caller uses the eager kernel.
"""

from __future__ import annotations

import torch
from torch.autograd.function import once_differentiable

from ._numba_pool import launch

__all__ = ["fused_coadjoint"]

_STATE: dict = {"kernels": None, "failed": False}


def _kernels():
    if _STATE["kernels"] is None and not _STATE["failed"]:
        try:
            from ._coadjoint_kernels import KERNELS
        except ImportError:  # numba is a dependency, but a trimmed environment may lack it: eager then
            _STATE["failed"] = True
        else:
            _STATE["kernels"] = KERNELS
    return _STATE["kernels"]


def _launch(dims: int, backward: bool, *tensors: torch.Tensor) -> None:
    launch(_STATE["kernels"], (dims, backward), *tensors)


def _forward(v: torch.Tensor, m: torch.Tensor) -> torch.Tensor:
    out = torch.empty_like(v)
    _launch(v.ndim - 2, False, v, m, out)
    return out


class _FusedCoadjoint(torch.autograd.Function):
    """``2 ad*_v m`` by the fused loops, forward and backward (the backward has no backward of its own)."""

    @staticmethod
    def forward(ctx, v: torch.Tensor, m: torch.Tensor) -> torch.Tensor:
        ctx.save_for_backward(v, m)
        return _forward(v, m)

    @staticmethod
    @once_differentiable
    def backward(ctx, grad: torch.Tensor):
        v, m = ctx.saved_tensors
        grad_v, grad_m = torch.empty_like(v), torch.empty_like(m)
        _launch(v.ndim - 2, True, v, m, grad.contiguous(), grad_v, grad_m)
        return grad_v, grad_m


def fused_coadjoint(v: torch.Tensor, m: torch.Tensor) -> torch.Tensor | None:
    """``2 ad*_v m`` by the fused loop, or ``None`` where it does not apply.

    It applies to float32 / float64 CPU tensors ``(B, D, *S)`` with ``D == len(S)`` in {2, 3}, of one dtype. Under
    autograd the backward is a fused loop too (first derivatives only: no double backward).

    Args:
        v: velocity ``(B, D, *S)``.
        m: momentum ``(B, D, *S)``.

    Returns:
        tensor ``(B, D, *S)`` or ``None``.
    """
    dims = v.ndim - 2
    if (
        dims not in (2, 3)
        or v.shape[1] != dims
        or v.shape != m.shape
        or v.device.type != "cpu"
        or m.device.type != "cpu"
        or v.dtype not in (torch.float32, torch.float64)
        or m.dtype != v.dtype
        or v.numel() == 0
    ):
        return None
    if _kernels() is None:
        return None
    v, m = v.contiguous(), m.contiguous()
    if torch.is_grad_enabled() and (v.requires_grad or m.requires_grad):
        return _FusedCoadjoint.apply(v, m)
    return _forward(v, m)
