"""IGG stage 2: training the latent geodesic diffusion on latents of the frozen stage-1 autoencoder.

Pieces (all usable from MONAI bundle configs):

- :class:`LatentDiffusionPrepareBatch`: MONAI's ``DiffusionPrepareBatch`` for :class:`LatentDataset` batches:
  normalises the latents, draws the noise and the timesteps, returns the network's target (noise, velocity
  or sample) and the conditions (template, text embedding, covariates);
- :class:`IGGDiffusionInferer`: MONAI's ``DiffusionInferer`` whose call passes IGG's conditions;
- :class:`Stage2Trainer`: a MONAI ``SupervisedTrainer`` with those two, so the iteration is MONAI's (its
  events, gradient accumulation and AMP); the EMA of the weights (:class:`~monai_igg.engines.common.EMAModel`)
  is updated after every optimiser step and gradient clipping runs on ``IterationEvents.BACKWARD_COMPLETED``;
- :class:`~monai_igg.engines.stage2_validation.Stage2Evaluator` (re-exported): a MONAI ``SupervisedEvaluator``
  whose iteration *samples* a sequence per validation pair with the EMA weights and scores it: SSIM of the last
  frame against the real follow-up and the folded-voxel fraction;
- :func:`build_stage2_trainer`: the assembly with checkpointing, resume, validation and TensorBoard; it takes the
  argument set of :func:`~monai_igg.engines.stage1.build_stage1_trainer`.

The latents themselves are computed by :mod:`monai_igg.engines.latents` (names re-exported here).
"""

from __future__ import annotations

import logging
import os
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import ignite.distributed as idist
import torch
from monai.engines import SupervisedTrainer
from monai.engines.utils import DiffusionPrepareBatch
from monai.handlers import StatsHandler, TensorBoardStatsHandler, ValidationHandler
from monai.inferers import DiffusionInferer
from monai.utils import CommonKeys as Keys
from torch import nn
from torch.utils.data import DataLoader

from monai_igg.engines.checkpoint import find_latest_checkpoint
from monai_igg.engines.common import (
    EMAModel,
    EMAUpdateHandler,
    GradientClipHandler,
    attach_checkpointing,
    load_network_checkpoint,
    unwrap_network,
)
from monai_igg.engines.latents import (  # noqa: F401  (names of this module before latents.py existed)
    COVARIATES,
    LATENT,
    TARGET,
    TEMPLATE,
    TEXT,
    TEXT_MASK,
    TEXT_POOLED,
    TEXT_TOKENS,
    LatentDataset,
    _batch_conditions,
    _plain,
    _text_for,
    autoencoder_fingerprint,
    compute_latents,
    no_change_latent,
)
from monai_igg.engines.sampler import IGGSampler
from monai_igg.engines.stage2_validation import Stage2Evaluator
from monai_igg.networks.diffusion import LatentGeodesicDiffusion
from monai_igg.networks.guidance import build_scheduler
from monai_igg.networks.text import TextEmbedding

__all__ = [
    "LatentDiffusionPrepareBatch",
    "IGGDiffusionInferer",
    "Stage2Trainer",
    "Stage2Evaluator",
    "build_stage2_trainer",
    "find_last_checkpoint",
    "load_diffusion",
    "train_diffusion",
    "stage2_stats_handler",
]

logger = logging.getLogger(__name__)

def _unwrap(network: nn.Module) -> LatentGeodesicDiffusion:
    return unwrap_network(network, LatentGeodesicDiffusion)  # type: ignore[return-value]


def _stage1_hint(state: Mapping, config: Any) -> str:
    looks_stage1 = isinstance(config, Mapping) and "num_train_timesteps" not in config and (
        "fno_modes" in config or "metric" in config or "downsample" in config
    )
    return " It looks like a stage-1 (autoencoder) checkpoint: pass it as the autoencoder file." if looks_stage1 else ""


