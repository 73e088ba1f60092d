"""Image-based topology of any generator: Betti numbers of binary masks and a topology-error rate.

A deformation of the template cannot change its topology; a generator that paints pixels can (split a
ventricle, close a sulcus, fuse two leaves). These metrics act on images only, so they score IGG and
image-space baselines alike: threshold each generated frame and the template into tissue / ventricle / leaf
masks, compare Betti numbers (b0 components, b1 loops or tunnels, b2 enclosed cavities in 3D).

Homology is computed by gudhi's cubical complex (``gudhi.CubicalComplex``): the mask is the sub-level set at 0
of a filtration that is 0 on foreground and 1 on background, and its Betti numbers are the persistent Betti
numbers at that level. Connectivity of the foreground:

- ``"full"`` (default): voxels are closed unit cubes (gudhi's top-dimensional cells), so voxels touching at
  a corner or edge are connected (8-connectivity in 2D, 26 in 3D);
- ``"face"``: voxels are vertices joined along the axes (gudhi's vertex filtration): 4 / 6-connectivity.

The image box is not periodic here (masks are assumed to keep a background margin, as the data do).

Thresholding an intensity image is fragile where the image crosses the threshold slowly: a smooth deformation can
open or close a one-pixel hole there, so that even a true follow-up "changes topology". With ``threshold`` and
``tolerance`` the masks are the super-level sets of the intensity image, and only the features that persist from
``threshold + tolerance`` down to ``threshold - tolerance`` are counted (the persistent Betti numbers of the
image's cubical filtration, from gudhi): by the stability of persistence, a perturbation of the intensities by
less than ``tolerance`` cannot change them.
"""

from __future__ import annotations

import numpy as np
import torch
from monai.metrics import CumulativeIterationMetric
from monai.metrics.utils import do_metric_reduction
from monai.utils import MetricReduction

__all__ = ["betti_numbers", "persistent_betti_numbers", "frame_betti_numbers", "topology_error_rate",
           "TopologyErrorMetric"]

_CONNECTIVITY = ("full", "face")


def _check_cells(arr: np.ndarray, name: str) -> None:
    """Refuse the grids gudhi cannot score: no voxel, or a NaN voxel.

    gudhi's cubical complex dereferences the first cell without a size check, so a grid with an empty axis
    kills the process (SIGSEGV) instead of raising; a NaN voxel is neither foreground nor background (as a
    filtration value it compares false with every level), so the Betti numbers would be those of an arbitrary
    mask.
    """
    if arr.size == 0:
        raise ValueError(f"{name} must have at least one voxel on every axis, got shape {arr.shape}.")
    if arr.dtype.kind == "f" and np.isnan(arr).any():
        raise ValueError(
            f"{name} must not contain NaN (neither foreground nor background), got {int(np.isnan(arr).sum())} "
            f"NaN of {arr.size} voxels, shape {arr.shape}."
        )


def _as_numpy_mask(mask, name: str) -> np.ndarray:
    if isinstance(mask, torch.Tensor):
        mask = mask.detach().cpu().numpy()
    arr = np.asarray(mask)
    if arr.ndim not in (2, 3):
        raise ValueError(f"{name} must be a 2D or 3D mask, got shape {arr.shape}.")
    _check_cells(arr, name)
    return arr != 0


