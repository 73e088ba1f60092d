"""Glue between the MONAI bundles in ``bundles/`` and :mod:`monai_igg`: the small pieces a JSON config
cannot express directly, for the training run ids.

- **data**: :func:`simulated_dataset_dir` generates the embedded simulated cohort (brain or plant) on demand
  into a cache folder and returns it; :func:`simulated_templates_dir` simulates only the templates that an
  inference run takes from it (the baselines of a few subjects, identical to the whole cohort's);
  :func:`split_dataset` builds a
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

import hashlib
import json
import logging
import os
import shutil
import uuid
from collections.abc import Mapping, Sequence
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
    log_step,
)

__all__ = [
    "simulated_dataset_dir",
    "simulated_templates_dir",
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
    # the first run simulates every subject (minutes for a large cohort); later runs find it in milliseconds
    with log_step(f"the simulated {task} cohort in {cache_dir} (generated on first use, then reused)", log=logger):
        rank_zero_first(fn, cache_dir, **params)
    return str(cache_dir)


_TEMPLATES_FORMAT = "monai_igg.engines.bundle.simulated_templates_dir/1"


def _brain_cohort_entries(kw: Mapping[str, Any]) -> list[dict[str, Any]]:
    """Every entry of :func:`~monai_igg.data.simulate_brain_cohort`'s datalist without its images: the subjects'
    metadata and follow-up intervals, drawn from the same per-subject random streams in the same order."""
    import numpy as np

    labels = tuple(kw["diagnosis_labels"])
    probs = None if kw["diagnosis_probs"] is None else [float(q) for q in kw["diagnosis_probs"]]
    f_lo, f_hi = (int(n) for n in kw["num_followups"])
    i_lo, i_hi = (float(x) for x in kw["interval_range"])
    age_range = [float(x) for x in kw["age_range"]]
    seeds = np.random.default_rng(kw["seed"]).integers(0, 2**62, size=int(kw["num_subjects"]))
    entries = []
    for i, s in enumerate(seeds):
        rng = np.random.default_rng(int(s))
        dx = str(rng.choice(labels, p=probs))
        age = float(np.round(rng.uniform(*age_range), 1))
        sex = str(rng.choice(["F", "M"]))
        n_fu = int(rng.integers(f_lo, f_hi + 1))
        intervals = np.round(np.cumsum(rng.uniform(i_lo, i_hi, size=n_fu)), 2)
        sid = f"sub-{i:03d}"
        for k, tau in enumerate(intervals, start=1):
            entries.append({
                "subject": sid, "session_source": "ses-0", "session_target": f"ses-{k}", "age": age, "sex": sex,
                "diagnosis": dx, "interval_years": float(tau), "_seed": int(s),
            })
    return entries


def _write_brain_baselines(kw: Mapping[str, Any], subjects: Mapping[str, int], out: Path) -> None:
    """``<out>/<subject>/ses-0.nii.gz`` of the given subjects, computed as :func:`~monai_igg.data.simulate_brain_cohort`
    computes them: the template warped by the subject's random geodesic, its gain field, Rician noise."""
    import torch

    from monai_igg import geodesic as g
    from monai_igg.data.io import save_image

    # the simulator's own helpers: the same size rules and the same noise, so the files are the same
    from monai_igg.data.simulate import _normalise_size, _rician
    from monai_igg.data.template import brain_box, load_template, ventricle_box

    spatial_dims = int(kw["spatial_dims"])
    size = _normalise_size(kw["size"], spatial_dims)
    box_centre = kw.get("box_centre", "ventricles")
    fov = kw.get("field_of_view_mm")
    if fov is not None:
        fov = list((brain_box if box_centre == "brain" else ventricle_box)(fov, spatial_dims)[1])
    metric = g.FluidMetric(alpha=kw["alpha"], gamma=kw["gamma"], power=kw["power"])
    dtype = torch.float64  # the simulator's precision
    tpl = load_template(spatial_dims, size, keys=("image",), dtype=dtype, field_of_view_mm=fov, box_centre=box_centre)
    affine = tpl["image"].affine.clone()
    voxel_mm = float(torch.linalg.norm(affine[:3, :3], dim=0)[:spatial_dims].mean())
    image = tpl["image"].as_tensor()[None]
    for sid, seed in subjects.items():
        gen = torch.Generator().manual_seed(int(seed) % (2**63))
        v_subj = metric.random_velocity(1, size, max_displacement=kw["subject_displacement_mm"] / voxel_mm,
                                        smoothness=kw["subject_smoothness"], generator=gen, dtype=dtype)
        _, phi_inv = g.integrate(g.shoot(v_subj, metric, num_steps=kw["num_steps"], method=kw["method"]))
        anat = g.warp(image, phi_inv[:, -1])
        gain = metric.random_velocity(1, size, 1.0, smoothness=2.0, generator=gen, dtype=dtype)[:, :1]
        src_clean = (anat * (1.0 + kw["gain_std"] * gain)).clamp_min(0.0)
        # the random direction of the subject's progression comes next in its stream: drawn (and not used) so that
        # the noise of the baseline is the cohort's
        metric.random_velocity(1, size, 1.0, smoothness=2.0, generator=gen, dtype=dtype)
        save_image(_rician(src_clean, kw["noise_std"], gen)[0], out / sid / "ses-0.nii.gz", affine)


def _templates_ready(datalist: Path, key: str) -> bool:
    try:
        doc = json.loads(datalist.read_text())
    except (OSError, ValueError):
        return False
    if not isinstance(doc, dict) or doc.get("templates_key") != key:
        return False
    return all((datalist.parent / e["source"]).is_file() for split in ("training", "validation", "test")
               for e in doc.get(split, []))


