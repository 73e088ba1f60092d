"""Integration of a time-dependent velocity field into the flow ``d phi_t / dt = v_t o phi_t``.

Both the forward map ``phi_t`` and its inverse ``phi_t^-1`` are advanced with second-order
(Heun / trapezoidal) steps on the velocities sampled at ``t_k = k / T``, so the composition
error ``phi_t^-1 o phi_t - id`` stays a small fraction of a voxel for smooth fields.

Band-limited geodesics (:func:`~monai_igg.geodesic.flash.shoot_band`) are integrated from their band
coefficients: each velocity is brought to full resolution just before the step that samples it, so
that only two full-resolution velocity fields exist at a time.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch

from ._checks import check_geodesic
from .flash import _from_band, check_band
from .interpolation import _identity_grid, sample_periodic

__all__ = ["integrate"]


def integrate(
    velocities: torch.Tensor, spatial_size: Sequence[int] | None = None, forward: bool = True
) -> tuple[torch.Tensor | None, torch.Tensor]:
    """Integrate velocities ``v_{t_k}`` into the displacements of ``phi_{t_k}`` and ``phi_{t_k}^-1``.

    Forward trajectories use Heun's rule ``y' = y + dt/2 (v_k(y) + v_{k+1}(y + dt v_k(y)))``; the
    inverse follows the backward characteristic through ``x`` with the mirrored rule and composes
    with the previous inverse: ``phi_{k+1}^-1 = phi_k^-1 o (backward step)``.

    Args:
        velocities: real ``(B, T+1, D, *S)`` at ``t_k = k / T``, voxel units; or complex band
            velocities ``(B, T+1, D, *modes)`` (:func:`~monai_igg.geodesic.flash.shoot_band`), with
            ``spatial_size``.
        spatial_size: the grid ``S`` of band velocities (required for them, ignored otherwise).
        forward: also integrate ``phi_t``; False returns ``(None, phi_inv)`` at half the cost (what warping the
            source needs, e.g. the image term of training).

    Returns:
        ``(phi, phi_inv)``: displacement fields ``(B, T+1, D, *S)`` of ``phi_t`` and ``phi_t^-1``;
        index 0 is zero (``phi_0 = id``).

    Raises:
        ValueError: wrong rank / component count, fewer than 2 time points, non-finite values; band
            velocities without ``spatial_size`` or with more modes than it.
    """
    if isinstance(velocities, torch.Tensor) and velocities.is_complex():
        if spatial_size is None:
            raise ValueError("`spatial_size` is required to integrate band velocities (complex `velocities`).")
        size = tuple(int(n) for n in spatial_size)
        if velocities.ndim not in (5, 6) or velocities.shape[1] < 2:
            raise ValueError(
                f"`velocities` (band) must have shape (B, T+1, D, *modes) with T >= 1, got {tuple(velocities.shape)}."
            )
        check_band(velocities.flatten(0, 1), "velocities", size)  # every step, as (B * (T+1), D, *modes)

        def at(k: int) -> torch.Tensor:
            return _from_band(velocities[:, k], size)

        num_points = velocities.shape[1]
    else:
        check_geodesic(velocities, "velocities")

        def at(k: int) -> torch.Tensor:
            return velocities[:, k]

        num_points = velocities.shape[1]
    return _integrate(at, num_points, forward)


def _integrate(at, num_points: int, forward: bool = True) -> tuple[torch.Tensor | None, torch.Tensor]:
    """The time loop of :func:`integrate`; ``at(k)`` gives the full-resolution ``v_{t_k}`` ``(B, D, *S)``."""
    num_steps = num_points - 1
    dt = 1.0 / num_steps
    v0 = at(0)
    grid = _identity_grid(tuple(v0.shape[2:]), v0.device, v0.dtype).unsqueeze(0)
    u = torch.zeros_like(v0)
    u_inv = torch.zeros_like(v0)
    phis, phis_inv = [u], [u_inv]
    v_b = v0
    for k in range(num_steps):
        v_a, v_b = v_b, at(k + 1)
        if forward:
            # forward: positions of the particles that started on the grid
            y = grid + u
            # At k = 0 the particles sit exactly on grid nodes, where linear interpolation has a kink
            # (one-sided derivative); the sample there is v_a itself, so skip the interpolation.
            k1 = v_a if k == 0 else sample_periodic(v_a, y)
            k2 = sample_periodic(v_b, y + dt * k1)
            u = u + 0.5 * dt * (k1 + k2)
        # inverse: where the particle at x at time t_{k+1} was at time t_k
        b1 = v_b
        b2 = sample_periodic(v_a, grid - dt * b1)
        back = -0.5 * dt * (b1 + b2)
        u_inv = back if k == 0 else back + sample_periodic(u_inv, grid + back)  # phi_0^-1 = id
        if forward:
            phis.append(u)
        phis_inv.append(u_inv)
    return (torch.stack(phis, dim=1) if forward else None), torch.stack(phis_inv, dim=1)
