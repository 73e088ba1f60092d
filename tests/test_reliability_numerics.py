"""Bad numerics never pass silently; the register command line never destroys its input.

Every probe is one row of a table: the input, and the expected outcome -- ``"error"`` (a clear
error naming the argument or option), ``"warning"`` (the result comes back with a warning), or
``"supported"`` (a correct result). Each row runs in 2D and 3D.
"""

from __future__ import annotations

import json
import warnings

import nibabel as nib
import numpy as np
import pytest
import torch

import monai_igg.__main__ as cli
from monai_igg.geodesic import (
    EnergyDriftWarning,
    FluidMetric,
    NonFiniteError,
    epdiff_rhs,
    integrate,
    register,
    shoot,
    warp,
)

METRIC = FluidMetric()
SHAPES = {2: (16, 16), 3: (8, 8, 8)}


def _noise(dims: int, amplitude: float, dtype=torch.float32) -> torch.Tensor:
    """White-noise velocity scaled to ``max |v| == amplitude`` voxels."""
    g = torch.Generator().manual_seed(0)
    v = torch.randn(1, dims, *SHAPES[dims], generator=g, dtype=dtype)
    return v / v.norm(dim=1).max() * amplitude


def _smooth(dims: int, amplitude: float = 1.0, batch: int = 1) -> torch.Tensor:
    g = torch.Generator().manual_seed(1)
    return METRIC.random_velocity(batch, SHAPES[dims], amplitude, generator=g)


def _images(dims: int, batch: int = 1) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(2)
    x = METRIC.apply(torch.randn(batch, 1, *SHAPES[dims], generator=g), -0.5)
    src = (x - x.amin()) / (x.amax() - x.amin())
    tgt = warp(src, integrate(shoot(_smooth(dims, 1.0, batch), METRIC, num_steps=4))[1][:, -1])
    return src, tgt


def _empty(dims: int, axis: int, channels: int | None = None) -> torch.Tensor:
    shape = [1, dims if channels is None else channels, *SHAPES[dims]]
    shape[axis] = 0
    return torch.zeros(shape)


def _register(dims: int, **kwargs):
    src, tgt = _images(dims)
    return register(src, tgt, METRIC, **{"num_steps": 3, "max_iter": 3, **kwargs})


# probe -> (callable of dims, outcome, pattern the message must contain for "error" / "warning")
LIBRARY_PROBES = {
    "shoot_white_noise_rk4": (lambda d: shoot(_noise(d, 20.0), METRIC, 10), "error", "num_steps"),
    "shoot_white_noise_euler": (lambda d: shoot(_noise(d, 50.0), METRIC, 10, "euler"), "error", "num_steps"),
    "shoot_white_noise_lagrangian_finite": (
        lambda d: shoot(_noise(d, {2: 20.0, 3: 5.0}[d]), METRIC, 10, "lagrangian"),
        "warning",
        "num_steps",
    ),
    "epdiff_rhs_overflow": (lambda d: epdiff_rhs(_noise(d, 1e30), METRIC), "error", "`v`"),
    "shoot_empty_spatial_axis": (lambda d: shoot(_empty(d, 2), METRIC, 2), "error", "`v0` has an empty spatial"),
    "epdiff_rhs_empty_spatial_axis": (lambda d: epdiff_rhs(_empty(d, -1), METRIC), "error", "`v` has an empty"),
    "register_empty_spatial_axis": (
        lambda d: register(_empty(d, -1, 1), _empty(d, -1, 1), METRIC),
        "error",
        "`source` has an empty spatial",
    ),
    "register_no_channel": (lambda d: register(_empty(d, 1, 1), _empty(d, 1, 1), METRIC), "error", "no channel"),
    "register_sigma_underflow": (lambda d: _register(d, sigma=1e-30), "error", "`sigma`"),
    "register_sigma_tiny_float16": (
        lambda d: register(*(x.half() for x in _images(d)), METRIC, sigma=1e-5, max_iter=2, num_steps=2),
        "supported",
        None,
    ),
    "register_lr_huge": (lambda d: _register(d, lr=1e6), "error", "`lr`"),
    "register_v0_init_nan": (
        lambda d: _register(d, v0_init=torch.full((1, d, *SHAPES[d]), float("nan"))),
        "error",
        "`v0_init`",
    ),
    "register_v0_init_rough": (lambda d: _register(d, v0_init=_noise(d, 20.0)), "error", "`v0_init`"),
    "shoot_float16": (lambda d: shoot(_smooth(d).half(), METRIC, 4), "supported", None),
    "shoot_bfloat16_lagrangian": (lambda d: shoot(_smooth(d).bfloat16(), METRIC, 4, "lagrangian"), "supported", None),
    "epdiff_rhs_float16": (lambda d: epdiff_rhs(_smooth(d).half(), METRIC), "supported", None),
    "register_bfloat16": (
        lambda d: register(*(x.bfloat16() for x in _images(d)), METRIC, max_iter=3),
        "supported",
        None,
    ),
    "shoot_empty_batch": (lambda d: shoot(_empty(d, 0), METRIC, 3), "supported", None),
    "epdiff_rhs_empty_batch": (lambda d: epdiff_rhs(_empty(d, 0), METRIC), "supported", None),
    "register_empty_batch": (lambda d: register(_empty(d, 0, 1), _empty(d, 0, 1), METRIC), "supported", None),
}


