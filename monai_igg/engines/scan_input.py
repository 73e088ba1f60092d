"""A user's own T1, as it comes off the scanner, made ready for the 3D model: checks, then preprocessing.

:func:`load_scan` reads one NIfTI volume and refuses, by name, what cannot be a T1 volume (a 2D image, a 4D
series, an empty, constant, complex or non-finite one, a field of view too small for a brain).
:func:`prepare_scan` then runs the product's preprocessing on a working copy of it:

1. reorientation to RAS and resampling to ``working_spacing`` mm (MONAI ``Orientation``, ``Spacing``);
2. N4 bias-field correction (:class:`~monai_igg.transforms.N4BiasFieldCorrection`, SimpleITK);
3. affine registration of the embedded MNI template to it (:class:`~monai_igg.transforms.AffineAlign`, Mattes
   mutual information on the template's brain), then a check of the fit: the aligned scan must correlate with the
   template inside the brain, and the affine must scale a head by a plausible amount, or the scan is refused as
   not a brain T1;
4. the atlas brain mask carried onto the scan's own grid (:class:`~monai_igg.transforms.AtlasSkullStrip`);
5. the scan on the model's grid: smoothed to the model's voxel size, resampled through the affine, skull-stripped
   with the template's mask, and its brain intensities matched to the template's histogram (SimpleITK
   ``HistogramMatching``), in [0, 1] like the training images.

The scan itself is never modified: the futures are made from the original voxels (:mod:`.generate`).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import nibabel as nib
import numpy as np

__all__ = ["ScanInputError", "Scan", "PreparedScan", "load_scan", "prepare_scan", "MIN_FIELD_OF_VIEW_MM"]

logger = logging.getLogger("monai_igg.generate")

#: the smallest extent (mm) along every axis of a field of view that can hold a whole adult brain
MIN_FIELD_OF_VIEW_MM = 100.0


class ScanInputError(ValueError):
    """A scan that cannot be used; the message names the file, what it is, what is expected and what to do."""


@dataclass
class Scan:
    """One 3D scan as read: ``data`` ``(X, Y, Z)`` float32, its ``affine`` and ``header`` (kept for the outputs)."""

    path: str
    data: np.ndarray
    affine: np.ndarray
    header: Any

    @property
    def spacing(self) -> tuple[float, float, float]:
        return tuple(float(s) for s in np.linalg.norm(self.affine[:3, :3], axis=0))  # type: ignore[return-value]


@dataclass
class PreparedScan:
    """What :func:`prepare_scan` gives the sampler and the native-space writer.

    Attributes:
        model_image: ``(1, *model_shape)`` float32 in [0, 1], skull-stripped, on the model's grid.
        world_to_template: ``(4, 4)`` scan world (RAS mm) -> template world.
        brain_mask: boolean ``(X, Y, Z)`` brain mask on the scan's grid.
        fit: the affine fit's checks (``correlation``, ``scale``, ``metric_value``).
        steps: one record per preprocessing step (name, seconds, settings), for ``summary.json``.
    """

    model_image: np.ndarray
    world_to_template: np.ndarray
    brain_mask: np.ndarray
    fit: dict
    steps: list = field(default_factory=list)


def load_scan(path: str | Path) -> Scan:
    """Read one 3D NIfTI scan and check that it can be a T1 volume.

    Args:
        path: a ``.nii`` / ``.nii.gz`` file.

    Returns:
        :class:`Scan`; trailing singleton axes (``(X, Y, Z, 1)``) are dropped.

    Raises:
        FileNotFoundError: no such file.
        ScanInputError: unreadable, 2D, 4D with several volumes, empty, complex, non-finite, constant, or a field
            of view smaller than :data:`MIN_FIELD_OF_VIEW_MM` along an axis.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"scan '{path}' does not exist.")
    try:
        img = nib.load(str(path))
        raw = np.asanyarray(img.dataobj)
    except Exception as e:  # nibabel raises many kinds for a foreign or truncated file
        raise ScanInputError(f"scan '{path}' is not a readable NIfTI image ({type(e).__name__}: {e}).") from e
    shape = tuple(int(s) for s in raw.shape)
    while len(shape) > 3 and shape[-1] == 1:
        shape = shape[:-1]
    raw = raw.reshape(shape)
    if raw.size == 0:
        raise ScanInputError(f"scan '{path}' is empty (shape {shape}); give a 3D T1 volume.")
    if len(shape) > 3:
        raise ScanInputError(
            f"scan '{path}' is a {len(shape)}D series of shape {shape}; give one 3D T1 volume (e.g. the baseline "
            "frame, saved on its own)."
        )
    if len(shape) < 3 or min(shape) == 1:
        raise ScanInputError(
            f"scan '{path}' is a 2D image (shape {shape}); `generate` needs a 3D T1 volume (slices go to the 2D "
            "bundle, bundles/igg_brain_mri)."
        )
    if np.iscomplexobj(raw):
        raise ScanInputError(f"scan '{path}' holds complex values; give the magnitude image.")
    data = np.asarray(raw, dtype=np.float32)
    bad = int((~np.isfinite(data)).sum())
    if bad:
        raise ScanInputError(f"scan '{path}' has {bad} NaN / Inf voxels; a T1 volume is finite everywhere.")
    lo, hi = float(data.min()), float(data.max())
    if hi - lo <= 1e-6 * max(1.0, abs(hi)):
        raise ScanInputError(f"scan '{path}' is constant ({lo:g} everywhere); it holds no image.")
    affine = np.asarray(img.affine, np.float64)
    spacing = np.linalg.norm(affine[:3, :3], axis=0)
    if not np.all(np.isfinite(affine)) or np.any(spacing <= 0) or abs(np.linalg.det(affine[:3, :3])) < 1e-9:
        raise ScanInputError(f"scan '{path}' has a degenerate affine {affine.tolist()}; fix its header.")
    fov = spacing * np.asarray(shape)
    if np.any(fov < MIN_FIELD_OF_VIEW_MM):
        raise ScanInputError(
            f"scan '{path}' covers {' x '.join(f'{f:.0f}' for f in fov)} mm; a whole-brain T1 covers at least "
            f"{MIN_FIELD_OF_VIEW_MM:.0f} mm along every axis (check the voxel sizes in its header)."
        )
    return Scan(str(path), data, affine, img.header)


