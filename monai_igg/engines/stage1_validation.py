"""Validation of stage 1: :class:`PairPrepareBatch` (the pair batches of the trainer and the evaluator), the
:class:`Stage1Evaluator` of the learned latent geodesic against EPDiff and of the registration, and its metrics."""

from __future__ import annotations

import operator
from collections.abc import Callable, Iterable, Mapping, Sequence

import torch
from ignite.engine import Engine
from monai.engines import SupervisedEvaluator
from monai.handlers import IgniteMetricHandler
from monai.metrics import SSIMMetric
from monai.utils import convert_to_tensor

from monai_igg.engines.common import unwrap_network
from monai_igg.metrics.geodesic_error import GeodesicErrorMetric
from monai_igg.metrics.topology import TopologyMetric
from monai_igg.networks.autoencoder import NeurEPDiffAutoencoder

__all__ = ["PairPrepareBatch", "Stage1Evaluator", "stage1_validation_metrics", "build_stage1_evaluator"]


def _unwrap(network: torch.nn.Module) -> NeurEPDiffAutoencoder:
    return unwrap_network(network, NeurEPDiffAutoencoder)  # type: ignore[return-value]


class PairPrepareBatch:
    """``prepare_batch`` for MONAI engines: dict batch -> ``(source, target)`` tensors on ``device``.

    MetaTensors are converted to plain tensors (the geodesic core needs no metadata and FFTs on
    MetaTensors only add overhead).

    Args:
        source_key: key of the template images.
        target_key: key of the target images.
    """

    def __init__(self, source_key: str = "source", target_key: str = "target") -> None:
        self.source_key = source_key
        self.target_key = target_key

    def __call__(self, batchdata: Mapping, device=None, non_blocking: bool = False, **kwargs):
        if not isinstance(batchdata, Mapping):
            raise ValueError(f"batch must be a dict with keys {self.source_key!r}, {self.target_key!r}, "
                             f"got {type(batchdata).__name__}.")
        missing = [k for k in (self.source_key, self.target_key) if k not in batchdata]
        if missing:
            raise ValueError(f"batch is missing keys {missing}; it has keys {sorted(batchdata)}.")
        out = []
        for key in (self.source_key, self.target_key):
            x = convert_to_tensor(batchdata[key], track_meta=False)
            out.append(x.to(device=device, non_blocking=non_blocking, **kwargs).float())
        return tuple(out)


class Stage1Evaluator(SupervisedEvaluator):
    """Evaluator of the learned latent geodesic against EPDiff and of the registration.

    Each iteration runs the latent path ``D(G^t(E(s, f)))``, shoots the EPDiff reference from the
    decoded ``v0`` with the same T and integrates both. The output dict (for metric handlers'
    ``output_transform``) holds ``velocities``, ``reference`` (B, T+1, D, *S), ``phi``,
    ``reference_phi`` (B, T+1, D, *S), ``warped``, ``reference_warped`` (B, T+1, C, *S), ``source``,
    ``target`` (B, C, *S).

    Args:
        device, val_data_loader, network: as for ``SupervisedEvaluator``.
        shooting_method: EPDiff scheme of the reference.
        prepare_batch: default :class:`PairPrepareBatch`.
        key_val_metric, additional_metrics, val_handlers, metric_cmp_fn, epoch_length, non_blocking:
            as for ``SupervisedEvaluator``.
    """

    def __init__(
        self,
        device: str | torch.device,
        val_data_loader: Iterable,
        network: torch.nn.Module,
        shooting_method: str = "rk4",
        prepare_batch: Callable | None = None,
        key_val_metric: dict | None = None,
        additional_metrics: dict | None = None,
        metric_cmp_fn: Callable = operator.gt,
        val_handlers: Sequence | None = None,
        epoch_length: int | None = None,
        non_blocking: bool = False,
    ) -> None:
        _unwrap(network)
        self.shooting_method = shooting_method
        super().__init__(
            device=device,
            val_data_loader=val_data_loader,
            network=network,
            epoch_length=epoch_length,
            non_blocking=non_blocking,
            prepare_batch=prepare_batch if prepare_batch is not None else PairPrepareBatch(),
            key_val_metric=key_val_metric,
            additional_metrics=additional_metrics,
            metric_cmp_fn=metric_cmp_fn,
            val_handlers=val_handlers,
            decollate=False,
        )

    def _iteration(self, engine: Engine, batchdata: Mapping) -> dict:  # type: ignore[override]
        if batchdata is None:
            raise ValueError("Must provide batch data for current iteration.")
        source, target = engine.prepare_batch(batchdata, engine.state.device, engine.non_blocking, **engine.to_kwargs)
        net = _unwrap(engine.network)
        with engine.mode(engine.network):
            out = net(source, target, path="both", shooting_method=self.shooting_method)
            learned = net.flow(source, out["velocities"])
        return {
            "velocities": out["velocities"],
            "reference": out["numerical_velocities"],
            "phi": learned["phi"],
            "reference_phi": out["numerical_phi"],
            "warped": learned["warped"],
            "reference_warped": out["numerical_warped"],
            "source": source,
            "target": target,
        }


