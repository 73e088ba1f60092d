"""The stage schedule of stage 1 (paper Sec. 4.2) and what follows from it: which parameters train in a stage
(:func:`set_stage_grads`) and the per-stage cosine learning rate (:func:`cosine_per_stage_scheduler`)."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import torch

from monai_igg.losses.stage1 import STAGES

__all__ = ["Stage1Schedule", "set_stage_grads", "cosine_per_stage_scheduler"]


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


def set_stage_grads(network: torch.nn.Module, stage: str) -> None:
    """Make the encoder and decoder trainable in the autoencoder and joint stages, the propagator in the
    propagator and joint stages (``requires_grad``); ``network`` is the unwrapped autoencoder."""
    ae_trainable = stage in ("autoencoder", "joint")
    prop_trainable = stage in ("propagator", "joint")
    for p in list(network.encoder.parameters()) + list(network.decoder.parameters()):
        p.requires_grad_(ae_trainable)
    for p in network.propagator.parameters():
        p.requires_grad_(prop_trainable)


def cosine_per_stage_scheduler(
    optimizer: torch.optim.Optimizer,
    schedule: Stage1Schedule | Sequence | Mapping,
    iterations_per_epoch: int,
    lr_min_factor: float = 0.05,
    kind: str | None = "cosine_per_stage",
) -> torch.optim.lr_scheduler.LambdaLR | None:
    """The per-iteration learning-rate schedule of stage 1 (for a ``LrScheduleHandler(epoch_level=False)``).

    Within every stage of ``schedule`` the learning rate falls from the optimiser's ``lr`` to
    ``lr_min_factor * lr`` along a half cosine (and restarts with the next stage), so that each stage ends
    converged rather than at the noise level of its largest steps (the amortised registration's invisible
    velocity components shrink only with small steps).

    Args:
        optimizer: the stage-1 optimiser.
        schedule: the stage schedule.
        iterations_per_epoch: loader length.
        lr_min_factor: final learning rate of a stage, as a fraction of ``lr``, in (0, 1].
        kind: ``"cosine_per_stage"``, or None for no scheduler (a constant learning rate).

    Returns:
        a ``LambdaLR``, or None when ``kind`` is None.

    Raises:
        ValueError: another ``kind`` or ``lr_min_factor`` outside (0, 1].
    """
    if kind is None:
        return None
    if kind != "cosine_per_stage":
        raise ValueError(f"lr_schedule must be None or 'cosine_per_stage', got {kind!r}.")
    if not 0.0 < lr_min_factor <= 1.0:
        raise ValueError(f"lr_min_factor must be in (0, 1], got {lr_min_factor}.")
    sched = schedule if isinstance(schedule, Stage1Schedule) else Stage1Schedule(schedule)

    def _factor(step: int) -> float:
        frac = sched.progress_in_stage(step / max(iterations_per_epoch, 1))
        return lr_min_factor + (1.0 - lr_min_factor) * 0.5 * (1.0 + math.cos(math.pi * frac))

    return torch.optim.lr_scheduler.LambdaLR(optimizer, _factor)
