"""Stage-1 training engine of IGG: the NeurEPDiff autoencoder on MONAI / ignite engines.

The paper's schedule (Sec. 4.2): train encoder + decoder, then the latent geodesic operator,
then everything jointly, each for a number of epochs. :class:`Stage1Schedule` maps the global
epoch to a stage; :class:`Stage1Trainer` (a MONAI ``SupervisedTrainer`` with MONAI's
iteration, its events and gradient accumulation; :class:`Stage1Inferer` picks the stage's forward pass)
switches ``requires_grad`` at every epoch start and computes the stage's terms of
:class:`~monai_igg.losses.stage1.Stage1Loss`:

============== ============================== ========================================== =========================
stage          trainable                      deformation used for the image term        loss terms
============== ============================== ========================================== =========================
autoencoder    encoder, decoder               EPDiff shot from ``D(z0)`` (differentiable)  similarity + energy
propagator     propagator (enc./dec. frozen)  --                                          eta * geodesic
joint          all                            EPDiff shot from ``D(z0)`` (or learned path)  all three
============== ============================== ========================================== =========================

One Adam optimiser holds all parameters (lr 5e-4, weight decay 1e-4 = the paper's ``Reg``, decoupled AdamW
form); frozen parameters get no gradient (``set_to_none``), so Adam leaves them and their moments untouched.
The stage is in the trainer's ``state_dict``, so MONAI's ``CheckpointSaver`` / ``CheckpointLoader`` restore
weights, optimiser, epoch and stage; :func:`build_stage1_trainer` resumes from the newest checkpoint.
Batches are dicts with ``"source"`` / ``"target"`` images ``(B, C, *S)``. Schedule and validation live in
:mod:`~monai_igg.engines.stage1_schedule` and :mod:`~monai_igg.engines.stage1_validation` (re-exported here).
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import ignite.distributed as idist
import torch
from ignite.engine import Engine, Events
from monai.engines import SupervisedTrainer
from monai.handlers import (
    LrScheduleHandler,
    StatsHandler,
    TensorBoardStatsHandler,
    ValidationHandler,
)

from monai_igg.engines.checkpoint import find_latest_checkpoint
from monai_igg.engines.common import (
    ConfigState,
    GradientClipHandler,
    attach_checkpointing,
    load_network_checkpoint,
    unwrap_network,
)
from monai_igg.engines.stage1_schedule import Stage1Schedule, cosine_per_stage_scheduler, set_stage_grads
from monai_igg.engines.stage1_validation import (
    PairPrepareBatch,
    Stage1Evaluator,
    build_stage1_evaluator,
    stage1_validation_metrics,
)
from monai_igg.losses.stage1 import Stage1Loss
from monai_igg.networks.autoencoder import BAND_METHODS, NeurEPDiffAutoencoder

__all__ = [
    "Stage1Schedule",
    "PairPrepareBatch",
    "Stage1Inferer",
    "Stage1Trainer",
    "Stage1Evaluator",
    "ModelConfig",
    "build_stage1_trainer",
    "build_stage1_evaluator",
    "cosine_per_stage_scheduler",
    "stage1_stats_handler",
    "loss_terms",
    "stage1_validation_metrics",
    "train_autoencoder",
    "latest_checkpoint",
    "load_autoencoder",
]

_LOSS_KEYS = ("loss", "similarity", "energy", "geodesic")

#: the ``Stateful`` storing the network's constructor arguments in checkpoints (shared with stage 2)
ModelConfig = ConfigState


def _unwrap(network: torch.nn.Module) -> NeurEPDiffAutoencoder:
    """The autoencoder inside a (Distributed)DataParallel wrapper, or the network itself."""
    return unwrap_network(network, NeurEPDiffAutoencoder)  # type: ignore[return-value]


class Stage1Inferer:
    """The forward pass of a stage-1 iteration: the network's paths that the stage's loss terms need.

    ============== ===========================================================================
    stage          call
    ============== ===========================================================================
    autoencoder    ``network(source, target, path="numerical", deform="final")`` (EPDiff shot from ``D(z0)``)
    propagator     ``network(source, target, path="both", deform=False)`` (no image term)
    joint          ``path="both"`` (``joint_registration="numerical"``) or ``path="latent"``, ``deform="final"``
    ============== ===========================================================================

    Args:
        shooting_method: EPDiff scheme of the numerical path; ``"flash"`` runs every pass on the band
            (``band=True``).
        joint_registration: ``"numerical"`` or ``"latent"``, see :class:`Stage1Trainer`.
        flow_downsample: the image term's flow on a grid this many times coarser (the network's ``forward``
            argument; 2 makes a 128^3 step several times cheaper, ``benchmarks/large_3d.py``).

    Raises:
        ValueError: an unknown ``joint_registration``, a ``flow_downsample`` below 1.
    """

    def __init__(self, shooting_method: str = "rk4", joint_registration: str = "numerical",
                 flow_downsample: int = 1) -> None:
        if joint_registration not in ("numerical", "latent"):
            raise ValueError(f"joint_registration must be 'numerical' or 'latent', got {joint_registration!r}.")
        if isinstance(flow_downsample, bool) or not isinstance(flow_downsample, int) or flow_downsample < 1:
            raise ValueError(f"flow_downsample must be an integer >= 1, got {flow_downsample!r}.")
        self.shooting_method = shooting_method
        self.joint_registration = joint_registration
        self.flow_downsample = flow_downsample

    def __call__(self, inputs: torch.Tensor, network: torch.nn.Module, target: torch.Tensor,
                 stage: str = "joint") -> dict:
        """Run ``network`` on sources ``inputs`` ``(B, C, *S)`` and targets ``(B, C, *S)``.

        Returns:
            the network's output dict (velocities ``(B, T+1, D, *S)`` and what the stage needs).
        """
        # FLASH keeps the whole pass on the decoder's band: full resolution only inside the flow
        kw = {"shooting_method": self.shooting_method, "band": self.shooting_method in BAND_METHODS}
        flow = {"flow_downsample": self.flow_downsample}
        if stage == "autoencoder":
            return network(inputs, target, path="numerical", deform="final", **kw, **flow)
        if stage == "propagator":
            # no image term: skip the flow integration and warping; the numerical path is the target
            return network(inputs, target, path="both", deform=False, **kw)
        if self.joint_registration == "numerical":
            return network(inputs, target, path="both", deform="final", **kw, **flow)
        # the image term reads phi_1^-1 only: no forward map, one warp
        return network(inputs, target, path="latent", band=kw["band"], deform="final", **flow)


class _StagePrepareBatch:
    """The trainer's ``prepare_batch``: ``(source, target)`` of the user's one, identity pairs appended where the
    stage has an image term, the target and stage as inferer arguments."""

    def __init__(self, trainer: Stage1Trainer, prepare_batch: Callable) -> None:
        self.trainer = trainer
        self.prepare_batch = prepare_batch

    def __call__(self, batchdata: Any, device: Any = None, non_blocking: bool = False, **kwargs: Any) -> tuple:
        source, target = self.prepare_batch(batchdata, device, non_blocking, **kwargs)[:2]
        stage = self.trainer.state.stage
        fraction = self.trainer.identity_fraction
        if fraction > 0 and stage != "propagator":
            k = math.ceil(fraction * source.shape[0])
            source, target = torch.cat([source, source[:k]]), torch.cat([target, source[:k]])
        return source, target, (target,), {"stage": stage}


class _StageLoss(torch.nn.Module):
    """The trainer's ``loss_function``: the stage's terms of a :class:`Stage1Loss`; the last terms are kept for
    the iteration's output."""

    def __init__(self, trainer: Stage1Trainer, loss: Stage1Loss) -> None:
        super().__init__()
        self.loss = loss
        self._trainer = [trainer]  # a list: not registered as a sub-module
        self.terms: dict = {}

    def forward(self, output: Mapping, target: torch.Tensor) -> torch.Tensor:
        self.terms = self.loss.terms(output, target, stage=self._trainer[0].state.stage)
        return self.terms["loss"].mean()


