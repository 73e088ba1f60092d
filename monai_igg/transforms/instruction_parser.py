"""Free-text instructions -> covariates: the inverse of :class:`~monai_igg.transforms.BuildInstruction`.

The conditioning the model relies on lives in numeric / categorical covariate tokens
(:data:`monai_igg.networks.covariates.DEFAULT_COVARIATES`), while users type free text such as
``"75-year-old male, Alzheimer's disease; follow-up after 4 years"``. :func:`parse_instruction`
reads the covariates it can find in such a text and returns only those, normalised::

    parse_instruction("A 75 yo man with Alzheimer's, in 48 months")
    # {'age': 75.0, 'sex': 'M', 'diagnosis': 'AD', 'interval_years': 4.0}
    parse_instruction("Komatsuna plant, top view; growth over 2 days", task="plant")
    # {'interval_hours': 48.0}

Grammar (matching is case-insensitive unless stated otherwise; the text is scanned in the order
below and every recognised phrase is consumed, so that e.g. the number of an age is never read again
as an interval or as a bare age):

**Numbers.** ``4``, ``1.5``, ``0.5``, ``.5``, ``1e+06`` (as ``{:g}`` prints large numbers), the words
``one`` .. ``twelve``; ``a`` / ``an`` before a unit (``a year``); ``half a year``, ``a half year``,
``half-year``; ``a year and a half``, ``one and a half years``, ``2 years and a half``.

**Units.** years: ``years``, ``year``, ``yrs``, ``yr``, ``y``; months: ``months``, ``month``,
``mos``, ``mo``; weeks: ``weeks``, ``week``, ``wks``, ``wk``; days: ``days``, ``day``, ``d``; hours:
``hours``, ``hour``, ``hrs``, ``hr``, ``h``. The one-letter units ``y``, ``d``, ``h`` must be lower
case (so ``3D`` is not three days). ``m`` is *not* a unit (it is ambiguous with male / minutes).

**Age** (brain task): ``75-year-old``, ``75 years old``, ``75-yr-old``, ``75 yo``, ``75 y/o``,
``75 y.o.``, ``75 years of age``, ``aged 75``, ``age 75``, ``age: 75``, ``at the age of 75``,
``aged 75 years``. Failing those, one bare number between 18 and 120 that nothing else claimed
(``"male, 75, AD"``, ``"75 M"``, ``"F, 70"``) is the age. Ages given in other units are converted
to years. In the plant task such phrases are consumed and reported, never taken as the interval.

**Interval**: a number with a unit; brain -> ``interval_years`` (months / 12, weeks x 7 / 365.25,
days / 365.25, hours / (24 x 365.25)), plant -> ``interval_hours`` (days x 24, weeks x 168, ...).
A quantity is *cued* when it is preceded by ``after``, ``in``, ``over``, ``within``, ``following``,
``at``, ``by``, ``of``, ``plus``, ``+``, ``follow-up``, ``interval``, ``progression``, ``growth``,
``predict`` ... or followed by ``later``, ``after``, ``afterwards``, ``on``, ``ahead``, ``hence``,
``from now``, ``follow-up``, ``out``: ``"follow-up after 3.1 years"``, ``"4 years later"``,
``"in 48 months"``, ``"after 1.5 yrs"``, ``"over 2 years"``, ``"2-year follow-up"``, ``"+18 months"``,
``"growth over 48 hours"``, ``"after 2 days"``. When a cued quantity exists, uncued ones are reported
and ignored; otherwise an uncued quantity (``"4 years"``) is the interval, except, in the brain task,
one of more than 30 years (most likely an age written as ``"75 years"``: write ``"75-year-old"``).
Ranges (``"2-3 years"``, ``"2 to 3 years"``), backward intervals (``"2 years ago"`` / ``earlier`` /
``before``) and two different intervals are reported and left out.

**Impossible values** are an error (``ValueError`` naming the phrase, the covariate, its range and the value):
an age outside ``[0, 130]`` years or written with a minus sign (``"a -5-year-old man"``), a negative interval
(``"-2 years later"``), an interval that is not finite (``"1e999 years"``) or longer than a lifespan (130
years); the ranges are :data:`~monai_igg.networks.covariates.COVARIATE_BOUNDS`.

**Length.** Whitespace runs (spaces, tabs, line breaks) count as one space, so padding and line breaks never
change what is read, and the text, so collapsed, may hold at most :data:`MAX_INSTRUCTION_CHARS` characters:
an instruction is a sentence or two, and the bound keeps the time to read one small whatever is typed.

**Diagnosis** (brain task; the label must be in ``diagnosis_labels``): AD: ``Alzheimer's disease``,
``Alzheimer's``, ``Alzheimer disease``, ``alzheimers``, ``Alzheimer's dementia``, ``AD dementia``,
``dementia``, ``demented``, ``AD``; MCI: ``mild cognitive impairment``, ``mildly cognitively
impaired``, ``MCI``, ``EMCI``, ``LMCI``; CN: ``cognitively normal`` / ``unimpaired`` / ``intact`` /
``healthy``, ``normal cognition``, ``healthy control(s)``, ``normal control(s)``, ``healthy``,
``control``, ``normal``, ``CN``, ``NC``, ``HC``. Labels of ``diagnosis_labels`` outside CN / MCI / AD
are recognised literally (e.g. ``"FTD"``), and a label spelled as one of
:data:`~monai_igg.data.datalist.DEFAULT_DIAGNOSIS_ALIASES` stands for its diagnosis (``"NC"`` in
``("NC", "MCI", "AD")`` receives the CN phrases). A negated mention (``no dementia``, ``not MCI``,
``non-demented``, ``without signs of dementia``) is ignored. A diagnosis is never guessed: none stated
-> no ``diagnosis`` key; two different ones (``"MCI converting to AD"``) -> no key and a warning
naming both.

**Sex** (brain task): ``male``, ``man``, ``gentleman`` -> ``"M"``; ``female``, ``woman``, ``lady``
-> ``"F"``; ``sex: m`` / ``gender: f``; the upper-case letters ``M`` / ``F`` only as standalone
tokens (``"75 M"``, ``"F, 70"``, ``"75F"``), never inside a word or an abbreviation (``MCI``, ``MRI``,
``F/U`` are not a sex).
Failing those, the pronouns ``he`` / ``him`` / ``his`` and ``she`` / ``her`` / ``hers``. Both sexes
stated -> no key and a warning.

Not supported: number words above twelve (``seventy-five-year-old``), ``next year`` / ``a couple of
years`` and other quantities without a number, ``m`` for months, decimal commas (``1,5 years``),
titles (``Mr`` / ``Ms``: ambiguous with MR imaging and multiple sclerosis).

Warnings (``UserWarning``, unless ``warn=False``): nothing read (naming the text and what was looked
for); a number-looking fragment that could not be attributed (naming it); conflicts and the other
cases above.
"""

