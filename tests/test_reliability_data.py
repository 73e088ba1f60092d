"""Bad input to the simulators, the OASIS converter and the datalists: refused clearly, never served stale.

The probes are one table (name, input, expected outcome): ``None`` means the input is fine, a regex is
the clear error expected (it names the option, or the file, line and column).
"""

import hashlib
import json
import re
import shutil
from pathlib import Path

import pytest

from monai_igg.data import simulate_brain_cohort, simulate_plant_growth
from monai_igg.data.__main__ import main as cli
from monai_igg.data.datalist import load_longitudinal_datalist, staged_folder, write_datalist
from monai_igg.data.oasis import oasis_datalist, read_sessions_csv

# tiny and fast: 16^2, one follow-up each, 2 Euler steps
KW = dict(
    spatial_dims=2,
    size=16,
    num_subjects=2,
    seed=3,
    num_followups=(1, 1),
    num_steps=2,
    method="euler",
    noise_std=0.0,
    fractions=(1.0, 0.0, 0.0),
)
PLANTS = dict(num_plants=1, size=48, num_days=1, steps_per_day=2, hours_per_step=8.0, seed=2)
HEADER = "OASISID,MR ID,days_to_visit,Age,M/F,dx1,T1w\n"
ROW1 = "S1,S1_MR_d0000,0,70,F,CN,a.nii.gz\n"
ROW2 = "S1,S1_MR_d0400,400,71.1,F,MCI,b.nii.gz\n"
TINY = ["--size", "16", "--num-subjects", "1", "--num-steps", "2", "--method", "euler", "--num-followups", "1", "1"]
TINY += ["--val-fraction", "0", "--test-fraction", "0"]


def _digest(root):
    return {
        p.relative_to(root).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(Path(root).rglob("*"))
        if p.is_file()
    }


def _leftovers(parent):
    return [p.name for p in Path(parent).iterdir() if ".partial-" in p.name or ".old-" in p.name]


# ------------------------------------------------------------------------------------------------
# the probe table
# ------------------------------------------------------------------------------------------------
CLI_PROBES = [
    ("noise-std-nan", ["simulate-brain", "--noise-std", "nan"], r"argument --noise-std: must be a finite number"),
    ("noise-std-inf", ["simulate-brain", "--noise-std", "inf"], r"argument --noise-std: must be a finite number"),
    ("noise-std-negative", ["simulate-brain", "--noise-std", "-1"], r"argument --noise-std: .*>= 0, got '-1'"),
    ("val-fraction-one", ["simulate-brain", "--val-fraction", "1"], r"argument --val-fraction: .*< 1"),
    ("val-fraction-negative", ["simulate-brain", "--val-fraction", "-0.1"], r"argument --val-fraction"),
    ("test-fraction-nan", ["simulate-brain", "--test-fraction", "nan"], r"argument --test-fraction"),
    (
        "fractions-sum-one",
        ["simulate-brain", "--val-fraction", "0.5", "--test-fraction", "0.5"],
        r"--val-fraction \+ --test-fraction must be < 1",
    ),
    ("size-too-small", ["simulate-brain", "--size", "2"], r"argument --size: must be an integer >= 8"),
    ("size-not-int", ["simulate-brain", "--size", "6.5"], r"argument --size"),
    ("num-subjects-zero", ["simulate-brain", "--num-subjects", "0"], r"argument --num-subjects"),
    ("seed-negative", ["simulate-brain", "--seed", "-3"], r"argument --seed: must be an integer >= 0"),
    ("num-steps-zero", ["simulate-brain", "--num-steps", "0"], r"argument --num-steps"),
    ("followups-reversed", ["simulate-brain", "--num-followups", "3", "1"], r"--num-followups MIN MAX needs"),
    ("plants-hours-zero", ["simulate-plants", "--hours-per-step", "0"], r"argument --hours-per-step: .*> 0"),
    (
        "plants-day-overflow",
        ["simulate-plants", "--steps-per-day", "7", "--hours-per-step", "4"],
        r"--steps-per-day \* --hours-per-step must be <= 24",
    ),
    ("plants-size-small", ["simulate-plants", "--size", "8"], r"argument --size: must be an integer >= 16"),
    (
        "komatsuna-hours-nan",
        ["komatsuna-datalist", "--root", "x", "--hours-per-day", "nan"],
        r"argument --hours-per-day: must be a finite number > 0",
    ),
    (
        "oasis-encoding-unknown",
        ["oasis-datalist", "--csv", "x.csv", "--root", "x", "--encoding", "utf-9"],
        r"--encoding: unknown text encoding 'utf-9'",
    ),
    (
        "oasis-labels-empty",
        ["oasis-datalist", "--csv", "x.csv", "--root", "x", "--diagnosis-labels", " , "],
        r"--diagnosis-labels must be distinct",
    ),
    ("simulate-fine", ["simulate-brain", *TINY], None),
    ("simulate-fine-noise-zero", ["simulate-brain", *TINY, "--noise-std", "0"], None),
]