class Stage1Trainer(SupervisedTrainer):
    """MONAI ``SupervisedTrainer`` for the NeurEPDiff autoencoder with the three-stage schedule.

    The iteration is ``SupervisedTrainer``'s (its events ``FORWARD_COMPLETED``, ``LOSS_COMPLETED``,
    ``BACKWARD_COMPLETED``, ``MODEL_COMPLETED``, gradient accumulation and AMP): the stage picks the forward pass
    (:class:`Stage1Inferer`, given the target and stage by the trainer's ``prepare_batch``) and the terms of
    :class:`~monai_igg.losses.stage1.Stage1Loss`; ``requires_grad`` is switched at every epoch start.

    Args:
        device: torch device.
        train_data_loader: loader of dicts with ``source`` / ``target`` ``(B, C, *S)``.
        network: :class:`NeurEPDiffAutoencoder` (possibly wrapped in DataParallel / DDP; a DDP
            wrapper needs ``find_unused_parameters=True`` because stages use parts of the model).
        optimizer: optimiser over all network parameters.
        loss_function: :class:`Stage1Loss`.
        schedule: :class:`Stage1Schedule` (or its constructor argument).
        max_epochs: epochs of the run (None: the schedule's total); fewer cut the schedule, more continue its
            last stage.
        shooting_method: EPDiff scheme of the numerical path (image term and geodesic target).
        joint_registration: deformation of the image term in the "joint" stage: ``"numerical"``
            (default; the EPDiff flow of the decoded v0, the paper's ``phi_1(theta_v)``, so the
            propagator is trained by the geodesic term only) or ``"latent"`` (the learned path; it
            lets registration bend the learned path away from the geodesic).
        prepare_batch: ``(batch, device, non_blocking) -> (source, target)``; default :class:`PairPrepareBatch`.
        inferer: default :class:`Stage1Inferer` (``shooting_method``, ``joint_registration``, ``flow_downsample``).
        flow_downsample: see :class:`Stage1Inferer` (used by the default inferer).
        identity_fraction: in stages with an image term, append ``ceil(identity_fraction * B)`` pairs ``(s, s)``
            of the batch's sources, whose optimum is ``v0 = 0``: without them ``E, D`` kept an offset (``|v0(s, s)|``
            about 3 voxels on the 64^2 quick cohort) that dominated the error of small changes.
        grad_clip: optional max gradient norm (:class:`~monai_igg.engines.common.GradientClipHandler`).
        kwargs: further ``SupervisedTrainer`` arguments (``train_handlers``, ``accumulation_steps``, ``amp``,
            ``epoch_length``, ...).

    ``engine.state.output`` is a one-item list (MONAI's decollated form, read by ``from_engine(["loss"], first=True)``,
    e.g. of ``--tracking mlflow``) of detached scalars: ``loss`` and the active ones of ``similarity``, ``energy``,
    ``geodesic``; ``engine.state.stage`` is the stage.

    Raises:
        ValueError: a network or loss of another type, an invalid schedule, ``identity_fraction`` outside [0, 1].
    """

    def __init__(
        self,
        device: str | torch.device,
        train_data_loader: Iterable,
        network: torch.nn.Module,
        optimizer: torch.optim.Optimizer,
        loss_function: Stage1Loss,
        schedule: Stage1Schedule | Sequence | Mapping,
        max_epochs: int | None = None,
        shooting_method: str = "rk4",
        joint_registration: str = "numerical",
        prepare_batch: Callable | None = None,
        inferer: Callable | None = None,
        identity_fraction: float = 0.0,
        grad_clip: float | None = None,
        flow_downsample: int = 1,
        **kwargs: Any,
    ) -> None:
        if not isinstance(loss_function, Stage1Loss):
            raise ValueError(f"loss_function must be a Stage1Loss, got {type(loss_function).__name__}.")
        _unwrap(network)
        if not 0.0 <= identity_fraction <= 1.0:
            raise ValueError(f"identity_fraction must be in [0, 1], got {identity_fraction}.")
        if max_epochs is not None and (isinstance(max_epochs, bool) or int(max_epochs) < 1):
            raise ValueError(f"max_epochs must be an integer >= 1, got {max_epochs!r}.")
        self.identity_fraction = float(identity_fraction)
        self.schedule = schedule if isinstance(schedule, Stage1Schedule) else Stage1Schedule(schedule)
        self.shooting_method = shooting_method
        self.joint_registration = joint_registration
        kwargs.setdefault("optim_set_to_none", True)
        super().__init__(
            device=device,
            max_epochs=self.schedule.total_epochs if max_epochs is None else int(max_epochs),
            train_data_loader=train_data_loader,
            network=network,
            optimizer=optimizer,
            loss_function=_StageLoss(self, loss_function),
            prepare_batch=_StagePrepareBatch(self, prepare_batch if prepare_batch is not None else PairPrepareBatch()),
            inferer=inferer if inferer is not None else Stage1Inferer(
                shooting_method, joint_registration, flow_downsample),
            decollate=False,
            **kwargs,
        )
        self.state.stage = self.schedule.stage_at(1)
        # "stage" travels with the trainer's state_dict, hence with every checkpoint.
        self._state_dict_user_keys.append("stage")
        self.add_event_handler(Events.EPOCH_STARTED, self._start_epoch)
        self.grad_clip = grad_clip
        if grad_clip is not None:
            GradientClipHandler(grad_clip).attach(self)

    @property
    def stage_loss(self) -> Stage1Loss:
        """The :class:`Stage1Loss` (``loss_function`` is its stage-aware wrapper)."""
        return self.loss_function.loss

    def _start_epoch(self, engine: Engine) -> None:
        stage = self.schedule.stage_at(engine.state.epoch)
        if stage != engine.state.stage:
            self.logger.info(f"epoch {engine.state.epoch}: stage {engine.state.stage!r} -> {stage!r}")
        engine.state.stage = stage
        set_stage_grads(_unwrap(self.network), stage)

    def _iteration(self, engine: Engine, batchdata: Mapping) -> dict:  # type: ignore[override]
        super()._iteration(engine, batchdata)
        terms = self.loss_function.terms
        # scalars only: the handlers log them, and the big tensors of the iteration are released
        engine.state.output = [{k: terms[k].detach().mean() for k in _LOSS_KEYS if k in terms}]
        return engine.state.output


