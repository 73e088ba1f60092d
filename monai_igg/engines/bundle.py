"""Glue between the MONAI bundles in ``bundles/`` and :mod:`monai_igg`.

The bundle configs (``configs/train.json``, ``inference.json``, ``evaluate.json``, ...) hold every
hyper-parameter; the functions and classes here are the small pieces that a JSON config cannot express
directly:

- **pre-flight checks** run by the configs' ``initialize``: :func:`check_output_dir` (the output folder
  can be written; fails before any training with that message) and :func:`check_datalist` (every file
  named by every split of a datalist exists; fails naming the file);
- **data**: :func:`simulated_dataset_dir` generates the embedded simulated cohort (brain or plant) on
  demand into a cache folder and returns it; :func:`split_dataset` builds a
  :class:`~monai_igg.data.LongitudinalDataset` of one split (``None`` for an absent split);
- **distributed helpers** for the ``multi_gpu_train.json`` overlays: :func:`distributed_device`,
  :func:`init_distributed`, :func:`destroy_distributed`, :func:`get_rank`, and rank-0-first execution
  of cache-writing steps;
- **training**: :func:`autoencoder_trainer` (stage 1, with ``max_epochs`` and a resume folder that is
  independent of the checkpoint folder, so that ranks > 0 resume without saving),
  :func:`latent_dataset` and :func:`diffusion_trainer` (stage 2), :func:`export_autoencoder` /
  :func:`export_diffusion` (the ``models/*.pt`` files used by inference);
- **inference**: :class:`IGGInferer` (a MONAI ``Inferer`` around
  :class:`~monai_igg.engines.sampler.IGGSampler`), :class:`IGGPrepareBatch`, :class:`InferenceDataset`
  and :class:`IGGSampleWriter` (NIfTI / PNG / GIF sequences, DetJac maps, confidence maps and a
  ``summary.json``) for a MONAI ``SupervisedEvaluator``;
- **evaluation**: :func:`evaluate_igg` (geodesic error of the latent path against EPDiff and the ground
  truth, registration and generation SSIM against the real follow-up, folding, dose-response), written
  as ``report.json`` and ``report.md``.
"""

from __future__ import annotations

import datetime
import json
import logging
import math
import os
import uuid
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, Callable, Union

import numpy as np
import torch
from monai.inferers import Inferer
from monai.utils import CommonKeys as Keys
from torch import nn

from monai_igg.networks.covariates import covariate_keys

__all__ = [
    "get_rank",
    "get_world_size",
    "is_distributed",
    "distributed_device",
    "init_distributed",
    "destroy_distributed",
    "rank_zero_first",
    "check_output_dir",
    "check_files_exist",
    "check_datalist",
    "simulated_dataset_dir",
    "split_dataset",
    "autoencoder_trainer",
    "latent_dataset",
    "diffusion_trainer",
    "last_checkpoint",
    "export_autoencoder",
    "export_diffusion",
    "build_text_encoder",
    "InferenceDataset",
    "inference_items",
    "list_collate",
    "IGGPrepareBatch",
    "IGGInferer",
    "IGGSampleWriter",
    "spearman",
    "region_expansion",
    "evaluate_igg",
    "evaluate_dose_response",
    "report_summary",
    "print_report_summary",
]

logger = logging.getLogger(__name__)
PathLike = Union[str, os.PathLike]


# --------------------------------------------------------------------------------------------------
# distributed helpers
# --------------------------------------------------------------------------------------------------
def is_distributed() -> bool:
    """Whether a ``torch.distributed`` process group is initialised."""
    return torch.distributed.is_available() and torch.distributed.is_initialized()


def get_rank() -> int:
    """Global rank (0 without a process group)."""
    return torch.distributed.get_rank() if is_distributed() else 0


def get_world_size() -> int:
    """Number of processes (1 without a process group)."""
    return torch.distributed.get_world_size() if is_distributed() else 1


def distributed_device() -> torch.device:
    """``cuda:LOCAL_RANK`` when CUDA is available (``torchrun`` sets ``LOCAL_RANK``), else ``cpu``."""
    if torch.cuda.is_available():
        return torch.device(f"cuda:{int(os.environ.get('LOCAL_RANK', 0))}")
    return torch.device("cpu")


def init_distributed(backend: str | None = None, timeout_minutes: float = 30.0) -> str:
    """Initialise the default process group from the ``torchrun`` environment (idempotent).

    Args:
        backend: ``"nccl"`` / ``"gloo"``; None picks ``nccl`` when CUDA is available, else ``gloo``.
        timeout_minutes: collective timeout.

    Returns:
        the backend in use.

    Raises:
        RuntimeError: the ``torchrun`` variables (``RANK``, ``WORLD_SIZE``, ``MASTER_ADDR``) are missing.
    """
    if is_distributed():
        return str(torch.distributed.get_backend())
    missing = [k for k in ("RANK", "WORLD_SIZE", "MASTER_ADDR", "MASTER_PORT") if k not in os.environ]
    if missing:
        raise RuntimeError(
            f"multi_gpu_train.json needs a torchrun launch (environment variables {missing} are not set): "
            'torchrun --nproc_per_node=N -m monai.bundle run training --config_file "[...]".'
        )
    if backend is None:
        backend = "nccl" if torch.cuda.is_available() else "gloo"
    if backend == "nccl":
        torch.cuda.set_device(distributed_device())
    torch.distributed.init_process_group(backend=backend, timeout=datetime.timedelta(minutes=timeout_minutes))
    # ignite builds its distributed model lazily with a collective; a rank-0-only handler (CheckpointSaver)
    # would otherwise trigger it on rank 0 alone and deadlock. Build it now, on every rank.
    import ignite.distributed as idist

    idist.sync()
    return backend


def destroy_distributed() -> None:
    """Destroy the default process group if there is one."""
    if is_distributed():
        torch.distributed.destroy_process_group()


def rank_zero_first(fn: Callable[..., Any], *args: Any, **kwargs: Any) -> Any:
    """Run ``fn`` on rank 0 first, then on the other ranks (which then find its cached results).

    Without a process group this is just ``fn(*args, **kwargs)``. An error on rank 0 is re-raised after
    the barrier, so that the other ranks are not left waiting.
    """
    if not is_distributed():
        return fn(*args, **kwargs)
    if get_rank() == 0:
        error: BaseException | None = None
        try:
            out = fn(*args, **kwargs)
        except BaseException as e:  # noqa: BLE001 - re-raised below, after releasing the others
            error, out = e, None
        torch.distributed.barrier()
        if error is not None:
            raise error
        return out
    torch.distributed.barrier()
    return fn(*args, **kwargs)


# --------------------------------------------------------------------------------------------------
# pre-flight checks
# --------------------------------------------------------------------------------------------------
def check_output_dir(path: PathLike, name: str = "output_dir") -> str:
    """Create ``path`` if needed and prove that files can be written into it.

    Args:
        path: the folder.
        name: the config key, for the message.

    Returns:
        ``str(path)``.

    Raises:
        PermissionError: the folder cannot be created or written; the message names it.
    """
    p = Path(path)
    try:
        p.mkdir(parents=True, exist_ok=True)
        probe = p / f".write_test_{os.getpid()}_{uuid.uuid4().hex[:8]}"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as e:
        raise PermissionError(
            f"no write access to the output directory {name}='{p}' ({type(e).__name__}: {e}); "
            f"choose a writable folder with --{name} DIR."
        ) from e
    return str(p)