CSV_PROBES = [
    ("single-column", b"subject\nS1\n", {}, r"'{csv}' lacks required columns \['session'"),
    ("empty-file", b"", {}, r"'{csv}' is empty"),
    (
        "latin1-bytes",
        (HEADER + ROW1 + "S1,S1_MR_d0400,400,71,F,CN,b\u00e9.nii.gz\n").encode("latin-1"),
        {},
        r"'{csv}' line 3, byte 29 of the line: byte 0xe9 is not valid utf-8",
    ),
    (
        "latin1-declared",
        (HEADER + ROW1 + "S1,S1_MR_d0400,400,71,F,CN,b\u00e9.nii.gz\n").encode("latin-1"),
        {"encoding": "latin-1"},
        None,
    ),
    (
        "duplicate-session",
        (HEADER + ROW1 + ROW2 + ROW1).encode(),
        {},
        r"'{csv}' line 4, column 'MR ID': session 'S1_MR_d0000' of subject 'S1' already appears on line 2",
    ),
    (
        "duplicate-column",
        (HEADER.strip() + ",Age\n" + ROW1.strip() + ",70\n").encode(),
        {},
        r"'{csv}' line 1: column name 'Age' appears twice \(columns 4 and 8\)",
    ),
    (
        "two-columns-one-role",
        (HEADER.strip() + ",subject\n" + ROW1.strip() + ",S1\n").encode(),
        {},
        r"'{csv}' line 1: columns 'OASISID' \(column 1\), 'subject' \(column 8\) all name the 'subject' column",
    ),
    (
        "two-columns-one-role-chosen",
        (HEADER.strip() + ",subject\n" + ROW1.strip() + ",S1\n").encode(),
        {"column_aliases": {"subject": ["OASISID"]}},
        None,
    ),
    (
        "nan-days",
        (HEADER + ROW1 + ROW2.replace(",400,", ",nan,")).encode(),
        {},
        r"'{csv}' line 3, column 'days_to_visit': must be a finite number, got 'nan'",
    ),
    (
        "inf-days",
        (HEADER + ROW1.replace(",0,", ",inf,")).encode(),
        {},
        r"'{csv}' line 2, column 'days_to_visit': must be a finite number, got 'inf'",
    ),
    (
        "nan-age",
        (HEADER + ROW1 + ROW2.replace("71.1", "NaN")).encode(),
        {},
        r"'{csv}' line 3, column 'Age': must be a finite number, got 'NaN'",
    ),
    (
        "negative-age",
        (HEADER + ROW1.replace(",70,", ",-70,")).encode(),
        {},
        r"'{csv}' line 2, column 'Age': must be >= 0",
    ),
    (
        "extra-field",
        (HEADER + ROW1 + ROW2.strip() + ",oops\n").encode(),
        {},
        r"'{csv}' line 3: 8 fields, but the header has 7 columns",
    ),
    ("empty-value", (HEADER + ROW1.replace(",F,", ",,")).encode(), {}, r"'{csv}' line 2, column 'M/F': empty value"),
    (
        "unknown-sex",
        (HEADER + ROW1.replace(",F,", ",2,")).encode(),
        {},
        r"'{csv}' line 2, column 'M/F': unknown sex '2'",
    ),
    ("semicolons-bom", ("\ufeff" + (HEADER + ROW1 + ROW2).replace(",", ";")).encode(), {}, None),
    (
        "tabs-quoted-blank-line",
        (HEADER + ROW1 + "\n" + ROW2)
        .replace(",", "\t")
        .replace("b.nii", '"b.nii')
        .replace(".gz\n", '.gz"\n', 1)
        .encode(),
        {},
        None,
    ),
]

