"""Affine pre-alignment to a template: the MONAI transforms ``AffineAlign`` / ``AffineAlignd``.

The SimpleITK registration and resampling routines they call, and the convention of the stored transform
(``meta["igg_affine_to_template"]``), are in :mod:`monai_igg.transforms.affine_registration`.
"""

from __future__ import annotations

import functools
from collections.abc import Hashable, Mapping, Sequence
from typing import Any

import numpy as np
from monai.config import KeysCollection
from monai.data import MetaTensor
from monai.transforms import InvertibleTransform, MapTransform
from monai.utils import convert_to_numpy, ensure_tuple, ensure_tuple_rep

from ._sitk import array_to_sitk, get_affine, make_like
from .affine_registration import (
    DEFAULT_ALIGN_META_KEY,
    _with_info,  # the stored-alignment record, shared with the routines
    alignment_info,
    apply_template_alignment,
    invert_template_alignment,
    load_reference,
    register_affine,
)

# MONAI's converter handles MetaTensor, tensors on any device, arrays and nested sequences
_to_numpy = functools.partial(convert_to_numpy, wrap_sequence=True)

__all__ = ["AffineAlign", "AffineAlignd"]


class AffineAlign(InvertibleTransform):
    """Affinely align a ``(C, *S)`` image to a template (2D or 3D) and resample it onto the template grid.

    The registration (Mattes MI, multi-resolution, similarity then ``AffineTransform``
    stages, the first initialised by ``CenteredTransformInitializer``) runs in physical space computed from the
    MetaTensor's RAS affine, so oblique and anisotropic inputs are handled. Channel ``channel``
    drives the registration; every channel is resampled. The estimate is stored in
    ``meta[meta_key]`` (see :func:`alignment_info`) and pushed to ``applied_operations`` so that
    :meth:`inverse` (and ``Compose.inverse``) can bring the image back onto its source grid.

    Args:
        template: template image (path, MetaTensor or array ``(C, *S)``).
        template_affine: RAS affine for a plain-array template (default identity).
        template_mask: optional mask (same forms) restricting the metric to the template's
            foreground (e.g. the brain mask).
        mode: interpolation of the output (``"bilinear"``, ``"nearest"``, ``"bspline"``).
        padding_value: value outside the source field of view.
        resample: when False the image is returned unchanged (source grid) with the estimate in
            its metadata (``output_space="source"``), e.g. for atlas skull stripping in subject space.
        meta_key: metadata key of the estimate.
        channel: channel of the input used for registration.
        stages, num_histogram_bins, sampling_strategy, sampling_percentage, min_samples, shrink_factors,
        smoothing_sigmas, smoothing_sigmas_in_physical_units, optimizer, learning_rate,
        num_iterations, min_step, relaxation_factor, gradient_magnitude_tolerance,
        convergence_minimum_value, convergence_window_size, initializer, random_seed: see
        :func:`register_affine`.
    """

    def __init__(
        self,
        template: Any,
        template_affine: Any = None,
        template_mask: Any = None,
        mode: str = "bilinear",
        padding_value: float = 0.0,
        resample: bool = True,
        meta_key: str = DEFAULT_ALIGN_META_KEY,
        channel: int = 0,
        stages: Sequence[str] = ("similarity", "affine"),
        num_histogram_bins: int = 32,
        sampling_strategy: str = "random",
        sampling_percentage: float = 0.25,
        min_samples: int = 5000,
        shrink_factors: Sequence[int] = (4, 2, 1),
        smoothing_sigmas: Sequence[float] = (2.0, 1.0, 0.0),
        smoothing_sigmas_in_physical_units: bool = False,
        optimizer: str = "regular_step",
        learning_rate: float | Sequence[float] | None = None,
        num_iterations: int = 200,
        min_step: float = 1e-4,
        relaxation_factor: float = 0.5,
        gradient_magnitude_tolerance: float = 1e-8,
        convergence_minimum_value: float = 1e-6,
        convergence_window_size: int = 10,
        initializer: str | None = "moments",
        random_seed: int | None = 0,
    ) -> None:
        self.template, self.template_affine, self.template_full_affine = load_reference(
            template, template_affine, "template"
        )
        self.spatial_dims = self.template.ndim - 1
        self.template_mask = None
        if template_mask is not None:
            m_arr, m_aff, _ = load_reference(template_mask, self.template_full_affine, "template_mask")
            self.template_mask = array_to_sitk(m_arr[0] > 0, m_aff, np.uint8)
        self._fixed = array_to_sitk(self.template[0], self.template_affine)
        self.mode = mode
        self.padding_value = padding_value
        self.resample = resample
        self.meta_key = meta_key
        self.channel = channel
        self.registration_kwargs = {
            "stages": stages,
            "num_histogram_bins": num_histogram_bins,
            "sampling_strategy": sampling_strategy,
            "sampling_percentage": sampling_percentage,
            "min_samples": min_samples,
            "shrink_factors": shrink_factors,
            "smoothing_sigmas": smoothing_sigmas,
            "smoothing_sigmas_in_physical_units": smoothing_sigmas_in_physical_units,
            "optimizer": optimizer,
            "learning_rate": learning_rate,
            "num_iterations": num_iterations,
            "min_step": min_step,
            "relaxation_factor": relaxation_factor,
            "gradient_magnitude_tolerance": gradient_magnitude_tolerance,
            "convergence_minimum_value": convergence_minimum_value,
            "convergence_window_size": convergence_window_size,
            "initializer": initializer,
            "random_seed": random_seed,
        }

    @property
    def template_spatial_shape(self) -> tuple[int, ...]:
        return tuple(int(s) for s in self.template.shape[1:])

    def _check(self, img: Any) -> np.ndarray:
        arr = _to_numpy(img)
        if arr.ndim - 1 != self.spatial_dims:
            raise ValueError(
                f"img must be channel-first with {self.spatial_dims} spatial dims like the template "
                f"{tuple(self.template.shape)}, got shape {tuple(arr.shape)}."
            )
        if not 0 <= self.channel < arr.shape[0]:
            raise ValueError(f"channel {self.channel} out of range for img shape {tuple(arr.shape)}.")
        return arr

    def estimate(self, img: Any) -> dict:
        """Register the template to ``img`` ``(C, *S)``; return the alignment dict (``T``: template -> img)."""
        arr = self._check(img)
        src_aff = get_affine(img, self.spatial_dims)
        moving = array_to_sitk(arr[self.channel], src_aff)
        tx, value = register_affine(self._fixed, moving, fixed_mask=self.template_mask, **self.registration_kwargs)
        return alignment_info(
            tx,
            src_aff,
            arr.shape[1:],
            self.template_affine,
            self.template_spatial_shape,
            output_space="template" if self.resample else "source",
            metric_value=value,
        )

    def apply(self, img: Any, info: Mapping, mode: str | None = None) -> Any:
        """Apply a stored alignment to ``img`` (in the same physical space as the registered image)."""
        self._check(img)
        if not self.resample:
            return make_like(_to_numpy(img), img, extra_meta={self.meta_key: _with_info(info, output_space="source")})
        orig_shape = tuple(int(s) for s in _to_numpy(img).shape[1:])
        orig_affine = _to_numpy(img.peek_pending_affine()) if isinstance(img, MetaTensor) else None
        out = apply_template_alignment(
            img, info, mode or self.mode, self.padding_value, self.meta_key, self.template_full_affine
        )
        if isinstance(out, MetaTensor):
            out = self.push_transform(
                out,
                orig_size=orig_shape,
                extra_info={"source_affine": orig_affine, "mode": mode or self.mode, "info": _with_info(info)},
            )
        return out

    def __call__(self, img: Any, mode: str | None = None) -> Any:  # type: ignore[override]
        """Args: img ``(C, *S)``. Returns: ``(C, *template_shape)`` (or ``img`` if ``resample=False``)."""
        return self.apply(img, self.estimate(img), mode)

    def inverse(self, data: Any) -> Any:
        """Resample an aligned MetaTensor back onto its source grid (pops this transform's record)."""
        transform = self.pop_transform(data)
        extra = transform["extra_info"]
        out = invert_template_alignment(
            data, extra["info"], extra["mode"], self.padding_value, self.meta_key, source_affine=extra["source_affine"]
        )
        if isinstance(out, MetaTensor):
            out.meta.pop(self.meta_key, None)
        return out


