"""Training sequences of the image-space baseline: the template deformed along each pair's numerical geodesic.

As in the paper, the VDM learns from image sequences made by deforming a pair's source along the EPDiff geodesic
of the pair, sampled at the same ``T`` as IGG: ``frame_k = source o phi_{k/T}^-1`` with ``phi`` integrated
(:func:`monai_igg.geodesic.integrate`) from ``shoot(v0)`` (:func:`monai_igg.geodesic.shoot`). Where the pair stores
its ground-truth ``v0`` (the simulated brain cohort, ``save_velocities``), that is the geodesic; where it does not
(plant label series) ``v0`` comes from LDDMM registration of source to target (:func:`monai_igg.geodesic.register`),
the "numerical EPDiff geodesic" of the pair.

- :class:`GeodesicFramesd`: a MONAI dictionary transform adding ``frames`` ``(T+1, C, *S)`` to an item;
- :func:`frame_dataset`: a :class:`~monai_igg.engines.latents.LatentDataset` of frame sequences with the pairs'
  texts and covariates, built by :func:`~monai_igg.engines.latents.compute_latents` with the identity
  :class:`~monai_igg.baselines.vdm.ImageSpaceCodec` and cached once on disk.
"""

from __future__ import annotations

import math
import os
import warnings
from collections.abc import Mapping, Sequence
from typing import Any

import torch
from monai.data import Dataset
from monai.transforms import MapTransform
from monai.utils import convert_to_tensor

from monai_igg.baselines.vdm import ImageSpaceCodec
from monai_igg.engines.latents import LatentDataset, compute_latents
from monai_igg.geodesic import (
    EnergyDriftWarning,
    FluidMetric,
    cfl_num_steps,
    energy_drift,
    integrate,
    register,
    shoot,
    warp,
)
from monai_igg.geodesic.registration_schedule import COURANT, COURANT_BY_METHOD
from monai_igg.networks.covariates import CovariateSpec

__all__ = ["geodesic_frames", "GeodesicFramesd", "frame_dataset", "FRAMES"]

#: key of the frame sequence added by :class:`GeodesicFramesd`
FRAMES = "frames"
#: largest factor by which a frame sequence's EPDiff path may change its (conserved) energy without a warning
FRAMES_ENERGY_TOLERANCE = 1.1



def geodesic_frames(source: torch.Tensor, v0: torch.Tensor, metric: FluidMetric, num_steps: int,
                    method: str = "rk4") -> torch.Tensor:
    """Deform ``source`` along the EPDiff geodesic shot from ``v0``.

    Args:
        source: templates ``(B, C, *S)``.
        v0: initial velocities ``(B, D, *S)`` in voxels, ``D = len(S)``.
        metric: the :class:`FluidMetric` of the geodesic.
        num_steps: T; the frames are at ``t_k = k / T``.
        method: EPDiff integrator of :func:`shoot`.

    Returns:
        ``(B, T+1, C, *S)``: ``source o phi_{t_k}^-1``; frame 0 is ``source`` exactly. The geodesic is
        integrated with ``r T`` steps: ``r`` the smallest integer that moves no voxel by more than the CFL
        limit of :func:`~monai_igg.geodesic.cfl_num_steps` per step.

    Warns:
        EnergyDriftWarning: the path changed its energy, which EPDiff conserves, by more than a factor
            :data:`FRAMES_ENERGY_TOLERANCE` (the frames follow the discrete path, not a geodesic).

    Raises:
        ValueError: batch or spatial sizes of ``source`` and ``v0`` differ, or the errors of :func:`shoot`.
    """
    if source.ndim != v0.ndim or source.shape[0] != v0.shape[0] or source.shape[2:] != v0.shape[2:]:
        raise ValueError(
            f"source (B, C, *S) and v0 (B, D, *S) must share B and S, got shapes {tuple(source.shape)} and "
            f"{tuple(v0.shape)}."
        )
    # T steps can be too few for a large v0 (a registered one): shoot with r T steps, r from the CFL rule of
    # ``register``, and keep every r-th map, so that the frames stay at t_k = k / T
    v0 = v0.to(source.dtype)
    t = int(num_steps)
    # (an unknown method fails in shoot, with its own message)
    r = max(1, math.ceil(cfl_num_steps(v0, COURANT_BY_METHOD.get(method, COURANT), min_steps=1) / t))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", EnergyDriftWarning)  # measured below, with a message about the frames
        vs = shoot(v0, metric, num_steps=t * r, method=method)
    drift = energy_drift(vs, metric)
    if drift > FRAMES_ENERGY_TOLERANCE:
        # more steps do not help here (measured on registered plant pairs: the drift stayed ~100x at 160 steps):
        # the momentum of a rough v0 steepens to the grid scale, which the discrete EPDiff does not conserve
        warnings.warn(f"geodesic_frames: the EPDiff path of a v0 (max |v0| = {float(v0.norm(dim=1).max()):.3g} "
                      f"voxels) changed its energy, which EPDiff conserves, by a factor {drift:.3g} over {t * r} "
                      "steps: its frames follow the discrete path, not a geodesic (v0 too rough for the metric).",
                      EnergyDriftWarning, stacklevel=2)
    _, phi_inv = integrate(vs, forward=False)
    phi_inv = phi_inv[:, ::r]
    b, f = phi_inv.shape[:2]
    src = source[:, None].expand(b, f, *source.shape[1:]).reshape(b * f, *source.shape[1:])
    frames = warp(src, phi_inv.reshape(b * f, *phi_inv.shape[2:])).reshape(b, f, *source.shape[1:])
    frames[:, 0] = source  # phi_0 = id: the template itself, not an interpolated copy
    return frames