SIM_PROBES = [
    ("sim-noise-nan", {"noise_std": float("nan")}, r"`noise_std` must be a finite number >= 0, got nan"),
    ("sim-noise-negative", {"noise_std": -1.0}, r"`noise_std` must be a finite number >= 0, got -1.0"),
    ("sim-fractions-late", {"fractions": (0.5, 0.5, 0.5)}, r"`fractions`: validation and test"),
    ("sim-fractions-no-training", {"fractions": (0.0, 0.5, 0.5)}, r"`fractions`: validation and test"),
    ("sim-fractions-nan", {"fractions": (float("nan"), 0.0, 0.0)}, r"`fractions` must be 3 finite numbers"),
    ("sim-seed-negative", {"seed": -1}, r"`seed` must be an integer >= 0"),
    ("sim-seed-float", {"seed": 1.5}, r"`seed` must be an integer"),
    ("sim-size-small", {"size": 4}, r"`size` must be an int or 2 ints >= 8"),
    ("sim-subjects-zero", {"num_subjects": 0}, r"`num_subjects` must be an integer >= 1"),
    ("sim-interval-inf", {"interval_range": (0.5, float("inf"))}, r"`interval_range\[1\]` must be a finite"),
    (
        "sim-rate-nan",
        {"ventricle_rate_mm": {"CN": 0.4, "MCI": float("nan"), "AD": 1.0}},
        r"`ventricle_rate_mm\['MCI'\]` must be a finite number",
    ),
    ("sim-gain-negative", {"gain_std": -0.1}, r"`gain_std` must be a finite number >= 0"),
    ("sim-alpha-zero", {"alpha": 0.0}, r"`alpha` must be a finite number > 0"),
    ("sim-method", {"method": "rk5"}, r"`method` must be one of"),
    ("sim-fine", {}, None),
]

PROBES = (
    [pytest.param("cli", argv, want, id=name) for name, argv, want in CLI_PROBES]
    + [pytest.param("csv", (data, kw), want, id=name) for name, data, kw, want in CSV_PROBES]
    + [pytest.param("sim", kw, want, id=name) for name, kw, want in SIM_PROBES]
)


def test_probe_table_counts():
    outcomes = [p.values[2] is None for p in PROBES]
    assert len({p.id for p in PROBES}) == len(PROBES)
    assert outcomes.count(True) == 7 and outcomes.count(False) == 46  # fine / clear error


