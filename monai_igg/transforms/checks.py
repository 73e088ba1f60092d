"""Pipeline-level bad-input checks with errors that name the key, the file and the values found.

Inside a MONAI ``Compose`` every exception is re-raised by ``monai.transforms.apply_transform``
as ``RuntimeError("applying transform ...")`` *from* the original error, so the messages below
appear as the cause (``err.__cause__``) in the traceback.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Hashable, Mapping, Sequence
from typing import Any

import numpy as np
import torch
from monai.config import KeysCollection
from monai.data import MetaTensor
from monai.transforms import MapTransform, Transform
from monai.utils import ensure_tuple

from ._sitk import get_affine

__all__ = [
    "source_name",
    "EnsureFinite",
    "EnsureFinited",
    "CheckSameShape",
    "CheckSameShaped",
    "CheckFilesExistd",
]

logger = logging.getLogger(__name__)


def source_name(img: Any) -> str:
    """``meta["filename_or_obj"]`` of a MetaTensor, or ``"<in-memory>"``."""
    if isinstance(img, MetaTensor):
        name = img.meta.get("filename_or_obj")
        if isinstance(name, (list, tuple)) and name:
            name = name[0]
        if name is not None and str(name):
            return str(name)
    return "<in-memory>"


class EnsureFinite(Transform):
    """Reject (or explicitly repair) NaN / +-Inf voxels.

    Args:
        replace_with: None (default): raise ``ValueError`` naming the file and the number of
            non-finite voxels. A number: replace every NaN/Inf voxel by it (a warning with the
            count and file is logged) -- an explicit, opt-in repair.
        name: label of the image in messages (the dict version passes the key).
    """

    def __init__(self, replace_with: float | None = None, name: str = "image") -> None:
        if replace_with is not None and not np.isfinite(float(replace_with)):
            raise ValueError(f"replace_with must be a finite number or None, got {replace_with!r}.")
        self.replace_with = None if replace_with is None else float(replace_with)
        self.name = name

    def __call__(self, img: Any, name: str | None = None) -> Any:  # type: ignore[override]
        """Args: img: array/tensor of any shape. Returns: ``img`` (repaired copy when replacing).
        Raises: ValueError when non-finite voxels are found and ``replace_with`` is None."""
        label = name or self.name
        t = img if isinstance(img, torch.Tensor) else torch.as_tensor(np.asarray(img))
        if not (t.is_floating_point() or t.is_complex()):
            return img
        bad = ~torch.isfinite(t)
        count = int(bad.sum())
        if count == 0:
            return img
        n_nan = int(torch.isnan(t).sum())
        detail = (
            f"{label} from file {source_name(img)!r} has {count} non-finite voxel(s) "
            f"({n_nan} NaN, {count - n_nan} Inf) out of {t.numel()}, shape {tuple(t.shape)}"
        )
        if self.replace_with is None:
            raise ValueError(detail + "; fix the file or pass replace_with=<value> to replace them.")
        logger.warning("%s; replaced by %g (replace_with).", detail, self.replace_with)
        if isinstance(img, torch.Tensor):
            out = img.clone()
            out[bad.to(img.device)] = self.replace_with
            return out
        out = np.array(img, copy=True)
        out[bad.numpy()] = self.replace_with
        return out


class EnsureFinited(MapTransform):
    """Dictionary version of :class:`EnsureFinite`; messages name the key and the file.

    Args:
        keys: keys to check.
        replace_with: see :class:`EnsureFinite`.
        allow_missing_keys: don't raise for missing keys.
    """

    def __init__(self, keys: KeysCollection, replace_with: float | None = None, allow_missing_keys: bool = False):
        super().__init__(keys, allow_missing_keys)
        self.checker = EnsureFinite(replace_with)

    def __call__(self, data: Mapping[Hashable, Any]) -> dict[Hashable, Any]:
        d = dict(data)
        for key in self.key_iterator(d):
            d[key] = self.checker(d[key], name=f"key {key!r}")
        return d


def _spatial_shape(img: Any) -> tuple[int, ...]:
    return tuple(int(s) for s in img.shape[1:])


class CheckSameShape(Transform):
    """Check that two channel-first images share their spatial shape (and optionally their grid).

    Args:
        check_affine: also require the same affine (within ``atol``), i.e. the same physical grid.
        atol: tolerance on affine entries (mm).
    """

    def __init__(self, check_affine: bool = False, atol: float = 1e-3) -> None:
        self.check_affine = check_affine
        self.atol = float(atol)

    def __call__(  # type: ignore[override]
        self, img: Any, other: Any, names: Sequence[str] = ("image", "other")
    ) -> tuple[Any, Any]:
        """Args: img, other: ``(C, *S)``. Returns: ``(img, other)`` unchanged.
        Raises: ValueError naming both images, their spatial shapes and files."""
        a, b = _spatial_shape(img), _spatial_shape(other)
        na, nb = names
        if a != b:
            raise ValueError(
                f"spatial shapes disagree after preprocessing: {na} {a} (file {source_name(img)!r}) vs "
                f"{nb} {b} (file {source_name(other)!r})."
            )
        if self.check_affine and isinstance(img, MetaTensor) and isinstance(other, MetaTensor):
            r = len(a)
            fa, fb = get_affine(img, r), get_affine(other, r)
            if not np.allclose(fa, fb, atol=self.atol):
                raise ValueError(
                    f"grids disagree after preprocessing: {na} (file {source_name(img)!r}) affine\n{fa}\nvs "
                    f"{nb} (file {source_name(other)!r}) affine\n{fb}."
                )
        return img, other


class CheckSameShaped(MapTransform):
    """All ``keys`` must share the first key's spatial shape (e.g. source/target after preprocessing).

    Args:
        keys: keys to compare (the first is the reference).
        check_affine, atol: see :class:`CheckSameShape`.
        allow_missing_keys: don't raise for missing keys.
    """

    def __init__(
        self, keys: KeysCollection, check_affine: bool = False, atol: float = 1e-3, allow_missing_keys: bool = False
    ) -> None:
        super().__init__(keys, allow_missing_keys)
        self.checker = CheckSameShape(check_affine, atol)

    def __call__(self, data: Mapping[Hashable, Any]) -> dict[Hashable, Any]:
        d = dict(data)
        present = list(self.key_iterator(d))
        for key in present[1:]:
            self.checker(d[present[0]], d[key], names=(f"key {present[0]!r}", f"key {key!r}"))
        return d


class CheckFilesExistd(MapTransform):
    """Before loading: every path under ``keys`` must be an existing file.

    Args:
        keys: keys holding file paths (a list of paths is checked element-wise).
        entry_fields: datalist fields identifying the entry in messages (e.g. ``"subject"``).
        allow_missing_keys: don't raise for missing keys.

    Raises:
        FileNotFoundError: naming the key, the path and the datalist entry.
    """

    def __init__(
        self, keys: KeysCollection, entry_fields: Sequence[str] = ("subject",), allow_missing_keys: bool = False
    ) -> None:
        super().__init__(keys, allow_missing_keys)
        self.entry_fields = tuple(ensure_tuple(entry_fields))

    def __call__(self, data: Mapping[Hashable, Any]) -> dict[Hashable, Any]:
        d = dict(data)
        for key in self.key_iterator(d):
            for path in ensure_tuple(d[key]):
                if isinstance(path, (str, os.PathLike)) and not os.path.isfile(path):
                    entry = {f: d[f] for f in self.entry_fields if f in d}
                    raise FileNotFoundError(
                        f"key {key!r}: image file not found: {os.fspath(path)!r} (datalist entry {entry or dict(d)})."
                    )
        return d