def simulated_templates_dir(
    cache_dir: PathLike, task: str = "brain", data_list_key: str = "test", max_items: int | None = None,
    **params: Any,
) -> str:
    """The templates that inference takes from the simulated cohort, simulated alone, in a folder of their own.

    An inference run reads only the baselines (``source``) and the metadata of the first ``max_items`` entries of
    one split; the cohort of :func:`simulated_dataset_dir` simulates every subject and every follow-up (minutes
    in 2D, much longer in 3D). Subject ``i`` of :func:`~monai_igg.data.simulate_brain_cohort` depends only on
    ``(seed, i)`` and the split only on the subjects' diagnoses, so the entries are drawn here for every subject
    (cheap), split the same way, and only the baselines of the selected subjects are simulated: the same files as
    the whole cohort's (``tests/test_bundles.py`` compares them). The folder ``<cache_dir>_templates`` holds them
    and a ``datalist.json`` with the selected entries only (each ``target`` names the file of the whole cohort,
    which is not simulated); it is reused while the parameters match.

    Plant sets are simulated whole (they take well under a second), and so is a cohort whose folder already
    holds a datalist (a training run's, reused when its parameters match).

    Args:
        cache_dir: the cohort's folder (:func:`simulated_dataset_dir`'s ``cache_dir``).
        task: ``"brain"`` or ``"plant"``.
        data_list_key: the split inference reads.
        max_items: the number of entries it reads (None: all of the split).
        params: the simulator's keyword arguments (the config's ``simulation`` section).

    Returns:
        the folder holding ``datalist.json``.

    Raises:
        ValueError: unknown task, simulator arguments or split.
    """
    import inspect

    from monai_igg.data import simulate as sim
    from monai_igg.data.datalist import split_subjects, write_datalist

    if task != "brain" or (Path(cache_dir) / "datalist.json").is_file():
        # the plant set is fast; a cohort already there (the training run's) is reused as it is, when its
        # parameters match, so that inference reads the very templates the model was trained beside
        return simulated_dataset_dir(cache_dir, task=task, **params)
    sig = inspect.signature(sim.simulate_brain_cohort)
    unknown = sorted(set(params) - set(sig.parameters) - {"out_dir"})
    if unknown:
        raise ValueError(f"simulation keys {unknown} are not arguments of simulate_brain_cohort.")
    kw = {k: p.default for k, p in sig.parameters.items() if k not in ("out_dir", "overwrite")}
    kw.update({k: v for k, v in params.items() if k != "overwrite"})
    if data_list_key not in ("training", "validation", "test"):
        raise ValueError(f"a simulated cohort has the lists training, validation and test, not {data_list_key!r}.")
    key_doc = {"format": _TEMPLATES_FORMAT, "simulator": sim.GENERATOR_VERSION, "split": data_list_key,
               "max_items": max_items, "params": kw}
    key = hashlib.sha256(json.dumps(key_doc, sort_keys=True, default=str).encode()).hexdigest()
    cohort = Path(cache_dir)
    folder = cohort.parent / f"{cohort.name}_templates"
    datalist = folder / "datalist.json"
    if _templates_ready(datalist, key):
        return str(folder)
    entries = _brain_cohort_entries(kw)
    splits = split_subjects(entries, fractions=kw["fractions"], seed=kw["seed"], stratify_key="diagnosis")
    chosen = splits[data_list_key][: None if max_items is None else int(max_items)]
    subjects = {e["subject"]: e["_seed"] for e in chosen}
    with log_step(f"simulating the {len(subjects)} template(s) of the first {len(chosen)} {data_list_key!r} "
                  f"entries of the {kw['num_subjects']}-subject cohort (baselines only) into {folder}", log=logger):
        stage = folder.parent / f".{folder.name}.partial-{uuid.uuid4().hex[:8]}"
        try:
            _write_brain_baselines(kw, subjects, stage)
            listed = []
            for e in chosen:
                e = {k: v for k, v in e.items() if k != "_seed"}
                e["source"] = str(stage / e["subject"] / "ses-0.nii.gz")
                e["target"] = str(cohort / e["subject"] / f"{e['session_target']}.nii.gz")
                listed.append(e)
            write_datalist(stage / "datalist.json", **{s: (listed if s == data_list_key else [])
                                                       for s in ("training", "validation", "test")},
                           metadata={"name": "templates of the monai-igg simulated brain cohort",
                                     "description": "the baselines of the entries an inference run reads; the "
                                                    "targets belong to the whole cohort and are not simulated",
                                     "task": "brain", "diagnosis_labels": list(kw["diagnosis_labels"]),
                                     "templates_key": key})
            if folder.exists():  # an earlier parameter set's templates: a folder this function wrote
                if not (folder / "datalist.json").is_file():
                    raise ValueError(f"'{folder}' holds files that are not simulated templates; remove it.")
                shutil.rmtree(folder)
            os.replace(stage, folder)
        finally:
            shutil.rmtree(stage, ignore_errors=True)
    return str(folder)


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
    refinement: Any = None,
):
    """Latent geodesics of ``dataset`` by the frozen autoencoder (rank 0 first: it writes the cache).

    Args:
        autoencoder: the trained stage-1 model.
        dataset: a dataset of ``source`` / ``target`` / ``text`` / covariate items; None gives None.
        text_encoder, covariates, device, batch_size, cache_file, progress, refinement: see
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
        refinement=refinement,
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
