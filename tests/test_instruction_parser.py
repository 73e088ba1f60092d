"""Free-text instructions -> covariates (parse_instruction, merge_covariates, ParseInstruction(d))."""

from __future__ import annotations

import itertools
import math
import warnings

import numpy as np
import pytest

from monai_igg.transforms import (
    INSTRUCTION_COVARIATES,
    BuildInstruction,
    ParseInstruction,
    ParseInstructiond,
    merge_covariates,
    parse_instruction,
)

EXPECTED = {"age": 75.0, "sex": "M", "diagnosis": "AD", "interval_years": 4.0}


def _quiet(text, **kwargs):
    """Parse and fail on any warning: a clean instruction must not warn."""
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        return parse_instruction(text, **kwargs)


def test_round_trip_of_built_brain_instructions():
    build = BuildInstruction("brain")
    ages = (18, 55, 63.4, 72, 88, 101)
    intervals = (0.0, 0.05, 0.5, 1.0, 3.14, 4.96, 12.35)
    sexes = ("F", "M", "female", "man")
    diagnoses = ("CN", "NC", "normal", "MCI", "AD", "AD dementia")
    for age, sex, dx, interval in itertools.product(ages, sexes, diagnoses, intervals):
        text = build({"age": age, "sex": sex, "diagnosis": dx, "interval_years": interval})
        got = _quiet(text)
        assert list(got) == list(INSTRUCTION_COVARIATES["brain"]), text
        assert got["age"] == float(f"{age:.0f}"), text
        assert got["sex"] == ("F" if sex in ("F", "female") else "M"), text
        assert got["diagnosis"] == {"NC": "CN", "normal": "CN", "AD dementia": "AD"}.get(dx, dx), text
        assert got["interval_years"] == float(f"{interval:.1f}"), text


def test_round_trip_of_built_plant_instructions_and_custom_wording():
    build = BuildInstruction("plant")
    for hours in (0, 0.5, 1, 12, 36, 48, 123.456, 1e6, 0.0025, 1e-5):
        text = build({"interval_hours": hours})
        assert _quiet(text, task="plant") == {"interval_hours": float(f"{hours:g}")}, text
    custom = {
        "description": "Scan of a {sex} patient aged {age:d} ({diagnosis})",
        "progression": "predict {interval_years:.2f} y later",
        "separator": " -> ",
        "value_maps": {"sex": {"F": "woman", "M": "man"}, "diagnosis": {"AD": "dementia"}},
    }
    text = BuildInstruction(templates=custom)({"age": 71.6, "sex": "F", "diagnosis": "AD", "interval_years": 3.14})
    assert text == "Scan of a woman patient aged 72 (dementia) -> predict 3.14 y later"
    assert _quiet(text) == {"age": 72.0, "sex": "F", "diagnosis": "AD", "interval_years": 3.14}


@pytest.mark.parametrize(
    "text",
    [
        "75-year-old male, Alzheimer's disease; follow-up after 4 years",
        "male, 75, AD, 4 years later",
        "A 75 yo man with Alzheimer's, in 48 months",
        "Alzheimer's disease, M, age 75, after 4.0 yrs",
        "75-year-old man with AD; +4 years",
        "75 M, alzheimers, four years later",
        "a gentleman aged 75 years with dementia, 4-year follow-up",
        "AD patient, 75 years old, sex: m, over 4 y",
        "75M with AD dementia, +208.71 weeks",
    ],
)
def test_paraphrases_give_identical_covariates(text):
    got = _quiet(text)
    assert got.keys() == EXPECTED.keys()
    assert got["age"] == EXPECTED["age"] and got["sex"] == "M" and got["diagnosis"] == "AD"
    assert math.isclose(got["interval_years"], 4.0, rel_tol=1e-4)
    if "weeks" not in text:
        assert got == EXPECTED  # exact, not only close


@pytest.mark.parametrize(
    "text, years",
    [
        ("18 months later", 1.5),
        ("in 6 mo", 0.5),
        ("+3 months", 0.25),
        ("after 2 weeks", 14 / 365.25),
        ("over 6 wks", 42 / 365.25),
        ("after 365.25 days", 1.0),
        ("follow-up after 30 d", 30 / 365.25),
        ("after half a year", 0.5),
        ("a year and a half later", 1.5),
        ("one and a half years later", 1.5),
        ("in 2 years and a half", 2.5),
        ("after .5 years", 0.5),
        ("follow-up after 0.5 yr", 0.5),
        ("after three years", 3.0),
        ("ten years later", 10.0),
        ("a year later", 1.0),
        ("4y later", 4.0),
    ],
)
def test_interval_units_and_numbers(text, years):
    got = _quiet(text)
    assert got.keys() == {"interval_years"}, text
    assert math.isclose(got["interval_years"], years, rel_tol=1e-12), (text, got)


