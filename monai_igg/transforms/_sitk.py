"""Conversion between MONAI channel-first arrays with RAS affines and SimpleITK images (LPS).

MONAI (like nibabel) describes an image by a homogeneous affine ``A`` mapping a voxel index
``(i_0, ..., i_{r-1})`` -- array axes in order -- to RAS+ world coordinates in mm. ITK describes
the same image by origin ``o``, spacing ``s`` and direction ``R`` in LPS+ world coordinates:
``x_lps = o + R diag(s) idx``. With ``F = diag(-1, -1, 1)`` (``diag(-1, -1)`` in 2D, the
convention MONAI's ITK reader uses), ``F A[:r, :r] = R diag(s)`` and ``F A[:r, r] = o``.

ITK's image index ``(x, y, z)`` is the MONAI array index ``(i_0, i_1, i_2)``; ``GetImageFromArray``
expects the array in ``[z, y, x]`` order, hence the axis reversal in :func:`array_to_sitk`.
The spacing is taken as the column norms of ``F A[:r, :r]`` and the direction as the normalised
columns, so even sheared affines are represented exactly (ITK only requires an invertible
direction matrix).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import SimpleITK as sitk
import torch
from monai.data import MetaTensor
from monai.data.utils import affine_to_spacing, to_affine_nd

__all__ = [
    "SITK_INTERPOLATORS",
    "lps_flip",
    "ras_to_lps_matrix",
    "affine_to_sitk_geometry",
    "sitk_geometry_to_affine",
    "array_to_sitk",
    "sitk_to_array",
    "reference_image",
    "sitk_affine_to_matrix",
    "matrix_to_sitk_affine",
    "homogeneous_to_sitk_affine",
    "get_affine",
    "resample_channels",
    "interpolator",
    "make_like",
]

#: MONAI-style interpolation names -> SimpleITK interpolators.
SITK_INTERPOLATORS = {
    "nearest": sitk.sitkNearestNeighbor,
    "bilinear": sitk.sitkLinear,
    "linear": sitk.sitkLinear,
    "trilinear": sitk.sitkLinear,
    "bicubic": sitk.sitkBSpline,
    "bspline": sitk.sitkBSpline,
}


def interpolator(mode: str) -> int:
    """Map a MONAI-style interpolation name to a SimpleITK interpolator.

    Raises:
        ValueError: when ``mode`` is not one of :data:`SITK_INTERPOLATORS`.
    """
    try:
        return SITK_INTERPOLATORS[str(mode).lower()]
    except KeyError:
        raise ValueError(f"mode must be one of {sorted(SITK_INTERPOLATORS)}, got {mode!r}.") from None


def lps_flip(spatial_dims: int) -> np.ndarray:
    """The ``(r, r)`` diagonal RAS<->LPS flip (its own inverse)."""
    if spatial_dims not in (2, 3):
        raise ValueError(f"spatial_dims must be 2 or 3, got {spatial_dims}.")
    return np.diag([-1.0, -1.0, 1.0][:spatial_dims])


def ras_to_lps_matrix(spatial_dims: int) -> np.ndarray:
    """Homogeneous ``(r+1, r+1)`` RAS<->LPS flip."""
    out = np.eye(spatial_dims + 1)
    out[:spatial_dims, :spatial_dims] = lps_flip(spatial_dims)
    return out


def get_affine(img: Any, spatial_dims: int) -> np.ndarray:
    """The ``(r+1, r+1)`` RAS affine of ``img`` (identity for arrays without metadata)."""
    if isinstance(img, MetaTensor):
        aff = img.peek_pending_affine()
        aff = aff.detach().cpu().numpy() if isinstance(aff, torch.Tensor) else np.asarray(aff)
        return to_affine_nd(spatial_dims, aff.astype(np.float64))
    return np.eye(spatial_dims + 1)


def affine_to_sitk_geometry(affine: np.ndarray, spatial_dims: int) -> tuple[list, list, list]:
    """Convert a RAS affine to ITK ``(origin, spacing, direction)`` in LPS.

    Args:
        affine: ``(n, n)`` homogeneous affine, ``n >= 2``; reduced to ``spatial_dims`` with
            ``monai.data.utils.to_affine_nd``.
        spatial_dims: 2 or 3.

    Returns:
        origin (r floats), spacing (r floats), direction (r*r floats, row-major).

    Raises:
        ValueError: when the affine is singular.
    """
    aff = to_affine_nd(spatial_dims, np.asarray(affine, dtype=np.float64))
    flip = lps_flip(spatial_dims)
    m = flip @ aff[:spatial_dims, :spatial_dims]
    origin = flip @ aff[:spatial_dims, spatial_dims]
    spacing = np.linalg.norm(m, axis=0)
    if np.any(spacing <= 1e-12) or abs(np.linalg.det(m)) <= 1e-12:
        raise ValueError(f"affine must be invertible, got\n{aff}.")
    direction = m / spacing
    return origin.tolist(), spacing.tolist(), direction.flatten().tolist()


def sitk_geometry_to_affine(
    origin: Sequence[float], spacing: Sequence[float], direction: Sequence[float]
) -> np.ndarray:
    """Inverse of :func:`affine_to_sitk_geometry`: the ``(r+1, r+1)`` RAS affine."""
    r = len(origin)
    flip = lps_flip(r)
    m = np.asarray(direction, dtype=np.float64).reshape(r, r) @ np.diag(np.asarray(spacing, dtype=np.float64))
    out = np.eye(r + 1)
    out[:r, :r] = flip @ m
    out[:r, r] = flip @ np.asarray(origin, dtype=np.float64)
    return out


def _set_geometry(image: sitk.Image, affine: np.ndarray, spatial_dims: int) -> sitk.Image:
    origin, spacing, direction = affine_to_sitk_geometry(affine, spatial_dims)
    image.SetOrigin(origin)
    image.SetSpacing(spacing)
    image.SetDirection(direction)
    return image


def array_to_sitk(array: Any, affine: np.ndarray, dtype: Any = np.float32) -> sitk.Image:
    """A spatial array ``(*S)`` (MONAI axis order) with its RAS affine -> ``sitk.Image``.

    Raises:
        ValueError: when the array is not 2D or 3D.
    """
    arr = array.detach().cpu().numpy() if isinstance(array, torch.Tensor) else np.asarray(array)
    if arr.ndim not in (2, 3):
        raise ValueError(f"array must be 2D or 3D spatial (no channel), got shape {tuple(arr.shape)}.")
    image = sitk.GetImageFromArray(np.ascontiguousarray(arr.astype(dtype).transpose()), isVector=False)
    return _set_geometry(image, affine, arr.ndim)


def sitk_to_array(image: sitk.Image) -> np.ndarray:
    """``sitk.Image`` -> spatial array in MONAI axis order."""
    return sitk.GetArrayFromImage(image).transpose()


def reference_image(spatial_shape: Sequence[int], affine: np.ndarray) -> sitk.Image:
    """An empty image defining an output grid for ``sitk.Resample``."""
    shape = [int(s) for s in spatial_shape]
    image = sitk.Image(shape, sitk.sitkUInt8)
    return _set_geometry(image, affine, len(shape))


def sitk_affine_to_matrix(transform: sitk.Transform, spatial_dims: int) -> np.ndarray:
    """Homogeneous LPS matrix ``W`` of an affine SimpleITK transform: ``T(x) = W[:r,:r] x + W[:r, r]``."""
    tx = sitk.AffineTransform(transform) if not isinstance(transform, sitk.AffineTransform) else transform
    a = np.asarray(tx.GetMatrix(), dtype=np.float64).reshape(spatial_dims, spatial_dims)
    c = np.asarray(tx.GetCenter(), dtype=np.float64)
    t = np.asarray(tx.GetTranslation(), dtype=np.float64)
    out = np.eye(spatial_dims + 1)
    out[:spatial_dims, :spatial_dims] = a
    out[:spatial_dims, spatial_dims] = t + c - a @ c
    return out


def matrix_to_sitk_affine(
    matrix: np.ndarray, center: Sequence[float] | None = None, translation: Sequence[float] | None = None
) -> sitk.AffineTransform:
    """Build ``sitk.AffineTransform`` ``T(x) = A (x - c) + c + t`` from an ``(r, r)`` matrix ``A``,
    centre ``c`` and translation ``t`` (LPS, mm); ``c`` and ``t`` default to zero."""
    m = np.asarray(matrix, dtype=np.float64)
    r = m.shape[0]
    tx = sitk.AffineTransform(r)
    tx.SetMatrix(m.flatten().tolist())
    tx.SetCenter([float(v) for v in (center if center is not None else [0.0] * r)])
    tx.SetTranslation([float(v) for v in (translation if translation is not None else [0.0] * r)])
    return tx


def homogeneous_to_sitk_affine(matrix: np.ndarray) -> sitk.AffineTransform:
    """Build ``sitk.AffineTransform`` from a homogeneous ``(r+1, r+1)`` LPS matrix."""
    m = np.asarray(matrix, dtype=np.float64)
    r = m.shape[0] - 1
    return matrix_to_sitk_affine(m[:r, :r], None, m[:r, r])


def resample_channels(
    array: Any,
    src_affine: np.ndarray,
    ref_shape: Sequence[int],
    ref_affine: np.ndarray,
    transform: sitk.Transform | None,
    mode: str = "bilinear",
    padding_value: float = 0.0,
) -> np.ndarray:
    """Resample every channel of ``array`` ``(C, *S)`` onto a reference grid.

    ``transform`` maps output (reference-grid) physical points to input physical points (ITK's
    resampling convention); ``None`` means identity, i.e. resampling through world coordinates.

    Returns:
        float32 array ``(C, *ref_shape)``.
    """
    arr = array.detach().cpu().numpy() if isinstance(array, torch.Tensor) else np.asarray(array)
    r = arr.ndim - 1
    ref = reference_image(ref_shape, ref_affine)
    tx = transform if transform is not None else sitk.Transform(r, sitk.sitkIdentity)
    interp = interpolator(mode)
    out = []
    for c in range(arr.shape[0]):
        moving = array_to_sitk(arr[c], src_affine)
        res = sitk.Resample(moving, ref, tx, interp, float(padding_value), sitk.sitkFloat32)
        out.append(sitk_to_array(res))
    return np.stack(out, 0).astype(np.float32)


def make_like(
    array: np.ndarray,
    like: Any,
    affine: np.ndarray | torch.Tensor | None = None,
    extra_meta: dict | None = None,
    dtype: Any = None,
) -> Any:
    """Wrap ``array`` as the type of ``like`` (MetaTensor, tensor or ndarray).

    For a MetaTensor, metadata is copied (shallow) from ``like``; ``affine`` (full size, e.g. 4x4
    for a 2D image as MONAI keeps it) replaces the affine, ``spatial_shape``/``pixdim`` follow.
    """
    if isinstance(like, MetaTensor):
        meta = dict(like.meta)
        if affine is not None:
            aff = torch.as_tensor(np.asarray(affine, dtype=np.float64) if not isinstance(affine, torch.Tensor)
                                  else affine.detach().cpu().double())
            meta["affine"] = aff
            if "pixdim" in meta:
                pix = np.asarray(meta["pixdim"], dtype=np.float64).copy()
                r = array.ndim - 1
                sp = affine_to_spacing(aff.numpy(), r=min(r, aff.shape[-1] - 1))
                if pix.ndim == 1 and pix.size >= 1 + len(sp):
                    pix[1 : 1 + len(sp)] = sp
                    meta["pixdim"] = pix
        meta["spatial_shape"] = np.asarray(array.shape[1:])
        if extra_meta:
            meta.update(extra_meta)
        t = torch.as_tensor(np.ascontiguousarray(array), dtype=dtype or like.dtype, device=like.device)
        return MetaTensor(t, meta=meta, applied_operations=[dict(op) for op in like.applied_operations])
    if isinstance(like, torch.Tensor):
        return torch.as_tensor(np.ascontiguousarray(array), dtype=dtype or like.dtype, device=like.device)
    return np.asarray(array, dtype=dtype or getattr(like, "dtype", array.dtype))
