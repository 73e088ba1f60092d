"""Longitudinal datalists: a MONAI / Decathlon-style JSON of (source, target, metadata) pairs.

File layout (readable by :func:`monai.data.load_decathlon_datalist` as well as by
:func:`load_longitudinal_datalist`, which also validates it)::

    {
      "name": "...", "description": "...",
      "task": "brain",                          # "brain" or "plant": selects the required keys
      "diagnosis_labels": ["CN", "MCI", "AD"],  # the vocabulary (brain)
      "training":   [ {entry}, ... ],
      "validation": [ ... ],                    # omitted when empty
      "test":       [ ... ]                     # omitted when empty
    }

A brain entry::

    {"source": "sub-01/ses-0.nii.gz", "target": "sub-01/ses-1.nii.gz", "subject": "sub-01",
     "age": 72.0, "sex": "F", "diagnosis": "MCI", "interval_years": 3.1,
     "text": "...",                 # optional instruction; built from the metadata when absent
     "velocity": "sub-01/v.nii.gz"  # optional ground-truth geodesic (T+1, D, *S)
     ...}                           # further keys pass through unchanged

A plant entry needs ``source``, ``target``, ``subject`` and ``interval_hours``.
Relative paths are relative to the datalist's folder (MONAI's convention). Empty ``validation`` /
``test`` lists are left out because ``load_decathlon_datalist`` cannot read an empty ``test`` list.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any, Dict, Iterable, List, Mapping, Optional, Sequence, Union

import numpy as np

from .io import describe_entry

__all__ = [
    "SPLITS",
    "DEFAULT_DIAGNOSES",
    "DEFAULT_DIAGNOSIS_ALIASES",
    "BRAIN_REQUIRED_KEYS",
    "PLANT_REQUIRED_KEYS",
    "PATH_KEYS",
    "normalise_sex",
    "normalise_diagnosis",
    "validate_entry",
    "write_datalist",
    "load_longitudinal_datalist",
    "split_subjects",
]

PathLike = Union[str, os.PathLike]
SPLITS = ("training", "validation", "test")
DEFAULT_DIAGNOSES = ("CN", "MCI", "AD")
# Case-insensitive spellings met in ADNI / OASIS-3 style tables, mapped onto the default vocabulary.
DEFAULT_DIAGNOSIS_ALIASES: Dict[str, str] = {
    "cn": "CN",
    "nc": "CN",
    "hc": "CN",
    "normal": "CN",
    "control": "CN",
    "cognitively normal": "CN",
    "mci": "MCI",
    "emci": "MCI",
    "lmci": "MCI",
    "mild cognitive impairment": "MCI",
    "ad": "AD",
    "dementia": "AD",
    "ad dementia": "AD",
    "alzheimer's disease": "AD",
    "alzheimers disease": "AD",
}
BRAIN_REQUIRED_KEYS = ("source", "target", "subject", "age", "sex", "diagnosis", "interval_years")
PLANT_REQUIRED_KEYS = ("source", "target", "subject", "interval_hours")
# keys whose values are file paths (resolved against the datalist folder and checked for existence)
PATH_KEYS = (
    "source",
    "target",
    "velocity",
    "v0",
    "detjac",
    "source_label",
    "target_label",
    "source_ventricles",
    "target_ventricles",
    "progression",
)
_REQUIRED = {"brain": BRAIN_REQUIRED_KEYS, "plant": PLANT_REQUIRED_KEYS}
# Numeric codes are deliberately not accepted: their meaning differs between cohorts (ADNI: 1 = male,
# 2 = female); map them explicitly before building the datalist.
_SEX = {"m": "M", "male": "M", "man": "M", "f": "F", "female": "F", "woman": "F"}


def normalise_sex(value: Any, where: str = "") -> str:
    """Map ``M / F / male / female`` (any case) to ``"M"`` or ``"F"``.

    Raises:
        ValueError: any other value; the message names ``where``.
    """
    key = str(value).strip().lower()
    if key not in _SEX:
        raise ValueError(f"{where}: unknown sex {value!r}; expected one of 'M', 'F' (or male / female).")
    return _SEX[key]


def normalise_diagnosis(
    value: Any,
    labels: Sequence[str] = DEFAULT_DIAGNOSES,
    aliases: Optional[Mapping[str, str]] = None,
    where: str = "",
) -> str:
    """Return the vocabulary label for ``value`` (exact label, or a case-insensitive alias).

    Args:
        value: the diagnosis as found in the data.
        labels: allowed labels (the vocabulary).
        aliases: extra ``spelling -> label`` entries (case-insensitive); the defaults
            (:data:`DEFAULT_DIAGNOSIS_ALIASES`) apply only to labels that are in ``labels``.
        where: location for error messages.

    Raises:
        ValueError: unknown label; the message lists the allowed labels.
    """
    labels = tuple(labels)
    text = str(value).strip()
    if text in labels:
        return text
    table = {k.lower(): v for k, v in DEFAULT_DIAGNOSIS_ALIASES.items() if v in labels}
    table.update({lab.lower(): lab for lab in labels})
    if aliases:
        table.update({str(k).strip().lower(): v for k, v in aliases.items()})
    hit = table.get(text.lower())
    if hit is None or hit not in labels:
        raise ValueError(f"{where}: unknown diagnosis {value!r}; allowed labels are {list(labels)}.")
    return hit


def _finite_number(value: Any, key: str, where: str) -> float:
    try:
        x = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{where}: {key!r} must be a number, got {value!r}.") from None
    if not math.isfinite(x):
        raise ValueError(f"{where}: {key!r} must be finite, got {value!r}.")
    return x


def validate_entry(
    entry: Mapping[str, Any],
    index: Optional[int] = None,
    task: str = "brain",
    base_dir: Optional[PathLike] = None,
    diagnosis_labels: Sequence[str] = DEFAULT_DIAGNOSES,
    diagnosis_aliases: Optional[Mapping[str, str]] = None,
    check_files: bool = True,
    source: str = "datalist",
) -> Dict[str, Any]:
    """Check one datalist entry and return a normalised copy (absolute paths, numbers as floats).

    Args:
        entry: the entry dict.
        index: its index in its list (for messages).
        task: ``"brain"`` or ``"plant"``: selects the required keys
            (:data:`BRAIN_REQUIRED_KEYS`, :data:`PLANT_REQUIRED_KEYS`).
        base_dir: folder that relative paths are relative to (None: the current folder).
        diagnosis_labels: allowed diagnosis labels.
        diagnosis_aliases: extra spellings for :func:`normalise_diagnosis`.
        check_files: check that every path in :data:`PATH_KEYS` exists.
        source: name of the datalist (file) for messages.

    Returns:
        a new dict.

    Raises:
        ValueError: not a dict, missing required keys (all listed), a bad number, unknown sex or diagnosis.
        FileNotFoundError: a referenced file is missing; the message names the file and the entry.
    """
    if task not in _REQUIRED:
        raise ValueError(f"`task` must be one of {tuple(_REQUIRED)}, got {task!r}.")
    if not isinstance(entry, Mapping):
        raise ValueError(f"{source}: {describe_entry(index)} must be a dict, got {type(entry).__name__}.")
    where = f"{source}: {describe_entry(index, entry.get('subject'))}"
    missing = [k for k in _REQUIRED[task] if k not in entry or entry[k] is None or entry[k] == ""]
    if missing:
        raise ValueError(f"{where} is missing required keys {missing}; required: {list(_REQUIRED[task])}.")
    out = dict(entry)
    out["subject"] = str(entry["subject"])
    for key in ("age", "interval_years", "interval_hours"):
        if key in out and out[key] is not None:
            out[key] = _finite_number(out[key], key, where)
    for key in ("interval_years", "interval_hours"):
        if key in out and out[key] is not None and out[key] < 0:
            raise ValueError(f"{where}: {key!r} must be >= 0, got {out[key]}.")
    if "sex" in out and out["sex"] is not None:
        out["sex"] = normalise_sex(out["sex"], where)
    for key in ("diagnosis", "target_diagnosis"):
        if key in out and out[key] is not None:
            out[key] = normalise_diagnosis(out[key], diagnosis_labels, diagnosis_aliases, where)
    base = Path(base_dir) if base_dir is not None else None
    for key in PATH_KEYS:
        if key not in out or out[key] is None:
            continue
        p = Path(out[key])
        if not p.is_absolute() and base is not None:
            p = base / p
        p = Path(os.path.normpath(p))
        if check_files and not p.is_file():
            raise FileNotFoundError(
                f"{source}: {describe_entry(index, out['subject'], key)} refers to '{p}', which does not exist."
            )
        out[key] = str(p)
    return out


def _portable(value: Any, key: str, root: Path) -> Any:
    """A path as stored in a datalist: relative to the datalist's folder when it lies inside it.

    ``value`` is a path as any Python caller gives one: absolute, or relative to the current working
    directory. It is resolved first, so that a relative output folder is not applied twice.
    """
    if key not in PATH_KEYS or value is None:
        return value
    p = Path(os.path.abspath(value))
    try:
        return p.relative_to(Path(os.path.abspath(root))).as_posix()
    except ValueError:
        pass
    try:  # symlinked folders (e.g. /tmp on macOS): compare the real paths too
        return p.resolve().relative_to(root.resolve()).as_posix()
    except ValueError:
        return p.as_posix()


def _jsonable(value: Any) -> Any:
    if isinstance(value, (np.floating, np.integer)):
        return value.item()
    if isinstance(value, Path):
        return value.as_posix()
    return value


def write_datalist(
    path: PathLike,
    training: Iterable[Mapping[str, Any]],
    validation: Iterable[Mapping[str, Any]] = (),
    test: Iterable[Mapping[str, Any]] = (),
    metadata: Optional[Mapping[str, Any]] = None,
) -> Path:
    """Write a datalist JSON whose paths are relative to the datalist's own folder (MONAI's convention).

    Paths in the entries are read as usual in Python: absolute, or relative to the current working
    directory. Those inside the datalist's folder are written relative to it (so the folder can be moved
    as a whole); others are written as absolute paths.

    Args:
        path: output JSON file (parent folders are created).
        training: entries of the ``"training"`` list.
        validation: entries of the ``"validation"`` list (left out when empty).
        test: entries of the ``"test"`` list (left out when empty).
        metadata: top-level keys (``name``, ``description``, ``task``, ``diagnosis_labels``, ...).

    Returns:
        the path written.

    Raises:
        ValueError: ``metadata`` uses a split name as a key.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    root = path.parent
    doc: Dict[str, Any] = {}
    for k, v in (metadata or {}).items():
        if k in SPLITS:
            raise ValueError(f"`metadata` must not contain the split key {k!r}.")
        doc[k] = v
    for name, items in zip(SPLITS, (training, validation, test)):
        items = [{k: _jsonable(_portable(v, k, root)) for k, v in dict(e).items()} for e in items]
        if name == "training" or items:
            doc[name] = items
            doc[f"num{name.capitalize()}"] = len(items)
    path.write_text(json.dumps(doc, indent=2) + "\n")
    return path


