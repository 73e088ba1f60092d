"""Band-limited (FLASH) geodesics: EPDiff integrated on a truncated block of Fourier modes.

The smoothing operator ``K`` of :class:`~monai_igg.geodesic.FluidMetric` is a low-pass filter, so a
smooth velocity is well described by a few Fourier modes per axis, and EPDiff can be integrated on
those modes alone (Zhang & Fletcher, FLASH, IPMI 2015 / IJCV 2019): derivatives are multiplications
by ``i k``, the products of the equation are computed on a small zero-padded grid (no aliasing), and
``K`` is the metric's symbol on the band. The cost of a step depends on ``modes``, not on the image
size; full resolution is reached only where a flow or a warp needs it (:func:`from_band`).

Layout (see ``docs/conventions.md``): a band field is a complex tensor ``(B, D, *modes)`` of Fourier
*series* coefficients ``c_k`` of a real field ``v(x) = sum_k c_k exp(2 pi i k . x / S)`` on the grid
``S``, with the zero frequency centred: entry ``j`` of an axis with ``M`` modes holds frequency
``k = j - M // 2`` (the order of ``torch.fft.fftshift``). An odd ``M = 2K + 1`` keeps ``|k| <= K``; an
even ``M`` stores ``k = -M/2 .. M/2 - 1`` with the unpaired ``k = -M/2`` entry held at zero (as the
Nyquist bin of :func:`~monai_igg.geodesic.fourier_upsample`), so it keeps ``|k| <= M/2 - 1`` and
the field stays real. The coefficients do not depend on the grid: ``c = fftn(v, norm="forward")``
restricted to the block, and ``v`` is the inverse FFT (``norm="forward"``) of the zero-padded block.
"""

from __future__ import annotations

import functools
import itertools
import math
import operator
from collections.abc import Sequence

import torch

from ._checks import NonFiniteError, all_finite, check_vector_field, compute_dtype
from .metric import FluidMetric

__all__ = [
    "to_band",
    "from_band",
    "band_energy",
    "band_modes",
    "band_symbol",
    "pad_band",
    "shoot_band",
    "BAND_DERIVATIVES",
    "BAND_INTEGRATORS",
    "check_band",
]

# "spectral": d/dx_d is i * 2 pi k_d / S_d, exact on trigonometric polynomials, and the band EPDiff
# then conserves (L v, v) up to the time integrator's error. "central": i * sin(2 pi k_d / S_d), the
# symbol of the periodic central difference used by the full-resolution integrators.
BAND_DERIVATIVES = ("spectral", "central")
BAND_INTEGRATORS = ("rk4", "euler")


def _fft_size(n: int) -> int:
    """Smallest integer >= n whose prime factors are 2, 3 and 5 (sizes every FFT backend does fast)."""
    m = max(int(n), 1)
    while True:
        r = m
        for p in (2, 3, 5):
            while r % p == 0:
                r //= p
        if r == 1:
            return m
        m += 1