from __future__ import annotations

import math
import re
import warnings
from collections.abc import Hashable, Mapping, Sequence
from typing import Any

from monai.config import KeysCollection
from monai.transforms import MapTransform, Transform

from ..data.datalist import DEFAULT_DIAGNOSES, DEFAULT_DIAGNOSIS_ALIASES, normalise_diagnosis
from ..networks.covariates import check_covariate
from .text import _is_missing, _scalar

__all__ = [
    "INSTRUCTION_COVARIATES",
    "MAX_INSTRUCTION_CHARS",
    "parse_instruction",
    "merge_covariates",
    "ParseInstruction",
    "ParseInstructiond",
]

#: the covariates :func:`parse_instruction` can return, per task, in the order of the returned dict.
INSTRUCTION_COVARIATES: dict[str, tuple[str, ...]] = {
    "brain": ("age", "sex", "diagnosis", "interval_years"),
    "plant": ("interval_hours",),
}
#: the longest instruction read, in characters after whitespace runs are collapsed (see the module docstring).
MAX_INSTRUCTION_CHARS = 2000
_WHITESPACE = re.compile(r"\s+")

# ----------------------------------------------------------------------------------------------
# vocabulary
# ----------------------------------------------------------------------------------------------
_WORD_NUMBERS = {
    "one": 1.0,
    "two": 2.0,
    "three": 3.0,
    "four": 4.0,
    "five": 5.0,
    "six": 6.0,
    "seven": 7.0,
    "eight": 8.0,
    "nine": 9.0,
    "ten": 10.0,
    "eleven": 11.0,
    "twelve": 12.0,
}
_NUMBER = r"(?:\d+(?:\.\d+)?|\.\d+)(?:[eE][+-]?\d+)?"
# a digit number must not continue a word or another number ("T1", "3.5" read from ".5")
_NUM = rf"(?:(?<![\w.]){_NUMBER}|\b(?:{'|'.join(_WORD_NUMBERS)})\b)"
# single-letter units are lower case only: "3D" is an image dimension, not three days
_UNIT_PATTERNS = {
    "year": r"years?|yrs?|(?-i:y)",
    "month": r"months?|mos?",
    "week": r"weeks?|wks?",
    "day": r"days?|(?-i:d)",
    "hour": r"hours?|hrs?|(?-i:h)",
}
_UNIT = "(?:" + "|".join(f"(?P<{k}>{v})" for k, v in _UNIT_PATTERNS.items()) + r")(?![a-z])"
# (multiplier, divisor) from a unit to the task's interval unit; two factors keep e.g. 48 / 12 exact
_TO_TASK_UNIT = {
    "brain": {"year": (1.0, 1.0), "month": (1.0, 12.0), "week": (7.0, 365.25), "day": (1.0, 365.25),
              "hour": (1.0, 24.0 * 365.25)},
    "plant": {"year": (24.0 * 365.25, 1.0), "month": (24.0 * 365.25, 12.0), "week": (168.0, 1.0),
              "day": (24.0, 1.0), "hour": (1.0, 1.0)},
}
_INTERVAL_KEY = {"brain": "interval_years", "plant": "interval_hours"}
_HALF = r"and[\s-]+a[\s-]+half"
_PLUS = r"(?P<plus>\+\s*)?"