def latest_checkpoint(checkpoint_dir: str | os.PathLike) -> Path | None:
    """Newest checkpoint in a folder that loads (``*epoch=N.pt`` by N, or a newer ``*final*.pt``), or None.

    An unreadable (truncated, corrupt) newer file is skipped with a warning naming it; see
    :func:`monai_igg.engines.checkpoint.find_latest_checkpoint`.
    """
    return find_latest_checkpoint(checkpoint_dir)


def loss_terms(output: Any) -> dict[str, float]:
    """The scalar loss terms of a stage-1 iteration output (``output_transform`` of the logging handlers)."""
    if isinstance(output, Sequence) and output and isinstance(output[0], Mapping):
        output = output[0]
    if isinstance(output, Mapping):
        return {k: float(v) for k, v in output.items() if k in _LOSS_KEYS}
    return {}


def stage1_stats_handler(log_every: int = 0, name: str = "Stage1Trainer") -> StatsHandler:
    """The ``StatsHandler`` of stage 1: the loss terms and the stage, every ``log_every`` iterations (0: epochs)."""
    return StatsHandler(
        iteration_log=(lambda engine, event: event % log_every == 0) if log_every > 0 else False,
        output_transform=loss_terms, state_attributes=["stage"], name=name,
    )


def build_stage1_trainer(
    network: torch.nn.Module,
    train_loader: Iterable,
    device: str | torch.device = "cpu",
    max_epochs: int | None = None,
    optimizer: torch.optim.Optimizer | None = None,
    loss_function: Stage1Loss | None = None,
    train_handlers: Sequence | None = None,
    val_loader: Iterable | None = None,
    val_interval: int = 1,
    checkpoint_dir: str | os.PathLike | None = None,
    checkpoint_interval: int = 1,
    n_saved: int | None = None,
    resume: bool | str | os.PathLike = True,
    tensorboard_dir: str | os.PathLike | None = None,
    grad_clip: float | None = None,
    accumulation_steps: int = 1,
    amp: bool = False,
    progress: bool = True,
    inferer: Callable | None = None,
    autoencoder_epochs: int = 1,
    propagator_epochs: int = 1,
    joint_epochs: int = 1,
    schedule: Sequence | Mapping | None = None,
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
    flow_downsample: int = 1,
    data_range: float = 1.0,
    ssim_win_size: int = 7,
    log_every: int = 0,
    source_key: str = "source",
    target_key: str = "target",
) -> Stage1Trainer:
    """Build the stage-1 trainer with checkpointing, resume, validation and logging.

    The first arguments (up to ``progress``) are those of :func:`~monai_igg.engines.stage2.build_stage2_trainer`.

    Args:
        network: the autoencoder (possibly DDP-wrapped; moved to ``device`` here).
        train_loader: iterable of dict batches with ``source_key`` / ``target_key`` images ``(B, C, *S)``.
        device: torch device.
        max_epochs: epochs of the run (None: the schedule's total); see :class:`Stage1Trainer`.
        optimizer: default ``torch.optim.AdamW(lr, weight_decay)`` over ``network.parameters()``.
        loss_function: a :class:`Stage1Loss`; built from ``sigma``, ``energy_weight``, ``eta``,
            ``mse_weight``, ``relative_weight``, ``shooting_method`` and the network's metric if None.
        train_handlers: the trainer's handlers (default: :func:`stage1_stats_handler` of ``log_every``); an
            ``LrScheduleHandler`` among them has its scheduler saved in the checkpoints.
        val_loader: optional validation loader; runs :func:`build_stage1_evaluator` every
            ``val_interval`` epochs (``ValidationHandler``); the evaluator is ``trainer.evaluator``.
        checkpoint_dir: folder for the checkpoints (network, optimizer, trainer state incl. epoch and stage,
            model config, learning-rate schedulers) every ``checkpoint_interval`` epochs, keeping ``n_saved``
            (None: all); a final checkpoint is written too.
        resume: see :func:`~monai_igg.engines.common.attach_checkpointing` (True: the newest readable checkpoint
            of ``checkpoint_dir``; a folder or a file; False). Newer unreadable files are skipped with a warning.
        tensorboard_dir: if given, ``TensorBoardStatsHandler`` writes the loss terms and validation metrics there.
        grad_clip: max gradient norm (None: no clipping).
        accumulation_steps, amp: as for ``SupervisedTrainer``.
        progress: ignite ``ProgressBar`` with the loss terms and ETA.
        inferer: the forward pass (default :class:`Stage1Inferer` of ``shooting_method`` and ``joint_registration``).
        autoencoder_epochs, propagator_epochs, joint_epochs: epochs per stage (paper: 2000 each),
            used when ``schedule`` is None.
        schedule: explicit ``[(stage, epochs), ...]`` (e.g. alternating stages), overrides the above.
        joint_registration: see :class:`Stage1Trainer`.
        lr, weight_decay: Adam hyper-parameters (paper: 5e-4, 1e-4), used if ``optimizer`` is None;
            the weight decay is decoupled (``torch.optim.AdamW``), see the comment in the code.
        lr_schedule, lr_min_factor: ``None`` (constant learning rate) or ``"cosine_per_stage"``
            (:func:`cosine_per_stage_scheduler`, per iteration through MONAI's ``LrScheduleHandler``).
        identity_fraction: identity pairs ``(s, s)`` appended per batch; see :class:`Stage1Trainer`.
        flow_downsample: the image term's flow on a coarser grid; see :class:`Stage1Inferer`.
        data_range, ssim_win_size: SSIM settings of the validation.
        log_every: iterations between log lines of the default ``StatsHandler`` (0: epoch summaries only).
        source_key, target_key: batch keys.

    Returns:
        :class:`Stage1Trainer`; call ``trainer.run()``.

    Raises:
        ValueError: invalid schedule, intervals < 1, wrong network or loss types, an unreadable resume file.
    """
    if val_interval < 1 or checkpoint_interval < 1:
        raise ValueError(
            f"val_interval and checkpoint_interval must be >= 1, got {val_interval}, {checkpoint_interval}."
        )
    net = _unwrap(network)
    network = network.to(device)
    default = [("autoencoder", autoencoder_epochs), ("propagator", propagator_epochs), ("joint", joint_epochs)]
    sched = Stage1Schedule(schedule if schedule is not None else default)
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
    handlers: list = list(train_handlers) if train_handlers is not None else [stage1_stats_handler(log_every)]
    if lr_schedule is not None:
        try:
            iters_per_epoch = len(train_loader)  # type: ignore[arg-type]
        except TypeError as e:
            raise ValueError("lr_schedule needs a train_loader with a length (iterations per epoch).") from e
        lr_scheduler = cosine_per_stage_scheduler(optimizer, sched, iters_per_epoch, lr_min_factor, lr_schedule)
        handlers.append(LrScheduleHandler(lr_scheduler, print_lr=False, epoch_level=False))
    evaluator = None
    if val_loader is not None:
        evaluator = build_stage1_evaluator(
            network, val_loader, device, shooting_method=shooting_method, data_range=data_range,
            ssim_win_size=ssim_win_size, source_key=source_key, target_key=target_key,
            # the summary of a multi-GPU validation is logged once, by rank 0
            val_handlers=[StatsHandler(iteration_log=False, name="Stage1Evaluator")] if idist.get_rank() == 0 else [],
        )
        handlers.append(ValidationHandler(interval=val_interval, validator=evaluator, epoch_level=True))
    if tensorboard_dir is not None:
        handlers.append(TensorBoardStatsHandler(log_dir=str(tensorboard_dir), output_transform=loss_terms))
    trainer = Stage1Trainer(
        device=device,
        train_data_loader=train_loader,
        network=network,
        optimizer=optimizer,
        loss_function=loss_function,
        schedule=sched,
        max_epochs=max_epochs,
        shooting_method=shooting_method,
        joint_registration=joint_registration,
        prepare_batch=PairPrepareBatch(source_key, target_key),
        inferer=inferer,
        identity_fraction=identity_fraction,
        flow_downsample=flow_downsample,
        grad_clip=grad_clip,
        train_handlers=handlers,
        accumulation_steps=accumulation_steps,
        amp=amp,
    )
    trainer.evaluator = evaluator
    if tensorboard_dir is not None and evaluator is not None:
        TensorBoardStatsHandler(
            log_dir=str(tensorboard_dir), iteration_log=False, output_transform=lambda x: None,
            global_epoch_transform=lambda _: trainer.state.epoch,
        ).attach(evaluator)
    attach_checkpointing(trainer, network, optimizer, checkpoint_dir, checkpoint_interval, n_saved, resume,
                         handlers=handlers, map_location=device)
    if progress:
        from ignite.handlers import ProgressBar

        ProgressBar(persist=False).attach(trainer, output_transform=loss_terms)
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


