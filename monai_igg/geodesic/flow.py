"""Integration of a time-dependent velocity field into the flow ``d phi_t / dt = v_t o phi_t``.

Both the forward map ``phi_t`` and its inverse ``phi_t^-1`` are advanced with second-order
(Heun / trapezoidal) steps on the velocities sampled at ``t_k = k / T``, so the composition
error ``phi_t^-1 o phi_t - id`` stays a small fraction of a voxel for smooth fields.

Band-limited geodesics (:func:`~monai_igg.geodesic.flash.shoot_band`) are integrated from their band
coefficients: each velocity is brought to full resolution just before the step that samples it, so
that only two full-resolution velocity fields exist at a time.

``grid_size`` integrates on a coarser grid and brings the displacements to the image grid by trigonometric
interpolation. A smooth velocity's flow is smooth, so a grid that holds the velocity's band twice over loses
little (``benchmarks/large_3d.py`` prints the difference), and the flow, the costliest full-resolution part of
training on large 3D grids, then costs ``prod(grid_size) / prod(S)`` of its full-resolution time and memory.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch

from ._checks import check_geodesic
from .flash import _from_band, check_band
from .interpolation import _identity_grid, sample_periodic
from .spectral import fourier_downsample, fourier_upsample

__all__ = ["integrate"]


def integrate(
    velocities: torch.Tensor,
    spatial_size: Sequence[int] | None = None,
    forward: bool = True,
    grid_size: Sequence[int] | None = None,
    last_only: bool = False,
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
        grid_size: integrate on this coarser grid ``G`` (``G[d] <= S[d]``; default: ``S``) and return the
            displacements Fourier-interpolated to ``S``, in voxel units of ``S``. The velocities are taken to
            ``G`` exactly for band velocities (``G`` must hold their modes), by spectral truncation
            (:func:`~monai_igg.geodesic.spectral.fourier_downsample`) for real ones.
        last_only: return the displacements at ``t = 1`` alone, ``(B, 1, D, *S)`` (with ``grid_size``, only
            that time point is interpolated to ``S``).

    Returns:
        ``(phi, phi_inv)``: displacement fields ``(B, T+1, D, *S)`` of ``phi_t`` and ``phi_t^-1``;
        index 0 is zero (``phi_0 = id``). ``(B, 1, D, *S)`` for ``last_only``.

    Raises:
        ValueError: wrong rank / component count, fewer than 2 time points, non-finite values; band
            velocities without ``spatial_size`` or with more modes than it; a ``grid_size`` with the wrong
            number of axes, larger than ``S``, or (band velocities) with fewer points than their modes on an axis.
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
        grid = _grid_size(grid_size, size)
        if grid != size:
            check_band(velocities[:, 0], "velocities", grid)  # the coarse grid must hold the band
        scale = _unit_scale(grid, size, velocities.real.dtype, velocities.device)

        def at(k: int) -> torch.Tensor:
            # series coefficients do not depend on the grid: the same field, sampled on G, in G's voxel units
            v = _from_band(velocities[:, k], grid)
            return v if scale is None else v * scale
    else:
        check_geodesic(velocities, "velocities")
        size = tuple(velocities.shape[3:])
        grid = _grid_size(grid_size, size)
        scale = _unit_scale(grid, size, velocities.dtype, velocities.device)

        # one unbind, not a select per step: under autograd each select's backward fills a zero tensor of the whole
        # path (T + 1 fields) to put one field's gradient in; unbind's backward stacks them once
        steps = velocities.unbind(1)

        def at(k: int) -> torch.Tensor:
            return steps[k] if scale is None else fourier_downsample(steps[k], grid) * scale

    phi, phi_inv = _integrate(at, velocities.shape[1], forward, history=not last_only)
    if grid == size:
        return phi, phi_inv
    return (None if phi is None else _to_image_grid(phi, size, scale)), _to_image_grid(phi_inv, size, scale)


def _grid_size(grid_size: Sequence[int] | None, size: tuple[int, ...]) -> tuple[int, ...]:
    if grid_size is None:
        return size
    grid = tuple(int(n) for n in grid_size)
    if len(grid) != len(size) or any(g < 1 or g > n for g, n in zip(grid, size)):
        raise ValueError(f"`grid_size` {grid} must have {len(size)} entries in [1, the velocities' grid {size}].")
    return grid


def _unit_scale(grid: tuple[int, ...], size: tuple[int, ...], dtype, device) -> torch.Tensor | None:
    """Per-component factor from voxel units of ``size`` to those of ``grid``, ``(1, D, 1, ..)``; None if equal."""
    if grid == size:
        return None
    ratio = torch.tensor([g / n for g, n in zip(grid, size)], dtype=dtype, device=device)
    return ratio.reshape(1, len(size), *([1] * len(size)))


def _to_image_grid(u: torch.Tensor, size: tuple[int, ...], scale: torch.Tensor) -> torch.Tensor:
    """Displacements ``(B, T+1, D, *G)`` in voxels of ``G`` to ``(B, T+1, D, *S)`` in voxels of ``S``.

    Trigonometric interpolation: the displacement of a periodic flow is periodic, and interpolating it by its
    Fourier series is exact for all it holds below ``G``'s Nyquist frequency; index 0 stays exactly zero.
    """
    b, t = u.shape[:2]
    if u.numel() == 0:  # the FFT backends reject empty batches
        return u.new_zeros((b, t, u.shape[2], *size))
    up = fourier_upsample(u.flatten(0, 1), size) / scale
    return up.reshape(b, t, *up.shape[1:])


def _integrate(
    at, num_points: int, forward: bool = True, history: bool = True
) -> tuple[torch.Tensor | None, torch.Tensor]:
    """The time loop of :func:`integrate`; ``at(k)`` gives the full-resolution ``v_{t_k}`` ``(B, D, *S)``. Without
    ``history`` only the maps at ``t = 1`` are returned, ``(B, 1, D, *S)`` (no stack of every step)."""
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
        if not history:
            phis, phis_inv = phis[-1:], phis_inv[-1:]
    return (torch.stack(phis, dim=1) if forward else None), torch.stack(phis_inv, dim=1)
