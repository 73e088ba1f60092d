"""LDDMM by geodesic shooting: find ``v0`` such that ``s o phi_1^-1`` matches ``f``.

Minimises, for each pair of a batch independently,

    E(v0) = (L v0, v0) + || s o phi_1^-1 - f ||^2 / sigma^2

with autograd through :func:`shoot`, :func:`integrate` and :func:`warp`. The unknown is whitened,
``v0 = K^(1/2) w``, so the prior term is ``||w||^2`` and every Fourier mode of the unknown is equally
scaled (the Sobolev-gradient trick); on top of it, by default:

- one grid, the image's: the whitened, band-limited unknown makes the first iterations move the smooth part of
  ``v0`` already, and a coarse-to-fine pyramid (``levels > 1``: each side halved, the metric rescaled to each grid,
  ``v0`` carried to the next grid by Fourier interpolation) measured no better and up to 3.6x slower (see
  ``levels`` in :func:`register`);
- band-limited unknown: only the Fourier modes of ``w`` that ``K^(1/2)`` does not damp below 1 % are
  optimised (:func:`~monai_igg.geodesic.registration_schedule.default_modes`);
- L-BFGS with a strong Wolfe line search whose trial points are kept inside the integrator's stable
  range (see :mod:`~monai_igg.geodesic.optimizers`), stopped when an iteration gains less than ``tol``; from
  ``v0 = 0`` its first trial is the ``v0`` of largest speed :data:`FIRST_TRIAL_VOXELS` (1 voxel) along ``-grad``;
- a CFL rule for the time grid: ``T = ceil(max|v0| / courant)`` steps, so that no step moves a particle
  more than ``courant`` voxels (1.5 for RK4, 2 for FLASH, 0.5 for Euler and the semi-Lagrangian scheme:
  :data:`~monai_igg.geodesic.registration_schedule.COURANT_BY_METHOD`); re-evaluated at every energy evaluation;
- a metric that follows the image size (when ``metric`` is None,
  :func:`~monai_igg.geodesic.registration_schedule.default_metric`): a kernel whose length is a fixed fraction of
  the field of view, and a prior whose balance with the image term does not change with the resolution;
- a folded result (``min det D phi_1 <= 0``) is registered again with half the Courant number and,
  when the metric was chosen by the rule, a 4x wider ``alpha``, at most ``fold_retries`` times; what was
  done is listed in ``RegistrationResult.retries``;
- large grids (>= 2^20 voxels) are shot under activation checkpointing, so autograd keeps a few fields
  per block of time steps instead of every intermediate of every step;
- ``method="flash"`` (the default): the unknown is band-limited already, so each trial geodesic is shot on its band
  (:func:`~monai_igg.geodesic.flash.shoot_band`, the full-resolution model restricted to the band) and its
  flow integrated on the smallest grid that holds the band twice over; only the warp runs at full resolution. Its
  band, when ``modes`` is None, holds the modes that ``K^(1/2)`` passes at >= 20 % of its gain (17 per axis at 64^3,
  15-17 at any size under the kernel's size rule), where RK4's unknown keeps those at >= 1 %.
  A level whose zero-padded band exceeds :data:`BAND_GRID_FRACTION` of its grid, or with fewer than
  :data:`MIN_BAND_VOXELS` voxels (2D grids below about 180^2, 3D below 32^3), is registered exactly as with ``"rk4"``
  instead, where the band would cost more. The result
  (velocities, maps, DetJac) is shot from the final ``v0`` by the level's method; ``RegistrationResult.method``
  says which.

Adam (``optimizer="adam"``, the previous default, or whenever ``lr`` is given) stays available. A too
large ``lr`` or a too small ``sigma`` can make it diverge: the optimisation stops at the first non-finite
energy or gradient with a :class:`NonFiniteError` naming the argument to change, instead of iterating on
NaN. float16 / bfloat16 images are registered in float32 and the fields returned in the images' dtype;
an empty batch returns empty fields without iterating.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field, replace

import torch
import torch.nn.functional as F
from torch.utils.checkpoint import checkpoint as _checkpoint

from ._checks import EnergyDriftWarning, NonFiniteError, check_finite, check_image, check_positive, compute_dtype
from .differential import jacobian_determinant
from .epdiff import BAND_SHOOTING_METHODS, FLASH_MODEL_DERIVATIVE, SHOOTING_METHODS, _max_norm, shoot
from .flash import _band_padding, _from_band, _gather, band_energy, band_symbol, shoot_band, to_band
from .flow import integrate
from .interpolation import compose, warp
from .metric import FluidMetric
from .optimizers import Diverged, TrialRejected, minimize_adam, minimize_lbfgs
from .registration_schedule import (
    COURANT_BY_METHOD,
    FLASH_MODES_RTOL,
    MAX_STEPS,
    MIN_STEPS,
    STABLE_DISPLACEMENT_PER_STEP,
    BandLimited,
    cfl_num_steps,
    check_modes,
    default_metric,
    fft_size,
    level_metric,
    level_modes,
    level_shapes,
    resample_velocity,
)

__all__ = ["register", "RegistrationResult", "registration_energy", "OPTIMIZERS"]

OPTIMIZERS = ("lbfgs", "adam")
# Grids from this many voxels on are shot under checkpointing by default (128^3 is 2^21).
CHECKPOINT_VOXELS = 2**20
#: default ``tol`` of L-BFGS (see :func:`register`)
LBFGS_TOL = 3e-3
#: from ``v0 = 0``, the largest speed (voxels) of the first L-BFGS trial ``v0``
FIRST_TRIAL_VOXELS = 1.0


@dataclass
class RegistrationResult:
    """Output of :func:`register`.

    Attributes:
        v0: initial velocity ``(B, D, *S)``.
        velocities: geodesic ``(B, T+1, D, *S)``.
        phi: displacements of ``phi_t`` ``(B, T+1, D, *S)``.
        phi_inv: displacements of ``phi_t^-1`` ``(B, T+1, D, *S)``.
        warped: ``source o phi_1^-1`` ``(B, C, *S)``.
        detjac: Jacobian determinant of ``phi_1`` ``(B, 1, *S)``.
        loss_history: total energy (summed over the batch) of every evaluated point, levels in order,
            each level ending with its final energy (a level's ``evaluations[i] - rejected[i]`` points, then
            that energy).
        energy: final ``(L v0, v0)`` per pair ``(B,)``.
        image_error: final ``||s o phi_1^-1 - f||^2`` per pair ``(B,)``.
        num_steps: time steps T of the returned geodesic.
        metric: the metric of the returned geodesic (the rule's choice, or after a fold retry).
        iterations: optimiser iterations per level (coarsest first; retries appended).
        evaluations: energy evaluations per level (line-search trials included).
        rejected: trial points per level that the line search was refused (beyond the integrator's range).
        converged: the last level stopped on ``tol`` / ``patience`` rather than on ``max_iter``.
        retries: one line per fold retry: what was changed.
        modes: Fourier modes per axis of the unknown on the finest grid.
        method: how the result was shot: ``"flash"`` (on the band ``modes``) or the full-resolution method
            (``method="flash"`` is shot at full resolution where its band does not pay).
    """

    v0: torch.Tensor
    velocities: torch.Tensor
    phi: torch.Tensor
    phi_inv: torch.Tensor
    warped: torch.Tensor
    detjac: torch.Tensor
    loss_history: list = field(default_factory=list)
    energy: torch.Tensor | None = None
    image_error: torch.Tensor | None = None
    num_steps: int = 0
    metric: FluidMetric | None = None
    iterations: list = field(default_factory=list)
    evaluations: list = field(default_factory=list)
    rejected: list = field(default_factory=list)
    converged: bool = False
    retries: list = field(default_factory=list)
    modes: tuple = ()
    method: str = ""


def _final_inverse_checkpointed(v0: torch.Tensor, metric: FluidMetric, num_steps: int, method: str, block: int):
    """Displacement of ``phi_1^-1`` with the geodesic shot in checkpointed blocks of ``block`` steps.

    EPDiff is quadratic and homogeneous, so ``k`` steps of ``dt = 1 / T`` from ``v`` are exactly
    ``shoot(v * k / T, num_steps=k) * T / k``; the inverse map follows the recurrence of :func:`integrate`
    (mirrored Heun step, then composition), so both give the same numbers up to rounding.
    """

    def run_block(v: torch.Tensor, u_inv: torch.Tensor, k: int):
        vs = (shoot(v * (k / num_steps), metric, num_steps=k, method=method) * (num_steps / k)).unbind(1)
        dt = 1.0 / num_steps
        for j in range(k):
            v_a, v_b = vs[j], vs[j + 1]
            back = -0.5 * dt * (v_b + warp(v_a, -dt * v_b))
            u_inv = compose(u_inv, back)
        return vs[-1], u_inv

    v, u_inv = v0, torch.zeros_like(v0)
    for start in range(0, num_steps, block):
        k = min(block, num_steps - start)
        v, u_inv = _checkpoint(run_block, v, u_inv, k, use_reentrant=False)
    return u_inv


def registration_energy(
    v0: torch.Tensor,
    source: torch.Tensor,
    target: torch.Tensor,
    metric: FluidMetric,
    sigma: float,
    num_steps: int,
    method: str,
    checkpoint: int = 0,
    modes: Sequence[int] | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Per-pair terms of the LDDMM energy.

    Args:
        v0: initial velocity ``(B, D, *S)``.
        source, target: images ``(B, C, *S)``.
        metric: the :class:`FluidMetric`.
        sigma: noise level of the image term.
        num_steps: time steps T.
        method: shooting method (``"euler"`` or ``"rk4"`` when checkpointed; ``"flash"``: on the band ``modes``,
            which must hold ``v0``, with the flow on the grid :func:`flow_grid` and the warp at full resolution).
        checkpoint: 0 shoots in one graph; ``k >= 1`` recomputes the geodesic in blocks of ``k`` steps
            during the backward pass (memory of a few fields per block instead of every intermediate).
        modes: the band of ``v0`` for ``method="flash"`` (one int per axis).

    Returns:
        ``(total, prior, image_error)``, each ``(B,)``: ``total = prior + image_error / sigma^2``.
    """
    if method in BAND_SHOOTING_METHODS:
        if modes is None:
            raise ValueError(f"`modes` (the band of v0) is required for method={method!r}.")
        u_inv = _band_inverse(to_band(v0, modes), metric, tuple(v0.shape[2:]), num_steps)
    elif checkpoint:
        u_inv = _final_inverse_checkpointed(v0, metric, num_steps, method, int(checkpoint))
    else:
        # phi_1^-1 alone: the forward map would cost half of the flow and is not used
        vs = shoot(v0, metric, num_steps=num_steps, method=method)
        u_inv = integrate(vs, forward=False, last_only=True)[1][:, -1]
    return _energy_terms(metric.energy(v0), source, target, u_inv, sigma)


def _energy_terms(prior, source, target, u_inv, sigma) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``(total, prior, image_error)`` of :func:`registration_energy` from the prior and the displacement of
    ``phi_1^-1``."""
    image_error = (warp(source, u_inv) - target).square().flatten(1).sum(1)
    return prior + image_error / sigma**2, prior, image_error


def _band_inverse(c0: torch.Tensor, metric: FluidMetric, size: tuple, num_steps: int) -> torch.Tensor:
    """Displacement of ``phi_1^-1`` ``(B, D, *size)`` of the band geodesic from ``c0``: shot on the band, its flow on
    :func:`flow_grid`, Fourier-interpolated to ``size``."""
    modes = tuple(int(m) for m in c0.shape[2:])
    cs = shoot_band(c0, metric, size, num_steps=num_steps, derivative=FLASH_MODEL_DERIVATIVE)
    return integrate(cs, spatial_size=size, forward=False, grid_size=flow_grid(modes, size), last_only=True)[1][:, -1]


def _band_energy(c0, source, target, metric, sigma, num_steps) -> torch.Tensor:
    """:func:`registration_energy`'s ``total`` ``(B,)`` for ``method="flash"`` with ``v0`` given by its band ``c0``
    (the prior by Parseval on the band: no full-resolution transform of ``v0``)."""
    size = tuple(int(n) for n in source.shape[2:])
    u_inv = _band_inverse(c0, metric, size, num_steps)
    return _energy_terms(band_energy(c0, metric, size), source, target, u_inv, sigma)[0]


def _register_padded(source, target, v0_init, levels, kwargs: dict) -> RegistrationResult:
    """:func:`register` ``(fft_pad=True)``: on the grid padded to :func:`fft_size`, the fields cropped back."""
    spatial = tuple(int(n) for n in source.shape[2:])
    lv = 1 if levels is None else levels
    multiple = 2 ** (lv - 1) if isinstance(lv, int) and not isinstance(lv, bool) and lv >= 1 else 1
    padded = tuple(fft_size(n, multiple) for n in spatial)
    if padded == spatial:
        return register(source, target, v0_init=v0_init, levels=levels, **kwargs)
    pad: list[int] = []
    for n, m in reversed(list(zip(spatial, padded))):  # F.pad lists the last axis first
        pad += [0, m - n]
    work = compute_dtype(source.dtype) if source.is_floating_point() else torch.float32
    src, tgt = (F.pad(x.to(work), pad, mode="replicate") for x in (source, target))
    if v0_init is not None:
        expected = (source.shape[0], len(spatial), *spatial)
        if not isinstance(v0_init, torch.Tensor) or tuple(v0_init.shape) != expected:
            shape = tuple(v0_init.shape) if isinstance(v0_init, torch.Tensor) else type(v0_init).__name__
            raise ValueError(f"`v0_init` must have shape {expected} (the images' grid), got {shape}.")
    init = None if v0_init is None else F.pad(v0_init, pad)
    res = register(src, tgt, v0_init=init, levels=levels, **kwargs)
    crop = (..., *(slice(0, n) for n in spatial))
    fields = {k: getattr(res, k)[crop].contiguous() for k in ("v0", "velocities", "phi", "phi_inv", "warped", "detjac")}
    return replace(res, **fields)


def flow_grid(modes: Sequence[int], spatial_shape: Sequence[int]) -> tuple[int, ...]:
    """The grid on which ``method="flash"`` integrates a band's flow: twice the modes per axis (even, so that the
    band stays below its Nyquist frequency), at most the image grid."""
    return tuple(min(int(n), 2 * int(m)) for m, n in zip(modes, spatial_shape))


def _band_of(band_modes: tuple, shape: tuple) -> tuple[int, ...]:
    """The modes of a level's unknown as a FLASH band: an even full axis drops its unpaired Nyquist bin."""
    return tuple(n - 1 if m == n and n % 2 == 0 and n > 1 else m for m, n in zip(band_modes, shape))


#: a band step transforms 2D + 2D^2 fields on its zero-padded grid where a full-resolution step transforms 2D on
#: the image grid, so the band pays only on a much smaller grid. Measured per registration (1 thread): at a padded /
#: image ratio of 0.018 (257 x 221, 21 modes) 4.3x faster, 0.0625 (128^2) 1.2-1.5x, 0.125 (64^3, 21 modes) 2x; at
#: 0.24 (64^3, 25 modes) no faster, and at 0.25 (64^2, 21 modes) 1.6x slower
BAND_GRID_FRACTION = 0.125
#: grids of fewer voxels are shot at full resolution: there a step costs the operations' overhead more than their
#: FFTs, and a band step has about four times as many operations. Measured (1 thread): 64^2 with 13 modes, padded to a
#: tenth of the grid, 0.82 s against 0.56 s; 128^2 with the 14 % band (19 modes) 1.3x faster but with a 5 % larger
#: error of phi_1^-1 on the demo pairs; 32^3 with 11 modes 2.35 s against 3.25 s at the same residual
MIN_BAND_VOXELS = 2**15


def _shoots_on_band(method: str, modes: tuple, shape: tuple) -> bool:
    """Whether ``method="flash"`` shoots a level on its band (a grid of at least :data:`MIN_BAND_VOXELS` voxels and a
    padded band of at most :data:`BAND_GRID_FRACTION` of it) or at full resolution."""
    if method not in BAND_SHOOTING_METHODS or math.prod(shape) < MIN_BAND_VOXELS:
        return False
    return math.prod(_band_padding(modes)) <= BAND_GRID_FRACTION * math.prod(shape)


def _level_method(method: str, modes: tuple, shape: tuple) -> str:
    """The shooting method of one level: ``"flash"`` becomes full-resolution ``"rk4"`` where its band does not pay."""
    if method in BAND_SHOOTING_METHODS and not _shoots_on_band(method, modes, shape):
        return "rk4"
    return method


def _level_band(method: str, requested: tuple | None, metric: FluidMetric, shape: tuple) -> tuple[tuple, str]:
    """The unknown's modes and the shooting method of one level.

    ``"flash"`` without ``modes`` takes the band of :data:`~monai_igg.geodesic.registration_schedule.FLASH_MODES_RTOL`
    where that band pays (:func:`_shoots_on_band`); elsewhere the level is shot by full-resolution RK4 with the
    unknown of the 1 % rule, exactly as ``method="rk4"``. Other methods, and given ``modes``, keep their band.
    """
    if method in BAND_SHOOTING_METHODS and requested is None:
        modes = level_modes(None, metric, shape, rtol=FLASH_MODES_RTOL)
        if _shoots_on_band(method, _band_of(modes, shape), shape):
            return modes, method
        return level_modes(None, metric, shape), "rk4"
    modes = level_modes(requested, metric, shape)
    return modes, _level_method(method, _band_of(modes, shape), shape)


def register(
    source: torch.Tensor,
    target: torch.Tensor,
    metric: FluidMetric | None = None,
    num_steps: int | None = None,
    sigma: float = 0.05,
    max_iter: int | None = None,
    method: str = "flash",
    lr: float | None = None,
    v0_init: torch.Tensor | None = None,
    tol: float | None = None,
    patience: int = 20,
    progress: bool = False,
    optimizer: str | None = None,
    levels: int | None = None,
    modes: int | Sequence[int] | None = None,
    courant: float | None = None,
    max_steps: int = MAX_STEPS,
    fold_retries: int = 2,
    checkpoint: bool | int | None = None,
    fft_pad: bool = False,
) -> RegistrationResult:
    """LDDMM registration by geodesic shooting for a batch of pairs (see the module docstring).

    Args:
        source: template images ``s``, ``(B, C, *S)``.
        target: target images ``f``, ``(B, C, *S)``.
        metric: :class:`FluidMetric` of the prior on the grid ``S``; None: the size rule, the paper's
            ``FluidMetric(3, 1, 3)`` of a 64-voxel side carried to ``S``: with ``f = max(1, max(S) / 64)``, a kernel
            ``f`` times as long (``alpha / gamma = 3 f^2``) and ``L`` weighing ``f^-2`` as much, which keeps the
            prior's balance with the image term (:func:`~monai_igg.geodesic.registration_schedule.default_metric`).
        num_steps: time steps T of the geodesic; None: the CFL rule ``T = ceil(max|v0| / courant)``
            clamped to ``[3, max_steps]``, evaluated for every trial ``v0``.
        sigma: noise level of the image term (intensity units); smaller trusts the images more.
        max_iter: optimiser iterations per level; None: 100 for L-BFGS, 150 for Adam.
        method: shooting method, see :func:`shoot`. ``"flash"`` (the default) shoots the trial geodesics on the
            unknown's band where the band's padded grid is at most :data:`BAND_GRID_FRACTION` of the image grid and
            the grid has at least :data:`MIN_BAND_VOXELS` voxels, which makes an iteration's cost follow the band, not
            the grid, and by full-resolution ``"rk4"`` elsewhere (see the module docstring). On the 3D demo and
            B-spline pairs of ``benchmarks/registration.py`` the band gave the residual of ``"rk4"`` (within 1.2 %)
            or a lower one in 2-6x less time; 2D grids below about 180^2 are shot by ``"rk4"``.
        lr: Adam learning rate on the whitened unknown ``w = L^(1/2) v0``; giving it selects Adam when
            ``optimizer`` is None. None: 0.05.
        v0_init: optional finite initial ``v0`` ``(B, D, *S)``.
        tol: convergence: L-BFGS stops when 5 iterations lower the energy by less than ``5 tol`` times the
            level's unregistered energy ``||s - f||^2 / sigma^2``; Adam when the best energy has not improved
            by ``tol`` (relative) for ``patience`` iterations. None: 3e-3 (L-BFGS), 1e-6 (Adam). (On the demo
            and B-spline pairs of ``benchmarks/registration.py`` and on pairs of other seeds, 3e-3 gave the residual
            and the error of ``phi_1^-1`` of 1e-4 within 2 % in 1.1-5x less time; on the 6-voxel 64^2 pairs the
            longer runs of 1e-4 folded, and their retry with a wider kernel ended further from the true map.)
        patience: Adam iterations without improvement before stopping.
        progress: show a tqdm progress bar with the current energy.
        optimizer: ``"lbfgs"`` or ``"adam"``; None: ``"adam"`` if ``lr`` is given, else ``"lbfgs"``.
        levels: coarse-to-fine pyramid levels (1: the image's grid only); None: 1. ``default_levels(S)`` gives
            the pyramid that halves the grid while its smallest side stays >= 32. Against that pyramid, on 25 demo
            and B-spline pairs of 64^2 to 257 x 221 and 64^3, one level's residual and error of ``phi_1^-1`` were
            lower or within 5 % on every pair and 1.2-3.8x lower in residual on the largest deformations, in
            1.2-3.6x less time on 23 pairs (``docs/performance.md``).
        modes: Fourier modes per axis of the unknown on the finest grid (an int or one per axis, made odd;
            >= the side: all); None: the modes ``K^(1/2)`` passes at >= 1 % of its gain, and for a level shot on
            its band (``"flash"``) those at >= 20 % (:data:`~monai_igg.geodesic.registration_schedule.FLASH_MODES_RTOL`:
            17 per axis at 64^3).
        courant: voxels per time step of the CFL rule (used when ``num_steps`` is None); None: the integrator's
            entry of :data:`~monai_igg.geodesic.registration_schedule.COURANT_BY_METHOD` (1.5 for ``"rk4"``, 2 for
            ``"flash"``, 0.5 for ``"euler"`` and ``"lagrangian"``).
        max_steps: most time steps of the CFL rule.
        fold_retries: how often a folded result is registered again with half the Courant number (when
            ``num_steps`` is None) and a 4x ``alpha`` (when ``metric`` is None); 0 returns it as it is.
        checkpoint: shoot under activation checkpointing: True (blocks of ``ceil(sqrt(T))`` steps), an
            int (the block length) or False; None: when the grid has >= 2^20 voxels.
        fft_pad: pad the grid at its high end (the border replicated; ``v0_init`` with zeros) to a size whose FFTs
            are fast (:func:`~monai_igg.geodesic.registration_schedule.fft_size`, a multiple of
            ``2^(levels - 1)``), register there and crop every field back to ``S``. Sizes with large prime factors
            make every FFT slow: a 257 x 221 slice took 3.3 s instead of 7.6 s, with the residual 0.289 instead
            of 0.285. The result is the geodesic of the padded torus: ``energy`` and ``image_error`` include the
            margin, and ``shoot(result.v0)`` on ``S`` is not the same path.

    Returns:
        :class:`RegistrationResult` (tensors detached; fields in the dtype of ``source``, float32 for
        integer images; ``energy`` and ``image_error`` float32 for float16 / bfloat16 images).

    Raises:
        ValueError: shapes of source and target differ, non-finite images, empty channel or spatial
            axis, ``sigma <= 0``, ``max_iter < 1``, ``lr <= 0``, unknown method or optimizer, bad
            ``v0_init``, ``levels``, ``modes``, ``courant``, ``max_steps``, ``fold_retries`` or
            ``checkpoint`` (e.g. with ``method="lagrangian"``, whose steps do not split into blocks).
        NonFiniteError: (a ``ValueError``) ``1 / sigma^2`` overflows the dtype (``parameter ==
            "sigma"``), or the energy or its gradient became NaN / Inf: at the starting point, ``sigma``
            is too small or the images too large (or ``v0_init`` does not shoot, ``parameter ==
            "v0_init"``, or the metric's ``alpha`` / ``gamma`` is so large or small that its symbol leaves the
            dtype, ``parameter == "alpha"`` / ``"gamma"``); after Adam steps, ``lr`` is too large (``parameter ==
            "lr"``, v0 grew beyond the image) or the time grid too coarse for the iterate (``parameter ==
            "num_steps"``).
            L-BFGS backtracks from such trial points instead.

    Warns:
        EnergyDriftWarning: the final geodesic does not conserve its energy (see :func:`shoot`).
    """
    check_image(source, "source")
    check_image(target, "target", spatial_shape=tuple(source.shape[2:]))
    if source.shape != target.shape:
        raise ValueError(f"`source` {tuple(source.shape)} and `target` {tuple(target.shape)} must have the same shape.")
    check_finite(source, "source")
    check_finite(target, "target")
    if fft_pad:
        return _register_padded(source, target, v0_init, levels, dict(
            metric=metric, num_steps=num_steps, sigma=sigma, max_iter=max_iter, method=method, lr=lr, tol=tol,
            patience=patience, progress=progress, optimizer=optimizer, modes=modes, courant=courant,
            max_steps=max_steps, fold_retries=fold_retries, checkpoint=checkpoint))
    check_positive(sigma, "sigma")
    if metric is not None and not isinstance(metric, FluidMetric):
        raise ValueError(f"`metric` must be a FluidMetric or None, got {type(metric).__name__}.")
    if optimizer is None:
        optimizer = "adam" if lr is not None else "lbfgs"
    if optimizer not in OPTIMIZERS:
        raise ValueError(f"`optimizer` must be one of {OPTIMIZERS}, got {optimizer!r}.")
    if max_iter is None:
        max_iter = 100 if optimizer == "lbfgs" else 150
    if isinstance(max_iter, bool) or not isinstance(max_iter, int) or max_iter < 1:
        raise ValueError(f"`max_iter` must be an integer >= 1, got {max_iter!r}.")
    lr = 0.05 if lr is None else lr
    check_positive(lr, "lr")
    tol = (LBFGS_TOL if optimizer == "lbfgs" else 1e-6) if tol is None else tol
    check_positive(tol, "tol")
    if method not in SHOOTING_METHODS + BAND_SHOOTING_METHODS:
        raise ValueError(f"`method` must be one of {SHOOTING_METHODS + BAND_SHOOTING_METHODS}, got {method!r}.")
    if num_steps is not None and (isinstance(num_steps, bool) or not isinstance(num_steps, int) or num_steps < 1):
        raise ValueError(f"`num_steps` must be None or an integer >= 1, got {num_steps!r}.")
    if courant is not None:
        check_positive(courant, "courant")
    if isinstance(max_steps, bool) or not isinstance(max_steps, int) or max_steps < MIN_STEPS:
        raise ValueError(f"`max_steps` must be an integer >= {MIN_STEPS}, got {max_steps!r}.")
    if isinstance(fold_retries, bool) or not isinstance(fold_retries, int) or fold_retries < 0:
        raise ValueError(f"`fold_retries` must be an integer >= 0, got {fold_retries!r}.")
    spatial = tuple(int(s) for s in source.shape[2:])
    if levels is None:
        levels = 1
    if isinstance(levels, bool) or not isinstance(levels, int) or levels < 1:
        raise ValueError(f"`levels` must be None or an integer >= 1, got {levels!r}.")
    if 2 ** (levels - 1) > min(spatial):
        raise ValueError(f"`levels`={levels} halves the grid {spatial} below one voxel.")
    requested_modes = check_modes(modes, spatial)
    if checkpoint is None:
        # a band geodesic's graph is small: nothing to checkpoint
        # a band level's graph is small; "flash" checkpoints the levels it shoots at full resolution
        checkpoint = math.prod(spatial) >= CHECKPOINT_VOXELS and method != "lagrangian"
    if isinstance(checkpoint, bool):
        block = -1 if checkpoint else 0  # -1: chosen from T below
    elif isinstance(checkpoint, int) and checkpoint >= 1:
        block = checkpoint
    else:
        raise ValueError(f"`checkpoint` must be None, a bool or an integer >= 1, got {checkpoint!r}.")
    if block and method == "lagrangian":
        raise ValueError("`checkpoint` needs method 'euler', 'rk4' or 'flash': the 'lagrangian' steps do not split "
                         "into blocks.")

    out_dtype = source.dtype if source.is_floating_point() else torch.float32
    dtype = compute_dtype(out_dtype)
    source = source.to(dtype)
    target = target.to(dtype)
    sigma2 = float(sigma) ** 2
    finfo = torch.finfo(dtype)
    # Checked up front: the weight would be inf in `dtype` and every iteration NaN.
    if sigma2 == 0.0 or 1.0 / sigma2 > finfo.max:
        raise NonFiniteError(
            f"`sigma`={sigma!r} is too small for {dtype}: the image weight 1 / sigma^2 overflows "
            f"(largest {dtype} is {finfo.max:.3g}); use sigma >= {2.0 / math.sqrt(finfo.max):.3g}.",
            parameter="sigma",
        )
    dims = source.ndim - 2
    vshape = (source.shape[0], dims, *spatial)
    if v0_init is not None:
        if not isinstance(v0_init, torch.Tensor) or tuple(v0_init.shape) != vshape:
            got = tuple(v0_init.shape) if isinstance(v0_init, torch.Tensor) else type(v0_init).__name__
            raise ValueError(f"`v0_init` must have shape {vshape}, got {got}.")
        check_finite(v0_init, "v0_init")
        v0 = v0_init.to(dtype)
    else:
        v0 = torch.zeros(vshape, dtype=dtype, device=source.device)
    auto_metric = metric is None
    fine_metric = default_metric(spatial) if auto_metric else metric
    state = {"num_steps": num_steps or MIN_STEPS, "v_max": 0.0, "zero_start": True}

    def metric_range() -> tuple[str, str] | None:
        """(why, the argument to change) when the metric's symbol leaves ``dtype`` on this grid, else None."""
        sym = fine_metric.symbol(spatial, 1.0, dtype=torch.float64)  # exact: the float64 pow of the base symbol
        lo, hi = float(sym.min()), float(sym.max())
        if hi > finfo.max:  # the largest entry is (alpha * 4 D + gamma)^power: alpha dominates it
            return f"reaches {hi:.3g}, beyond the largest {dtype} {finfo.max:.3g}", "alpha"
        if lo < finfo.tiny:  # the smallest entry is gamma^power, at frequency 0
            return f"falls to {lo:.3g}, below the smallest normal {dtype} {finfo.tiny:.3g} (K overflows)", "gamma"
        return None

    def diverged(err: Diverged, level_steps: str) -> NonFiniteError:
        iteration, what = err.iteration, err.what
        if iteration == 0 and what == "geodesic":
            # A zero v0 shoots finitely under a metric representable in `dtype`: what failed is the metric (an
            # extreme alpha) or, from a non-zero start, that start; a message naming `v0_init` when none was
            # given would send the user after the wrong argument.
            bad_metric = metric_range()
            if bad_metric is not None or state["zero_start"]:
                m = fine_metric
                why, name = bad_metric or ("leaves its range", "alpha")
                return NonFiniteError(
                    f"non-finite geodesic at iteration 0{' from v0 = 0' if state['zero_start'] else ''}: the "
                    f"metric's `alpha`={m.alpha:g} (gamma={m.gamma:g}, power={m.power:g}) is out of range for "
                    f"{dtype}: the symbol of L = (-alpha Lap + gamma)^power on the grid {spatial} {why}; use a "
                    f"`{name}` of moderate size (the paper's FluidMetric(alpha=3, gamma=1, power=3), or "
                    f"metric=None for the size rule).",
                    parameter=name,
                )
            start = "`v0_init`" if v0_init is not None else "the starting v0 (carried from the previous level)"
            return NonFiniteError(
                f"non-finite geodesic at iteration 0: {start} is too large or too rough for "
                f"`num_steps`={level_steps}.",
                parameter="v0_init",
            )
        if iteration == 0:
            # With a finite geodesic before any step, only the image term / sigma^2 can overflow.
            return NonFiniteError(
                f"non-finite {what} at iteration 0: the image term ||s o phi^-1 - f||^2 / sigma^2 overflows "
                f"{dtype}; increase `sigma` (got {sigma!r}) or rescale the image intensities.",
                parameter="sigma",
            )
        v_max = state["v_max"]
        # Adam moves each whitened coordinate by about `lr` per step: a v0 larger than the image can
        # only come from too long steps; a modest one that still diverges is too rough for the time grid.
        if not v_max <= max(spatial):
            return NonFiniteError(
                f"non-finite {what} at iteration {iteration}: the Adam steps (`lr`={lr!r}) moved v0 to "
                f"max |v0| = {v_max:.4g} voxels, larger than the image; lower `lr`.",
                parameter="lr",
            )
        return NonFiniteError(
            f"non-finite {what} at iteration {iteration}: the geodesic of v0 (max |v0| = {v_max:.4g} voxels) "
            f"diverged with `num_steps`={level_steps}; use more `num_steps`, a smoother metric (larger alpha / "
            f"power) or a larger `sigma` (got {sigma!r}).",
            parameter="num_steps",
        )

    def steps_for(v: torch.Tensor, cfl: float) -> int:
        return num_steps if num_steps is not None else cfl_num_steps(v, cfl, MIN_STEPS, max_steps)

    def level_courant(lvl_method: str, factor: float) -> float:
        """The Courant number of a level shot by ``lvl_method`` (a "flash" level below the band's floor is "rk4"),
        times ``factor`` (halved by every fold retry)."""
        return (COURANT_BY_METHOD[lvl_method] if courant is None else float(courant)) * factor

    def block_for(steps: int) -> int:
        return block if block > 0 else (math.ceil(math.sqrt(steps)) if block < 0 else 0)

    def optimise(v_start: torch.Tensor, lvl_metric: FluidMetric, shape: tuple, src, tgt, factor: float):
        """One level: returns (v0, trace, modes)."""
        state["zero_start"] = not bool(v_start.any())
        # "flash" where the band pays, full-resolution RK4 (the same model) where it does not
        band_modes, lvl_method = _level_band(method, requested_modes, lvl_metric, shape)
        cfl = level_courant(lvl_method, factor)
        band = BandLimited(shape, band_modes)
        flash_modes = _band_of(band.modes, shape)
        x = band.to_band(lvl_metric.apply(v_start, 0.5)).detach().clone().requires_grad_(True)
        # Trial points beyond what the integrator resolves are rejected before integrating them.
        cap = cfl * max_steps if num_steps is None else STABLE_DISPLACEMENT_PER_STEP[lvl_method] * num_steps

        on_band = lvl_method in BAND_SHOOTING_METHODS
        if on_band:
            # v0 = K^(1/2) U y has the band coefficients of y's own series times K^(1/2)'s symbol: the trial v0 is
            # differentiated on the band only (5 full-size transforms and their backward per evaluation fewer; one
            # inverse transform without autograd remains, for its speed)
            half = band_symbol(lvl_metric, flash_modes, shape, -0.5, device=x.device, dtype=x.dtype) / band.gain
            grid_dims = tuple(range(2, x.ndim))

        def energy(y: torch.Tensor) -> torch.Tensor:
            if on_band:
                c0 = _gather(torch.fft.fftn(y, dim=grid_dims, norm="forward"), flash_modes) * half
                with torch.no_grad():
                    v = _from_band(c0, shape)  # for its speed only
            else:
                v = lvl_metric.apply(band.to_field(y), -0.5)
            speed = _max_norm(v)
            state["v_max"] = speed
            if optimizer == "lbfgs" and not speed <= cap:
                raise TrialRejected(f"max|v0| = {speed:.3g} > {cap:.3g}")
            steps = steps_for(v, cfl)
            state["num_steps"] = steps
            with warnings.catch_warnings():  # intermediate iterates may drift; only the result warns
                warnings.simplefilter("ignore", EnergyDriftWarning)
                if on_band:
                    total = _band_energy(c0, src, tgt, lvl_metric, sigma, steps)
                else:
                    total, _, _ = registration_energy(v, src, tgt, lvl_metric, sigma, steps, lvl_method,
                                                      block_for(steps), modes=flash_modes)
            return total.sum()

        try:
            if optimizer == "lbfgs":
                # tol is relative to the unregistered mismatch of the level, not to the level's starting
                # energy: a fine level that starts from the coarse solution must not iterate longer.
                unregistered = float((src - tgt).square().sum()) / sigma2

                def first_step(grad: torch.Tensor) -> float:
                    # from v0 = 0 the first trial's max|v0| is FIRST_TRIAL_VOXELS (torch's default trial, 1 / |g|_1,
                    # gave 1e-3 voxels on a 64^2 pair, and its line search took 6 evaluations to bracket)
                    speed = _max_norm(lvl_metric.apply(band.to_field(grad), -0.5))
                    return FIRST_TRIAL_VOXELS / speed if speed > 0 else 0.0

                trace = minimize_lbfgs(
                    x, energy, max_iter, tol, scale=unregistered, geodesic_errors=(NonFiniteError,), progress=progress,
                    first_step=first_step if not bool(v_start.any()) else None,
                )
            else:
                trace = minimize_adam(x, energy, max_iter, tol, lr, patience, (NonFiniteError,), progress)
        except Diverged as err:
            raise diverged(err, str(state["num_steps"] if num_steps is None else num_steps)) from None
        with torch.no_grad():
            return lvl_metric.apply(band.to_field(x.detach()), -0.5), trace, band.modes

    history: list[float] = []
    iterations: list[int] = []
    evaluations: list[int] = []
    rejected: list[int] = []
    retries: list[str] = []

    def record(trace) -> bool:
        """Append one optimisation run (a level or a retry) to the result's bookkeeping."""
        history.extend(trace.history)
        iterations.append(trace.iterations)
        evaluations.append(trace.evaluations)
        rejected.append(trace.rejected)
        return bool(trace.converged)

    shapes = level_shapes(spatial, levels)
    factor = 1.0
    converged = False
    modes_used: tuple = spatial
    if vshape[0] > 0:
        v = resample_velocity(v0, shapes[0])
        for shape in shapes:
            v = resample_velocity(v, shape)
            if shape == spatial:
                src, tgt = source, target
            else:
                src, tgt = (F.interpolate(x, size=shape, mode="area") for x in (source, target))
            lvl_metric = level_metric(fine_metric, spatial, shape)
            v, trace, modes_used = optimise(v, lvl_metric, shape, src, tgt, factor)
            converged = record(trace)
            if shape != spatial:
                # the coarse level's end point, for the history: an intermediate like the trial points, so only
                # the final geodesic warns of its drift
                with torch.no_grad(), warnings.catch_warnings():
                    warnings.simplefilter("ignore", EnergyDriftWarning)
                    lvl_modes = _band_of(modes_used, shape)
                    lvl_method = _level_method(method, lvl_modes, shape)
                    steps = steps_for(v, level_courant(lvl_method, factor))
                    total, _, _ = registration_energy(v, src, tgt, lvl_metric, sigma, steps, lvl_method,
                                                      modes=lvl_modes)
                history.append(float(total.sum()))
        v0 = v

    def final_method() -> str:
        return _level_method(method, _band_of(modes_used, spatial), spatial)

    def finish(v0: torch.Tensor, lvl_metric: FluidMetric, factor: float):
        lvl_method = final_method()
        steps = steps_for(v0, level_courant(lvl_method, factor))
        with torch.no_grad():
            try:
                modes = _band_of(modes_used, spatial)
                band = {"modes": modes} if lvl_method in BAND_SHOOTING_METHODS else {}
                vs = shoot(v0, lvl_metric, num_steps=steps, method=lvl_method, **band)
            except NonFiniteError as err:
                state["v_max"] = _max_norm(v0)
                raise diverged(Diverged(len(history), "geodesic"), str(steps)) from err
            phi, phi_inv = integrate(vs)
            return vs, phi, phi_inv, jacobian_determinant(phi[:, -1]), steps

    vs, phi, phi_inv, detjac, steps = finish(v0, fine_metric, factor)
    for _ in range(fold_retries if vshape[0] > 0 else 0):
        if not (float(detjac.min()) <= 0 and (num_steps is None or auto_metric)):
            break
        what = []
        if num_steps is None:
            factor /= 2.0
            old_cfl, new_cfl = (level_courant(final_method(), f) for f in (2 * factor, factor))
            what.append(f"courant {old_cfl:g} -> {new_cfl:g}")
        if auto_metric:
            old = fine_metric.alpha
            fine_metric = FluidMetric(alpha=4.0 * old, gamma=fine_metric.gamma, power=fine_metric.power)
            what.append(f"alpha {old:g} -> {fine_metric.alpha:g}")
        retries.append(f"min DetJac {float(detjac.min()):.3g} <= 0: registered again with " + ", ".join(what))
        try:
            v0, trace, modes_used = optimise(v0, fine_metric, spatial, source, target, factor)
        except NonFiniteError as err:
            if err.parameter != "v0_init":
                raise
            # the folded v0 need not shoot under the wider kernel (its momentum L v0 is rougher): start afresh
            retries[-1] += ", from v0 = 0 (the folded v0 did not shoot with them)"
            v0, trace, modes_used = optimise(torch.zeros_like(v0), fine_metric, spatial, source, target, factor)
        converged = record(trace)
        vs, phi, phi_inv, detjac, steps = finish(v0, fine_metric, factor)

    with torch.no_grad():
        warped = warp(source, phi_inv[:, -1])
        image_error = (warped - target).square().flatten(1).sum(1)
        energy = fine_metric.energy(v0)
        if vshape[0] > 0:
            history.append(float((energy + image_error / sigma2).sum()))
        return RegistrationResult(
            v0=v0.to(out_dtype),
            velocities=vs.to(out_dtype),
            phi=phi.to(out_dtype),
            phi_inv=phi_inv.to(out_dtype),
            warped=warped.to(out_dtype),
            detjac=detjac.to(out_dtype),
            loss_history=history,
            energy=energy,
            image_error=image_error,
            num_steps=steps,
            metric=fine_metric,
            iterations=iterations,
            evaluations=evaluations,
            rejected=rejected,
            converged=converged,
            retries=retries,
            modes=modes_used,
            method=final_method(),
        )