def _stage2_hint(state: Mapping, config: Any) -> str:
    looks_stage2 = "ema" in state or (isinstance(config, Mapping) and "num_train_timesteps" in config)
    return " It looks like a stage-2 (diffusion) checkpoint: pass it as the diffusion file." if looks_stage2 else ""


def load_autoencoder(
    checkpoint: str | os.PathLike, map_location: str | torch.device = "cpu"
) -> NeurEPDiffAutoencoder:
    """Rebuild a trained :class:`NeurEPDiffAutoencoder` from a stage-1 checkpoint file.

    Args:
        checkpoint: a file written by the trainer's ``CheckpointSaver`` (``config`` + ``network``), or an
            exported model.
        map_location: device for the weights.

    Returns:
        the model on ``map_location``.

    Raises:
        FileNotFoundError: missing file.
        ValueError: the file is truncated, corrupt or not a plain-tensor checkpoint, lacks the ``config`` /
            ``network`` entries, or belongs to another model (e.g. a stage-2 diffusion checkpoint); the message
            names the file.
    """
    return load_network_checkpoint(  # type: ignore[return-value]
        checkpoint, NeurEPDiffAutoencoder, "stage-1 (autoencoder) checkpoint", map_location=map_location,
        foreign_hint=_stage2_hint,
    )