_I = re.IGNORECASE
# a minus sign right before an age's number ("a -5-year-old") is captured, so that it is refused, not dropped
_NEG = r"(?P<neg>(?<![\w.-])-)?"
_AGE_PATTERNS = tuple(
    re.compile(p, _I)
    for p in (
        rf"{_NEG}(?P<num>{_NUM})[\s-]*{_UNIT}[\s-]*old\b",  # 75-year-old, 75 years old, 75-yr-old
        rf"{_NEG}(?P<num>{_NUM})[\s-]*(?:y/o|y\.o\.?|yo)(?![a-z])",  # 75 yo, 75 y/o, 75 y.o.
        # one separator run before "of": two adjacent optional runs ("[\s-]*(?:unit)?[\s-]*") backtrack
        # quadratically over a long run of spaces / hyphens
        rf"{_NEG}(?P<num>{_NUM})[\s-]*(?:{_UNIT}[\s-]*)?of[\s-]+age\b",  # 75 years of age
        rf"\b(?:aged?|age[\s-]+of)[\s:=]*(?:(?<=[\s:=])(?P<neg>-))?(?P<num>{_NUM})"
        rf"(?:[\s-]*{_UNIT}(?:[\s-]*old\b)?)?",  # aged 75 (years)
    )
)
_RANGE = re.compile(rf"(?P<num>{_NUM})\s*(?:-|–|to|or)\s*(?P<num2>{_NUM})[\s-]*{_UNIT}", _I)
# quantities, most specific first: "one and a half years" must not be read as "a half year(s)"
_QUANTITY_PATTERNS = tuple(
    (re.compile(p, _I), value)
    for p, value in (
        (rf"{_PLUS}(?P<num>{_NUM})[\s-]+{_HALF}[\s-]+{_UNIT}", 0.5),  # one and a half years
        (rf"{_PLUS}(?P<num>{_NUM})[\s-]*{_UNIT}[\s-]+{_HALF}\b", 0.5),  # two years and a half
        (rf"{_PLUS}\ban?[\s-]+{_UNIT}[\s-]+{_HALF}\b", 1.5),  # a year and a half
        (rf"{_PLUS}\b(?:half[\s-]+an?|a[\s-]+half|half)[\s-]+{_UNIT}", 0.5),  # half a year, half-year
        (rf"{_PLUS}(?P<num>{_NUM})[\s-]*{_UNIT}", 0.0),  # 4 years, 48h, 2-year
        (rf"{_PLUS}\ban?[\s-]+{_UNIT}", 1.0),  # a year, an hour
    )
)
_CUE_BEFORE = re.compile(
    r"(?:\b(?:after|in|over|within|following|at|by|of|plus|interval|follow[\s-]?up|followup|f/u|progression|"
    r"growth|predict(?:ed|ion)?|another|elapsed|extra)|\+)[\s:=]*$",
    _I,
)
_CUE_AFTER = re.compile(
    r"^['’]?\s*(?:later|after(?:wards)?|on|ahead|hence|from\s+now|follow[\s-]?up|followup|f/u|out|"
    r"in\s+the\s+future)\b",
    _I,
)
_BACKWARD = re.compile(r"^['’]?\s*(?:ago|earlier|before|prior|previously)\b", _I)
# uncued "75 years" in a brain instruction is far more likely an age than a 75-year follow-up
_MAX_UNCUED_INTERVAL_YEARS = 30.0

