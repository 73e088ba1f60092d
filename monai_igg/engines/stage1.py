"""Stage-1 training engine of IGG: the NeurEPDiff autoencoder on MONAI / ignite engines.

The paper's schedule (Sec. 4.2): train encoder + decoder, then the latent geodesic operator,
then everything jointly, each for a number of epochs. :class:`Stage1Schedule` maps the global
epoch to a stage; :class:`Stage1Trainer` (a MONAI ``SupervisedTrainer`` with its own
``_iteration``) switches ``requires_grad`` at every epoch start and computes the stage's terms of
:class:`~monai_igg.losses.stage1.Stage1Loss`:

============== ============================== ========================================== =========================
stage          trainable                      deformation used for the image term        loss terms
============== ============================== ========================================== =========================
autoencoder    encoder, decoder               EPDiff shot from ``D(z0)`` (differentiable)  similarity + energy
propagator     propagator (enc./dec. frozen)  --                                          eta * geodesic
joint          all                            EPDiff shot from ``D(z0)`` (or learned path)  all three
============== ============================== ========================================== =========================

One Adam optimiser holds all parameters (lr 5e-4, weight decay 1e-4 = the paper's ``Reg``,
applied in the decoupled AdamW form);
frozen parameters get no gradient (``set_to_none``), so Adam leaves them and their moments
untouched. The stage is part of the trainer's ``state_dict`` (``engine.state.stage``), so MONAI's
``CheckpointSaver`` / ``CheckpointLoader`` save and restore weights, optimiser, epoch and stage;
:func:`build_stage1_trainer` resumes from the newest checkpoint in ``checkpoint_dir``.

Batches are dictionaries with ``"source"`` and ``"target"`` images ``(B, C, *S)``.
"""

from __future__ import annotations

import logging
import math
import operator
import os
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any, Callable

import torch
from ignite.engine import Engine, Events
from monai.engines import SupervisedEvaluator, SupervisedTrainer
from monai.handlers import (
    CheckpointLoader,
    IgniteMetricHandler,
    LrScheduleHandler,
    StatsHandler,
    TensorBoardStatsHandler,
    ValidationHandler,
)
from monai.metrics import SSIMMetric
from monai.utils import convert_to_tensor

from monai_igg.engines.checkpoint import AtomicCheckpointSaver, find_latest_checkpoint, load_checkpoint_file
from monai_igg.losses.stage1 import STAGES, Stage1Loss
from monai_igg.metrics.geodesic_error import GeodesicErrorMetric
from monai_igg.metrics.topology import TopologyMetric
from monai_igg.networks.autoencoder import NeurEPDiffAutoencoder

__all__ = [
    "Stage1Schedule",
    "PairPrepareBatch",
    "Stage1Trainer",
    "Stage1Evaluator",
    "ModelConfig",
    "build_stage1_trainer",
    "build_stage1_evaluator",
    "stage1_validation_metrics",
    "train_autoencoder",
    "latest_checkpoint",
    "load_autoencoder",
]

_LOSS_KEYS = ("loss", "similarity", "energy", "geodesic")


def _unwrap(network: torch.nn.Module) -> NeurEPDiffAutoencoder:
    """The autoencoder inside a (Distributed)DataParallel wrapper, or the network itself."""
    net = network.module if hasattr(network, "module") else network
    if not isinstance(net, NeurEPDiffAutoencoder):
        raise ValueError(f"network must be a NeurEPDiffAutoencoder (optionally wrapped), got {type(net).__name__}.")
    return net