@pytest.mark.parametrize("kind,given,expected", PROBES)
def test_bad_input_probe(kind, given, expected, tmp_path, capsys):
    out = tmp_path / "out"
    if kind == "cli":
        rc = cli([given[0], "--out", str(out), *given[1:]])
        err = capsys.readouterr().err
        if expected is None:
            assert rc == 0, err
            assert load_longitudinal_datalist(out / "datalist.json")
            return
        assert rc == 2 and re.search(expected, err), err
        assert "Traceback" not in err and not out.exists()  # refused before any work
    elif kind == "csv":
        data, kw = given
        csv = tmp_path / "sessions.csv"
        csv.write_bytes(data)
        if expected is None:
            rows = read_sessions_csv(csv, **kw)
            assert rows and all(r["sex"] in ("M", "F") for r in rows)
            return
        with pytest.raises(ValueError, match=expected.replace("{csv}", re.escape(str(csv)))):
            read_sessions_csv(csv, **kw)
    else:
        if expected is None:
            doc = json.loads(simulate_brain_cohort(out, **{**KW, **given}).read_text())
            assert doc["numTraining"] == 2
            return
        with pytest.raises(ValueError, match=expected):
            simulate_brain_cohort(out, **{**KW, **given})
        assert not out.exists() and not _leftovers(tmp_path)  # checked before anything was written


def test_cli_bad_table_is_one_line_naming_file_line_and_column(tmp_path, capsys):
    csv = tmp_path / "s.csv"
    csv.write_text(HEADER + ROW1 + ROW2.replace("71.1", "inf"))
    rc = cli(["oasis-datalist", "--csv", str(csv), "--root", str(tmp_path), "--out", str(tmp_path / "o.json")])
    err = capsys.readouterr().err
    assert rc == 2 and err.count("\n") == 1 and err.startswith("error: ")
    assert f"'{csv}' line 3, column 'Age'" in err and not (tmp_path / "o.json").exists()
    # the converter refuses its split before reading the table
    with pytest.raises(ValueError, match="`fractions`"):
        oasis_datalist(tmp_path / "missing.csv", tmp_path, tmp_path / "o.json", fractions=(0.0, 0.5, 0.5))


def test_datalists_hold_only_finite_numbers_and_unique_keys(tmp_path):
    entry = {
        "source": "a",
        "target": "b",
        "subject": "s1",
        "age": float("nan"),
        "sex": "F",
        "diagnosis": "CN",
        "interval_years": 1.0,
    }
    with pytest.raises(ValueError, match=r"value \['training'\]\[0\]\['age'\] is not finite"):
        write_datalist(tmp_path / "d.json", [entry])
    assert not (tmp_path / "d.json").exists()
    with pytest.raises(ValueError, match="is a folder"):
        write_datalist(tmp_path, [{**entry, "age": 70.0}])
    (tmp_path / "dup.json").write_text('{"training": [{"source": "a", "source": "b"}]}')
    with pytest.raises(ValueError, match=r"dup\.json': key 'source' appears twice"):
        load_longitudinal_datalist(tmp_path / "dup.json", check_files=False)


# ------------------------------------------------------------------------------------------------
# cache and atomic writes
# ------------------------------------------------------------------------------------------------
def test_same_parameters_give_identical_cohorts_and_the_cache_is_reused(tmp_path):
    a = simulate_brain_cohort(tmp_path / "a", **KW)
    b = simulate_brain_cohort(tmp_path / "b", **KW)
    ref = _digest(a.parent)
    assert len(ref) >= 10 and _digest(b.parent) == ref
    stamp = {p: p.stat().st_mtime_ns for p in a.parent.rglob("*")}
    simulate_brain_cohort(tmp_path / "a", **KW)
    assert {p: p.stat().st_mtime_ns for p in a.parent.rglob("*")} == stamp  # served from the cache
    assert not _leftovers(tmp_path)
    # staged and installed, yet with the permissions of an ordinary folder and file (not private temp ones)
    (tmp_path / "plain").mkdir()
    (tmp_path / "plain.txt").write_text("x")
    assert a.parent.stat().st_mode == (tmp_path / "plain").stat().st_mode
    assert a.stat().st_mode == (tmp_path / "plain.txt").stat().st_mode


