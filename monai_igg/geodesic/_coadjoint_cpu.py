"""The full-resolution EPDiff coadjoint ``2 ad*_v m`` as one fused CPU loop (numba), for steps without autograd.

The eager kernel (:func:`monai_igg.geodesic.epdiff._coadjoint_eager`) makes one pass over memory per central
difference, product and sum, and the step is memory bound: on one thread it took 1.5-2 FFT round trips of the same
field by itself. This loop reads the two fields and their six (2D: four) neighbours once per voxel and writes the
result once: 0.6 ms against 8.3 ms for 32 fields of 128^2, 0.9 ms against 5.7 ms for one 64^3 field, one thread.
``torch.compile`` was tried first: its CPU code for the wrapped shifts stayed within 1.3x of eager.

The arithmetic is that of the eager kernel (periodic central differences without the 1/2, which the callers fold
into ``K``; the same sums), so the two agree to rounding. Dimension ``d`` of the velocity is its component along
spatial axis ``d`` (MONAI ``ddf`` convention).

numba is imported on first use. Without it, or for a tensor that is not a contiguous float32 / float64 CPU tensor,
:func:`fused_coadjoint` returns ``None`` and the caller uses the eager kernel.
"""

from __future__ import annotations

import threading

import torch

__all__ = ["fused_coadjoint"]

_STATE: dict = {"kernels": None, "failed": False}
# numba's default threading layer (workqueue) aborts the process on concurrent launches from two Python threads
# (e.g. a thread-based data loader shooting geodesics): one launch at a time.
_LOCK = threading.Lock()


def _kernels():
    if _STATE["kernels"] is None and not _STATE["failed"]:
        try:
            from ._coadjoint_kernels import coadjoint2, coadjoint3
        except ImportError:  # numba is a dependency, but a trimmed environment may lack it: eager then
            _STATE["failed"] = True
        else:
            _STATE["kernels"] = {2: coadjoint2, 3: coadjoint3}
    return _STATE["kernels"]


def fused_coadjoint(v: torch.Tensor, m: torch.Tensor) -> torch.Tensor | None:
    """``2 ad*_v m`` by the fused loop, or ``None`` where it does not apply.

    It applies to contiguous float32 / float64 CPU tensors ``(B, D, *S)`` with ``D == len(S)`` in {2, 3}, of one
    dtype, when no gradient is needed (the loop has no backward).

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
        or (torch.is_grad_enabled() and (v.requires_grad or m.requires_grad))
    ):
        return None
    kernels = _kernels()
    if kernels is None:
        return None
    import numba

    v, m = v.contiguous(), m.contiguous()
    out = torch.empty_like(v)
    with _LOCK:
        # the same parallelism as torch's own kernels (torch.set_num_threads)
        numba.set_num_threads(max(1, min(torch.get_num_threads(), numba.config.NUMBA_NUM_THREADS)))
        kernels[dims](v.detach().numpy(), m.detach().numpy(), out.numpy())
    return out
