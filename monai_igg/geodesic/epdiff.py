"""EPDiff geodesic shooting: ``dv/dt = -K[(Dv)^T m + (Dm) v + m div v]``, ``m = L v``.

Three integrators of the same equation:

- ``"euler"``: forward Euler on ``v`` (the paper's numerical reference); first order.
- ``"rk4"``: classical Runge-Kutta on ``v``; fourth order in time, the accurate default.
- ``"lagrangian"``: the momentum is transported by the flow, ``m_t = Ad*_{phi_t^-1} m_0``, i.e.
  ``m_t(x) = |det D psi(x)| D psi(x)^T m_0(psi(x))`` with ``psi = phi_t^-1``; ``psi`` advances by
  a midpoint (second-order) semi-Lagrangian step. Conserves momentum structurally; costs two
  interpolations per step.

A geodesic that leaves the floating-point range is an error (:class:`NonFiniteError`, naming
``num_steps`` and ``v0``), never a silent NaN: an explicit integrator whose step ``dt = 1 / T`` is too
long for the roughness and size of ``v0`` amplifies its high frequencies without bound. One that stays
finite but changes its kinetic energy ``(L v, v)`` (conserved by EPDiff) by more than a factor
:data:`ENERGY_DRIFT_LIMIT` warns with :class:`EnergyDriftWarning`. float16 / bfloat16 are integrated in
float32 and returned in their own dtype.
"""

from __future__ import annotations

import warnings

import torch

from ._checks import EnergyDriftWarning, NonFiniteError, check_vector_field, compute_dtype
from .differential import _central_difference, jacobian_determinant, jacobian_matrix
from .interpolation import _identity_grid, sample_periodic
from .metric import FluidMetric

__all__ = ["epdiff_rhs", "coadjoint", "shoot", "SHOOTING_METHODS", "ENERGY_DRIFT_LIMIT"]

SHOOTING_METHODS = ("euler", "rk4", "lagrangian")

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
    dims = v.shape[1]
    transpose_term = []  # [(Dv)^T m]_d = sum_j d_d v_j m_j
    advection = torch.zeros_like(m)  # [(Dm) v]_i = sum_d d_d m_i v_d
    div = torch.zeros_like(v[:, :1])
    # One axis at a time: never materialise the (B, D, D, *S) Jacobians (memory and passes).
    for d in range(dims):
        dv_d = _central_difference(v, 2 + d)
        dm_d = _central_difference(m, 2 + d)
        transpose_term.append((dv_d * m).sum(1, keepdim=True))
        advection = advection + dm_d * v[:, d : d + 1]
        div = div + dv_d[:, d : d + 1]
    return torch.cat(transpose_term, dim=1) + advection + m * div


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
    if not bool(torch.isfinite(out).all()):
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
    return -metric.apply(coadjoint(v, metric.apply(v, 1.0)), -1.0)


def _transport_momentum(m0: torch.Tensor, psi: torch.Tensor, grid: torch.Tensor) -> torch.Tensor:
    """``Ad*_{psi} m0 = |det D psi| (D psi)^T m0 o psi`` for ``psi = id + psi``-displacement."""
    m_at = sample_periodic(m0, grid + psi)
    jac = jacobian_matrix(psi)  # jac[:, i, j] = d psi_i / d x_j
    det = jacobian_determinant(psi)
    return (jac * m_at.unsqueeze(2)).sum(1) * det


def shoot(v0: torch.Tensor, metric: FluidMetric, num_steps: int = 10, method: str = "rk4") -> torch.Tensor:
    """Shoot the EPDiff geodesic from ``v0`` over ``t in [0, 1]``.

    Args:
        v0: initial velocity ``(B, D, *S)``, D = 2 or 3, voxel units.
        metric: :class:`FluidMetric` (``L``, ``K``).
        num_steps: number of time steps T >= 1; ``dt = 1 / T``.
        method: ``"euler"``, ``"rk4"`` or ``"lagrangian"``.

    Returns:
        velocities at ``t_k = k / T``: ``(B, T+1, D, *S)``; ``[:, 0]`` is ``v0``. Same dtype as ``v0``
        (float16 / bfloat16 are integrated in float32); an empty batch gives an empty result.

    Raises:
        ValueError: wrong shape or channel count of ``v0``, non-finite ``v0``, empty spatial axis,
            ``num_steps < 1``, unknown ``method``, ``metric`` not a :class:`FluidMetric`.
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
    if method not in SHOOTING_METHODS:
        raise ValueError(f"`method` must be one of {SHOOTING_METHODS}, got {method!r}.")
    vs = _integrate_epdiff(v0.to(compute_dtype(v0.dtype)), metric, num_steps, method).to(v0.dtype)
    # One reduction over the result: NaN / Inf spread through every later step (the FFTs of K mix
    # all voxels), so a single test at the end catches a divergence anywhere along the path.
    if not bool(torch.isfinite(vs).all()):
        raise _divergence_error(vs, v0, num_steps, method)
    _warn_energy_drift(vs, metric, num_steps, method)
    return vs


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


def _warn_energy_drift(vs: torch.Tensor, metric: FluidMetric, num_steps: int, method: str) -> None:
    if vs.shape[0] == 0:
        return
    with torch.no_grad():
        e0 = metric.energy(vs[:, 0].detach())
        e1 = metric.energy(vs[:, -1].detach())
    keep = e0 > 0  # a zero field has no energy to drift from
    if not bool(keep.any()):
        return
    ratio = e1[keep] / e0[keep]
    worst = float(torch.maximum(ratio, 1.0 / ratio).max())  # a vanished energy gives inf: warns
    if worst > ENERGY_DRIFT_LIMIT:
        warnings.warn(
            f"shoot({method!r}): the kinetic energy (L v, v), which EPDiff conserves, changed by a factor "
            f"{worst:.3g} over {num_steps} steps; the integration diverged, use more `num_steps` or a "
            "smaller / smoother `v0`.",
            EnergyDriftWarning,
            stacklevel=3,
        )


def _integrate_epdiff(v0: torch.Tensor, metric: FluidMetric, num_steps: int, method: str) -> torch.Tensor:
    """The time loop of :func:`shoot` on validated input; ``(B, T+1, D, *S)``."""
    dt = 1.0 / num_steps
    out = [v0]
    v = v0
    if method == "euler":
        for _ in range(num_steps):
            v = v + dt * _rhs(v, metric)
            out.append(v)
    elif method == "rk4":
        for _ in range(num_steps):
            k1 = _rhs(v, metric)
            k2 = _rhs(v + 0.5 * dt * k1, metric)
            k3 = _rhs(v + 0.5 * dt * k2, metric)
            k4 = _rhs(v + dt * k3, metric)
            v = v + (dt / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
            out.append(v)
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
    return torch.stack(out, dim=1)