def load_longitudinal_datalist(
    path: PathLike,
    data_list_key: str = "training",
    task: Optional[str] = None,
    diagnosis_labels: Optional[Sequence[str]] = None,
    diagnosis_aliases: Optional[Mapping[str, str]] = None,
    base_dir: Optional[PathLike] = None,
    check_files: bool = True,
) -> List[Dict[str, Any]]:
    """Read and validate one list of a longitudinal datalist.

    Args:
        path: the JSON file.
        data_list_key: ``"training"``, ``"validation"``, ``"test"`` (or any list key in the file).
        task: ``"brain"`` / ``"plant"``; None takes the file's ``"task"`` (default ``"brain"``).
        diagnosis_labels: vocabulary; None takes the file's ``"diagnosis_labels"`` or
            :data:`DEFAULT_DIAGNOSES`.
        diagnosis_aliases: extra diagnosis spellings.
        base_dir: folder for relative paths; None uses the datalist's folder.
        check_files: check that referenced files exist.

    Returns:
        list of normalised entries (absolute paths); each also gets ``"entry_index"``, its position in
        the list, so that later loading errors can name it.

    Raises:
        FileNotFoundError: the datalist or a referenced file does not exist.
        ValueError: invalid JSON, missing list key (the available keys are listed), invalid entry.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"datalist '{path}' does not exist.")
    try:
        doc = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"datalist '{path}' is not valid JSON: {e}") from e
    if not isinstance(doc, dict):
        raise ValueError(f"datalist '{path}' must hold a JSON object, got {type(doc).__name__}.")
    if data_list_key not in doc:
        lists = [k for k, v in doc.items() if isinstance(v, list)]
        raise ValueError(f"datalist '{path}' has no {data_list_key!r} list; lists present: {lists}.")
    items = doc[data_list_key]
    if not isinstance(items, list):
        raise ValueError(f"datalist '{path}': {data_list_key!r} must be a list, got {type(items).__name__}.")
    task = task or doc.get("task", "brain")
    labels = tuple(diagnosis_labels or doc.get("diagnosis_labels") or DEFAULT_DIAGNOSES)
    base = Path(base_dir) if base_dir is not None else path.parent
    out = []
    for i, e in enumerate(items):
        entry = validate_entry(
            e,
            index=i,
            task=task,
            base_dir=base,
            diagnosis_labels=labels,
            diagnosis_aliases=diagnosis_aliases,
            check_files=check_files,
            source=f"datalist '{path}' [{data_list_key}]",
        )
        entry["entry_index"] = i
        out.append(entry)
    return out


def split_subjects(
    entries: Sequence[Mapping[str, Any]],
    fractions: Sequence[float] = (0.8, 0.1, 0.1),
    seed: int = 0,
    subject_key: str = "subject",
    stratify_key: Optional[str] = None,
) -> Dict[str, List[Dict[str, Any]]]:
    """Deterministic subject-level split: every entry of a subject goes to the same split.

    Subjects are sorted, shuffled with ``numpy.random.default_rng(seed)`` and cut by ``fractions``
    (rounded; training takes the remainder). With ``stratify_key`` (e.g. ``"diagnosis"``) each group of
    subjects sharing that key's value (of their first entry) is split separately, so every split sees
    every group in proportion.

    Args:
        entries: datalist entries.
        fractions: (training, validation, test), non-negative, summing to 1.
        seed: random seed.
        subject_key: key holding the subject id.
        stratify_key: optional key to stratify on.

    Returns:
        ``{"training": [...], "validation": [...], "test": [...]}`` (entries keep their input order).

    Raises:
        ValueError: bad ``fractions``, or an entry without ``subject_key``.
    """
    fr = [float(f) for f in fractions]
    if len(fr) != 3 or any(f < 0 for f in fr) or not math.isclose(sum(fr), 1.0, abs_tol=1e-6):
        raise ValueError(f"`fractions` must be 3 non-negative numbers summing to 1, got {tuple(fractions)}.")
    groups: Dict[str, List[str]] = {}
    first: Dict[str, Any] = {}
    for i, e in enumerate(entries):
        if subject_key not in e:
            raise ValueError(f"{describe_entry(i)} has no {subject_key!r} key.")
        s = str(e[subject_key])
        if s not in first:
            first[s] = e.get(stratify_key) if stratify_key else None
    for s, g in first.items():
        groups.setdefault(str(g), []).append(s)
    rng = np.random.default_rng(seed)
    assign: Dict[str, str] = {}
    for g in sorted(groups):
        subjects = sorted(groups[g])
        order = [subjects[i] for i in rng.permutation(len(subjects))]
        n = len(order)
        n_val = int(round(fr[1] * n))
        n_test = int(round(fr[2] * n))
        if n_val + n_test > n:
            n_test = n - n_val
        for j, s in enumerate(order):
            assign[s] = "validation" if j < n_val else "test" if j < n_val + n_test else "training"
    out: Dict[str, List[Dict[str, Any]]] = {k: [] for k in SPLITS}
    for e in entries:
        out[assign[str(e[subject_key])]].append(dict(e))
    return out