def load_diffusion(checkpoint: str | os.PathLike, map_location: torch.device | str = "cpu",
                   use_ema: bool = True, network_class: type = LatentGeodesicDiffusion) -> LatentGeodesicDiffusion:
    """Rebuild the diffusion network from a stage-2 checkpoint (``config`` + ``network`` [+ ``ema``]).

    Args:
        checkpoint: a file written by :func:`build_stage2_trainer`'s ``CheckpointSaver``, or an exported model
            (``config`` + ``network`` only).
        map_location: device of the weights.
        use_ema: load the EMA weights (those used for sampling) when the checkpoint has them.
        network_class: the :class:`LatentGeodesicDiffusion` (sub)class the file holds, rebuilt with its
            ``from_config`` (e.g. the image-space baseline :class:`monai_igg.baselines.VideoDiffusionBaseline`).

    Returns:
        the model on ``map_location``, in eval mode.

    Raises:
        FileNotFoundError: missing file.
        ValueError: the file is truncated, corrupt or not a plain-tensor checkpoint, lacks ``config`` /
            ``network``, or belongs to another model (e.g. a stage-1 autoencoder checkpoint); the message names
            the file.
    """

    def weights(state: Mapping) -> Mapping:
        if use_ema and "ema" in state:
            prefix = "module."
            return {k[len(prefix):]: v for k, v in state["ema"].items() if k.startswith(prefix)}
        return state["network"]

    model = load_network_checkpoint(checkpoint, network_class, "stage-2 (diffusion) checkpoint",
                                    map_location=map_location, weights=weights, foreign_hint=_stage1_hint)
    return model.eval()  # type: ignore[return-value]


# --------------------------------------------------------------------------------------------------
# the trainer
# --------------------------------------------------------------------------------------------------
class LatentDiffusionPrepareBatch(DiffusionPrepareBatch):
    """``prepare_batch`` of stage 2: a collated :class:`LatentDataset` batch -> MONAI's diffusion batch.

    Normalises the latents ``(B, T+1, C, *s)`` with the network's fitted normalisation, draws
    ``eps ~ N(0, I)`` in their shape and ``tau ~ U{0..T-1}`` (in this order, MONAI's), and returns
    ``(z, target, (), {"noise", "timesteps", "template", "text", "covariates"})`` where the target is ``eps``,
    the velocity ``v`` (``scheduler.get_velocity``, as MONAI's ``VPredictionPrepareBatch``) or ``z`` for the
    prediction types ``"epsilon"``, ``"v_prediction"``, ``"sample"``.

    Args:
        network: the :class:`~monai_igg.networks.diffusion.LatentGeodesicDiffusion` (possibly wrapped); its
            normalisation, timesteps and prediction type are used.
        scheduler: the training noise scheduler (for the velocity target).

    Raises:
        ValueError: an unknown prediction type.
    """

    def __init__(self, network: nn.Module, scheduler: Any) -> None:
        core = _unwrap(network)
        super().__init__(num_train_timesteps=core.num_train_timesteps)
        if core.prediction_type not in ("epsilon", "v_prediction", "sample"):
            raise ValueError(f"unknown prediction_type {core.prediction_type!r}.")
        self.network = core
        self.scheduler = scheduler

    def get_target(self, images: torch.Tensor, noise: torch.Tensor, timesteps: torch.Tensor) -> torch.Tensor:
        kind = self.network.prediction_type
        if kind == "v_prediction":
            return self.scheduler.get_velocity(images, noise, timesteps)
        return images if kind == "sample" else noise

    def __call__(self, batchdata: Mapping[str, Any], device: str | torch.device | None = None,
                 non_blocking: bool = False, **kwargs: Any) -> tuple[torch.Tensor, torch.Tensor, tuple, dict]:
        if not isinstance(batchdata, Mapping) or LATENT not in batchdata or TEMPLATE not in batchdata:
            raise ValueError(f"a stage-2 batch is a dict with keys {LATENT!r} and {TEMPLATE!r}, got "
                             f"{sorted(batchdata) if isinstance(batchdata, Mapping) else type(batchdata).__name__}.")
        z = _plain(batchdata[LATENT]).to(device, torch.float32)
        template, text, cov = _batch_conditions(batchdata, torch.device(device) if device is not None else z.device)
        z = self.network.normalize(z, cov)
        noise = self.get_noise(z)
        timesteps = self.get_timesteps(z)
        self.scheduler.to(z.device)
        target = self.get_target(z, noise, timesteps)
        return z, target, (), {"noise": noise, "timesteps": timesteps, "template": template, "text": text,
                               "covariates": cov}


