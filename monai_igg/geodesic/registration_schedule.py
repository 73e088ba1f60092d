"""The size- and speed-dependent choices of :func:`~monai_igg.geodesic.register`.

Geodesic shooting has three knobs that a fixed default gets wrong on images of another size:

- the number of time steps T: an explicit integrator advects by ``max|v| / T`` voxels per step and
  must stay well below one voxel to be accurate (and below ~2.8 to be stable at all, the RK4 bound on
  the imaginary axis for the advection term ``(v . grad)``, whose largest eigenvalue on the periodic
  central-difference grid is ``i max|v|``): :func:`cfl_num_steps`;
- the kernel width and the prior's weight: ``sqrt(alpha / gamma)`` is a length in voxels, so the same anatomy
  imaged with twice the voxels per side needs a kernel twice as long, and its velocities (in voxels) are twice as
  large, so the prior must weigh a quarter as much to keep its balance with the image term:
  :func:`default_metric`;
- the coarse-to-fine pyramid and the number of Fourier modes of the unknown:
  :func:`default_levels`, :func:`level_shapes`, :func:`default_modes`; the band-limited unknown itself
  (:class:`BandLimited`) and the move of a velocity between grids (:func:`resample_velocity`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
import torch.nn.functional as F

from .metric import FluidMetric
from .spectral import fourier_upsample

__all__ = [
    "COURANT",
    "COURANT_BY_METHOD",
    "MIN_STEPS",
    "MAX_STEPS",
    "REFERENCE_SIZE",
    "STABLE_DISPLACEMENT_PER_STEP",
    "FLASH_MODES_RTOL",
    "cfl_num_steps",
    "default_metric",
    "default_levels",
    "fft_size",
    "level_shapes",
    "level_metric",
    "default_modes",
    "level_modes",
    "check_modes",
    "BandLimited",
    "resample_velocity",
]

# Voxels a particle may move per time step under the default rule (accurate, far from the limit), per integrator.
# RK4 is stable up to |lambda dt| = 2.83 on the imaginary axis. With the central differences of the full-resolution
# integrator |lambda| <= max|v| (the symbol sin k), so "rk4" at 1.5 voxels per step keeps a margin of almost 2. On the
# band ("flash") the highest kept frequency bounds the symbol: sin(2 pi 8 / 64) = 0.71 for the 17 modes at 64^3 (0.83
# for the 21 modes with which the number was chosen), less on larger grids, so 2 voxels per step keep |lambda dt| <= 1.7
# there. Against 1 voxel per step for both and a floor of
# 4 steps (the release before), on the demo and B-spline pairs of the registration benchmark (seeds 0 and 1 developed
# on; seed 2, the MNI 104^3 grid and 10-voxel pairs held out) these rules and a floor of MIN_STEPS = 3 gave the
# error of phi_1^-1 within 2.2 % (2.6 % on a 10-voxel 64^2 pair that folded at its first try under both rules; within
# 0.2 % on every 3D pair), the same or a lower residual and no fold that the release before did not have, in 1.0-1.9x
# less time where T changed (docs/geodesic_contract.md). Euler and the semi-Lagrangian scheme, not measured so,
# keep 0.5.
COURANT_BY_METHOD = {"rk4": 1.5, "flash": 2.0, "euler": 0.5, "lagrangian": 0.5}
#: the default of :func:`cfl_num_steps`: RK4's entry of :data:`COURANT_BY_METHOD`
COURANT = COURANT_BY_METHOD["rk4"]
MIN_STEPS = 3
MAX_STEPS = 64
# The grid on which the paper's alpha = 3 voxels^2 was chosen (the 64^2 demo).
REFERENCE_SIZE = 64
# Largest displacement per step that each integrator survives on smooth fields (used to bound the trial
# steps of the line search when the step count is fixed): RK4 is stable up to |lambda dt| = 2.83 on the
# imaginary axis; forward Euler is never stable there, only the metric's damping keeps it finite.
STABLE_DISPLACEMENT_PER_STEP = {"rk4": 2.0, "lagrangian": 2.0, "euler": 0.5, "flash": 2.0}
#: ``register(method="flash")`` without ``modes``: the modes of the unknown whose ``K^(1/2)`` gain is >= 20 % of the
#: constant mode's (:func:`default_modes` at this ``rtol``). That is |k| <= 8 (17 modes) per axis on 64 voxels with
#: alpha = 3, and 17 x 15 to 17 modes at any size under the size rule of :func:`default_metric` (the kernel's length
#: is a fixed fraction of the field of view), which keeps the band's padded grid small. 14 % (21 modes at 64^3,
#: 19 at 80^3-104^3) until this release: against it, on 18 3D pairs (64^3 demo pairs of 3 and 6 voxels and B-spline
#: pairs, seeds 0-3; an 80^3 demo pair and B-spline pair, the 96^3 B-spline pairs of seeds 4-5, the MNI 104^3 pairs;
#: the pairs of seeds 3 and 5 and the 80^3 pairs held out), the error of phi_1^-1 stayed within 0.7 % (lower on every
#: 64^3 pair), the residual within 9 % (higher at 104^3), in 1.1-1.5x less time on 9 of 10 timed pairs; on the
#: 257 x 221 B-spline slices of seeds 0-4 the error stayed within 2.5 % (``docs/performance.md``).
FLASH_MODES_RTOL = 0.2


def _max_speed(v: torch.Tensor) -> float:
    if v.numel() == 0:
        return 0.0
    return float(v.detach().float().square().sum(1).sqrt().max())


def cfl_num_steps(
    v0: torch.Tensor | float,
    courant: float = COURANT,
    min_steps: int = MIN_STEPS,
    max_steps: int = MAX_STEPS,
) -> int:
    """Time steps for a geodesic from ``v0``: ``T = ceil(max|v0| / courant)``, clamped to the bounds.

    EPDiff conserves the kinetic energy, and with it (for the smooth velocities of a Sobolev metric)
    the size of ``v_t``; so ``max|v0| / T`` bounds the displacement of every step along the path.

    Args:
        v0: velocity ``(B, D, *S)`` in voxels, or its largest speed ``max_x |v0(x)|`` as a number.
        courant: voxels moved per step, > 0.
        min_steps: fewest steps, >= 1.
        max_steps: most steps, >= ``min_steps``.

    Returns:
        the number of steps.

    Raises:
        ValueError: non-positive ``courant`` or inconsistent bounds.
    """
    if not (isinstance(courant, (int, float)) and math.isfinite(courant) and courant > 0):
        raise ValueError(f"`courant` must be a finite number > 0, got {courant!r}.")
    if not isinstance(min_steps, int) or min_steps < 1 or not isinstance(max_steps, int) or max_steps < min_steps:
        raise ValueError(f"need integers 1 <= `min_steps` <= `max_steps`, got {min_steps!r} and {max_steps!r}.")
    speed = _max_speed(v0) if isinstance(v0, torch.Tensor) else float(v0)
    if not math.isfinite(speed):
        return max_steps
    return int(min(max_steps, max(min_steps, math.ceil(speed / courant))))


def default_metric(
    spatial_shape: Sequence[int],
    alpha: float = 3.0,
    gamma: float = 1.0,
    power: float = 3.0,
    reference_size: int = REFERENCE_SIZE,
) -> FluidMetric:
    """The fluid metric of the reference grid, carried to the image's grid: the same prior on the anatomy.

    With ``f = max(1, N / reference_size)`` for the largest side ``N`` of ``spatial_shape``, it returns
    ``alpha' = alpha f^(2 - 2 / power)`` and ``gamma' = gamma f^(-2 / power)``:

    - the kernel's length ``sqrt(alpha' / gamma') = f sqrt(alpha / gamma)`` voxels is a fixed fraction of the
      field of view, so a kernel chosen on a 64^2 image smooths a 256^2 scan of the same anatomy alike;
    - ``L' = (gamma' - alpha' Lap)^power = f^-2 (gamma - alpha f^2 Lap)^power``. A velocity in voxels is ``f``
      times larger on the finer grid, so its prior ``(L v, v)`` would grow ``f^2`` times faster than the image
      term, both sums over the voxels; the factor ``f^-2`` keeps their balance. Without it (``gamma' = gamma``,
      the rule before) the 257 x 221 slice of ``benchmarks/registration.py`` was regularised 16 times more
      than the 64^2 images the defaults were chosen on: residual 0.286 against 0.049 with this rule, error of
      ``phi_1^-1`` 0.554 against 0.341 voxels, both with the band of 14 % that :data:`FLASH_MODES_RTOL` was before
      this release (``docs/performance.md``).

    Scaling ``L`` does not change a geodesic (EPDiff's ``v_t = -K ad*_v (L v)`` is invariant under it), its band or
    its time steps: only the weight of the prior. Smaller images keep the metric (a narrower kernel than
    1.7 voxels aliases).

    Args:
        spatial_shape: image size ``S``.
        alpha, gamma, power: the metric on the reference grid.
        reference_size: the side length on which ``alpha`` was chosen.

    Returns:
        a :class:`FluidMetric`.
    """
    n = max(int(s) for s in spatial_shape)
    f = max(1.0, n / float(reference_size))
    weight = f ** (-2.0 / power)  # (gamma, alpha) scaled by it scale L by f^-2
    return FluidMetric(alpha=alpha * f**2 * weight, gamma=gamma * weight, power=power)


def default_levels(spatial_shape: Sequence[int], min_size: int = 32, max_levels: int = 4) -> int:
    """Pyramid levels: halve while the smallest side stays >= ``min_size`` (at most ``max_levels``).

    Returns:
        ``1 + floor(log2(min(S) / min_size))`` clamped to ``[1, max_levels]``.
    """
    smallest = min(int(s) for s in spatial_shape)
    if smallest < 2 * min_size:
        return 1
    return int(min(max_levels, 1 + math.floor(math.log2(smallest / min_size))))


def fft_size(n: int, multiple: int = 1, largest_factor: int = 11) -> int:
    """The smallest size ``>= n`` that is a multiple of ``multiple`` and has no prime factor above
    ``largest_factor`` (FFTs of such sizes are fast: at 257 x 221 an ``rfftn`` took 7x as long as at 264 x 224).

    Raises:
        ValueError: ``n``, ``multiple`` or ``largest_factor`` below 1 (2 for ``largest_factor``).
    """
    if n < 1 or multiple < 1 or largest_factor < 2:
        raise ValueError(f"fft_size needs n >= 1, multiple >= 1, largest_factor >= 2; got {n}, {multiple}, "
                         f"{largest_factor}.")
    m = -(-int(n) // int(multiple)) * int(multiple)
    while True:
        rest = m
        for p in range(2, int(largest_factor) + 1):
            while rest % p == 0:
                rest //= p
        if rest == 1:
            return m
        m += int(multiple)


def level_shapes(spatial_shape: Sequence[int], levels: int) -> list[tuple[int, ...]]:
    """Grid of every level, coarsest first; each coarser side is ``ceil(side / 2)``."""
    shapes = [tuple(int(s) for s in spatial_shape)]
    for _ in range(levels - 1):
        shapes.append(tuple((s + 1) // 2 for s in shapes[-1]))
    return shapes[::-1]


def level_metric(metric: FluidMetric, fine_shape: Sequence[int], shape: Sequence[int]) -> FluidMetric:
    """The same continuous operator on a coarser grid: ``alpha`` in coarse voxels is ``alpha / f^2``.

    ``f`` is the mean ratio of the sides (1 on the finest grid, which returns ``metric`` itself).
    """
    if tuple(shape) == tuple(fine_shape):
        return metric
    f = sum(a / b for a, b in zip(fine_shape, shape)) / len(shape)
    return FluidMetric(alpha=metric.alpha / f**2, gamma=metric.gamma, power=metric.power)


def default_modes(metric: FluidMetric, spatial_shape: Sequence[int], rtol: float = 1e-2) -> tuple[int, ...]:
    """Fourier modes per axis that the whitened unknown ``w = L^(1/2) v0`` needs.

    ``v0 = K^(1/2) w``: a mode of ``w`` whose ``K^(1/2)`` gain is below ``rtol`` times the gain of the
    constant mode moves ``v0`` by less than ``rtol`` of what it moves the smooth part, so it is dropped.
    Counted along each axis (others at frequency 0), made odd (``k = -K..K``, no unpaired Nyquist bin),
    and the full side when nothing is dropped.

    Args:
        metric: the :class:`FluidMetric` of the level.
        spatial_shape: the grid ``S``.
        rtol: relative gain below which a mode is dropped, in (0, 1).

    Returns:
        modes per axis, each odd and <= the side, or equal to the side.
    """
    if not (0.0 < rtol < 1.0):
        raise ValueError(f"`rtol` must be in (0, 1), got {rtol!r}.")
    out = []
    # gain(k) / gain(0) = ((alpha * lap(k) + gamma) / gamma)^(-power / 2) >= rtol
    lap_max = metric.gamma * (rtol ** (-2.0 / metric.power) - 1.0) / metric.alpha
    for n in (int(s) for s in spatial_shape):
        if lap_max >= 4.0:  # 2 - 2 cos reaches at most 4: every mode passes
            out.append(n)
            continue
        k = int(math.floor(n * math.acos(1.0 - lap_max / 2.0) / (2.0 * math.pi)))
        m = 2 * k + 1
        out.append(n if m >= n - 1 else max(3, m))
    return tuple(out)


class BandLimited:
    """The unknown of one grid: ``w = U x`` with ``U`` the isometric Fourier interpolation from ``modes``.

    With odd ``modes`` every Fourier mode of the small grid survives the interpolation, so ``U^T U = I``
    and ``U^T`` (obtained by autograd) is the exact truncation of a field to the band.
    """

    def __init__(self, shape: tuple, modes: tuple) -> None:
        self.shape, self.modes = shape, modes
        self.full = tuple(modes) == tuple(shape)
        self.gain = math.sqrt(math.prod(shape) / math.prod(modes))

    def to_field(self, x: torch.Tensor) -> torch.Tensor:
        return x if self.full else fourier_upsample(x, self.shape) / self.gain

    def to_band(self, w: torch.Tensor) -> torch.Tensor:
        if self.full:
            return w
        with torch.enable_grad():
            probe = torch.zeros((*w.shape[:2], *self.modes), dtype=w.dtype, device=w.device, requires_grad=True)
            (x,) = torch.autograd.grad(self.to_field(probe), probe, grad_outputs=w)
        return x


def resample_velocity(v: torch.Tensor, shape: tuple) -> torch.Tensor:
    """A velocity ``(B, D, *s)`` on grid ``shape``, components rescaled to the new voxel size."""
    old = tuple(v.shape[2:])
    if old == tuple(shape):
        return v
    if all(b >= a for a, b in zip(old, shape)):
        v = fourier_upsample(v, shape)
    else:  # area averaging: no aliasing of what the coarse grid cannot hold
        v = F.interpolate(v, size=shape, mode="area")
    ratio = torch.tensor([b / a for a, b in zip(old, shape)], dtype=v.dtype, device=v.device)
    return v * ratio.reshape(1, -1, *([1] * len(shape)))


def check_modes(modes, shape: tuple) -> tuple | None:
    if modes is None:
        return None
    if isinstance(modes, int) and not isinstance(modes, bool):
        modes = (modes,) * len(shape)
    ok = isinstance(modes, Sequence) and len(modes) == len(shape)
    ok = ok and all(isinstance(m, int) and not isinstance(m, bool) and m >= 1 for m in modes)
    if not ok:
        raise ValueError(f"`modes` must be None, an integer >= 1 or {len(shape)} of them, got {modes!r}.")
    return tuple(int(m) for m in modes)


def level_modes(requested: tuple | None, metric: FluidMetric, shape: tuple, rtol: float = 1e-2) -> tuple:
    """``requested`` (or :func:`default_modes` at ``rtol``) made odd and at most the side, or the full side."""
    wanted = default_modes(metric, shape, rtol) if requested is None else requested
    out = []
    for m, n in zip(wanted, shape):
        m = min(int(m), n)
        if m < n:
            m = m if m % 2 else m - 1  # odd: no unpaired Nyquist bin, U stays an isometry
            m = max(m, 1)
            if m >= n - 1:
                m = n
        out.append(m)
    return tuple(out)
