"""Datasets of longitudinal pairs on top of MONAI's caching datasets.

Each item is a dict:

- ``"source"``, ``"target"``: images, channel-first ``MetaTensor`` ``(C, *S)`` with their affines
  (brain: NIfTI etc. through MONAI's ``LoadImage``; plant: the RGB label PNG as ``(3, H, W)`` in [0, 1]);
- ``"source_label"``, ``"target_label"``: ``(1, *S)`` int64 leaf labels (plants; brains when the entry
  gives label files);
- ``"text"``: the entry's ``text`` or one built from its metadata (templates are arguments);
- ``"covariates"``: float32 vector, see :func:`encode_covariates`; names in ``dataset.covariate_names``;
- ``"velocity"``: ground-truth geodesic ``(T+1, D, *S)`` when the entry has one (``"v0"`` and
  ``"detjac"`` likewise);
- the entry's metadata (``subject``, ``age``, ``sex``, ``diagnosis``, ``interval_years`` ...).

Loading errors name the file and the entry: a missing file (``FileNotFoundError``), an unreadable or
corrupt file, e.g. a truncated ``.nii.gz`` (:class:`~monai_igg.data.io.DataLoadError`), NaN / Inf voxels
(``DataLoadError``; or ``nan_policy="replace"`` to set them to ``nan_value``), source / target shapes that
disagree after the transforms (``ValueError``).

**Covariate encoding.** The specs come from their one owner, :mod:`monai_igg.networks.covariates`
(the same centring and scale as the model's covariate tokens): a continuous covariate becomes
``(x - center) / scale``, a categorical one a one-hot over its categories. Brain (task ``"brain"``)::

    [interval_years / 5, (age - 75) / 10, sex_F, sex_M, diagnosis_CN, diagnosis_MCI, diagnosis_AD]

(the diagnosis one-hot follows ``diagnosis_labels``, default the datalist's or ``CN, MCI, AD``). Plant
(task ``"plant"``): ``[interval_hours / 48]``. Names in ``dataset.covariate_names``.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch
from monai.config import PathLike
from monai.data import CacheDataset, MetaTensor, PersistentDataset
from monai.transforms import Compose, MapTransform

from ..networks.covariates import CovariateSpec, covariate_specs
from ..transforms.text import BuildInstruction
from .datalist import DEFAULT_DIAGNOSES, load_longitudinal_datalist, validate_entry
from .io import NAN_POLICIES, DataLoadError, describe_entry, load_field, load_image
from .komatsuna import decode_label_png

__all__ = [
    "covariate_names",
    "encode_covariates",
    "build_text",
    "LoadLongitudinald",
    "LongitudinalDataset",
    "PersistentLongitudinalDataset",
]


def _task_specs(task: str, diagnosis_labels: Sequence[str] | None, covariates: Any = None) -> list:
    """The covariate specs of a task (its own vocabulary of diagnoses), or the given ones."""
    if task not in ("brain", "plant"):
        raise ValueError(f"`task` must be 'brain' or 'plant', got {task!r}.")
    specs = [CovariateSpec.from_any(c) for c in (covariates if covariates is not None else covariate_specs(task))]
    if diagnosis_labels is not None:
        specs = [dataclasses.replace(c, categories=tuple(diagnosis_labels)) if c.name == "diagnosis" else c
                 for c in specs]
    return specs


def covariate_names(task: str = "brain", diagnosis_labels: Sequence[str] | None = DEFAULT_DIAGNOSES,
                    covariates: Any = None) -> list[str]:
    """Names of the entries of :func:`encode_covariates`' vector (``name`` or ``name_category``)."""
    out: list[str] = []
    for c in _task_specs(task, diagnosis_labels, covariates):
        out += [c.name] if c.kind == "continuous" else [f"{c.name}_{k}" for k in c.categories]
    return out


