"""Periodic interpolation: warping images and composing displacement fields on the torus.

``torch.nn.functional.grid_sample`` has no wrap-around padding, so coordinates are reduced
modulo the grid size and the field is padded circularly by one voxel on the high side of every
axis; linear interpolation between voxel ``N-1`` and its periodic neighbour ``0`` is then
exactly what ``grid_sample(align_corners=True)`` computes on the padded grid. On CPU (float32 /
float64) linear interpolation runs as one fused loop instead (:mod:`._sampling_cpu`), with the
same values to rounding.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from ._checks import check_image, check_vector_field
from ._sampling_cpu import fused_sample_periodic

__all__ = ["warp", "compose", "sample_periodic"]

_MODES = ("bilinear", "nearest")


def _identity_grid(spatial: tuple[int, ...], device, dtype) -> torch.Tensor:
    axes = [torch.arange(n, device=device, dtype=dtype) for n in spatial]
    return torch.stack(torch.meshgrid(*axes, indexing="ij"), dim=0)  # (D, *S)


def sample_periodic(field: torch.Tensor, coords: torch.Tensor, mode: str = "bilinear") -> torch.Tensor:
    """Sample ``field`` at voxel coordinates ``coords`` with periodic boundary.

    Args:
        field: tensor ``(B, C, *S)``.
        coords: absolute voxel coordinates ``(B, D, *S_out)``; channel d indexes array axis d.
        mode: ``"bilinear"`` (linear / trilinear) or ``"nearest"``.

    Returns:
        tensor ``(B, C, *S_out)``.
    """
    if mode not in _MODES:
        raise ValueError(f"`mode` must be one of {_MODES}, got {mode!r}.")
    if mode == "bilinear":
        fused = fused_sample_periodic(field, coords)  # CPU: one fused loop, forward and backward
        if fused is not None:
            return fused
    dims = coords.shape[1]
    spatial = field.shape[2:]
    sizes = torch.tensor(spatial, device=coords.device, dtype=coords.dtype).reshape(1, dims, *([1] * dims))
    wrapped = torch.remainder(coords, sizes)
    # Circular pad of one voxel on the high side: index N is voxel 0 again.
    pad = []
    for _ in range(dims):
        pad += [0, 1]
    padded = F.pad(field, pad, mode="circular")
    # grid_sample wants normalised (x, y[, z]) = reversed array axes, in [-1, 1] over the padded size.
    norm = 2.0 * wrapped / sizes - 1.0
    grid = norm.flip(1).movedim(1, -1)
    gmode = "bilinear" if mode == "bilinear" else "nearest"
    return F.grid_sample(padded, grid, mode=gmode, padding_mode="border", align_corners=True)


def warp(image: torch.Tensor, ddf: torch.Tensor, mode: str = "bilinear") -> torch.Tensor:
    """Resample ``image`` at ``x + ddf(x)``: ``image o (id + ddf)`` on the periodic torus.

    With ``ddf = phi_inv[:, t]`` this is the template deformed to time t, ``s o phi_t^-1``.
    Same displacement convention as ``monai.networks.blocks.Warp`` (channel d along array axis d,
    voxels) but with periodic instead of border padding, matching the Fourier metric.

    Args:
        image: ``(B, C, *S)``.
        ddf: displacement ``(B, D, *S)`` with ``D == len(S)``.
        mode: ``"bilinear"`` for intensities, ``"nearest"`` for label maps.

    Returns:
        warped image ``(B, C, *S)``.

    Raises:
        ValueError: mismatched batch / spatial shapes, wrong channel count, non-finite ddf, unknown mode.
    """
    dims = check_vector_field(ddf, "ddf")
    check_image(image, "image", spatial_shape=tuple(ddf.shape[2:]))
    if image.ndim - 2 != dims:
        raise ValueError(f"`image` {tuple(image.shape)} and `ddf` {tuple(ddf.shape)} have different spatial dims.")
    if image.shape[0] != ddf.shape[0]:
        raise ValueError(f"batch sizes differ: `image` {tuple(image.shape)} vs `ddf` {tuple(ddf.shape)}.")
    coords = _identity_grid(tuple(ddf.shape[2:]), ddf.device, ddf.dtype).unsqueeze(0) + ddf
    return sample_periodic(image.to(ddf.dtype), coords, mode)


def compose(u1: torch.Tensor, u2: torch.Tensor) -> torch.Tensor:
    """Displacement of the composition ``(id + u1) o (id + u2)``: ``u2(x) + u1(x + u2(x))``.

    Args:
        u1: displacement ``(B, D, *S)`` applied second.
        u2: displacement ``(B, D, *S)`` applied first.

    Returns:
        displacement ``(B, D, *S)``.
    """
    check_vector_field(u1, "u1")
    check_vector_field(u2, "u2")
    if u1.shape != u2.shape:
        raise ValueError(f"`u1` {tuple(u1.shape)} and `u2` {tuple(u2.shape)} must have the same shape.")
    return u2 + warp(u1, u2)

