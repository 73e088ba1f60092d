"""Build a longitudinal datalist from an OASIS-3-like table of MR sessions.

One row per imaging session. Required columns (any of the listed spellings; matching ignores case,
spaces, underscores, hyphens and slashes):

=============  ============================================================================
role           accepted column names
=============  ============================================================================
subject        subject, subject_id, Subject, OASISID, OASIS_ID, PTID, participant_id
session        session, session_label, session_id, label, MR ID, MR_ID, MRID, Label
days           days, days_since_entry, days_to_visit, days_since_baseline, visit_days, Days
age            age, age_at_visit, Age, AGE
sex            sex, gender, M/F, Sex, GENDER
diagnosis      diagnosis, dx, DX, dx1, clinical_dx, group, Group, cdx
image          image, image_path, path, file, filename, t1, t1w, nifti
=============  ============================================================================

Two OASIS conventions are also understood: when ``days`` is absent, the day offset embedded in
OASIS-3 session labels (``OAS30001_MR_d0129`` -> 129) is used; when ``age`` is absent but
``age_at_entry`` (``ageAtEntry``, ``AgeatEntry``) is present, the age at the visit is
``age_at_entry + days / 365.25``. OASIS-2's ``Group`` values ``Nondemented`` / ``Demented`` map to
``CN`` / ``AD``. Sex values must be ``M`` / ``F`` / ``male`` / ``female`` (numeric codes differ between
cohorts; pass ``sex_map``).

Pairing: per subject the sessions are ordered by ``days``; the earliest is the baseline (ties broken by
session label), and every later session (``days`` greater than the baseline's) gives one entry
``(baseline -> follow-up)``; sessions on the baseline's day are skipped (interval 0). Each entry carries the
baseline's age and diagnosis, ``target_diagnosis`` of the follow-up, ``interval_years = days / 365.25``,
``interval_days`` and both session labels.
"""

from __future__ import annotations

import csv
import os
import re
from pathlib import Path
from typing import Any, Dict, List, Mapping, Optional, Sequence, Union

from .datalist import (
    DEFAULT_DIAGNOSES,
    normalise_diagnosis,
    normalise_sex,
    split_subjects,
    write_datalist,
)

__all__ = ["OASIS_COLUMN_ALIASES", "read_sessions_csv", "pair_sessions", "oasis_datalist"]

PathLike = Union[str, os.PathLike]
DAYS_PER_YEAR = 365.25

OASIS_COLUMN_ALIASES: Dict[str, Sequence[str]] = {
    "subject": ("subject", "subject_id", "subjectid", "oasisid", "oasis_id", "ptid", "participant_id"),
    "session": ("session", "session_label", "session_id", "label", "mr id", "mr_id", "mrid", "mr_session"),
    "days": ("days", "days_since_entry", "days_to_visit", "days_since_baseline", "visit_days", "day"),
    "age": ("age", "age_at_visit", "ageatvisit"),
    "sex": ("sex", "gender", "m/f"),
    "diagnosis": ("diagnosis", "dx", "dx1", "clinical_dx", "group", "cdx"),
    "image": ("image", "image_path", "path", "file", "filename", "t1", "t1w", "nifti"),
    "age_at_entry": ("age_at_entry", "ageatentry"),
}
_REQUIRED_ROLES = ("subject", "session", "days", "age", "sex", "diagnosis", "image")
_OASIS_DX_ALIASES = {"nondemented": "CN", "demented": "AD"}
_LABEL_DAYS = re.compile(r"(?:^|_)d(\d+)$")


def _norm(name: str) -> str:
    return re.sub(r"[\s_\-/]+", "", name.strip().lower())


def _resolve_columns(header: Sequence[str], aliases: Mapping[str, Sequence[str]]) -> Dict[str, str]:
    lookup = {_norm(h): h for h in header}
    found = {}
    for role, names in aliases.items():
        for n in names:
            if _norm(n) in lookup:
                found[role] = lookup[_norm(n)]
                break
    return found


