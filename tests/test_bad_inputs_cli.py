"""`python -m monai_igg register` on confusing inputs, table-driven, in process.

Each row: the program name (``sys.argv[0]``), the arguments, the expected exit status, a pattern the output must
match and one it must not. Errors are one line on stderr, with exit status 2 and no traceback.
"""

from __future__ import annotations

import json
import re
import sys

import nibabel as nib
import numpy as np
import pytest

from monai_igg.__main__ import main
from monai_igg.data.__main__ import main as data_main

CONSOLE = "/opt/venv/bin/monai-igg"  # the console script
MODULE = "/src/monai_igg/__main__.py"  # python -m monai_igg
FAST = ["--max-iter", "3", "--num-steps", "3", "--quiet"]


def _smooth(shape, seed):
    from scipy import ndimage as ndi

    x = ndi.gaussian_filter(np.random.default_rng(seed).random(shape), 2, mode="wrap")
    return (100 * (x - x.min()) / (x.max() - x.min())).astype(np.float32)


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    """The inputs of the table, by name."""
    d = tmp_path_factory.mktemp("inputs")
    vol, slc = _smooth((16, 16, 16), 0), _smooth((16, 16), 1)
    shifted_vol, shifted_slc = np.roll(vol, 1, 0), np.roll(slc, 1, 1)
    images = {
        "vol_1mm": (vol, np.eye(4)),
        "vol_shifted_1mm": (shifted_vol, np.eye(4)),
        "vol_3mm": (shifted_vol, np.diag([3.0, 3.0, 3.0, 1.0])),
        "vol_channel_first": (vol[None], np.eye(4)),
        "vol_shifted_channel_first": (shifted_vol[None], np.eye(4)),
        "two_volumes": (np.stack([vol, shifted_vol]), np.eye(4)),
        "slice_1mm": (slc, np.eye(4)),
        "slice_half_mm": (shifted_slc, np.diag([0.5, 0.5, 1.0, 1.0])),
        "slice_moved": (shifted_slc, np.array([[1.0, 0, 0, 40], [0, 1, 0, -3], [0, 0, 1, 7], [0, 0, 0, 1]])),
        "slice_1mm_thick_5mm": (shifted_slc, np.diag([1.0, 1.0, 5.0, 1.0])),
    }
    out = {}
    for name, (data, affine) in images.items():
        out[name] = str(d / f"{name}.nii.gz")
        nib.save(nib.Nifti1Image(data, affine), out[name])
    return out


def _register(src, tgt, *extra):
    return lambda f, out: ["register", f[src], f[tgt], "--out", str(out), *extra]