def check_files_exist(*paths: PathLike, hint: str = "") -> list[str]:
    """Raise ``FileNotFoundError`` naming the first missing file (``hint`` says how to make it)."""
    for p in paths:
        if not Path(p).is_file():
            raise FileNotFoundError(f"required file '{p}' does not exist{'; ' + hint if hint else ''}.")
    return [str(p) for p in paths]


def check_datalist(
    datalist: PathLike,
    data_list_keys: Sequence[str] = ("training", "validation", "test"),
    required_keys: Sequence[str] = ("training",),
    task: str | None = None,
) -> str:
    """Validate a datalist before anything runs: every listed split, every entry, every file.

    Args:
        datalist: the JSON file.
        data_list_keys: the splits to check when present.
        required_keys: splits that must be present and non-empty.
        task: ``"brain"`` / ``"plant"`` (None: the file's ``task``).

    Returns:
        ``str(datalist)``.

    Raises:
        FileNotFoundError: the datalist or a file it names is missing (the message names the file and
            the entry).
        ValueError: invalid JSON, a missing required split, an invalid entry.
    """
    from monai_igg.data.datalist import load_longitudinal_datalist

    path = Path(datalist)
    if not path.is_file():
        raise FileNotFoundError(f"datalist '{path}' does not exist; set --datalist to a datalist JSON file.")
    try:
        doc = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"datalist '{path}' is not valid JSON: {e}") from e
    for key in data_list_keys:
        if key not in doc:
            if key in required_keys:
                lists = [k for k, v in doc.items() if isinstance(v, list)]
                raise ValueError(f"datalist '{path}' has no {key!r} list; lists present: {lists}.")
            continue
        entries = load_longitudinal_datalist(path, data_list_key=key, task=task, check_files=True)
        if key in required_keys and not entries:
            raise ValueError(f"datalist '{path}': the {key!r} list is empty.")
    return str(path)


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
    if get_rank() == 0:
        atomic_torch_save(obj, path)  # never leave a half-written weights file
    if is_distributed():
        torch.distributed.barrier()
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
def build_text_encoder(name: str | None = "minilm", device: Any = "cpu", **kwargs: Any):
    """A text encoder by name: ``"minilm"`` (offline, default), ``"clip"`` (``model_name_or_path=``),
    ``"precomputed"`` (``path=``) or ``None`` / ``"none"`` (every instruction is the null text).

    Raises:
        ValueError: unknown name.
    """
    from monai_igg.networks.text import CLIPTextEncoder, MiniLMTextEncoder, PrecomputedTextEncoder

    key = "none" if name is None else str(name).lower()
    if key == "none":
        return None
    if key == "minilm":
        return MiniLMTextEncoder(device=device, **kwargs)
    if key == "clip":
        return CLIPTextEncoder(device=device, **kwargs)
    if key == "precomputed":
        return PrecomputedTextEncoder(**kwargs)
    raise ValueError(f"text encoder must be 'minilm', 'clip', 'precomputed' or None, got {name!r}.")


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


# --------------------------------------------------------------------------------------------------
# inference
# --------------------------------------------------------------------------------------------------
_COVARIATE_KEYS = {task: covariate_keys(task) for task in ("brain", "plant")}  # owner: networks.covariates


def _item_name(entry: Mapping[str, Any], index: int) -> str:
    parts = [f"{index:03d}"]
    for key in ("subject", "session_target"):
        if entry.get(key) not in (None, ""):
            parts.append(str(entry[key]))
    name = "_".join(parts)
    return "".join(c if c.isalnum() or c in "-_." else "-" for c in name)


def inference_items(
    datalist: PathLike | None = None,
    data_list_key: str = "test",
    task: str = "brain",
    template: PathLike | None = None,
    instruction: str | None = None,
    covariates: Mapping[str, Any] | None = None,
    items: Sequence[Mapping[str, Any]] | None = None,
    max_items: int | None = None,
    overrides: Mapping[str, Any] | None = None,
    parse_instructions: bool = True,
) -> list[dict[str, Any]]:
    """The (template, instruction, covariates) inputs of an inference run.

    Covariates of each input, highest priority first: ``overrides`` (the bundle's ``--interval_years``,
    ``--age``, ``--sex``, ``--diagnosis`` / ``--interval_hours`` flags; None = not given), the input's own
    keys (``covariates``, datalist metadata), then what :func:`monai_igg.transforms.parse_instruction`
    reads from its instruction text (``parse_instructions``), so that an instruction typed alone sets the
    covariates the model was trained on.

    Precedence: ``items`` (a list of dicts with ``source`` and optional ``text`` and covariate keys),
    then one ``template`` (with ``instruction`` and ``covariates``), then the ``data_list_key`` split of
    ``datalist`` (its real instructions and covariates; the targets are not used).

    Args:
        datalist: datalist JSON.
        data_list_key: split used from the datalist.
        task: ``"brain"`` or ``"plant"`` (selects the covariate keys and the instruction wording).
        template: one template image (NIfTI; a label PNG for plants).
        instruction: its instruction (None: built from ``covariates`` when they are complete, else null).
        covariates: e.g. ``{"age": 72, "sex": "F", "diagnosis": "AD", "interval_years": 4}``.
        items: explicit inputs.
        max_items: keep the first N.
        overrides: covariates applied to every input (None values are ignored).
        parse_instructions: fill missing covariates from the instruction text.

    Returns:
        list of dicts with ``source`` (path), ``text``, ``covariates`` (dict), ``name`` and the other keys.

    Raises:
        FileNotFoundError: a missing template file.
        ValueError: no input at all (zero templates; the message names the datalist and list), or an item
            without ``source``.
    """
    from monai_igg.data.datalist import load_longitudinal_datalist
    from monai_igg.data.dataset import build_text
    from monai_igg.transforms.instruction_parser import merge_covariates, parse_instruction

    if items is not None:
        raw = [dict(i) for i in items]
    elif template is not None:
        raw = [{"source": str(template), **dict(covariates or {})}]
        if instruction is not None:
            raw[0]["text"] = instruction
    elif datalist is not None:
        raw = load_longitudinal_datalist(datalist, data_list_key=data_list_key, task=task, check_files=False)
    else:
        raise ValueError("inference needs inputs: set --template (and --instruction), --items or --datalist.")
    if max_items is not None:
        raw = raw[: int(max_items)]
    out = []
    keys = _COVARIATE_KEYS[task]
    for i, e in enumerate(raw):
        if not e.get("source"):
            raise ValueError(f"inference input [{i}] has no 'source' (template image) key: {e}.")
        if not Path(e["source"]).is_file():
            raise FileNotFoundError(f"inference input [{i}]: template '{e['source']}' does not exist.")
        e = dict(e)
        flags = {k: v for k, v in dict(overrides or {}).items() if v is not None}
        unknown = sorted(set(flags) - set(keys))
        if unknown:
            raise ValueError(f"unknown covariate override(s) {unknown} for task {task!r}; known: {list(keys)}.")
        explicit = {k: e[k] for k in keys if e.get(k) is not None}
        parsed = parse_instruction(e["text"], task=task) if parse_instructions and e.get("text") else {}
        e.update(merge_covariates(merge_covariates(parsed, explicit), flags))
        if not e.get("text"):
            try:
                e["text"] = build_text(e, task=task)
            except (KeyError, ValueError):
                e["text"] = ""  # incomplete metadata: the null instruction (covariate tokens still apply)
        e["covariates"] = {k: e[k] for k in keys if e.get(k) is not None}
        e.setdefault("name", _item_name(e, i))
        out.append(e)
    if not out:
        origin = "the given items" if items is not None else f"datalist '{datalist}', list {data_list_key!r}"
        cut = f" after max_items={max_items}" if max_items is not None else ""
        raise ValueError(f"no inference inputs found: zero templates in {origin}{cut}.")
    return out