def encode_covariates(
    entry: Mapping[str, Any],
    task: str = "brain",
    diagnosis_labels: Sequence[str] | None = DEFAULT_DIAGNOSES,
    covariates: Any = None,
) -> torch.Tensor:
    """Numeric covariate vector of an entry (encoding in the module docstring).

    Args:
        entry: a datalist entry with the task's covariate keys.
        task: ``"brain"`` or ``"plant"``.
        diagnosis_labels: vocabulary for the diagnosis one-hot (None: the spec's).
        covariates: the specs (:class:`~monai_igg.networks.covariates.CovariateSpec` or dicts); None: the
            task's, :func:`monai_igg.networks.covariates.covariate_specs`.

    Returns:
        float32 tensor ``(len(covariate_names(task, diagnosis_labels, covariates)),)``; a missing continuous
        value is NaN, a missing category an all-zero one-hot.

    Raises:
        ValueError: unknown task, sex or diagnosis (naming the allowed labels).
    """
    vec: list[float] = []
    for c in _task_specs(task, diagnosis_labels, covariates):
        raw = next((entry[k] for k in (c.name, *c.aliases) if entry.get(k) is not None), None)
        try:
            value = c.encode_value(raw)
        except ValueError as err:
            raise ValueError(f"{err} (allowed labels are {list(c.categories)})") from err
        if c.kind == "continuous":
            vec.append((value - c.center) / c.scale)
        else:
            vec += [1.0 if value == k else 0.0 for k in range(len(c.categories))]
    return torch.tensor(vec, dtype=torch.float32)


def build_text(entry: Mapping[str, Any], task: str = "brain", templates: Any = None) -> str:
    """The instruction of an entry: its ``text`` if given, else built from its metadata.

    The wording comes from :class:`monai_igg.transforms.BuildInstruction` (the packaged
    ``instruction_templates.json`` or ``templates``), so datasets and preprocessing pipelines
    phrase instructions identically.

    Args:
        entry: datalist entry (``age``, ``sex``, ``diagnosis``, ``interval_years`` for brain;
            ``interval_hours`` for plants; any field a custom template names).
        task: template kind, ``"brain"`` or ``"plant"`` (or a kind of ``templates``).
        templates: see :func:`monai_igg.transforms.load_instruction_templates`.

    Raises:
        ValueError: the template names a field the entry lacks, or an unknown label.
    """
    if entry.get("text"):
        return str(entry["text"])
    return BuildInstruction(task, templates)(entry)


def _unwrap(err: BaseException) -> BaseException | None:
    """The first loading error in an exception chain (MONAI wraps transform errors in RuntimeError)."""
    seen = err
    while seen is not None:
        if isinstance(seen, (DataLoadError, FileNotFoundError)) or getattr(seen, "_monai_igg_entry_error", False):
            return seen
        seen = seen.__cause__ or seen.__context__
    return None


class LoadLongitudinald(MapTransform):
    """Load a longitudinal entry (images, labels, ground truth) and add ``text`` and ``covariates``.

    Args:
        keys: image keys to load (default ``("source", "target")``).
        task: ``"brain"`` (images via MONAI ``LoadImage``) or ``"plant"`` (RGB label PNGs).
        diagnosis_labels: vocabulary for the covariates.
        nan_policy: ``"error"`` or ``"replace"`` (see :func:`monai_igg.data.io.load_image`).
        nan_value: replacement for non-finite voxels with ``nan_policy="replace"``.
        load_ground_truth: also load ``velocity`` / ``v0`` / ``detjac`` / label files when present.
        text_templates: instruction wording for :func:`build_text` (None: the packaged
            ``instruction_templates.json``; see :func:`monai_igg.transforms.load_instruction_templates`).
        covariates: covariate specs for the ``covariates`` vector (:func:`encode_covariates`; None: the task's).
        dtype: floating dtype of images and fields.
    """

    def __init__(
        self,
        keys: Sequence[str] = ("source", "target"),
        task: str = "brain",
        diagnosis_labels: Sequence[str] = DEFAULT_DIAGNOSES,
        nan_policy: str = "error",
        nan_value: float = 0.0,
        load_ground_truth: bool = True,
        text_templates: Any = None,
        covariates: Any = None,
        dtype: torch.dtype = torch.float32,
    ) -> None:
        super().__init__(keys)
        if task not in ("brain", "plant"):
            raise ValueError(f"`task` must be 'brain' or 'plant', got {task!r}.")
        if nan_policy not in NAN_POLICIES:
            raise ValueError(f"`nan_policy` must be one of {NAN_POLICIES}, got {nan_policy!r}.")
        self.task = task
        self.diagnosis_labels = tuple(diagnosis_labels)
        self.nan_policy = nan_policy
        self.nan_value = nan_value
        self.load_ground_truth = load_ground_truth
        # built once: parsing the templates per item would sit on the data-loading hot path
        self.instruction = BuildInstruction(task, text_templates)
        self.covariates = covariates
        self.dtype = dtype

    def _where(self, d: Mapping[str, Any], key: str) -> str:
        return describe_entry(d.get("entry_index"), d.get("subject"), key)

    def _load_plant_pair(self, d: dict[str, Any]) -> None:
        from .komatsuna import series_palette

        paths = [d[k] for k in self.keys]
        for k in self.keys:
            if not Path(d[k]).is_file():
                raise FileNotFoundError(f"label image '{d[k]}' does not exist [{self._where(d, k)}].")
        try:
            palette = series_palette(paths)  # leaf ids consistent between the frames of a pair
        except DataLoadError as e:
            raise DataLoadError(f"{e} [{describe_entry(d.get('entry_index'), d.get('subject'))}]") from e
        for k in self.keys:
            labels, colours = decode_label_png(d[k], palette)
            lut = np.zeros((max(palette.values()) + 1, 3), dtype=np.float32)
            for lab, rgb in colours.items():
                lut[lab] = np.asarray(rgb, dtype=np.float32) / 255.0
            rgb = torch.from_numpy(np.moveaxis(lut[labels], -1, 0).copy()).to(self.dtype)
            img = MetaTensor(rgb)
            img.meta["filename_or_obj"] = str(d[k])
            d[k] = img
            d[f"{k}_label"] = MetaTensor(torch.from_numpy(labels)[None])

    def __call__(self, data: Mapping[str, Any]) -> dict[str, Any]:
        d = dict(data)
        if self.task == "plant":
            self._load_plant_pair(d)
        else:
            for k in self.key_iterator(d):
                d[k] = load_image(d[k], self._where(d, k), self.nan_policy, self.nan_value, self.dtype)
            if self.load_ground_truth:
                for k in ("source_label", "target_label", "detjac", "source_ventricles", "target_ventricles"):
                    if isinstance(d.get(k), str):
                        d[k] = load_image(d[k], self._where(d, k), "error", 0.0, self.dtype)
        if self.load_ground_truth:
            if isinstance(d.get("velocity"), str):
                d["velocity"] = load_field(d["velocity"], self._where(d, "velocity"), dtype=self.dtype)
            if isinstance(d.get("v0"), str):
                d["v0"] = load_field(d["v0"], self._where(d, "v0"), squeeze_time=True, dtype=self.dtype)
        d["text"] = str(d["text"]) if d.get("text") else self.instruction(d)
        d["covariates"] = encode_covariates(d, self.task, self.diagnosis_labels, self.covariates)
        return {k: v for k, v in d.items() if v is not None}  # None does not collate


