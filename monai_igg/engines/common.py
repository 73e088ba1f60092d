"""What the stage-1 and stage-2 engines share.

- :func:`unwrap_network`: the network inside a ``DataParallel`` / ``DistributedDataParallel`` wrapper;
- :class:`ConfigState`: a ``Stateful`` that stores a network's constructor arguments in every checkpoint
  and refuses to load a checkpoint of another configuration;
- :func:`load_network_checkpoint`: rebuilds a network from a checkpoint file (``config`` + weights);
- :class:`EMAModel` and :class:`EMAUpdateHandler`: the exponential moving average of the weights, on
  ``torch.optim.swa_utils.AveragedModel``, updated after every optimiser step;
- :class:`GradientClipHandler`: gradient-norm clipping on ``IterationEvents.BACKWARD_COMPLETED``;
- :func:`attach_checkpointing`: ``CheckpointSaver`` (atomic) + ``CheckpointLoader`` for resume.

The newest-checkpoint lookup lives in :mod:`monai_igg.engines.checkpoint`.
"""

from __future__ import annotations

import copy
import logging
import os
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import torch
from ignite.engine import Engine
from monai.engines.utils import IterationEvents
from monai.handlers import CheckpointLoader, LrScheduleHandler
from torch import nn
from torch.optim.swa_utils import AveragedModel

from monai_igg.engines.checkpoint import AtomicCheckpointSaver, find_latest_checkpoint, load_checkpoint_file

__all__ = [
    "unwrap_network",
    "ConfigState",
    "load_network_checkpoint",
    "EMAModel",
    "EMAUpdateHandler",
    "GradientClipHandler",
    "will_step",
    "attach_checkpointing",
]

logger = logging.getLogger(__name__)


def unwrap_network(network: nn.Module, expected: type | tuple[type, ...] | None = None) -> nn.Module:
    """The module inside a (Distributed)DataParallel wrapper, or ``network`` itself.

    Args:
        network: a network, possibly wrapped.
        expected: the class(es) the unwrapped network must be an instance of (None: any module).

    Returns:
        the unwrapped network.

    Raises:
        ValueError: the unwrapped network is not an ``expected`` instance.
    """
    net = network.module if isinstance(network, (nn.DataParallel, nn.parallel.DistributedDataParallel)) else network
    if expected is not None and not isinstance(net, expected):
        names = expected.__name__ if isinstance(expected, type) else " or ".join(t.__name__ for t in expected)
        raise ValueError(f"network must be a {names} (optionally wrapped), got {type(net).__name__}.")
    return net


class ConfigState:
    """Lets ``CheckpointSaver`` store a network's constructor arguments (``network.config``).

    ``load_state_dict`` refuses a checkpoint that was written for a network of another configuration, so
    that a resume into the wrong architecture fails with a clear message before any weight is loaded.

    Args:
        network: a network with a ``config`` mapping (possibly wrapped).
    """

    def __init__(self, network: nn.Module) -> None:
        self.config = dict(unwrap_network(network).config)

    def state_dict(self) -> dict:
        return dict(self.config)

    def load_state_dict(self, state_dict: Mapping) -> None:
        if dict(state_dict) != self.config:
            raise ValueError(
                f"checkpoint was written for a model with config {dict(state_dict)}, "
                f"but this network has config {self.config}."
            )


