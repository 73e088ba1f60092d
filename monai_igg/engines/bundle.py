"""Glue between the MONAI bundles in ``bundles/`` and :mod:`monai_igg`: the small pieces a JSON config
cannot express directly, for the training run ids.

- **data**: :func:`simulated_dataset_dir` generates the embedded simulated cohort (brain or plant) on demand
  into a cache folder and returns it; :func:`split_dataset` builds a
  :class:`~monai_igg.data.LongitudinalDataset` of one split (``None`` for an absent split);
- **training**: :func:`autoencoder_trainer` (stage 1, with ``max_epochs`` and a resume folder that is
  independent of the checkpoint folder, so that ranks > 0 resume without saving),
  :func:`latent_dataset` and :func:`diffusion_trainer` (stage 2), :func:`export_autoencoder` /
  :func:`export_diffusion` (the ``models/*.pt`` files used by inference).

The rest lives by concern: :mod:`monai_igg.engines.checks` (pre-flight checks),
:mod:`monai_igg.engines.distributed` (multi-GPU helpers), :mod:`monai_igg.engines.inference` (inferer,
dataset, writer) and :mod:`monai_igg.evaluation` (the evaluators and the report). Their names stay
importable from here for configs written against earlier versions.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import ignite.distributed as idist
from monai.config import PathLike
from torch import nn

from monai_igg.engines.checks import check_datalist, check_files_exist, check_output_dir  # noqa: F401
from monai_igg.engines.distributed import (  # noqa: F401
    destroy_distributed,
    distributed_device,
    init_distributed,
    quiet_other_ranks,
    rank_zero_first,
)
from monai_igg.engines.inference import (  # noqa: F401
    IGGInferer,
    IGGPrepareBatch,
    IGGSampleWriter,
    InferenceDataset,
    build_text_encoder,
    inference_items,
    list_collate,
)
from monai_igg.evaluation import (  # noqa: F401
    evaluate_dose_response,
    evaluate_igg,
    print_report_summary,
    region_expansion,
    report_summary,
    spearman,
)

__all__ = [
    "simulated_dataset_dir",
    "split_dataset",
    "autoencoder_trainer",
    "latent_dataset",
    "diffusion_trainer",
    "last_checkpoint",
    "export_autoencoder",
    "export_diffusion",
]

logger = logging.getLogger(__name__)

# --------------------------------------------------------------------------------------------------
# data
# --------------------------------------------------------------------------------------------------
def simulated_dataset_dir(cache_dir: PathLike, task: str = "brain", **params: Any) -> str:
    """Generate the embedded simulated cohort into ``cache_dir`` (reused when complete) and return it.

    Args:
        cache_dir: the folder (``datalist.json`` is written into it).
        task: ``"brain"`` (:func:`monai_igg.data.simulate_brain_cohort`) or ``"plant"``
            (:func:`monai_igg.data.simulate_plant_growth`).
        params: the simulator's keyword arguments (from the config's ``simulation`` section).

    Returns:
        ``str(cache_dir)``.

    Raises:
        ValueError: unknown task or invalid simulator arguments.
    """
    from monai_igg.data import simulate_brain_cohort, simulate_plant_growth

    if task not in ("brain", "plant"):
        raise ValueError(f"task must be 'brain' or 'plant', got {task!r}.")
    fn = simulate_brain_cohort if task == "brain" else simulate_plant_growth
    rank_zero_first(fn, cache_dir, **params)
    return str(cache_dir)


def split_dataset(
    datalist: PathLike,
    data_list_key: str = "training",
    transform: Any = None,
    optional: bool = False,
    **kwargs: Any,
):
    """A :class:`~monai_igg.data.LongitudinalDataset` of one split of a datalist.

    Args:
        datalist: the JSON file.
        data_list_key: the split.
        transform: further MONAI dict transforms after loading.
        optional: return None (instead of raising) when the split is absent or empty.
        kwargs: further :class:`~monai_igg.data.LongitudinalDataset` arguments.

    Raises:
        ValueError / FileNotFoundError: see :func:`monai_igg.data.load_longitudinal_datalist`.
    """
    from monai_igg.data import LongitudinalDataset

    if optional:
        doc = json.loads(Path(datalist).read_text())
        if not doc.get(data_list_key):
            return None
    return LongitudinalDataset(datalist, data_list_key=data_list_key, transform=transform, **kwargs)


# --------------------------------------------------------------------------------------------------
# stage 1
# --------------------------------------------------------------------------------------------------
def last_checkpoint(directory: PathLike | None) -> str | None:
    """Newest readable checkpoint in ``directory`` (``*epoch=N.pt`` by N, or a newer ``*final*.pt``).

    Newer unreadable files (e.g. truncated by a killed run) are skipped with a warning naming them.

    Returns:
        its path, or None when there is none or ``directory`` is None.
    """
    from monai_igg.engines.checkpoint import find_latest_checkpoint

    found = find_latest_checkpoint(directory)
    return None if found is None else str(found)


def autoencoder_trainer(
    network: nn.Module,
    train_loader: Any,
    schedule: Sequence[Sequence[Any]],
    max_epochs: int | None = None,
    device: Any = "cpu",
    val_loader: Any = None,
    checkpoint_dir: PathLike | None = None,
    resume_dir: PathLike | None = None,
    resume: bool = True,
    tensorboard_dir: PathLike | None = None,
    progress: bool = True,
    **kwargs: Any,
):
    """The stage-1 trainer of :func:`monai_igg.engines.stage1.build_stage1_trainer` for bundle configs.

    Args:
        network: the :class:`~monai_igg.networks.autoencoder.NeurEPDiffAutoencoder` (may be DDP-wrapped).
        train_loader: loader of ``source`` / ``target`` batches.
        schedule: ``[[stage, epochs], ...]`` (paper: autoencoder, propagator, joint, 2000 epochs each).
        max_epochs: total epochs (the MONAI property ``train#trainer#max_epochs``); None: the schedule's
            total. Fewer epochs cut the schedule; more continue its last stage.
        device: torch device.
        val_loader: optional validation loader.
        checkpoint_dir: where checkpoints are *written* (None: not written, e.g. on ranks > 0).
        resume_dir: where the newest ``*epoch=N.pt`` is *read* from at start (default ``checkpoint_dir``).
        resume: resume from that checkpoint when there is one.
        tensorboard_dir: TensorBoard folder (None: none).
        progress: progress bar.
        kwargs: further :func:`build_stage1_trainer` arguments (loss weights, lr, intervals, ...).

    Returns:
        the :class:`~monai_igg.engines.stage1.Stage1Trainer`.

    Raises:
        ValueError: ``max_epochs < 1`` or an invalid schedule.
    """
    from monai.handlers import CheckpointLoader

    from monai_igg.engines.stage1 import ModelConfig, build_stage1_trainer

    schedule = [list(s) for s in schedule]
    if max_epochs is not None and (isinstance(max_epochs, bool) or int(max_epochs) < 1):
        raise ValueError(f"max_epochs must be an integer >= 1, got {max_epochs!r}.")
    resume_dir = checkpoint_dir if resume_dir is None else resume_dir
    own_resume = resume and checkpoint_dir is not None and Path(resume_dir) == Path(checkpoint_dir)
    trainer = build_stage1_trainer(
        network,
        train_loader,
        device=device,
        schedule=schedule,
        val_loader=val_loader,
        checkpoint_dir=checkpoint_dir,
        resume=own_resume,
        tensorboard_dir=tensorboard_dir,
        progress=progress,
        **kwargs,
    )
    if resume and not own_resume and resume_dir is not None:
        # a rank > 0 of a multi-GPU run: resume like rank 0, without a CheckpointSaver
        found = last_checkpoint(resume_dir)
        if found is not None:
            net = _core(network)
            load = {
                "config": ModelConfig(net),
                "network": net,
                "optimizer": trainer.optimizer,
                "trainer": trainer,
            }
            CheckpointLoader(load_path=found, load_dict=load, map_location=device).attach(trainer)
    if max_epochs is not None:
        # the trainer's epoch counter, hence the end of the run (checkpoints store it; the loader keeps ours)
        trainer.state.max_epochs = int(max_epochs)
    return trainer


def _core(network: nn.Module) -> nn.Module:
    """The module inside a (Distributed)DataParallel wrapper, or ``network`` itself."""
    return (
        network.module
        if isinstance(network, (nn.DataParallel, nn.parallel.DistributedDataParallel))
        else network
    )


def _rank_zero_save(obj: Any, path: PathLike) -> str:
    from monai_igg.engines.checkpoint import atomic_torch_save

    path = Path(path)
    if idist.get_rank() == 0:
        atomic_torch_save(obj, path)  # never leave a half-written weights file
    if idist.get_world_size() > 1:
        idist.barrier()
    return str(path)


def export_autoencoder(network: Any, path: PathLike) -> str:
    """Write ``{"config", "network"}`` of a trained autoencoder (or of a trainer's network) on rank 0.

    The file is what :func:`monai_igg.engines.stage1.load_autoencoder` reads.
    """
    net = _core(getattr(network, "network", network))
    state = {k: v.detach().cpu() for k, v in net.state_dict().items()}
    return _rank_zero_save({"config": dict(net.config), "network": state}, path)


def export_diffusion(trainer: Any, path: PathLike, use_ema: bool = True) -> str:
    """Write ``{"config", "network"}`` of a trained diffusion model (the EMA weights by default) on rank 0.

    The file is what :func:`monai_igg.engines.stage2.load_diffusion` reads.
    """
    core = _core(trainer.network)
    src = trainer.ema.module if (use_ema and getattr(trainer, "ema", None) is not None) else core
    state = {k: v.detach().cpu() for k, v in src.state_dict().items()}
    return _rank_zero_save({"config": dict(core.config), "network": state}, path)


# --------------------------------------------------------------------------------------------------
# stage 2
# --------------------------------------------------------------------------------------------------
def latent_dataset(
    autoencoder: nn.Module | None,
    dataset: Any,
    text_encoder: Any = None,
    covariates: Any = None,
    device: Any = "cpu",
    batch_size: int = 8,
    cache_file: PathLike | None = None,
    progress: bool = False,
):
    """Latent geodesics of ``dataset`` by the frozen autoencoder (rank 0 first: it writes the cache).

    Args:
        autoencoder: the trained stage-1 model.
        dataset: a dataset of ``source`` / ``target`` / ``text`` / covariate items; None gives None.
        text_encoder, covariates, device, batch_size, cache_file, progress: see
            :func:`monai_igg.engines.stage2.compute_latents`.

    Returns:
        a :class:`~monai_igg.engines.stage2.LatentDataset` (or None).
    """
    from monai_igg.engines.stage2 import compute_latents

    if dataset is None:
        return None
    return rank_zero_first(
        compute_latents,
        autoencoder,
        dataset,
        text_encoder=text_encoder,
        covariates=covariates,
        device=device,
        batch_size=batch_size,
        cache_file=cache_file,
        progress=progress,
    )


def diffusion_trainer(
    network: nn.Module,
    train_loader: Any,
    train_data: Any,
    autoencoder: nn.Module | None = None,
    val_data: Any = None,
    device: Any = "cpu",
    max_epochs: int = 6000,
    output_dir: PathLike | None = None,
    resume_dir: PathLike | None = None,
    resume: bool = True,
    **kwargs: Any,
):
    """The stage-2 trainer of :func:`monai_igg.engines.stage2.build_stage2_trainer` for bundle configs.

    Args:
        network: the :class:`~monai_igg.networks.diffusion.LatentGeodesicDiffusion` (may be DDP-wrapped).
        train_loader: loader of the training :class:`LatentDataset` (a ``DistributedSampler`` under DDP).
        train_data: that :class:`LatentDataset`; its latents fit the network's normalisation.
        autoencoder: the frozen stage-1 model (for validation by sampling).
        val_data: validation :class:`LatentDataset` or None.
        device, max_epochs: as for ``SupervisedTrainer`` (paper: 6000 epochs).
        output_dir: checkpoints and TensorBoard are written there (None: nothing, e.g. on ranks > 0).
        resume_dir: folder whose newest checkpoint is restored at start (default ``output_dir``).
        resume: resume when there is such a checkpoint.
        kwargs: further :func:`build_stage2_trainer` arguments (lr, EMA decay, intervals, ...).

    Returns:
        the :class:`~monai_igg.engines.stage2.Stage2Trainer` (``.ema``, ``.evaluator``).
    """
    from monai_igg.engines.stage2 import build_stage2_trainer

    core = _core(network)
    core.to(device)
    if not bool(core.normalization_fitted):
        core.fit_normalization(
            train_data.latents.to(device), train_data.templates.to(device),
            covariates=None if train_data.covariates is None else train_data.covariates.to(device),
        )
    resume_dir = output_dir if resume_dir is None else resume_dir
    resume_from = last_checkpoint(resume_dir) if resume else None
    return build_stage2_trainer(
        network,
        train_loader,
        autoencoder=autoencoder,
        val_data=val_data,
        device=device,
        max_epochs=max_epochs,
        output_dir=output_dir,
        resume_from=resume_from,
        fit_normalization=False,
        **kwargs,
    )