def _load_template(path: PathLike, task: str) -> torch.Tensor:
    """A template image ``(C, *S)``: a MONAI-readable image (brain), or an RGB label PNG in [0, 1] (plant)."""
    from monai.data import MetaTensor

    from monai_igg.data.io import load_image

    if task == "plant":
        from PIL import Image

        rgb = np.asarray(Image.open(path).convert("RGB"), dtype=np.float32) / 255.0
        img = MetaTensor(torch.from_numpy(np.moveaxis(rgb, -1, 0).copy()))
        img.meta["filename_or_obj"] = str(path)
        return img
    return load_image(path)


class InferenceDataset(torch.utils.data.Dataset):
    """Loads the template of each :func:`inference_items` entry (``source`` becomes a ``(C, *S)`` MetaTensor).

    Args:
        items: the entries.
        task: ``"brain"`` or ``"plant"``.
        transform: optional callable applied to each loaded dict (e.g. a MONAI ``Resized``).
    """

    def __init__(
        self, items: Sequence[Mapping[str, Any]], task: str = "brain", transform: Any = None
    ) -> None:
        self.items = [dict(i) for i in items]
        self.task = task
        self.transform = transform

    def __len__(self) -> int:
        return len(self.items)

    def __getitem__(self, index: int) -> dict[str, Any]:
        d = dict(self.items[index])
        d["source_path"] = str(d["source"])
        d["source"] = _load_template(d["source"], self.task)
        if self.transform is not None:
            d = self.transform(d)
        return d


def list_collate(batch: list) -> list:
    """``collate_fn`` that keeps a batch as the list of its items (they carry strings and dicts)."""
    return list(batch)


class IGGPrepareBatch:
    """``prepare_batch`` for a MONAI ``SupervisedEvaluator`` over :class:`InferenceDataset` batches.

    Returns ``(templates (M, C, *S), None, (), {"texts": [...], "covariates": [...]})``; the evaluator
    calls ``inferer(templates, network, texts=..., covariates=...)``.
    """

    def __call__(
        self,
        batchdata: Sequence[Mapping[str, Any]],
        device: Any = None,
        non_blocking: bool = False,
        **kwargs: Any,
    ):
        items = list(batchdata)
        src = [i["source"].as_tensor() if hasattr(i["source"], "as_tensor") else i["source"] for i in items]
        shapes = {tuple(s.shape) for s in src}
        if len(shapes) != 1:
            names = [i.get("name") for i in items]
            raise ValueError(f"templates of one batch must share a shape, got {sorted(shapes)} for {names}.")
        templates = torch.stack(src).to(device=device, dtype=torch.float32, non_blocking=non_blocking)
        covs = [dict(i.get("covariates") or {}) for i in items]
        return templates, None, (), {"texts": [str(i.get("text") or "") for i in items], "covariates": covs}


class IGGInferer(Inferer):
    """MONAI ``Inferer`` that samples IGG sequences: ``inferer(templates, diffusion, texts, covariates)``.

    Args:
        autoencoder: the trained stage-1 model.
        text_encoder: text encoder (None: instructions must be empty).
        scheduler: a MONAI scheduler (default DDIM matching the diffusion model).
        num_samples: sequences per template.
        image_scale, text_scale: dual-guidance scales.
        num_inference_steps: denoising steps.
        confidence_samples: samples of the confidence band per template (0: no band).
        confidence_batch_size: samples generated at once for the band.
        batch_size: samples denoised together.
        seed: seed of the sampling noise (each call advances it, so batches differ).
        progress: progress bar.
        parse_instructions: let the sampler fill missing covariates from the instruction texts.

    Returns (``__call__``): dict with ``"samples"`` (:class:`~monai_igg.engines.sampler.IGGSample`, M *
    num_samples rows) and ``"confidence"`` (list of M :class:`ConfidenceBand`, or None).
    """

    def __init__(
        self,
        autoencoder: nn.Module,
        text_encoder: Any = None,
        scheduler: Any = None,
        num_samples: int = 4,
        image_scale: float = 1.0,
        text_scale: float = 1.0,
        num_inference_steps: int | None = 50,
        confidence_samples: int = 0,
        confidence_batch_size: int = 50,
        batch_size: int | None = None,
        seed: int = 0,
        progress: bool = False,
        parse_instructions: bool = True,
    ) -> None:
        super().__init__()
        if num_samples < 1 or confidence_samples < 0:
            raise ValueError(
                f"num_samples must be >= 1 and confidence_samples >= 0, got {num_samples}, "
                f"{confidence_samples}."
            )
        self.autoencoder = autoencoder
        self.text_encoder = text_encoder
        self.scheduler = scheduler
        self.num_samples = int(num_samples)
        self.image_scale, self.text_scale = float(image_scale), float(text_scale)
        self.num_inference_steps = num_inference_steps
        self.confidence_samples = int(confidence_samples)
        self.confidence_batch_size = int(confidence_batch_size)
        self.batch_size = batch_size
        self.seed = int(seed)
        self.progress = progress
        self.parse_instructions = bool(parse_instructions)
        self._calls = 0
        self._sampler = None

    def sampler(self, network: nn.Module, device: Any):
        from monai_igg.engines.sampler import IGGSampler

        if self._sampler is None or self._sampler.diffusion is not network:
            self._sampler = IGGSampler(
                self.autoencoder.to(device).eval(),
                network,
                self.text_encoder,
                scheduler=self.scheduler,
                device=device,
                progress=self.progress,
                parse_instructions=self.parse_instructions,
            )
        return self._sampler

    def __call__(
        self,
        inputs: torch.Tensor,
        network: nn.Module,
        *args: Any,
        texts: Any = None,
        covariates: Any = None,
        **kwargs: Any,
    ) -> dict[str, Any]:
        sampler = self.sampler(network, inputs.device)
        if self.text_encoder is None and texts is not None:
            # no text encoder configured: every instruction is the null text (covariate tokens still apply)
            texts = None
        if getattr(network, "covariate_embedding", None) is None:
            covariates = None  # a model trained without covariate tokens
        gen = torch.Generator(device=inputs.device).manual_seed(self.seed + self._calls)
        self._calls += 1
        samples = sampler.sample(
            inputs,
            texts,
            covariates,
            num_samples=self.num_samples,
            image_scale=self.image_scale,
            text_scale=self.text_scale,
            num_inference_steps=self.num_inference_steps,
            generator=gen,
            batch_size=self.batch_size,
        )
        bands = None
        if self.confidence_samples > 0:
            texts_l = [texts] * inputs.shape[0] if isinstance(texts, str) or texts is None else list(texts)
            covs = list(covariates) if isinstance(covariates, Sequence) else [covariates] * inputs.shape[0]
            bands = [
                sampler.confidence(
                    inputs[m : m + 1],
                    texts_l[m],
                    [covs[m]] if covs[m] is not None else None,
                    num_samples=self.confidence_samples,
                    batch_size=self.confidence_batch_size,
                    image_scale=self.image_scale,
                    text_scale=self.text_scale,
                    num_inference_steps=self.num_inference_steps,
                    generator=gen,
                )
                for m in range(inputs.shape[0])
            ]
        return {"samples": samples, "confidence": bands}


