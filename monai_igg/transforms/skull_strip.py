"""Atlas-based skull stripping: the template's brain mask brought onto the subject image.

Where the image lives decides how the mask gets there:

* image already on/in template space (after :class:`~monai_igg.transforms.AffineAlign`, or
  preprocessed offline): the mask is resampled onto the image grid through world coordinates;
* image in its own (subject) space: the template -> subject transform ``T`` (stored in the
  metadata by ``AffineAlign(resample=False)``, passed explicitly, or estimated here by
  registering the template to the image) maps the mask onto the subject grid with ``T^-1``.
"""

from __future__ import annotations

import functools
from collections.abc import Hashable, Mapping
from typing import Any

import numpy as np
import SimpleITK as sitk
import torch
from monai.config import KeysCollection
from monai.data import MetaTensor
from monai.transforms import MapTransform, Transform
from monai.utils import convert_to_numpy

from ._sitk import get_affine, make_like, resample_channels
from .affine_registration import DEFAULT_ALIGN_META_KEY, load_reference, transform_from_info
from .alignment import AffineAlign

# MONAI's converter handles MetaTensor, tensors on any device, arrays and nested sequences
_to_numpy = functools.partial(convert_to_numpy, wrap_sequence=True)

__all__ = ["AtlasSkullStrip", "AtlasSkullStripd"]

_SPACES = ("auto", "template", "source")


class AtlasSkullStrip(Transform):
    """Mask a ``(C, *S)`` image with a template brain mask brought through the template alignment.

    Args:
        template_mask: brain mask of the template (path, MetaTensor or ``(1, *S)`` array).
        template: template image, needed only when the alignment must be estimated here.
        template_affine: RAS affine for plain-array template/mask (default identity).
        space: ``"template"`` (image is in template space: resample the mask through world
            coordinates), ``"source"`` (image is in subject space: map the mask with ``T^-1``) or
            ``"auto"``: the ``output_space`` recorded in ``meta[meta_key]`` when present; else
            ``"source"`` when ``template`` is given (``T`` is estimated), else ``"template"``.
        meta_key: metadata key of a stored alignment (see :func:`~monai_igg.transforms.alignment_info`).
        threshold: the linearly interpolated mask is binarised at this level.
        mask_mode: interpolation of the mask (``"bilinear"`` then threshold, or ``"nearest"``).
        fill_value: value given to voxels outside the brain.
        registration_kwargs: forwarded to :class:`~monai_igg.transforms.AffineAlign` when ``T``
            is estimated.
    """

    def __init__(
        self,
        template_mask: Any,
        template: Any = None,
        template_affine: Any = None,
        space: str = "auto",
        meta_key: str = DEFAULT_ALIGN_META_KEY,
        threshold: float = 0.5,
        mask_mode: str = "bilinear",
        fill_value: float = 0.0,
        registration_kwargs: Mapping | None = None,
    ) -> None:
        if space not in _SPACES:
            raise ValueError(f"space must be one of {_SPACES}, got {space!r}.")
        tpl_full = None
        if template is not None:
            _, _, tpl_full = load_reference(template, template_affine, "template")
        mask, self.mask_affine, _ = load_reference(
            template_mask, template_affine if template_affine is not None else tpl_full, "template_mask"
        )
        if mask.shape[0] != 1:
            raise ValueError(f"template_mask must have one channel, got shape {tuple(mask.shape)}.")
        self.mask = (mask > 0).astype(np.float32)
        self.spatial_dims = mask.ndim - 1
        self.aligner = (
            AffineAlign(template, template_affine, resample=False, meta_key=meta_key, **(registration_kwargs or {}))
            if template is not None
            else None
        )
        self.space = space
        self.meta_key = meta_key
        self.threshold = float(threshold)
        self.mask_mode = mask_mode
        self.fill_value = float(fill_value)

    def _resolve(self, img: Any, transform: Mapping | sitk.Transform | None) -> sitk.Transform | None:
        """The transform mapping image-grid physical points to template points (None = identity)."""
        info = img.meta.get(self.meta_key) if isinstance(img, MetaTensor) else None
        space = self.space
        if space == "auto":
            if transform is not None:
                space = "source"
            elif info is not None:
                space = str(info["output_space"])
            else:
                space = "source" if self.aligner is not None else "template"
        if space == "template":
            return None
        if transform is None:
            if info is not None:
                transform = info
            elif self.aligner is not None:
                transform = self.aligner.estimate(img)
            else:
                raise ValueError(
                    "space='source' needs the template -> image transform: pass `transform`, store it "
                    f"in meta[{self.meta_key!r}] (AffineAlign(resample=False)) or give `template` to estimate it."
                )
        tx = transform if isinstance(transform, sitk.Transform) else transform_from_info(transform)
        return tx.GetInverse()

    def compute_mask(self, img: Any, transform: Mapping | sitk.Transform | None = None) -> Any:
        """The brain mask on the grid of ``img``.

        Args:
            img: ``(C, *S)`` image (its affine locates it in the world).
            transform: optional template -> image transform (``sitk.Transform`` or alignment dict).

        Returns:
            ``(1, *S)`` float mask in {0, 1}, same type/affine as ``img``.

        Raises:
            ValueError: spatial rank differs from the template mask's, or no transform available.
        """
        arr = _to_numpy(img)
        if arr.ndim - 1 != self.spatial_dims:
            raise ValueError(
                f"img must have {self.spatial_dims} spatial dims like template_mask {tuple(self.mask.shape)}, "
                f"got shape {tuple(arr.shape)}."
            )
        tx = self._resolve(img, transform)
        m = resample_channels(
            self.mask, self.mask_affine, arr.shape[1:], get_affine(img, self.spatial_dims), tx, self.mask_mode, 0.0
        )
        m = (m >= self.threshold).astype(np.float32)
        return make_like(m, img, dtype=torch.float32) if isinstance(img, torch.Tensor) else m

    def apply_mask(self, img: Any, mask: Any) -> Any:
        """Set voxels of ``img`` ``(C, *S)`` outside ``mask`` ``(1, *S)`` to ``fill_value``."""
        arr = _to_numpy(img)
        m = _to_numpy(mask) > 0
        if m.shape[1:] != arr.shape[1:]:
            raise ValueError(f"mask spatial shape {m.shape[1:]} must match the image's {arr.shape[1:]}.")
        out = np.where(m, arr, np.asarray(self.fill_value, dtype=arr.dtype))
        return make_like(out, img)

    def __call__(self, img: Any, transform: Mapping | sitk.Transform | None = None) -> Any:  # type: ignore[override]
        """Args: img ``(C, *S)``; transform: optional template -> image transform.
        Returns: the skull-stripped image (same type, shape and metadata)."""
        return self.apply_mask(img, self.compute_mask(img, transform))