def load_network_checkpoint(
    checkpoint: str | os.PathLike,
    network_class: Any,
    kind: str,
    map_location: str | torch.device = "cpu",
    weights: Callable[[Mapping], Mapping] | None = None,
    foreign_hint: Callable[[Mapping, Mapping], str] | None = None,
) -> nn.Module:
    """Rebuild ``network_class.from_config(state["config"])`` and load its weights from a checkpoint file.

    Args:
        checkpoint: a file with ``config`` and ``network`` entries (a training checkpoint or an exported model).
        network_class: class with a ``from_config`` constructor.
        kind: what the file is, for messages (e.g. ``"stage-1 (autoencoder) checkpoint"``).
        map_location: device of the weights.
        weights: picks the state dict to load from the file's entries (default: ``state["network"]``).
        foreign_hint: ``(state, config) -> str`` appended to the error of a config that does not fit
            (e.g. naming the other stage).

    Returns:
        the network on ``map_location``.

    Raises:
        FileNotFoundError: missing file.
        ValueError: a truncated, corrupt or non-plain-tensor file, missing ``config`` / ``network``, or weights
            that do not fit the configuration; the message names the file.
    """
    path = Path(checkpoint)
    state = load_checkpoint_file(path, map_location=map_location, kind=kind)
    if "config" not in state or "network" not in state:
        raise ValueError(f"'{path}' is not a {kind} with 'config' and 'network' entries (found {sorted(state)}).")
    config = state["config"]
    hint = foreign_hint(state, config) if foreign_hint is not None else ""
    name = network_class.__name__
    try:
        model = network_class.from_config(config)
    except (TypeError, ValueError, KeyError) as e:
        raise ValueError(f"'{path}' does not hold a {name} configuration ({e}).{hint}") from e
    try:
        model.load_state_dict(weights(state) if weights is not None else state["network"])
    except (RuntimeError, TypeError, AttributeError) as e:
        raise ValueError(f"the weights in '{path}' do not fit its {name} configuration: {e}") from e
    return model.to(map_location)


class EMAModel(AveragedModel):
    """Exponential moving average of a network's parameters, ``p_ema <- d p_ema + (1 - d) p``.

    A ``torch.optim.swa_utils.AveragedModel`` whose average starts at the initial weights (the first update
    already averages, as IGG always did) and whose decay at the ``n``-th update (0-based) is
    ``min(decay, (1 + n) / (10 + n))`` with ``warmup=True``, so that short runs are not dominated by the random
    initialisation. Buffers (e.g. the latent normalisation) are copied from the network, not averaged. The
    averaged copy stays in eval mode (no conditioning dropout). ``module`` is the averaged network; its
    ``state_dict`` keys are ``module.<name>`` plus ``n_averaged`` (checkpoints of the earlier
    ``ExponentialMovingAverage``, with ``num_updates`` / ``num_calls``, load too).

    Args:
        model: the network being trained (unwrapped).
        decay: target decay ``d`` in [0, 1).
        warmup: use the warm-up decay above.

    Raises:
        ValueError: ``decay`` outside [0, 1).
    """

    def __init__(self, model: nn.Module, decay: float = 0.999, warmup: bool = True) -> None:
        if not 0.0 <= decay < 1.0:
            raise ValueError(f"decay must be in [0, 1), got {decay}.")
        self.decay = float(decay)
        self.warmup = bool(warmup)
        super().__init__(model, avg_fn=self._average, use_buffers=False)
        # AveragedModel copies the model at its first update; IGG's average starts at the initial weights
        # instead, so the copy counts as the first averaged model and update n averages with weight 1 - d_n.
        self.n_averaged.fill_(1)
        self.module.eval()
        self.module.requires_grad_(False)

    @property
    def num_updates(self) -> int:
        """Number of updates so far."""
        return int(self.n_averaged) - 1

    def current_decay(self, num_updates: int | None = None) -> float:
        """Decay of the next update (or of update ``num_updates``, 0-based)."""
        n = self.num_updates if num_updates is None else int(num_updates)
        return min(self.decay, (1.0 + n) / (10.0 + n)) if self.warmup else self.decay

    def _average(self, averaged: torch.Tensor, current: torch.Tensor, num_averaged: torch.Tensor) -> torch.Tensor:
        # the decay of this update, read once per update (reading ``num_averaged`` per tensor would synchronise
        # a CUDA device once per parameter)
        return torch.lerp(averaged, current.to(averaged), 1.0 - self._update_decay)

    def update_parameters(self, model: nn.Module) -> None:
        self._update_decay = self.current_decay()
        super().update_parameters(model)

    @torch.no_grad()
    def update(self, model: nn.Module) -> None:
        """Move the average towards ``model``'s weights and copy its buffers.

        Raises:
            ValueError: ``model`` does not have the parameters of the averaged copy.
        """
        src = dict(model.named_parameters())
        for name, p in self.module.named_parameters():
            if name not in src or src[name].shape != p.shape:
                raise ValueError(f"model has no parameter {name!r} of shape {tuple(p.shape)}.")
        self.update_parameters(model)
        src_buf = dict(model.named_buffers())
        for name, b in self.module.named_buffers():
            if name in src_buf:
                b.copy_(src_buf[name])

    def train(self, mode: bool = True) -> EMAModel:
        super().train(mode)
        self.module.eval()  # the average is only ever evaluated
        return self

    def _load_from_state_dict(self, state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys,
                              error_msgs) -> None:
        legacy = prefix + "num_updates"
        if legacy in state_dict and prefix + "n_averaged" not in state_dict:
            # a checkpoint of the former ExponentialMovingAverage: same average, counted from 0
            state_dict[prefix + "n_averaged"] = state_dict.pop(legacy) + 1
            state_dict.pop(prefix + "num_calls", None)
        super()._load_from_state_dict(state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys,
                                      error_msgs)