_B = r"(?<![\w'’])"
_E = r"(?![\w'’])"
# (pattern, diagnosis in the default vocabulary), longest phrases first so that "cognitively normal"
# is consumed before "normal" and "AD dementia" before "AD" / "dementia"
_DIAGNOSIS_PATTERNS = (
    (r"alzheimer(?:['’]?s)?(?:[\s-]+(?:type[\s-]+)?(?:disease|dementia))?", "AD"),
    (r"ad[\s-]+dementia", "AD"),
    (r"dementia|demented", "AD"),
    (r"mild(?:ly)?[\s-]+cognitive(?:ly)?[\s-]+impair(?:ment|ed)", "MCI"),
    (r"[el]?mci", "MCI"),
    (r"cognitively[\s-]+(?:normal|unimpaired|intact|healthy)|normal[\s-]+cognition", "CN"),
    (r"(?:healthy|normal)[\s-]+(?:elderly[\s-]+)?(?:controls?|volunteers?|subjects?)", "CN"),
    (r"healthy|controls?|normal", "CN"),
    (r"cn|nc|hc", "CN"),
    (r"ad", "AD"),
)
_NEGATION = re.compile(
    r"\b(?:no|not|without|non|never|free[\s-]+of|negative[\s-]+for|rule[sd]?[\s-]+out)"
    r"(?:[\s-]+(?:signs?|evidence|history|symptoms?)(?:[\s-]+of)?)?[\s-]*$",
    _I,
)
_SEX_FIELD = re.compile(r"\b(?:sex|gender)[\s:=]+(?P<v>male|female|m|f)\b", _I)
_SEX_WORDS = (
    (re.compile(r"\b(?:male|man|gentleman)\b", _I), "M"),
    (re.compile(r"\b(?:female|woman|lady)\b", _I), "F"),
)
# upper case and standalone only: "MCI", "MRI", "F/U" (follow-up) never give a letter M / F; a digit may touch
# it ("75F")
_SEX_LETTER = re.compile(r"(?<![A-Za-z'’])(?<![A-Za-z]/)(?P<v>[MF])(?![A-Za-z'’]|/[A-Za-z])")
_PRONOUNS = (
    (re.compile(r"\b(?:he|him|his)\b", _I), "M"),
    (re.compile(r"\b(?:she|her|hers)\b", _I), "F"),
)
_BARE_NUMBER = re.compile(r"(?<![\w.+-])(?P<num>\d+(?:\.\d+)?)(?![\w%]|\.\d)")
_BARE_AGE_RANGE = (18.0, 120.0)
_FRAGMENT = re.compile(rf"(?<![\w.])[+-]?{_NUMBER}[^\s,;]*")

_LOOKED_FOR = {
    "brain": (
        "an age ('75-year-old', 'aged 75', '75 yo'), a sex ('male', 'female', 'woman', standalone 'M' / 'F'), "
        "a diagnosis ({labels}) and an interval ('follow-up after 2 years', '18 months later', 'in 3 years')"
    ),
    "plant": "an interval ('growth over 48 hours', 'after 2 days', '+36 h')",
}