def betti_numbers(mask, connectivity: str = "full") -> tuple[int, ...]:
    """Betti numbers of a binary mask.

    Args:
        mask: 2D ``(H, W)`` or 3D ``(X, Y, Z)`` array or tensor; non-zero is foreground.
        connectivity: ``"full"`` (8 / 26) or ``"face"`` (4 / 6) foreground connectivity.

    Returns:
        ``(b0, b1)`` in 2D, ``(b0, b1, b2)`` in 3D; all zero for a mask without foreground.

    Raises:
        ValueError: a mask that is not 2D or 3D, has no voxel (an axis of size 0) or holds NaN, or an unknown
            ``connectivity``.
        ModuleNotFoundError: gudhi is not installed (``pip install monai-igg[metrics]``).
    """
    if connectivity not in _CONNECTIVITY:
        raise ValueError(f"connectivity must be one of {_CONNECTIVITY}, got {connectivity!r}.")
    arr = _as_numpy_mask(mask, "mask")
    gudhi = _gudhi()
    filtration = np.where(arr, 0.0, 1.0)
    if connectivity == "full":
        complex_ = gudhi.CubicalComplex(top_dimensional_cells=filtration)
    else:
        complex_ = gudhi.CubicalComplex(vertices=filtration)
    complex_.compute_persistence(homology_coeff_field=2, min_persistence=-1.0)
    betti = complex_.persistent_betti_numbers(0.0, 0.0)
    betti = list(betti) + [0] * (arr.ndim - len(betti))  # gudhi may omit trailing dimensions of empty homology
    return tuple(int(b) for b in betti[: arr.ndim])


def _gudhi():
    try:
        import gudhi
    except ModuleNotFoundError as err:  # optional dependency of the metrics extra
        raise ModuleNotFoundError("betti numbers need gudhi: pip install 'monai-igg[metrics]'.") from err
    return gudhi


def persistent_betti_numbers(image, threshold: float, tolerance: float = 0.0,
                             connectivity: str = "full") -> tuple[int, ...]:
    """Betti numbers of the mask ``image >= threshold`` counting the features that persist over ``+- tolerance``.

    The rank of the map from the homology of ``{image >= threshold + tolerance}`` to that of
    ``{image >= threshold - tolerance}``: components, loops and cavities present at the higher level that are
    still distinct at the lower one. ``tolerance=0`` gives the Betti numbers of the thresholded mask.

    Args:
        image: 2D ``(H, W)`` or 3D ``(X, Y, Z)`` intensity array or tensor.
        threshold: the mask level.
        tolerance: half the range of levels a feature must persist over, ``>= 0``.
        connectivity: see :func:`betti_numbers`.

    Returns:
        ``(b0, b1)`` in 2D, ``(b0, b1, b2)`` in 3D.

    Raises:
        ValueError: an image that is not 2D or 3D, has no voxel (an axis of size 0) or holds NaN, a negative or
            non-finite ``tolerance``, an unknown ``connectivity``.
        TypeError: a complex image.
        ModuleNotFoundError: gudhi is not installed.
    """
    if connectivity not in _CONNECTIVITY:
        raise ValueError(f"connectivity must be one of {_CONNECTIVITY}, got {connectivity!r}.")
    if not (np.isfinite(tolerance) and tolerance >= 0) or not np.isfinite(threshold):
        raise ValueError(f"threshold must be finite and tolerance finite and >= 0, got {threshold}, {tolerance}.")
    arr = image.detach().cpu().numpy() if isinstance(image, torch.Tensor) else np.asarray(image)
    if arr.ndim not in (2, 3):
        raise ValueError(f"image must be 2D or 3D, got shape {arr.shape}.")
    if np.iscomplexobj(arr):  # the float64 cast below would drop the imaginary part without a word
        raise TypeError(f"image must be real, got dtype {arr.dtype}.")
    _check_cells(arr, "image")
    gudhi = _gudhi()
    filtration = -arr.astype(np.float64)  # super-level sets of the image are sub-level sets of its negative
    if connectivity == "full":
        complex_ = gudhi.CubicalComplex(top_dimensional_cells=filtration)
    else:
        complex_ = gudhi.CubicalComplex(vertices=filtration)
    complex_.compute_persistence(homology_coeff_field=2, min_persistence=-1.0)
    level, tol = float(threshold), float(tolerance)
    betti = complex_.persistent_betti_numbers(-level - tol, -level + tol)
    betti = list(betti) + [0] * (arr.ndim - len(betti))
    return tuple(int(b) for b in betti[: arr.ndim])


def _betti(x, connectivity: str, threshold: float | None, tolerance: float) -> tuple[int, ...]:
    if threshold is None:
        return betti_numbers(x, connectivity)
    return persistent_betti_numbers(x, threshold, tolerance, connectivity)


