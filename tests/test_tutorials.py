"""The tutorials: every notebook is collected by nbmake, is committed executed (with its figures), reads its
parameters from the environment, and starts with what it teaches and ends with where to go next.

The notebooks themselves are executed by nbmake (``--nbmake`` in the pytest options, ``tutorials`` in testpaths).
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
import tempfile
from pathlib import Path

import nbformat
import pytest

TUTORIALS = Path(__file__).resolve().parents[1] / "tutorials"
EXPECTED = [
    "01_geodesics_and_registration.ipynb",
    "02_train_igg_python_api.ipynb",
    "03_sampling_instructions_detjac_confidence.ipynb",
    "04_3d_brain_volumes.ipynb",
    "05_your_own_longitudinal_mri.ipynb",
    "06_your_own_t1_native_futures.ipynb",
]
NOTEBOOKS = sorted(p.name for p in TUTORIALS.glob("*.ipynb"))
MAX_BYTES = 600_000  # committed notebooks stay light enough to read on a code host


def _read(name: str) -> nbformat.NotebookNode:
    nb = nbformat.read(TUTORIALS / name, as_version=4)
    nbformat.validate(nb)
    return nb


def test_the_tutorials_are_there_and_listed_in_the_readme():
    assert NOTEBOOKS == EXPECTED
    readme = (TUTORIALS / "README.md").read_text()
    for name in EXPECTED:
        assert name in readme, name


def test_nbmake_collects_every_notebook():
    out = subprocess.run(
        [sys.executable, "-m", "pytest", "--collect-only", "-q", "-p", "no:cacheprovider", str(TUTORIALS)],
        capture_output=True, text=True, cwd=TUTORIALS.parent, timeout=300,
    )
    assert out.returncode == 0, out.stdout + out.stderr
    collected = {Path(line.split("::")[0]).name for line in out.stdout.splitlines() if ".ipynb" in line}
    assert collected == set(EXPECTED), out.stdout


@pytest.mark.parametrize("name", EXPECTED)
def test_notebook_is_committed_executed_with_figures(name):
    nb = _read(name)
    code = [c for c in nb.cells if c.cell_type == "code"]
    assert code and all(c.execution_count is not None for c in code), "committed without running every cell"
    counts = [c.execution_count for c in code]
    assert counts == list(range(1, len(code) + 1)), f"not one top-to-bottom run: {counts}"
    outputs = [o for c in code for o in c.outputs]
    assert not [o for o in outputs if o.output_type == "error"], "committed with an error output"
    assert any("image/png" in o.get("data", {}) for o in outputs), "no figure in the outputs"
    assert (TUTORIALS / name).stat().st_size <= MAX_BYTES


@pytest.mark.parametrize("name", EXPECTED)
def test_notebook_structure(name):
    nb = _read(name)
    first, last = nb.cells[0], nb.cells[-1]
    assert first.cell_type == "markdown" and "What you learn" in first.source and "What you need" in first.source
    assert last.cell_type == "markdown" and "Where to go next" in last.source
    params = [c for c in nb.cells if c.cell_type == "code"][0]
    assert "parameters" in params.metadata.get("tags", [])
    assert 'os.environ.get("IGG_TUTORIAL_QUICK")' in params.source
    # only the public API: names imported from monai_igg's subpackages, never from private modules
    sources = "\n".join(c.source for c in nb.cells if c.cell_type == "code")
    assert not re.search(r"monai_igg(\.\w+)*\._\w+", sources)
    # the outputs were executed in a checkout and a temporary folder: neither location may leak into the committed file
    text = nbformat.writes(nb)
    for place in (TUTORIALS.parent, Path(tempfile.gettempdir()), Path.home()):
        assert f"{place.resolve()}{os.sep}" not in text, f"{name} names the folder {place}"


# ---- public API that the tutorials showed was missing ------------------------------------------------------------
def test_load_datalist_splits_reads_the_splits_the_writer_leaves_out(tmp_path):
    from monai_igg.data import load_datalist_splits, write_datalist

    for name in ("a0.nii.gz", "a1.nii.gz", "b0.nii.gz", "b1.nii.gz"):
        (tmp_path / name).write_bytes(b"")
    entry = dict(age=70.0, sex="F", diagnosis="CN", interval_years=1.0)
    train = [{"source": str(tmp_path / "a0.nii.gz"), "target": str(tmp_path / "a1.nii.gz"), "subject": "a", **entry}]
    test = [{"source": str(tmp_path / "b0.nii.gz"), "target": str(tmp_path / "b1.nii.gz"), "subject": "b", **entry}]
    path = write_datalist(tmp_path / "datalist.json", train, [], test)
    splits = load_datalist_splits(path)
    assert list(splits) == ["training", "validation", "test"]
    assert [e["subject"] for e in splits["training"]] == ["a"] and splits["validation"] == []
    assert [e["subject"] for e in splits["test"]] == ["b"]
    assert splits["test"][0]["source"] == str((tmp_path / "b0.nii.gz").resolve())
    assert list(load_datalist_splits(path, splits=("test",))) == ["test"]
    with pytest.raises(FileNotFoundError, match="missing.json"):
        load_datalist_splits(tmp_path / "missing.json")
    (tmp_path / "other.json").write_text('{"task": "brain", "folds": []}')
    with pytest.raises(ValueError, match="no 'training' list"):
        load_datalist_splits(tmp_path / "other.json")
