"""EPDiff geodesic shooting: ``dv/dt = -K[(Dv)^T m + (Dm) v + m div v]``, ``m = L v``.

Three integrators of the same equation:

- ``"euler"``: forward Euler on ``v`` (the paper's numerical reference); first order.
- ``"rk4"``: classical Runge-Kutta on ``v``; fourth order in time, the accurate default.
- ``"lagrangian"``: the momentum is transported by the flow, ``m_t = Ad*_{phi_t^-1} m_0``, i.e.
  ``m_t(x) = |det D psi(x)| D psi(x)^T m_0(psi(x))`` with ``psi = phi_t^-1``; ``psi`` advances by
  a midpoint (second-order) semi-Lagrangian step. Conserves momentum structurally; costs two
  interpolations per step.
"""

from __future__ import annotations

import torch

from ._checks import check_vector_field
from .differential import _central_difference, jacobian_determinant, jacobian_matrix
from .interpolation import _identity_grid, sample_periodic
from .metric import FluidMetric

__all__ = ["epdiff_rhs", "coadjoint", "shoot", "SHOOTING_METHODS"]

SHOOTING_METHODS = ("euler", "rk4", "lagrangian")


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
        ``dv/dt``, ``(B, D, *S)``.
    """
    check_vector_field(v, "v")
    return _rhs(v, metric)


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
        velocities at ``t_k = k / T``: ``(B, T+1, D, *S)``; ``[:, 0]`` is ``v0``.

    Raises:
        ValueError: wrong shape or channel count of ``v0``, non-finite ``v0``, ``num_steps < 1``,
            unknown ``method``, ``metric`` not a :class:`FluidMetric`.
    """
    check_vector_field(v0, "v0")
    if not isinstance(metric, FluidMetric):
        raise ValueError(f"`metric` must be a FluidMetric, got {type(metric).__name__}.")
    if isinstance(num_steps, bool) or not isinstance(num_steps, int) or num_steps < 1:
        raise ValueError(f"`num_steps` must be an integer >= 1, got {num_steps!r}.")
    if method not in SHOOTING_METHODS:
        raise ValueError(f"`method` must be one of {SHOOTING_METHODS}, got {method!r}.")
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
