"""Datalist writer / validating reader, subject split, and the OASIS sessions converter."""

import json
import math
from pathlib import Path

import numpy as np
import pytest
from monai.data import load_decathlon_datalist

from monai_igg.data import (
    load_longitudinal_datalist,
    normalise_diagnosis,
    oasis_datalist,
    read_sessions_csv,
    split_subjects,
    validate_entry,
    write_datalist,
)
from monai_igg.data.__main__ import main as cli


def _touch(path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(b"x")
    return path


def _entry(tmp_path, subject, i=0, **kw):
    e = {
        "source": str(_touch(tmp_path / subject / f"a{i}.nii.gz")),
        "target": str(_touch(tmp_path / subject / f"b{i}.nii.gz")),
        "subject": subject,
        "age": 70.0,
        "sex": "F",
        "diagnosis": "CN",
        "interval_years": 1.5,
    }
    e.update(kw)
    return e


def test_roundtrip_relative_paths_and_monai_compatibility(tmp_path):
    entries = [_entry(tmp_path, "s1"), _entry(tmp_path, "s2", sex="male", diagnosis="mci")]
    path = write_datalist(tmp_path / "datalist.json", entries, metadata={"task": "brain"})
    doc = json.loads(path.read_text())
    assert doc["training"][0]["source"] == "s1/a0.nii.gz"  # portable: relative to the datalist
    assert "validation" not in doc and "test" not in doc  # empty lists are left out
    out = load_longitudinal_datalist(path)
    assert [e["entry_index"] for e in out] == [0, 1]
    assert out[1]["sex"] == "M" and out[1]["diagnosis"] == "MCI"
    assert out[0]["source"] == str(tmp_path / "s1" / "a0.nii.gz")
    monai_items = load_decathlon_datalist(path, is_segmentation=False, data_list_key="training")
    assert monai_items[1]["target"] == str(tmp_path / "s2" / "b0.nii.gz")
    assert monai_items[1]["age"] == 70.0


def test_missing_key_names_entry_and_keys(tmp_path):
    e = _entry(tmp_path, "s7")
    del e["age"], e["interval_years"]
    path = write_datalist(tmp_path / "d.json", [_entry(tmp_path, "s1"), e])
    with pytest.raises(ValueError, match=r"entry 1 \(subject 's7'\).*\['age', 'interval_years'\]"):
        load_longitudinal_datalist(path)


def test_missing_file_names_file_and_entry(tmp_path):
    e = _entry(tmp_path, "s3")
    Path(e["target"]).unlink()
    path = write_datalist(tmp_path / "d.json", [e])
    with pytest.raises(FileNotFoundError, match=r"entry 0 \(subject 's3', key 'target'\).*b0\.nii\.gz"):
        load_longitudinal_datalist(path)
    assert load_longitudinal_datalist(path, check_files=False)[0]["subject"] == "s3"


def test_unknown_diagnosis_lists_allowed_labels_and_vocabulary_is_configurable(tmp_path):
    path = write_datalist(tmp_path / "d.json", [_entry(tmp_path, "s1", diagnosis="PD")])
    with pytest.raises(ValueError, match=r"unknown diagnosis 'PD'.*\['CN', 'MCI', 'AD'\]"):
        load_longitudinal_datalist(path)
    out = load_longitudinal_datalist(path, diagnosis_labels=("HC", "PD"))
    assert out[0]["diagnosis"] == "PD"
    # the datalist's own vocabulary is used when none is passed
    path2 = write_datalist(
        tmp_path / "d2.json", [_entry(tmp_path, "s1", diagnosis="PD")], metadata={"diagnosis_labels": ["HC", "PD"]}
    )
    assert load_longitudinal_datalist(path2)[0]["diagnosis"] == "PD"
    assert normalise_diagnosis("AD Dementia") == "AD"
    with pytest.raises(ValueError, match="allowed labels"):
        normalise_diagnosis("AD Dementia", labels=("HC", "PD"))


def test_bad_values_are_reported(tmp_path):
    with pytest.raises(ValueError, match="unknown sex"):
        validate_entry(_entry(tmp_path, "s1", sex="2"), 0, check_files=False)
    with pytest.raises(ValueError, match="'interval_years' must be >= 0"):
        validate_entry(_entry(tmp_path, "s1", interval_years=-1), 0, check_files=False)
    with pytest.raises(ValueError, match="'age' must be a number"):
        validate_entry(_entry(tmp_path, "s1", age="old"), 0, check_files=False)
    with pytest.raises(ValueError, match=r"has no 'test' list; lists present: \['training'\]"):
        load_longitudinal_datalist(write_datalist(tmp_path / "d.json", [_entry(tmp_path, "s1")]), "test")


def test_subject_split_is_deterministic_and_leak_free():
    entries = [
        {"subject": f"s{i:02d}", "k": j, "diagnosis": "CN" if i % 2 else "AD"} for i in range(30) for j in range(3)
    ]
    a = split_subjects(entries, (0.6, 0.2, 0.2), seed=3)
    b = split_subjects(entries, (0.6, 0.2, 0.2), seed=3)
    c = split_subjects(entries, (0.6, 0.2, 0.2), seed=4)
    assert a == b and a != c
    subjects = {k: {e["subject"] for e in v} for k, v in a.items()}
    assert not subjects["training"] & subjects["validation"]
    assert not subjects["training"] & subjects["test"]
    assert not subjects["validation"] & subjects["test"]
    assert [len(subjects[k]) for k in ("training", "validation", "test")] == [18, 6, 6]
    assert sum(len(v) for v in a.values()) == len(entries)
    strat = split_subjects(entries, (0.6, 0.2, 0.2), seed=0, stratify_key="diagnosis")
    for split in ("validation", "test"):
        dx = [e["diagnosis"] for e in strat[split] if e["k"] == 0]
        assert dx.count("AD") == dx.count("CN") == 3
    with pytest.raises(ValueError, match="fractions"):
        split_subjects(entries, (0.5, 0.2, 0.2))


# ---------------------------------------------------------------- OASIS sessions -> datalist

OASIS_HEADER = "OASISID,MR ID,days_to_visit,Age,M/F,dx1,T1w\n"


def _oasis_table(tmp_path, rows, header=OASIS_HEADER):
    for r in rows:
        _touch(tmp_path / "imgs" / r[-1])
    csv = tmp_path / "sessions.csv"
    csv.write_text(header + "".join(",".join(str(x) for x in r) + "\n" for r in rows))
    return csv


def test_oasis_pairs_baseline_with_each_followup(tmp_path):
    rows = [  # deliberately unordered; OAS3 starts late (day 30) and has a second scan on its baseline day
        ("OAS1", "OAS1_MR_d1100", 1100, 74.1, "F", "AD Dementia", "s1c.nii.gz"),
        ("OAS1", "OAS1_MR_d0000", 0, 71.1, "F", "Cognitively normal", "s1a.nii.gz"),
        ("OAS2", "OAS2_MR_d0000", 0, 80.0, "M", "CN", "s2a.nii.gz"),
        ("OAS1", "OAS1_MR_d0400", 400, 72.2, "F", "MCI", "s1b.nii.gz"),
        ("OAS3", "OAS3_MR_d0760", 760, 68.0, "M", "AD", "s3b.nii.gz"),
        ("OAS3", "OAS3_MR_d0030", 30, 66.0, "M", "MCI", "s3a.nii.gz"),
        ("OAS3", "OAS3_MR_d0030b", 30, 66.0, "M", "MCI", "s3a2.nii.gz"),
    ]
    csv = _oasis_table(tmp_path, rows)
    out = tmp_path / "datalist.json"
    assert (
        cli(
            [
                "oasis-datalist",
                "--csv",
                str(csv),
                "--root",
                str(tmp_path / "imgs"),
                "--out",
                str(out),
                "--val-fraction",
                "0",
                "--test-fraction",
                "0",
            ]
        )
        == 0
    )
    entries = load_longitudinal_datalist(out)
    got = {(e["subject"], Path(e["source"]).name, Path(e["target"]).name): e for e in entries}
    assert set(got) == {
        ("OAS1", "s1a.nii.gz", "s1b.nii.gz"),
        ("OAS1", "s1a.nii.gz", "s1c.nii.gz"),
        ("OAS3", "s3a.nii.gz", "s3b.nii.gz"),
    }
    e = got[("OAS1", "s1a.nii.gz", "s1c.nii.gz")]
    assert math.isclose(e["interval_years"], 1100 / 365.25)
    assert e["age"] == 71.1 and e["sex"] == "F" and e["diagnosis"] == "CN" and e["target_diagnosis"] == "AD"
    assert math.isclose(got[("OAS1", "s1a.nii.gz", "s1b.nii.gz")]["interval_years"], 400 / 365.25)
    e3 = got[("OAS3", "s3a.nii.gz", "s3b.nii.gz")]
    assert math.isclose(e3["interval_years"], 730 / 365.25) and e3["session_source"] == "OAS3_MR_d0030"


def test_oasis_default_split_keeps_subjects_together(tmp_path):
    rows = [
        (f"S{i}", f"S{i}_MR_d{d:04d}", d, 70, "M", "CN", f"S{i}_{d}.nii.gz") for i in range(20) for d in (0, 365, 730)
    ]
    csv = _oasis_table(tmp_path, rows)
    splits = oasis_datalist(csv, tmp_path / "imgs", tmp_path / "dl.json", seed=1)
    sets = [{e["subject"] for e in splits[k]} for k in ("training", "validation", "test")]
    assert sum(len(s) for s in sets) == 20 and len(set.union(*sets)) == 20
    assert all(len(splits[k]) == 2 * len(s) for k, s in zip(("training", "validation", "test"), sets))


def test_oasis_missing_columns_are_listed(tmp_path):
    csv = tmp_path / "bad.csv"
    csv.write_text("Subject,label,days,path\nS1,S1_a,0,a.nii.gz\n")
    with pytest.raises(ValueError, match=r"lacks required columns \['age', 'sex', 'diagnosis'\]"):
        read_sessions_csv(csv)
    assert cli(["oasis-datalist", "--csv", str(csv), "--root", str(tmp_path), "--out", str(tmp_path / "x.json")]) == 2


def test_oasis_days_from_session_label_and_age_at_entry(tmp_path):
    csv = tmp_path / "s.csv"
    csv.write_text(
        "subject_id\tlabel\tageAtEntry\tgender\tdiagnosis\timage\n"
        "OAS30001\tOAS30001_MR_d0000\t65.0\tfemale\tCN\ta.nii.gz\n"
        "OAS30001\tOAS30001_MR_d0731\t65.0\tfemale\tCN\tb.nii.gz\n"
    )
    rows = read_sessions_csv(csv)
    assert [r["days"] for r in rows] == [0.0, 731.0]
    assert np.isclose(rows[1]["age"], 65.0 + 731 / 365.25)
    splits = oasis_datalist(csv, tmp_path, tmp_path / "o.json", fractions=(1, 0, 0), check_files=False)
    assert np.isclose(splits["training"][0]["interval_years"], 731 / 365.25)


def test_oasis_missing_image_and_unknown_diagnosis(tmp_path):
    rows = [("S1", "S1_MR_d0000", 0, 70, "F", "CN", "a.nii.gz"), ("S1", "S1_MR_d0100", 100, 70, "F", "CN", "b.nii.gz")]
    csv = _oasis_table(tmp_path, rows)
    (tmp_path / "imgs" / "b.nii.gz").unlink()
    with pytest.raises(FileNotFoundError, match=r"line 3 \(subject 'S1', session 'S1_MR_d0100'\).*b\.nii\.gz"):
        oasis_datalist(csv, tmp_path / "imgs", tmp_path / "o.json")
    csv.write_text(OASIS_HEADER + "S1,S1_MR_d0000,0,70,F,FTD,a.nii.gz\n")
    msg = r"line 2, column 'dx1': unknown diagnosis 'FTD'; allowed labels are \['CN', 'MCI', 'AD'\]"
    with pytest.raises(ValueError, match=msg):
        read_sessions_csv(csv)


def test_relative_output_folders_are_not_applied_twice(tmp_path, monkeypatch):
    """Paths given relative to the working directory are stored relative to the datalist's folder."""
    from monai_igg.data import simulate_brain_cohort

    monkeypatch.chdir(tmp_path)
    datalist = simulate_brain_cohort(Path("outputs") / "run" / "data", size=16, num_subjects=2, seed=1)
    assert not datalist.is_absolute()
    doc = json.loads(datalist.read_text())
    for e in doc["training"]:
        for key in ("source", "target", "v0", "progression"):
            assert e[key].startswith("sub-"), (key, e[key])  # relative to the datalist, no doubled prefix
    # from another working directory, by absolute or relative path
    other = tmp_path / "elsewhere"
    other.mkdir()
    monkeypatch.chdir(other)
    for path in (tmp_path / datalist, Path("..") / datalist):
        entries = load_longitudinal_datalist(path)
        assert all(Path(e["source"]).is_file() for e in entries)
    # the folder moved as a whole still loads
    moved = tmp_path / "moved"
    (tmp_path / "outputs" / "run" / "data").rename(moved)
    assert all(Path(e["target"]).is_file() for e in load_longitudinal_datalist(moved / "datalist.json"))


def test_paths_outside_the_datalist_folder_stay_absolute(tmp_path, monkeypatch):
    img = _touch(tmp_path / "images" / "a.nii.gz")
    monkeypatch.chdir(tmp_path / "images")
    e = {**_entry(tmp_path, "s1"), "source": "a.nii.gz"}  # relative to the working directory
    path = write_datalist(tmp_path / "lists" / "d.json", [e])
    stored = json.loads(path.read_text())["training"][0]["source"]
    assert Path(stored).is_absolute() and Path(stored) == img
    assert load_longitudinal_datalist(path)[0]["source"] == str(img)
