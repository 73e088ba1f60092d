"""EPDiff geodesic shooting: ``dv/dt = -K[(Dv)^T m + (Dm) v + m div v]``, ``m = L v``.

Four integrators of the same equation:

- ``"euler"``: forward Euler on ``v`` (the paper's numerical reference); first order.
- ``"rk4"``: classical Runge-Kutta on ``v``; fourth order in time, the accurate default.
- ``"lagrangian"``: the momentum is transported by the flow, ``m_t = Ad*_{phi_t^-1} m_0``, i.e.
  ``m_t(x) = |det D psi(x)| D psi(x)^T m_0(psi(x))`` with ``psi = phi_t^-1``; ``psi`` advances by
  a midpoint (second-order) semi-Lagrangian step. Conserves momentum structurally; costs two
  interpolations per step.
- ``"flash"``: band-limited (FLASH) RK4 on the lowest ``modes`` Fourier modes of ``v0``
  (:mod:`~monai_igg.geodesic.flash`); spectral derivatives, dealiased products, the metric's symbol
  on the band. The step cost depends on ``modes`` only; the band is brought to full resolution once.

A geodesic that leaves the floating-point range is an error (:class:`NonFiniteError`, naming
``num_steps`` and ``v0``), never a silent NaN: an explicit integrator whose step ``dt = 1 / T`` is too
long for the roughness and size of ``v0`` amplifies its high frequencies without bound. One that stays
finite but changes its kinetic energy ``(L v, v)`` (conserved by EPDiff) by more than a factor
:data:`ENERGY_DRIFT_LIMIT` warns with :class:`EnergyDriftWarning`. float16 / bfloat16 are integrated in
float32 and returned in their own dtype.
"""

from __future__ import annotations

import math
import os
import warnings
from collections.abc import Sequence

import torch

from ._checks import EnergyDriftWarning, NonFiniteError, all_finite, check_vector_field, compute_dtype
from ._coadjoint_cpu import fused_coadjoint
from .differential import _wrapped_difference, jacobian_determinant, jacobian_matrix
from .flash import _from_band, band_modes, shoot_band, to_band
from .interpolation import _identity_grid, sample_periodic
from .metric import FluidMetric

__all__ = [
    "epdiff_rhs", "coadjoint", "shoot", "energy_drift", "SHOOTING_METHODS", "BAND_SHOOTING_METHODS",
    "ENERGY_DRIFT_LIMIT", "FLASH_MODEL_DERIVATIVE", "use_compiled_kernels",
]

# The full-resolution integrators; ``shoot`` also accepts the band-limited ones, which need ``modes``.
SHOOTING_METHODS = ("euler", "rk4", "lagrangian")
BAND_SHOOTING_METHODS = ("flash",)
#: the band derivative symbol that makes FLASH the full-resolution integrators' EPDiff restricted to the band
#: (their periodic central differences); what NeurEPDiff's band paths and their losses use
FLASH_MODEL_DERIVATIVE = "central"

# The three integrators conserve (L v, v) to a few percent on fields they resolve, and still to a
# factor ~3 on very rough fields with a weak metric; every diverged run measured was off by > 10^3.
ENERGY_DRIFT_LIMIT = 10.0


def coadjoint(v: torch.Tensor, m: torch.Tensor) -> torch.Tensor:
    """``ad*_v m = (Dv)^T m + (Dm) v + m div v`` with periodic central differences.

    Args:
        v: velocity ``(B, D, *S)``.
        m: momentum ``(B, D, *S)``.

    Returns:
        tensor ``(B, D, *S)``.
    """
    return 0.5 * _coadjoint_doubled(v, m)


# torch.compile of the coadjoint: opt-in (MONAI_IGG_COMPILE=1 or use_compiled_kernels()), because a compile costs
# seconds per new shape and needs a C++ compiler on CPU; any failure falls back to the eager kernel, once, loudly.
_COMPILE = {"enabled": os.environ.get("MONAI_IGG_COMPILE", "0") not in ("", "0"), "fn": None, "failed": False}


def use_compiled_kernels(enabled: bool = True) -> bool:
    """Fuse the full-resolution EPDiff coadjoint ``ad*_v m`` with ``torch.compile`` (the memory-bound part of a step).

    On CPU fused numba loops serve already (see :func:`_coadjoint_doubled`); this switch is for CUDA, and for CPU
    without numba.

    The eager kernel makes about 50 passes over scalar fields per stage (each central difference, product and sum
    is its own pass); the compiled one reads ``v`` and ``m`` and writes the result in a few fused loops. Values are
    those of the eager kernel to float rounding. Each new shape / dtype / device compiles once (seconds); on CPU
    inductor needs a C++ compiler. If compiling or running it fails, a warning says why and the eager kernel is used
    from then on. Also enabled by the environment variable ``MONAI_IGG_COMPILE=1``. ``benchmarks/geodesic.py
    --compile`` measures both in one process.

    Args:
        enabled: use the compiled kernel (True) or the eager one (False).

    Returns:
        the previous setting.
    """
    previous = _COMPILE["enabled"]
    _COMPILE["enabled"] = bool(enabled)
    _COMPILE["failed"] = False
    return previous