def read_sessions_csv(
    csv_path: PathLike,
    column_aliases: Optional[Mapping[str, Sequence[str]]] = None,
    sex_map: Optional[Mapping[str, str]] = None,
    diagnosis_labels: Sequence[str] = DEFAULT_DIAGNOSES,
    diagnosis_aliases: Optional[Mapping[str, str]] = None,
) -> List[Dict[str, Any]]:
    """Read a sessions table into normalised rows.

    Args:
        csv_path: the CSV file (comma or tab separated, header row first).
        column_aliases: extra accepted column names per role, merged with :data:`OASIS_COLUMN_ALIASES`.
        sex_map: optional ``value -> "M" / "F"`` for coded sex columns (e.g. ``{"1": "M", "2": "F"}``).
        diagnosis_labels: the diagnosis vocabulary.
        diagnosis_aliases: extra ``spelling -> label`` mappings.

    Returns:
        rows with keys ``subject, session, days, age, sex, diagnosis, image, line`` (``line`` = CSV line).

    Raises:
        FileNotFoundError: no such CSV.
        ValueError: required columns missing (all listed, with accepted spellings), or a bad value
            (the message names the line and column).
    """
    csv_path = Path(csv_path)
    if not csv_path.is_file():
        raise FileNotFoundError(f"sessions table '{csv_path}' does not exist.")
    aliases = {k: tuple(v) for k, v in OASIS_COLUMN_ALIASES.items()}
    for k, v in (column_aliases or {}).items():
        aliases[k] = tuple(v) + aliases.get(k, ())
    text = csv_path.read_text(encoding="utf-8-sig")
    dialect = csv.Sniffer().sniff(text.splitlines()[0] if text else ",", delimiters=",\t;")
    reader = csv.DictReader(text.splitlines(), dialect=dialect)
    header = reader.fieldnames or []
    cols = _resolve_columns(header, aliases)
    rows_raw = list(reader)
    derived = []
    if "days" not in cols and "session" in cols and rows_raw:
        if all(_LABEL_DAYS.search(r[cols["session"]].strip()) for r in rows_raw):
            derived.append("days")
    if "age" not in cols and "age_at_entry" in cols:
        derived.append("age")
    missing = [r for r in _REQUIRED_ROLES if r not in cols and r not in derived]
    if missing:
        detail = "; ".join(f"{m}: one of {list(aliases[m])}" for m in missing)
        raise ValueError(
            f"sessions table '{csv_path}' lacks required columns {missing} ({detail}); columns found: {header}."
        )
    dx_aliases = dict(_OASIS_DX_ALIASES)
    dx_aliases.update(diagnosis_aliases or {})
    dx_aliases = {k: v for k, v in dx_aliases.items() if v in diagnosis_labels}
    rows = []
    for i, r in enumerate(rows_raw):
        line = i + 2  # header is line 1

        def get(role, _r=r, _line=line):
            value = (_r.get(cols[role]) or "").strip()
            if value == "":
                raise ValueError(f"'{csv_path}' line {_line}: empty value in column {cols[role]!r} ({role}).")
            return value

        where = f"'{csv_path}' line {line}"
        session = get("session")
        if "days" in cols:
            try:
                days = float(get("days"))
            except ValueError:
                raise ValueError(
                    f"{where}: column {cols['days']!r} must be a number, got {r[cols['days']]!r}."
                ) from None
        else:
            days = float(_LABEL_DAYS.search(session).group(1))
        try:
            age = float(get("age")) if "age" in cols else float(get("age_at_entry")) + days / DAYS_PER_YEAR
        except ValueError:
            col = cols.get("age", cols.get("age_at_entry"))
            raise ValueError(f"{where}: column {col!r} must be a number, got {r[col]!r}.") from None
        sex_raw = get("sex")
        if sex_map and sex_raw in sex_map:
            sex_raw = sex_map[sex_raw]
        rows.append(
            {
                "subject": get("subject"),
                "session": session,
                "days": days,
                "age": age,
                "sex": normalise_sex(sex_raw, where),
                "diagnosis": normalise_diagnosis(get("diagnosis"), diagnosis_labels, dx_aliases, where),
                "image": get("image"),
                "line": line,
            }
        )
    return rows