def _frame_times(covariates: Mapping[str, Any] | None, num_steps: int) -> tuple[list[float] | None, str]:
    """Frame times for figure labels: frame k of a geodesic ray to ``tau`` lies at ``k / T * tau``."""
    cov = dict(covariates or {})
    for key, unit in (("interval_years", "y"), ("interval_hours", "h")):
        value = cov.get(key)
        if isinstance(value, (int, float)) and math.isfinite(float(value)):
            return [float(value) * k / max(num_steps, 1) for k in range(num_steps + 1)], unit
    return None, ""


def _save_rgb_png(image: torch.Tensor, path: Path) -> Path:
    from PIL import Image

    arr = np.clip(np.moveaxis(image[:3].numpy(), 0, -1), 0.0, 1.0)
    Image.fromarray((arr * 255 + 0.5).astype(np.uint8)).save(path)
    return path


class IGGSampleWriter:
    """Evaluator handler writing each template's samples and a ``summary.json`` at the end.

    Per template (folder ``output_dir/<name>/``): for every sample ``k`` the sequence and its DetJac maps
    as NIfTI (``sample{k}_images.nii.gz``, ``sample{k}_detjac.nii.gz``, the template's affine; time on
    the 4th axis), a PNG montage of the frames above their DetJac maps, an animated GIF, optionally the
    velocities (``sample{k}_velocity.nii.gz``, components last); with a confidence band
    ``confidence.png`` and ``confidence_{mean,std,lower,upper}.nii.gz``; and ``template.nii.gz``.

    Args:
        output_dir: the output folder.
        save_nifti, save_png, save_gif, save_velocities: which files to write.
        zoom: integer up-scaling of PNG / GIF tiles.
        detjac_range: DetJac values at full blue / red in the montage.
        gif_duration_ms: frame duration of the GIF.
    """

    def __init__(
        self,
        output_dir: PathLike,
        save_nifti: bool = True,
        save_png: bool = True,
        save_gif: bool = True,
        save_velocities: bool = False,
        zoom: int = 2,
        detjac_range: Sequence[float] = (0.5, 2.0),
        gif_duration_ms: int = 250,
    ) -> None:
        self.output_dir = Path(output_dir)
        self.save_nifti, self.save_png, self.save_gif = save_nifti, save_png, save_gif
        self.save_velocities = save_velocities
        self.zoom = int(zoom)
        self.detjac_range = (float(detjac_range[0]), float(detjac_range[1]))
        self.gif_duration_ms = int(gif_duration_ms)
        self.records: list[dict[str, Any]] = []

    def attach(self, engine: Any) -> None:
        from ignite.engine import Events

        engine.add_event_handler(Events.STARTED, self._reset)
        engine.add_event_handler(Events.ITERATION_COMPLETED, self._write_batch)
        engine.add_event_handler(Events.COMPLETED, self._write_summary)

    def _reset(self, engine: Any) -> None:
        self.records = []

    def _write_batch(self, engine: Any) -> None:
        from monai_igg.data.io import save_field, save_image
        from monai_igg.engines.writers import (
            save_confidence_png,
            save_gif,
            save_montage_png,
            save_sequence_nifti,
        )

        items = engine.state.batch
        out = engine.state.output[Keys.PRED]
        res, bands = out["samples"], out["confidence"]
        idx = res.template_index.cpu()
        for m, item in enumerate(items):
            folder = self.output_dir / str(item["name"])
            folder.mkdir(parents=True, exist_ok=True)
            tmpl = item["source"]
            files: list[str] = []
            affine = tmpl.affine if hasattr(tmpl, "affine") else None
            if self.save_nifti:
                plain_tmpl = (tmpl.as_tensor() if hasattr(tmpl, "as_tensor") else tmpl).cpu()
                if plain_tmpl.shape[0] == 1:
                    files.append(str(save_image(plain_tmpl, folder / "template.nii.gz", affine)))
                else:  # RGB label maps (plants): as an image
                    files.append(str(_save_rgb_png(plain_tmpl, folder / "template.png")))
            rows = torch.nonzero(idx == m).reshape(-1).tolist()
            times, unit = _frame_times(item.get("covariates"), res.images.shape[1] - 1)
            sample_stats = []
            for k, r in enumerate(rows):
                images, detjac = res.images[r].cpu(), res.detjac[r].cpu()
                stem = f"sample{k:02d}"
                if self.save_nifti:
                    files += map(str, save_sequence_nifti(images, folder, stem, template=tmpl, detjac=detjac))
                if self.save_velocities:
                    files.append(
                        str(
                            save_field(
                                res.velocities[r].cpu(),
                                folder / f"{stem}_velocity.nii.gz",
                                affine,
                                geodesic=True,
                            )
                        )
                    )
                if self.save_png:
                    files.append(
                        str(
                            save_montage_png(
                                images,
                                folder / f"{stem}_montage.png",
                                detjac=detjac,
                                zoom=self.zoom,
                                detjac_range=self.detjac_range,
                                times=times,
                                time_unit=unit,
                            )
                        )
                    )
                if self.save_gif:
                    files.append(
                        str(
                            save_gif(
                                images,
                                folder / f"{stem}.gif",
                                zoom=self.zoom,
                                duration_ms=self.gif_duration_ms,
                            )
                        )
                    )
                sample_stats.append(
                    {
                        "sample": k,
                        "folding_fraction": float(res.folding_fraction[r]),
                        "detjac_min": float(detjac.min()),
                        "detjac_max": float(detjac.max()),
                    }
                )
            record: dict[str, Any] = {
                "name": str(item["name"]),
                "template": str(item.get("source_path", "")),
                "text": str(item.get("text", "")),
                "covariates": {
                    k: (v if isinstance(v, (int, float, str)) else str(v))
                    for k, v in dict(item.get("covariates") or {}).items()
                },
                "num_samples": len(rows),
                "samples": sample_stats,
            }
            if bands is not None:
                band = bands[m]
                if self.save_png:
                    files.append(str(save_confidence_png(
                        band, folder / "confidence.png", zoom=self.zoom, times=times, time_unit=unit
                    )))
                if self.save_nifti:
                    for key in ("mean", "std", "lower", "upper"):
                        files += map(
                            str,
                            save_sequence_nifti(
                                getattr(band, key).cpu(), folder, f"confidence_{key}", template=tmpl
                            ),
                        )
                record["confidence"] = {
                    "num_samples": band.num_samples,
                    "max_std": float(band.std.max()),
                    "folding_fraction": float(band.folding_fraction),
                }
            record["files"] = [os.path.relpath(f, self.output_dir) for f in files]
            self.records.append(record)

    def _write_summary(self, engine: Any) -> None:
        self.output_dir.mkdir(parents=True, exist_ok=True)
        doc = {"num_templates": len(self.records), "items": self.records}
        (self.output_dir / "summary.json").write_text(json.dumps(doc, indent=2) + "\n")
        n = sum(r["num_samples"] for r in self.records)
        logger.info(
            f"IGG inference: {n} sequences of {len(self.records)} templates written to {self.output_dir}"
        )


