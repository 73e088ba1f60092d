"""Carry the model's deformations to a scan's own grid: the affine conjugation of a diffeomorphism.

The model runs on a coarse grid in template (MNI) space; the scan lives on its own grid. With ``A_s`` the scan's
voxel -> world affine, ``A_m`` the model grid's voxel -> MNI affine and ``W`` the affine registration (MNI world ->
scan world, :func:`~monai_igg.transforms.affine_registration.alignment_info`'s ``world_ras``), a scan voxel ``x``
sits at model voxel

    y = M x,    M = A_m^-1 W^-1 A_s.

A deformation ``phi(y) = y + u(y)`` of the model grid (model voxels) is the deformation

    psi(x) = M^-1 phi(M x) = x + L^-1 u(M x),    L = the linear part of M

of the scan grid (scan voxels). It is a diffeomorphism exactly when ``phi`` is one, and its Jacobian determinant
is the model's carried over, ``det D psi(x) = det(L^-1 D phi(M x) L) = det D phi(M x)``: DetJac is invariant
under the affine conjugation, so volume changes read on the model grid hold on the scan.

Outside the brain the scan is kept: the carried displacement is multiplied by a weight ``w`` that is 1 on the
brain mask and falls to 0 over ``taper_mm`` outside it (a raised cosine of the distance to the mask). Beyond that
band the scan (skull, neck, background) is copied bit for bit; within it the CSF and meninges stretch to follow
the brain's surface. Inside the brain mask ``psi`` is exactly the conjugate above.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
import torch.nn.functional as F

__all__ = ["NativeSpaceMap", "voxel_map", "taper_weight"]


def voxel_map(scan_affine: np.ndarray, model_affine: np.ndarray, world_to_template: np.ndarray) -> np.ndarray:
    """``M = A_m^-1 W^-1 A_s``: scan voxel -> model voxel (homogeneous ``(4, 4)``).

    Args:
        scan_affine: ``(4, 4)`` scan voxel -> scan world (RAS mm).
        model_affine: ``(4, 4)`` model voxel -> template world (RAS mm).
        world_to_template: ``(4, 4)`` scan world -> template world (the inverse of the registration's ``world_ras``).

    Returns:
        ``(4, 4)`` float64.
    """
    return np.linalg.inv(np.asarray(model_affine, np.float64)) @ np.asarray(world_to_template, np.float64) @ np.asarray(
        scan_affine, np.float64
    )


def taper_weight(mask: np.ndarray, spacing: Sequence[float], taper_mm: float) -> np.ndarray:
    """1 on ``mask``, a raised cosine of the distance to it that reaches 0 at ``taper_mm``, 0 beyond.

    Args:
        mask: boolean ``(*S)`` brain mask.
        spacing: voxel size (mm) per axis.
        taper_mm: width of the band outside the mask where the weight falls from 1 to 0 (0: a hard edge).

    Returns:
        float32 ``(*S)`` in [0, 1].
    """
    from scipy import ndimage as ndi

    mask = np.asarray(mask, bool)
    if taper_mm <= 0:
        return mask.astype(np.float32)
    # the distance transform only needs the band around the mask: crop to the mask's box plus the taper
    idx = np.argwhere(mask)
    if idx.size == 0:
        return np.zeros(mask.shape, np.float32)
    pad = [int(np.ceil(taper_mm / s)) + 1 for s in spacing]
    lo = [max(0, int(a) - p) for a, p in zip(idx.min(0), pad)]
    hi = [min(n, int(b) + p + 1) for b, p, n in zip(idx.max(0), pad, mask.shape)]
    box = tuple(slice(a, b) for a, b in zip(lo, hi))
    dist = ndi.distance_transform_edt(~mask[box], sampling=tuple(float(s) for s in spacing))
    w = np.where(dist < taper_mm, 0.5 * (1.0 + np.cos(np.pi * dist / taper_mm)), 0.0)
    out = np.zeros(mask.shape, np.float32)
    out[box] = w.astype(np.float32)
    return out


def _normalised_grid(points: torch.Tensor, shape: Sequence[int]) -> torch.Tensor:
    """Voxel coordinates ``(N, D)`` (array-axis order) -> ``grid_sample``'s ``[-1, 1]`` (reversed axis order)."""
    size = torch.tensor([float(n - 1) for n in shape], dtype=points.dtype, device=points.device)
    return (2.0 * points / size - 1.0).flip(-1)


class NativeSpaceMap:
    """The model grid's deformations as deformations of one scan's grid (see the module docstring).

    Args:
        scan_shape: the scan's spatial shape ``(X, Y, Z)``.
        scan_affine: ``(4, 4)`` scan voxel -> world (RAS mm).
        model_shape: the model grid's spatial shape.
        model_affine: ``(4, 4)`` model voxel -> template world.
        world_to_template: ``(4, 4)`` scan world -> template world.
        brain_mask: boolean brain mask on the scan grid ``(X, Y, Z)``, or None (the whole carried deformation).
        taper_mm: band outside the mask over which the deformation falls to zero.
        chunk: scan voxels processed at once (bounds the memory of a carry to about ``chunk x 100`` bytes).

    Raises:
        ValueError: shapes that are not 3D, or a mask of another shape.
    """

    def __init__(self, scan_shape: Sequence[int], scan_affine: np.ndarray, model_shape: Sequence[int],
                 model_affine: np.ndarray, world_to_template: np.ndarray, brain_mask: np.ndarray | None = None,
                 taper_mm: float = 6.0, chunk: int = 2_000_000) -> None:
        self.scan_shape = tuple(int(s) for s in scan_shape)
        self.model_shape = tuple(int(s) for s in model_shape)
        if len(self.scan_shape) != 3 or len(self.model_shape) != 3:
            raise ValueError(f"scan and model grids must be 3D, got {self.scan_shape} and {self.model_shape}.")
        self.scan_affine = np.asarray(scan_affine, np.float64)
        self.matrix = voxel_map(scan_affine, model_affine, world_to_template)
        self.linear_inv = np.linalg.inv(self.matrix[:3, :3])
        self.spacing = tuple(float(s) for s in np.linalg.norm(self.scan_affine[:3, :3], axis=0))
        self.taper_mm = float(taper_mm)
        self.chunk = int(chunk)
        if brain_mask is not None:
            brain_mask = np.asarray(brain_mask, bool)
            if brain_mask.shape != self.scan_shape:
                raise ValueError(f"brain_mask has shape {brain_mask.shape}, the scan {self.scan_shape}.")
            self.weight = taper_weight(brain_mask, self.spacing, self.taper_mm)
        else:
            self.weight = np.ones(self.scan_shape, np.float32)
        # only voxels with a weight > 0 move: keep their indices and model coordinates
        flat = self.weight.reshape(-1)
        self.moving = np.flatnonzero(flat > 0)
        self._w = torch.from_numpy(flat[self.moving])

    def _scan_points(self, index: np.ndarray) -> np.ndarray:
        return np.stack(np.unravel_index(index, self.scan_shape), -1).astype(np.float64)

    def _model_grid(self, index: np.ndarray, frames: int) -> torch.Tensor:
        """``grid_sample`` grid ``(frames, 1, 1, n, 3)`` of the model points ``M x`` of scan voxels ``index``."""
        x = self._scan_points(index)
        y = torch.from_numpy((x @ self.matrix[:3, :3].T + self.matrix[:3, 3]).astype(np.float32))
        return _normalised_grid(y, self.model_shape).reshape(1, 1, 1, -1, 3).expand(frames, -1, -1, -1, -1)

    def carry(self, displacement: torch.Tensor) -> torch.Tensor:
        """The tapered scan-grid displacement ``w(x) L^-1 u(M x)`` of a model-grid displacement ``u``.

        Args:
            displacement: ``(F, 3, *model_shape)`` displacements in model voxels (``F`` frames or samples).

        Returns:
            ``(F, 3, n)`` float32 displacements in scan voxels at the moving voxels (``self.moving``).
        """
        u = torch.as_tensor(displacement, dtype=torch.float32)
        if u.ndim != 5 or u.shape[1] != 3 or tuple(u.shape[2:]) != self.model_shape:
            raise ValueError(f"displacement must be (F, 3, *{self.model_shape}), got {tuple(u.shape)}.")
        lin = torch.from_numpy(self.linear_inv.astype(np.float32))
        out = torch.empty((u.shape[0], 3, self.moving.size), dtype=torch.float32)
        for start in range(0, self.moving.size, self.chunk):
            idx = self.moving[start : start + self.chunk]
            # zeros outside the model box: no deformation where the model did not look
            val = F.grid_sample(u, self._model_grid(idx, u.shape[0]), mode="bilinear", padding_mode="zeros",
                                align_corners=True)[:, :, 0, 0]
            weight = self._w[start : start + idx.size]
            out[:, :, start : start + idx.size] = torch.einsum("ij,fjn->fin", lin, val) * weight
        return out

    def warp_values(self, image: np.ndarray, displacement: torch.Tensor) -> torch.Tensor:
        """The scan resampled at ``x + d(x)`` at the moving voxels only (see :meth:`warp`).

        Returns:
            float32 ``(F, n)``, one row per frame, columns in the order of ``self.moving``.
        """
        src = torch.as_tensor(np.asarray(image, np.float32))[None, None]
        out = torch.empty((displacement.shape[0], self.moving.size), dtype=torch.float32)
        for start in range(0, self.moving.size, self.chunk):
            idx = self.moving[start : start + self.chunk]
            x = torch.from_numpy(self._scan_points(idx).astype(np.float32))
            p = x[None] + displacement[:, :, start : start + idx.size].transpose(1, 2)  # (F, n, 3)
            grid = _normalised_grid(p, self.scan_shape)[:, None, None]
            # every frame samples the same scan: one call, the scan broadcast over the frames
            val = F.grid_sample(src.expand(p.shape[0], -1, -1, -1, -1), grid, mode="bilinear", padding_mode="border",
                                align_corners=True)
            out[:, start : start + idx.size] = val.reshape(p.shape[0], -1)
        return out

    def warp(self, image: np.ndarray, displacement: torch.Tensor) -> np.ndarray:
        """The scan resampled at ``x + d(x)`` for carried inverse displacements (the scan deformed forward).

        Args:
            image: the scan ``(X, Y, Z)``.
            displacement: ``(F, 3, n)`` from :meth:`carry` of ``phi_t^-1`` displacements.

        Returns:
            float32 ``(F, X, Y, Z)``; voxels that do not move are copied, not interpolated.
        """
        return self.fill(image, self.warp_values(image, displacement))

    def fill(self, image: np.ndarray, values: torch.Tensor | np.ndarray) -> np.ndarray:
        """``(F, X, Y, Z)`` copies of the scan with the moving voxels set to ``values`` ``(F, n)``."""
        values = np.asarray(values, np.float32)
        out = np.repeat(np.asarray(image, np.float32).reshape(1, -1), values.shape[0], axis=0)
        out[:, self.moving] = values
        return out.reshape(values.shape[0], *self.scan_shape)

    def scatter(self, values: torch.Tensor) -> torch.Tensor:
        """Dense ``(F, C, X, Y, Z)`` fields from moving-voxel values ``(F, C, n)`` (zero elsewhere)."""
        out = torch.zeros((values.shape[0], values.shape[1], int(np.prod(self.scan_shape))), dtype=values.dtype)
        out[:, :, torch.from_numpy(self.moving)] = values
        return out.reshape(values.shape[0], values.shape[1], *self.scan_shape)

    def jacobian_determinant(self, displacement: torch.Tensor) -> np.ndarray:
        """DetJac of ``psi = id + d`` on the scan grid for carried forward displacements ``d``.

        Central differences in scan voxels (one-sided at the faces) on the box of the moving voxels; 1 where nothing
        moves. (``monai_igg.geodesic.jacobian_determinant`` is periodic, and transforms sit below geodesic in the
        package's layering, so the determinant is written here.)

        Args:
            displacement: ``(F, 3, n)`` from :meth:`carry` of ``phi_t`` displacements.

        Returns:
            float32 ``(F, X, Y, Z)``.
        """
        out = np.ones((displacement.shape[0], *self.scan_shape), np.float32)
        if self.moving.size == 0:
            return out
        # the moving voxels' box, one voxel wider, is where the displacement's derivatives are non-zero
        pts = np.unravel_index(self.moving, self.scan_shape)
        box = tuple(slice(max(0, int(p.min()) - 1), min(n, int(p.max()) + 2)) for p, n in zip(pts, self.scan_shape))
        for f in range(displacement.shape[0]):
            dense = self.scatter(displacement[f : f + 1])[0][(slice(None), *box)]
            grads = [torch.gradient(dense[c], dim=(0, 1, 2)) for c in range(3)]  # grads[c][a] = d u_c / d x_a
            j = [[grads[c][a] + (1.0 if a == c else 0.0) for a in range(3)] for c in range(3)]
            det = (
                j[0][0] * (j[1][1] * j[2][2] - j[1][2] * j[2][1])
                - j[0][1] * (j[1][0] * j[2][2] - j[1][2] * j[2][0])
                + j[0][2] * (j[1][0] * j[2][1] - j[1][1] * j[2][0])
            )
            out[(f, *box)] = det.numpy()
        return out

    def sample_model_field(self, field: torch.Tensor) -> np.ndarray:
        """A model-grid scalar field ``(F, 1, *model_shape)`` read at every scan voxel's model point ``M x``.

        Returns:
            float32 ``(F, X, Y, Z)`` (0 outside the model box).
        """
        f = torch.as_tensor(field, dtype=torch.float32)
        n = int(np.prod(self.scan_shape))
        out = torch.empty((f.shape[0], n), dtype=torch.float32)
        for start in range(0, n, self.chunk):
            idx = np.arange(start, min(n, start + self.chunk))
            out[:, start : start + idx.size] = F.grid_sample(f, self._model_grid(idx, f.shape[0]), mode="bilinear",
                                                             padding_mode="zeros", align_corners=True)[:, 0, 0, 0]
        return out.reshape(f.shape[0], *self.scan_shape).numpy()
