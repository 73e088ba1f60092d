"""Extract one 2D slice of a 3D volume, keeping a correct affine.

The output keeps MONAI's ``(C, H, W)`` layout with a 4x4 affine that places the slice exactly in
the 3D world: its first two columns are the volume's columns of the two kept axes, the third the
sliced axis' column, and the translation the world position of the slice's first voxel. Hence
``affine @ (i, j, 0, 1)`` is the world position of output voxel ``(i, j)`` and
``monai.data.utils.to_affine_nd(2, affine)`` is the in-plane 2D affine (exact for a slice
normal to a world axis, e.g. an axial slice of an RAS volume).
"""

from __future__ import annotations

import functools
from collections.abc import Hashable, Mapping
from typing import Any

import numpy as np
from monai.config import KeysCollection
from monai.data import MetaTensor
from monai.transforms import MapTransform, Transform
from monai.utils import convert_to_numpy

from ._sitk import make_like

# MONAI's converter handles MetaTensor, tensors on any device, arrays and nested sequences
_to_numpy = functools.partial(convert_to_numpy, wrap_sequence=True)

__all__ = ["SLICE_META_KEY", "ExtractSlice", "ExtractSliced", "slice_affine"]

#: metadata key recording ``{"axis": a, "index": k}`` of an extracted slice.
SLICE_META_KEY = "igg_slice"


def slice_affine(affine: Any, axis: int, index: int) -> np.ndarray:
    """4x4 affine of the slice ``index`` along array ``axis`` (0, 1, 2) of a volume with ``affine`` (4x4)."""
    aff = np.asarray(_to_numpy(affine), dtype=np.float64)
    if aff.shape != (4, 4):
        raise ValueError(f"affine must be 4x4 for a 3D volume, got shape {aff.shape}.")
    kept = [a for a in range(3) if a != axis]
    out = np.eye(4)
    out[:3, 0] = aff[:3, kept[0]]
    out[:3, 1] = aff[:3, kept[1]]
    out[:3, 2] = aff[:3, axis]
    out[:3, 3] = aff[:3, 3] + index * aff[:3, axis]
    return out