class GeodesicFramesd(MapTransform):
    """Add the frame sequence ``frames`` ``(T+1, C, *S)`` of a longitudinal pair (see the module docstring).

    Args:
        metric: the :class:`FluidMetric` of the geodesics (the cohort's).
        num_steps: T, IGG's number of steps.
        method: EPDiff integrator.
        source_key, target_key, v0_key: item keys; ``v0`` ``(D, *S)`` is used when present.
        register_missing: register source to target (LDDMM) when the item has no ``v0``; False raises instead.
        register_kwargs: further :func:`monai_igg.geodesic.register` arguments (``sigma``, ``max_iter``, ``lr``).
        frames_key: the output key.

    Raises:
        KeyError: no ``v0`` and ``register_missing=False`` (naming the item's subject).
    """

    def __init__(self, metric: FluidMetric, num_steps: int, method: str = "rk4", source_key: str = "source",
                 target_key: str = "target", v0_key: str = "v0", register_missing: bool = True,
                 register_kwargs: Mapping[str, Any] | None = None, frames_key: str = FRAMES) -> None:
        super().__init__([source_key])
        self.metric, self.num_steps, self.method = metric, int(num_steps), method
        self.source_key, self.target_key, self.v0_key, self.frames_key = source_key, target_key, v0_key, frames_key
        self.register_missing = bool(register_missing)
        self.register_kwargs = dict(register_kwargs or {})

    def _v0(self, d: Mapping[str, Any], source: torch.Tensor) -> torch.Tensor:
        if d.get(self.v0_key) is not None:
            return convert_to_tensor(d[self.v0_key], track_meta=False).to(torch.float32)[None]
        if not self.register_missing:
            raise KeyError(f"item of subject {d.get('subject')!r} has no {self.v0_key!r} and register_missing=False.")
        target = convert_to_tensor(d[self.target_key], track_meta=False).to(torch.float32)[None]
        # register's own step rule (CFL), not IGG's T: a fixed T lets large displacements diverge
        res = register(source, target, self.metric, method=self.method, **self.register_kwargs)
        return res.v0

    def __call__(self, data: Mapping[str, Any]) -> dict[str, Any]:
        d = dict(data)
        source = convert_to_tensor(d[self.source_key], track_meta=False).to(torch.float32)[None]
        d[self.frames_key] = geodesic_frames(source, self._v0(d, source), self.metric, self.num_steps, self.method)[0]
        return d