# The probes whose error is a NonFiniteError (finite input, non-finite numerics) naming `parameter`.
NON_FINITE_PROBES = (
    "shoot_white_noise_rk4",
    "shoot_white_noise_euler",
    "register_sigma_underflow",
    "register_lr_huge",
    "register_v0_init_rough",
    "epdiff_rhs_overflow",
)


def _check_supported(name: str, dims: int, result) -> None:
    """What "supported" means for each probe: the right shape and dtype, and the float32 values."""
    spatial = SHAPES[dims]
    if name.startswith("shoot_empty") or name.startswith("epdiff_rhs_empty"):
        expected = (0, 4, dims, *spatial) if name.startswith("shoot") else (0, dims, *spatial)
        assert tuple(result.shape) == expected
    elif name == "register_empty_batch":
        assert tuple(result.v0.shape) == (0, dims, *spatial) and tuple(result.warped.shape) == (0, 1, *spatial)
        assert result.loss_history == [] and tuple(result.energy.shape) == (0,)
    elif name.startswith("register"):
        half = torch.bfloat16 if "bfloat16" in name else torch.float16
        assert result.v0.dtype == half and result.warped.dtype == half and result.detjac.dtype == half
        assert all(np.isfinite(result.loss_history)) and result.loss_history[-1] < result.loss_history[0]
        assert torch.isfinite(result.v0).all() and result.energy.dtype == torch.float32
    else:
        half = torch.bfloat16 if "bfloat16" in name else torch.float16
        assert result.dtype == half
        v = _smooth(dims)
        if name.startswith("shoot"):
            method = "lagrangian" if "lagrangian" in name else "rk4"
            ref = shoot(v.half().float() if half == torch.float16 else v.bfloat16().float(), METRIC, 4, method)
        else:
            ref = epdiff_rhs(v.half().float(), METRIC)
        # Computed in float32: the only error left is the rounding of input and output to `half`.
        tol = 2e-2 if half == torch.bfloat16 else 2e-3
        assert torch.allclose(result.float(), ref, atol=tol * float(ref.abs().max()))


@pytest.mark.parametrize("dims", [2, 3])
@pytest.mark.parametrize("name", list(LIBRARY_PROBES))
def test_library_probe(name, dims):
    call, outcome, pattern = LIBRARY_PROBES[name]
    if outcome == "error":
        with pytest.raises(ValueError, match=pattern) as info:
            call(dims)
        if name in NON_FINITE_PROBES:
            assert isinstance(info.value, NonFiniteError) and isinstance(info.value, FloatingPointError)
            assert info.value.parameter == pattern.strip("`")
    elif outcome == "warning":
        with pytest.warns(EnergyDriftWarning, match=pattern):
            vs = call(dims)
        assert torch.isfinite(vs).all()
    else:
        with warnings.catch_warnings():
            warnings.simplefilter("error", EnergyDriftWarning)
            _check_supported(name, dims, call(dims))


def test_smooth_geodesics_raise_and_warn_nothing():
    """The checks stay silent on what the core resolves: smooth fields, every method, 2D and 3D."""
    with warnings.catch_warnings():
        warnings.simplefilter("error", EnergyDriftWarning)
        for dims in (2, 3):
            for method in ("euler", "rk4", "lagrangian"):
                assert torch.isfinite(shoot(_smooth(dims, 3.0, batch=2), METRIC, 5, method)).all()


# ---------------------------------------------------------------- command line


def _write_pair(tmp_path, dims: int) -> tuple[str, str]:
    src, tgt = _images(dims)
    paths = []
    for name, x in (("s.nii.gz", src), ("t.nii.gz", tgt)):
        nib.save(nib.Nifti1Image(100 * x[0, 0].numpy(), np.eye(4)), tmp_path / name)
        paths.append(str(tmp_path / name))
    return paths[0], paths[1]