def _pick(a: str, b: str) -> Callable:
    def transform(output: Mapping) -> tuple:
        return output[a], output[b]

    return transform


def _pick_final_warped(output: Mapping) -> tuple:
    return output["warped"][:, -1], output["target"]


def _pick_phi(output: Mapping) -> tuple:
    return output["phi"], None


def stage1_validation_metrics(spatial_dims: int, data_range: float = 1.0, ssim_win_size: int = 7) -> dict:
    """Ignite metrics of :class:`Stage1Evaluator` (names are the keys of ``engine.state.metrics``).

    ``val_velocity_rel_l2`` (mean over steps 1..T and pairs), ``val_velocity_mae``,
    ``val_deformation_error`` (voxels), ``val_image_error``, ``val_ssim`` (warped source at t = 1 vs
    target), ``val_folding_fraction`` and ``val_detjac_min`` (mean over pairs of the minimum over
    the path).
    """
    return {
        "val_velocity_rel_l2": IgniteMetricHandler(
            GeodesicErrorMetric("velocity_relative_l2"), output_transform=_pick("velocities", "reference")
        ),
        "val_velocity_mae": IgniteMetricHandler(
            GeodesicErrorMetric("velocity_mae"), output_transform=_pick("velocities", "reference")
        ),
        "val_deformation_error": IgniteMetricHandler(
            GeodesicErrorMetric("deformation_error"), output_transform=_pick("phi", "reference_phi")
        ),
        "val_image_error": IgniteMetricHandler(
            GeodesicErrorMetric("image_error"), output_transform=_pick("warped", "reference_warped")
        ),
        "val_ssim": IgniteMetricHandler(
            SSIMMetric(spatial_dims=spatial_dims, data_range=data_range, win_size=ssim_win_size),
            output_transform=_pick_final_warped,
        ),
        "val_folding_fraction": IgniteMetricHandler(
            TopologyMetric("folding_fraction", sequence=True), output_transform=_pick_phi
        ),
        "val_detjac_min": IgniteMetricHandler(TopologyMetric("detjac_min", sequence=True), output_transform=_pick_phi),
    }


def build_stage1_evaluator(
    network: torch.nn.Module,
    val_loader: Iterable,
    device: str | torch.device = "cpu",
    shooting_method: str = "rk4",
    data_range: float = 1.0,
    ssim_win_size: int = 7,
    source_key: str = "source",
    target_key: str = "target",
    val_handlers: Sequence | None = None,
) -> Stage1Evaluator:
    """A :class:`Stage1Evaluator` with the metrics of :func:`stage1_validation_metrics`.

    The key metric is ``val_velocity_rel_l2`` (lower is better).
    """
    metrics = stage1_validation_metrics(_unwrap(network).spatial_dims, data_range, ssim_win_size)
    key = {"val_velocity_rel_l2": metrics.pop("val_velocity_rel_l2")}
    return Stage1Evaluator(
        device=device,
        val_data_loader=val_loader,
        network=network,
        shooting_method=shooting_method,
        prepare_batch=PairPrepareBatch(source_key, target_key),
        key_val_metric=key,
        additional_metrics=metrics,
        metric_cmp_fn=operator.lt,
        val_handlers=val_handlers,
    )