def will_step(engine: Any) -> bool:
    """Whether the current iteration of a MONAI ``SupervisedTrainer`` ends with an optimiser step.

    Mirrors the trainer's gradient accumulation: with ``accumulation_steps = a`` the optimiser steps after every
    ``a``-th iteration of an epoch and after its last one.
    """
    acc = int(getattr(engine, "accumulation_steps", 1))
    if acc <= 1:
        return True
    epoch_length = engine.state.epoch_length
    if epoch_length is not None:
        local = (engine.state.iteration - 1) % epoch_length
        return (local + 1) % acc == 0 or (local + 1) == epoch_length
    return engine.state.iteration % acc == 0


class EMAUpdateHandler:
    """Updates an :class:`EMAModel` after every optimiser step of a trainer (``IterationEvents.MODEL_COMPLETED``).

    Args:
        ema: the average.
        network: the trained network (wrapped or not; the unwrapped module is averaged).
    """

    def __init__(self, ema: EMAModel, network: nn.Module) -> None:
        self.ema = ema
        self.network = network

    def attach(self, engine: Engine) -> None:
        engine.add_event_handler(IterationEvents.MODEL_COMPLETED, self)

    def __call__(self, engine: Engine) -> None:
        if will_step(engine):
            self.ema.update(unwrap_network(self.network))


class GradientClipHandler:
    """Clips the gradient norm of a trainer's network before its optimiser step.

    Runs on ``IterationEvents.BACKWARD_COMPLETED``; under gradient accumulation only on the iterations that step
    (the accumulated gradient is clipped, not each micro-batch's). With AMP the gradients are unscaled first.

    Args:
        max_norm: maximum total norm (``torch.nn.utils.clip_grad_norm_``).
        norm_type: type of the norm.

    Raises:
        ValueError: ``max_norm <= 0``.
    """

    def __init__(self, max_norm: float, norm_type: float = 2.0) -> None:
        if not max_norm > 0:
            raise ValueError(f"max_norm must be > 0, got {max_norm}.")
        self.max_norm = float(max_norm)
        self.norm_type = float(norm_type)

    def attach(self, engine: Engine) -> None:
        engine.add_event_handler(IterationEvents.BACKWARD_COMPLETED, self)

    def __call__(self, engine: Any) -> None:
        if not will_step(engine):
            return
        if getattr(engine, "amp", False) and getattr(engine, "scaler", None) is not None:
            engine.scaler.unscale_(engine.optimizer)
        nn.utils.clip_grad_norm_(engine.network.parameters(), self.max_norm, norm_type=self.norm_type)