def _coadjoint_functional(v: torch.Tensor, m: torch.Tensor) -> torch.Tensor:
    """``2 ad*_v m`` written without in-place ops or ``out=``, for ``torch.compile`` to fuse (same arithmetic)."""
    dims = v.shape[1]
    advection = None
    div = None
    transpose_term = []
    for d in range(dims):
        axis = 2 + d
        dv_d = torch.roll(v, -1, axis) - torch.roll(v, 1, axis)
        dm_d = torch.roll(m, -1, axis) - torch.roll(m, 1, axis)
        t = dv_d[:, :1] * m[:, :1]
        for j in range(1, dims):
            t = t + dv_d[:, j : j + 1] * m[:, j : j + 1]
        transpose_term.append(t)
        advection = dm_d * v[:, d : d + 1] if advection is None else advection + dm_d * v[:, d : d + 1]
        div = dv_d[:, d : d + 1] if div is None else div + dv_d[:, d : d + 1]
    return advection + torch.cat(transpose_term, dim=1) + m * div


def _coadjoint_doubled(v: torch.Tensor, m: torch.Tensor) -> torch.Tensor:
    """``2 ad*_v m``: every term holds one central difference, whose 1/2 the callers fold into ``K``.

    On CPU the fused loops of :mod:`._coadjoint_cpu` (numba; forward and, under autograd, backward); elsewhere the
    ``torch.compile``'d kernel when :func:`use_compiled_kernels` asks for it, else the eager one. All give the same
    values to rounding.
    """
    fused = fused_coadjoint(v, m)
    if fused is not None:
        return fused
    if _COMPILE["enabled"] and not _COMPILE["failed"] and min(v.shape[2:]) >= 3:
        try:
            if _COMPILE["fn"] is None:
                _COMPILE["fn"] = torch.compile(_coadjoint_functional, dynamic=False, fullgraph=True)
            return _COMPILE["fn"](v, m)
        except Exception as e:  # inductor needs a compiler and a supported backend; never fail a geodesic for it
            _COMPILE["failed"] = True
            warnings.warn(
                f"use_compiled_kernels: torch.compile of the EPDiff coadjoint failed ({type(e).__name__}: {e}); "
                "using the eager kernel.",
                RuntimeWarning,
                stacklevel=2,
            )
    return _coadjoint_eager(v, m)


def _coadjoint_eager(v: torch.Tensor, m: torch.Tensor) -> torch.Tensor:
    """:func:`_coadjoint_doubled` in eager PyTorch."""
    dims = v.shape[1]
    transpose_term = []  # [(Dv)^T m]_d = sum_j d_d v_j m_j
    advection = None  # [(Dm) v]_i = sum_d d_d m_i v_d
    div = None
    # One axis at a time: never materialise the (B, D, D, *S) Jacobians (memory and passes). The
    # in-place accumulations write into fresh temporaries that no backward pass reads.
    for d in range(dims):
        dv_d = _wrapped_difference(v, 2 + d)
        dm_d = _wrapped_difference(m, 2 + d)
        t = dv_d[:, :1] * m[:, :1]
        for j in range(1, dims):
            t = t.addcmul_(dv_d[:, j : j + 1], m[:, j : j + 1])
        transpose_term.append(t)
        advection = dm_d * v[:, d : d + 1] if advection is None else advection.addcmul_(dm_d, v[:, d : d + 1])
        div = dv_d[:, d : d + 1].clone() if div is None else div.add_(dv_d[:, d : d + 1])
    for d, t in enumerate(transpose_term):  # into the advection's storage: no concatenated copy
        advection[:, d : d + 1].add_(t)
    return advection.addcmul_(m, div)