# --------------------------------------------------------------------------------------------------
# evaluation
# --------------------------------------------------------------------------------------------------
def spearman(x: Sequence[float], y: Sequence[float]) -> float:
    """Spearman rank correlation (:func:`scipy.stats.spearmanr`, average ranks for ties); NaN when either
    side is constant (a model that ignores its dose gives NaN per cell set, not an error)."""
    from scipy.stats import spearmanr

    a, b = np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64)
    if a.shape != b.shape or a.ndim != 1:
        raise ValueError(f"x and y must be 1-d of equal length, got {a.shape} and {b.shape}.")
    if len(a) < 2 or np.ptp(a) == 0 or np.ptp(b) == 0:
        return float("nan")
    return float(spearmanr(a, b).statistic)


def region_expansion(detjac: torch.Tensor, region: torch.Tensor) -> torch.Tensor:
    """Weighted mean Jacobian determinant ``(N,)`` of ``(N, 1, *S)`` maps over ``(N, 1, *S)`` region weights:
    the relative volume of the region after the deformation (> 1 expansion)."""
    w = region.clamp_min(0).to(detjac.dtype)
    return (detjac * w).flatten(1).sum(1) / w.flatten(1).sum(1).clamp_min(1e-8)


def _region(item: Mapping[str, Any], key: str, task: str, which: str) -> torch.Tensor | None:
    """Region map of the source / target: a datalist map (e.g. ventricles) or, for plants, the foreground."""
    name = f"{which}_{key}" if key != "foreground" else which
    x = item.get(name)
    if not isinstance(x, torch.Tensor):
        return None
    x = x.as_tensor() if hasattr(x, "as_tensor") else x
    if key == "foreground":
        return (x.sum(0, keepdim=True) > 0).to(torch.float32)
    return x[:1].to(torch.float32)


def _fmt(x: Any, nd: int = 4) -> str:
    if isinstance(x, float):
        return "n/a" if math.isnan(x) else f"{x:.{nd}f}"
    return str(x)


@torch.no_grad()
def evaluate_igg(
    autoencoder: nn.Module,
    diffusion: nn.Module,
    datalist: PathLike,
    output_dir: PathLike,
    text_encoder: Any = None,
    data_list_key: str = "test",
    task: str = "brain",
    device: Any = "cpu",
    scheduler: Any = None,
    num_samples: int = 8,
    num_inference_steps: int | None = 50,
    image_scale: float = 1.0,
    text_scale: float = 1.0,
    batch_size: int = 16,
    max_pairs: int | None = None,
    ssim_win_size: int = 7,
    data_range: float = 1.0,
    shooting_method: str = "rk4",
    dose_covariate: str = "interval_years",
    dose_values: Sequence[float] = (0.5, 1.0, 2.0, 3.0, 4.0, 5.0),
    dose_groups: Mapping[str, Sequence[Any]] | None = None,
    dose_region: str = "ventricles",
    dose_samples: int = 4,
    max_templates: int | None = None,
    seed: int = 0,
    plot: bool = True,
) -> dict[str, Any]:
    """Evaluate a trained IGG model on the held-out pairs; write ``report.json`` and ``report.md``.

    1. **Geodesic error** (stage 1): per time step, velocity MAE / relative L2, deformation error and image
       error of the latent path ``D(G^t(E(s, f)))`` against the EPDiff geodesic shot from its own ``v0``
       (paper Fig. 2 right); relative L2 of the learned ``v0`` against the ground-truth ``v0`` when the
       datalist has one (the simulated cohorts); SSIM of ``s o phi_1^-1`` against the real follow-up;
       folded-voxel fraction of the learned flows.
    2. **Generation** (stage 2): per pair ``num_samples`` sequences with the pair's real instruction and
       covariates; SSIM of the mean last frame and of each sample against the real follow-up, beside the
       SSIM of the template itself (the no-change baseline); fraction of samples without a folded voxel.
    3. **Dose-response**: per held-out template (one per subject), for each value of ``dose_covariate``
       in ``dose_values`` and each group value (e.g. diagnosis CN / AD), ``dose_samples`` sequences; the
       response is the weighted mean DetJac of ``phi_1`` over the template's ``dose_region`` map (the
       ventricles: relative ventricular volume; ``"foreground"``: plant area). Reported: Spearman rho of
       response vs dose per group, the fraction of (template, dose) cells where the last group responds
       more than the first, and on the held-out pairs the sampled response against the ground-truth
       region volume ratio.

    Args:
        autoencoder, diffusion, text_encoder: the trained models.
        datalist, data_list_key, task: the held-out pairs (with targets).
        output_dir: report folder.
        device, scheduler, num_inference_steps, image_scale, text_scale, batch_size: sampling settings.
        num_samples: samples per pair for the generation metrics.
        max_pairs: evaluate the first N pairs (None: all).
        ssim_win_size, data_range: SSIM settings (the window shrinks to fit small images).
        shooting_method: EPDiff integrator of the numerical reference.
        dose_covariate, dose_values, dose_groups, dose_region, dose_samples, max_templates: dose-response.
        seed: sampling seed.
        plot: also write ``geodesic_error.png`` and ``dose_response.png``.

    Returns:
        the report dict (also in ``report.json``).

    Raises:
        ValueError: an empty split.
    """
    from monai.metrics import SSIMMetric

    from monai_igg.data import LongitudinalDataset
    from monai_igg.engines.sampler import IGGSampler
    from monai_igg.metrics.geodesic_error import geodesic_errors
    from monai_igg.metrics.topology import folding_fraction

    device = torch.device(device)
    out_dir = Path(check_output_dir(output_dir))
    ds = LongitudinalDataset(datalist, data_list_key=data_list_key, task=task, load_ground_truth=True)
    items = [ds[i] for i in range(len(ds) if max_pairs is None else min(len(ds), int(max_pairs)))]
    if not items:
        raise ValueError(f"datalist '{datalist}' has no {data_list_key!r} pairs to evaluate.")
    plain = lambda x: (x.as_tensor() if hasattr(x, "as_tensor") else x).to(device, torch.float32)  # noqa: E731
    src = torch.stack([plain(i["source"]) for i in items])
    tgt = torch.stack([plain(i["target"]) for i in items])
    spatial = src.shape[2:]
    win = max(3, min(int(ssim_win_size), *spatial))
    win -= 1 - win % 2  # odd window that fits the image
    ssim = SSIMMetric(spatial_dims=len(spatial), data_range=data_range, win_size=win, reduction="none")
    ae = autoencoder.to(device).eval()
    diffusion = diffusion.to(device).eval()
    report: dict[str, Any] = {
        "datalist": str(datalist),
        "split": data_list_key,
        "task": task,
        "pairs": len(items),
        "image_shape": list(spatial),
        "device": str(device),
    }

    # ------------------------------------------------------------------ 1. stage 1
    curves: dict[str, list[torch.Tensor]] = {}
    warped_last, v0_err, folds = [], [], []
    for start in range(0, len(items), batch_size):
        s, f = src[start : start + batch_size], tgt[start : start + batch_size]
        out = ae(s, f)
        ref = ae(s, f, path="numerical", shooting_method=shooting_method)
        errs = geodesic_errors(
            out["velocities"], ref["velocities"], source=s, pred_phi=out["phi"], pred_phi_inv=out["phi_inv"]
        )
        for k, v in errs.items():
            curves.setdefault(k, []).append(v.cpu())
        warped_last.append(out["warped"][:, -1])
        folds.append(folding_fraction(out["phi"], sequence=True).reshape(-1).cpu())
        for j, item in enumerate(items[start : start + batch_size]):
            gt = item.get("v0")
            if isinstance(gt, torch.Tensor) and tuple(gt.shape) == tuple(out["velocities"].shape[2:]):
                pred = out["velocities"][j, 0]
                v0_err.append(float((pred - plain(gt)).norm() / plain(gt).norm().clamp_min(1e-8)))
    per_step = {k: torch.cat(v) for k, v in curves.items()}
    reg_ssim = ssim(torch.cat(warped_last), tgt).reshape(-1)
    base_ssim = ssim(src, tgt).reshape(-1)
    fold = torch.cat(folds)
    report["geodesic"] = {
        "per_step": {k: v.mean(0).tolist() for k, v in per_step.items()},
        "mean": {k: float(v[:, 1:].mean()) for k, v in per_step.items()},  # step 0 is the shared v0
        "v0_relative_l2_vs_ground_truth": float(np.mean(v0_err)) if v0_err else None,
        "registration_ssim": float(reg_ssim.mean()),
        "template_ssim": float(base_ssim.mean()),
        "folding_fraction": float(fold.mean()),
        "pairs_with_folding": int((fold > 0).sum()),
    }
    if plot:
        from monai_igg.metrics.plot import plot_geodesic_errors

        plot_geodesic_errors(per_step, out_dir / "geodesic_error.png", title="latent path vs EPDiff")

    # ------------------------------------------------------------------ 2. generation
    sampler = IGGSampler(ae, diffusion, text_encoder, scheduler=scheduler, device=device, progress=False)
    kw = dict(
        image_scale=image_scale,
        text_scale=text_scale,
        num_inference_steps=num_inference_steps,
        batch_size=batch_size,
    )
    keys = _COVARIATE_KEYS[task]
    # without a text encoder every instruction is the null text (covariate tokens still apply)
    texts = [str(i.get("text") or "") for i in items] if text_encoder is not None else None
    covs = [{k: i[k] for k in keys if i.get(k) is not None} for i in items]
    if getattr(diffusion, "covariate_embedding", None) is None:
        covs = None  # a model trained without covariate tokens
    gen = torch.Generator(device=device).manual_seed(seed)
    res = sampler.sample(src, texts, covs, num_samples=num_samples, generator=gen, **kw)
    last = res.images[:, -1]
    mean_last = last.reshape(len(items), num_samples, *last.shape[1:]).mean(1)
    per_sample = ssim(last, tgt[res.template_index]).reshape(-1)
    of_mean = ssim(mean_last, tgt).reshape(-1)
    folded = res.folding_fraction > 0
    report["generation"] = {
        "samples_per_pair": num_samples,
        "ssim_mean_sample": float(of_mean.mean()),
        "ssim_per_sample": float(per_sample.mean()),
        "ssim_template": float(base_ssim.mean()),
        "fraction_samples_without_folding": float(1.0 - folded.float().mean()),
        "detjac_min": float(res.detjac.min()),
        "detjac_max": float(res.detjac.max()),
    }
    # sampled vs ground-truth response of the region on the real pairs
    sampled_resp, true_resp = [], []
    for j, item in enumerate(items):
        r_s = _region(item, dose_region, task, "source")
        r_t = _region(item, dose_region, task, "target")
        if r_s is None or r_t is None or float(r_s.sum()) <= 0:
            continue
        rows = res.template_index == j
        resp = region_expansion(
            res.detjac[rows, -1], r_s.to(device)[None].expand(int(rows.sum()), *r_s.shape)
        )
        sampled_resp.append(float(resp.mean()))
        true_resp.append(float(r_t.sum() / r_s.sum()))
    if sampled_resp:
        report["generation"]["region_response"] = {
            "region": dose_region,
            "sampled_mean": float(np.mean(sampled_resp)),
            "ground_truth_mean": float(np.mean(true_resp)),
            "mean_absolute_error": float(np.mean(np.abs(np.subtract(sampled_resp, true_resp)))),
            "mean_true_change": float(np.mean(np.abs(np.asarray(true_resp) - 1.0))),
            "spearman_vs_ground_truth": spearman(sampled_resp, true_resp) if len(true_resp) > 1 else None,
        }

    # ------------------------------------------------------------------ 3. dose-response
    ranges = diffusion.training_ranges() if hasattr(diffusion, "training_ranges") else {}
    dose_report = evaluate_dose_response(
        sampler, items, task=task, text_encoder=text_encoder, datalist=datalist, dose_covariate=dose_covariate,
        dose_values=dose_values, dose_groups=dose_groups, dose_region=dose_region, dose_samples=dose_samples,
        max_templates=max_templates, seed=seed, training_range=ranges.get(dose_covariate),
        plot_path=out_dir / "dose_response.png" if plot else None, **kw,
    )
    report["dose_response"] = dose_report
    (out_dir / "report.json").write_text(json.dumps(report, indent=2, default=str) + "\n")
    (out_dir / "report.md").write_text(_markdown(report))
    logger.info(f"IGG evaluation report written to {out_dir / 'report.md'}")
    return report


