"""Spectral tools of the periodic grid: band-limited interpolation and Fourier symbols of the metric.

Fields live on the torus of the Fourier metric (:class:`~monai_igg.geodesic.FluidMetric`), so a smooth
field is a trigonometric polynomial and moves between grids exactly by zero-padding or truncating its
spectrum. The decoder of the NeurEPDiff autoencoder uses :func:`fourier_upsample` (with the symbol of
``K`` from :func:`metric_symbol` applied in the same pass) to bring latent velocities to full resolution.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence

import torch

from monai_igg.geodesic.metric import FluidMetric

__all__ = ["fourier_upsample", "fourier_downsample", "metric_symbol"]


def _spectrum_blocks(small: tuple, size: tuple) -> list:
    """Pairs of index tuples (``rfftn`` of grid ``small``, ``rfftn`` of grid ``size``) of the shared frequencies."""
    per_axis = []
    for n, big in zip(small[:-1], size[:-1]):
        pos, neg = (n + 1) // 2, (n - 1) // 2  # k = 0..pos-1 and k = -neg..-1, no Nyquist
        blocks = [(slice(0, pos), slice(0, pos))]
        if neg > 0:
            blocks.append((slice(n - neg, n), slice(big - neg, big)))
        per_axis.append(blocks)
    last = (small[-1] + 1) // 2
    return [
        ((slice(None), slice(None), *[c[0] for c in combo], slice(0, last)),
         (slice(None), slice(None), *[c[1] for c in combo], slice(0, last)))
        for combo in itertools.product(*per_axis)
    ]


def _pad_spectrum(xf: torch.Tensor, small: tuple, size: tuple) -> torch.Tensor:
    """Zero-pad an ``rfftn`` spectrum of grid ``small`` to the ``rfftn`` layout of grid ``size``."""
    out = xf.new_zeros((*xf.shape[:2], *size[:-1], size[-1] // 2 + 1))
    for src, dst in _spectrum_blocks(small, size):
        out[dst] = xf[src]
    return out


def fourier_downsample(x: torch.Tensor, spatial_size: Sequence[int]) -> torch.Tensor:
    """Band-limited restriction of a periodic field to a coarser grid (spectral truncation).

    Keeps every frequency strictly below the coarse Nyquist frequency, so that
    ``fourier_upsample(fourier_downsample(x, s), S)`` is the orthogonal projection of ``x`` onto that band
    (idempotent), and a field already in the band comes back exactly.

    Args:
        x: ``(N, C, *S)`` real tensor.
        spatial_size: target ``s`` with ``s[d] <= S[d]`` for every axis.

    Returns:
        ``(N, C, *s)``.

    Raises:
        ValueError: wrong number of axes or a target larger than ``x``.
    """
    size = tuple(x.shape[2:])
    small = tuple(int(n) for n in spatial_size)
    if len(size) != len(small) or any(a < 1 or a > b for a, b in zip(small, size)):
        raise ValueError(f"spatial_size {small} must have {len(size)} entries in [1, input size {size}].")
    if small == size:
        return x
    dims = tuple(range(2, x.ndim))
    xf = torch.fft.rfftn(x, dim=dims)
    out = xf.new_zeros((*xf.shape[:2], *small[:-1], small[-1] // 2 + 1))
    for dst, src in _spectrum_blocks(small, size):
        out[dst] = xf[src]
    return torch.fft.irfftn(out * (math.prod(small) / math.prod(size)), s=small, dim=dims)


def fourier_upsample(
    x: torch.Tensor, spatial_size: Sequence[int], multiplier: torch.Tensor | None = None
) -> torch.Tensor:
    """Band-limited (trigonometric) interpolation of a periodic field onto a finer grid.

    The spectrum of ``x`` is zero-padded: every frequency strictly below the coarse Nyquist
    frequency is kept, the Nyquist bin of an even axis is dropped (it has no unique continuation).
    A field made of those frequencies is reproduced exactly at the fine grid points, and the
    operation commutes with periodic shifts: it is the interpolation that matches the torus.

    Args:
        x: ``(N, C, *s)`` real tensor.
        spatial_size: target ``S`` with ``S[d] >= s[d]`` for every axis.
        multiplier: optional Fourier multiplier on the ``rfftn`` grid of ``S``
            (shape ``(*S[:-1], S[-1] // 2 + 1)``), applied in the same pass (e.g. the symbol of ``K``),
            so that interpolation and smoothing cost a single full-resolution inverse FFT.

    Returns:
        ``(N, C, *S)``.

    Raises:
        ValueError: wrong number of axes or a target smaller than ``x``.
    """
    small = tuple(x.shape[2:])
    size = tuple(int(n) for n in spatial_size)
    if len(size) != len(small) or any(b < a for a, b in zip(small, size)):
        raise ValueError(f"spatial_size {size} must have {len(small)} entries >= the input size {small}.")
    dims = tuple(range(2, x.ndim))
    xf = torch.fft.rfftn(x, dim=dims)
    if size != small:
        # irfftn divides by the number of fine voxels
        xf = _pad_spectrum(xf, small, size) * (math.prod(size) / math.prod(small))
    elif multiplier is None:
        return x
    if multiplier is not None:
        xf = xf * multiplier
    return torch.fft.irfftn(xf, s=size, dim=dims)


def metric_symbol(metric: FluidMetric, spatial_shape: Sequence[int], exponent: float, device=None, dtype=None):
    """Fourier symbol of ``L^exponent`` on the ``rfftn`` grid of ``spatial_shape``.

    Obtained from :meth:`FluidMetric.apply` on a unit impulse, so it is exactly the operator the
    geodesic core applies, whatever its discretisation. Shape ``(*S[:-1], S[-1] // 2 + 1)``, real.
    """
    shape = tuple(int(n) for n in spatial_shape)
    delta = torch.zeros((1, 1, *shape), dtype=torch.float64)
    delta[(0, 0) + (0,) * len(shape)] = 1.0
    sym = torch.fft.rfftn(metric.apply(delta, exponent), dim=tuple(range(2, 2 + len(shape))))[0, 0].real
    return sym.to(device=device, dtype=dtype or torch.get_default_dtype())
