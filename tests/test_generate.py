"""`python -m monai_igg generate`: a raw scanner-space T1 in, futures out on its own grid (shipped 3D model)."""

from __future__ import annotations

import json

import nibabel as nib
import numpy as np
import pytest
import torch

from monai_igg.__main__ import main
from monai_igg.data.scanner_scan import scanner_space_t1
from monai_igg.data.template import template_file
from monai_igg.engines.generate import default_model_dir, generate
from monai_igg.transforms.native_space import NativeSpaceMap, taper_weight

INSTRUCTION = "75-year-old man with Alzheimer's disease, 4 years later"
# a small oblique, anisotropic scan with its skull keeps the walk to seconds
SCAN_KW = {"spacing": (2.0, 2.2, 2.6), "orientation": "ASL", "rotation_deg": (-10.0, 6.0, 18.0)}


@pytest.fixture(scope="module")
def walk(tmp_path_factory):
    torch.set_num_threads(2)
    root = tmp_path_factory.mktemp("generate")
    path = root / "t1.nii.gz"
    _, truth = scanner_space_t1(path, **SCAN_KW)
    out = root / "out"
    summary = generate(path, INSTRUCTION, out, num_samples=3, num_inference_steps=4, progress=False)
    return path, truth, out, summary


def test_futures_are_written_on_the_scans_own_grid_with_its_header(walk):
    path, truth, out, summary = walk
    scan = nib.load(str(path))
    for name in ("future", "detjac", "band_low", "band_high"):
        img = nib.load(str(out / f"{name}.nii.gz"))
        assert img.shape == (*scan.shape, summary["model"]["frames"]), name
        np.testing.assert_allclose(img.affine, scan.affine, atol=1e-5)
        assert int(img.header["qform_code"]) == int(scan.header["qform_code"]) == 1
        assert int(img.header["sform_code"]) == 1
    assert nib.aff2axcodes(nib.load(str(out / "future.nii.gz")).affine) == ("A", "S", "L")
    future = np.asarray(nib.load(str(out / "future.nii.gz")).dataobj)
    raw = np.asarray(scan.get_fdata(), np.float32)
    np.testing.assert_array_equal(future[..., 0], raw)  # frame 0 is the scan itself
    low = np.asarray(nib.load(str(out / "band_low.nii.gz")).dataobj)
    high = np.asarray(nib.load(str(out / "band_high.nii.gz")).dataobj)
    assert np.all(low <= high + 1e-4)
    band = json.loads((out / "summary.json").read_text())["band"]
    assert band["calibrated"] and band["floor"] > 0 and "validation pairs" in band["summary"]  # the shipped one
    mask = np.asarray(nib.load(str(out / "brain_mask.nii.gz")).dataobj) > 0
    dice = 2 * (mask & truth["brain_mask"]).sum() / (mask.sum() + truth["brain_mask"].sum())
    assert dice > 0.95, dice
    assert (out / "model_space" / "future.nii.gz").is_file() and (out / "model_space" / "template.nii.gz").is_file()
    written = json.loads((out / "summary.json").read_text())
    assert written["covariates"] == {"age": 75.0, "sex": "M", "diagnosis": "AD", "interval_years": 4.0}
    assert written["frame_times_years"][-1] == 4.0
    assert written["affine_fit"]["correlation"] > 0.9
    assert set(written["regions"]) == {"ventricles", "grey_matter"}
    assert [s["step"] for s in written["preprocessing"]][:2] == ["reorient to RAS and resample",
                                                                 "N4 bias-field correction"]
    # the affine found is the one the scan was made with (world -> MNI), to within a millimetre
    found = np.linalg.inv(np.asarray(written["affine_fit"]["template_to_scan_world_ras"]))
    probe = np.array([[0, 0, 0, 1], [30, -40, 20, 1], [-50, 10, -30, 1]], float).T
    assert np.abs((found @ probe - truth["world_to_mni"] @ probe)[:3]).max() < 2.0


def test_outside_the_brain_the_scan_is_kept_bit_for_bit(walk):
    path, _, out, summary = walk
    raw = np.asarray(nib.load(str(path)).get_fdata(), np.float32)
    future = np.asarray(nib.load(str(out / "future.nii.gz")).dataobj)
    mask = np.asarray(nib.load(str(out / "brain_mask.nii.gz")).dataobj) > 0
    spacing = nib.load(str(path)).header.get_zooms()[:3]
    outside = taper_weight(mask, spacing, summary["deformed_region"]["taper_mm"]) == 0
    assert outside.mean() > 0.3  # skull, neck and background are most of the field of view
    for k in range(future.shape[-1]):
        np.testing.assert_array_equal(future[..., k][outside], raw[outside])
    assert np.abs(future[..., -1][mask] - raw[mask]).mean() > 0  # and the brain did change


def test_scan_grid_detjac_is_the_model_detjac_carried_over(walk):
    """DetJac is invariant under the affine conjugation that carries the model's deformation to the scan."""
    path, _, out, summary = walk
    scan = nib.load(str(path))
    model_detjac = nib.load(str(out / "model_space" / "detjac.nii.gz"))
    native = np.asarray(nib.load(str(out / "detjac.nii.gz")).dataobj)
    mask = np.asarray(nib.load(str(out / "brain_mask.nii.gz")).dataobj) > 0
    w2t = np.linalg.inv(np.asarray(summary["affine_fit"]["template_to_scan_world_ras"]))
    nmap = NativeSpaceMap(scan.shape, scan.affine, model_detjac.shape[:3], model_detjac.affine, w2t)
    np.testing.assert_allclose(nmap.matrix, np.asarray(summary["scan_voxel_to_model_voxel"]), atol=1e-6)
    carried = nmap.sample_model_field(torch.from_numpy(np.moveaxis(np.asarray(model_detjac.dataobj), -1, 0))[:, None])
    from scipy import ndimage as ndi

    inner = ndi.binary_erosion(mask, iterations=2)
    last = native[..., -1][inner]
    ref = carried[-1][inner]
    assert np.abs(ref - 1).mean() > 1e-3  # the future changes volumes
    assert np.abs(last - ref).mean() < 0.25 * np.abs(ref - 1).mean() + 1e-3