def frame_dataset(
    dataset: Sequence[Mapping[str, Any]],
    metric: FluidMetric | Mapping[str, float],
    num_steps: int,
    text_encoder: Any = None,
    covariates: Sequence[CovariateSpec | Mapping] | None = None,
    method: str = "rk4",
    register_kwargs: Mapping[str, Any] | None = None,
    cache_file: str | os.PathLike | None = None,
    description: Any = None,
    patch_size: int = 1,
    batch_size: int = 8,
    progress: bool = False,
    residual: bool = False,
) -> LatentDataset:
    """The VDM's training set: frame sequences of ``dataset``'s pairs with their texts and covariates.

    Args:
        dataset: loaded longitudinal items (e.g. :class:`~monai_igg.data.LongitudinalDataset` with
            ``load_ground_truth=True``): ``source``, ``target``, ``text``, covariate keys, optional ``v0``.
        metric: the geodesics' :class:`FluidMetric` or its ``{"alpha", "gamma", "power"}``.
        num_steps: T (IGG's).
        text_encoder: encodes the texts once (None: null texts).
        covariates: the covariate specs of the model.
        method: EPDiff integrator.
        register_kwargs: LDDMM settings for pairs without ``v0``.
        cache_file: ``.pt`` cache (reused when it was made for the same metric, T, method and ``description``).
        description: identifies the data (e.g. the datalist and split) in the cache key.
        patch_size: the VDM's ``patch_size`` (the frames are stored patchified, see :class:`ImageSpaceCodec`).
        batch_size, progress: see :func:`compute_latents`.
        residual: store ``frame_k - source`` as the latents (the data of a ``residual`` VDM).

    Returns:
        a :class:`LatentDataset` whose ``latents`` are the patchified frames ``(N, T+1, C p^D, *S / p)`` (their
        change from the source for ``residual``),
        ``templates`` the sources ``(N, C, *S)`` and ``targets`` the frames ``(N, T+1, C, *S)`` (the pair's
        "target" of an image-space model is its sequence).

    Raises:
        ValueError: an empty dataset, or the errors of :class:`GeodesicFramesd`.
    """
    if not isinstance(metric, FluidMetric):
        metric = FluidMetric(**{k: float(metric[k]) for k in ("alpha", "gamma", "power")})
    first = dataset[0] if len(dataset) else None
    if first is None:
        raise ValueError("dataset is empty.")
    channels = int(first["source"].shape[0])
    codec = ImageSpaceCodec(channels, num_steps, patch_size=patch_size, description={
        "metric": {"alpha": metric.alpha, "gamma": metric.gamma, "power": metric.power}, "method": method,
        "register": dict(register_kwargs or {}), "data": description, "steps": "cfl multiple of T",
    }, residual=residual)
    data = _with_registered_v0([dict(it) for it in dataset], metric, num_steps, method, register_kwargs or {})
    xform = GeodesicFramesd(metric, num_steps, method=method, register_missing=False)
    frames = Dataset(data, transform=xform)
    return compute_latents(codec, frames, text_encoder=text_encoder, covariates=covariates, batch_size=batch_size,
                           target_key=FRAMES, cache_file=cache_file, progress=progress)


def _with_registered_v0(items: list[dict[str, Any]], metric: FluidMetric, num_steps: int, method: str,
                        register_kwargs: Mapping[str, Any], batch_size: int = 32) -> list[dict[str, Any]]:
    """Give the items without ``v0`` the LDDMM ``v0`` of source to target, registered in batches (one optimiser
    run per batch is much cheaper than one per pair)."""
    todo = [i for i, it in enumerate(items) if it.get("v0") is None]
    for start in range(0, len(todo), batch_size):
        idx = todo[start : start + batch_size]
        source, target = (torch.stack([convert_to_tensor(items[i][key], track_meta=False).to(torch.float32)
                                       for i in idx]) for key in ("source", "target"))
        res = register(source, target, metric, method=method, **dict(register_kwargs))  # its CFL step rule
        for j, i in enumerate(idx):
            items[i]["v0"] = res.v0[j]
    return items