def epdiff_rhs(v: torch.Tensor, metric: FluidMetric) -> torch.Tensor:
    """Right-hand side of EPDiff in velocity form, ``-K ad*_v (L v)``.

    Args:
        v: velocity ``(B, D, *S)``.
        metric: the :class:`FluidMetric` defining ``L`` and ``K``.

    Returns:
        ``dv/dt``, ``(B, D, *S)``, in the dtype of ``v`` (float16 / bfloat16 are computed in float32).

    Raises:
        ValueError: ``v`` is not a finite floating ``(B, D, *S)`` field with ``D == len(S)`` and
            non-empty spatial axes, or ``metric`` is not a :class:`FluidMetric`.
        NonFiniteError: the result overflows (``v`` too large for its dtype).
    """
    check_vector_field(v, "v")
    if not isinstance(metric, FluidMetric):
        raise ValueError(f"`metric` must be a FluidMetric, got {type(metric).__name__}.")
    out = _rhs(v.to(compute_dtype(v.dtype)), metric).to(v.dtype)
    if not all_finite(out):
        bad = int((~torch.isfinite(out)).sum())
        raise NonFiniteError(
            f"epdiff_rhs produced {bad} non-finite values from a finite `v` (max |v| = {_max_norm(v):.4g}): "
            f"the momentum L v or its derivatives overflow {v.dtype}; scale `v` down.",
            parameter="v",
        )
    return out


def _max_norm(v: torch.Tensor) -> float:
    """``max_x |v(x)|`` over the batch (0 for an empty batch)."""
    if v.numel() == 0:
        return 0.0
    v = v.detach().to(compute_dtype(v.dtype))
    # Scaled by the largest component first, so that fields near the dtype's limit do not report inf.
    scale = v.abs().amax().clamp_min(torch.finfo(v.dtype).tiny)
    return float((v / scale).square().sum(1).sqrt().max()) * float(scale)


def _rhs(v: torch.Tensor, metric: FluidMetric) -> torch.Tensor:
    if v.numel() == 0:
        return v.clone()
    ops = _FourierStep(metric, v)
    return ops.stage(v, ops.momentum(torch.fft.rfftn(v, dim=ops.dims)))[1]