def evaluate_dose_response(
    sampler: Any,
    items: Sequence[Mapping[str, Any]],
    task: str = "brain",
    text_encoder: Any = None,
    datalist: PathLike | None = None,
    dose_covariate: str = "interval_years",
    dose_values: Sequence[float] = (0.5, 1.0, 2.0, 3.0, 4.0, 5.0),
    dose_groups: Mapping[str, Sequence[Any]] | None = None,
    dose_region: str = "ventricles",
    dose_samples: int = 4,
    max_templates: int | None = None,
    seed: int = 0,
    training_range: Sequence[float] | None = None,
    plot_path: PathLike | None = None,
    **sample_kwargs: Any,
) -> dict[str, Any]:
    """Dose-response of a sampler: does the generated change follow the requested covariate?

    For each template (one per subject of ``items``), each group value (e.g. diagnosis CN / AD) and each
    value of ``dose_covariate``, ``dose_samples`` sequences are sampled with that instruction; the response
    is the weighted mean DetJac of ``phi_1`` over the template's ``dose_region`` map. When ``datalist`` is a
    simulated cohort that saved each subject's progression, every cell also gets its true response
    (:func:`monai_igg.data.simulate.ground_truth_response`).

    Args:
        sampler: an :class:`~monai_igg.engines.sampler.IGGSampler` (anything with its ``sample`` and
            ``diffusion``).
        items: loaded datalist items (``source`` image, covariates, region maps).
        task: ``"brain"`` or ``"plant"``.
        text_encoder: None: the instructions are the null text (covariates still apply).
        datalist: the datalist file, for the ground truth of simulated cohorts.
        dose_covariate, dose_values: the covariate varied and its values.
        dose_groups: ``{covariate: [values]}`` of one grouping covariate (the last group is compared
            with the first).
        dose_region: ``"ventricles"`` (brain) or ``"foreground"`` (plant).
        dose_samples: samples per cell.
        max_templates: use the first N templates.
        seed: sampling seed.
        training_range: the dose covariate's training range (shown in the plot and the report).
        plot_path: where to write the dose-response plot (None: no plot).
        sample_kwargs: passed to ``sampler.sample`` (scales, steps, batch size).

    Returns:
        the ``dose_response`` section of the evaluation report (per group Spearman rho of response vs
        dose, per-value means and spread, last-above-first fraction, ground truth when known, the cells).

    Raises:
        ValueError: more than one grouping covariate.
    """
    from monai_igg.data.dataset import build_text

    device = sampler.device
    plain = lambda x: (x.as_tensor() if hasattr(x, "as_tensor") else x).to(device, torch.float32)  # noqa: E731
    keys = _COVARIATE_KEYS[task]
    templates: dict[str, dict] = {}
    for item in items:
        templates.setdefault(str(item.get("subject")), item)
    tmpl_items = [t for t in templates.values() if _region(t, dose_region, task, "source") is not None]
    if max_templates is not None:
        tmpl_items = tmpl_items[: int(max_templates)]
    groups = {k: list(v) for k, v in (dose_groups or {}).items()}
    if len(groups) > 1:
        raise ValueError(f"dose_groups takes one covariate (e.g. diagnosis), got {list(groups)}.")
    g_key, g_values = next(iter(groups.items())) if groups else (None, [None])
    cells, c_src, c_txt, c_cov, c_reg = [], [], [], [], []
    for ti, item in enumerate(tmpl_items):
        for g in g_values:
            for dose in dose_values:
                meta = {k: item[k] for k in keys if item.get(k) is not None}
                meta[dose_covariate] = float(dose)
                if g_key is not None:
                    meta[g_key] = g
                try:
                    text = (
                        build_text({**item, **meta, "text": None}, task=task)
                        if text_encoder is not None
                        else ""
                    )
                except (KeyError, ValueError):
                    text = ""
                cells.append({"template": ti, "group": g, "dose": float(dose)})
                c_src.append(plain(item["source"]))
                c_txt.append(text)
                c_cov.append(meta)
                c_reg.append(_region(item, dose_region, task, "source").to(device))
    dose_report: dict[str, Any] = {
        "covariate": dose_covariate,
        "values": [float(d) for d in dose_values],
        "region": dose_region,
        "templates": len(tmpl_items),
        "samples_per_cell": dose_samples,
        "group_key": g_key,
        "groups": {},
    }
    if training_range is not None:
        dose_report["training_range"] = [float(x) for x in training_range]
    if cells:
        gen = torch.Generator(device=device).manual_seed(seed + 1)
        if getattr(sampler.diffusion, "covariate_embedding", None) is None:
            c_cov = None
        res_d = sampler.sample(
            torch.stack(c_src), c_txt, c_cov, num_samples=dose_samples, generator=gen, **sample_kwargs
        )
        regions = torch.stack(c_reg)[res_d.template_index]
        resp = region_expansion(res_d.detjac[:, -1], regions).reshape(len(cells), dose_samples).mean(1).cpu()
        for c, r in zip(cells, resp.tolist()):
            c["response"] = r
        truth = _counterfactual_truth(datalist, tmpl_items, cells, g_key, dose_covariate, dose_region, task)
        if truth is not None:
            for c, t in zip(cells, truth):
                c["ground_truth"] = t
            err = [abs(c["response"] - c["ground_truth"]) for c in cells]
            change = [abs(c["ground_truth"] - 1.0) for c in cells]
            dose_report["ground_truth"] = {
                "mean_absolute_error": float(np.mean(err)),
                "mean_true_change": float(np.mean(change)),
                "spearman_vs_ground_truth": spearman([c["response"] for c in cells], truth),
            }
        for g in g_values:
            sel = [c for c in cells if c["group"] == g]
            doses = [c["dose"] for c in sel]
            vals = [c["response"] for c in sel]
            means = [
                float(np.mean([c["response"] for c in sel if c["dose"] == float(d)])) for d in dose_values
            ]
            dose_report["groups"][str(g) if g is not None else "all"] = {
                "spearman": spearman(doses, vals) if len(set(doses)) > 1 else None,
                "spearman_of_means": spearman(list(dose_values), means) if len(dose_values) > 1 else None,
                "mean_response_per_value": means,
                "std_response_per_value": [
                    float(np.std([c["response"] for c in sel if c["dose"] == float(d)])) for d in dose_values
                ],
            }
            if all("ground_truth" in c for c in sel):
                dose_report["groups"][str(g) if g is not None else "all"]["ground_truth_per_value"] = [
                    float(np.mean([c["ground_truth"] for c in sel if c["dose"] == float(d)])) for d in dose_values
                ]
        if g_key is not None and len(g_values) > 1:
            lo, hi = g_values[0], g_values[-1]
            table = {(c["template"], c["dose"], c["group"]): c["response"] for c in cells}
            pairs = [
                (table[(t, d, hi)], table[(t, d, lo)]) for t in range(len(tmpl_items)) for d in dose_values
            ]
            dose_report["last_group_above_first_fraction"] = float(np.mean([a > b for a, b in pairs]))
            dose_report["compared_groups"] = [str(lo), str(hi)]
        dose_report["cells"] = cells
        if plot_path is not None:
            _plot_dose(dose_report, Path(plot_path))
    return dose_report