def _schedulers(handlers: Sequence[Any]) -> dict[str, Any]:
    found = [h.lr_scheduler for h in handlers if isinstance(h, LrScheduleHandler)]
    return {"lr_scheduler" if i == 0 else f"lr_scheduler_{i}": s for i, s in enumerate(found)}


def attach_checkpointing(
    trainer: Engine,
    network: nn.Module,
    optimizer: torch.optim.Optimizer,
    checkpoint_dir: str | os.PathLike | None,
    checkpoint_interval: int = 1,
    n_saved: int | None = None,
    resume: bool | str | os.PathLike = True,
    extra: Mapping[str, Any] | None = None,
    handlers: Sequence[Any] = (),
    map_location: str | torch.device = "cpu",
) -> Path | None:
    """Attach the checkpoint saver and the resume loader of a trainer.

    A checkpoint holds ``config`` (:class:`ConfigState`), ``network`` (unwrapped), ``optimizer``, ``trainer``
    (epoch, iteration and the trainer's own state keys), the scheduler of every ``LrScheduleHandler`` in
    ``handlers`` and ``extra`` (e.g. the EMA).

    Args:
        trainer: the trainer.
        network: its network (possibly wrapped).
        optimizer: its optimiser.
        checkpoint_dir: where ``checkpoint_epoch=N.pt`` / ``checkpoint_final.pt`` are written (None: not saved).
        checkpoint_interval: save every N epochs.
        n_saved: keep the newest N epoch files (None: all).
        resume: ``True``: restore the newest readable checkpoint of ``checkpoint_dir`` (if any); ``False``: start
            afresh; a folder (an existing one, or a path without suffix): its newest readable checkpoint if there is
            one (e.g. ranks > 0, which do not save, read rank 0's folder); a file (``*.pt``): that file, which must
            load.
        extra: more ``Stateful`` entries.
        handlers: the trainer's handlers (for their learning-rate schedulers).
        map_location: device of the loaded tensors.

    Returns:
        the checkpoint resumed from, or None.

    Raises:
        ValueError: ``checkpoint_interval < 1``, or a resume file that is truncated, corrupt or lacks entries.
        FileNotFoundError: a resume file that does not exist.
    """
    if checkpoint_interval < 1:
        raise ValueError(f"checkpoint_interval must be >= 1, got {checkpoint_interval}.")
    net = unwrap_network(network)
    # "config" first: a checkpoint of another architecture fails with a clear ValueError before the weights
    state = {"config": ConfigState(net), "network": net, "optimizer": optimizer, "trainer": trainer,
             **_schedulers(handlers), **dict(extra or {})}
    path: Path | None = None
    if resume is True and checkpoint_dir is not None:
        path = find_latest_checkpoint(checkpoint_dir, required_keys=tuple(state))
    elif resume not in (True, False, None):
        target = Path(resume)  # type: ignore[arg-type]
        if target.is_dir() or not target.suffix:
            # a folder: on a first run (e.g. ranks > 0 reading rank 0's folder) it may not exist yet
            path = find_latest_checkpoint(target, required_keys=tuple(state)) if target.is_dir() else None
        else:
            # an explicit file gets no fallback, but a clear error instead of a torch / zip one at STARTED
            load_checkpoint_file(target, required_keys=tuple(state), kind="resume checkpoint")
            path = target
    if path is not None:
        # at STARTED, hence before the first EPOCH_STARTED (where stage 1 reads the restored epoch and stage)
        CheckpointLoader(load_path=str(path), load_dict=state, map_location=map_location).attach(trainer)
        logger.info("resuming from %s", path)
    if checkpoint_dir is not None:
        # atomic writes; the superseded file is removed only after the new one is complete
        AtomicCheckpointSaver(
            save_dir=str(checkpoint_dir), save_dict=copy.copy(state), save_interval=checkpoint_interval,
            n_saved=n_saved, epoch_level=True, save_final=True, final_filename="checkpoint_final.pt",
        ).attach(trainer)
    return path
