"""`python -m monai_igg register`: real NIfTI in, NIfTI + PNG + JSON out, clear errors."""

import json
import re
import subprocess
import sys

import nibabel as nib
import numpy as np
import pytest
import torch

from monai_igg.__main__ import main
from monai_igg.geodesic import FluidMetric, integrate, shoot, warp


def _pair(shape, seed=0):
    metric = FluidMetric()
    g = torch.Generator().manual_seed(seed)
    x = metric.apply(torch.randn(1, 1, *shape, generator=g, dtype=torch.float64), -0.5)
    src = 100 * (x - x.min()) / (x.max() - x.min())  # raw scanner-like intensities
    v = metric.random_velocity(1, shape, 1.5, generator=g, dtype=torch.float64)
    tgt = warp(src, integrate(shoot(v, metric, num_steps=5))[1][:, -1])
    return src[0, 0].numpy(), tgt[0, 0].numpy()


def test_register_3d_nifti_keeps_affine(tmp_path):
    src, tgt = _pair((12, 14, 10))
    affine = np.array([[0.0, -1.2, 0.0, 10.0], [0.9, 0.0, 0.0, -5.0], [0.0, 0.0, 2.0, 3.0], [0, 0, 0, 1.0]])
    nib.save(nib.Nifti1Image(src.astype(np.float32), affine), tmp_path / "s.nii.gz")
    nib.save(nib.Nifti1Image(tgt.astype(np.float32), affine), tmp_path / "t.nii.gz")
    out = tmp_path / "out"
    rc = main([
        "register", str(tmp_path / "s.nii.gz"), str(tmp_path / "t.nii.gz"), "--out", str(out),
        "--num-steps", "5", "--max-iter", "60", "--sigma", "0.005", "--quiet",
    ])
    assert rc == 0
    for name in ("v0.nii.gz", "warped.nii.gz", "detjac.nii.gz"):
        img = nib.load(out / name)
        assert np.allclose(img.affine, affine)
    assert nib.load(out / "v0.nii.gz").shape == (12, 14, 10, 3)
    assert nib.load(out / "detjac.nii.gz").shape == (12, 14, 10)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["image_error_after"] < 0.2 * summary["image_error_before"]
    assert summary["detjac_min"] > 0 and summary["folding_fraction"] == 0.0
    warped = nib.load(out / "warped.nii.gz").get_fdata()
    # intensities are returned in the input's units, not the internal [0, 1] scale
    assert np.abs(warped - tgt).mean() < 0.5 * np.abs(src - tgt).mean()
    assert (out / "overview.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_register_demo_subprocess(tmp_path):
    out = tmp_path / "demo"
    proc = subprocess.run(
        [sys.executable, "-m", "monai_igg", "register", "--demo", "--demo-size", "32", "--max-iter", "80",
         "--out", str(out), "--quiet"],
        capture_output=True, text=True, timeout=600,
    )
    assert proc.returncode == 0, proc.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["image_error_ratio"] < 0.1
    assert summary["v0_relative_error_vs_ground_truth"] < 0.5
    assert nib.load(out / "v0.nii.gz").shape == (32, 32, 1, 2)
    assert (out / "source.nii.gz").exists() and (out / "target.nii.gz").exists()


@pytest.mark.parametrize("case", ["missing", "shape", "nan", "corrupt"])
def test_register_bad_input(tmp_path, case, capsys):
    src, tgt = _pair((8, 8))
    eye = np.eye(4)
    nib.save(nib.Nifti1Image(src.astype(np.float32), eye), tmp_path / "s.nii.gz")
    if case == "shape":
        nib.save(nib.Nifti1Image(np.zeros((8, 9), np.float32), eye), tmp_path / "t.nii.gz")
    elif case == "nan":
        bad = tgt.astype(np.float32)
        bad[2, 3] = np.nan
        nib.save(nib.Nifti1Image(bad, eye), tmp_path / "t.nii.gz")
    elif case == "corrupt":
        data = (tmp_path / "s.nii.gz").read_bytes()
        (tmp_path / "t.nii.gz").write_bytes(data[: len(data) // 2])
    rc = main(["register", str(tmp_path / "s.nii.gz"), str(tmp_path / "t.nii.gz"), "--out", str(tmp_path / "o")])
    assert rc == 2
    err = capsys.readouterr().err
    assert "t.nii.gz" in err
    expected = {"missing": "not found", "shape": "(8, 9)", "nan": "NaN", "corrupt": "could not be read"}[case]
    assert expected in err
    assert not (tmp_path / "o" / "v0.nii.gz").exists()


def test_register_new_options_and_summary(tmp_path):
    src, tgt = _pair((24, 24))
    for name, x in (("s.nii.gz", src), ("t.nii.gz", tgt)):
        nib.save(nib.Nifti1Image(x.astype(np.float32), np.eye(4)), tmp_path / name)
    runs = {
        "defaults": [],
        "options": ["--optimizer", "adam", "--lr", "0.05", "--levels", "1", "--modes", "9", "--courant", "0.25",
                    "--max-iter", "40", "--fold-retries", "0"],
    }
    for run, extra in runs.items():
        out = tmp_path / run
        rc = main(["register", str(tmp_path / "s.nii.gz"), str(tmp_path / "t.nii.gz"), "--out", str(out), "--quiet",
                   *extra])
        assert rc == 0
        summary = json.loads((out / "summary.json").read_text())
        assert summary["status"] == "registered" and summary["folded_voxels"] == 0
        assert summary["image_error_after"] < 0.5 * summary["image_error_before"]
        v0 = nib.load(out / "v0.nii.gz").get_fdata()
        speed = float(np.sqrt((v0**2).sum(-1)).max())
        # the default --method flash shoots a 24^2 grid by rk4, at rk4's Courant number
        courant = 0.25 if run == "options" else 1.5
        assert summary["num_steps"] == max(3, int(np.ceil(speed / courant - 1e-6)))  # the CFL rule
    assert summary["optimizer"] == "adam" and summary["modes"] == [9, 9] and summary["levels"] == 1


def test_register_fft_pad(tmp_path):
    """--fft-pad registers on an FFT-friendly padded grid (29 is prime) and writes fields of the input's grid."""
    out = tmp_path / "padded"
    rc = main(["register", "--demo", "--demo-size", "29", "--fft-pad", "--out", str(out), "--quiet"])
    assert rc == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["fft_pad"] is True and summary["status"] == "registered"
    assert summary["image_error_ratio"] < 0.1
    for name, shape in (("v0.nii.gz", (29, 29, 1, 2)), ("warped.nii.gz", (29, 29)), ("detjac.nii.gz", (29, 29))):
        assert nib.load(out / name).shape == shape
    # the flag reached register: the geodesic of the padded torus is another one than that of the 29 x 29 torus
    plain = tmp_path / "plain"
    assert main(["register", "--demo", "--demo-size", "29", "--out", str(plain), "--quiet"]) == 0
    assert json.loads((plain / "summary.json").read_text())["fft_pad"] is False
    assert not np.allclose(nib.load(out / "v0.nii.gz").get_fdata(), nib.load(plain / "v0.nii.gz").get_fdata())


def test_register_files_without_importing_monai(tmp_path):
    """Registering files never imports ``monai`` (its package import loads every submodule, many seconds); what the
    command line reads and writes is what MONAI's reader and writer give."""
    src, tgt = _pair((16, 12))
    affine = np.array([[0.0, -1.2, 0.0, 10.0], [0.9, 0.0, 0.0, -5.0], [0.0, 0.0, 2.0, 3.0], [0, 0, 0, 1.0]])
    # stored as (X, Y, 1) int16 with a scale: the reader applies scl_slope / scl_inter
    image = nib.Nifti1Image(np.round(src * 50).astype(np.int16)[..., None], affine)
    image.header.set_slope_inter(0.02, 1.5)
    nib.save(image, tmp_path / "s.nii.gz")
    nib.save(nib.Nifti1Image(tgt.astype(np.float32), affine), tmp_path / "t.nii.gz")
    out = tmp_path / "out"
    code = (
        "import sys\n"
        "from monai_igg.__main__ import main\n"
        f"rc = main(['register', {str(tmp_path / 's.nii.gz')!r}, {str(tmp_path / 't.nii.gz')!r}, '--out', "
        f"{str(out)!r}, '--max-iter', '5', '--quiet'])\n"
        "print(rc, 'monai' in sys.modules)\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.split()[-2:] == ["0", "False"]

    from monai.transforms import LoadImage

    from monai_igg.__main__ import _load_nifti
    from monai_igg.data.io import save_image

    data, aff = _load_nifti(str(tmp_path / "s.nii.gz"), "source")
    reference = LoadImage(image_only=True, dtype=np.float32)(str(tmp_path / "s.nii.gz"))
    assert np.array_equal(data, np.asarray(reference)[..., 0]) and np.allclose(aff, reference.affine.numpy())
    assert np.allclose(data, np.round(src * 50) * 0.02 + 1.5, atol=1e-4)
    warped = nib.load(out / "warped.nii.gz")
    save_image(np.asarray(warped.dataobj), tmp_path / "monai.nii.gz", affine)
    ours, theirs = warped.header, nib.load(tmp_path / "monai.nii.gz").header
    differ = [k for k in ours.keys() if not np.array_equal(ours[k], theirs[k], equal_nan=k.startswith("scl"))]
    assert differ == [] and np.allclose(warped.affine, affine)


def test_register_progress_counts_the_summary_iterations(tmp_path, capsys):
    """The bar is drawn before the first (slow) iteration, has a total (--max-iter per level) and ends at the
    summary's ``iterations``."""
    src, tgt = _pair((24, 24))
    for name, x in (("s.nii.gz", src), ("t.nii.gz", tgt)):
        nib.save(nib.Nifti1Image(x.astype(np.float32), np.eye(4)), tmp_path / name)
    out = tmp_path / "out"
    rc = main(["register", str(tmp_path / "s.nii.gz"), str(tmp_path / "t.nii.gz"), "--out", str(out),
               "--levels", "2", "--max-iter", "8", "--fold-retries", "0", "--device", "cpu"])
    assert rc == 0
    err = capsys.readouterr().err
    summary = json.loads((out / "summary.json").read_text())
    counts = [(int(n), int(total)) for n, total in re.findall(r"LDDMM:.*?(\d+)/(\d+) \[", err)]
    assert counts and all(total == 2 * 8 for _, total in counts), err
    assert counts[-1][0] == summary["iterations"] == sum(summary["iterations_per_level"])
    assert [n for n, _ in counts] == sorted(n for n, _ in counts)  # never counts down
    first = err.index("first iteration: compiling the CPU kernels")
    assert first < err.index("level 1/2") < err.index("level 2/2")
    assert re.search(r"0/16 \[[^\]]*first iteration", err)
    assert "converged" in err.rsplit("LDDMM", 1)[-1]
    assert "LDDMM L-BFGS" not in err  # the optimiser's own bar (evaluations, no total) is off
