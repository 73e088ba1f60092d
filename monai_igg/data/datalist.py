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
Impossible values are refused with the file, entry and value named: an age or interval outside
:data:`~monai_igg.networks.covariates.COVARIATE_BOUNDS` (a bool is not a number), a ``target`` that is its
``source`` image over a non-zero interval, and, across the entries of one list, a subject with two sexes or a
scan with two ages (:func:`check_subject_consistency`).
Relative paths are relative to the datalist's folder (MONAI's convention). Empty ``validation`` /
``test`` lists are left out because ``load_decathlon_datalist`` cannot read an empty ``test`` list.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import shutil
import uuid
from collections.abc import Iterable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any, Callable

import numpy as np
from monai.config import PathLike

from ..networks.covariates import check_covariate
from .io import describe_entry

__all__ = [
    "SPLITS",
    "DEFAULT_DIAGNOSES",
    "DEFAULT_DIAGNOSIS_ALIASES",
    "BRAIN_REQUIRED_KEYS",
    "PLANT_REQUIRED_KEYS",
    "PATH_KEYS",
    "AGE_TOLERANCE_YEARS",
    "normalise_sex",
    "normalise_diagnosis",
    "validate_entry",
    "check_subject_consistency",
    "write_datalist",
    "load_longitudinal_datalist",
    "load_datalist_splits",
    "split_subjects",
    "check_int",
    "check_real",
    "check_split_fractions",
    "check_replaceable_folder",
    "file_sizes",
    "manifest_matches",
    "write_text_atomic",
    "staged_folder",
]