class IGGDiffusionInferer(DiffusionInferer):
    """MONAI's ``DiffusionInferer`` with IGG's conditioning, for training.

    ``DiffusionInferer.__call__`` hands the network one ``condition`` as cross-attention context or as
    concatenated channels; IGG's network takes the template image, a text embedding (a learned null embedding
    where the text is absent or dropped) and covariates, so this call noises the inputs with the scheduler as
    MONAI does and passes those three. Sampling with IGG's dual guidance is
    :class:`~monai_igg.engines.sampler.IGGSampler`'s.

    Args:
        scheduler: the training noise scheduler.
    """

    def __call__(  # type: ignore[override]
        self,
        inputs: torch.Tensor,
        diffusion_model: nn.Module,
        noise: torch.Tensor,
        timesteps: torch.Tensor,
        template: torch.Tensor | None = None,
        text: TextEmbedding | None = None,
        covariates: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Noise ``inputs`` ``(B, T+1, C, *s)`` to ``timesteps`` ``(B,)`` and predict the network's target.

        Returns:
            the prediction, shaped like ``inputs``.
        """
        noisy = self.scheduler.add_noise(original_samples=inputs, noise=noise, timesteps=timesteps)
        text = _text_for(_unwrap(diffusion_model), text)
        return diffusion_model(noisy, timesteps, template=template, text=text, covariates=covariates)


class Stage2Trainer(SupervisedTrainer):
    """MONAI ``SupervisedTrainer`` for the latent geodesic diffusion (L2 loss).

    The iteration is ``SupervisedTrainer``'s: :class:`LatentDiffusionPrepareBatch` normalises the latents and
    draws ``tau ~ U{0..T-1}`` and ``eps ~ N(0, I)``; :class:`IGGDiffusionInferer` noises the latents with
    ``noise_scheduler.add_noise`` and predicts the network's ``prediction_type`` target with conditioning
    dropout (the network's training mode); ``loss = loss_function(pred, target)``, backward, optimiser step;
    then the EMA update. MONAI's iteration events fire (``FORWARD_COMPLETED``, ``LOSS_COMPLETED``,
    ``BACKWARD_COMPLETED``, ``MODEL_COMPLETED``) and ``accumulation_steps`` accumulates gradients. The output is
    decollated (MONAI's default): a list of per-item dicts with ``image`` (normalised latents), ``label`` (the
    target), ``pred`` and ``loss`` (replicated).

    Args:
        device, max_epochs, train_data_loader, optimizer, epoch_length, train_handlers, amp, amp_kwargs,
            accumulation_steps, key_train_metric, additional_metrics: as in ``SupervisedTrainer``; the loader
            yields collated :class:`LatentDataset` items.
        network: :class:`~monai_igg.networks.diffusion.LatentGeodesicDiffusion` (possibly wrapped).
        noise_scheduler: the MONAI training scheduler (default: DDPM with the network's schedule).
        ema: optional :class:`~monai_igg.engines.common.EMAModel` updated after every optimiser step.
        loss_function: default ``nn.MSELoss()``.
        grad_clip: optional max gradient norm (:class:`~monai_igg.engines.common.GradientClipHandler`).
        prepare_batch, inferer: default :class:`LatentDiffusionPrepareBatch`, :class:`IGGDiffusionInferer`.

    Raises:
        ValueError: a scheduler whose timesteps or prediction type differ from the network's.
    """

    def __init__(self, device: torch.device | str, max_epochs: int, train_data_loader: Iterable,
                 network: nn.Module, optimizer: torch.optim.Optimizer,
                 noise_scheduler: Any = None, ema: EMAModel | None = None,
                 loss_function: Any = None, grad_clip: float | None = None, prepare_batch: Any = None,
                 inferer: Any = None, **kwargs: Any) -> None:
        core = _unwrap(network)
        if noise_scheduler is None:
            noise_scheduler = build_scheduler("ddpm", core.num_train_timesteps, core.schedule,
                                              prediction_type=core.prediction_type)
        if int(noise_scheduler.num_train_timesteps) != core.num_train_timesteps:
            raise ValueError(
                f"noise_scheduler has num_train_timesteps={noise_scheduler.num_train_timesteps}, the network "
                f"says {core.num_train_timesteps}."
            )
        if str(noise_scheduler.prediction_type) != core.prediction_type:
            raise ValueError(
                f"noise_scheduler has prediction_type={noise_scheduler.prediction_type!r}, the network predicts "
                f"{core.prediction_type!r}."
            )
        super().__init__(
            device=device, max_epochs=max_epochs, train_data_loader=train_data_loader, network=network,
            optimizer=optimizer, loss_function=loss_function if loss_function is not None else nn.MSELoss(),
            prepare_batch=prepare_batch if prepare_batch is not None else LatentDiffusionPrepareBatch(
                network, noise_scheduler),
            inferer=inferer if inferer is not None else IGGDiffusionInferer(noise_scheduler), **kwargs,
        )
        self.noise_scheduler = noise_scheduler
        self.ema = ema
        self.grad_clip = grad_clip
        if grad_clip is not None:
            GradientClipHandler(grad_clip).attach(self)
        if ema is not None:
            EMAUpdateHandler(ema, network).attach(self)


# --------------------------------------------------------------------------------------------------
# assembly
# --------------------------------------------------------------------------------------------------
def _loss_value(output: Any) -> float:
    # the trainer's output is decollated (MONAI's default): the loss is replicated into every item
    return float(output[0][Keys.LOSS] if isinstance(output, Sequence) else output[Keys.LOSS])


def find_last_checkpoint(directory: str | os.PathLike) -> Path | None:
    """Newest checkpoint of ``directory`` that loads (``*checkpoint_epoch=N.pt`` by N, or a newer ``*final*.pt``).

    Unreadable newer files are skipped with a warning naming them; ``None`` when nothing usable is there.
    See :func:`monai_igg.engines.checkpoint.find_latest_checkpoint`.
    """
    return find_latest_checkpoint(directory)


def stage2_stats_handler(name: str = "monai_igg.stage2") -> StatsHandler:
    """The ``StatsHandler`` of the stage-2 loss (``train_loss``), as the bundles declare it."""
    return StatsHandler(name=name, tag_name="train_loss", output_transform=_loss_value)


def _as_loader(data: Any, batch_size: int, shuffle: bool, num_workers: int = 0) -> Any:
    if data is None or isinstance(data, DataLoader):
        return data
    return DataLoader(data, batch_size=batch_size, shuffle=shuffle, num_workers=num_workers)


def build_stage2_trainer(
    network: nn.Module,
    train_loader: LatentDataset | DataLoader,
    device: torch.device | str = "cpu",
    max_epochs: int | None = 100,
    optimizer: torch.optim.Optimizer | None = None,
    loss_function: Any = None,
    train_handlers: Sequence | None = None,
    val_loader: LatentDataset | DataLoader | None = None,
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
    inferer: Any = None,
    autoencoder: nn.Module | None = None,
    lr: float = 1e-4,
    weight_decay: float = 0.0,
    ema_decay: float = 0.999,
    noise_scheduler: Any = None,
    batch_size: int = 8,
    num_workers: int = 0,
    fit_normalization: bool = True,
    val_num_inference_steps: int = 20,
    val_image_scale: float = 1.0,
    val_text_scale: float = 1.0,
) -> Stage2Trainer:
    """Assemble a :class:`Stage2Trainer` with checkpointing, resume, validation by sampling and logging.

    The first arguments (up to ``progress``) are those of :func:`~monai_igg.engines.stage1.build_stage1_trainer`.

    Args:
        network: the diffusion network (possibly DDP-wrapped; moved to ``device``).
        train_loader: a DataLoader of collated :class:`LatentDataset` items, or the dataset itself (shuffled into
            batches of ``batch_size``).
        device: torch device.
        max_epochs: epochs (paper: 6000).
        optimizer: default ``torch.optim.Adam(lr, weight_decay)`` over the network's parameters (paper: 1e-4).
        loss_function: default ``nn.MSELoss()``.
        train_handlers: MONAI / ignite handlers of the trainer (default: :func:`stage2_stats_handler`).
        val_loader: validation pairs with real targets (a :class:`LatentDataset` or its loader); ``None``
            disables validation. Validated every ``val_interval`` epochs by sampling with the EMA weights.
        checkpoint_dir: folder of ``checkpoint_epoch=N.pt`` (network, EMA, optimiser, trainer state, config)
            every ``checkpoint_interval`` epochs, keeping ``n_saved`` (None: all), and ``checkpoint_final.pt``.
        resume: see :func:`~monai_igg.engines.common.attach_checkpointing` (True: newest of ``checkpoint_dir``;
            a folder or a file; False).
        tensorboard_dir: TensorBoard folder of the loss and the validation metrics (None: none).
        grad_clip: max gradient norm (None: no clipping).
        accumulation_steps: gradient accumulation of ``SupervisedTrainer``.
        amp: mixed precision (CUDA).
        progress: ignite progress bar.
        inferer: default :class:`IGGDiffusionInferer` of the noise scheduler.
        autoencoder: the frozen stage-1 model, needed for validation by sampling.
        lr, weight_decay: of the default optimiser.
        ema_decay: EMA decay of the sampling weights (``trainer.ema``, with warm-up; see :class:`EMAModel`).
        noise_scheduler: the MONAI training scheduler (default DDPM, the network's T and schedule).
        batch_size, num_workers: loaders built here from datasets.
        fit_normalization: fit the latent / template normalisation on ``train_loader`` when not yet fitted.
        val_num_inference_steps, val_image_scale, val_text_scale: validation sampling settings.

    Returns:
        the trainer; ``trainer.ema`` holds the EMA, ``trainer.evaluator`` the validator (or ``None``).

    Raises:
        ValueError: validation without an autoencoder, intervals < 1, normalisation to fit without a dataset, an
            unreadable resume file; FileNotFoundError: a missing resume file.
    """
    if val_interval < 1:
        raise ValueError(f"val_interval must be >= 1, got {val_interval}.")
    device = torch.device(device)
    network = network.to(device)
    core = _unwrap(network)
    if fit_normalization and not bool(core.normalization_fitted):
        data = train_loader.dataset if isinstance(train_loader, DataLoader) else train_loader
        if not isinstance(data, LatentDataset):
            raise ValueError("fit_normalization needs a LatentDataset (or its DataLoader), or a fitted network.")
        # a network that models the change per unit time also takes the latent of no change (others, e.g. the
        # VDM baseline's, have no such argument); without an autoencoder it is fit as the intercept at interval 0
        timed = getattr(core, "latent_time_covariate", None) is not None
        origin = no_change_latent(autoencoder, data.templates, device) if timed and autoencoder is not None else None
        core.fit_normalization(
            data.latents.to(device), data.templates.to(device),
            covariates=None if data.covariates is None else data.covariates.to(device),
            **({"origin": origin} if timed else {}),
        )
    loader = _as_loader(train_loader, batch_size, True, num_workers)
    if optimizer is None:
        optimizer = torch.optim.Adam(network.parameters(), lr=lr, weight_decay=weight_decay)
    # after the normalisation is fitted: the average starts from these buffers
    ema = EMAModel(core, decay=ema_decay)
    handlers = list(train_handlers) if train_handlers is not None else [stage2_stats_handler()]
    if tensorboard_dir is not None:
        handlers.append(TensorBoardStatsHandler(log_dir=str(tensorboard_dir), tag_name="train_loss",
                                                output_transform=_loss_value))
    trainer = Stage2Trainer(device=device, max_epochs=max_epochs, train_data_loader=loader, network=network,
                            optimizer=optimizer, loss_function=loss_function, noise_scheduler=noise_scheduler,
                            ema=ema, grad_clip=grad_clip, inferer=inferer, amp=amp,
                            accumulation_steps=accumulation_steps, train_handlers=handlers)
    trainer.evaluator = None
    if val_loader is not None:
        if autoencoder is None:
            raise ValueError("val_loader given but no autoencoder: validation samples need the stage-1 decoder.")
        autoencoder = autoencoder.to(device).eval()
        sampler = IGGSampler(autoencoder, ema, text_encoder=None, device=device, progress=False)
        # the summary of a multi-GPU validation is logged once, by rank 0
        val_handlers: list[Any] = [StatsHandler(name="monai_igg.stage2", output_transform=lambda x: None,
                                                iteration_log=False)] if idist.get_rank() == 0 else []
        if tensorboard_dir is not None:
            val_handlers.append(TensorBoardStatsHandler(
                log_dir=str(tensorboard_dir), output_transform=lambda x: None, iteration_log=False,
                global_epoch_transform=lambda x: trainer.state.epoch,
            ))
        evaluator = Stage2Evaluator(device, _as_loader(val_loader, batch_size, False), sampler,
                                    num_inference_steps=val_num_inference_steps, image_scale=val_image_scale,
                                    text_scale=val_text_scale, val_handlers=val_handlers)
        ValidationHandler(validator=evaluator, interval=val_interval, epoch_level=True).attach(trainer)
        trainer.evaluator = evaluator
    attach_checkpointing(trainer, network, optimizer, checkpoint_dir, checkpoint_interval, n_saved, resume,
                         extra={"ema": ema}, handlers=handlers, map_location=device)
    if progress:
        from ignite.handlers import ProgressBar

        ProgressBar(persist=False).attach(trainer, output_transform=lambda o: {"loss": _loss_value(o)})
    return trainer


def train_diffusion(network: LatentGeodesicDiffusion, train_loader: LatentDataset | DataLoader,
                    **kwargs: Any) -> Stage2Trainer:
    """Build the stage-2 trainer (:func:`build_stage2_trainer`, same keyword arguments) and run it.

    Returns:
        the finished trainer; ``trainer.ema.module`` holds the EMA weights used for sampling.
    """
    trainer = build_stage2_trainer(network, train_loader, **kwargs)
    trainer.run()
    return trainer