class _LongitudinalMixin:
    """Shared set-up and error handling of the two dataset classes."""

    def _prepare(
        self,
        data,
        data_list_key,
        task,
        diagnosis_labels,
        check_files,
        transform,
        loader_kwargs,
    ):
        if isinstance(data, (str, os.PathLike)):
            import json

            doc = json.loads(Path(data).read_text()) if Path(data).is_file() else {}
            task = task or doc.get("task", "brain")
            diagnosis_labels = tuple(diagnosis_labels or doc.get("diagnosis_labels") or DEFAULT_DIAGNOSES)
            entries = load_longitudinal_datalist(
                data, data_list_key, task=task, diagnosis_labels=diagnosis_labels, check_files=check_files
            )
        else:
            task = task or "brain"
            diagnosis_labels = tuple(diagnosis_labels or DEFAULT_DIAGNOSES)
            entries = []
            for i, e in enumerate(data):
                v = validate_entry(
                    e, i, task=task, diagnosis_labels=diagnosis_labels, check_files=check_files, source="data"
                )
                v.setdefault("entry_index", i)
                entries.append(v)
        self.task = task
        self.diagnosis_labels = diagnosis_labels
        self.covariate_names = covariate_names(task, diagnosis_labels, loader_kwargs.get("covariates"))
        loader = LoadLongitudinald(task=task, diagnosis_labels=diagnosis_labels, **loader_kwargs)
        extra = [] if transform is None else list(transform) if isinstance(transform, (list, tuple)) else [transform]
        if len(extra) == 1 and isinstance(extra[0], Compose):
            extra = list(extra[0].transforms)
        return entries, Compose([loader, *extra])

    def _check_item(self, item, index):
        items = item if isinstance(item, list) else [item]
        for it in items:
            s, t = it.get("source"), it.get("target")
            if isinstance(s, torch.Tensor) and isinstance(t, torch.Tensor) and s.shape[1:] != t.shape[1:]:
                err = ValueError(
                    f"{describe_entry(it.get('entry_index', index), it.get('subject'))}: source and target "
                    f"spatial shapes disagree after the transforms: {tuple(s.shape[1:])} vs {tuple(t.shape[1:])}."
                )
                err._monai_igg_entry_error = True
                raise err
        return item

    def _reraise(self, e: BaseException):
        inner = _unwrap(e)
        if inner is not None and inner is not e:
            raise inner from None
        raise e