def _write(path, array, affine=None):
    nib.save(nib.Nifti1Image(np.asarray(array), np.eye(4) if affine is None else affine), str(path))
    return str(path)


def _bad_scans(root):
    rng = np.random.default_rng(0)
    iso3 = np.diag([3.0, 3.0, 3.0, 1.0])
    iso3[:3, 3] = -96
    slice_2d = np.asarray(nib.load(str(template_file("image", 2))).dataobj)
    x, y, z = np.meshgrid(*(np.linspace(-1, 1, 48),) * 3, indexing="ij")
    chest = np.where((x / 0.9) ** 2 + (y / 0.6) ** 2 <= 1, 40.0, -1000.0)
    chest = np.where(((np.abs(x) - 0.4) / 0.3) ** 2 + (y / 0.4) ** 2 + (z / 0.8) ** 2 <= 1, -850.0, chest)
    chest = np.where((x / 0.1) ** 2 + ((y + 0.45) / 0.1) ** 2 <= 1, 700.0, chest)
    chest_aff = np.diag([7.0, 7.0, 7.0, 1.0])
    chest_aff[:3, 3] = -168
    return {
        "2d": (_write(root / "slice.nii.gz", slice_2d.astype(np.float32)), "is a 2D image"),
        "4d": (_write(root / "series.nii.gz", rng.random((64, 64, 64, 3)).astype(np.float32), iso3), "4D series"),
        "empty": (_write(root / "empty.nii.gz", np.zeros((0, 4, 4), np.float32)), "is empty"),
        "constant": (_write(root / "constant.nii.gz", np.full((64, 64, 64), 7.0, np.float32), iso3), "is constant"),
        "nan": (_write(root / "nan.nii.gz", np.where(rng.random((64, 64, 64)) > 0.99, np.nan, 1.0).astype(np.float32),
                       iso3), "NaN / Inf"),
        "complex": (_write(root / "complex.nii.gz", (rng.random((64, 64, 64)) * (1 + 1j)).astype(np.complex64), iso3),
                    "complex"),
        "tiny field of view": (_write(root / "crop.nii.gz", rng.random((20, 20, 20)).astype(np.float32)), "covers 20"),
        "noise": (_write(root / "noise.nii.gz", (rng.random((64, 64, 64)) * 1000).astype(np.float32), iso3),
                  "does not look like a brain T1"),
        "chest CT": (_write(root / "chest.nii.gz", chest.astype(np.int16), chest_aff), "does not look like a brain T1"),
    }


BAD_SCANS = ["2d", "4d", "empty", "constant", "nan", "complex", "tiny field of view", "noise", "chest CT"]


@pytest.fixture(scope="module")
def bad_scans(tmp_path_factory):
    return _bad_scans(tmp_path_factory.mktemp("bad"))


@pytest.mark.parametrize("case", BAD_SCANS)
def test_a_scan_that_is_not_a_3d_brain_t1_gets_its_error_and_nothing_is_written(case, bad_scans, tmp_path, capsys):
    path, message = bad_scans[case]
    out = tmp_path / "out"
    rc = main(["generate", path, "--instruction", INSTRUCTION, "--output_dir", str(out), "--quiet"])
    err = capsys.readouterr().err
    assert rc == 2, err
    assert message in err and path in err, err
    assert len(err.strip().splitlines()) == 1, err  # one line, no traceback
    assert not out.exists() and not list(tmp_path.glob(".out.partial-*"))


@pytest.mark.parametrize(
    "instruction, extra, message",
    [
        ("hello world", [], "could not read the instruction"),
        ("an AD patient, 70 years old", [], "gives no interval"),
        ("a 75-year-old man, 200 years later", [], "is not a follow-up interval"),
        ("$__import__('pathlib').Path('PWNED').touch() or 'a'", [], "could not read the instruction"),
    ],
)
def test_a_request_that_cannot_be_served_is_refused_before_anything_runs(instruction, extra, message, walk, tmp_path,
                                                                        capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    path = str(walk[0])
    rc = main(["generate", path, "--instruction", instruction, "--output_dir", "out", "--quiet", *extra])
    err = capsys.readouterr().err
    assert rc == 2 and message in err, err
    assert not (tmp_path / "PWNED").exists()  # an instruction is text, never code
    assert not (tmp_path / "out").exists()


def test_an_existing_output_dir_needs_overwrite_and_the_wrong_model_is_named(walk, tmp_path, capsys):
    path = str(walk[0])
    out = tmp_path / "out"
    out.mkdir()
    (out / "keep.txt").write_text("earlier run")
    rc = main(["generate", path, "--instruction", INSTRUCTION, "--output_dir", str(out), "--quiet"])
    assert rc == 2 and "--overwrite" in capsys.readouterr().err
    assert (out / "keep.txt").read_text() == "earlier run"
    two_d = default_model_dir().parents[1] / "igg_brain_mri" / "models"
    rc = main(["generate", path, "--instruction", INSTRUCTION, "--output_dir", str(tmp_path / "o2"), "--quiet",
               "--model-dir", str(two_d)])
    err = capsys.readouterr().err
    assert rc == 2 and "is 2D" in err and "3D brain model" in err, err
    assert not (tmp_path / "o2").exists()
