"""The embedded MNI ICBM152 2009a template (T1, brain mask, lateral ventricles, GM / WM / CSF maps).

The files in ``monai_igg/data/assets`` were derived once from the template shipped in the nilearn
wheel by ``tools/make_assets.py`` (provenance, parameters and checksums in ``assets/provenance.json``
and ``assets/README.md``); the MNI copyright notice in ``assets/LICENSE_MNI.txt`` travels with them.

- 3D: a 208 mm cube at 2 mm (104^3 voxels) centred on the brain, MNI RAS world coordinates.
- 2D: the axial 1 mm slice through the frontal horns and bodies of the lateral ventricles
  (z = +21 mm), a 192 mm square (192^2 pixels).

:func:`load_template` resizes these to any requested size (e.g. 64^2, 128^2, 32^3, 64^3) with
area averaging when shrinking (anti-aliased, exact partial-volume fractions) and (bi/tri)linear
interpolation when enlarging; the affine of every returned :class:`~monai.data.MetaTensor` is updated
to the new voxel grid. A ``field_of_view_mm`` box cuts a part of the shipped grid first, centred on the lateral
ventricles (inside the shipped grid) or on the brain (:func:`brain_box`: it may extend beyond the shipped grid,
padded with background zeros, for whole-brain grids such as 96 x 128 x 96 at 2 mm).
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch
from monai.data import MetaTensor

__all__ = [
    "ASSETS_DIR",
    "BOX_CENTRES",
    "TEMPLATE_KEYS",
    "brain_box",
    "load_template",
    "resize_to",
    "template_file",
    "template_license",
    "ventricle_box",
]

ASSETS_DIR = Path(__file__).resolve().parent / "assets"
TEMPLATE_KEYS = ("image", "mask", "ventricles", "gm", "wm", "csf")
#: what a ``field_of_view_mm`` box of :func:`load_template` is centred on
BOX_CENTRES = ("ventricles", "brain")
_FILE_KEYS = {"image": "t1", "mask": "mask", "ventricles": "ventricles", "gm": "gm", "wm": "wm", "csf": "csf"}


def template_file(key: str, spatial_dims: int) -> Path:
    """Path of one shipped template file.

    Args:
        key: one of :data:`TEMPLATE_KEYS`.
        spatial_dims: 2 (axial slice) or 3 (volume).

    Raises:
        ValueError: unknown ``key`` or ``spatial_dims``.
        FileNotFoundError: the package was installed without its data files.
    """
    if key not in _FILE_KEYS:
        raise ValueError(f"`key` must be one of {TEMPLATE_KEYS}, got {key!r}.")
    if spatial_dims not in (2, 3):
        raise ValueError(f"`spatial_dims` must be 2 or 3, got {spatial_dims!r}.")
    name = f"mni_{_FILE_KEYS[key]}_2d_axial_1mm.nii.gz" if spatial_dims == 2 else f"mni_{_FILE_KEYS[key]}_3d_2mm.nii.gz"
    path = ASSETS_DIR / name
    if not path.is_file():
        raise FileNotFoundError(f"template asset '{path}' is missing; reinstall monai-igg with its package data.")
    return path


def template_license() -> str:
    """The MNI copyright notice that must accompany the template and anything derived from it."""
    return (ASSETS_DIR / "LICENSE_MNI.txt").read_text()


@functools.lru_cache(maxsize=16)
def _read(key: str, spatial_dims: int):
    from monai.transforms import LoadImage

    img = LoadImage(image_only=True, dtype=None)(str(template_file(key, spatial_dims)))
    data = np.asarray(img.numpy(), dtype=np.float32)  # the NIfTI scl_slope maps uint8 to [0, 1]
    data.setflags(write=False)
    return data, np.asarray(img.affine.numpy(), dtype=np.float64)


def _normalise_size(size, spatial_dims: int, native: Sequence[int]) -> tuple:
    if size is None:
        return tuple(int(s) for s in native)
    if isinstance(size, (int, np.integer)) and not isinstance(size, bool):
        size = (int(size),) * spatial_dims
    size = tuple(size)
    if len(size) != spatial_dims or not all(isinstance(s, (int, np.integer)) and s >= 4 for s in size):
        raise ValueError(f"`size` must be an int or {spatial_dims} ints >= 4, got {size!r}.")
    return tuple(int(s) for s in size)


def resize_to(image: MetaTensor, spatial_size: Sequence[int], binary: bool = False) -> MetaTensor:
    """Resize a channel-first ``MetaTensor`` ``(C, *S)`` to ``spatial_size``, updating its affine.

    Shrinking uses area averaging (anti-aliased; for a mask it gives the covered fraction, thresholded at
    0.5 when ``binary``); enlarging uses (bi/tri)linear interpolation.

    Args:
        image: ``(C, *S)`` MetaTensor.
        spatial_size: target ``S'``, same length as ``S``.
        binary: threshold the result at 0.5 (for masks).

    Returns:
        ``(C, *S')`` MetaTensor (same dtype) with the affine of the new grid.
    """
    from monai.transforms import Resize

    spatial_size = tuple(int(s) for s in spatial_size)
    if tuple(image.shape[1:]) == spatial_size:
        out = image.clone()
    else:
        shrink = all(n <= o for n, o in zip(spatial_size, image.shape[1:]))
        mode = "area" if shrink else ("bilinear" if len(spatial_size) == 2 else "trilinear")
        out = Resize(spatial_size, mode=mode, **({} if shrink else {"align_corners": False}))(image)
    if binary:
        out = (out > 0.5).to(image.dtype)
    return out


def _field_of_view(field_of_view_mm, spatial_dims: int) -> tuple:
    """``field_of_view_mm`` as ``spatial_dims`` floats > 0 (mm)."""
    fov = (field_of_view_mm,) * spatial_dims if np.isscalar(field_of_view_mm) else tuple(field_of_view_mm)
    try:
        fov = tuple(float(f) for f in fov)
    except (TypeError, ValueError):
        fov = ()
    if len(fov) != spatial_dims or not all(np.isfinite(f) and f > 0 for f in fov):
        raise ValueError(
            f"`field_of_view_mm` must be a number > 0 or {spatial_dims} numbers > 0, got {field_of_view_mm!r}."
        )
    return fov


def ventricle_box(field_of_view_mm, spatial_dims: int) -> tuple:
    """``SpatialCrop`` of a ``field_of_view_mm`` box of the shipped grid centred on the ventricles' centroid, and
    the box's extent as ``spatial_dims`` floats (mm).

    Args:
        field_of_view_mm: the box's extent (mm), one value or ``spatial_dims`` values; it is rounded to whole
            voxels of the shipped grid.
        spatial_dims: 2 (axial slice) or 3 (volume).

    Returns:
        ``(crop, fov)``: a ``SpatialCrop`` for ``(C, *S)`` MetaTensors of the shipped grid (it moves the affine's
        origin with the box) and the requested extent as ``spatial_dims`` floats.

    Raises:
        ValueError: ``field_of_view_mm`` not one or ``spatial_dims`` numbers > 0, or a box that leaves the grid.
    """
    from monai.transforms import SpatialCrop

    fov = _field_of_view(field_of_view_mm, spatial_dims)
    vent, affine = _read("ventricles", spatial_dims)
    voxel_mm = np.linalg.norm(affine[:spatial_dims, :spatial_dims], axis=0)
    counts = [int(round(f / v)) for f, v in zip(fov, voxel_mm)]
    weights = vent / vent.sum()
    centre = [float((weights * np.arange(n).reshape([-1 if a == d else 1 for a in range(spatial_dims)])).sum())
              for d, n in enumerate(vent.shape)]
    start = [int(round(c - n / 2)) for c, n in zip(centre, counts)]
    if any(s < 0 or s + n > full for s, n, full in zip(start, counts, vent.shape)):
        extent = [round(float(full * v), 1) for full, v in zip(vent.shape, voxel_mm)]
        spacing = [round(float(v), 3) for v in voxel_mm]
        raise ValueError(
            f"`field_of_view_mm` {field_of_view_mm!r} leaves the template ({extent} mm at {spacing} mm "
            f"voxels) around the ventricles' centre; use a smaller box."
        )
    return SpatialCrop(roi_start=start, roi_end=[s + n for s, n in zip(start, counts)]), fov


def brain_box(field_of_view_mm, spatial_dims: int) -> tuple:
    """A ``field_of_view_mm`` box centred on the brain, zero-padded where it extends beyond the shipped grid.

    The box is centred on the centre of the brain mask's bounding box (to the nearest voxel of the shipped
    grid: 2 mm in 3D, 1 mm in 2D) and may be larger than the shipped grid (the 3D cube is 208 mm, the brain
    144 x 180 x 154 mm): the voxels beyond it are zero in every map (background; brain mask 0), which is
    what the shipped grid holds on its faces. The transform is MONAI's ``BorderPad`` (constant 0) then
    ``SpatialCrop``; both move the affine's origin, so a world point keeps its intensity.

    Args:
        field_of_view_mm: the box's extent (mm), one value or ``spatial_dims`` values; it is rounded to whole
            voxels of the shipped grid.
        spatial_dims: 2 (axial slice) or 3 (volume).

    Returns:
        ``(transform, fov, margins_mm)``: a callable for ``(C, *S)`` MetaTensors of the shipped grid that returns
        the box ``(C, *round(fov / voxel))`` with its affine; the requested extent as ``spatial_dims`` floats;
        and per axis the ``(low, high)`` margins (mm): the background voxels between the box's faces and the
        brain mask's bounding box times the voxel size, negative where the box cuts the brain.

    Raises:
        ValueError: ``field_of_view_mm`` not one or ``spatial_dims`` numbers > 0.
    """
    from monai.transforms import BorderPad, Compose, SpatialCrop

    fov = _field_of_view(field_of_view_mm, spatial_dims)
    mask, affine = _read("mask", spatial_dims)
    voxel_mm = np.linalg.norm(affine[:spatial_dims, :spatial_dims], axis=0)
    counts = [int(round(f / v)) for f, v in zip(fov, voxel_mm)]
    inside = np.nonzero(mask > 0.5)
    lo = [int(i.min()) for i in inside]
    hi = [int(i.max()) for i in inside]
    # voxel centres start ... start + n - 1 around the bounding box's centre (lo + hi) / 2, halves rounded up
    start = [int(np.floor((a + b) / 2 - (n - 1) / 2 + 0.5)) for a, b, n in zip(lo, hi, counts)]
    before = [max(0, -s) for s in start]
    after = [max(0, s + n - full) for s, n, full in zip(start, counts, mask.shape)]
    border = [p for b, a in zip(before, after) for p in (b, a)]
    crop_start = [s + b for s, b in zip(start, before)]
    transform = Compose([
        BorderPad(spatial_border=border, mode="constant", value=0),
        SpatialCrop(roi_start=crop_start, roi_end=[s + n for s, n in zip(crop_start, counts)]),
    ])
    margins = tuple((float((a - s) * v), float((s + n - 1 - b) * v))
                    for a, b, s, n, v in zip(lo, hi, start, counts, voxel_mm))
    return transform, fov, margins


def load_template(
    spatial_dims: int = 2,
    size: int | Sequence[int] | None = None,
    keys: Sequence[str] = ("image", "mask", "ventricles", "gm"),
    dtype: torch.dtype = torch.float32,
    device: str | torch.device | None = None,
    field_of_view_mm: float | Sequence[float] | None = None,
    box_centre: str = "ventricles",
) -> dict[str, MetaTensor]:
    """Load the embedded MNI template and its maps, optionally cropped, resized to ``size``.

    Args:
        spatial_dims: 2 for the axial slice through the lateral ventricles, 3 for the volume.
        size: output spatial size, an int (isotropic) or ``spatial_dims`` ints; None keeps the shipped
            grid (192^2 at 1 mm, 104^3 at 2 mm). Typical: 64 or 128 in 2D, 32 or 64 in 3D.
        keys: which maps to return, from :data:`TEMPLATE_KEYS`: ``"image"`` (T1 in [0, 1]), ``"mask"``
            (binary brain mask), ``"ventricles"`` (lateral-ventricle CSF probability), ``"gm"``, ``"wm"``,
            ``"csf"`` (tissue probabilities).
        dtype: floating dtype.
        device: torch device.
        field_of_view_mm: extent (mm, one value or ``spatial_dims`` values) of a box centred on the lateral
            ventricles, cut from the shipped grid before resizing; None keeps the whole grid. A small grid of
            the whole head makes voxels too coarse to see the ventricles: at 32^3 the full 208 mm cube has
            6.5 mm voxels, where the ventricles cover about 27 voxels at a contrast of 0.44 against 0.61 for
            the brain, and their expansion moves no voxel by more than about half its width. A 104 mm box at
            32^3 gives 3.25 mm voxels, the resolution of the 64^2 axial slice.
        box_centre: what the ``field_of_view_mm`` box is centred on, one of :data:`BOX_CENTRES`:
            ``"ventricles"`` (their centroid; the box must lie inside the shipped grid) or ``"brain"`` (the
            centre of the brain mask's bounding box; the box may extend beyond the shipped grid, which is then
            padded with zeros, see :func:`brain_box`). A whole-brain grid at 2 mm is e.g. ``size=(96, 128, 96)``
            with ``field_of_view_mm=(192, 256, 192)`` and ``box_centre="brain"``.

    Returns:
        dict key -> ``MetaTensor`` of shape ``(1, *size)`` whose ``affine`` maps voxels to MNI mm.

    Raises:
        ValueError: bad ``spatial_dims``, ``size``, ``keys`` or ``field_of_view_mm`` (not positive, or a
            ventricle-centred box that leaves the shipped grid), an unknown ``box_centre``, or ``box_centre``
            ``"brain"`` without ``field_of_view_mm``.
    """
    if spatial_dims not in (2, 3):
        raise ValueError(f"`spatial_dims` must be 2 or 3, got {spatial_dims!r}.")
    keys = tuple(keys)
    bad = [k for k in keys if k not in TEMPLATE_KEYS]
    if bad or not keys:
        raise ValueError(f"`keys` must be a non-empty subset of {TEMPLATE_KEYS}, got {keys!r}.")
    if box_centre not in BOX_CENTRES:
        raise ValueError(f"`box_centre` must be one of {BOX_CENTRES}, got {box_centre!r}.")
    if box_centre != "ventricles" and field_of_view_mm is None:
        raise ValueError(f"`box_centre` {box_centre!r} needs `field_of_view_mm` (the extent of the box).")
    crop = None
    if field_of_view_mm is not None:
        crop = (brain_box if box_centre == "brain" else ventricle_box)(field_of_view_mm, spatial_dims)[0]
    out = {}
    for key in keys:
        data, affine = _read(key, spatial_dims)
        img = MetaTensor(torch.from_numpy(data.copy())[None].to(dtype), affine=torch.as_tensor(affine))
        if crop is not None:
            img = crop(img)  # MONAI's pad and crop move the affine's origin with the box
        target = _normalise_size(size, spatial_dims, img.shape[1:])
        img = resize_to(img, target, binary=(key == "mask"))
        if key != "mask":
            img = img.clamp(0.0, 1.0)
        out[key] = img.to(device) if device is not None else img
    return out