class Stage1Schedule:
    """Ordered stages with epoch counts, e.g. ``[("autoencoder", 100), ("propagator", 100), ("joint", 100)]``.

    Stages may repeat (alternating encoder/decoder and propagator training as in the paper);
    entries with 0 epochs are skipped.

    Args:
        stages: sequence of ``(stage, epochs)`` pairs or a mapping ``stage -> epochs`` (in order).

    Raises:
        ValueError: unknown stage names, negative epochs, or no epochs at all.
    """

    def __init__(self, stages: Sequence[Sequence[Any]] | Mapping[str, int]) -> None:
        items = list(stages.items()) if isinstance(stages, Mapping) else [tuple(s) for s in stages]
        parsed = []
        for item in items:
            if len(item) != 2:
                raise ValueError(f"each schedule entry must be (stage, epochs), got {item!r}.")
            name, epochs = item
            if name not in STAGES:
                raise ValueError(f"unknown stage {name!r} in schedule; expected one of {STAGES}.")
            if isinstance(epochs, bool) or not isinstance(epochs, int) or epochs < 0:
                raise ValueError(f"epochs of stage {name!r} must be an integer >= 0, got {epochs!r}.")
            if epochs > 0:
                parsed.append((str(name), int(epochs)))
        if not parsed:
            raise ValueError(f"the schedule needs at least one stage with epochs > 0, got {items!r}.")
        self.stages = parsed

    @property
    def total_epochs(self) -> int:
        return sum(e for _, e in self.stages)

    def stage_at(self, epoch: int) -> str:
        """Stage of the 1-based ``epoch`` (epochs past the end keep the last stage)."""
        end = 0
        for name, epochs in self.stages:
            end += epochs
            if epoch <= end:
                return name
        return self.stages[-1][0]

    def as_list(self) -> list[list]:
        return [[n, e] for n, e in self.stages]

    def progress_in_stage(self, epoch_fraction: float) -> float:
        """Fraction (0..1) of its stage that has passed at ``epoch_fraction`` epochs (0-based, fractional)."""
        start = 0
        for _, epochs in self.stages:
            if epoch_fraction < start + epochs:
                return (epoch_fraction - start) / epochs
            start += epochs
        return 1.0

    def __repr__(self) -> str:
        return f"Stage1Schedule({self.stages})"


class ModelConfig:
    """Stateful wrapper so that ``CheckpointSaver`` stores the network's constructor arguments.

    ``load_state_dict`` checks that a checkpoint belongs to a model of the same configuration.
    """

    def __init__(self, network: torch.nn.Module) -> None:
        self.config = dict(_unwrap(network).config)

    def state_dict(self) -> dict:
        return dict(self.config)

    def load_state_dict(self, state_dict: Mapping) -> None:
        if dict(state_dict) != self.config:
            raise ValueError(
                f"checkpoint was written for a model with config {dict(state_dict)}, "
                f"but this network has config {self.config}."
            )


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


def _set_stage_grads(network: NeurEPDiffAutoencoder, stage: str) -> None:
    ae_trainable = stage in ("autoencoder", "joint")
    prop_trainable = stage in ("propagator", "joint")
    for p in list(network.encoder.parameters()) + list(network.decoder.parameters()):
        p.requires_grad_(ae_trainable)
    for p in network.propagator.parameters():
        p.requires_grad_(prop_trainable)