# ----------------------------------------------------------------------------------------------
# scanning helpers
# ----------------------------------------------------------------------------------------------
class _Scan:
    """The text with every consumed phrase blanked out, so that no number or word is read twice."""

    def __init__(self, text: str) -> None:
        self.text = text
        self.masked = text

    def take(self, pattern: re.Pattern) -> list[re.Match]:
        """All matches of ``pattern`` in the text not consumed yet; they are consumed."""
        matches = list(pattern.finditer(self.masked))
        for m in matches:
            self.consume(m)
        return matches

    def consume(self, m: re.Match) -> None:
        # blanks keep the offsets and act as word boundaries for the later patterns
        s, e = m.span()
        self.masked = self.masked[:s] + " " * (e - s) + self.masked[e:]


def _number(text: str) -> float:
    key = text.strip().lower()
    return _WORD_NUMBERS[key] if key in _WORD_NUMBERS else float(key)


def _unit(m: re.Match) -> str | None:
    return next((k for k in _UNIT_PATTERNS if m.groupdict().get(k)), None)


def _convert(value: float, unit: str, task: str) -> float:
    mul, div = _TO_TASK_UNIT[task][unit]
    return value * mul / div


def _fragment(m: re.Match) -> str:
    return " ".join(m.group(0).split())


def _same(values: Sequence[float]) -> bool:
    return all(math.isclose(v, values[0], rel_tol=1e-9, abs_tol=1e-12) for v in values)


def _diagnosis_label(phrase: str, canonical: str, labels: tuple[str, ...]) -> str | None:
    """The label of ``labels`` a phrase stands for, or None when the vocabulary has no such diagnosis."""
    spelled = " ".join(re.split(r"[\s-]+", phrase.replace("’", "'")))
    for candidate in (spelled, canonical):
        try:
            return normalise_diagnosis(candidate, labels)
        except ValueError:
            pass
    # a vocabulary may spell a default diagnosis as one of its aliases, e.g. ("NC", "MCI", "AD")
    for label in labels:
        if DEFAULT_DIAGNOSIS_ALIASES.get(label.strip().lower()) == canonical:
            return label
    return None


def _where(scan: _Scan, phrase: str, what: str) -> str:
    return f"parse_instruction: in {scan.text!r}, {phrase!r} is not {what}: "


def _read_ages(scan: _Scan) -> tuple[list[float], list[str]]:
    """Ages stated in the text, in years.

    Raises:
        ValueError: an age outside its range (``COVARIATE_BOUNDS``), a negative one included.
    """
    values, phrases = [], []
    for pattern in _AGE_PATTERNS:
        for m in scan.take(pattern):
            unit = _unit(m) or "year"
            # an age in months / weeks still goes to years: the covariate is in years
            age = _convert(_number(m.group("num")), unit, "brain")
            phrase = _fragment(m)
            where = _where(scan, phrase, "a possible age")
            values.append(check_covariate("age", -age if m.group("neg") else age, where))
            phrases.append(phrase)
    return values, phrases