def pair_sessions(rows: Sequence[Mapping[str, Any]]) -> List[Dict[str, Any]]:
    """Pair each subject's baseline (earliest ``days``) with each of its later sessions.

    Args:
        rows: output of :func:`read_sessions_csv` (``image`` may be relative; it is kept as is).

    Returns:
        entries ``{source, target, subject, session_source, session_target, age, sex, diagnosis,
        target_diagnosis, interval_days, interval_years}``, ordered by subject then interval.
    """
    by_subject: Dict[str, List[Mapping[str, Any]]] = {}
    for r in rows:
        by_subject.setdefault(str(r["subject"]), []).append(r)
    entries = []
    for subject in sorted(by_subject):
        sessions = sorted(by_subject[subject], key=lambda r: (r["days"], str(r["session"])))
        base = sessions[0]
        for fu in sessions[1:]:
            delta = fu["days"] - base["days"]
            if delta <= 0:
                continue
            entries.append(
                {
                    "source": base["image"],
                    "target": fu["image"],
                    "subject": subject,
                    "session_source": base["session"],
                    "session_target": fu["session"],
                    "age": float(base["age"]),
                    "sex": base["sex"],
                    "diagnosis": base["diagnosis"],
                    "target_diagnosis": fu["diagnosis"],
                    "interval_days": float(delta),
                    "interval_years": float(delta) / DAYS_PER_YEAR,
                }
            )
    return entries


def oasis_datalist(
    csv_path: PathLike,
    root: PathLike,
    out: PathLike,
    fractions: Sequence[float] = (0.8, 0.1, 0.1),
    seed: int = 0,
    check_files: bool = True,
    column_aliases: Optional[Mapping[str, Sequence[str]]] = None,
    sex_map: Optional[Mapping[str, str]] = None,
    diagnosis_labels: Sequence[str] = DEFAULT_DIAGNOSES,
    diagnosis_aliases: Optional[Mapping[str, str]] = None,
) -> Dict[str, List[Dict[str, Any]]]:
    """Convert a sessions table into a longitudinal datalist JSON (subject-level split).

    Args:
        csv_path: sessions table (see the module docstring for its columns).
        root: folder that relative image paths in the table are relative to.
        out: output JSON path.
        fractions: (training, validation, test) subject fractions for :func:`split_subjects`.
        seed: split seed.
        check_files: require every referenced image to exist.
        column_aliases, sex_map, diagnosis_labels, diagnosis_aliases: see :func:`read_sessions_csv`.

    Returns:
        the splits ``{"training": [...], "validation": [...], "test": [...]}`` as written.

    Raises:
        ValueError: missing columns / bad values (see :func:`read_sessions_csv`), or no subject with a
            follow-up.
        FileNotFoundError: with ``check_files``, an image is missing (the message names it and the CSV line).
    """
    rows = read_sessions_csv(csv_path, column_aliases, sex_map, diagnosis_labels, diagnosis_aliases)
    root = Path(root)
    for r in rows:
        p = Path(r["image"])
        p = p if p.is_absolute() else root / p
        if check_files and not p.is_file():
            raise FileNotFoundError(
                f"'{csv_path}' line {r['line']} (subject {r['subject']!r}, session {r['session']!r}) "
                f"refers to image '{p}', which does not exist."
            )
        r["image"] = str(p.resolve()) if p.exists() else str(p)
    entries = pair_sessions(rows)
    if not entries:
        raise ValueError(f"sessions table '{csv_path}' has no subject with a follow-up session after its baseline.")
    splits = split_subjects(entries, fractions=fractions, seed=seed)
    write_datalist(
        out,
        splits["training"],
        splits["validation"],
        splits["test"],
        metadata={
            "name": "longitudinal pairs from " + Path(csv_path).name,
            "description": "baseline -> follow-up pairs (monai_igg.data oasis-datalist)",
            "task": "brain",
            "diagnosis_labels": list(diagnosis_labels),
            "split_seed": seed,
            "split_fractions": list(fractions),
        },
    )
    return splits