class AtlasSkullStripd(MapTransform):
    """Dictionary version of :class:`AtlasSkullStrip`.

    Args:
        keys: images to skull-strip.
        template_mask, template, template_affine, space, meta_key, threshold, mask_mode,
            fill_value, registration_kwargs: see :class:`AtlasSkullStrip`.
        mask_key: when set, the brain mask (of ``ref_key``, or of the first key) is stored there.
        ref_key: compute the mask once on this key and resample it (through world coordinates)
            onto every other key's grid -- for keys sharing one physical space. When None, every
            key gets its own mask.
        allow_missing_keys: don't raise for missing keys.
    """

    def __init__(
        self,
        keys: KeysCollection,
        template_mask: Any,
        template: Any = None,
        mask_key: Hashable | None = None,
        ref_key: Hashable | None = None,
        allow_missing_keys: bool = False,
        **kwargs: Any,
    ) -> None:
        super().__init__(keys, allow_missing_keys)
        self.stripper = AtlasSkullStrip(template_mask, template, **kwargs)
        self.mask_key = mask_key
        self.ref_key = ref_key

    def __call__(self, data: Mapping[Hashable, Any]) -> dict[Hashable, Any]:
        d = dict(data)
        ref_mask = None
        if self.ref_key is not None:
            if self.ref_key not in d:
                if self.allow_missing_keys:
                    return d
                raise ValueError(f"ref_key {self.ref_key!r} missing from the data (keys: {sorted(map(str, d))}).")
            ref_mask = self.stripper.compute_mask(d[self.ref_key])
        first_mask = ref_mask
        for key in self.key_iterator(d):
            img = d[key]
            if ref_mask is None:
                mask = self.stripper.compute_mask(img)
            elif key == self.ref_key:
                mask = ref_mask
            else:
                r = self.stripper.spatial_dims
                m = resample_channels(
                    _to_numpy(ref_mask), get_affine(ref_mask, r), _to_numpy(img).shape[1:], get_affine(img, r), None,
                    "nearest",
                )
                mask = make_like(m, img, dtype=torch.float32) if isinstance(img, torch.Tensor) else m
            if first_mask is None:
                first_mask = mask
            d[key] = self.stripper.apply_mask(img, mask)
        if self.mask_key is not None and first_mask is not None:
            d[self.mask_key] = first_mask
        return d
