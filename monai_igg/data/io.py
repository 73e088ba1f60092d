"""Reading and writing NIfTI images and vector-field geodesics, with errors that name the file.

Images are read through MONAI's :class:`~monai.transforms.LoadImage` (so metadata and affines travel as
:class:`~monai.data.MetaTensor`) and checked: a missing file raises ``FileNotFoundError``, an unreadable
or corrupt file (e.g. a truncated gzip stream) raises :class:`DataLoadError`, and NaN / Inf voxels raise
:class:`DataLoadError` unless ``nan_policy="replace"`` is chosen explicitly.

Scalar images are written through MONAI's :class:`~monai.data.NibabelWriter` (the writer behind
:class:`~monai.transforms.SaveImage`). Vector fields and geodesics are stored as NIfTI "vector" images
(intent code 1007): the spatial axes
first (a 2D field gets a singleton third axis, as the NIfTI standard requires), then time on axis 4
and the vector components on axis 5. In memory they are channel-first, as everywhere in monai-igg:
a field is ``(D, *S)`` and a geodesic ``(T+1, D, *S)``. They are written with nibabel directly: MONAI's
writers treat every array as spatial (+ channel), and a ``(X, Y, 1, T, D)`` array written through
``NibabelWriter`` comes back as ``(X, Y)``, losing the time and component axes.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import nibabel as nib
import numpy as np
import torch
from monai.config import PathLike
from monai.data import MetaTensor, NibabelWriter

__all__ = [
    "DataLoadError",
    "NAN_POLICIES",
    "describe_entry",
    "load_image",
    "save_image",
    "save_field",
    "load_field",
]

NAN_POLICIES = ("error", "replace")
_NIFTI_VECTOR_INTENT = 1007


class DataLoadError(ValueError):
    """An image or field could not be loaded; the message names the file and the datalist entry."""


def describe_entry(index: int | None = None, subject: Any = None, key: str | None = None) -> str:
    """Human-readable location of a datalist entry, e.g. ``"entry 3 (subject 'OAS30001', key 'target')"``."""
    parts = []
    if index is not None:
        parts.append(f"entry {index}")
    extra = []
    if subject is not None:
        extra.append(f"subject {subject!r}")
    if key is not None:
        extra.append(f"key {key!r}")
    if extra:
        parts.append("(" + ", ".join(extra) + ")")
    return " ".join(parts) if parts else "datalist entry"


def _where(where: str | None) -> str:
    return f" [{where}]" if where else ""


def _check_finite(x: torch.Tensor, path: PathLike, where: str | None, nan_policy: str, nan_value: float):
    if nan_policy not in NAN_POLICIES:
        raise ValueError(f"`nan_policy` must be one of {NAN_POLICIES}, got {nan_policy!r}.")
    if not x.is_floating_point():
        return x
    bad = ~torch.isfinite(x)
    if bool(bad.any()):
        n_nan = int(torch.isnan(x).sum())
        n_inf = int(bad.sum()) - n_nan
        if nan_policy == "error":
            raise DataLoadError(
                f"'{path}'{_where(where)} contains {n_nan} NaN and {n_inf} Inf voxels; fix the file or pass "
                f"nan_policy='replace' (non-finite voxels are then set to nan_value={nan_value})."
            )
        # the replacement is a documented option, never silent: it only happens on request
        x = torch.where(bad, torch.as_tensor(nan_value, dtype=x.dtype), x)
    return x


def load_image(
    path: PathLike,
    where: str | None = None,
    nan_policy: str = "error",
    nan_value: float = 0.0,
    dtype: torch.dtype = torch.float32,
    ensure_channel_first: bool = True,
) -> MetaTensor:
    """Load an image with MONAI's ``LoadImage`` and check that it is readable and finite.

    Args:
        path: image file (any format MONAI reads: NIfTI, PNG, ...).
        where: description of the datalist entry, added to every error message.
        nan_policy: ``"error"`` (default) raises on NaN / Inf voxels, ``"replace"`` sets them to ``nan_value``.
        nan_value: replacement value for ``nan_policy="replace"``.
        dtype: floating dtype of the result.
        ensure_channel_first: add a leading channel axis, giving ``(C, *S)``.

    Returns:
        ``MetaTensor`` of shape ``(C, *S)`` (``ensure_channel_first=True``) with its affine.

    Raises:
        FileNotFoundError: ``path`` does not exist.
        DataLoadError: the file cannot be decoded (corrupt, truncated, not an image), holds complex voxels,
            or holds NaN / Inf voxels with ``nan_policy="error"``.
        ValueError: unknown ``nan_policy``.
        TypeError: a complex ``dtype``.
    """
    from monai.transforms import LoadImage

    if nan_policy not in NAN_POLICIES:
        raise ValueError(f"`nan_policy` must be one of {NAN_POLICIES}, got {nan_policy!r}.")
    if isinstance(dtype, torch.dtype) and dtype.is_complex:  # a complex result would skip the finite check
        raise TypeError(f"`dtype` must be a real floating torch dtype, got {dtype!r}.")
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"image file '{path}' does not exist{_where(where)}.")
    loader = LoadImage(image_only=True, ensure_channel_first=ensure_channel_first, dtype=None)
    try:
        img = loader(str(path))
        # nibabel reads lazily; touching the values makes a truncated stream fail here, not later
        x = torch.as_tensor(img)
    except Exception as e:  # noqa: BLE001 - any decoder error becomes one clear message
        raise DataLoadError(f"cannot read image '{path}'{_where(where)}: {type(e).__name__}: {e}") from e
    if x.is_complex():  # the cast to a real dtype would keep the real part only (with a mere warning)
        raise DataLoadError(
            f"image '{path}'{_where(where)} holds complex voxels ({x.dtype}); store its magnitude or real part."
        )
    x = x.to(dtype)
    x = _check_finite(x.as_tensor() if isinstance(x, MetaTensor) else x, path, where, nan_policy, nan_value)
    if isinstance(img, MetaTensor):
        out = MetaTensor(x, meta=dict(img.meta))  # the meta dict carries the affine
    else:
        out = MetaTensor(x)
    out.meta["filename_or_obj"] = str(path)
    return out


def _refuse_complex(x: np.ndarray, name: str) -> None:
    # NIfTI written and read here is real: a cast would drop the imaginary part, silently or with a mere warning
    if np.iscomplexobj(x):
        raise TypeError(f"`{name}` must be real, got complex dtype {x.dtype}; pass its magnitude or real part.")


def save_image(
    image: torch.Tensor | np.ndarray,
    path: PathLike,
    affine: torch.Tensor | np.ndarray | None = None,
    dtype: Any = np.float32,
    *,
    channel_first: bool = True,
) -> Path:
    """Write a channel-first image ``(C, *S)`` (C == 1) or a plain ``(*S)`` array as NIfTI.

    A 3-D array is ambiguous (a 2D image with channels, or a 3D volume); it is read channel-first, the MONAI
    and monai-igg layout, unless ``channel_first=False``: ``(4, 8, 8)`` is 4 channels of 8 x 8 and raises, it
    is never written as a 4 x 8 x 8 volume by guess.

    Args:
        image: ``(1, *S)`` (``channel_first=True``) or ``(*S)``, S with 2 or 3 entries; a 2-D array is always
            ``(H, W)``. A ``MetaTensor``'s affine is used when ``affine`` is None.
        path: output file (``.nii`` or ``.nii.gz``); parent folders are created.
        affine: 4x4 voxel-to-world matrix (identity if None and ``image`` carries none).
        dtype: on-disk dtype.
        channel_first: whether the leading axis of a 3-D or 4-D ``image`` is its channel axis (``C`` must be
            1); ``False`` for a plain ``(*S)`` array, e.g. a volume ``(X, Y, Z)``.

    Returns:
        the path written.

    Raises:
        ValueError: wrong shape or more than one channel.
        TypeError: a complex ``image``.
    """
    if affine is None and isinstance(image, MetaTensor):
        affine = image.affine
    arr = image.detach().cpu().numpy() if isinstance(image, torch.Tensor) else np.asarray(image)
    _refuse_complex(arr, "image")
    if channel_first and arr.ndim in (3, 4):
        if arr.shape[0] != 1:
            raise ValueError(
                f"`image` must have one channel, got shape {arr.shape}: a channel-first (C, *S) image with "
                f"C = {arr.shape[0]}; write one channel at a time, or pass channel_first=False for a plain "
                f"{arr.ndim}-D (*S) array."
            )
        arr = arr[0]
    if arr.ndim not in (2, 3):
        layout = "(1, *S) or (H, W)" if channel_first else "(*S)"
        raise ValueError(f"`image` must be {layout} with 2 or 3 spatial dims, got shape {arr.shape}.")
    aff = np.eye(4) if affine is None else np.asarray(torch.as_tensor(affine, dtype=torch.float64))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    writer = NibabelWriter(output_dtype=dtype)
    writer.set_data_array(np.ascontiguousarray(arr), channel_dim=None)
    writer.set_metadata({"affine": aff, "original_affine": aff}, resample=False)
    writer.write(str(path), verbose=False)
    return path


def save_field(
    field: torch.Tensor | np.ndarray,
    path: PathLike,
    affine: torch.Tensor | np.ndarray | None = None,
    geodesic: bool | None = None,
) -> Path:
    """Write a vector field ``(D, *S)`` or a geodesic ``(T+1, D, *S)`` as a NIfTI vector image (float32).

    Args:
        field: ``(D, *S)`` or ``(T+1, D, *S)``, D == len(S) in {2, 3}, components in voxels along the
            array axes.
        path: output file; parent folders are created.
        affine: 4x4 voxel-to-world matrix of the spatial grid.
        geodesic: whether ``field`` has a leading time axis; None infers it (a 4-D array is a 2D geodesic
            when its second axis has 2 components, otherwise a 3D field).

    Returns:
        the path written.

    Raises:
        ValueError: if ``field`` is not one of the two layouts.
        TypeError: a complex ``field``.
    """
    arr = field.detach().cpu().numpy() if isinstance(field, torch.Tensor) else np.asarray(field)
    _refuse_complex(arr, "field")
    if geodesic is None:
        geodesic = arr.ndim == 5 or (arr.ndim == 4 and arr.shape[1] == 2)
    if not geodesic:
        arr = arr[None]  # one time point
    if arr.ndim not in (4, 5) or arr.shape[1] != arr.ndim - 2:
        shape = tuple(field.shape)
        raise ValueError(f"`field` must be (D, *S) or (T+1, D, *S) with D == len(S) in {{2, 3}}, got {shape}.")
    spatial_dims = arr.ndim - 2
    # (T, D, *S) -> (*S, [1,] T, D): NIfTI puts time on axis 4 and vector components on axis 5
    data = np.moveaxis(arr, (0, 1), (-2, -1))
    if spatial_dims == 2:
        data = data[:, :, None]
    aff = np.eye(4) if affine is None else np.asarray(torch.as_tensor(affine, dtype=torch.float64))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    img = nib.Nifti1Image(np.ascontiguousarray(data.astype(np.float32)), aff)
    img.header.set_intent(_NIFTI_VECTOR_INTENT, name="monai_igg field")
    img.header.set_sform(aff, code=2)
    img.header.set_qform(aff, code=2)
    # remember whether the field was 2D: the singleton z axis is a storage detail
    img.header["descrip"] = f"monai_igg field sdims={spatial_dims}".encode()
    nib.save(img, str(path))
    return path


def load_field(
    path: PathLike, where: str | None = None, squeeze_time: bool = False, dtype: torch.dtype = torch.float32
) -> torch.Tensor:
    """Read a field written by :func:`save_field`.

    Args:
        path: NIfTI vector image.
        where: description of the datalist entry for error messages.
        squeeze_time: return ``(D, *S)`` when the file holds a single time point.
        dtype: floating dtype of the result.

    Returns:
        ``(T+1, D, *S)`` (or ``(D, *S)`` with ``squeeze_time`` and one time point).

    Raises:
        FileNotFoundError: missing file.
        DataLoadError: unreadable file, wrong layout, complex or non-finite values.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"field file '{path}' does not exist{_where(where)}.")
    try:
        img = nib.load(str(path))
        if np.issubdtype(img.get_data_dtype(), np.complexfloating):
            # checked before the read: the float32 cast keeps the real part only (with a mere warning)
            raise DataLoadError(
                f"field '{path}'{_where(where)} holds complex values ({img.get_data_dtype()}); fields are real."
            )
        data = np.asarray(img.dataobj, dtype=np.float32)
        descrip = bytes(img.header["descrip"]).split(b"\x00")[0].decode(errors="replace")
    except DataLoadError:
        raise
    except Exception as e:  # noqa: BLE001
        raise DataLoadError(f"cannot read field '{path}'{_where(where)}: {type(e).__name__}: {e}") from e
    if data.ndim != 5:
        raise DataLoadError(
            f"field '{path}'{_where(where)} must be a 5-D NIfTI vector image (*S, T, D), got shape {data.shape}."
        )
    spatial_dims = 2 if "sdims=2" in descrip else 3
    if spatial_dims == 2:
        data = data[:, :, 0]
    out = torch.from_numpy(np.ascontiguousarray(np.moveaxis(data, (-2, -1), (0, 1)))).to(dtype)
    if out.shape[1] != spatial_dims:
        raise DataLoadError(f"field '{path}'{_where(where)} has {out.shape[1]} components for {spatial_dims}D.")
    out = _check_finite(out, path, where, "error", 0.0)
    if squeeze_time and out.shape[0] == 1:
        out = out[0]
    return out