FAST = ["--num-steps", "3", "--max-iter", "3", "--quiet", "--device", "cpu"]

# probe -> (extra argv (SRC / TGT / OUT substituted), outcome, text the stderr must contain)
CLI_PROBES = {
    "sigma_underflow": (["--sigma", "1e-30"], "error", "--sigma"),
    "lr_huge": (["--lr", "1e6"], "error", "--lr"),
    "sigma_zero": (["--sigma", "0"], "error", "--sigma"),
    "num_steps_zero": (["--num-steps", "0"], "error", "--num-steps"),
    "device_bogus": (["--device", "bogus"], "error", "--device 'bogus'"),
    "device_cuda_missing": (["--device", "cuda"], "error", "CUDA is not available"),
    "source_is_an_output": (["--source-in-out"], "error", "would overwrite the source"),
    "output_is_a_directory": (["--dir-at-output"], "error", "is an existing directory"),
    "out_is_a_file": (["--out-is-file"], "error", "is not a directory"),
    "write_fails_midway": (["--fail-png"], "error", "disk full"),
    "folding": (["--alpha", ".01", "--power", "1", "--sigma", ".001", "--method", "lagrangian", "--num-steps", "5",
                 "--max-iter", "40", "--lr", "0.4"], "warning", "folded"),
    "defaults": ([], "supported", None),
}


@pytest.mark.parametrize("dims", [2, 3])
@pytest.mark.parametrize("name", list(CLI_PROBES))
def test_cli_probe(name, dims, tmp_path, capsys, monkeypatch):
    extra, outcome, text = CLI_PROBES[name]
    if name == "device_cuda_missing":
        monkeypatch.setattr(torch.cuda, "is_available", lambda: False)  # the probe runs on GPU machines too
    source, target = _write_pair(tmp_path, dims)
    out = tmp_path / "out"
    old_summary = None
    if "--source-in-out" in extra:
        out.mkdir()
        (tmp_path / "s.nii.gz").rename(out / "v0.nii.gz")
        source, extra = str(out / "v0.nii.gz"), []
    elif "--dir-at-output" in extra:
        (out / "warped.nii.gz").mkdir(parents=True)
        extra = []
    elif "--out-is-file" in extra:
        out.write_text("not a folder")
        extra = []
    elif "--fail-png" in extra:
        out.mkdir()
        old_summary = '{"from": "an earlier run"}'
        (out / "summary.json").write_text(old_summary)

        def broken_png(*args, **kwargs):
            raise OSError(28, "No space left on device (disk full)")

        monkeypatch.setattr(cli, "_overview_png", broken_png)
        extra = []
    before = {p: p.read_bytes() for p in tmp_path.rglob("*") if p.is_file()}
    argv = ["register", source, target, "--out", str(out), *FAST, *extra]
    if outcome == "error" and name in ("sigma_zero", "num_steps_zero"):
        with pytest.raises(SystemExit) as info:  # argparse's own usage error
            cli.main(argv)
        rc = info.value.code
    else:
        rc = cli.main(argv)
    captured = capsys.readouterr()
    if outcome == "error":
        assert rc in (1, 2)
        assert text in captured.err and "Traceback" not in captured.err
        assert len([line for line in captured.err.splitlines() if "error:" in line]) == 1
        # Nothing was written and no input was touched: every file is as before, no temporary left.
        after = {p: p.read_bytes() for p in tmp_path.rglob("*") if p.is_file()}
        assert after == before
        if old_summary is not None:
            assert (out / "summary.json").read_text() == old_summary
    else:
        summary = json.loads((out / "summary.json").read_text())
        assert sorted(p.name for p in out.iterdir() if p.name.startswith(".")) == []
        assert nib.load(out / "detjac.nii.gz").shape == SHAPES[dims]
        if outcome == "warning":
            assert rc == cli.EXIT_FOLDED
            assert summary["status"] == "folded" and summary["folded_fraction"] > 0
            assert summary["folded_voxels"] == int((nib.load(out / "detjac.nii.gz").get_fdata() <= 0).sum())
            assert summary["detjac_min"] <= 0
            assert text in captured.err and captured.err.startswith("warning:")
            assert captured.out.startswith("folded")
        else:
            assert rc == cli.EXIT_OK and summary["status"] == "registered"
            assert summary["folded_fraction"] == 0.0 and summary["detjac_min"] > 0
            assert captured.out.startswith("registered") and captured.err == ""
