"""N4 bias-field correction on SimpleITK's ``N4BiasFieldCorrectionImageFilter``.

The multiplicative bias ``b`` is estimated on a shrunk copy of the image (speed) and then
evaluated at full resolution through ``GetLogBiasFieldAsImage`` (a B-spline in physical space),
so the corrected image ``img / exp(log b)`` keeps the input grid, affine and metadata.
"""

from __future__ import annotations

import functools
from collections.abc import Hashable, Mapping, Sequence
from typing import Any

import numpy as np
import SimpleITK as sitk
from monai.config import KeysCollection
from monai.transforms import MapTransform, Transform
from monai.utils import convert_to_numpy, ensure_tuple

from ._sitk import array_to_sitk, get_affine, make_like, sitk_to_array

# MONAI's converter handles MetaTensor, tensors on any device, arrays and nested sequences
_to_numpy = functools.partial(convert_to_numpy, wrap_sequence=True)

__all__ = ["N4BiasFieldCorrection", "N4BiasFieldCorrectiond"]


class N4BiasFieldCorrection(Transform):
    """N4 bias-field correction of a channel-first image ``(C, *S)`` (2D or 3D), channel by channel.

    Args:
        shrink_factor: the bias is estimated on the image shrunk by this integer factor per axis
            (1 = full resolution; capped so each axis keeps >= 4 voxels); the log-bias is then
            evaluated on the full grid.
        num_iterations: maximum iterations per fitting level (one value, or one per level, which
            then also sets the number of levels).
        num_fitting_levels: B-spline fitting levels when ``num_iterations`` is a single value.
        convergence_threshold: N4 convergence threshold.
        num_control_points: B-spline control points per axis at the coarsest level (>= spline_order + 1).
        spline_order: B-spline order.
        bias_field_fwhm: full width at half maximum of the Gaussian deconvolution kernel.
        wiener_filter_noise: Wiener filter noise used in the sharpening.
        num_histogram_bins: histogram bins used by N4.
        otsu_bins: histogram bins of the Otsu threshold used as mask when none is given.
        min_mask_voxels: minimum voxel count of the (shrunk) mask; fewer raise an error.

    Non-positive voxels are excluded from the estimation (N4 works on ``log(img)``) but are
    divided by the bias like every other voxel.
    """

    def __init__(
        self,
        shrink_factor: int = 4,
        num_iterations: int | Sequence[int] = 50,
        num_fitting_levels: int = 4,
        convergence_threshold: float = 1e-3,
        num_control_points: int = 4,
        spline_order: int = 3,
        bias_field_fwhm: float = 0.15,
        wiener_filter_noise: float = 0.01,
        num_histogram_bins: int = 200,
        otsu_bins: int = 200,
        min_mask_voxels: int = 8,
    ) -> None:
        if int(shrink_factor) < 1:
            raise ValueError(f"shrink_factor must be a positive integer, got {shrink_factor}.")
        iters = [int(i) for i in ensure_tuple(num_iterations)]
        if len(iters) == 1:
            if int(num_fitting_levels) < 1:
                raise ValueError(f"num_fitting_levels must be >= 1, got {num_fitting_levels}.")
            iters = iters * int(num_fitting_levels)
        if any(i < 1 for i in iters):
            raise ValueError(f"num_iterations must be positive, got {num_iterations}.")
        if int(num_control_points) < int(spline_order) + 1:
            raise ValueError(
                f"num_control_points ({num_control_points}) must be >= spline_order + 1 ({spline_order + 1})."
            )
        self.shrink_factor = int(shrink_factor)
        self.num_iterations = iters
        self.convergence_threshold = float(convergence_threshold)
        self.num_control_points = int(num_control_points)
        self.spline_order = int(spline_order)
        self.bias_field_fwhm = float(bias_field_fwhm)
        self.wiener_filter_noise = float(wiener_filter_noise)
        self.num_histogram_bins = int(num_histogram_bins)
        self.otsu_bins = int(otsu_bins)
        self.min_mask_voxels = int(min_mask_voxels)

    def _mask(self, image: sitk.Image, mask: Any, spatial_shape: tuple) -> sitk.Image:
        if mask is None:
            # Otsu separates head from background; voxels below the threshold get 0
            m = sitk.OtsuThreshold(image, 0, 1, self.otsu_bins)
        else:
            m_arr = _to_numpy(mask)
            if m_arr.ndim == len(spatial_shape) + 1:
                m_arr = m_arr[0]
            if tuple(m_arr.shape) != tuple(spatial_shape):
                raise ValueError(
                    f"mask spatial shape {tuple(m_arr.shape)} must match the image's {tuple(spatial_shape)}."
                )
            m = sitk.GetImageFromArray(np.ascontiguousarray((m_arr > 0).astype(np.uint8).transpose()))
            m.CopyInformation(image)
        positive = sitk.Cast(image > 0, sitk.sitkUInt8)
        return sitk.Cast(m, sitk.sitkUInt8) * positive

    def log_bias_field(self, img: Any, mask: Any = None) -> np.ndarray:
        """Estimate the log bias field of every channel.

        Args:
            img: ``(C, *S)`` image (MetaTensor/tensor/array).
            mask: optional ``(*S)`` or ``(1, *S)`` foreground mask; Otsu of each channel when None.

        Returns:
            float32 array ``(C, *S)`` of ``log b``.

        Raises:
            ValueError: bad shapes, or a mask with too few (positive) voxels.
        """
        arr = _to_numpy(img).astype(np.float32)
        if arr.ndim not in (3, 4):
            raise ValueError(f"img must be channel-first 2D or 3D (C, H, W[, D]), got shape {tuple(arr.shape)}.")
        r = arr.ndim - 1
        affine = get_affine(img, r)
        shrink = [min(self.shrink_factor, max(1, s // 4)) for s in arr.shape[1:]]
        out = []
        for c in range(arr.shape[0]):
            image = array_to_sitk(arr[c], affine)
            m = self._mask(image, mask, arr.shape[1:])
            small = sitk.Shrink(image, shrink)
            small_mask = sitk.Shrink(m, shrink)
            count = int(sitk.GetArrayViewFromImage(small_mask).sum())
            if count < self.min_mask_voxels:
                raise ValueError(
                    f"N4 mask of channel {c} has {count} positive voxels after shrinking by {shrink} "
                    f"(min_mask_voxels={self.min_mask_voxels}); check the mask or the image intensities."
                )
            n4 = sitk.N4BiasFieldCorrectionImageFilter()
            n4.SetMaximumNumberOfIterations(self.num_iterations)
            n4.SetConvergenceThreshold(self.convergence_threshold)
            n4.SetNumberOfControlPoints([self.num_control_points] * r)
            n4.SetSplineOrder(self.spline_order)
            n4.SetBiasFieldFullWidthAtHalfMaximum(self.bias_field_fwhm)
            n4.SetWienerFilterNoise(self.wiener_filter_noise)
            n4.SetNumberOfHistogramBins(self.num_histogram_bins)
            n4.Execute(small, small_mask)
            # the fitted B-spline lives in physical space: evaluate it on the full-resolution grid
            out.append(sitk_to_array(n4.GetLogBiasFieldAsImage(image)).astype(np.float32))
        return np.stack(out, 0)

    def __call__(self, img: Any, mask: Any = None) -> Any:  # type: ignore[override]
        """Args: img ``(C, *S)``; mask ``(*S)``/``(1, *S)`` or None (Otsu).
        Returns: the corrected image, same type, shape, affine and metadata."""
        arr = _to_numpy(img).astype(np.float32)
        log_b = self.log_bias_field(img, mask)
        return make_like(arr / np.exp(log_b), img)


class N4BiasFieldCorrectiond(MapTransform):
    """Dictionary version of :class:`N4BiasFieldCorrection`.

    Args:
        keys: image keys to correct.
        mask_key: optional key of a foreground mask (Otsu per image when None or missing and
            ``allow_missing_mask``).
        bias_key_postfix: when set, the estimated multiplicative bias ``b`` of ``key`` is also
            stored under ``f"{key}_{bias_key_postfix}"`` (for quality control).
        allow_missing_keys: don't raise for missing keys.
        kwargs: forwarded to :class:`N4BiasFieldCorrection`.
    """

    def __init__(
        self,
        keys: KeysCollection,
        mask_key: Hashable | None = None,
        bias_key_postfix: str | None = None,
        allow_missing_keys: bool = False,
        **kwargs: Any,
    ) -> None:
        super().__init__(keys, allow_missing_keys)
        self.mask_key = mask_key
        self.bias_key_postfix = bias_key_postfix
        self.corrector = N4BiasFieldCorrection(**kwargs)

    def __call__(self, data: Mapping[Hashable, Any]) -> dict[Hashable, Any]:
        d = dict(data)
        mask = None
        if self.mask_key is not None:
            if self.mask_key not in d:
                raise ValueError(f"mask_key {self.mask_key!r} missing from the data (keys: {sorted(map(str, d))}).")
            mask = d[self.mask_key]
        for key in self.key_iterator(d):
            arr = _to_numpy(d[key]).astype(np.float32)
            log_b = self.corrector.log_bias_field(d[key], mask)
            if self.bias_key_postfix:
                d[f"{key}_{self.bias_key_postfix}"] = make_like(np.exp(log_b), d[key])
            d[key] = make_like(arr / np.exp(log_b), d[key])
        return d