class LongitudinalDataset(_LongitudinalMixin, CacheDataset):
    """In-memory cached dataset of longitudinal pairs (``monai.data.CacheDataset``).

    Args:
        data: a datalist JSON path (validated with :func:`load_longitudinal_datalist`) or a list of entries.
        data_list_key: list to read from a JSON datalist.
        transform: further (MONAI dict) transforms applied after loading; deterministic ones are cached.
        task: ``"brain"`` / ``"plant"``; None: the datalist's ``task`` (or ``"brain"``).
        diagnosis_labels: vocabulary; None: the datalist's (or CN, MCI, AD).
        check_files: check at construction that every referenced file exists.
        cache_rate: fraction of items to cache (0 disables caching).
        num_workers: cache-filling threads.
        nan_policy, nan_value, load_ground_truth, text_templates, covariates, dtype: see :class:`LoadLongitudinald`.
        kwargs: further ``CacheDataset`` arguments (e.g. ``runtime_cache``, ``progress``).

    Raises:
        FileNotFoundError, ValueError, DataLoadError: invalid datalist or unloadable entry; messages name
            the file and the entry.
    """

    def __init__(
        self,
        data: PathLike | Sequence[Mapping[str, Any]],
        data_list_key: str = "training",
        transform: Callable | Sequence[Callable] | None = None,
        task: str | None = None,
        diagnosis_labels: Sequence[str] | None = None,
        check_files: bool = True,
        cache_rate: float = 1.0,
        num_workers: int | None = 0,
        nan_policy: str = "error",
        nan_value: float = 0.0,
        load_ground_truth: bool = True,
        text_templates: Any = None,
        covariates: Any = None,
        dtype: torch.dtype = torch.float32,
        **kwargs,
    ) -> None:
        entries, xform = self._prepare(
            data,
            data_list_key,
            task,
            diagnosis_labels,
            check_files,
            transform,
            dict(
                nan_policy=nan_policy,
                nan_value=nan_value,
                load_ground_truth=load_ground_truth,
                text_templates=text_templates,
                covariates=covariates,
                dtype=dtype,
            ),
        )
        kwargs.setdefault("progress", False)
        try:
            super().__init__(entries, xform, cache_rate=cache_rate, num_workers=num_workers, **kwargs)
        except Exception as e:  # noqa: BLE001
            self._reraise(e)

    def _load_cache_item(self, idx: int):
        try:
            return super()._load_cache_item(idx)
        except Exception as e:  # noqa: BLE001
            self._reraise(e)

    def _transform(self, index: int):
        try:
            item = super()._transform(index)
        except Exception as e:  # noqa: BLE001
            self._reraise(e)
        return self._check_item(item, index)


class PersistentLongitudinalDataset(_LongitudinalMixin, PersistentDataset):
    """Disk-cached dataset of longitudinal pairs (``monai.data.PersistentDataset``, cache in ``cache_dir``).

    Same arguments as :class:`LongitudinalDataset` except ``cache_rate`` / ``num_workers``; ``cache_dir``
    is the folder of the cached, pre-loaded items (None disables the disk cache).
    """

    def __init__(
        self,
        data: PathLike | Sequence[Mapping[str, Any]],
        cache_dir: PathLike | None,
        data_list_key: str = "training",
        transform: Callable | Sequence[Callable] | None = None,
        task: str | None = None,
        diagnosis_labels: Sequence[str] | None = None,
        check_files: bool = True,
        nan_policy: str = "error",
        nan_value: float = 0.0,
        load_ground_truth: bool = True,
        text_templates: Any = None,
        covariates: Any = None,
        dtype: torch.dtype = torch.float32,
        **kwargs,
    ) -> None:
        entries, xform = self._prepare(
            data,
            data_list_key,
            task,
            diagnosis_labels,
            check_files,
            transform,
            dict(
                nan_policy=nan_policy,
                nan_value=nan_value,
                load_ground_truth=load_ground_truth,
                text_templates=text_templates,
                covariates=covariates,
                dtype=dtype,
            ),
        )
        super().__init__(entries, xform, cache_dir=cache_dir, **kwargs)

    def _transform(self, index: int):
        try:
            item = super()._transform(index)
        except Exception as e:  # noqa: BLE001
            self._reraise(e)
        return self._check_item(item, index)