SPLITS = ("training", "validation", "test")
DEFAULT_DIAGNOSES = ("CN", "MCI", "AD")
# Case-insensitive spellings met in ADNI / OASIS-3 style tables, mapped onto the default vocabulary.
DEFAULT_DIAGNOSIS_ALIASES: dict[str, str] = {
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
#: how far two ages of one scan may disagree: tables often store ages rounded (or cut) to whole years.
AGE_TOLERANCE_YEARS = 1.0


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
    aliases: Mapping[str, str] | None = None,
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


def check_int(value: Any, name: str, minimum: int | None = None) -> int:
    """Return ``value`` as an int, or raise naming ``name`` (bools and non-integral floats are refused).

    Raises:
        ValueError: not an integer, or below ``minimum``.
    """
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise ValueError(f"`{name}` must be an integer, got {value!r}.")
    if minimum is not None and value < minimum:
        raise ValueError(f"`{name}` must be an integer >= {minimum}, got {value!r}.")
    return int(value)


def check_real(
    value: Any, name: str, minimum: float | None = None, maximum: float | None = None, strict: bool = False
) -> float:
    """Return ``value`` as a finite float in ``[minimum, maximum]``, or raise naming ``name``.

    Args:
        value: the number.
        name: the argument's name, for the message.
        minimum: lower bound (None: none).
        maximum: upper bound (None: none).
        strict: the lower bound is excluded (``> minimum``).

    Raises:
        ValueError: not a number, NaN / inf, or out of range.
    """
    bound = ""
    if minimum is not None:
        bound += f" {'>' if strict else '>='} {minimum:g}"
    if maximum is not None:
        bound += f"{' and' if bound else ''} <= {maximum:g}"
    try:
        x = float(value)
    except (TypeError, ValueError):
        x = float("nan")
    if isinstance(value, bool) or isinstance(value, str) or not math.isfinite(x):
        raise ValueError(f"`{name}` must be a finite number{bound}, got {value!r}.")
    if (minimum is not None and (x <= minimum if strict else x < minimum)) or (maximum is not None and x > maximum):
        raise ValueError(f"`{name}` must be a finite number{bound}, got {value!r}.")
    return x


def check_split_fractions(fractions: Any, name: str = "fractions") -> tuple:
    """Validate subject-level split fractions ``(training, validation, test)`` before any work is done.

    Validation and test each lie in ``[0, 1)``, their sum is < 1 (training keeps some subjects), and the
    three sum to 1.

    Args:
        fractions: the three fractions.
        name: the argument's name, for the message.

    Returns:
        the fractions as a tuple of floats.

    Raises:
        ValueError: any other value; the message names ``name``.
    """
    try:
        fr = tuple(float(f) for f in fractions)
    except (TypeError, ValueError):
        raise ValueError(f"`{name}` must be 3 numbers (training, validation, test), got {fractions!r}.") from None
    if len(fr) != 3 or not all(math.isfinite(f) for f in fr):
        raise ValueError(f"`{name}` must be 3 finite numbers (training, validation, test), got {fractions!r}.")
    if not all(0.0 <= f < 1.0 for f in fr[1:]) or fr[1] + fr[2] >= 1.0:
        raise ValueError(
            f"`{name}`: validation and test must each be in [0, 1) and sum to < 1 (training needs subjects), "
            f"got {fractions!r}."
        )
    if not math.isclose(sum(fr), 1.0, abs_tol=1e-6):
        raise ValueError(f"`{name}` must sum to 1, got {fractions!r} (sum {sum(fr):g}).")
    return fr


def validate_entry(
    entry: Mapping[str, Any],
    index: int | None = None,
    task: str = "brain",
    base_dir: PathLike | None = None,
    diagnosis_labels: Sequence[str] = DEFAULT_DIAGNOSES,
    diagnosis_aliases: Mapping[str, str] | None = None,
    check_files: bool = True,
    source: str = "datalist",
) -> dict[str, Any]:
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
        ValueError: not a dict, missing required keys (all listed), a bad number (a bool, NaN / inf, an age or
            interval outside :data:`~monai_igg.networks.covariates.COVARIATE_BOUNDS`), unknown sex or diagnosis,
            or a ``target`` that is the ``source`` image over a non-zero interval.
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
            out[key] = check_covariate(key, out[key], f"{where}: ")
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
    interval = next(((k, out[k]) for k in ("interval_years", "interval_hours") if out.get(k)), None)
    if interval and out.get("source") is not None and _same_file(out["source"], out.get("target")):
        # the model would learn that nothing changes over the interval: almost certainly a copy-paste slip
        raise ValueError(
            f"{where}: 'target' is the 'source' image itself ('{out['source']}') over {interval[0]!r} = "
            f"{interval[1]:g}; a pair over a non-zero interval needs two scans."
        )
    return out


def _same_file(a: Any, b: Any) -> bool:
    if a is None or b is None:
        return False
    if os.path.normpath(str(a)) == os.path.normpath(str(b)):
        return True
    try:  # two spellings of one file (a symlink, a hard link)
        return os.path.samefile(a, b)
    except OSError:
        return False


def check_subject_consistency(entries: Sequence[Mapping[str, Any]], source: str = "datalist") -> None:
    """Refuse entries of one subject that contradict each other.

    A subject has one sex, and every scan has one age: the ``age`` of the entries that start from it and
    ``age + interval_years`` of those that end at it must agree within :data:`AGE_TOLERANCE_YEARS` (entries are
    related through the images they share, so ages that run backwards along a subject's scans are caught).

    Args:
        entries: normalised entries (see :func:`validate_entry`), with ``subject`` and, for the brain task,
            ``sex``, ``age``, ``interval_years``; an entry's ``entry_index`` (else its position) names it.
        source: name of the datalist (file) for messages.

    Raises:
        ValueError: a subject with two sexes, or a scan with two ages; the message names the subject, both
            entries and both values.
    """
    sexes: dict[str, tuple[str, Any]] = {}
    ages: dict[tuple[str, str], tuple[float, Any, str]] = {}
    for i, e in enumerate(entries):
        subject = str(e.get("subject"))
        index = e.get("entry_index", i)
        sex = e.get("sex")
        if sex is not None:
            seen = sexes.setdefault(subject, (sex, index))
            if seen[0] != sex:
                raise ValueError(
                    f"{source}: subject {subject!r} has sex {seen[0]!r} in {describe_entry(seen[1])} but {sex!r} in "
                    f"{describe_entry(index)}; one subject has one sex."
                )
        age, interval = e.get("age"), e.get("interval_years")
        if age is None:
            continue
        times = [("source", float(age))]
        if interval is not None:
            times.append(("target", float(age) + float(interval)))
        for key, t in times:
            image = e.get(key)
            if image is None:
                continue
            seen_age = ages.setdefault((subject, os.path.normpath(str(image))), (t, index, key))
            if abs(seen_age[0] - t) > AGE_TOLERANCE_YEARS:
                raise ValueError(
                    f"{source}: subject {subject!r}: scan '{image}' is at age {seen_age[0]:g} as the "
                    f"{seen_age[2]!r} of {describe_entry(seen_age[1])} but at age {t:g} as the {key!r} of "
                    f"{describe_entry(index)} ('age' + 'interval_years' for a target); the ages run backwards or do "
                    f"not match the intervals (tolerance {AGE_TOLERANCE_YEARS:g} year)."
                )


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


def _non_finite(value: Any, where: str) -> str | None:
    """The location of the first NaN / inf inside ``value`` (nested lists / dicts), or None."""
    if isinstance(value, (float, np.floating)) and not math.isfinite(float(value)):
        return where
    if isinstance(value, Mapping):
        for k, v in value.items():
            hit = _non_finite(v, f"{where}[{k!r}]")
            if hit:
                return hit
    elif isinstance(value, (list, tuple)):
        for i, v in enumerate(value):
            hit = _non_finite(v, f"{where}[{i}]")
            if hit:
                return hit
    return None


def write_text_atomic(path: PathLike, text: str) -> Path:
    """Write ``text`` to ``path`` through a temporary file in the same folder, renamed over ``path``.

    A reader (or a crash) never sees a half-written file: ``os.replace`` is atomic on one filesystem.

    Args:
        path: the file (parent folders are created).
        text: its content (UTF-8).

    Returns:
        ``path``.

    Raises:
        ValueError: ``path`` is an existing folder.
    """
    path = Path(path)
    if path.is_dir():
        raise ValueError(f"'{path}' is a folder; give the path of a file to write.")
    path.parent.mkdir(parents=True, exist_ok=True)
    # not tempfile.mkstemp: its files are private (0600); this one gets the usual umask permissions
    tmp = path.parent / f".{path.name}.{uuid.uuid4().hex}.partial"
    try:
        with open(tmp, "x", encoding="utf-8") as f:
            f.write(text)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
    return path


def file_sizes(folder: PathLike) -> dict[str, int]:
    """``relative path -> size in bytes`` of every file under ``folder`` (the manifest of a generated set)."""
    folder = Path(folder)
    return {p.relative_to(folder).as_posix(): p.stat().st_size for p in sorted(folder.rglob("*")) if p.is_file()}


def manifest_matches(folder: PathLike, sizes: Any, referenced: Sequence[str] = ()) -> bool:
    """True when every file of the manifest ``sizes`` is in ``folder`` with its recorded size.

    Args:
        folder: the generated folder.
        sizes: ``relative path -> bytes`` as written by the generator (anything else: False).
        referenced: relative paths the datalist refers to; each must be in the manifest.
    """
    if not isinstance(sizes, dict) or not sizes:
        return False
    folder = Path(folder)
    if any(r not in sizes for r in referenced):
        return False
    for rel, n in sizes.items():
        p = folder / rel
        try:
            if not p.is_file() or p.stat().st_size != n:
                return False
        except OSError:
            return False
    return True


def _foreign_names(folder: Path, owned: Callable[[str], bool]) -> list[str]:
    return sorted(n for n in os.listdir(folder) if not owned(n))


def check_replaceable_folder(folder: PathLike, owned: Callable[[str], bool], name: str = "out_dir") -> None:
    """Refuse to replace a folder that holds anything a generator did not write.

    Args:
        folder: the output folder (absent is fine).
        owned: ``name -> bool``, True for the top-level names the generator writes.
        name: the argument's name, for the message.

    Raises:
        ValueError: ``folder`` is a file, or holds other entries (listed).
    """
    folder = Path(folder)
    if not folder.exists():
        return
    if not folder.is_dir():
        raise ValueError(f"`{name}` '{folder}' exists and is not a folder.")
    foreign = _foreign_names(folder, owned)
    if foreign:
        raise ValueError(
            f"`{name}` '{folder}' holds entries this generator did not write ({foreign[:5]}"
            f"{' ...' if len(foreign) > 5 else ''}); regenerating would replace the whole folder, so use a new "
            f"or empty folder."
        )


def _unique_folder(target: Path, kind: str) -> Path:
    # not tempfile.mkdtemp: its folders are private (0700), and the staged one becomes the output folder
    folder = target.parent / f".{target.name}.{kind}-{uuid.uuid4().hex}"
    folder.mkdir()
    return folder


@contextlib.contextmanager
def staged_folder(
    target: PathLike, owned: Callable[[str], bool], reuse: Callable[[], bool], name: str = "out_dir"
) -> Iterator[Path]:
    """Generate into a fresh folder beside ``target`` and put it in place of ``target`` only when complete.

    The body writes into the yielded folder; on success it is renamed onto ``target`` (a previous content
    is first renamed aside, then deleted), on an exception it is deleted, so ``target`` only ever holds a
    complete output. The staging folder (``.<name>.partial-*``) lies in ``target``'s parent, so the final
    rename stays on one filesystem. When another process installed an output meanwhile and ``reuse()``
    accepts it, the staged copy is dropped instead, so that the files a concurrent reader opened are not
    replaced under it.

    Args:
        target: the output folder.
        owned: see :func:`check_replaceable_folder`.
        reuse: True when ``target`` now holds a valid output for the same parameters.
        name: the argument's name, for messages.

    Yields:
        the staging folder.

    Raises:
        ValueError: ``target`` is not replaceable (see :func:`check_replaceable_folder`).
    """
    target = Path(os.path.realpath(target))  # a symlinked output folder: replace the folder it points to
    check_replaceable_folder(target, owned, name)
    target.parent.mkdir(parents=True, exist_ok=True)
    stage = _unique_folder(target, "partial")
    try:
        yield stage
        if reuse():
            shutil.rmtree(stage, ignore_errors=True)
            return
        check_replaceable_folder(target, owned, name)
        old = None
        if target.exists():
            # a fresh name (uuid), not created: renaming a folder onto a missing path works on every platform
            old = target.parent / f".{target.name}.old-{uuid.uuid4().hex}"
            try:
                os.rename(target, old)
            except FileNotFoundError:  # another process moved it meanwhile
                old = None
        try:
            os.rename(stage, target)
        except OSError:
            if not reuse():  # not a concurrent install of the same output: a real failure
                raise
            shutil.rmtree(stage, ignore_errors=True)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
    except BaseException:
        shutil.rmtree(stage, ignore_errors=True)
        raise


def write_datalist(
    path: PathLike,
    training: Iterable[Mapping[str, Any]],
    validation: Iterable[Mapping[str, Any]] = (),
    test: Iterable[Mapping[str, Any]] = (),
    metadata: Mapping[str, Any] | None = None,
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
        ValueError: ``metadata`` uses a split name as a key, a value is NaN or inf, or ``path`` is a folder.
    """
    path = Path(path)
    root = path.parent
    doc: dict[str, Any] = {}
    for k, v in (metadata or {}).items():
        if k in SPLITS:
            raise ValueError(f"`metadata` must not contain the split key {k!r}.")
        doc[k] = v
    for name, items in zip(SPLITS, (training, validation, test)):
        items = [{k: _jsonable(_portable(v, k, root)) for k, v in dict(e).items()} for e in items]
        if name == "training" or items:
            doc[name] = items
            doc[f"num{name.capitalize()}"] = len(items)
    # NaN / inf are not JSON: other readers reject them, and a datalist that cannot be read back is a
    # failure discovered too late, so refuse them here, naming the value
    bad = _non_finite(doc, "")
    if bad:
        raise ValueError(f"datalist '{path}': value {bad} is not finite (NaN or inf), which JSON cannot hold.")
    return write_text_atomic(path, json.dumps(doc, indent=2, allow_nan=False) + "\n")


class _DuplicateKey(ValueError):
    pass


def _unique_keys(pairs: list[tuple]) -> dict[str, Any]:
    # ``json`` keeps the last of repeated keys silently; in a datalist that hides an edit gone wrong
    seen: dict[str, Any] = {}
    for k, v in pairs:
        if k in seen:
            raise _DuplicateKey(f"key {k!r} appears twice in one object (the first value would be dropped).")
        seen[k] = v
    return seen


def _read_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text(encoding="utf-8"), object_pairs_hook=_unique_keys)
    except UnicodeDecodeError as e:
        raise ValueError(
            f"datalist '{path}' is not UTF-8 text (byte {e.start}: {e.reason}); a datalist must be UTF-8 encoded "
            f"JSON: save it again as UTF-8."
        ) from None
    except json.JSONDecodeError as e:
        raise ValueError(f"datalist '{path}' is not valid JSON: {e}") from e
    except _DuplicateKey as e:
        raise ValueError(f"datalist '{path}': {e}") from None


def load_longitudinal_datalist(
    path: PathLike,
    data_list_key: str = "training",
    task: str | None = None,
    diagnosis_labels: Sequence[str] | None = None,
    diagnosis_aliases: Mapping[str, str] | None = None,
    base_dir: PathLike | None = None,
    check_files: bool = True,
) -> list[dict[str, Any]]:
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
        ValueError: invalid JSON (also: not UTF-8, a key repeated within one object), missing list key (the
            available keys are listed), invalid entry, or entries of one subject that contradict each other
            (see :func:`check_subject_consistency`).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"datalist '{path}' does not exist.")
    doc = _read_json(path)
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
    source = f"datalist '{path}' [{data_list_key}]"
    for i, e in enumerate(items):
        entry = validate_entry(
            e,
            index=i,
            task=task,
            base_dir=base,
            diagnosis_labels=labels,
            diagnosis_aliases=diagnosis_aliases,
            check_files=check_files,
            source=source,
        )
        entry["entry_index"] = i
        out.append(entry)
    check_subject_consistency(out, source)
    return out


def load_datalist_splits(
    path: PathLike, splits: Sequence[str] = SPLITS, **kwargs: Any
) -> dict[str, list[dict[str, Any]]]:
    """Read and validate every split of a longitudinal datalist at once.

    :func:`write_datalist` leaves empty ``validation`` / ``test`` lists out of the file (MONAI's
    ``load_decathlon_datalist`` cannot read an empty ``test``), and :func:`load_longitudinal_datalist` refuses a
    list the file does not hold; this reads the ``splits`` the file holds and gives ``[]`` for the others.

    Args:
        path: the JSON file.
        splits: list keys to read (default :data:`SPLITS`: training, validation, test).
        kwargs: :func:`load_longitudinal_datalist`'s other arguments (``task``, ``check_files`` ...).

    Returns:
        ``{split: entries}`` for every name in ``splits``, in that order (``[]`` where the file has no such list).

    Raises:
        ValueError: a bad file (also: not UTF-8), or a file with none of ``splits`` (see
            :func:`load_longitudinal_datalist`).
        FileNotFoundError: a missing file, or (with ``check_files``) a missing image.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"datalist '{path}' does not exist.")
    doc = _read_json(path)
    present = [s for s in splits if isinstance(doc, dict) and s in doc]
    if not present:
        # the single-split reader gives the precise message (not an object, no such list ...)
        load_longitudinal_datalist(path, next(iter(splits), "training"), **kwargs)
    return {s: load_longitudinal_datalist(path, s, **kwargs) if s in present else [] for s in splits}


def split_subjects(
    entries: Sequence[Mapping[str, Any]],
    fractions: Sequence[float] = (0.8, 0.1, 0.1),
    seed: int = 0,
    subject_key: str = "subject",
    stratify_key: str | None = None,
) -> dict[str, list[dict[str, Any]]]:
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
    groups: dict[str, list[str]] = {}
    first: dict[str, Any] = {}
    for i, e in enumerate(entries):
        if subject_key not in e:
            raise ValueError(f"{describe_entry(i)} has no {subject_key!r} key.")
        s = str(e[subject_key])
        if s not in first:
            first[s] = e.get(stratify_key) if stratify_key else None
    for s, g in first.items():
        groups.setdefault(str(g), []).append(s)
    rng = np.random.default_rng(seed)
    assign: dict[str, str] = {}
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
    out: dict[str, list[dict[str, Any]]] = {k: [] for k in SPLITS}
    for e in entries:
        out[assign[str(e[subject_key])]].append(dict(e))
    return out
