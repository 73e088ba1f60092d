"""Glue between the MONAI bundles in ``bundles/`` and :mod:`monai_igg`: the small pieces a JSON config
cannot express directly, for the training run ids.

- **data**: :func:`simulated_dataset_dir` generates the embedded simulated cohort (brain or plant) on demand
  into a cache folder and returns it; :func:`split_dataset` builds a
  :class:`~monai_igg.data.LongitudinalDataset` of one split (``None`` for an absent split);
- **training**: the configs build the trainers with :func:`monai_igg.engines.stage1.build_stage1_trainer` and
  :func:`monai_igg.engines.stage2.build_stage2_trainer` directly; here are :func:`latent_dataset` (stage 2's
  latents, rank 0 first), :class:`FollowTracking` (experiment tracking of stage 2 like MONAI's
  ``--tracking`` gives stage 1) and :func:`export_autoencoder` / :func:`export_diffusion` (the ``models/*.pt``
  files used by inference).

The rest lives by concern: :mod:`monai_igg.engines.checks` (pre-flight checks),
:mod:`monai_igg.engines.distributed` (multi-GPU helpers), :mod:`monai_igg.engines.inference` (inferer,
dataset, writer); their names stay importable from here for configs written against earlier versions. The
evaluators and the report are :mod:`monai_igg.evaluation`'s (which builds on the engines, not the reverse).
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
from monai_igg.engines.common import unwrap_network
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

__all__ = [
    "simulated_dataset_dir",
    "split_dataset",
    "latent_dataset",
    "FollowTracking",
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
    net = unwrap_network(getattr(network, "network", network))
    state = {k: v.detach().cpu() for k, v in net.state_dict().items()}
    return _rank_zero_save({"config": dict(net.config), "network": state}, path)


def export_diffusion(trainer: Any, path: PathLike, use_ema: bool = True) -> str:
    """Write ``{"config", "network"}`` of a trained diffusion model (the EMA weights by default) on rank 0.

    The file is what :func:`monai_igg.engines.stage2.load_diffusion` reads.
    """
    core = unwrap_network(trainer.network)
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


class FollowTracking:
    """Experiment tracking of stage 2 like the one MONAI's ``--tracking`` adds to stage 1.

    ``python -m monai.bundle run ... --tracking mlflow`` appends an ``MLFlowHandler`` to ``train#handlers`` only
    (``monai.bundle.utils.DEFAULT_MLFLOW_SETTINGS``). ``diffusion#handlers`` holds this handler with
    ``@train#handlers``, so that the same flag tracks stage 2: for every ``MLFlowHandler`` there it attaches a new
    one with the same tracking URI and experiment, in a run of its own (``run_name``, or ``<name>_<run_name>``).
    Without tracking it attaches nothing.

    Args:
        handlers: the stage-1 handlers (None: none).
        run_name: name of the stage-2 run.
        tag_name: the loss tag.
    """

    def __init__(self, handlers: Sequence[Any] | None, run_name: str = "diffusion",
                 tag_name: str = "train_loss") -> None:
        from monai.handlers import MLFlowHandler, from_engine

        self.handlers = []
        for h in handlers or ():
            if not isinstance(h, MLFlowHandler):
                continue
            self.handlers.append(MLFlowHandler(
                tracking_uri=getattr(h, "tracking_uri", None), experiment_name=h.experiment_name,
                run_name=f"{h.run_name}_{run_name}" if h.run_name else run_name, iteration_log=h.iteration_log,
                epoch_log=h.epoch_log, tag_name=tag_name, output_transform=from_engine(["loss"], first=True),
                close_on_complete=True,
            ))

    def attach(self, engine: Any) -> None:
        for h in self.handlers:
            h.attach(engine)