class ExtractSlice(Transform):
    """Extract a 2D slice ``(C, *S2)`` from a channel-first volume ``(C, H, W, D)``.

    Args:
        axis: spatial axis (0, 1 or 2; negative counts from the end) normal to the slice. After
            ``Orientation("RAS")`` axis 2 gives axial, 1 coronal and 0 sagittal slices.
        index: slice index (int, negative allowed), ``"center"`` (the centre of mass of ``mask``
            when one is given, else the middle of the axis) or ``"mass"`` (centre of mass of the
            image intensities, absolute values, summed over channels).

    The output records ``meta["igg_slice"] = {"axis": axis, "index": k}``.
    """

    def __init__(self, axis: int = 2, index: int | str = "center") -> None:
        if not isinstance(index, (int, np.integer)) and index not in ("center", "mass"):
            raise ValueError(f"index must be an int, 'center' or 'mass', got {index!r}.")
        if not -3 <= int(axis) <= 2:
            raise ValueError(f"axis must be a spatial axis of a 3D volume (-3..2), got {axis}.")
        self.axis = int(axis) % 3
        self.index = index

    def resolve_index(self, img: Any, mask: Any = None) -> int:
        """The slice index for ``img`` ``(C, H, W, D)`` (``mask`` ``(1, H, W, D)`` for ``"center"``).

        Raises:
            ValueError: not a 3D channel-first volume, index out of range, or an empty mask/image.
        """
        arr = _to_numpy(img)
        if arr.ndim != 4:
            raise ValueError(f"img must be a channel-first 3D volume (C, H, W, D), got shape {tuple(arr.shape)}.")
        n = arr.shape[1 + self.axis]
        if isinstance(self.index, (int, np.integer)):
            k = int(self.index) + (n if self.index < 0 else 0)
            if not 0 <= k < n:
                raise ValueError(f"slice index {self.index} out of range for axis {self.axis} of size {n}.")
            return k
        if self.index == "center" and mask is None:
            return n // 2
        weights = np.abs(arr).sum(0) if self.index == "mass" else (_to_numpy(mask) > 0).reshape(arr.shape[1:])
        other = tuple(a for a in range(3) if a != self.axis)
        profile = weights.sum(axis=other).astype(np.float64)
        if profile.sum() <= 0:
            raise ValueError(f"cannot take the centre of mass for index={self.index!r}: the weights are all zero.")
        return int(np.clip(np.round((profile * np.arange(n)).sum() / profile.sum()), 0, n - 1))

    def extract(self, img: Any, index: int) -> Any:
        """Slice ``img`` ``(C, H, W, D)`` at ``index``; returns ``(C, *S2)`` with a 4x4 slice affine."""
        arr = _to_numpy(img)
        if arr.ndim != 4:
            raise ValueError(f"img must be a channel-first 3D volume (C, H, W, D), got shape {tuple(arr.shape)}.")
        n = arr.shape[1 + self.axis]
        if not 0 <= index < n:
            raise ValueError(f"slice index {index} out of range for axis {self.axis} of size {n}.")
        out = np.take(arr, index, axis=1 + self.axis)
        if isinstance(img, MetaTensor):
            aff = slice_affine(img.peek_pending_affine(), self.axis, index)
            return make_like(out, img, affine=aff, extra_meta={SLICE_META_KEY: {"axis": self.axis, "index": index}})
        return make_like(out, img)

    def __call__(self, img: Any, mask: Any = None) -> Any:  # type: ignore[override]
        """Args: img ``(C, H, W, D)``; mask ``(1, H, W, D)`` for ``index="center"``. Returns: ``(C, *S2)``."""
        return self.extract(img, self.resolve_index(img, mask))


class ExtractSliced(MapTransform):
    """Dictionary version of :class:`ExtractSlice`; the SAME index is used for every key.

    Args:
        keys: keys to slice.
        axis, index: see :class:`ExtractSlice`.
        mask_key: mask defining the centre of mass for ``index="center"`` (e.g. the brain mask
            written by :class:`~monai_igg.transforms.AtlasSkullStripd`; list it in ``keys`` too to
            slice it); ignored when missing from the data.
        ref_key: key whose shape/intensities define the index (default: the first key).
        allow_missing_keys: don't raise for missing keys.
    """

    def __init__(
        self,
        keys: KeysCollection,
        axis: int = 2,
        index: int | str = "center",
        mask_key: Hashable | None = None,
        ref_key: Hashable | None = None,
        allow_missing_keys: bool = False,
    ) -> None:
        super().__init__(keys, allow_missing_keys)
        self.slicer = ExtractSlice(axis, index)
        self.mask_key = mask_key
        self.ref_key = ref_key

    def __call__(self, data: Mapping[Hashable, Any]) -> dict[Hashable, Any]:
        d = dict(data)
        present = list(self.key_iterator(d))
        if not present:
            return d
        ref = self.ref_key if self.ref_key is not None else present[0]
        if ref not in d:
            raise ValueError(f"ref_key {ref!r} missing from the data (keys: {sorted(map(str, d))}).")
        mask = d.get(self.mask_key) if self.mask_key is not None else None
        index = self.slicer.resolve_index(d[ref], mask)
        ref_shape = tuple(_to_numpy(d[ref]).shape[1:])
        for key in present:
            shape = tuple(_to_numpy(d[key]).shape[1:])
            if shape != ref_shape:
                raise ValueError(
                    f"key {key!r} has spatial shape {shape} but ref key {ref!r} has {ref_shape}: "
                    "slices at one index would not correspond."
                )
            d[key] = self.slicer.extract(d[key], index)
        return d