def _read_intervals(scan: _Scan, task: str, notes: list[str]) -> float | None:
    """The interval of the text in the task's unit, or None; notes say what was left out and why.

    Raises:
        ValueError: a quantity that cannot be an interval: negative, not finite, or longer than the range of
            ``COVARIATE_BOUNDS``.
    """
    key = _INTERVAL_KEY[task]
    for m in scan.take(_RANGE):
        notes.append(f"range {_fragment(m)!r} is not a single interval; give one value")
    cued: list[tuple[float, str]] = []
    uncued: list[tuple[float, str]] = []
    for pattern, value in _QUANTITY_PATTERNS:
        for m in pattern.finditer(scan.masked):
            before, after = scan.masked[: m.start()], scan.masked[m.end() :]
            scan.consume(m)
            phrase = _fragment(m)
            num = m.groupdict().get("num")
            amount = _number(num) + value if num is not None else value
            interval = _convert(amount, _unit(m) or "year", task)
            if before.endswith("-") and (len(before) == 1 or before[-2].isspace()):
                phrase, interval = f"-{phrase}", -interval
            # every quantity, cued or not: "-2 years" or "1e999 years" is a slip to report, not a value to drop
            interval = check_covariate(key, interval, _where(scan, phrase, "a follow-up interval"))
            if _BACKWARD.match(after):
                notes.append(f"backward interval {phrase!r} ignored; the model predicts forward in time")
                continue
            is_cued = bool(m.group("plus")) or bool(_CUE_BEFORE.search(before)) or bool(_CUE_AFTER.match(after))
            (cued if is_cued else uncued).append((interval, phrase))
    if cued:
        for _, phrase in uncued:
            notes.append(f"could not attribute {phrase!r} (another quantity is cued as the interval)")
        pool = cued
    else:
        pool = []
        for interval, phrase in uncued:
            if task == "brain" and interval > _MAX_UNCUED_INTERVAL_YEARS:
                notes.append(
                    f"could not attribute {phrase!r}: too long for an interval without a cue such as 'after' / "
                    "'later', and not worded as an age ('75-year-old', 'aged 75')"
                )
            else:
                pool.append((interval, phrase))
    if not pool:
        return None
    if not _same([v for v, _ in pool]):
        notes.append(f"conflicting intervals {[p for _, p in pool]}; interval left out")
        return None
    return pool[0][0]


def _read_diagnosis(scan: _Scan, labels: tuple[str, ...], notes: list[str]) -> str | None:
    default = set(DEFAULT_DIAGNOSES)
    patterns = [
        (re.escape(" ".join(lab.split())), lab)  # the text's whitespace is collapsed, so is the label's
        for lab in labels
        if lab not in default and DEFAULT_DIAGNOSIS_ALIASES.get(lab.strip().lower()) not in default
    ]
    patterns = sorted(patterns, key=lambda p: -len(p[0])) + list(_DIAGNOSIS_PATTERNS)
    mentions: list[tuple[int, str, str]] = []
    for pattern, canonical in patterns:
        for m in scan.take(re.compile(_B + f"(?:{pattern})" + _E, _I)):
            phrase = _fragment(m)
            if _NEGATION.search(scan.masked[: m.start()]):
                notes.append(f"negated diagnosis {phrase!r} ignored")
                continue
            label = canonical if canonical in labels else _diagnosis_label(phrase, canonical, labels)
            if label is None:
                notes.append(f"diagnosis {phrase!r} ({canonical}) is not one of diagnosis_labels {list(labels)}")
                continue
            mentions.append((m.start(), label, phrase))
    found: dict[str, list[str]] = {}
    for _, label, phrase in sorted(mentions):  # in the order of the text, for a readable warning
        found.setdefault(label, []).append(phrase)
    if len(found) > 1:
        named = ", ".join(f"{lab} ({' / '.join(repr(p) for p in ps)})" for lab, ps in found.items())
        notes.append(f"conflicting diagnoses {named}; diagnosis left out rather than guessed")
        return None
    return next(iter(found), None)


def _read_sex(scan: _Scan, notes: list[str]) -> str | None:
    found: dict[str, list[str]] = {}
    for m in scan.take(_SEX_FIELD):
        found.setdefault(m.group("v")[0].upper(), []).append(_fragment(m))
    for pattern, sex in _SEX_WORDS:
        for m in scan.take(pattern):
            found.setdefault(sex, []).append(_fragment(m))
    for m in scan.take(_SEX_LETTER):
        found.setdefault(m.group("v"), []).append(_fragment(m))
    if not found:  # pronouns are the weakest evidence: only when nothing explicit was said
        for pattern, sex in _PRONOUNS:
            for m in scan.take(pattern):
                found.setdefault(sex, []).append(_fragment(m))
    if len(found) > 1:
        named = ", ".join(f"{s} ({' / '.join(repr(p) for p in ps)})" for s, ps in found.items())
        notes.append(f"conflicting sexes {named}; sex left out")
        return None
    return next(iter(found), None)


