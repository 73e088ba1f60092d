"""Affine registration to a template with SimpleITK (Mattes mutual information, multi-resolution).

The routines behind :class:`~monai_igg.transforms.AffineAlign`: :func:`register_affine` estimates the map,
:func:`alignment_info` stores it, :func:`apply_template_alignment` / :func:`invert_template_alignment`
resample with it.

Convention of the stored transform (``meta["igg_affine_to_template"]``): ``T`` maps a physical
point of the *template* (ITK's fixed image) to the corresponding point of the *source* image
(ITK's moving image), ``T(x) = A (x - c) + c + t``, in ITK's LPS millimetres. Resampling the
source onto the template grid evaluates ``source(T(x))`` at every template voxel ``x``; the
inverse (template space -> source grid) uses ``T^-1``. The same map is also stored as
homogeneous matrices in RAS world coordinates and in voxel indices (template voxel -> source
voxel) so it can be reported or applied with other tools.
"""

from __future__ import annotations

import functools
import os
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import SimpleITK as sitk
import torch
from monai.data import MetaTensor
from monai.data.utils import to_affine_nd
from monai.transforms import LoadImage
from monai.utils import convert_to_numpy, ensure_tuple

from ._sitk import (
    get_affine,
    make_like,
    matrix_to_sitk_affine,
    ras_to_lps_matrix,
    resample_channels,
    sitk_affine_to_matrix,
)

# MONAI's converter handles MetaTensor, tensors on any device, arrays and nested sequences
_to_numpy = functools.partial(convert_to_numpy, wrap_sequence=True)

__all__ = [
    "DEFAULT_ALIGN_META_KEY",
    "load_reference",
    "register_affine",
    "alignment_info",
    "transform_from_info",
    "transform_points",
    "apply_template_alignment",
    "invert_template_alignment",
]

#: metadata key under which the estimated template alignment is stored.
DEFAULT_ALIGN_META_KEY = "igg_affine_to_template"
# ITK's seeds are unsigned 32-bit and 0 means "seed from the wall clock" (sitk.sitkWallClock), so a user's
# seed s is passed as s + 1
_MAX_SEED = 2**32 - 2

_INITIALIZERS = {
    "moments": sitk.CenteredTransformInitializerFilter.MOMENTS,
    "geometry": sitk.CenteredTransformInitializerFilter.GEOMETRY,
}
_SAMPLING = {
    "random": sitk.ImageRegistrationMethod.RANDOM,
    "regular": sitk.ImageRegistrationMethod.REGULAR,
    "none": sitk.ImageRegistrationMethod.NONE,
}


