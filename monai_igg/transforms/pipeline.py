"""The standard longitudinal preprocessing pipeline as one MONAI ``Compose``."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

from monai.data import MetaTensor
from monai.transforms import (
    Compose,
    EnsureChannelFirstd,
    LoadImaged,
    MaskIntensityd,
    Orientation,
    Orientationd,
    Resized,
    ResizeWithPadOrCropd,
    ScaleIntensityRangePercentilesd,
    Spacing,
    Spacingd,
)
from monai.utils import ensure_tuple

from .affine_registration import load_reference
from .alignment import AffineAlignd
from .bias_field import N4BiasFieldCorrectiond
from .checks import CheckFilesExistd, CheckSameShaped, EnsureFinited
from .skull_strip import AtlasSkullStripd
from .slicing import ExtractSliced
from .text import BuildInstructiond

__all__ = ["prepare_template", "longitudinal_preprocessing"]

_RESIZE_MODES = ("resize", "pad_crop")


def prepare_template(
    template: Any,
    template_mask: Any = None,
    template_affine: Any = None,
    orientation: str | None = "RAS",
    spacing: float | Sequence[float] | None = None,
) -> tuple[MetaTensor | None, MetaTensor | None]:
    """Load a template (and its brain mask) as MetaTensors, reoriented and resampled.

    The aligned images live on the template grid, so giving the template the pipeline's
    orientation and spacing makes those the orientation and spacing of the output.

    Args:
        template: path, MetaTensor or ``(C, *S)`` array (or None).
        template_mask: same forms (or None); on the template's grid or its own.
        template_affine: RAS affine for plain arrays (default identity).
        orientation: axis codes (e.g. ``"RAS"``) or None to keep.
        spacing: voxel size in mm (one value or one per axis) or None to keep.

    Returns:
        ``(template, template_mask)`` MetaTensors (None where not given).
    """

    def _prep(img: Any, mode: str, name: str) -> MetaTensor | None:
        if img is None:
            return None
        arr, _, full = load_reference(img, template_affine, name)
        out = MetaTensor(arr, affine=full)
        if orientation:
            # 2D images take the in-plane codes ("RAS" -> "RA")
            out = Orientation(axcodes=orientation[: arr.ndim - 1], labels=None)(out)
        if spacing is not None:
            pix = tuple(float(v) for v in ensure_tuple(spacing))
            if len(pix) not in (1, arr.ndim - 1):
                raise ValueError(
                    f"spacing needs 1 or {arr.ndim - 1} values for {name} {tuple(arr.shape)}, got {spacing}."
                )
            out = Spacing(pixdim=pix * (arr.ndim - 1) if len(pix) == 1 else pix, mode=mode)(out)
        return out

    return _prep(template, "bilinear", "template"), _prep(template_mask, "nearest", "template_mask")


def longitudinal_preprocessing(
    spatial_dims: int = 2,
    keys: Sequence[str] = ("source", "target"),
    template: Any = None,
    template_mask: Any = None,
    template_affine: Any = None,
    label_keys: Sequence[str] = (),
    spacing: float | Sequence[float] | None = 1.0,
    spatial_size: int | Sequence[int] | None = 128,
    resize_mode: str | None = "resize",
    load: bool = True,
    reader: Any = None,
    check_files: bool = True,
    entry_fields: Sequence[str] = ("subject",),
    orientation: str | None = "RAS",
    n4: bool = True,
    n4_kwargs: Mapping | None = None,
    align: bool = True,
    align_kwargs: Mapping | None = None,
    independent_keys: Sequence[str] = (),
    skull_strip: bool = True,
    skull_strip_kwargs: Mapping | None = None,
    mask_key: str | None = "brain_mask",
    intensity_percentiles: Sequence[float] | None = (0.5, 99.5),
    intensity_range: Sequence[float] = (0.0, 1.0),
    slice_axis: int | None = 2,
    slice_index: int | str = "center",
    check_finite: bool = True,
    replace_nonfinite: float | None = None,
    check_shapes: bool = True,
    instruction: str | None = None,
    instruction_templates: Any = None,
    text_key: str = "text",
) -> Compose:
    """Compose the standard longitudinal preprocessing of (source, target) pairs.

    Steps (each switchable)::

        CheckFilesExistd -> LoadImaged -> EnsureChannelFirstd -> EnsureFinited -> Orientationd
        -> N4BiasFieldCorrectiond -> Spacingd -> AffineAlignd -> AtlasSkullStripd
        -> ScaleIntensityRangePercentilesd -> ExtractSliced (2D) -> Resized | ResizeWithPadOrCropd
        -> MaskIntensityd (after a resize of skull-stripped images) -> EnsureFinited -> CheckSameShaped
        -> BuildInstructiond

    With ``align`` the images end on the template grid; the template is therefore reoriented to
    ``orientation`` and resampled to ``spacing`` first (:func:`prepare_template`), so the output
    has that orientation and spacing either way. The alignment is estimated on ``keys[0]`` and
    applied to every key (labels with nearest neighbour), except ``independent_keys`` which get
    their own estimate.

    Args:
        spatial_dims: 2 (slices: 3D volumes are sliced after preprocessing unless ``slice_axis``
            is None, in which case the inputs must be 2D images) or 3.
        keys: intensity image keys (first = alignment reference).
        template: template image (path / MetaTensor / array), needed for ``align`` and for skull
            stripping of images not in template space.
        template_mask: template brain mask, needed for ``skull_strip``.
        template_affine: RAS affine of plain-array template/mask.
        label_keys: label maps, geometrically transformed with nearest-neighbour interpolation.
        spacing: output voxel size (mm), one value or one per input axis; None keeps it.
        spatial_size: final spatial size (int or one per output axis); None skips the resize.
        resize_mode: ``"resize"`` (``Resized``), ``"pad_crop"`` (``ResizeWithPadOrCropd``,
            keeps the spacing) or None.
        load: start with ``LoadImaged`` + ``EnsureChannelFirstd`` (False: data are already
            channel-first MetaTensors).
        reader: reader passed to ``LoadImaged``.
        check_files: check the paths exist first (error names the key, file and entry).
        entry_fields: datalist fields naming the entry in file errors.
        orientation: axis codes for ``Orientationd`` (None skips; 2D inputs use the first two).
        n4, n4_kwargs: N4 bias-field correction and its arguments (:class:`N4BiasFieldCorrection`).
        align, align_kwargs: affine alignment to the template and its arguments (:class:`AffineAlign`).
        independent_keys: keys aligned on their own instead of with ``keys[0]``'s transform.
        skull_strip, skull_strip_kwargs: atlas skull stripping and its arguments (:class:`AtlasSkullStrip`).
        mask_key: key receiving the brain mask (None: not kept).
        intensity_percentiles: ``(lower, upper)`` percentiles mapped to ``intensity_range``
            (clipped), None skips.
        intensity_range: ``(b_min, b_max)``.
        slice_axis, slice_index: slice extraction for ``spatial_dims=2`` (:class:`ExtractSlice`);
            ``"center"`` uses the brain mask's centre of mass when there is one.
        check_finite, replace_nonfinite: NaN/Inf check after loading and at the end
            (:class:`EnsureFinite`).
        check_shapes: final spatial shapes of all keys must agree (:class:`CheckSameShaped`).
        instruction, instruction_templates, text_key: when ``instruction`` names a template kind
            (``"brain"``, ``"plant"``), build the text with :class:`BuildInstructiond`.

    Returns:
        ``monai.transforms.Compose``.

    Raises:
        ValueError: inconsistent arguments (missing template, wrong sizes).
    """
    if spatial_dims not in (2, 3):
        raise ValueError(f"spatial_dims must be 2 or 3, got {spatial_dims}.")
    keys = list(ensure_tuple(keys))
    label_keys = list(ensure_tuple(label_keys))
    if not keys:
        raise ValueError("keys must name at least one image key.")
    do_slice = spatial_dims == 2 and slice_axis is not None
    input_dims = 3 if do_slice else spatial_dims
    if align and template is None:
        raise ValueError("align=True needs `template`.")
    if skull_strip and template_mask is None:
        raise ValueError("skull_strip=True needs `template_mask`.")
    if resize_mode is not None and resize_mode not in _RESIZE_MODES:
        raise ValueError(f"resize_mode must be one of {_RESIZE_MODES} or None, got {resize_mode!r}.")
    pixdim = None
    if spacing is not None:
        pixdim = tuple(float(s) for s in ensure_tuple(spacing))
        if len(pixdim) == 1:
            pixdim = pixdim * input_dims
        if len(pixdim) != input_dims:
            raise ValueError(f"spacing needs 1 or {input_dims} values for {input_dims}D inputs, got {spacing}.")
    size = None
    if spatial_size is not None and resize_mode is not None:
        size = tuple(int(s) for s in ensure_tuple(spatial_size))
        if len(size) == 1:
            size = size * spatial_dims
        if len(size) != spatial_dims:
            raise ValueError(f"spatial_size needs 1 or {spatial_dims} values, got {spatial_size}.")
    if intensity_percentiles is not None and len(tuple(intensity_percentiles)) != 2:
        raise ValueError(f"intensity_percentiles must be (lower, upper), got {intensity_percentiles}.")

    tpl, tpl_mask = (None, None)
    if (align or skull_strip) and (template is not None or template_mask is not None):
        tpl, tpl_mask = prepare_template(template, template_mask, template_affine, orientation, None)
        for name, t in (("template", tpl), ("template_mask", tpl_mask)):
            if t is not None and t.ndim - 1 != input_dims:
                raise ValueError(
                    f"{name} must be {input_dims}D (C, *S) for these inputs, got shape {tuple(t.shape)}."
                )
        if pixdim is not None:
            tpl, tpl_mask = prepare_template(tpl, tpl_mask, None, None, pixdim)

    geo_keys = keys + label_keys
    geo_modes = ["bilinear"] * len(keys) + ["nearest"] * len(label_keys)
    xforms: list = []
    if load:
        if check_files:
            xforms.append(CheckFilesExistd(geo_keys, entry_fields=entry_fields))
        xforms += [LoadImaged(geo_keys, reader=reader, image_only=True), EnsureChannelFirstd(geo_keys)]
    if check_finite:
        xforms.append(EnsureFinited(geo_keys, replace_with=replace_nonfinite))
    if orientation:
        xforms.append(Orientationd(geo_keys, axcodes=orientation[:input_dims], labels=None))
    if n4:
        xforms.append(N4BiasFieldCorrectiond(keys, **dict(n4_kwargs or {})))
    if pixdim is not None:
        xforms.append(Spacingd(geo_keys, pixdim=pixdim, mode=geo_modes))
    if align:
        xforms.append(
            AffineAlignd(
                geo_keys, tpl, ref_key=keys[0], independent_keys=independent_keys, mode=geo_modes,
                **dict(align_kwargs or {}),
            )
        )
    out_keys = list(geo_keys)
    out_modes = list(geo_modes)
    if skull_strip:
        ss_kwargs = dict(skull_strip_kwargs or {})
        if not align and tpl is not None:
            ss_kwargs.setdefault("registration_kwargs", dict(align_kwargs or {}))
        xforms.append(
            AtlasSkullStripd(
                keys,
                tpl_mask,
                template=None if align else tpl,
                mask_key=mask_key,
                ref_key=keys[0] if align else None,
                **ss_kwargs,
            )
        )
        if mask_key is not None:
            out_keys.append(mask_key)
            out_modes.append("nearest")
    if intensity_percentiles is not None:
        lo, hi = (float(v) for v in intensity_percentiles)
        b_min, b_max = (float(v) for v in intensity_range)
        xforms.append(
            ScaleIntensityRangePercentilesd(
                keys, lower=lo, upper=hi, b_min=b_min, b_max=b_max, clip=True, relative=False, channel_wise=True
            )
        )
    if do_slice:
        xforms.append(
            ExtractSliced(
                out_keys, axis=slice_axis, index=slice_index, mask_key=mask_key if skull_strip else None,
                ref_key=keys[0],
            )
        )
    if size is not None:
        if resize_mode == "resize":
            # images: (bi/tri)linear with anti-aliasing (Gaussian before down-sampling); labels and
            # masks: nearest neighbour, no smoothing
            linear = "bilinear" if spatial_dims == 2 else "trilinear"
            is_img = [m != "nearest" for m in out_modes]
            xforms.append(
                Resized(
                    out_keys,
                    spatial_size=size,
                    mode=[linear if i else "nearest" for i in is_img],
                    align_corners=[False if i else None for i in is_img],
                    anti_aliasing=is_img,
                )
            )
        else:
            xforms.append(ResizeWithPadOrCropd(out_keys, spatial_size=size))
        if skull_strip and mask_key is not None:
            # interpolation spreads brain intensities over the (nearest-resized) mask border: re-mask
            xforms.append(MaskIntensityd(keys, mask_key=mask_key))
    if check_finite:
        xforms.append(EnsureFinited(keys, replace_with=replace_nonfinite))
    if check_shapes and len(out_keys) > 1:
        xforms.append(CheckSameShaped(out_keys))
    if instruction is not None:
        xforms.append(BuildInstructiond(instruction, instruction_templates, output_key=text_key))
    return Compose(xforms)