def test_a_reused_folder_never_serves_the_old_cohort(tmp_path):
    out = tmp_path / "c"
    ref = _digest(simulate_brain_cohort(out, **KW).parent)
    # another parameter: regenerated, not the old datalist
    doc = json.loads(simulate_brain_cohort(out, **{**KW, "noise_std": 0.05}).read_text())
    assert doc["params"]["noise_std"] == 0.05 and _digest(out) != ref
    # the first parameters again: regenerated bit for bit
    assert _digest(simulate_brain_cohort(out, **KW).parent) == ref
    # files of another run under a matching datalist (what a failed non-atomic run left): regenerated
    shutil.copy(out / "sub-000" / "ses-1_detjac.nii.gz", out / "sub-000" / "ses-0.nii.gz")
    assert _digest(simulate_brain_cohort(out, **KW).parent) == ref
    # a datalist without a manifest (an older version's folder) is not trusted either
    doc = json.loads((out / "datalist.json").read_text())
    del doc["file_sizes"]
    (out / "datalist.json").write_text(json.dumps(doc))
    assert _digest(simulate_brain_cohort(out, **KW).parent) == ref


def test_a_failed_run_leaves_the_folder_as_it_was(tmp_path):
    out = tmp_path / "c"
    ref = _digest(simulate_brain_cohort(out, **KW).parent)
    with pytest.raises(ValueError, match="folds"):  # fails after some subjects were written (staged)
        simulate_brain_cohort(out, **KW, interval_range=(1.5, 1.5), ventricle_rate_mm={"CN": 60, "MCI": 60, "AD": 60})
    assert _digest(out) == ref and not _leftovers(tmp_path)
    # foreign files are never replaced
    (out / "notes.txt").write_text("mine")
    with pytest.raises(ValueError, match=r"holds entries this generator did not write \(\['notes.txt'\]"):
        simulate_brain_cohort(out, **{**KW, "seed": 4})
    assert (out / "notes.txt").read_text() == "mine"
    with pytest.raises(ValueError, match="exists and is not a folder"):
        simulate_brain_cohort(out / "notes.txt", **KW)


def test_staged_folder_keeps_a_concurrent_install_and_cleans_up(tmp_path):
    target = tmp_path / "t"
    done = lambda: (target / "ok").is_file()  # noqa: E731
    with staged_folder(target, lambda n: True, reuse=done) as stage:
        (stage / "ok").write_text("first")
    assert (target / "ok").read_text() == "first"
    # a second process that finishes later keeps what the first installed (readers may hold its files)
    with staged_folder(target, lambda n: True, reuse=done) as stage:
        (stage / "ok").write_text("second")
    assert (target / "ok").read_text() == "first" and not _leftovers(tmp_path)
    # without a valid install the new content replaces the old one, and a failure leaves no trace
    (target / "ok").unlink()
    with staged_folder(target, lambda n: True, reuse=done) as stage:
        (stage / "ok").write_text("third")
    assert (target / "ok").read_text() == "third"
    with pytest.raises(RuntimeError), staged_folder(target, lambda n: True, reuse=lambda: False) as stage:
        (stage / "ok").write_text("broken")
        raise RuntimeError("interrupted")
    assert (target / "ok").read_text() == "third" and not _leftovers(tmp_path)


def test_plants_regenerate_on_other_parameters_and_check_arguments_first(tmp_path):
    out = tmp_path / "p"
    ref = _digest(out) if simulate_plant_growth(out, **PLANTS) else None
    gt = simulate_plant_growth(out, **{**PLANTS, "seed": 3})
    assert gt["params"]["seed"] == 3 and _digest(out) != ref
    assert _digest(Path(simulate_plant_growth(out, **PLANTS)["datalist"]).parent) == ref
    for bad, match in (
        ({"hours_per_step": float("nan")}, "`hours_per_step` must be a finite number > 0"),
        ({"fractions": (0.5, 0.5, 0.5)}, "`fractions`"),
        ({"seed": -1}, "`seed` must be an integer >= 0"),
    ):
        with pytest.raises(ValueError, match=re.escape(match)):
            simulate_plant_growth(tmp_path / "q", **{**PLANTS, **bad})
    assert not (tmp_path / "q").exists()