class Stage1Trainer(SupervisedTrainer):
    """MONAI ``SupervisedTrainer`` for the NeurEPDiff autoencoder with the three-stage schedule.

    Args:
        device: torch device.
        train_data_loader: loader of dicts with ``source`` / ``target`` ``(B, C, *S)``.
        network: :class:`NeurEPDiffAutoencoder` (possibly wrapped in DataParallel / DDP; a DDP
            wrapper needs ``find_unused_parameters=True`` because stages use parts of the model).
        optimizer: optimiser over all network parameters.
        loss_function: :class:`Stage1Loss`.
        schedule: :class:`Stage1Schedule` (or its constructor argument); ``max_epochs`` is its total.
        shooting_method: EPDiff scheme of the numerical path (image term and geodesic target).
        joint_registration: deformation of the image term in the "joint" stage: ``"numerical"``
            (default; the EPDiff flow of the decoded v0, the paper's ``phi_1(theta_v)``, so the
            propagator is trained by the geodesic term only) or ``"latent"`` (the learned path; it
            lets registration bend the learned path away from the geodesic).
        prepare_batch: default :class:`PairPrepareBatch`.
        identity_fraction: in stages with an image term, append ``ceil(identity_fraction * B)`` pairs
            ``(s, s)`` of the batch's own sources. Their registration optimum is ``v0 = 0`` exactly, so they
            teach the amortised map ``E, D`` to return no velocity for no change; without them it kept an
            offset (``|v0(s, s)|`` about 3 voxels on the 64^2 quick cohort) that dominated the error of
            small changes.
        epoch_length, non_blocking, train_handlers, key_train_metric, additional_metrics,
            event_names, event_to_attr, to_kwargs: as for ``SupervisedTrainer``.

    The iteration output (``engine.state.output``) is a dict of detached scalars: ``loss`` and
    the active terms among ``similarity``, ``energy``, ``geodesic``; ``engine.state.stage`` is the stage.
    """

    def __init__(
        self,
        device: str | torch.device,
        train_data_loader: Iterable,
        network: torch.nn.Module,
        optimizer: torch.optim.Optimizer,
        loss_function: Stage1Loss,
        schedule: Stage1Schedule | Sequence | Mapping,
        shooting_method: str = "rk4",
        joint_registration: str = "numerical",
        prepare_batch: Callable | None = None,
        identity_fraction: float = 0.0,
        epoch_length: int | None = None,
        non_blocking: bool = False,
        train_handlers: Sequence | None = None,
        key_train_metric: dict | None = None,
        additional_metrics: dict | None = None,
        event_names: list | None = None,
        event_to_attr: dict | None = None,
        to_kwargs: dict | None = None,
    ) -> None:
        if not isinstance(loss_function, Stage1Loss):
            raise ValueError(f"loss_function must be a Stage1Loss, got {type(loss_function).__name__}.")
        _unwrap(network)
        if joint_registration not in ("numerical", "latent"):
            raise ValueError(f"joint_registration must be 'numerical' or 'latent', got {joint_registration!r}.")
        if not 0.0 <= identity_fraction <= 1.0:
            raise ValueError(f"identity_fraction must be in [0, 1], got {identity_fraction}.")
        self.identity_fraction = float(identity_fraction)
        self.schedule = schedule if isinstance(schedule, Stage1Schedule) else Stage1Schedule(schedule)
        self.shooting_method = shooting_method
        self.joint_registration = joint_registration
        super().__init__(
            device=device,
            max_epochs=self.schedule.total_epochs,
            train_data_loader=train_data_loader,
            network=network,
            optimizer=optimizer,
            loss_function=loss_function,
            epoch_length=epoch_length,
            non_blocking=non_blocking,
            prepare_batch=prepare_batch if prepare_batch is not None else PairPrepareBatch(),
            train_handlers=train_handlers,
            key_train_metric=key_train_metric,
            additional_metrics=additional_metrics,
            event_names=event_names,
            event_to_attr=event_to_attr,
            decollate=False,
            optim_set_to_none=True,
            to_kwargs=to_kwargs,
        )
        self.state.stage = self.schedule.stage_at(1)
        # "stage" travels with the trainer's state_dict, hence with every checkpoint.
        self._state_dict_user_keys.append("stage")
        self.add_event_handler(Events.EPOCH_STARTED, self._start_epoch)

    def _start_epoch(self, engine: Engine) -> None:
        stage = self.schedule.stage_at(engine.state.epoch)
        if stage != engine.state.stage:
            self.logger.info(f"epoch {engine.state.epoch}: stage {engine.state.stage!r} -> {stage!r}")
        engine.state.stage = stage
        _set_stage_grads(_unwrap(self.network), stage)

    def _iteration(self, engine: Engine, batchdata: Mapping) -> dict:  # type: ignore[override]
        if batchdata is None:
            raise ValueError("Must provide batch data for current iteration.")
        source, target = engine.prepare_batch(batchdata, engine.state.device, engine.non_blocking, **engine.to_kwargs)
        stage = engine.state.stage
        if self.identity_fraction > 0 and stage != "propagator":
            k = math.ceil(self.identity_fraction * source.shape[0])
            source, target = torch.cat([source, source[:k]]), torch.cat([target, source[:k]])
        engine.network.train()
        engine.optimizer.zero_grad(set_to_none=True)
        if stage == "autoencoder":
            out = engine.network(source, target, path="numerical", shooting_method=self.shooting_method)
        elif stage == "propagator":
            # no image term: skip the flow integration and warping; the numerical path is the target
            out = engine.network(source, target, path="both", deform=False, shooting_method=self.shooting_method)
        elif self.joint_registration == "numerical":
            out = engine.network(source, target, path="both", shooting_method=self.shooting_method)
        else:
            out = engine.network(source, target, path="latent")
        terms = engine.loss_function.terms(out, target, stage=stage)
        loss = terms["loss"].mean()
        loss.backward()
        engine.optimizer.step()
        return {k: terms[k].detach().mean() for k in _LOSS_KEYS if k in terms}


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