# ----------------------------------------------------------------------------------------------
# public API
# ----------------------------------------------------------------------------------------------
def parse_instruction(
    text: str,
    task: str = "brain",
    diagnosis_labels: Sequence[str] = DEFAULT_DIAGNOSES,
    warn: bool = True,
) -> dict[str, Any]:
    """Read the covariates stated in a free-text instruction (grammar: see the module docstring).

    Args:
        text: the instruction, e.g. ``"75-year-old male, Alzheimer's disease; follow-up after 4 years"``.
        task: ``"brain"`` (``age``, ``sex``, ``diagnosis``, ``interval_years``) or ``"plant"``
            (``interval_hours``).
        diagnosis_labels: the diagnosis vocabulary; only these labels are returned.
        warn: emit a ``UserWarning`` when nothing was read, when a number-looking fragment could not
            be attributed, or for conflicts (two diagnoses, two sexes, two intervals...).

    Returns:
        only the covariates found, normalised: ``age`` (float, years), ``sex`` (``"M"`` / ``"F"``),
        ``diagnosis`` (a label of ``diagnosis_labels``), ``interval_years`` or ``interval_hours``
        (float), in the order of :data:`INSTRUCTION_COVARIATES`.

    Raises:
        TypeError: ``text`` is not a string.
        ValueError: unknown ``task``; an instruction longer than :data:`MAX_INSTRUCTION_CHARS` characters
            (whitespace runs counted as one); an impossible value: an age outside ``[0, 130]`` years, a
            negative, infinite or longer-than-a-lifespan interval (the message names the phrase, the
            covariate, its range and the value).
    """
    if task not in INSTRUCTION_COVARIATES:
        raise ValueError(f"`task` must be one of {tuple(INSTRUCTION_COVARIATES)}, got {task!r}.")
    if not isinstance(text, str):
        raise TypeError(f"instruction must be a string, got {type(text).__name__}.")
    # once, in linear time, before any pattern runs: the patterns' separators ("[\s-]*") then never meet a
    # long whitespace run, and the length bound below holds for any padding
    text = _WHITESPACE.sub(" ", text).strip()
    if len(text) > MAX_INSTRUCTION_CHARS:
        raise ValueError(
            f"instruction has {len(text)} characters (whitespace runs counted as one), more than "
            f"MAX_INSTRUCTION_CHARS = {MAX_INSTRUCTION_CHARS}: give the covariates in a sentence or two, e.g. "
            f"'75-year-old woman with AD, 4 years later' (starts {text[:60]!r})."
        )
    labels = tuple(str(lab) for lab in diagnosis_labels)
    scan = _Scan(text)
    notes: list[str] = []
    found: dict[str, Any] = {}

    # ages first: their "75-year" would otherwise be read as a 75-year interval
    ages, age_phrases = _read_ages(scan)
    if task == "plant":
        notes.extend(f"could not attribute {p!r} (the plant task has no age covariate)" for p in age_phrases)
        ages = []
    interval = _read_intervals(scan, task, notes)
    if interval is not None:
        found[_INTERVAL_KEY[task]] = float(interval)
    if task == "brain":
        diagnosis = _read_diagnosis(scan, labels, notes)
        if diagnosis is not None:
            found["diagnosis"] = diagnosis
        sex = _read_sex(scan, notes)  # after the diagnosis, so that nothing of "MCI" is left for "M"
        if sex is not None:
            found["sex"] = sex
        if not ages:
            bare = [m for m in _BARE_NUMBER.finditer(scan.masked)
                    if _BARE_AGE_RANGE[0] <= float(m.group("num")) <= _BARE_AGE_RANGE[1]]
            if len(bare) == 1:  # a single plausible number is the age ("male, 75, AD"); several are ambiguous
                scan.consume(bare[0])
                ages = [float(bare[0].group("num"))]
        if ages and _same(ages):
            found["age"] = float(ages[0])
        elif ages:
            notes.append(f"conflicting ages {age_phrases}; age left out")
    for m in _FRAGMENT.finditer(scan.masked):
        notes.append(f"could not attribute {_fragment(m).rstrip('.:')!r}")

    out = {k: found[k] for k in INSTRUCTION_COVARIATES[task] if k in found}
    if warn and (notes or not out):
        head = f"parse_instruction: in {text!r} (task {task!r}): "
        if not out:
            looked = _LOOKED_FOR[task].format(labels=", ".join(labels))
            notes.insert(0, f"could not read any covariate; looked for {looked}")
        warnings.warn(head + "; ".join(notes) + ".", UserWarning, stacklevel=2)
    return out