@pytest.mark.parametrize(
    "text, hours",
    [
        ("Komatsuna plant, top view; growth over 48 hours", 48.0),
        ("after 2 days", 48.0),
        ("growth over 36 h", 36.0),
        ("+12hrs", 12.0),
        ("in 1.5 days", 36.0),
        ("one week later", 168.0),
        ("half a day later", 12.0),
    ],
)
def test_plant_hours_and_days(text, hours):
    assert _quiet(text, task="plant") == {"interval_hours": hours}


@pytest.mark.parametrize(
    "text, age, interval",
    [
        ("75-year-old woman", 75.0, None),
        ("75 years old, 2 years later", 75.0, 2.0),
        ("aged 75, follow-up after 2 years", 75.0, 2.0),
        ("age 75 years, in 3 years", 75.0, 3.0),
        ("75 yo, 3 years later", 75.0, 3.0),
        ("75-yr-old in 1 yr", 75.0, 1.0),
        ("a 68 y/o, after 2 yrs", 68.0, 2.0),
        ("80 years of age, 6 months later", 80.0, 0.5),
        ("2 years later, at the age of 70", 70.0, 2.0),
    ],
)
def test_age_is_not_taken_as_interval(text, age, interval):
    got = _quiet(text)
    assert got.get("age") == age, text
    assert got.get("interval_years") == interval, text
    # the plant task has no age: the age phrase is reported, not read as a (75-year) interval
    with pytest.warns(UserWarning, match="no age covariate"):
        plant = parse_instruction(text, task="plant")
    assert plant.get("interval_hours") == (None if interval is None else interval * 24 * 365.25)


def test_uncued_years_too_long_for_an_interval_are_not_taken():
    with pytest.warns(UserWarning, match="'75 years'"):
        got = parse_instruction("75 years, male, CN")
    assert got == {"sex": "M", "diagnosis": "CN"}
    assert _quiet("male, CN, 4 years") == {"sex": "M", "diagnosis": "CN", "interval_years": 4.0}


def test_single_letters_and_mci_are_not_read_as_sex():
    assert _quiet("MCI, 2 years later") == {"diagnosis": "MCI", "interval_years": 2.0}
    assert "sex" not in _quiet("MRI of an LMCI subject, age 70, 2 years F/U")
    assert _quiet("75 M, MCI")["sex"] == "M"
    assert _quiet("F, 70, MCI") == {"age": 70.0, "sex": "F", "diagnosis": "MCI"}
    assert _quiet("75F with MCI")["sex"] == "F"
    assert _quiet("female, MCI")["sex"] == "F"  # "male" inside "female" is not male
    assert _quiet("woman, MCI")["sex"] == "F"  # nor "man" inside "woman"
    assert _quiet("she has MCI") == {"sex": "F", "diagnosis": "MCI"}
    with pytest.warns(UserWarning, match="conflicting sexes"):
        assert "sex" not in parse_instruction("male or female, 70 yo")
    # a diagnosis outside the vocabulary is still consumed: its "M" does not become male
    with pytest.warns(UserWarning, match="'MCI'.*not one of diagnosis_labels"):
        assert parse_instruction("MCI", diagnosis_labels=("CN", "AD")) == {}


@pytest.mark.parametrize(
    "text, dx",
    [
        ("Alzheimer's disease", "AD"),
        ("Alzheimer’s", "AD"),
        ("alzheimers", "AD"),
        ("dementia", "AD"),
        ("AD", "AD"),
        ("mild cognitive impairment", "MCI"),
        ("MCI", "MCI"),
        ("cognitively normal", "CN"),
        ("healthy control", "CN"),
        ("healthy", "CN"),
        ("control", "CN"),
        ("normal", "CN"),
        ("CN", "CN"),
        ("NC", "CN"),
        ("HC", "CN"),
        ("cognitively normal, no dementia", "CN"),
        ("Alzheimer's disease (AD), dementia", "AD"),
    ],
)
def test_diagnosis_phrases(text, dx):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # "no dementia" is reported as negated
        assert parse_instruction(f"70-year-old, {text}, 2 years later")["diagnosis"] == dx


