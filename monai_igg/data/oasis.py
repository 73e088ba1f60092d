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
import io
import math
import os
import re
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from monai.config import PathLike

from ..networks.covariates import COVARIATE_BOUNDS, check_covariate
from .datalist import (
    AGE_TOLERANCE_YEARS,
    DEFAULT_DIAGNOSES,
    check_int,
    check_split_fractions,
    normalise_diagnosis,
    normalise_sex,
    split_subjects,
    write_datalist,
)

__all__ = ["OASIS_COLUMN_ALIASES", "read_sessions_csv", "pair_sessions", "oasis_datalist"]

DAYS_PER_YEAR = 365.25

OASIS_COLUMN_ALIASES: dict[str, Sequence[str]] = {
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


def _resolve_columns(
    header: Sequence[str],
    aliases: Mapping[str, Sequence[str]],
    preferred: Mapping[str, Sequence[str]],
    where: str,
) -> dict[str, str]:
    """Map each role to its header column; two columns that could fill one role are an error.

    A caller's own spellings (``preferred``) win over the defaults, so an ambiguous table can be read by
    naming the intended column.
    """
    found = {}
    for role, names in aliases.items():
        for candidates in (preferred.get(role, ()), names):
            wanted = {_norm(n) for n in candidates}
            hits = [(i, h) for i, h in enumerate(header) if h and _norm(h) in wanted]
            if len(hits) > 1:
                cols = ", ".join(f"{h!r} (column {i + 1})" for i, h in hits)
                raise ValueError(
                    f"{where}: columns {cols} all name the {role!r} column; drop or rename all but one, or pass "
                    f"`column_aliases` naming the one to use."
                )
            if hits:
                found[role] = hits[0][1]
                break
    return found


def _decode(data: bytes, csv_path: Path, encoding: str) -> str:
    try:
        return data.decode(encoding)
    except UnicodeDecodeError as e:
        line = data.count(b"\n", 0, e.start) + 1
        col = e.start - (data.rfind(b"\n", 0, e.start) + 1) + 1
        raise ValueError(
            f"'{csv_path}' line {line}, byte {col} of the line: byte 0x{data[e.start]:02x} is not valid {encoding} "
            f"({e.reason}); save the table as UTF-8, or pass its encoding (e.g. encoding='latin-1', CLI "
            f"--encoding latin-1)."
        ) from None
    except LookupError:
        raise ValueError(f"unknown text encoding {encoding!r} for '{csv_path}'.") from None


def _read_table(csv_path: Path, encoding: str) -> tuple:
    """Header and ``(line, fields)`` records of a comma / tab / semicolon separated table."""
    text = _decode(csv_path.read_bytes(), csv_path, encoding)
    first = next((ln for ln in text.splitlines() if ln.strip()), "")
    if not first:
        raise ValueError(f"'{csv_path}' is empty: expected a header row and one row per session.")
    try:
        # sniff the header only: data values (dates, decimal commas) mislead the sniffer
        dialect: Any = csv.Sniffer().sniff(first, delimiters=",\t;")
    except csv.Error:
        dialect = csv.excel  # a single column has no delimiter to find: read it as comma separated
    reader = csv.reader(io.StringIO(text, newline=""), dialect=dialect)
    records = []
    start = 1
    try:
        for fields in reader:
            records.append((start, fields))
            start = reader.line_num + 1
    except csv.Error as e:
        raise ValueError(f"'{csv_path}' line {reader.line_num}: malformed CSV ({e}).") from None
    records = [(ln, f) for ln, f in records if any(x.strip() for x in f)]  # blank lines carry nothing
    if not records:
        raise ValueError(f"'{csv_path}' has no header row: every line is blank.")
    (_, header), rows = records[0], records[1:]
    header = [h.strip() for h in header]
    seen: dict[str, int] = {}
    for i, h in enumerate(header):
        if h and h in seen:
            raise ValueError(
                f"'{csv_path}' line {records[0][0]}: column name {h!r} appears twice (columns {seen[h] + 1} and "
                f"{i + 1}); a reader would silently keep one of them."
            )
        seen[h] = i
    for line, fields in rows:
        if len(fields) != len(header):
            raise ValueError(
                f"'{csv_path}' line {line}: {len(fields)} fields, but the header has {len(header)} columns "
                f"({header}); check the delimiters and quoting of this row."
            )
    return header, rows


def _finite(
    value: str, where: str, column: str, minimum: float | None = None, maximum: float | None = None, unit: str = ""
) -> float:
    try:
        x = float(value)
    except ValueError:
        x = None
    if x is None or not math.isfinite(x):
        raise ValueError(f"{where}, column {column!r}: must be a finite number, got {value!r}.")
    if (minimum is not None and x < minimum) or (maximum is not None and x > maximum):
        bounds = [f">= {minimum:g}"] * (minimum is not None) + [f"<= {maximum:g}"] * (maximum is not None)
        raise ValueError(
            f"{where}, column {column!r}: must be {' and '.join(bounds)}{' ' + unit if unit else ''}, got {value!r}."
        )
    return x


def _check_subjects(rows: Sequence[Mapping[str, Any]], csv_path: Path) -> None:
    """One sex per subject, and no session younger than the subject's baseline (within ``AGE_TOLERANCE_YEARS``)."""
    by_subject: dict[str, list[Mapping[str, Any]]] = {}
    for r in rows:
        by_subject.setdefault(str(r["subject"]), []).append(r)
    for subject, sessions in by_subject.items():
        first = sessions[0]
        other = next((r for r in sessions if r["sex"] != first["sex"]), None)
        if other is not None:
            raise ValueError(
                f"'{csv_path}' lines {first['line']} and {other['line']}: subject {subject!r} has sex {first['sex']!r} "
                f"in session {first['session']!r} but {other['sex']!r} in session {other['session']!r}; one subject "
                f"has one sex."
            )
        sessions = sorted(sessions, key=lambda r: (r["days"], str(r["session"])))
        base = sessions[0]
        for r in sessions[1:]:
            # only backwards: some tables repeat the age at entry on every session, which is not an error
            if r["days"] > base["days"] and r["age"] < base["age"] - AGE_TOLERANCE_YEARS:
                raise ValueError(
                    f"'{csv_path}' lines {base['line']} and {r['line']}: subject {subject!r} is {base['age']:g} at "
                    f"session {base['session']!r} (day {base['days']:g}) but {r['age']:g} at the later session "
                    f"{r['session']!r} (day {r['days']:g}); the ages run backwards (tolerance "
                    f"{AGE_TOLERANCE_YEARS:g} year)."
                )


def read_sessions_csv(
    csv_path: PathLike,
    column_aliases: Mapping[str, Sequence[str]] | None = None,
    sex_map: Mapping[str, str] | None = None,
    diagnosis_labels: Sequence[str] = DEFAULT_DIAGNOSES,
    diagnosis_aliases: Mapping[str, str] | None = None,
    encoding: str = "utf-8-sig",
) -> list[dict[str, Any]]:
    """Read a sessions table into normalised rows.

    Args:
        csv_path: the CSV file (comma, tab or semicolon separated, header row first; a single column is
            read as comma separated).
        column_aliases: extra accepted column names per role, merged with :data:`OASIS_COLUMN_ALIASES`;
            they take precedence, so they also pick one of two columns that both match a role.
        sex_map: optional ``value -> "M" / "F"`` for coded sex columns (e.g. ``{"1": "M", "2": "F"}``).
        diagnosis_labels: the diagnosis vocabulary.
        diagnosis_aliases: extra ``spelling -> label`` mappings.
        encoding: text encoding of the file (default UTF-8, with or without a byte-order mark).

    Returns:
        rows with keys ``subject, session, days, age, sex, diagnosis, image, line`` (``line`` = CSV line).

    Raises:
        FileNotFoundError: no such CSV.
        ValueError: the file is not text in ``encoding``, is empty or malformed, repeats a column name,
            has two columns for one role, lacks required columns (all listed, with accepted spellings), a
            row has the wrong number of fields, repeats a (subject, session), or holds a bad value (empty,
            not a finite number, an age outside [0, 130] years (``COVARIATE_BOUNDS``), unknown sex or
            diagnosis). The message names the file, the line and the column. Also: a subject with two sexes,
            or a later session younger than the subject's baseline (naming both lines).
    """
    csv_path = Path(csv_path)
    if not csv_path.is_file():
        raise FileNotFoundError(f"sessions table '{csv_path}' does not exist.")
    aliases = {k: tuple(v) for k, v in OASIS_COLUMN_ALIASES.items()}
    preferred = {k: tuple(v) for k, v in (column_aliases or {}).items()}
    for k, v in preferred.items():
        aliases[k] = v + aliases.get(k, ())
    header, records = _read_table(csv_path, encoding)
    cols = _resolve_columns(header, aliases, preferred, f"'{csv_path}' line 1")
    index = {h: i for i, h in enumerate(header)}
    derived = []
    if "days" not in cols and "session" in cols and records:
        j = index[cols["session"]]
        if all(_LABEL_DAYS.search(f[j].strip()) for _, f in records):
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
    first_line: dict[tuple, int] = {}
    for line, fields in records:
        where = f"'{csv_path}' line {line}"

        def get(role, _f=fields, _where=where):
            value = _f[index[cols[role]]].strip()
            if value == "":
                raise ValueError(f"{_where}, column {cols[role]!r}: empty value ({role}).")
            return value

        subject, session = get("subject"), get("session")
        if (subject, session) in first_line:
            raise ValueError(
                f"{where}, column {cols['session']!r}: session {session!r} of subject {subject!r} already appears "
                f"on line {first_line[(subject, session)]}; each session must have one row."
            )
        first_line[(subject, session)] = line
        if "days" in cols:
            days = _finite(get("days"), where, cols["days"])
        else:
            days = float(_LABEL_DAYS.search(session).group(1))
        lo, hi, unit = COVARIATE_BOUNDS["age"]
        if "age" in cols:
            age = _finite(get("age"), where, cols["age"], minimum=lo, maximum=hi, unit=unit)
        else:
            age = _finite(get("age_at_entry"), where, cols["age_at_entry"], minimum=lo, maximum=hi, unit=unit)
            age += days / DAYS_PER_YEAR
            if not lo <= age <= hi:
                raise ValueError(
                    f"{where}, column {cols['age_at_entry']!r}: the age at the visit ({age:g} = age at entry + "
                    f"{days:g} days) must be >= {lo:g} and <= {hi:g} {unit}."
                )
        sex_raw = get("sex")
        if sex_map and sex_raw in sex_map:
            sex_raw = sex_map[sex_raw]
        rows.append(
            {
                "subject": subject,
                "session": session,
                "days": days,
                "age": age,
                "sex": normalise_sex(sex_raw, f"{where}, column {cols['sex']!r}"),
                "diagnosis": normalise_diagnosis(
                    get("diagnosis"), diagnosis_labels, dx_aliases, f"{where}, column {cols['diagnosis']!r}"
                ),
                "image": get("image"),
                "line": line,
            }
        )
    _check_subjects(rows, csv_path)
    return rows


def pair_sessions(rows: Sequence[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """Pair each subject's baseline (earliest ``days``) with each of its later sessions.

    Args:
        rows: output of :func:`read_sessions_csv` (``image`` may be relative; it is kept as is).

    Returns:
        entries ``{source, target, subject, session_source, session_target, age, sex, diagnosis,
        target_diagnosis, interval_days, interval_years}``, ordered by subject then interval.

    Raises:
        ValueError: a follow-up whose image is the baseline's own, or an interval longer than
            :data:`~monai_igg.networks.covariates.MAX_INTERVAL_YEARS`.
    """
    by_subject: dict[str, list[Mapping[str, Any]]] = {}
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
            where = f"subject {subject!r}, sessions {base['session']!r} -> {fu['session']!r}"
            if "line" in base and "line" in fu:
                where = f"lines {base['line']} and {fu['line']} ({where})"
            if os.path.normpath(str(fu["image"])) == os.path.normpath(str(base["image"])):
                raise ValueError(
                    f"{where}: both sessions refer to image '{base['image']}'; a pair over {delta:g} days needs two "
                    f"scans."
                )
            check_covariate("interval_years", float(delta) / DAYS_PER_YEAR, f"{where}: ")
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
    column_aliases: Mapping[str, Sequence[str]] | None = None,
    sex_map: Mapping[str, str] | None = None,
    diagnosis_labels: Sequence[str] = DEFAULT_DIAGNOSES,
    diagnosis_aliases: Mapping[str, str] | None = None,
    encoding: str = "utf-8-sig",
) -> dict[str, list[dict[str, Any]]]:
    """Convert a sessions table into a longitudinal datalist JSON (subject-level split).

    Args:
        csv_path: sessions table (see the module docstring for its columns).
        root: folder that relative image paths in the table are relative to.
        out: output JSON path.
        fractions: (training, validation, test) subject fractions for :func:`split_subjects`.
        seed: split seed.
        check_files: require every referenced image to exist.
        column_aliases, sex_map, diagnosis_labels, diagnosis_aliases, encoding: see :func:`read_sessions_csv`.

    Returns:
        the splits ``{"training": [...], "validation": [...], "test": [...]}`` as written.

    Raises:
        ValueError: bad ``fractions``, ``seed`` or ``diagnosis_labels`` (checked before the table is read),
            a bad table (see :func:`read_sessions_csv`), or no subject with a follow-up.
        FileNotFoundError: with ``check_files``, an image is missing (the message names it and the CSV line).
    """
    fractions = check_split_fractions(fractions)
    check_int(seed, "seed", 0)
    labels = tuple(diagnosis_labels)
    if not labels or len(set(labels)) != len(labels) or not all(isinstance(d, str) and d.strip() for d in labels):
        raise ValueError(f"`diagnosis_labels` must be distinct non-empty strings, got {diagnosis_labels!r}.")
    rows = read_sessions_csv(csv_path, column_aliases, sex_map, labels, diagnosis_aliases, encoding)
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