# (id, argv[0], argv from (files, out dir), exit status, pattern of the output, pattern it must not contain)
CASES = [
    ("register_help_is_plain_text", CONSOLE, lambda f, out: ["register", "--help"], 0,
     r"usage: monai-igg register .*Exit status", r"``|:func:|:data:|:class:|:mod:"),
    ("register_help_prog_console_script", CONSOLE, lambda f, out: ["register", "--help"], 0,
     r"^usage: monai-igg register .*\n  monai-igg register SOURCE\.nii\.gz TARGET\.nii\.gz --out DIR",
     r"python -m monai_igg"),
    ("register_help_prog_python_m", MODULE, lambda f, out: ["register", "--help"], 0,
     r"^usage: python -m monai_igg register .*\n  python -m monai_igg register --demo --out DIR",
     r"monai-igg register"),
    ("top_help_prog_console_script", CONSOLE, lambda f, out: ["--help"], 0, r"^usage: monai-igg ", r"python -m"),
    ("generate_help_prog_console_script", CONSOLE, lambda f, out: ["generate", "--help"], 0,
     r"^usage: monai-igg generate ", r"``|:func:"),
    ("channel_first_volume_is_3d", MODULE, _register("vol_channel_first", "vol_shifted_channel_first", *FAST), 0,
     r"warning: source image .*vol_channel_first\.nii\.gz is stored as \(1, 16, 16, 16\): read as the 3D volume "
     r"\(16, 16, 16\)", r"Traceback|error:"),
    ("channel_first_source_3d_target", MODULE, _register("vol_channel_first", "vol_shifted_1mm", *FAST), 0,
     r"registered .*vol_channel_first", r"Traceback|error:"),
    ("several_volumes_refused", MODULE, _register("two_volumes", "vol_1mm", *FAST), 2,
     r"^error: source image .*two_volumes\.nii\.gz must be 2D or 3D, got shape \(2, 16, 16, 16\)", r"Traceback"),
    ("spacing_1mm_vs_3mm_refused", MODULE, _register("vol_1mm", "vol_3mm", *FAST), 2,
     r"^error: source .*vol_1mm\.nii\.gz has voxel spacing \(1, 1, 1\) mm but target .*vol_3mm\.nii\.gz has "
     r"\(3, 3, 3\) mm: .*resample", r"Traceback"),
    ("spacing_3mm_vs_1mm_refused", MODULE, _register("vol_3mm", "vol_1mm", *FAST), 2,
     r"^error: source .*vol_3mm\.nii\.gz has voxel spacing \(3, 3, 3\) mm but target .*vol_1mm\.nii\.gz", r"Traceback"),
    ("spacing_2d_refused", MODULE, _register("slice_1mm", "slice_half_mm", *FAST), 2,
     r"^error: source .*slice_1mm\.nii\.gz has voxel spacing \(1, 1\) mm but target .*slice_half_mm\.nii\.gz has "
     r"\(0\.5, 0\.5\) mm", r"Traceback"),
    ("slice_thickness_of_2d_ignored", MODULE, _register("slice_1mm", "slice_1mm_thick_5mm", *FAST), 0,
     r"registered .*slice_1mm", r"error:|voxel spacing"),
    ("other_origin_warns", MODULE, _register("slice_1mm", "slice_moved", *FAST), 0,
     r"warning: target .*slice_moved\.nii\.gz has another origin or orientation than source .*slice_1mm\.nii\.gz",
     r"error:|Traceback"),
]


@pytest.mark.parametrize("name, prog, argv, status, expected, forbidden", CASES, ids=[c[0] for c in CASES])
def test_register_cli(name, prog, argv, status, expected, forbidden, files, tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(sys, "argv", [prog])
    monkeypatch.setenv("COLUMNS", "120")
    out = tmp_path / "out"
    try:
        code = main(argv(files, out))
    except SystemExit as err:  # --help
        code = err.code
    captured = capsys.readouterr()
    text = captured.out + captured.err
    assert code == status, text
    assert re.search(expected, text, re.S | re.M), text
    assert not re.search(forbidden, text), text
    if status == 2:
        assert len(captured.err.strip().splitlines()) == 1, captured.err
        assert not (out / "v0.nii.gz").exists()
    if status == 0 and argv(files, out)[0] == "register" and "--help" not in argv(files, out):
        summary = json.loads((out / "summary.json").read_text())
        dims = len(summary["shape"])
        assert nib.load(out / "v0.nii.gz").shape[-1] == dims
        if name.startswith("channel_first"):
            assert summary["shape"] == [16, 16, 16] and nib.load(out / "v0.nii.gz").shape == (16, 16, 16, 3)
            assert np.allclose(nib.load(out / "warped.nii.gz").affine, np.eye(4))


def test_data_export_template_help_describes_every_option(capsys):
    assert data_main(["export-template", "--help"]) == 0
    text = capsys.readouterr().out
    assert not re.search(r"``|:func:", text)
    for option in ("--out OUT", "--spatial-dims {2,3}", "--size SIZE"):
        line = re.search(rf"^  {re.escape(option)}\s+(\S.*)$", text, re.M)
        assert line and len(line.group(1)) > 10, (option, text)