class AffineAlignd(MapTransform, InvertibleTransform):
    """Dictionary version of :class:`AffineAlign`: estimate on ``ref_key``, apply the same ``T`` to ``keys``.

    The keys must share the reference's physical space (e.g. a label map, or a follow-up already
    co-registered to the baseline); keys listed in ``independent_keys`` get their own estimate
    instead (e.g. a follow-up scan acquired at a different head position).

    Args:
        keys: keys to align.
        template, template_affine, template_mask, padding_value, resample, meta_key, channel and
            registration arguments: see :class:`AffineAlign`.
        ref_key: key used for estimation (default: the first of ``keys``).
        independent_keys: keys registered on their own.
        mode: interpolation per key (sequence or single value), e.g. ``("bilinear", "nearest")``.
        allow_missing_keys: don't raise for missing keys.
    """

    def __init__(
        self,
        keys: KeysCollection,
        template: Any,
        ref_key: Hashable | None = None,
        independent_keys: KeysCollection = (),
        mode: str | Sequence[str] = "bilinear",
        allow_missing_keys: bool = False,
        **kwargs: Any,
    ) -> None:
        super().__init__(keys, allow_missing_keys)
        self.ref_key = self.keys[0] if ref_key is None else ref_key
        self.independent_keys = set(ensure_tuple(independent_keys))
        self.mode = ensure_tuple_rep(mode, len(self.keys))
        self.aligner = AffineAlign(template, **kwargs)

    def __call__(self, data: Mapping[Hashable, Any]) -> dict[Hashable, Any]:
        d = dict(data)
        if self.ref_key not in d:
            if self.allow_missing_keys:
                return d
            raise ValueError(f"ref_key {self.ref_key!r} is missing from the data (keys: {sorted(map(str, d))}).")
        info = self.aligner.estimate(d[self.ref_key])
        for key, mode in self.key_iterator(d, self.mode):
            key_info = self.aligner.estimate(d[key]) if key in self.independent_keys and key != self.ref_key else info
            d[key] = self.aligner.apply(d[key], key_info, mode)
        return d

    def inverse(self, data: Mapping[Hashable, Any]) -> dict[Hashable, Any]:
        d = dict(data)
        if not self.aligner.resample:
            return d
        for key in self.key_iterator(d):
            d[key] = self.aligner.inverse(d[key])
        return d