def _plot_dose(dose: Mapping[str, Any], path: Path) -> None:
    """Response against the dose per group: sampled mean +- std over templates, and the ground truth."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(5.6, 4.0), dpi=120)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    colours = ["tab:blue", "tab:red", "tab:green", "tab:purple", "tab:orange"]
    x = np.asarray(dose["values"], dtype=float)
    for k, (name, g) in enumerate(dose["groups"].items()):
        col = colours[k % len(colours)]
        mean = np.asarray(g["mean_response_per_value"])
        std = np.asarray(g.get("std_response_per_value") or np.zeros_like(mean))
        ax.plot(x, mean, marker="o", color=col, label=f"{name}: IGG samples (mean over templates)")
        ax.fill_between(x, mean - std, mean + std, color=col, alpha=0.15, linewidth=0)
        if g.get("ground_truth_per_value"):
            ax.plot(x, g["ground_truth_per_value"], linestyle="--", color=col, label=f"{name}: ground truth")
    ax.axhline(1.0, color="0.6", linewidth=0.8)
    unit = {"interval_years": "interval (years)", "interval_hours": "interval (hours)"}.get(
        dose["covariate"], dose["covariate"]
    )
    ax.set_xlabel(unit)
    ax.set_ylabel(f"{dose['region']} volume ratio (mean DetJac of phi_1)")
    title = f"Dose-response on {dose['templates']} held-out templates"
    rng = dose.get("training_range")
    if rng:
        ax.axvspan(rng[1], max(rng[1], float(x.max())), color="0.9", zorder=0)
        title += f"\n(shaded: beyond the training range {rng[0]:g}-{rng[1]:g})"
    ax.set_title(title, fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="upper left")
    fig.tight_layout()
    fig.savefig(path, format="png")


def _counterfactual_truth(
    datalist: PathLike,
    templates: Sequence[Mapping[str, Any]],
    cells: Sequence[Mapping[str, Any]],
    group_key: str | None,
    dose_covariate: str,
    region: str,
    task: str,
) -> list[float] | None:
    """True response of each dose cell when the datalist is a simulated cohort with saved progressions."""
    from monai_igg.data.io import load_field
    from monai_igg.data.simulate import ground_truth_response

    if datalist is None or task != "brain" or dose_covariate != "interval_years" or group_key not in (
        None, "diagnosis"
    ):
        return None
    doc = json.loads(Path(datalist).read_text())
    params, voxel_mm = doc.get("params"), doc.get("voxel_mm")
    if not params or voxel_mm is None or not all(isinstance(t.get("progression"), str) for t in templates):
        return None
    directions = [load_field(t["progression"]) for t in templates]
    out = []
    for c in cells:
        t = templates[c["template"]]
        d = directions[c["template"]]
        d = d.as_tensor() if hasattr(d, "as_tensor") else d
        out.append(
            ground_truth_response(
                d, _region(t, region, task, "source"), params, float(voxel_mm),
                diagnosis=str(c["group"] if group_key else t["diagnosis"]), age=float(t["age"]),
                interval_years=float(c["dose"]),
            )
        )
    return out


def report_summary(report: Mapping[str, Any], report_path: PathLike | None = None) -> str:
    """A few lines a person reads at the end of the main job: what the model learned, and where the report is.

    Args:
        report: as returned by :func:`evaluate_igg`.
        report_path: the ``report.md`` file to point at.

    Returns:
        the summary text (also what the bundle's ``evaluate`` run prints).
    """
    g, gen, d = report["geodesic"], report["generation"], report["dose_response"]
    lines = ["IGG main-job summary (held-out pairs: " + str(report["pairs"]) + ")"]
    for name, grp in d.get("groups", {}).items():
        rho = grp.get("spearman")
        means = ", ".join(f"{v:.3f}" for v in grp["mean_response_per_value"])
        lines.append(
            f"  dose-response {name}: Spearman rho {rho:.2f} ({d['covariate']} {d['values']} -> {means})"
            if rho is not None else f"  dose-response {name}: n/a"
        )
    if "last_group_above_first_fraction" in d:
        lo, hi = d["compared_groups"]
        lines.append(f"  {hi} > {lo} at equal {d['covariate']}: {100 * d['last_group_above_first_fraction']:.0f} %")
    gt = d.get("ground_truth")
    if gt:
        lines.append(
            f"  dose cells vs ground truth: Spearman {gt['spearman_vs_ground_truth']:.2f}, "
            f"MAE {gt['mean_absolute_error']:.3f} (mean true change {gt['mean_true_change']:.3f})"
        )
    rr = gen.get("region_response")
    if rr and rr.get("spearman_vs_ground_truth") is not None:
        lines.append(
            f"  sampled vs true {rr['region']} change on the real pairs: Spearman {rr['spearman_vs_ground_truth']:.2f},"
            f" MAE {rr['mean_absolute_error']:.3f} (mean true change {rr['mean_true_change']:.3f})"
        )
    v0 = g.get("v0_relative_l2_vs_ground_truth")
    if v0 is not None:
        lines.append(f"  learned v0 vs ground-truth v0: relative L2 {v0:.2f}")
    lines.append(
        f"  folding: {100 * gen['fraction_samples_without_folding']:.1f} % of samples fold-free "
        f"(DetJac {gen['detjac_min']:.3f}..{gen['detjac_max']:.3f})"
    )
    lines.append(
        f"  SSIM of the mean sample vs follow-up {gen['ssim_mean_sample']:.4f} "
        f"(template alone {gen['ssim_template']:.4f})"
    )
    if report_path is not None:
        lines.append(f"  report: {report_path}")
    return "\n".join(lines)


def print_report_summary(report: Mapping[str, Any], output_dir: PathLike) -> str:
    """Print :func:`report_summary` (pointing at ``output_dir/report.md``) and return it."""
    text = report_summary(report, Path(output_dir) / "report.md")
    print(text, flush=True)
    return text


def _markdown(r: Mapping[str, Any]) -> str:
    g, gen, d = r["geodesic"], r["generation"], r["dose_response"]
    lines = [
        "# IGG evaluation report",
        "",
        f"Datalist `{r['datalist']}`, split `{r['split']}`: {r['pairs']} pairs, images {r['image_shape']}, "
        f"device {r['device']}.",
        "",
        "## 1. Geodesic error of the latent path vs EPDiff (stage 1)",
        "",
        "| metric | mean over steps 1..T | per step t = 0..T |",
        "|---|---|---|",
    ]
    for k, v in g["per_step"].items():
        lines.append(f"| {k} | {_fmt(g['mean'][k])} | {' '.join(_fmt(x, 4) for x in v)} |")
    v0 = g["v0_relative_l2_vs_ground_truth"]
    lines += [
        "",
        f"- relative L2 of the learned v0 vs the ground-truth v0: {_fmt(v0) if v0 is not None else 'n/a'}",
        f"- registration SSIM (s o phi_1^-1 vs follow-up): {_fmt(g['registration_ssim'])} "
        f"(template itself: {_fmt(g['template_ssim'])})",
        f"- folded-voxel fraction of the learned flows: {_fmt(g['folding_fraction'], 6)} "
        f"({g['pairs_with_folding']} pairs with any folding)",
        "",
        "## 2. Generation vs the real follow-up (stage 2)",
        "",
        f"- samples per pair: {gen['samples_per_pair']}",
        f"- SSIM of the mean sample (last frame): {_fmt(gen['ssim_mean_sample'])}",
        f"- SSIM per sample: {_fmt(gen['ssim_per_sample'])}",
        f"- SSIM of the template itself (no-change baseline): {_fmt(gen['ssim_template'])}",
        f"- samples without any folded voxel: {100 * gen['fraction_samples_without_folding']:.1f} %",
        f"- DetJac range over all samples and frames: {_fmt(gen['detjac_min'])} .. {_fmt(gen['detjac_max'])}",
    ]
    rr = gen.get("region_response")
    if rr:
        rho = rr["spearman_vs_ground_truth"]
        lines.append(
            f"- {rr['region']} volume ratio, sampled vs ground truth: {_fmt(rr['sampled_mean'])} vs "
            f"{_fmt(rr['ground_truth_mean'])} (MAE {_fmt(rr['mean_absolute_error'])}, Spearman "
            f"{_fmt(rho) if rho is not None else 'n/a'})"
        )
    lines += ["", f"## 3. Dose-response ({d['covariate']} -> mean DetJac in {d['region']})", ""]
    if d["groups"]:
        lines += [
            f"{d['templates']} templates, {d['samples_per_cell']} samples per cell.",
            "",
            "| group | Spearman rho | rho of the means | " + " | ".join(f"{v:g}" for v in d["values"]) + " |",
            "|---|---|---|" + "---|" * len(d["values"]),
        ]
        for name, grp in d["groups"].items():
            rho = _fmt(grp["spearman"]) if grp["spearman"] is not None else "n/a"
            rho_m = _fmt(grp["spearman_of_means"]) if grp["spearman_of_means"] is not None else "n/a"
            lines.append(
                f"| {name} | {rho} | {rho_m} | "
                + " | ".join(_fmt(x) for x in grp["mean_response_per_value"])
                + " |"
            )
        for name, grp in d["groups"].items():
            if grp.get("ground_truth_per_value"):
                lines.append(
                    f"| {name}, ground truth | | | " + " | ".join(_fmt(x) for x in grp["ground_truth_per_value"]) + " |"
                )
        if "last_group_above_first_fraction" in d:
            lo, hi = d["compared_groups"]
            lines += [
                "",
                f"- {hi} above {lo} at equal {d['covariate']}: "
                f"{100 * d['last_group_above_first_fraction']:.0f} % of (template, value) cells",
            ]
        gt = d.get("ground_truth")
        if gt:
            lines.append(
                f"- every (template, group, value) cell against its simulated ground truth: Spearman "
                f"{_fmt(gt['spearman_vs_ground_truth'])}, MAE {_fmt(gt['mean_absolute_error'])} "
                f"(mean true change {_fmt(gt['mean_true_change'])})"
            )
        if d.get("training_range"):
            lo_r, hi_r = d["training_range"]
            lines.append(f"- {d['covariate']} seen in training: {lo_r:g} .. {hi_r:g}")
    else:
        lines.append("No template with a region map: dose-response skipped.")
    return "\n".join(lines) + "\n"
