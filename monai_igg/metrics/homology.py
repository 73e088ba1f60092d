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
"""

from __future__ import annotations

import numpy as np
import torch
from monai.metrics import CumulativeIterationMetric
from monai.metrics.utils import do_metric_reduction
from monai.utils import MetricReduction

__all__ = ["betti_numbers", "frame_betti_numbers", "topology_error_rate", "TopologyErrorMetric"]

_CONNECTIVITY = ("full", "face")


def _as_numpy_mask(mask, name: str) -> np.ndarray:
    if isinstance(mask, torch.Tensor):
        mask = mask.detach().cpu().numpy()
    arr = np.asarray(mask)
    if arr.ndim not in (2, 3):
        raise ValueError(f"{name} must be a 2D or 3D mask, got shape {arr.shape}.")
    return arr != 0


def betti_numbers(mask, connectivity: str = "full") -> tuple[int, ...]:
    """Betti numbers of a binary mask.

    Args:
        mask: 2D ``(H, W)`` or 3D ``(X, Y, Z)`` array or tensor; non-zero is foreground.
        connectivity: ``"full"`` (8 / 26) or ``"face"`` (4 / 6) foreground connectivity.

    Returns:
        ``(b0, b1)`` in 2D, ``(b0, b1, b2)`` in 3D; all zero for an empty mask.

    Raises:
        ValueError: a mask that is not 2D or 3D, or an unknown ``connectivity``.
        ModuleNotFoundError: gudhi is not installed (``pip install monai-igg[metrics]``).
    """
    if connectivity not in _CONNECTIVITY:
        raise ValueError(f"connectivity must be one of {_CONNECTIVITY}, got {connectivity!r}.")
    arr = _as_numpy_mask(mask, "mask")
    try:
        import gudhi
    except ModuleNotFoundError as err:  # optional dependency of the metrics extra
        raise ModuleNotFoundError("betti_numbers needs gudhi: pip install 'monai-igg[metrics]'.") from err
    filtration = np.where(arr, 0.0, 1.0)
    if connectivity == "full":
        complex_ = gudhi.CubicalComplex(top_dimensional_cells=filtration)
    else:
        complex_ = gudhi.CubicalComplex(vertices=filtration)
    complex_.compute_persistence(homology_coeff_field=2, min_persistence=-1.0)
    betti = complex_.persistent_betti_numbers(0.0, 0.0)
    betti = list(betti) + [0] * (arr.ndim - len(betti))  # gudhi may omit trailing dimensions of empty homology
    return tuple(int(b) for b in betti[: arr.ndim])


def frame_betti_numbers(frame_masks, spatial_dims: int, connectivity: str = "full") -> np.ndarray:
    """Betti numbers of every mask in a stack.

    Args:
        frame_masks: ``(..., *S)`` masks with ``spatial_dims`` trailing spatial axes.
        spatial_dims: 2 or 3.
        connectivity: see :func:`betti_numbers`.

    Returns:
        integer array ``(..., spatial_dims)``.

    Raises:
        ValueError: bad ``spatial_dims`` or too few axes.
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
    out = np.array([betti_numbers(m, connectivity) for m in flat], dtype=np.int64).reshape(*lead, spatial_dims)
    return out


def topology_error_rate(frame_masks, template_mask, connectivity: str = "full") -> float:
    """Fraction of frames whose Betti numbers differ from the template's.

    Args:
        frame_masks: ``(F, *S)`` or any ``(..., *S)`` stack of binary frame masks.
        template_mask: ``(*S)`` binary mask of the template (2D or 3D; sets the spatial dims).
        connectivity: see :func:`betti_numbers`.

    Returns:
        a float in [0, 1].

    Raises:
        ValueError: spatial shapes differ, or no frame is given.
    """
    template = _as_numpy_mask(template_mask, "template_mask")
    arr = frame_masks.detach().cpu().numpy() if isinstance(frame_masks, torch.Tensor) else np.asarray(frame_masks)
    if arr.ndim < template.ndim or arr.shape[arr.ndim - template.ndim :] != template.shape:
        raise ValueError(
            f"frame_masks must end in the template's spatial shape {template.shape}, got shape {arr.shape}."
        )
    frames = frame_betti_numbers(arr, template.ndim, connectivity).reshape(-1, template.ndim)
    if frames.shape[0] == 0:
        raise ValueError(f"frame_masks holds no frame, got shape {arr.shape}.")
    reference = np.asarray(betti_numbers(template, connectivity))
    return float((frames != reference).any(-1).mean())


class TopologyErrorMetric(CumulativeIterationMetric):
    """Cumulative topology errors of generated frames against their template (any generator, image based).

    ``metric(y_pred, y)``: ``y_pred`` frames ``(B, T+1, 1, *S)`` (or ``(B, T+1, *S)``), ``y`` the template
    ``(B, 1, *S)``; both are binarised as ``> threshold`` (pass masks with ``threshold=0.5``, or intensity
    images with a tissue threshold). Buffers ``(B, T+1)`` values: 1 where a frame's Betti numbers differ from
    its template's, else 0; :meth:`aggregate` with ``"mean"`` gives the topology-error rate, ``"mean_batch"``
    the rate per frame.

    Args:
        threshold: foreground is ``> threshold``.
        connectivity: see :func:`betti_numbers`.
        reduction: MONAI ``MetricReduction`` for :meth:`aggregate`.
        get_not_nans: also return the count of non-NaN values.
    """

    def __init__(
        self,
        threshold: float = 0.5,
        connectivity: str = "full",
        reduction: MetricReduction | str = MetricReduction.MEAN,
        get_not_nans: bool = False,
    ) -> None:
        super().__init__()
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
        dims = len(spatial)
        betti = frame_betti_numbers((frames > self.threshold).cpu(), dims, self.connectivity)  # (B, T+1, dims)
        reference = frame_betti_numbers((y[:, 0] > self.threshold).cpu(), dims, self.connectivity)  # (B, dims)
        errors = (betti != reference[:, None]).any(-1)
        return torch.as_tensor(errors, dtype=torch.float32, device=y_pred.device)

    def aggregate(self, reduction: MetricReduction | str | None = None):
        """Reduce the buffered ``(B, T+1)`` errors with ``reduction`` (default: the constructor's)."""
        data = self.get_buffer()
        if not isinstance(data, torch.Tensor):
            raise ValueError(f"the data to aggregate must be a PyTorch Tensor, got {type(data)}.")
        f, not_nans = do_metric_reduction(data, reduction or self.reduction)
        return (f, not_nans) if self.get_not_nans else f