def frame_betti_numbers(frame_masks, spatial_dims: int, connectivity: str = "full", threshold: float | None = None,
                        tolerance: float = 0.0) -> np.ndarray:
    """Betti numbers of every mask in a stack.

    Args:
        frame_masks: ``(..., *S)`` masks with ``spatial_dims`` trailing spatial axes (intensity images when
            ``threshold`` is given).
        spatial_dims: 2 or 3.
        connectivity: see :func:`betti_numbers`.
        threshold, tolerance: score intensity images by :func:`persistent_betti_numbers` (None: masks).

    Returns:
        integer array ``(..., spatial_dims)``.

    Raises:
        ValueError: bad ``spatial_dims`` or too few axes, or a frame without voxels or with NaN (see
            :func:`betti_numbers`).
    """
    if spatial_dims not in (2, 3):
        raise ValueError(f"spatial_dims must be 2 or 3, got {spatial_dims!r}.")
    if isinstance(frame_masks, torch.Tensor):
        frame_masks = frame_masks.detach().cpu().numpy()
    arr = np.asarray(frame_masks)
    if arr.ndim < spatial_dims:
        raise ValueError(f"frame_masks must have at least {spatial_dims} axes, got shape {arr.shape}.")
    lead = arr.shape[: arr.ndim - spatial_dims]
    flat = arr.reshape(-1, *arr.shape[arr.ndim - spatial_dims :])
    out = np.array([_betti(m, connectivity, threshold, tolerance) for m in flat], dtype=np.int64)
    out = out.reshape(*lead, spatial_dims)
    return out


def topology_error_rate(frame_masks, template_mask, connectivity: str = "full", threshold: float | None = None,
                        tolerance: float = 0.0) -> float:
    """Fraction of frames whose Betti numbers differ from the template's.

    Args:
        frame_masks: ``(F, *S)`` or any ``(..., *S)`` stack of binary frame masks (or intensity frames with
            ``threshold``).
        template_mask: ``(*S)`` binary mask of the template (2D or 3D; sets the spatial dims), or its intensity
            image with ``threshold``.
        connectivity: see :func:`betti_numbers`.
        threshold, tolerance: compare the persistent Betti numbers of intensity images
            (:func:`persistent_betti_numbers`) instead of those of masks.

    Returns:
        a float in [0, 1].

    Raises:
        ValueError: spatial shapes differ, no frame is given, or a mask or image without voxels or with NaN.
    """
    template = (_as_numpy_mask(template_mask, "template_mask") if threshold is None
                else np.asarray(template_mask.detach().cpu().numpy() if isinstance(template_mask, torch.Tensor)
                                else template_mask, dtype=np.float64))
    if template.ndim not in (2, 3):
        raise ValueError(f"template_mask must be 2D or 3D, got shape {template.shape}.")
    arr = frame_masks.detach().cpu().numpy() if isinstance(frame_masks, torch.Tensor) else np.asarray(frame_masks)
    if arr.ndim < template.ndim or arr.shape[arr.ndim - template.ndim :] != template.shape:
        raise ValueError(
            f"frame_masks must end in the template's spatial shape {template.shape}, got shape {arr.shape}."
        )
    frames = frame_betti_numbers(arr, template.ndim, connectivity, threshold, tolerance).reshape(-1, template.ndim)
    if frames.shape[0] == 0:
        raise ValueError(f"frame_masks holds no frame, got shape {arr.shape}.")
    reference = np.asarray(_betti(template, connectivity, threshold, tolerance))
    return float((frames != reference).any(-1).mean())