def test_diagnosis_not_stated_is_absent_and_conflicts_are_not_guessed():
    got = _quiet("75-year-old man, follow-up after 2 years")
    assert "diagnosis" not in got and got == {"age": 75.0, "sex": "M", "interval_years": 2.0}
    with pytest.warns(UserWarning, match=r"conflicting diagnoses.*MCI.*AD"):
        got = parse_instruction("75-year-old man, MCI converting to AD, 2 years later")
    assert "diagnosis" not in got and got["age"] == 75.0
    with pytest.warns(UserWarning, match="conflicting diagnoses.*CN.*AD"):
        assert "diagnosis" not in parse_instruction("healthy control or dementia, aged 70")


def test_diagnosis_vocabulary():
    assert _quiet("NC, aged 70", diagnosis_labels=("NC", "MCI", "AD"))["diagnosis"] == "NC"
    assert _quiet("cognitively normal, aged 70", diagnosis_labels=("NC", "MCI", "AD"))["diagnosis"] == "NC"
    assert _quiet("FTD, aged 70", diagnosis_labels=("CN", "FTD")) == {"age": 70.0, "diagnosis": "FTD"}


def test_warnings_name_the_text_and_the_fragment():
    with pytest.warns(UserWarning, match=r"'hello world'.*could not read any covariate.*looked for an age"):
        assert parse_instruction("hello world") == {}
    with pytest.warns(UserWarning, match=r"could not read any covariate.*interval"):
        assert parse_instruction("Komatsuna plant, top view", task="plant") == {}
    with pytest.warns(UserWarning, match=r"could not attribute '7'"):
        assert parse_instruction("75-year-old man, 7, after 2 years") == {"age": 75.0, "sex": "M",
                                                                          "interval_years": 2.0}
    with pytest.warns(UserWarning, match="range '2-3 years'"):
        assert "interval_years" not in parse_instruction("man, 2-3 years later")
    with pytest.warns(UserWarning, match="backward"):
        assert "interval_years" not in parse_instruction("man, 2 years ago")
    with pytest.warns(UserWarning, match="conflicting intervals"):
        assert "interval_years" not in parse_instruction("man, after 2 years or after 3 years")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert parse_instruction("hello world", warn=False) == {}
        assert ParseInstruction(warn=False)("man, 7") == {"sex": "M"}
    with pytest.raises(ValueError, match="task"):
        parse_instruction("x", task="mouse")
    with pytest.raises(TypeError, match="string"):
        parse_instruction(None)


def test_merge_covariates_explicit_wins():
    parsed = parse_instruction("75-year-old male, Alzheimer's disease; follow-up after 4 years")
    merged = merge_covariates(parsed, {"age": 80.0, "sex": None, "diagnosis": float("nan"), "subject": "s1"})
    assert merged == {"age": 80.0, "sex": "M", "diagnosis": "AD", "interval_years": 4.0, "subject": "s1"}
    assert merge_covariates(parsed, None) == parsed and merge_covariates(parsed, None) is not parsed


def test_parse_instruction_transforms():
    text = "A 75 yo man with Alzheimer's, in 48 months"
    assert ParseInstruction("brain")(text) == EXPECTED
    assert ParseInstruction("plant")("after 2 days") == {"interval_hours": 48.0}
    t = ParseInstructiond(keys="text")
    out = t({"text": text, "age": np.float64(80.0), "sex": None, "diagnosis": float("nan"), "image": "a.nii"})
    assert out == {"text": text, "age": 80.0, "sex": "M", "diagnosis": "AD", "interval_years": 4.0, "image": "a.nii"}
    over = ParseInstructiond(keys="text", overwrite=True)({"text": text, "age": 80.0})
    assert over["age"] == 75.0
    assert ParseInstructiond("caption", task="plant")({"caption": "growth over 36 hours"})["interval_hours"] == 36.0
    # several keys: a later text only fills what is still missing
    two = ParseInstructiond(["a", "b"])({"a": "75-year-old man", "b": "woman, 70 yo, 2 years later"})
    assert two["age"] == 75.0 and two["sex"] == "M" and two["interval_years"] == 2.0
    with pytest.raises(KeyError):
        t({"age": 70})
    assert ParseInstructiond(allow_missing_keys=True)({"age": 70}) == {"age": 70}
    assert ParseInstructiond(allow_missing_keys=True)({"text": None}) == {"text": None}
    with pytest.raises(ValueError, match="None"):
        t({"text": None})
    with pytest.raises(TypeError, match="string"):
        t({"text": 3})