class _FourierStep:
    """The full-resolution EPDiff right-hand side with the state ``(v, m = L v)`` kept in space.

    A stage needs ``v`` and ``m`` in space (central differences and products) and returns
    ``k = -K ad*_v m``. Its momentum needs no transform: ``L k = -ad*_v m``, so a stage's ``m`` is the
    step's ``m`` plus the same combination of the earlier stages' ``-ad*`` as ``v`` takes of their ``k``
    (``L K = I`` on every frequency, ``gamma > 0``). A stage therefore costs one round trip (the forward
    FFT of ``ad*`` and the inverse of ``-K ad*``), where applying ``L`` to each new ``v`` cost 1.5.
    """

    def __init__(self, metric: FluidMetric, v0: torch.Tensor) -> None:
        self.shape = tuple(v0.shape[2:])
        self.dims = tuple(range(2, v0.ndim))
        self.lsym = metric.symbol(self.shape, 1.0, device=v0.device, dtype=v0.dtype)
        # -K with the 1/2 of the central differences of _coadjoint_doubled folded in
        self.kneg = metric.symbol(self.shape, -1.0, device=v0.device, dtype=v0.dtype) * -0.5

    def momentum(self, vh: torch.Tensor) -> torch.Tensor:
        return torch.fft.irfftn(vh * self.lsym, s=self.shape, dim=self.dims)

    def stage(self, v: torch.Tensor, m: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(2 ad*_v m, -K ad*_v m)`` in space: the momentum's and the velocity's rates are ``-a / 2`` and ``k``."""
        a = _coadjoint_doubled(v, m)
        k = torch.fft.irfftn(torch.fft.rfftn(a, dim=self.dims) * self.kneg, s=self.shape, dim=self.dims)
        return a, k


def _transport_momentum(m0: torch.Tensor, psi: torch.Tensor, grid: torch.Tensor) -> torch.Tensor:
    """``Ad*_{psi} m0 = |det D psi| (D psi)^T m0 o psi`` for ``psi = id + psi``-displacement."""
    m_at = sample_periodic(m0, grid + psi)
    jac = jacobian_matrix(psi)  # jac[:, i, j] = d psi_i / d x_j
    det = jacobian_determinant(psi)
    return (jac * m_at.unsqueeze(2)).sum(1) * det


def shoot(
    v0: torch.Tensor,
    metric: FluidMetric,
    num_steps: int = 10,
    method: str = "rk4",
    modes: int | Sequence[int] | None = None,
) -> torch.Tensor:
    """Shoot the EPDiff geodesic from ``v0`` over ``t in [0, 1]``.

    Args:
        v0: initial velocity ``(B, D, *S)``, D = 2 or 3, voxel units.
        metric: :class:`FluidMetric` (``L``, ``K``).
        num_steps: number of time steps T >= 1; ``dt = 1 / T``.
        method: ``"euler"``, ``"rk4"``, ``"lagrangian"`` or ``"flash"`` (band-limited, needs ``modes``).
        modes: for ``"flash"`` only: Fourier modes kept per axis (int or one per axis, ``<= S``). To stay
            in the band between calls use :func:`~monai_igg.geodesic.flash.shoot_band`.

    Returns:
        velocities at ``t_k = k / T``: ``(B, T+1, D, *S)``; ``[:, 0]`` is ``v0`` (for ``"flash"``: its
        band-limited part ``from_band(to_band(v0, modes))``). Same dtype as ``v0`` (float16 / bfloat16
        are integrated in float32); an empty batch gives an empty result.

    Raises:
        ValueError: wrong shape or channel count of ``v0``, non-finite ``v0``, empty spatial axis,
            ``num_steps < 1``, unknown ``method``, ``metric`` not a :class:`FluidMetric`, ``modes``
            missing for ``"flash"``, given for another method, or larger than the grid.
        NonFiniteError: (a ``ValueError``) the geodesic became NaN / Inf: ``v0`` is too large or too
            rough for ``num_steps``; the message gives the first bad step and ``max |v0|``.

    Warns:
        EnergyDriftWarning: the result is finite but ``(L v_T, v_T)`` differs from ``(L v0, v0)`` by
            more than a factor :data:`ENERGY_DRIFT_LIMIT` (a diverged integration).
    """
    check_vector_field(v0, "v0")
    if not isinstance(metric, FluidMetric):
        raise ValueError(f"`metric` must be a FluidMetric, got {type(metric).__name__}.")
    if isinstance(num_steps, bool) or not isinstance(num_steps, int) or num_steps < 1:
        raise ValueError(f"`num_steps` must be an integer >= 1, got {num_steps!r}.")
    if method not in SHOOTING_METHODS + BAND_SHOOTING_METHODS:
        raise ValueError(f"`method` must be one of {SHOOTING_METHODS + BAND_SHOOTING_METHODS}, got {method!r}.")
    if method in BAND_SHOOTING_METHODS:
        if modes is None:
            raise ValueError(f"`modes` is required for method={method!r} (Fourier modes kept per axis).")
        vs = _shoot_flash(v0.to(compute_dtype(v0.dtype)), metric, num_steps, band_modes(modes, v0.shape[2:]))
        vs, energies = vs.to(v0.dtype), None
    else:
        if modes is not None:
            raise ValueError(
                f"`modes` is only used by the band-limited methods {BAND_SHOOTING_METHODS}, "
                f"got modes={modes!r} with method={method!r}."
            )
        vs, energies = _integrate_epdiff(v0.to(compute_dtype(v0.dtype)), metric, num_steps, method)
        vs = vs.to(v0.dtype)
    # NaN / Inf spread through every later step (the FFTs of K mix all voxels), so a test of the
    # last step catches a divergence anywhere along the path, at the cost of one field, not T + 1.
    if not all_finite(vs[:, -1]):
        raise _divergence_error(vs, v0, num_steps, method)
    if energies is None:
        energies = _path_energies(vs, metric)
    _warn_energy_drift(_drift_factor(*energies), num_steps, method)
    return vs


def _shoot_flash(v0: torch.Tensor, metric: FluidMetric, num_steps: int, modes: tuple[int, ...]) -> torch.Tensor:
    """``method="flash"`` on validated input: band RK4, then one zero-padded inverse FFT of all T+1 steps."""
    spatial = tuple(v0.shape[2:])
    cs = shoot_band(to_band(v0, modes), metric, spatial, num_steps)  # (B, T+1, D, *modes)
    return _from_band(cs, spatial)


def _divergence_error(vs: torch.Tensor, v0: torch.Tensor, num_steps: int, method: str) -> NonFiniteError:
    finite_per_step = torch.isfinite(vs.detach()).flatten(2).all(2).all(0)  # (T+1,)
    first = int((~finite_per_step).nonzero()[0, 0])
    bad = int((~torch.isfinite(vs.detach())).sum())
    return NonFiniteError(
        f"shoot({method!r}) produced {bad} non-finite values, first at step {first} of {num_steps}: `v0` "
        f"(max |v0| = {_max_norm(v0):.4g} voxels) is too large or too rough for `num_steps`={num_steps} "
        f"(dt = {1.0 / num_steps:.3g}); use more steps, or a smaller / smoother `v0`.",
        parameter="num_steps",
    )


def energy_drift(vs: torch.Tensor, metric: FluidMetric) -> float:
    """Largest factor ``max(E_T / E_0, E_0 / E_T)`` of the kinetic energy ``(L v, v)``, which EPDiff conserves,
    over a batch of paths ``(B, T+1, D, *S)``; 1 for zero or empty paths, inf for a vanished energy."""
    return _drift_factor(*_path_energies(vs, metric))


def _path_energies(vs: torch.Tensor, metric: FluidMetric) -> tuple[torch.Tensor, torch.Tensor]:
    """``(E_0, E_T)`` of a batch of paths, ``(B,)`` each."""
    if vs.shape[0] == 0:
        return vs.new_zeros(0), vs.new_zeros(0)
    with torch.no_grad():
        return metric.energy(vs[:, 0].detach()), metric.energy(vs[:, -1].detach())


def _drift_factor(e0: torch.Tensor, e1: torch.Tensor) -> float:
    """:func:`energy_drift` from the energies ``(B,)`` at both ends."""
    keep = e0 > 0  # a zero field has no energy to drift from
    if not bool(keep.any()):
        return 1.0
    ratio = e1[keep] / e0[keep]
    worst = float(torch.maximum(ratio, 1.0 / ratio).max())
    return worst if math.isfinite(worst) else math.inf


def _warn_energy_drift(worst: float, num_steps: int, method: str) -> None:
    if worst > ENERGY_DRIFT_LIMIT:
        warnings.warn(
            f"shoot({method!r}): the kinetic energy (L v, v), which EPDiff conserves, changed by a factor "
            f"{worst:.3g} over {num_steps} steps; the integration diverged, use more `num_steps` or a "
            "smaller / smoother `v0`.",
            EnergyDriftWarning,
            stacklevel=3,
        )


def _integrate_epdiff(
    v0: torch.Tensor, metric: FluidMetric, num_steps: int, method: str
) -> tuple[torch.Tensor, tuple[torch.Tensor, torch.Tensor] | None]:
    """The time loop of :func:`shoot` on validated input: ``(B, T+1, D, *S)`` and, for the Fourier integrators,
    the energies ``(E_0, E_T)`` (``(B,)`` each) from the spectra they hold anyway (None otherwise)."""
    dt = 1.0 / num_steps
    out = [v0]
    v = v0
    if v0.shape[0] == 0:  # the FFT backends reject empty batches
        return v0.unsqueeze(1).expand(0, num_steps + 1, *v0.shape[1:]).clone(), None
    energies = None
    if method in ("euler", "rk4"):
        ops = _FourierStep(metric, v0)
        vh = torch.fft.rfftn(v0, dim=ops.dims)
        e0 = metric.energy_of_rfft(vh.detach(), ops.shape)
        m = ops.momentum(vh)
        del vh
        for _ in range(num_steps):
            if method == "euler":
                a, k = ops.stage(v, m)
                v, m = torch.add(v, k, alpha=dt), torch.add(m, a, alpha=-0.5 * dt)
            else:
                # the stages' rates accumulated as they come, so that a step holds a few fields, not four of each
                a, k = ops.stage(v, m)
                acc_a, acc_k = a, k
                for c, w in ((0.5, 2.0), (0.5, 2.0), (1.0, 1.0)):
                    a, k = ops.stage(torch.add(v, k, alpha=c * dt), torch.add(m, a, alpha=-0.5 * c * dt))
                    acc_a, acc_k = torch.add(acc_a, a, alpha=w), torch.add(acc_k, k, alpha=w)
                v, m = torch.add(v, acc_k, alpha=dt / 6.0), torch.add(m, acc_a, alpha=-dt / 12.0)
                del acc_a, acc_k
            del a, k
            out.append(v)
        # the drift check's end energy (L v, v) from the momentum the loop holds: no transform
        with torch.no_grad():
            energies = (e0, (m * v).flatten(1).sum(1))
    else:
        grid = _identity_grid(tuple(v0.shape[2:]), v0.device, v0.dtype).unsqueeze(0)
        m0 = metric.apply(v0, 1.0)
        psi = torch.zeros_like(v0)  # displacement of phi_t^-1
        for _ in range(num_steps):
            # Half step of psi with v_t, then the midpoint velocity, then a full step whose
            # backward characteristic is itself a midpoint rule: second order overall.
            psi_half = -0.5 * dt * v + sample_periodic(psi, grid - 0.5 * dt * v)
            v_half = metric.apply(_transport_momentum(m0, psi_half, grid), -1.0)
            back = -dt * sample_periodic(v_half, grid - 0.5 * dt * v_half)
            psi = back + sample_periodic(psi, grid + back)
            v = metric.apply(_transport_momentum(m0, psi, grid), -1.0)
            out.append(v)
    return torch.stack(out, dim=1), energies