class TopologyErrorMetric(CumulativeIterationMetric):
    """Cumulative topology errors of generated frames against their template (any generator, image based).

    ``metric(y_pred, y)``: ``y_pred`` frames ``(B, T+1, 1, *S)`` (or ``(B, T+1, *S)``), ``y`` the template
    ``(B, 1, *S)``; both are binarised as ``> threshold`` (pass masks with ``threshold=0.5``, or intensity
    images with a tissue threshold; with ``tolerance > 0`` the intensity images are compared by
    :func:`persistent_betti_numbers`). Buffers ``(B, T+1)`` values: 1 where a frame's Betti numbers differ from
    its template's, else 0; :meth:`aggregate` with ``"mean"`` gives the topology-error rate, ``"mean_batch"``
    the rate per frame.

    Args:
        threshold: foreground is ``> threshold``.
        tolerance: ``> 0``: count only the features that persist over ``threshold +- tolerance``.
        connectivity: see :func:`betti_numbers`.
        reduction: MONAI ``MetricReduction`` for :meth:`aggregate`.
        get_not_nans: also return the count of non-NaN values.

    Raises:
        ValueError: a non-finite or negative ``tolerance`` or an unknown ``connectivity``; when called, shapes
            that do not match, or NaN in ``y_pred`` or ``y``.
    """

    def __init__(
        self,
        threshold: float = 0.5,
        connectivity: str = "full",
        reduction: MetricReduction | str = MetricReduction.MEAN,
        get_not_nans: bool = False,
        tolerance: float = 0.0,
    ) -> None:
        super().__init__()
        if not (np.isfinite(tolerance) and tolerance >= 0):
            raise ValueError(f"tolerance must be finite and >= 0, got {tolerance}.")
        self.tolerance = float(tolerance)
        if connectivity not in _CONNECTIVITY:
            raise ValueError(f"connectivity must be one of {_CONNECTIVITY}, got {connectivity!r}.")
        self.threshold = float(threshold)
        self.connectivity = connectivity
        self.reduction = reduction
        self.get_not_nans = get_not_nans

    def _compute_tensor(self, y_pred: torch.Tensor, y: torch.Tensor | None = None, **kwargs) -> torch.Tensor:
        if y is None or not isinstance(y, torch.Tensor) or y.ndim not in (4, 5) or y.shape[1] != 1:
            shape = tuple(y.shape) if isinstance(y, torch.Tensor) else type(y).__name__
            raise ValueError(f"y (the template) must have shape (B, 1, *S) with 2 or 3 spatial dims, got {shape}.")
        spatial = tuple(y.shape[2:])
        frames = y_pred
        if frames.ndim == y.ndim + 1 and frames.shape[2] == 1:
            frames = frames.squeeze(2)
        if frames.ndim != y.ndim or frames.shape[0] != y.shape[0] or tuple(frames.shape[2:]) != spatial:
            raise ValueError(
                f"y_pred must have shape (B, T+1, 1, *S) or (B, T+1, *S) matching y {tuple(y.shape)}, "
                f"got {tuple(y_pred.shape)}."
            )
        for name, x in (("y_pred", frames), ("y", y)):
            # ``x > threshold`` is False at NaN: a NaN frame would be scored as background instead of refused
            if x.is_floating_point() and bool(torch.isnan(x).any()):
                raise ValueError(
                    f"{name} must not contain NaN, got {int(torch.isnan(x).sum())} NaN values, shape {tuple(x.shape)}."
                )
        dims = len(spatial)
        if self.tolerance > 0:
            kw = {"threshold": self.threshold, "tolerance": self.tolerance}
            betti = frame_betti_numbers(frames.float().cpu(), dims, self.connectivity, **kw)  # (B, T+1, dims)
            reference = frame_betti_numbers(y[:, 0].float().cpu(), dims, self.connectivity, **kw)  # (B, dims)
        else:
            betti = frame_betti_numbers((frames > self.threshold).cpu(), dims, self.connectivity)
            reference = frame_betti_numbers((y[:, 0] > self.threshold).cpu(), dims, self.connectivity)
        errors = (betti != reference[:, None]).any(-1)
        return torch.as_tensor(errors, dtype=torch.float32, device=y_pred.device)

    def aggregate(self, reduction: MetricReduction | str | None = None):
        """Reduce the buffered ``(B, T+1)`` errors with ``reduction`` (default: the constructor's)."""
        data = self.get_buffer()
        if not isinstance(data, torch.Tensor):
            raise ValueError(f"the data to aggregate must be a PyTorch Tensor, got {type(data)}.")
        f, not_nans = do_metric_reduction(data, reduction or self.reduction)
        return (f, not_nans) if self.get_not_nans else f