def _step(steps: list, name: str, start: float, **settings: Any) -> None:
    seconds = time.perf_counter() - start
    steps.append({"step": name, "seconds": round(seconds, 2), **settings})
    logger.info("%s: %.1f s", name, seconds)


def _pearson(a: np.ndarray, b: np.ndarray) -> float:
    a = a - a.mean()
    b = b - b.mean()
    den = float(np.sqrt((a * a).sum() * (b * b).sum()))
    return float((a * b).sum() / den) if den > 0 else 0.0


def prepare_scan(
    scan: Scan,
    model_shape: tuple[int, int, int],
    working_spacing: float = 2.0,
    n4: bool = True,
    min_correlation: float = 0.6,
    scale_range: tuple[float, float] = (0.6, 1.6),
    random_seed: int = 0,
    template_box: Mapping[str, Any] | None = None,
) -> PreparedScan:
    """Preprocess a scan for the 3D model (see the module docstring) and check that it is a brain T1.

    Args:
        scan: from :func:`load_scan`.
        model_shape: the model's grid, a resize of the embedded template's 208 mm MNI cube.
        working_spacing: voxel size (mm) of the working copy that N4 and the registration see.
        n4: run N4 bias-field correction.
        min_correlation: the smallest Pearson correlation, inside the template's brain, between the aligned scan and
            the template T1 that counts as a brain T1.
        scale_range: the range of the affine's linear scale (cube root of its determinant) that counts as a head.
        random_seed: seed of the registration's metric sampling.
        template_box: how the model's grid was cut from the template, :func:`~monai_igg.data.load_template`'s
            ``field_of_view_mm`` (and ``box_centre``); None: the whole 208 mm cube.

    Returns:
        :class:`PreparedScan`.

    Raises:
        ScanInputError: the affine fit fails the checks (not a brain T1, or a head too unlike the template).
    """
    import torch
    from monai.data import MetaTensor
    from monai.transforms import Orientation, Spacing
    from scipy import ndimage as ndi

    from monai_igg.data.template import load_template, template_file
    from monai_igg.transforms import AffineAlign, AtlasSkullStrip, N4BiasFieldCorrection
    from monai_igg.transforms.affine_registration import apply_template_alignment

    steps: list = []
    t = time.perf_counter()
    native = MetaTensor(torch.from_numpy(scan.data)[None], affine=torch.from_numpy(scan.affine))
    work = Orientation(axcodes="RAS", labels=None)(native)
    work = Spacing(pixdim=(working_spacing,) * 3, mode="bilinear")(work)
    work = MetaTensor(work.as_tensor().clamp_min(0.0), affine=work.affine)  # interpolation undershoot
    _step(steps, "reorient to RAS and resample", t, orientation="".join(nib.aff2axcodes(scan.affine)),
          spacing_mm=list(scan.spacing), working_spacing_mm=working_spacing, working_shape=list(work.shape[1:]))
    if n4:
        t = time.perf_counter()
        work = N4BiasFieldCorrection(shrink_factor=2, num_iterations=(50, 50, 30))(work)
        _step(steps, "N4 bias-field correction", t, shrink_factor=2, num_iterations=[50, 50, 30])

    t = time.perf_counter()
    tpl_t1 = str(template_file("image", 3))
    tpl_mask = str(template_file("mask", 3))
    info = AffineAlign(tpl_t1, template_mask=tpl_mask, resample=False, random_seed=random_seed).estimate(work)
    world_ras = np.asarray(info["world_ras"], np.float64)  # template world -> scan world
    world_to_template = np.linalg.inv(world_ras)
    scale = float(abs(np.linalg.det(world_ras[:3, :3])) ** (1.0 / 3.0))
    aligned = apply_template_alignment(work, info)
    template = load_template(3, keys=("image", "mask"))
    inside = template["mask"].numpy()[0] > 0
    corr = _pearson(np.asarray(aligned)[0][inside], template["image"].numpy()[0][inside])
    fit = {"correlation": round(corr, 4), "scale": round(scale, 4), "metric_value": float(info["metric_value"]),
           "template_to_scan_world_ras": world_ras.tolist()}
    _step(steps, "affine registration to the MNI template", t, correlation=fit["correlation"], scale=fit["scale"])
    if corr < min_correlation or not scale_range[0] <= scale <= scale_range[1]:
        raise ScanInputError(
            f"scan '{scan.path}' does not look like a brain T1: after the affine fit to the MNI template its "
            f"correlation with the template inside the brain is {corr:.2f} (a brain T1 gives >= {min_correlation}) "
            f"and the fit scales the head by {scale:.2f} (expected {scale_range[0]}-{scale_range[1]}). Give a T1-"
            "weighted brain MRI; for an unusual head, align it to MNI space first."
        )

    t = time.perf_counter()
    mask = AtlasSkullStrip(tpl_mask).compute_mask(native, transform=info)
    brain_mask = np.asarray(mask)[0] > 0
    _step(steps, "atlas brain mask on the scan grid", t, brain_voxels=int(brain_mask.sum()))

    t = time.perf_counter()
    model = load_template(3, size=tuple(model_shape), keys=("image", "mask"), **dict(template_box or {}))
    model_affine = model["image"].affine.numpy()
    model_voxel = float(np.linalg.norm(model_affine[:3, 0]))
    # anti-aliasing: a Gaussian that brings the working resolution to the model's
    sigma_mm = np.sqrt(max(model_voxel**2 - working_spacing**2, 0.0)) / 2.355
    smooth = ndi.gaussian_filter(np.asarray(work)[0], sigma=sigma_mm / working_spacing)
    smooth = MetaTensor(torch.from_numpy(smooth)[None], affine=work.affine)
    grid_info = dict(info, template_affine=model_affine, template_spatial_shape=np.asarray(model_shape))
    on_model = np.asarray(apply_template_alignment(smooth, grid_info))[0]
    model_mask = model["mask"].numpy()[0] > 0
    matched = _match_histogram(on_model, model["image"].numpy()[0], model_mask)
    _step(steps, "scan on the model grid (skull-stripped, histogram matched)", t, model_shape=list(model_shape),
          model_voxel_mm=round(model_voxel, 3), smoothing_sigma_mm=round(float(sigma_mm), 3))
    return PreparedScan(matched[None].astype(np.float32), world_to_template, brain_mask, fit, steps)


def _match_histogram(image: np.ndarray, reference: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """``image``'s brain intensities mapped onto ``reference``'s histogram (SimpleITK), clipped to [0, 1], masked."""
    import SimpleITK as sitk

    src = sitk.GetImageFromArray(np.where(mask, image, 0.0).astype(np.float32))
    ref = sitk.GetImageFromArray(np.where(mask, reference, 0.0).astype(np.float32))
    # ThresholdAtMeanIntensity leaves the zero background out of both histograms
    out = sitk.HistogramMatching(src, ref, numberOfHistogramLevels=256, numberOfMatchPoints=15,
                                 thresholdAtMeanIntensity=True)
    return np.where(mask, np.clip(sitk.GetArrayFromImage(out), 0.0, 1.0), 0.0)