def load_reference(
    image: Any, affine: Any = None, name: str = "template"
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Load a template-like reference image.

    Args:
        image: a file path (read with MONAI ``LoadImage``, channel first), a ``MetaTensor``
            ``(C, *S)`` (its affine is used) or an array/tensor ``(C, *S)``.
        affine: RAS affine for plain arrays (default identity); ignored for paths/MetaTensors.
        name: argument name used in error messages.

    Returns:
        ``(array (C, *S) float32, affine (r+1, r+1) float64, full affine as stored)``.

    Raises:
        FileNotFoundError: when a path does not exist.
        ValueError: when the image is not channel-first 2D/3D.
    """
    if isinstance(image, (str, os.PathLike)):
        if not os.path.exists(image):
            raise FileNotFoundError(f"{name} file not found: {os.fspath(image)!r}.")
        image = LoadImage(image_only=True, ensure_channel_first=True)(image)
    if isinstance(image, MetaTensor):
        full = image.affine.detach().cpu().numpy().astype(np.float64)
        arr = image.detach().cpu().numpy()
    else:
        arr = image.detach().cpu().numpy() if isinstance(image, torch.Tensor) else np.asarray(image)
        full = None
    if arr.ndim not in (3, 4):
        raise ValueError(f"{name} must be channel-first (C, H, W[, D]), got shape {tuple(arr.shape)}.")
    r = arr.ndim - 1
    if full is None:
        full = np.eye(r + 1) if affine is None else np.asarray(affine, dtype=np.float64)
    return arr.astype(np.float32), to_affine_nd(r, full), full


_STAGES = {
    2: {
        "rigid": sitk.Euler2DTransform,
        "similarity": sitk.Similarity2DTransform,
        "affine": lambda: sitk.AffineTransform(2),
    },
    3: {
        "rigid": sitk.VersorRigid3DTransform,
        "similarity": sitk.Similarity3DTransform,
        "affine": lambda: sitk.AffineTransform(3),
    },
}
_OPTIMIZERS = ("regular_step", "gradient_descent", "conjugate_gradient")


def _as_affine(tx: sitk.Transform, dims: int) -> sitk.AffineTransform:
    out = sitk.AffineTransform(dims)
    out.SetMatrix(tx.GetMatrix())
    out.SetCenter(tx.GetCenter())
    out.SetTranslation(tx.GetTranslation())
    return out


def level_sampling_percentages(
    fixed: sitk.Image,
    mask: sitk.Image | None,
    shrink_factors: Sequence[int],
    sampling_percentage: float,
    min_samples: int,
) -> list[float]:
    """The metric's sampling percentage of each resolution level, so that each draws ``min_samples`` points.

    Args:
        fixed: the fixed image (its size sets each level's voxel count, shrunk like ITK's
            ``ShrinkImageFilter``: ``max(1, size // factor)`` per axis).
        mask: optional fixed mask; the samples that fall outside it are discarded by the metric,
            so a level's count is its voxels times the fraction of the mask's voxels inside it.
        shrink_factors: one per level, coarse to fine.
        sampling_percentage: the requested percentage.
        min_samples: the fewest samples of a level.

    Returns:
        one percentage in ``(0, 1]`` per level: ``min(1, max(sampling_percentage, min_samples / n))``
        for a level of ``n`` voxels.
    """
    size = np.asarray(fixed.GetSize(), dtype=np.int64)
    fraction = 1.0
    if mask is not None:
        inside = np.count_nonzero(sitk.GetArrayViewFromImage(mask))
        fraction = max(float(inside) / float(np.prod(mask.GetSize())), 1e-12)  # the mask may have its own grid
    out = []
    for factor in shrink_factors:
        n = float(np.maximum(size // int(factor), 1).prod()) * fraction
        out.append(float(min(1.0, max(float(sampling_percentage), float(min_samples) / n))))
    return out


def register_affine(
    fixed: sitk.Image,
    moving: sitk.Image,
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
    fixed_mask: sitk.Image | None = None,
    random_seed: int | None = 0,
) -> tuple[sitk.AffineTransform, float]:
    """Estimate the affine ``T`` (fixed -> moving physical points) by Mattes MI, multi-resolution.

    The first stage's transform is initialised by ``CenteredTransformInitializer`` (centres of
    mass or image centres); each later stage starts from the previous result. The default
    ``("similarity", "affine")`` first fits rotation + isotropic scale + translation (7 well
    conditioned parameters in 3D), then all 12 affine parameters: fitting the full affine
    from the start crawls along scale/rotation valleys and stops early on small images.

    Args:
        fixed, moving: float images (any 2D/3D geometry).
        stages: sequence of ``"rigid"``, ``"similarity"``, ``"affine"``; the result is always
            returned as an ``AffineTransform``.
        num_histogram_bins: Mattes mutual information bins.
        sampling_strategy: ``"random"``, ``"regular"`` or ``"none"`` (all voxels).
        sampling_percentage: fraction of fixed voxels used per iteration (ignored for ``"none"``).
        min_samples: fewest metric samples of a resolution level: a level whose share of the fixed
            voxels (inside ``fixed_mask``) is smaller takes ``min_samples`` of them, all where it has
            fewer, and when every level would take all of its voxels the metric reads them all
            (``"none"``, no random draw). A percentage alone leaves a small image's coarse levels a
            few hundred samples for the 32 x 32 joint histogram, and the optimum then moves with the
            draw and the machine's rounding. 0 applies ``sampling_percentage`` as it is.
        shrink_factors, smoothing_sigmas: one entry per resolution level (coarse to fine), used by
            every stage.
        smoothing_sigmas_in_physical_units: sigmas in mm instead of voxels.
        optimizer: ``"regular_step"`` (regular-step gradient descent, default),
            ``"gradient_descent"`` (learning rate re-estimated each iteration) or
            ``"conjugate_gradient"`` (with line search).
        learning_rate: initial step (regular step) or learning rate: one value, one per stage,
            or None (1.0 for the first stage, 0.5 for each refinement stage).
        num_iterations: maximum iterations per level.
        min_step, relaxation_factor, gradient_magnitude_tolerance: regular-step settings.
        convergence_minimum_value, convergence_window_size: convergence checker of the other
            optimizers.
        initializer: ``"moments"``, ``"geometry"`` or None (identity).
        fixed_mask: optional binary mask restricting the metric to fixed-image voxels.
        random_seed: seed of the metric sampling, in ``[0, 2**32 - 2]``: the same seed draws the same
            points. None draws new points each run (ITK's wall-clock seed, which is ITK's seed 0, so
            the seed given to ITK is ``random_seed + 1``). ITK still sums the metric over threads in
            varying order, so repeated runs can differ at rounding level (set
            ``sitk.ProcessObject.SetGlobalDefaultNumberOfThreads(1)`` for bitwise reproducibility).

    Returns:
        the estimated ``sitk.AffineTransform`` and the final metric value.

    Raises:
        ValueError: for inconsistent arguments.
    """
    dims = fixed.GetDimension()
    if moving.GetDimension() != dims or dims not in (2, 3):
        raise ValueError(f"fixed and moving must both be 2D or 3D, got {dims}D and {moving.GetDimension()}D.")
    stages = tuple(ensure_tuple(stages))
    if not stages or any(s not in _STAGES[dims] for s in stages):
        raise ValueError(f"stages must be a non-empty sequence of {sorted(_STAGES[dims])}, got {stages}.")
    shrink_factors = [int(s) for s in ensure_tuple(shrink_factors)]
    smoothing_sigmas = [float(s) for s in ensure_tuple(smoothing_sigmas)]
    if len(shrink_factors) != len(smoothing_sigmas) or not shrink_factors:
        raise ValueError(
            f"shrink_factors and smoothing_sigmas must have the same non-zero length, "
            f"got {shrink_factors} and {smoothing_sigmas}."
        )
    if sampling_strategy not in _SAMPLING:
        raise ValueError(f"sampling_strategy must be one of {sorted(_SAMPLING)}, got {sampling_strategy!r}.")
    if not 0.0 < sampling_percentage <= 1.0:
        raise ValueError(f"sampling_percentage must be in (0, 1], got {sampling_percentage}.")
    if int(min_samples) < 0:
        raise ValueError(f"min_samples must be >= 0, got {min_samples}.")
    if random_seed is not None and not 0 <= int(random_seed) <= _MAX_SEED:
        raise ValueError(f"random_seed must be None or in [0, {_MAX_SEED}], got {random_seed}.")
    itk_seed = sitk.sitkWallClock if random_seed is None else int(random_seed) + 1
    if optimizer not in _OPTIMIZERS:
        raise ValueError(f"optimizer must be one of {_OPTIMIZERS}, got {optimizer!r}.")
    if initializer is not None and initializer not in _INITIALIZERS:
        raise ValueError(f"initializer must be one of {sorted(_INITIALIZERS)} or None, got {initializer!r}.")
    order = [("rigid", "similarity", "affine").index(s) for s in stages]
    if order != sorted(order):
        raise ValueError(f"stages must add degrees of freedom (rigid -> similarity -> affine), got {stages}.")
    if learning_rate is None:
        rates = tuple(1.0 if i == 0 else 0.5 for i in range(len(stages)))
    else:
        rates = tuple(float(r) for r in ensure_tuple(learning_rate))
        if len(rates) == 1:
            rates = rates * len(stages)
    if len(rates) != len(stages):
        raise ValueError(f"learning_rate needs one value or one per stage {stages}, got {learning_rate}.")
    fixed = sitk.Cast(fixed, sitk.sitkFloat32)
    moving = sitk.Cast(moving, sitk.sitkFloat32)
    mask = sitk.Cast(fixed_mask > 0, sitk.sitkUInt8) if fixed_mask is not None else None
    percentages = level_sampling_percentages(fixed, mask, shrink_factors, sampling_percentage, min_samples)
    if sampling_strategy != "none" and all(p >= 1.0 for p in percentages):
        sampling_strategy = "none"

    tx: sitk.Transform | None = None
    value = float("nan")
    for stage, rate in zip(stages, rates):
        new = _STAGES[dims][stage]()
        if tx is None:
            if initializer is not None:
                new = type(new)(sitk.CenteredTransformInitializer(fixed, moving, new, _INITIALIZERS[initializer]))
        else:
            # carry the previous stage over: same centre, its matrix/offset as the new start
            # (a similarity is exactly representable by the next stage in the chain)
            if stage == "affine":
                new = _as_affine(tx, dims)
            else:
                new.SetCenter(tx.GetCenter())
                new.SetTranslation(tx.GetTranslation())
                if hasattr(new, "SetMatrix"):
                    new.SetMatrix(tx.GetMatrix())
        reg = sitk.ImageRegistrationMethod()
        reg.SetMetricAsMattesMutualInformation(numberOfHistogramBins=int(num_histogram_bins))
        reg.SetMetricSamplingStrategy(_SAMPLING[sampling_strategy])
        if sampling_strategy != "none":
            reg.SetMetricSamplingPercentagePerLevel(percentages, itk_seed)
        if mask is not None:
            reg.SetMetricFixedMask(mask)
        reg.SetInterpolator(sitk.sitkLinear)
        if optimizer == "regular_step":
            reg.SetOptimizerAsRegularStepGradientDescent(
                learningRate=float(rate),
                minStep=float(min_step),
                numberOfIterations=int(num_iterations),
                relaxationFactor=float(relaxation_factor),
                gradientMagnitudeTolerance=float(gradient_magnitude_tolerance),
            )
        elif optimizer == "gradient_descent":
            reg.SetOptimizerAsGradientDescent(
                learningRate=float(rate),
                numberOfIterations=int(num_iterations),
                convergenceMinimumValue=float(convergence_minimum_value),
                convergenceWindowSize=int(convergence_window_size),
                estimateLearningRate=reg.EachIteration,
            )
        else:
            reg.SetOptimizerAsConjugateGradientLineSearch(
                learningRate=float(rate),
                numberOfIterations=int(num_iterations),
                convergenceMinimumValue=float(convergence_minimum_value),
                convergenceWindowSize=int(convergence_window_size),
            )
        # parameters mix rotations/scales (unitless) with translations (mm): scale them so a unit
        # step of each moves image points by comparable physical distances.
        reg.SetOptimizerScalesFromPhysicalShift()
        reg.SetShrinkFactorsPerLevel(shrink_factors)
        reg.SetSmoothingSigmasPerLevel(smoothing_sigmas)
        if smoothing_sigmas_in_physical_units:
            reg.SmoothingSigmasAreSpecifiedInPhysicalUnitsOn()
        else:
            reg.SmoothingSigmasAreSpecifiedInPhysicalUnitsOff()
        reg.SetInitialTransform(new, inPlace=True)
        reg.Execute(fixed, moving)
        value = float(reg.GetMetricValue())
        tx = new
    return _as_affine(tx, dims), value


def alignment_info(
    transform: sitk.AffineTransform,
    source_affine: np.ndarray,
    source_shape: Sequence[int],
    template_affine: np.ndarray,
    template_shape: Sequence[int],
    output_space: str = "template",
    metric_value: float | None = None,
) -> dict:
    """Describe ``T`` (template -> source physical points) as plain arrays for MetaTensor meta.

    Returns:
        dict with ``matrix`` ``(r, r)``, ``translation`` ``(r,)``, ``center`` ``(r,)`` (ITK
        parameters, LPS mm), ``world_lps`` / ``world_ras`` ``(r+1, r+1)`` homogeneous maps,
        ``voxel`` ``(r+1, r+1)`` (template voxel index -> source voxel index), the source and
        template affines ``(r+1, r+1)`` and spatial shapes, ``output_space`` (``"template"`` when
        the image was resampled onto the template grid, ``"source"`` when it was left in place)
        and ``metric_value``.
    """
    r = transform.GetDimension()
    w_lps = sitk_affine_to_matrix(transform, r)
    flip = ras_to_lps_matrix(r)
    w_ras = flip @ w_lps @ flip
    src = to_affine_nd(r, np.asarray(source_affine, dtype=np.float64))
    tpl = to_affine_nd(r, np.asarray(template_affine, dtype=np.float64))
    return {
        "matrix": np.asarray(transform.GetMatrix(), dtype=np.float64).reshape(r, r),
        "translation": np.asarray(transform.GetTranslation(), dtype=np.float64),
        "center": np.asarray(transform.GetCenter(), dtype=np.float64),
        "world_lps": w_lps,
        "world_ras": w_ras,
        "voxel": np.linalg.inv(src) @ w_ras @ tpl,
        "source_affine": src,
        "source_spatial_shape": np.asarray([int(s) for s in source_shape]),
        "template_affine": tpl,
        "template_spatial_shape": np.asarray([int(s) for s in template_shape]),
        "output_space": output_space,
        "metric_value": float("nan") if metric_value is None else float(metric_value),
    }


def _get_info(img: Any, info: Mapping | None, meta_key: str) -> Mapping:
    if info is not None:
        return info
    if isinstance(img, MetaTensor) and meta_key in img.meta:
        return img.meta[meta_key]
    raise ValueError(f"no alignment given and image metadata has no {meta_key!r} entry.")


def transform_from_info(info: Mapping) -> sitk.AffineTransform:
    """Rebuild the ``sitk.AffineTransform`` ``T`` (template -> source, LPS) from stored info."""
    return matrix_to_sitk_affine(_to_numpy(info["matrix"]), _to_numpy(info["center"]), _to_numpy(info["translation"]))


def transform_points(points: Any, info: Mapping, inverse: bool = False) -> np.ndarray:
    """Map RAS world points ``(N, r)`` from template to source space (``inverse``: source -> template)."""
    pts = np.asarray(_to_numpy(points), dtype=np.float64)
    w = _to_numpy(info["world_ras"]).astype(np.float64)
    if inverse:
        w = np.linalg.inv(w)
    r = w.shape[0] - 1
    if pts.ndim != 2 or pts.shape[1] != r:
        raise ValueError(f"points must have shape (N, {r}), got {tuple(pts.shape)}.")
    return pts @ w[:r, :r].T + w[:r, r]


def _with_info(info: Mapping, **changes: Any) -> dict:
    out = {k: (v.copy() if isinstance(v, np.ndarray) else v) for k, v in info.items()}
    out.update(changes)
    return out


def apply_template_alignment(
    img: Any,
    info: Mapping | None = None,
    mode: str = "bilinear",
    padding_value: float = 0.0,
    meta_key: str = DEFAULT_ALIGN_META_KEY,
    template_affine: Any = None,
) -> Any:
    """Resample ``img`` (in source physical space, its own affine) onto the template grid with ``T``.

    Args:
        img: ``(C, *S)`` image, MetaTensor preferred (its affine locates it in the world).
        info: alignment dict (see :func:`alignment_info`); default ``img.meta[meta_key]``.
        mode: ``"bilinear"``, ``"nearest"`` (labels) or ``"bspline"``.
        padding_value: value outside the source field of view.
        meta_key: metadata key where the alignment is read/written.
        template_affine: full-size template affine to give the output (default the stored one).

    Returns:
        ``(C, *template_shape)`` image with the template affine and ``meta[meta_key]`` updated
        (``output_space="template"``).
    """
    info = _get_info(img, info, meta_key)
    arr = _to_numpy(img)
    r = arr.ndim - 1
    tpl_shape = [int(s) for s in _to_numpy(info["template_spatial_shape"])]
    if len(tpl_shape) != r:
        raise ValueError(f"image spatial rank {r} (shape {tuple(arr.shape)}) differs from the template's {tpl_shape}.")
    out = resample_channels(
        arr, get_affine(img, r), tpl_shape, _to_numpy(info["template_affine"]), transform_from_info(info), mode,
        padding_value,
    )
    new_info = _with_info(info, output_space="template")
    aff = template_affine if template_affine is not None else _to_numpy(info["template_affine"])
    return make_like(out, img, affine=aff, extra_meta={meta_key: new_info})


def invert_template_alignment(
    img: Any,
    info: Mapping | None = None,
    mode: str = "bilinear",
    padding_value: float = 0.0,
    meta_key: str = DEFAULT_ALIGN_META_KEY,
    source_affine: Any = None,
) -> Any:
    """Bring an image on the template grid back onto the source grid with ``T^-1``.

    Args:
        img: ``(C, *template_shape)`` image (its own affine locates it; normally the template's).
        info: alignment dict; default ``img.meta[meta_key]``.
        mode, padding_value, meta_key: as :func:`apply_template_alignment`.
        source_affine: full-size affine to give the output (default the stored ``(r+1)^2`` one).

    Returns:
        ``(C, *source_shape)`` image with the source affine, ``meta[meta_key]["output_space"]="source"``.
    """
    info = _get_info(img, info, meta_key)
    arr = _to_numpy(img)
    r = arr.ndim - 1
    src_shape = [int(s) for s in _to_numpy(info["source_spatial_shape"])]
    out = resample_channels(
        arr,
        get_affine(img, r),
        src_shape,
        _to_numpy(info["source_affine"]),
        transform_from_info(info).GetInverse(),
        mode,
        padding_value,
    )
    new_info = _with_info(info, output_space="source")
    aff = source_affine if source_affine is not None else _to_numpy(info["source_affine"])
    return make_like(out, img, affine=aff, extra_meta={meta_key: new_info})