def latest_checkpoint(checkpoint_dir: str | os.PathLike) -> Path | None:
    """Newest checkpoint in a folder that loads (``*epoch=N.pt`` by N, or a newer ``*final*.pt``), or None.

    An unreadable (truncated, corrupt) newer file is skipped with a warning naming it; see
    :func:`monai_igg.engines.checkpoint.find_latest_checkpoint`.
    """
    return find_latest_checkpoint(checkpoint_dir)


def _scalar_terms(output: Any) -> dict:
    if isinstance(output, Mapping):
        return {k: float(v) for k, v in output.items() if k in _LOSS_KEYS}
    return {}


def build_stage1_trainer(
    network: NeurEPDiffAutoencoder,
    train_loader: Iterable,
    device: str | torch.device = "cpu",
    autoencoder_epochs: int = 1,
    propagator_epochs: int = 1,
    joint_epochs: int = 1,
    schedule: Sequence | Mapping | None = None,
    loss_function: Stage1Loss | None = None,
    sigma: float = 0.05,
    energy_weight: float = 0.5,
    eta: float = 100.0,
    mse_weight: float = 1.0,
    relative_weight: float = 0.0,
    shooting_method: str = "rk4",
    joint_registration: str = "numerical",
    lr: float = 5e-4,
    weight_decay: float = 1e-4,
    lr_schedule: str | None = None,
    lr_min_factor: float = 0.05,
    identity_fraction: float = 0.0,
    optimizer: torch.optim.Optimizer | None = None,
    val_loader: Iterable | None = None,
    val_interval: int = 1,
    data_range: float = 1.0,
    ssim_win_size: int = 7,
    checkpoint_dir: str | os.PathLike | None = None,
    checkpoint_interval: int = 1,
    n_saved: int | None = None,
    resume: bool = True,
    tensorboard_dir: str | os.PathLike | None = None,
    progress: bool = True,
    log_every: int = 0,
    source_key: str = "source",
    target_key: str = "target",
    extra_handlers: Sequence | None = None,
) -> Stage1Trainer:
    """Build the stage-1 trainer with MONAI handlers (plain function for bundle configs).

    Args:
        network: the autoencoder (moved to ``device`` here).
        train_loader: iterable of dict batches with ``source_key`` / ``target_key`` images ``(B, C, *S)``.
        device: torch device.
        autoencoder_epochs, propagator_epochs, joint_epochs: epochs per stage (paper: 2000 each),
            used when ``schedule`` is None.
        schedule: explicit ``[(stage, epochs), ...]`` (e.g. alternating stages), overrides the above.
        loss_function: a :class:`Stage1Loss`; built from ``sigma``, ``energy_weight``, ``eta``,
            ``mse_weight``, ``relative_weight``, ``shooting_method`` and the network's metric if None.
        joint_registration: see :class:`Stage1Trainer`.
        lr, weight_decay: Adam hyper-parameters (paper: 5e-4, 1e-4), used if ``optimizer`` is None;
            the weight decay is decoupled (``torch.optim.AdamW``), see the comment in the code.
        lr_schedule: ``None`` (constant learning rate) or ``"cosine_per_stage"``: within every stage of the
            schedule the learning rate falls from ``lr`` to ``lr_min_factor * lr`` along a half cosine (and
            restarts with the next stage), so that each stage ends converged rather than at the noise
            level of its largest steps (the amortised registration's invisible velocity components shrink
            only with small steps); per iteration, through MONAI's ``LrScheduleHandler``.
        lr_min_factor: final learning rate of a stage, as a fraction of ``lr``.
        identity_fraction: identity pairs ``(s, s)`` appended per batch; see :class:`Stage1Trainer`.
        optimizer: optional optimiser over ``network.parameters()``.
        val_loader: optional validation loader; runs :func:`build_stage1_evaluator` every
            ``val_interval`` epochs (``ValidationHandler``); the evaluator is ``trainer.evaluator``.
        data_range, ssim_win_size: SSIM settings of the validation.
        checkpoint_dir: folder for ``CheckpointSaver`` (network, optimizer, trainer state incl. epoch
            and stage, model config) every ``checkpoint_interval`` epochs, keeping ``n_saved``
            (None: all); a final checkpoint is written too.
        resume: load the newest readable checkpoint in ``checkpoint_dir`` at start (``CheckpointLoader``);
            newer unreadable files are skipped with a warning (see :func:`latest_checkpoint`).
        tensorboard_dir: if given, ``TensorBoardStatsHandler`` writes the loss terms there.
        progress: ignite ``ProgressBar`` with the loss terms and ETA.
        log_every: ``StatsHandler`` logs every N iterations (0: epoch summaries only).
        source_key, target_key: batch keys.
        extra_handlers: more handlers appended to the trainer's.

    Returns:
        :class:`Stage1Trainer`; call ``trainer.run()``.

    Raises:
        ValueError: invalid schedule, intervals < 1, wrong network or loss types.
    """
    if val_interval < 1 or checkpoint_interval < 1:
        raise ValueError(
            f"val_interval and checkpoint_interval must be >= 1, got {val_interval}, {checkpoint_interval}."
        )
    net = _unwrap(network)
    network = network.to(device)
    sched = Stage1Schedule(
        schedule
        if schedule is not None
        else [("autoencoder", autoencoder_epochs), ("propagator", propagator_epochs), ("joint", joint_epochs)]
    )
    if loss_function is None:
        loss_function = Stage1Loss(
            net.metric, sigma=sigma, energy_weight=energy_weight, eta=eta, geodesic_method=shooting_method,
            mse_weight=mse_weight, relative_weight=relative_weight,
        )
    if optimizer is None:
        # Adam with *decoupled* weight decay (AdamW): with Adam's coupled L2 the regularisation
        # competes with the loss gradient, so its strength would depend on the loss scale (the
        # per-voxel normalised losses here are small), and it collapses the decoder to v = 0.
        optimizer = torch.optim.AdamW(network.parameters(), lr=lr, weight_decay=weight_decay)
    prepare = PairPrepareBatch(source_key, target_key)

    handlers: list = []
    lr_scheduler = None
    if lr_schedule is not None:
        if lr_schedule != "cosine_per_stage":
            raise ValueError(f"lr_schedule must be None or 'cosine_per_stage', got {lr_schedule!r}.")
        if not 0.0 < lr_min_factor <= 1.0:
            raise ValueError(f"lr_min_factor must be in (0, 1], got {lr_min_factor}.")
        try:
            iters_per_epoch = len(train_loader)  # type: ignore[arg-type]
        except TypeError as e:
            raise ValueError("lr_schedule needs a train_loader with a length (iterations per epoch).") from e

        def _factor(step: int) -> float:
            frac = sched.progress_in_stage(step / max(iters_per_epoch, 1))
            return lr_min_factor + (1.0 - lr_min_factor) * 0.5 * (1.0 + math.cos(math.pi * frac))

        lr_scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, _factor)
        handlers.append(LrScheduleHandler(lr_scheduler, print_lr=False, epoch_level=False))
    evaluator = None
    if val_loader is not None:
        evaluator = build_stage1_evaluator(
            network, val_loader, device, shooting_method=shooting_method, data_range=data_range,
            ssim_win_size=ssim_win_size, source_key=source_key, target_key=target_key,
            val_handlers=[StatsHandler(iteration_log=False, name="Stage1Evaluator")],
        )
        handlers.append(ValidationHandler(interval=val_interval, validator=evaluator, epoch_level=True))
    handlers.append(
        StatsHandler(
            iteration_log=(lambda engine, event: event % log_every == 0) if log_every > 0 else False,
            output_transform=_scalar_terms,
            state_attributes=["stage"],
            name="Stage1Trainer",
        )
    )
    if tensorboard_dir is not None:
        handlers.append(TensorBoardStatsHandler(log_dir=str(tensorboard_dir), output_transform=_scalar_terms))
        if evaluator is not None:
            TensorBoardStatsHandler(
                log_dir=str(tensorboard_dir), iteration_log=False, output_transform=lambda x: None,
                global_epoch_transform=lambda _: trainer.state.epoch,
            ).attach(evaluator)
    resume_from = (
        find_latest_checkpoint(checkpoint_dir, required_keys=("config", "network", "optimizer", "trainer"))
        if (checkpoint_dir is not None and resume)
        else None
    )
    load_dict: dict = {}
    if resume_from is not None:
        # "config" first: a checkpoint of another architecture fails with a clear ValueError
        load_dict.update({"config": ModelConfig(net), "network": net, "optimizer": optimizer})
        if lr_scheduler is not None:
            load_dict["lr_scheduler"] = lr_scheduler
        # First handler: it must run before anything else at STARTED and before the first epoch
        # sets the stage; the trainer joins load_dict once it exists (the loader keeps a reference).
        handlers.insert(0, CheckpointLoader(load_path=str(resume_from), load_dict=load_dict, map_location=device))
        logging.getLogger("Stage1Trainer").info(f"resuming from {resume_from}")
    if checkpoint_dir is not None:
        save_dict = {"network": net, "optimizer": optimizer, "config": ModelConfig(net)}
        if lr_scheduler is not None:
            save_dict["lr_scheduler"] = lr_scheduler
        # The trainer itself is added once it exists (below); CheckpointSaver only reads save_dict on save.
        # atomic writes, and the superseded file is removed only after the new one is complete
        saver = AtomicCheckpointSaver(
            save_dir=str(checkpoint_dir), save_dict=save_dict, save_interval=checkpoint_interval,
            n_saved=n_saved, save_final=True, final_filename="checkpoint_final.pt",
        )
        handlers.append(saver)
    if extra_handlers:
        handlers.extend(extra_handlers)

    trainer = Stage1Trainer(
        device=device,
        train_data_loader=train_loader,
        network=network,
        optimizer=optimizer,
        loss_function=loss_function,
        schedule=sched,
        shooting_method=shooting_method,
        joint_registration=joint_registration,
        prepare_batch=prepare,
        identity_fraction=identity_fraction,
        train_handlers=handlers,
    )
    trainer.evaluator = evaluator
    if checkpoint_dir is not None:
        save_dict["trainer"] = trainer
    if resume_from is not None:
        load_dict["trainer"] = trainer
    if progress:
        from ignite.handlers import ProgressBar

        ProgressBar(persist=False).attach(trainer, output_transform=_scalar_terms)
    return trainer