def merge_covariates(parsed: Mapping[str, Any], explicit: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """Combine covariates read from a text with explicitly given ones; the explicit values win.

    Args:
        parsed: e.g. the output of :func:`parse_instruction`.
        explicit: covariates given directly (a datalist row, keyword arguments). ``None``, NaN and
            empty strings mean "not given" and leave the parsed value in place.

    Returns:
        a new dict: every parsed key, overridden or completed by the given explicit values.
    """
    out = dict(parsed)
    for key, value in (explicit or {}).items():
        if not _is_missing(_scalar(value)):
            out[key] = value
    return out


class ParseInstruction(Transform):
    """Array-style transform: instruction string -> dict of the covariates it states.

    Args:
        task, diagnosis_labels, warn: see :func:`parse_instruction`.

    Example::

        ParseInstruction("brain")("75-year-old man with AD; +4 years")
        # {'age': 75.0, 'sex': 'M', 'diagnosis': 'AD', 'interval_years': 4.0}
    """

    def __init__(self, task: str = "brain", diagnosis_labels: Sequence[str] = DEFAULT_DIAGNOSES,
                 warn: bool = True) -> None:
        if task not in INSTRUCTION_COVARIATES:
            raise ValueError(f"`task` must be one of {tuple(INSTRUCTION_COVARIATES)}, got {task!r}.")
        self.task = task
        self.diagnosis_labels = tuple(diagnosis_labels)
        self.warn = warn

    def __call__(self, text: str) -> dict[str, Any]:  # type: ignore[override]
        """Args: text: the instruction. Returns: the covariates found (see :func:`parse_instruction`).
        Raises: TypeError: ``text`` is not a string."""
        return parse_instruction(text, self.task, self.diagnosis_labels, self.warn)


class ParseInstructiond(MapTransform):
    """Dictionary version of :class:`ParseInstruction`: fills covariate keys from ``data[key]``.

    A covariate key that is absent, ``None``, NaN or an empty string in the data dictionary is set
    from the parsed text; a given value (a datalist column) is kept unless ``overwrite=True``. With
    several ``keys`` the texts are read in order and, without ``overwrite``, a later text only fills
    what is still missing.

    Args:
        keys: keys of the instruction strings.
        task, diagnosis_labels, warn: see :func:`parse_instruction`.
        overwrite: let the parsed values replace given ones.
        allow_missing_keys: skip a key that is absent or ``None`` instead of raising.

    Raises:
        KeyError: a key is absent (MONAI's ``key_iterator``) and ``allow_missing_keys`` is False.
        ValueError: a key holds ``None`` and ``allow_missing_keys`` is False.
        TypeError: a key holds something other than a string.
    """

    def __init__(
        self,
        keys: KeysCollection = "text",
        task: str = "brain",
        diagnosis_labels: Sequence[str] = DEFAULT_DIAGNOSES,
        overwrite: bool = False,
        warn: bool = True,
        allow_missing_keys: bool = False,
    ) -> None:
        super().__init__(keys, allow_missing_keys)
        self.parser = ParseInstruction(task, diagnosis_labels, warn)
        self.overwrite = overwrite

    def __call__(self, data: Mapping[Hashable, Any]) -> dict[Hashable, Any]:
        d = dict(data)
        for key in self.key_iterator(d):
            text = d[key]
            if text is None:
                if self.allow_missing_keys:
                    continue
                raise ValueError(f"instruction key {key!r} is None; set allow_missing_keys=True to skip it.")
            if not isinstance(text, str):
                raise TypeError(f"instruction key {key!r} must hold a string, got {type(text).__name__}.")
            for name, value in self.parser(text).items():
                if self.overwrite or name not in d or _is_missing(_scalar(d[name])):
                    d[name] = value
        return d