def _band_padding(modes: Sequence[int]) -> tuple[int, ...]:
    """The zero-padded grid on which a band's products are formed: >= 3K + 1 points per axis, no aliasing."""
    return tuple(_fft_size(max(3 * ((int(m) - 1) // 2) + 1, int(m))) for m in modes)


def band_modes(modes: int | Sequence[int], spatial_shape: Sequence[int]) -> tuple[int, ...]:
    """Validate ``modes`` against the grid ``spatial_shape`` and expand it to one entry per axis.

    Args:
        modes: number of kept Fourier modes per axis, an int (every axis) or one int per axis.
        spatial_shape: the full-resolution grid ``S``.

    Returns:
        tuple of ``len(S)`` ints, ``1 <= modes[d] <= S[d]``.

    Raises:
        ValueError: ``modes`` is not a positive int or a sequence of ``len(S)`` positive ints, or exceeds
            the grid on some axis.
    """
    spatial_shape = tuple(int(n) for n in spatial_shape)
    items = modes if isinstance(modes, Sequence) and not isinstance(modes, str) else [modes]
    try:
        if any(isinstance(m, bool) for m in items):
            raise TypeError
        out = tuple(operator.index(m) for m in items)  # ints, numpy / torch integers; not floats
    except TypeError:
        raise ValueError(f"`modes` must be an int or a sequence of ints, got {modes!r}.") from None
    if not isinstance(modes, Sequence):
        out = out * len(spatial_shape)
    if len(out) != len(spatial_shape):
        raise ValueError(f"`modes` must have one entry per spatial axis ({len(spatial_shape)}), got {modes!r}.")
    if any(m < 1 for m in out):
        raise ValueError(f"`modes` must be >= 1 on every axis, got {modes!r}.")
    if any(m > n for m, n in zip(out, spatial_shape)):
        raise ValueError(f"`modes` {out} must not exceed the grid {spatial_shape} on any axis.")
    return out


def _zeros_along(x: torch.Tensor, axis: int, n: int) -> torch.Tensor:
    shape = list(x.shape)
    shape[axis] = n
    return x.new_zeros(shape)


# The band <-> spectrum maps below are copies of rectangular blocks, one per combination of the axes' frequency
# ranges (k >= 0 and k < 0), as one autograd node each: built of narrow and cat, a map made a full-size
# intermediate per axis and, in its backward, a zero-filled gradient per narrow (a fifth of a band registration's
# energy evaluation at 64^3); in-place block writes under autograd would clone the spectrum's gradient per block.


def _axis_pairs(m: int, n: int, centred_to_standard: bool) -> list[tuple[int, int, int]]:
    """``(band start, spectrum start, length)`` runs of one axis between a centred band of ``m`` entries and a
    standard-order spectrum of ``n`` (entry ``j`` of the band is frequency ``j - m // 2``). ``centred_to_standard``
    is the direction of :func:`_scatter`, which also places an even band's unpaired ``k = -m/2`` entry; the other
    direction (:func:`_gather`) leaves it at zero."""
    neg = m // 2
    runs = [(neg, 0, m - neg)]  # k = 0 .. m - neg - 1
    if neg:
        if centred_to_standard or m % 2:
            runs.append((0, n - neg, neg))  # k = -neg .. -1
        elif neg > 1:
            runs.append((1, n - neg + 1, neg - 1))  # k = -neg + 1 .. -1; the unpaired -neg stays zero
    return runs


def _blocks(per_axis: list[list[tuple[int, int, int]]], lead: int) -> list[tuple[tuple, tuple]]:
    """Index tuples ``(band block, spectrum block)`` of every combination of the axes' runs."""
    out = []
    for combo in itertools.product(*per_axis):
        band = (slice(None),) * lead + tuple(slice(b, b + length) for b, _, length in combo)
        spec = (slice(None),) * lead + tuple(slice(q, q + length) for _, q, length in combo)
        out.append((band, spec))
    return out


@functools.lru_cache(maxsize=256)
def _scatter_blocks(modes: tuple[int, ...], size: tuple[int, ...], lead: int) -> tuple:
    """``(source, destination)`` blocks of :func:`_scatter`, cached: every band step of a geodesic reuses them."""
    half = modes[-1] // 2
    # last axis: only k >= 0 (the real inverse FFT supplies the conjugate half)
    per_axis = [_axis_pairs(m, n, True) for m, n in zip(modes[:-1], size[:-1])] + [[(half, 0, modes[-1] - half)]]
    return tuple(_blocks(per_axis, lead))


@functools.lru_cache(maxsize=256)
def _gather_blocks(modes: tuple[int, ...], size: tuple[int, ...], lead: int) -> tuple:
    """``(source, destination)`` blocks of :func:`_gather`, cached."""
    per_axis = [_axis_pairs(m, n, False) for m, n in zip(modes, size)]
    # the runs map band -> spectrum; gathering copies spectrum -> band
    return tuple((spec, band) for band, spec in _blocks(per_axis, lead))


class _BlockCopy(torch.autograd.Function):
    """``out = zeros(shape); out[dst_i] = x[src_i]`` for disjoint blocks; the backward is the same copy reversed."""

    @staticmethod
    def forward(ctx, x: torch.Tensor, shape: tuple, blocks: list) -> torch.Tensor:
        ctx.in_shape, ctx.blocks = tuple(x.shape), blocks
        out = x.new_zeros(shape)
        for src, dst in blocks:
            out[dst] = x[src]
        return out

    @staticmethod
    def backward(ctx, grad: torch.Tensor):
        return _BlockCopy.apply(grad, ctx.in_shape, tuple((dst, src) for src, dst in ctx.blocks)), None, None


def _scatter(c: torch.Tensor, size: tuple[int, ...]) -> torch.Tensor:
    """Zero-pad a centred band ``(..., *M)`` into the ``rfftn`` half spectrum of grid ``size``."""
    dims = len(size)
    shape = (*c.shape[:-dims], *size[:-1], size[-1] // 2 + 1)
    return _BlockCopy.apply(c, shape, _scatter_blocks(tuple(c.shape[-dims:]), tuple(size), c.ndim - dims))


def _gather(xf: torch.Tensor, modes: tuple[int, ...]) -> torch.Tensor:
    """The centred band ``(..., *modes)`` of a full ``fftn`` spectrum ``(..., *S)`` (standard order).

    The unpaired ``k = -M/2`` entry of every even axis is zero (see :func:`_without_unpaired`)."""
    dims = len(modes)
    blocks = _gather_blocks(tuple(modes), tuple(xf.shape[-dims:]), xf.ndim - dims)
    return _BlockCopy.apply(xf, (*xf.shape[:-dims], *modes), blocks)


def _without_unpaired(c: torch.Tensor, modes: tuple[int, ...]) -> torch.Tensor:
    """``c`` with the unpaired ``k = -M/2`` entry of every even axis at zero, so that the field stays real.

    Out of place, and by ``cat``: zeroing in place would cost a copy of ``c`` per axis under autograd."""
    dims = len(modes)
    for d, m in enumerate(modes):
        if m % 2 == 0:
            axis = c.ndim - dims + d
            c = torch.cat([_zeros_along(c, axis, 1), c.narrow(axis, 1, m - 1)], dim=axis)
    return c


def check_band(vh: torch.Tensor, name: str, spatial_shape: Sequence[int] | None = None) -> int:
    """Validate a band field ``(B, D, *modes)`` (complex, D = 2 or 3); optionally against a grid.

    Returns:
        the number of spatial dimensions ``D``.

    Raises:
        ValueError: not a complex tensor of rank 4 / 5 with ``D`` channels, non-finite values, or
            ``modes`` larger than ``spatial_shape`` / of another length.
    """
    if not isinstance(vh, torch.Tensor):
        raise ValueError(f"`{name}` must be a torch.Tensor, got {type(vh).__name__}.")
    if not vh.is_complex():
        raise ValueError(f"`{name}` must be a complex band tensor (B, D, *modes) (see to_band), got dtype {vh.dtype}.")
    if vh.ndim not in (4, 5) or vh.shape[1] != vh.ndim - 2:
        raise ValueError(
            f"`{name}` must have shape (B, D, *modes) with D = 2 or 3 channels, one per axis, got {tuple(vh.shape)}."
        )
    if any(int(m) == 0 for m in vh.shape[2:]):
        raise ValueError(f"`{name}` has an empty mode axis, shape {tuple(vh.shape)}.")
    if spatial_shape is not None:
        spatial_shape = tuple(int(n) for n in spatial_shape)
        if len(spatial_shape) != vh.ndim - 2:
            raise ValueError(
                f"`spatial_shape` {spatial_shape} must have {vh.ndim - 2} entries for `{name}` of shape "
                f"{tuple(vh.shape)}."
            )
        if any(m > n for m, n in zip(vh.shape[2:], spatial_shape)):
            raise ValueError(
                f"`{name}` has modes {tuple(vh.shape[2:])}, more than the grid `spatial_shape` {spatial_shape}."
            )
    if not all_finite(vh):
        raise ValueError(f"`{name}` contains non-finite values; shape {tuple(vh.shape)}.")
    return vh.ndim - 2


def to_band(v: torch.Tensor, modes: int | Sequence[int]) -> torch.Tensor:
    """Fourier-series coefficients of the lowest ``modes`` frequencies of a periodic vector field.

    The orthogonal (L2 and metric) projection onto the band: :func:`from_band` of the result is the
    band-limited part of ``v``, and ``to_band(from_band(c, S), modes) == c`` for a band field ``c``.

    Args:
        v: real velocity ``(B, D, *S)``.
        modes: kept modes per axis (int or one per axis, ``<= S``); layout in the module docstring.

    Returns:
        complex ``(B, D, *modes)`` (complex64 for float32 / float16 / bfloat16, complex128 for float64).

    Raises:
        ValueError: ``v`` is not a finite ``(B, D, *S)`` field, or ``modes`` is invalid for ``S``.
    """
    check_vector_field(v, "v")
    modes = band_modes(modes, v.shape[2:])
    dims = tuple(range(2, v.ndim))
    work = compute_dtype(v.dtype)
    if v.shape[0] == 0:  # the FFT backends reject empty batches
        cdtype = torch.complex128 if work == torch.float64 else torch.complex64
        return torch.zeros((0, v.shape[1], *modes), dtype=cdtype, device=v.device)
    return _gather(torch.fft.fftn(v.to(work), dim=dims, norm="forward"), modes)


def from_band(vh: torch.Tensor, spatial_shape: Sequence[int]) -> torch.Tensor:
    """The real field of band coefficients on the grid ``spatial_shape`` (zero-padded inverse FFT).

    Args:
        vh: complex band field ``(B, D, *modes)``.
        spatial_shape: target grid ``S`` with ``S[d] >= modes[d]``.

    Returns:
        real ``(B, D, *S)`` in the real dtype of ``vh``.

    Raises:
        ValueError: ``vh`` is not a band field, or ``spatial_shape`` is smaller than its modes.
    """
    check_band(vh, "vh", spatial_shape)
    return _from_band(vh, tuple(int(n) for n in spatial_shape))


def _from_band(vh: torch.Tensor, size: tuple[int, ...]) -> torch.Tensor:
    dims = tuple(range(vh.ndim - len(size), vh.ndim))
    if vh.numel() == 0:
        return torch.zeros((*vh.shape[: -len(size)], *size), dtype=vh.real.dtype, device=vh.device)
    return torch.fft.irfftn(_scatter(vh, size), s=size, dim=dims, norm="forward")


def _energy_weight(metric: FluidMetric, modes: tuple[int, ...], size: tuple[int, ...], device, dtype):
    return _BandOperators.get(metric, modes, size, "spectral", device, dtype).lsym * math.prod(size)


def band_energy(vh: torch.Tensor, metric: FluidMetric, spatial_shape: Sequence[int]) -> torch.Tensor:
    """Kinetic energy ``(L v, v)`` of the full-resolution field of ``vh`` (Parseval on the band).

    Equal to ``metric.energy(from_band(vh, spatial_shape))`` without leaving the band.

    Args:
        vh: complex band field ``(B, D, *modes)``.
        metric: the :class:`FluidMetric`.
        spatial_shape: the grid ``S`` the band belongs to.

    Returns:
        real tensor ``(B,)``.
    """
    check_band(vh, "vh", spatial_shape)
    size = tuple(int(n) for n in spatial_shape)
    w = _energy_weight(metric, tuple(vh.shape[2:]), size, vh.device, vh.real.dtype)
    return ((vh.real.square() + vh.imag.square()) * w).flatten(1).sum(1)


def band_symbol(
    metric: FluidMetric, modes: Sequence[int], spatial_shape: Sequence[int], exponent: float = 1.0, device=None,
    dtype=None,
) -> torch.Tensor:
    """Real symbol of ``L^exponent`` on the band ``modes`` of the grid ``spatial_shape``, ``(*modes)``.

    The band restriction of :func:`~monai_igg.geodesic.spectral.metric_symbol` (the finite-difference symbol of
    :class:`FluidMetric` at each kept frequency), so ``from_band(c * band_symbol(metric, M, S, e), S)`` equals
    ``metric.apply(from_band(c, S), e)``. The unpaired entries of even axes are zero.

    Raises:
        ValueError: ``modes`` invalid for ``spatial_shape``.
    """
    size = tuple(int(n) for n in spatial_shape)
    modes = band_modes(tuple(modes), size)
    dtype = dtype or torch.get_default_dtype()
    sym = _BandOperators.get(metric, modes, size, "spectral", torch.device(device or "cpu"), torch.float64).lsym
    sym = sym.pow(float(exponent))
    sym = _without_unpaired(sym, modes)
    return sym.to(device=device, dtype=dtype)


def pad_band(vh: torch.Tensor, modes: Sequence[int]) -> torch.Tensor:
    """Zero-pad a centred band ``(..., *m)`` to ``(..., *modes)`` with ``modes >= m``: the same field.

    Raises:
        ValueError: ``modes`` of another length than the band's axes, or smaller than them.
    """
    modes = tuple(int(n) for n in modes)
    small = tuple(int(n) for n in vh.shape[vh.ndim - len(modes):])
    if len(modes) == 0 or len(modes) > vh.ndim - 1 or any(a > b for a, b in zip(small, modes)):
        raise ValueError(f"`modes` {modes} must be >= the band's modes {small}, one per axis.")
    if small == modes:
        return vh
    out = vh
    for d, (a, b) in enumerate(zip(small, modes)):
        # entry j of an axis with a modes holds k = j - a // 2, so it lands at j - a // 2 + b // 2
        axis, before = vh.ndim - len(modes) + d, b // 2 - a // 2
        out = torch.cat([_zeros_along(out, axis, before), out, _zeros_along(out, axis, b - a - before)], dim=axis)
    return out


class _BandOperators:
    """Fourier symbols of one (metric, modes, grid) on the band, cached: they are the per-step constants."""

    _cache: dict[tuple, _BandOperators] = {}

    def __init__(self, metric: FluidMetric, modes, size, derivative, device, real_dtype) -> None:
        dims = len(modes)
        lap = torch.zeros((), dtype=torch.float64)
        grads = []
        for d, (m, n) in enumerate(zip(modes, size)):
            theta = 2.0 * math.pi * (torch.arange(m, dtype=torch.float64) - m // 2) / n
            shape = [1] * dims
            shape[d] = -1
            # The finite-difference Laplacian symbol of FluidMetric at the full grid's frequency of
            # each kept mode: K on the band is exactly the full-resolution K restricted to the band.
            lap = lap + (2.0 - 2.0 * torch.cos(theta)).reshape(shape)
            grads.append((theta if derivative == "spectral" else torch.sin(theta)).reshape(shape))
        lsym = (metric.alpha * lap + metric.gamma).pow(metric.power)
        mask = torch.ones(modes, dtype=torch.float64)
        mask = _without_unpaired(mask, modes)
        cdtype = torch.complex128 if real_dtype == torch.float64 else torch.complex64
        self.lsym = lsym.expand(modes).to(device=device, dtype=real_dtype)
        self.ksym = (mask / lsym).to(device=device, dtype=real_dtype)
        # i * symbol of d/dx_d, (D, *modes), broadcast against (B, 1, D, *modes) spectra
        self.grad = torch.stack([1j * g.expand(modes) for g in grads]).to(device=device, dtype=cdtype)
        # 3K + 1 points per axis: products of two fields with |k| <= K alias only outside the band
        self.pad = _band_padding(modes)

    @classmethod
    def get(cls, metric, modes, size, derivative, device, dtype) -> _BandOperators:
        key = (metric.alpha, metric.gamma, metric.power, modes, size, derivative, torch.device(device), dtype)
        ops = cls._cache.get(key)
        if ops is None:
            if len(cls._cache) > 64:  # bounded: one entry per (grid, modes) a program uses
                cls._cache.clear()
            ops = cls._cache[key] = cls(metric, modes, size, derivative, device, dtype)
        return ops


def _coadjoint_band(c: torch.Tensor, ops: _BandOperators) -> torch.Tensor:
    """Band coefficients of ``ad*_v m = (Dv)^T m + (Dm) v + m div v`` for ``v`` = ``c``, ``m = L v``."""
    dims = c.shape[1]
    b = c.shape[0]
    m_hat = c * ops.lsym
    # [:, d, j] = d_d v_j and d_d m_j: one batched inverse FFT of all 2D + 2D^2 fields on the padded grid
    spectra = torch.cat(
        [
            c,
            m_hat,
            (c.unsqueeze(1) * ops.grad.unsqueeze(1)).flatten(1, 2),
            (m_hat.unsqueeze(1) * ops.grad.unsqueeze(1)).flatten(1, 2),
        ],
        dim=1,
    )
    # split, not four slices: a slice's backward fills a zero gradient of all 2D + 2D^2 fields, split's one concatenates
    v, m, dv, dm = _from_band(spectra, ops.pad).split([dims, dims, dims * dims, dims * dims], dim=1)
    dv = dv.reshape(b, dims, dims, *ops.pad)
    dm = dm.reshape(b, dims, dims, *ops.pad)
    div = torch.diagonal(dv, dim1=1, dim2=2).sum(-1).unsqueeze(1)  # (B, 1, *P)
    # [(Dv)^T m]_i = sum_j d_i v_j m_j ; [(Dm) v]_i = sum_d v_d d_d m_i
    adj = (dv * m.unsqueeze(1)).sum(2) + (dm * v.unsqueeze(2)).sum(1) + m * div
    grid_dims = tuple(range(2, adj.ndim))
    return _gather(torch.fft.fftn(adj, dim=grid_dims, norm="forward"), tuple(c.shape[2:]))


def _band_rhs(c: torch.Tensor, ops: _BandOperators) -> torch.Tensor:
    return -ops.ksym * _coadjoint_band(c, ops)


def _integrate_band(c0: torch.Tensor, ops: _BandOperators, num_steps: int, integrator: str) -> torch.Tensor:
    dt = 1.0 / num_steps
    out = [c0]
    c = c0
    for _ in range(num_steps):
        if integrator == "euler":
            c = c + dt * _band_rhs(c, ops)
        else:
            k1 = _band_rhs(c, ops)
            k2 = _band_rhs(c + 0.5 * dt * k1, ops)
            k3 = _band_rhs(c + 0.5 * dt * k2, ops)
            k4 = _band_rhs(c + dt * k3, ops)
            c = c + (dt / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
        out.append(c)
    return torch.stack(out, dim=1)


def shoot_band(
    vh: torch.Tensor,
    metric: FluidMetric,
    spatial_shape: Sequence[int],
    num_steps: int = 10,
    integrator: str = "rk4",
    derivative: str = "spectral",
) -> torch.Tensor:
    """Shoot the EPDiff geodesic of a band field entirely in the band (FLASH).

    One step costs a few FFTs of the zero-padded band (about ``3/2 * modes`` per axis), whatever
    the size of ``spatial_shape``; ``spatial_shape`` only sets the frequencies ``2 pi k / S`` of the modes.

    Args:
        vh: initial band velocity ``(B, D, *modes)``, complex (see :func:`to_band`).
        metric: :class:`FluidMetric` (``L``, ``K``); on the band its symbol at the grid's frequencies.
        spatial_shape: the full-resolution grid ``S`` (voxel units of the velocity).
        num_steps: T >= 1; ``dt = 1 / T``.
        integrator: ``"rk4"`` (default) or ``"euler"`` in time.
        derivative: ``"spectral"`` (``i k``, default; conserves the energy) or ``"central"`` (the
            central-difference symbol ``i sin k`` of the full-resolution integrators).

    Returns:
        band velocities at ``t_k = k / T``: complex ``(B, T+1, D, *modes)``; ``[:, 0]`` is ``vh``.

    Raises:
        ValueError: ``vh`` not a finite band field, ``spatial_shape`` smaller than ``modes`` or of the
            wrong length, ``num_steps < 1``, unknown ``integrator`` / ``derivative``, ``metric`` not a
            :class:`FluidMetric`.
        NonFiniteError: the geodesic became NaN / Inf (``vh`` too large for ``num_steps``).
    """
    check_band(vh, "vh", spatial_shape)
    if not isinstance(metric, FluidMetric):
        raise ValueError(f"`metric` must be a FluidMetric, got {type(metric).__name__}.")
    if isinstance(num_steps, bool) or not isinstance(num_steps, int) or num_steps < 1:
        raise ValueError(f"`num_steps` must be an integer >= 1, got {num_steps!r}.")
    if integrator not in BAND_INTEGRATORS:
        raise ValueError(f"`integrator` must be one of {BAND_INTEGRATORS}, got {integrator!r}.")
    if derivative not in BAND_DERIVATIVES:
        raise ValueError(f"`derivative` must be one of {BAND_DERIVATIVES}, got {derivative!r}.")
    size = tuple(int(n) for n in spatial_shape)
    modes = tuple(int(m) for m in vh.shape[2:])
    if vh.shape[0] == 0:
        return vh.unsqueeze(1).expand(0, num_steps + 1, *vh.shape[1:]).clone()
    vh = _without_unpaired(vh, modes)
    ops = _BandOperators.get(metric, modes, size, derivative, vh.device, vh.real.dtype)
    cs = _integrate_band(vh, ops, num_steps, integrator)
    if not all_finite(cs):
        finite = torch.isfinite(torch.view_as_real(cs.detach())).flatten(2).all(2).all(0)
        first = int((~finite).nonzero()[0, 0])
        raise NonFiniteError(
            f"shoot_band produced non-finite values, first at step {first} of {num_steps}: `vh` is too large "
            f"for `num_steps`={num_steps} (dt = {1.0 / num_steps:.3g}); use more steps or a smaller `vh`.",
            parameter="num_steps",
        )
    return cs