def train_autoencoder(network: NeurEPDiffAutoencoder, train_loader: Iterable, **kwargs) -> Stage1Trainer:
    """Build the stage-1 trainer (:func:`build_stage1_trainer`, same keyword arguments) and run it.

    Returns:
        the finished trainer (``trainer.network`` is the trained autoencoder, ``trainer.state``
        holds the last epoch, stage and, with validation, ``trainer.evaluator.state.metrics``).
    """
    trainer = build_stage1_trainer(network, train_loader, **kwargs)
    trainer.run()
    return trainer


def load_autoencoder(
    checkpoint: str | os.PathLike, map_location: str | torch.device = "cpu"
) -> NeurEPDiffAutoencoder:
    """Rebuild a trained :class:`NeurEPDiffAutoencoder` from a stage-1 checkpoint file.

    Args:
        checkpoint: a file written by the trainer's ``CheckpointSaver`` (``config`` + ``network``).
        map_location: device for the weights.

    Returns:
        the model on ``map_location``.

    Raises:
        FileNotFoundError: missing file.
        ValueError: the file is truncated, corrupt or not a plain-tensor checkpoint, lacks the ``config`` /
            ``network`` entries, or belongs to another model (e.g. a stage-2 diffusion checkpoint); the message
            names the file.
    """
    path = Path(checkpoint)
    state = load_checkpoint_file(path, map_location=map_location, kind="stage-1 (autoencoder) checkpoint")
    if "config" not in state or "network" not in state:
        raise ValueError(
            f"'{path}' is not a stage-1 checkpoint with 'config' and 'network' entries (found {sorted(state)})."
        )
    config = state["config"]
    looks_stage2 = "ema" in state or (isinstance(config, Mapping) and "num_train_timesteps" in config)
    hint = " It looks like a stage-2 (diffusion) checkpoint: pass it as the diffusion file." if looks_stage2 else ""
    try:
        model = NeurEPDiffAutoencoder.from_config(config)
    except (TypeError, ValueError, KeyError) as e:
        raise ValueError(f"'{path}' does not hold a NeurEPDiffAutoencoder configuration ({e}).{hint}") from e
    try:
        model.load_state_dict(state["network"])
    except (RuntimeError, TypeError, AttributeError) as e:
        raise ValueError(f"the weights in '{path}' do not fit its NeurEPDiffAutoencoder configuration: {e}") from e
    return model.to(map_location)
