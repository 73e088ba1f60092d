"""Command line of monai-igg.

    python -m monai_igg register SOURCE.nii.gz TARGET.nii.gz --out DIR [--sigma 0.02 ...]
    python -m monai_igg register --demo --out DIR
    python -m monai_igg generate T1.nii.gz --instruction TEXT --output_dir DIR [--overwrite ...]

``register`` runs LDDMM by geodesic shooting (:func:`monai_igg.geodesic.register`) on two images
defined on one voxel grid (2D or 3D NIfTI of the same shape and voxel spacing; a source and a target of
different spacings are refused, naming both) and writes, with the source's affine: ``v0.nii.gz`` (initial
velocity, vector components last, voxel units), ``warped.nii.gz`` (source deformed to the target),
``detjac.nii.gz`` (Jacobian determinant of phi_1), ``overview.png`` and ``summary.json``. Trailing singleton
axes are dropped (a slice stored as ``(X, Y, 1)`` is 2D), and a volume stored with a leading channel axis,
``(1, X, Y, Z)``, is the 3D volume ``(X, Y, Z)``. Its help text is :data:`REGISTER_DESCRIPTION` (plain text;
this docstring is not shown on the command line).

Every output is written under a temporary name in ``--out`` and renamed into place once all of
them are complete, so a failed run leaves no half-written file; outputs that would overwrite an
input, or whose path is an existing directory, are refused before anything is written.
``summary.json`` records ``status`` (``"registered"`` or ``"folded"``), ``folded_fraction`` (voxels
with DetJac <= 0; also under its older name ``folding_fraction``), ``folded_voxels`` and
``detjac_min``. The progress bar counts optimiser iterations summed over the levels and fold retries,
against ``--max-iter`` per level; its final count is the summary's ``iterations``.

Defaults follow the image: for an ``N``-voxel side, ``f = max(1, N / 64)``, a kernel ``f`` times as long as the
paper's on 64^2 (``alpha / gamma = 3 f^2``) whose prior weighs ``f^-2`` as much (velocities in voxels grow with
``f``), the image's grid (``--levels`` adds a coarse-to-fine pyramid), only the Fourier modes of the unknown that
the kernel passes, L-BFGS stopped on convergence, and ``T = ceil(max|v0| / courant)`` time steps (no step moves a
particle more than ``courant`` voxels: 1.5 for ``rk4``, 2 for ``flash`` where a level is shot on its band, 0.5 for
``euler`` and ``lagrangian``). A folded result is registered again with more steps and a smoother kernel
(``--fold-retries``); if it still folds, the run ends with status 3, never as "registered".

Exit status: 0 registered; 3 registered but folded (some DetJac <= 0: the map is not a
diffeomorphism; outputs are written and a warning names the options to change); 2 bad input or
option (incl. a registration that diverged to NaN / Inf, with the option that caused it); 1 other
runtime failure (I/O, out of memory). Errors are one line on stderr.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import uuid
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Callable

import numpy as np
import torch

__all__ = ["main", "build_parser", "EXIT_OK", "EXIT_FAILED", "EXIT_BAD_INPUT", "EXIT_FOLDED"]

EXIT_OK, EXIT_FAILED, EXIT_BAD_INPUT, EXIT_FOLDED = 0, 1, 2, 3

# Library arguments named by NonFiniteError.parameter -> the option a command-line user can change.
_OPTION_OF = {"sigma": "--sigma", "lr": "--lr", "num_steps": "--num-steps"}


def _positive_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        value = float("nan")
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"must be a finite number > 0, got {text!r}")
    return value


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be an integer >= 1, got {text!r}")
    return value


# The help of `register`, plain text: argparse prints it as it is (``%(prog)s`` becomes the program name the user
# typed, followed by "register"; a literal percent sign is written ``%%``).
REGISTER_DESCRIPTION = """\
LDDMM registration of two images by geodesic shooting; the outputs carry the source's header.

  %(prog)s SOURCE.nii.gz TARGET.nii.gz --out DIR [--sigma 0.02 ...]
  %(prog)s --demo --out DIR

Inputs: two 2D or 3D NIfTI images on one voxel grid, the same shape and the same voxel spacing
(resample one onto the other first; images of different spacings are refused). Trailing axes of
one voxel are dropped, so a slice stored as (X, Y, 1) is 2D; a volume stored with a leading
channel axis, (1, X, Y, Z), is the 3D volume (X, Y, Z). A target with another origin or
orientation than the source is registered voxel to voxel, with a warning.

Outputs in --out, with the source's affine:
  v0.nii.gz       initial velocity, vector components last, in voxels
  warped.nii.gz   the source deformed to the target
  detjac.nii.gz   Jacobian determinant of phi_1 (> 1 expansion, <= 0 folding)
  overview.png    middle slices of the inputs, the warped source and the DetJac
  summary.json    status ("registered" or "folded"), folded_fraction (voxels with DetJac <= 0,
                  also under its older name folding_fraction), folded_voxels, detjac_min,
                  iterations, and the options used
Every output is written under a temporary name and renamed into place once all of them are
complete, so a failed run leaves no half-written file; outputs that would overwrite an input, or
whose path is an existing directory, are refused before anything is written.

Defaults follow the image: for an N-voxel side, f = max(1, N / 64), a kernel f times as long as
the paper's on 64^2 (alpha / gamma = 3 f^2) whose prior weighs f^-2 as much (velocities in voxels
grow with f), the image's grid (--levels adds a coarse-to-fine pyramid), only the Fourier modes of
the unknown that the kernel passes, L-BFGS stopped on convergence, and T = ceil(max|v0| / courant)
time steps (no step moves a particle more than courant voxels: 1.5 for rk4, 2 for flash where a
level is shot on its band, 0.5 for euler and lagrangian). A folded result is registered again with
more steps and a smoother kernel (--fold-retries); if it still folds, the run ends with status 3,
never as "registered".

Progress: the bar counts optimiser iterations, summed over the levels and fold retries, out of
--max-iter per level (L-BFGS usually converges before); its final count is summary.json's
"iterations". For L-BFGS, "rel. energy" is the energy over that of the unregistered pair. On a
CPU the first iteration of a first run also compiles the kernels (numba), cached for later runs.

Exit status: 0 registered; 3 registered but folded (some DetJac <= 0: the map is not a
diffeomorphism; outputs are written and a warning names the options to change); 2 bad input or
option (incl. a registration that diverged to NaN / Inf, with the option that caused it); 1 other
runtime failure (I/O, out of memory). Errors are one line on stderr.
"""


def build_parser() -> argparse.ArgumentParser:
    """The command-line parser, sub-commands ``register`` and ``generate``.

    The program name is the one the user typed: ``monai-igg`` for the console script, ``python -m monai_igg``
    otherwise; every help text is plain text.

    Returns:
        the ``argparse`` parser.
    """
    # the program name is what the user typed: `monai-igg` (the console script) or `python -m monai_igg`
    invoked = os.path.basename(sys.argv[0]) if sys.argv and sys.argv[0] else ""
    prog = "python -m monai_igg" if invoked in ("", "__main__.py", "-c") else invoked
    parser = argparse.ArgumentParser(prog=prog, description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    reg = sub.add_parser(
        "register",
        help="LDDMM registration of two NIfTI images by geodesic shooting",
        description=REGISTER_DESCRIPTION,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    reg.add_argument("source", nargs="?", help="source / template image (NIfTI, 2D or 3D)")
    reg.add_argument("target", nargs="?", help="target image on the same voxel grid as the source")
    reg.add_argument("--out", required=True, help="output directory (created if missing)")
    reg.add_argument("--demo", action="store_true", help="register the built-in demo pair instead of files")
    reg.add_argument("--demo-size", type=_positive_int, default=64, help="size of the demo images (default 64)")
    reg.add_argument(
        "--alpha", type=_positive_float, default=None,
        help="metric: weight of the Laplacian (default: 3 f^(4/3), f = max(1, max(S) / 64): the kernel follows the "
             "image size; giving any of --alpha, --gamma, --power sets the metric to exactly these values, 3 / 1 / 3 "
             "for the others)",
    )
    reg.add_argument("--gamma", type=_positive_float, default=None,
                     help="metric: weight of the identity (default f^(-2/3))")
    reg.add_argument("--power", type=_positive_float, default=None, help="metric: exponent of L (default 3)")
    reg.add_argument("--sigma", type=_positive_float, default=0.02, help="image noise level, intensities in [0, 1]")
    reg.add_argument(
        "--num-steps", type=_positive_int, default=None,
        help="time steps of the geodesic (default: CFL rule, ceil(max|v0| / courant) in [3, --max-steps])",
    )
    reg.add_argument(
        "--courant", type=_positive_float, default=None,
        help="voxels per time step of the CFL rule (default: that of the integrator shooting each level: 1.5 for rk4, "
             "2 for the band of --method flash, 0.5 for euler and lagrangian)",
    )
    reg.add_argument("--max-steps", type=_positive_int, default=64, help="most time steps of the CFL rule")
    reg.add_argument(
        "--method", default="flash", choices=["euler", "rk4", "lagrangian", "flash"],
        help="shooting method (default flash: trial geodesics on the unknown's Fourier band where that is cheaper, "
        "full-resolution rk4 elsewhere; the summary's method says which)",
    )
    reg.add_argument(
        "--optimizer", default=None, choices=["lbfgs", "adam"],
        help="optimiser on the whitened v0 (default lbfgs; adam when --lr is given)",
    )
    reg.add_argument("--max-iter", type=_positive_int, default=None, help="iterations per level (lbfgs 100, adam 150)")
    reg.add_argument(
        "--tol", type=_positive_float, default=None,
        help="convergence: relative energy decrease (default: lbfgs 3e-3, adam 1e-6)",
    )
    reg.add_argument("--lr", type=_positive_float, default=None, help="Adam learning rate on the whitened v0 (0.05)")
    reg.add_argument(
        "--levels", type=_positive_int, default=None,
        help="coarse-to-fine pyramid levels, each halving the grid (default: 1, the image's grid)",
    )
    reg.add_argument(
        "--modes", type=_positive_int, default=None,
        help="Fourier modes per axis of the unknown (default: those K^(1/2) passes at >= 20 %% of its gain where "
        "the trial geodesics are shot on the band, >= 1 %% elsewhere)",
    )
    reg.add_argument(
        "--fold-retries", type=int, default=2,
        help="register a folded result again with more steps / a smoother kernel, at most this often (default 2)",
    )
    reg.add_argument(
        "--fft-pad", action="store_true",
        help="pad the grid at its high end to a size whose FFTs are fast (no prime factor above 11), register there "
             "and crop back: much faster for sizes like 257 x 221; needs a background margin, and the result is the "
             "geodesic of the padded torus",
    )
    reg.add_argument("--no-normalize", action="store_true", help="keep raw intensities (else joint [0, 1] scaling)")
    reg.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu", help="torch device")
    reg.add_argument("--quiet", action="store_true", help="no progress bar")
    _add_generate(sub)
    return parser


GENERATE_DESCRIPTION = """\
Sample futures of your own 3D T1 for an instruction and write them on the scan's own grid.

The scan may have any orientation, voxel size and field of view, with or without its skull. It is
reoriented, bias-corrected (N4) and affinely aligned to the embedded MNI template, skull-stripped with the
atlas mask and put on the 3D model's grid; the model samples geodesic futures there, and every sampled
deformation is carried back through the affine to warp the original voxels. A 1 mm scan gets 1 mm futures;
outside the brain mask (plus --taper-mm) the scan is copied unchanged.

Outputs in --output_dir, on the scan's grid with its header:
  future.nii.gz      frames t = k/T on the 4th axis, frame 0 the scan (the sample nearest the mean)
  detjac.nii.gz      Jacobian determinant of each frame (> 1 expansion, <= 0 folding)
  band_low.nii.gz    mean - 2 std of the samples, per frame
  band_high.nii.gz   mean + 2 std of the samples, per frame
  brain_mask.nii.gz  the atlas brain mask on the scan
  summary.json       instruction, covariates, transforms, folding, regional volume changes
  model_space/       the same on the model's grid (MNI affine)

Exit status: 0 written; 2 bad input (a scan that is not a 3D brain T1, an unreadable instruction, an
existing --output_dir without --overwrite, a missing or 2D model); 1 other failure. Nothing is left
half-written.
"""


def _add_generate(sub) -> None:
    gen = sub.add_parser(
        "generate",
        help="futures of your own 3D T1 for an instruction, written on the scan's own grid",
        description=GENERATE_DESCRIPTION,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    gen.add_argument("scan", help="a 3D T1 NIfTI, as it comes off the scanner (any orientation, spacing, skull on/off)")
    gen.add_argument("--instruction", required=True,
                     help="who and how far ahead, e.g. '75-year-old man with AD, 4 years later' (text, never run)")
    gen.add_argument("--output_dir", "--output-dir", dest="output_dir", required=True, help="folder to write")
    gen.add_argument("--overwrite", action="store_true", help="replace a non-empty --output_dir")
    gen.add_argument("--model-dir", default=None,
                     help="folder with model.pt and model_autoencoder.pt (default: the 3D bundle's models/)")
    gen.add_argument("--interval-years", type=_positive_float, default=None, help="interval (wins over the text)")
    gen.add_argument("--age", type=_positive_float, default=None, help="age at the scan (wins over the text)")
    gen.add_argument("--sex", choices=["F", "M"], default=None, help="sex (wins over the text)")
    gen.add_argument("--diagnosis", choices=["CN", "MCI", "AD"], default=None, help="diagnosis (wins over the text)")
    gen.add_argument("--num-samples", type=_positive_int, default=8, help="sampled futures; the band is their mean "
                     "-/+ 2 std, or the calibrated width of the model's band_calibration.json (default 8)")
    gen.add_argument("--steps", type=_positive_int, default=25, help="denoising steps (default 25)")
    gen.add_argument("--scheduler", choices=["ddim", "ddpm", "dpmsolver"], default="ddim",
                     help="sampler: ddim (default), ddpm (all training steps) or dpmsolver (DPM-Solver++ 2M)")
    gen.add_argument("--taper-mm", type=float, default=6.0,
                     help="band outside the brain mask over which the deformation falls to zero (default 6 mm)")
    gen.add_argument("--seed", type=int, default=0, help="seed of the sampling noise")
    gen.add_argument("--threads", type=_positive_int, default=None, help="PyTorch CPU threads (default: all cores)")
    gen.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu", help="torch device")
    gen.add_argument("--quiet", action="store_true", help="no progress lines or bars")


def _run_generate(args) -> dict:
    import logging

    from monai_igg.engines.generate import generate

    if not args.quiet:
        logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s", datefmt="%H:%M:%S")
    if args.threads:
        torch.set_num_threads(args.threads)
    cov = {"interval_years": args.interval_years, "age": args.age, "sex": args.sex, "diagnosis": args.diagnosis}
    return generate(
        args.scan, args.instruction, args.output_dir, model_dir=args.model_dir, covariates=cov,
        num_samples=args.num_samples, num_inference_steps=args.steps, scheduler=args.scheduler,
        taper_mm=args.taper_mm, seed=args.seed, overwrite=args.overwrite, device=args.device,
        progress=not args.quiet,
    )


# The command line reads and writes its NIfTI files with nibabel, the library that MONAI's ``NibabelReader`` and
# ``NibabelWriter`` wrap, and never imports ``monai``: the package's import loads every MONAI submodule, which took
# 19 s on a 2-core machine, where registering a 257 x 221 slice takes about 1 s. The arrays, affines and headers are
# those of MONAI's reader and writer (tests/test_cli_register.py compares them).


def _load_nifti(path: str, name: str, notes: list[str] | None = None):
    """Read a 2D or 3D NIfTI image for ``register``.

    Trailing singleton axes are dropped (a slice stored as ``(X, Y, 1)`` is 2D). A 4D array whose first axis has
    one voxel, ``(1, X, Y, Z)``, is a channel-first volume (a PyTorch / MONAI array saved as it is, its affine the
    volume's): it is read as the 3D volume ``(X, Y, Z)`` with the file's affine, never as a 2D image of ``Z``
    channels.

    Args:
        path: the NIfTI file.
        name: ``"source"`` or ``"target"``, for the messages.
        notes: if given, a line is appended when the channel axis is dropped.

    Returns:
        ``(data, affine)``: the float32 array (intensities scaled by the header's slope and intercept) and the
        float64 4 x 4 affine.

    Raises:
        FileNotFoundError: ``path`` is not a file.
        ValueError: the file is not NIfTI, the image is not 2D or 3D, is empty or has NaN / Inf voxels.
    """
    import nibabel as nib

    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"{name} image not found: {p}")
    try:
        img = nib.load(str(p))
        # dataobj applies the header's scl_slope / scl_inter, as MONAI's reader does
        data = np.asarray(img.dataobj, dtype=np.float32)
        affine = np.asarray(img.affine, dtype=np.float64)
    except Exception as err:  # nibabel raises several types for truncated / corrupt files
        raise ValueError(f"{name} image {p} could not be read as NIfTI: {err}") from err
    stored = tuple(data.shape)
    # 2D images are often stored as (X, Y, 1): drop trailing singleton axes, keep 2 or 3 dims.
    while data.ndim > 2 and data.shape[-1] == 1:
        data = data[..., 0]
    if data.ndim == 4 and data.shape[0] == 1:
        data = data[0]
        if notes is not None:
            notes.append(
                f"{name} image {p} is stored as {stored}: read as the 3D volume {tuple(data.shape)} "
                "(a leading channel axis), with the file's affine."
            )
    if data.ndim not in (2, 3):
        raise ValueError(
            f"{name} image {p} must be 2D or 3D, got shape {stored}: register one volume (X, Y, Z) or slice "
            "(X, Y) at a time."
        )
    if data.size == 0:
        raise ValueError(f"{name} image {p} is empty, shape {data.shape}.")
    if not np.isfinite(data).all():
        raise ValueError(f"{name} image {p} contains {int((~np.isfinite(data)).sum())} NaN/Inf voxels.")
    return data, affine


def _spacing(affine: np.ndarray, dims: int) -> np.ndarray:
    """Voxel sizes of the first ``dims`` axes of a NIfTI affine (the lengths of its columns)."""
    return np.sqrt((np.asarray(affine, dtype=np.float64)[:3, :dims] ** 2).sum(0))


def _check_same_grid(source: str, src_affine: np.ndarray, target: str, tgt_affine: np.ndarray, dims: int) -> str:
    """Refuse a source and a target of different voxel spacings; describe other differences of their affines.

    ``register`` works voxel to voxel and writes the source's affine: a target of another spacing would be
    registered as if its voxels had the source's size.

    Args:
        source: path of the source image, for the message.
        src_affine: its affine.
        target: path of the target image.
        tgt_affine: its affine.
        dims: spatial dimensions of the images (2 or 3).

    Returns:
        ``""`` when the affines agree, else a warning line (another origin or orientation).

    Raises:
        ValueError: the voxel spacings differ (by more than 0.1 %), naming both files and their spacings.
    """
    a, b = _spacing(src_affine, dims), _spacing(tgt_affine, dims)

    def fmt(x: np.ndarray) -> str:
        return "(" + ", ".join(f"{v:.4g}" for v in x) + ") mm"

    if not np.allclose(a, b, rtol=1e-3, atol=1e-6):
        raise ValueError(
            f"source {source} has voxel spacing {fmt(a)} but target {target} has {fmt(b)}: registration "
            "is voxel to voxel, so both images must be on one grid; resample the target onto the source's grid "
            "first (e.g. SimpleITK.Resample or monai.transforms.ResampleToMatch)."
        )
    tol = 1e-3 * float(a.max())
    same = np.allclose(src_affine[:3, :dims], tgt_affine[:3, :dims], rtol=0, atol=tol)
    same = same and np.allclose(src_affine[:3, 3], tgt_affine[:3, 3], rtol=0, atol=10 * tol)
    if same:
        return ""
    return (
        f"target {target} has another origin or orientation than source {source} (the same voxel spacing): "
        "the images were registered voxel to voxel and the outputs carry the source's affine."
    )


def _save_nifti(array: np.ndarray, affine: np.ndarray, path: Path) -> None:
    """A scalar image ``(*S)`` or ``v0`` as a plain ``(*S, D)`` field (components last, voxel units, the CLI's
    documented layout), float32, with the header MONAI's ``NibabelWriter`` gives a scalar image (qform and sform from
    ``affine``). MONAI's writers would treat the trailing component axis of a 2D field as a third spatial axis."""
    import nibabel as nib

    image = nib.Nifti1Image(np.ascontiguousarray(array, dtype=np.float32), affine)
    image.set_qform(affine, code=1)
    image.set_sform(affine, code=1)
    nib.save(image, str(path))


def _overview_png(source, target, warped, detjac, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    def mid(x):
        return x if x.ndim == 2 else x[:, :, x.shape[2] // 2]

    panels = [
        ("source", mid(source), "gray"),
        ("target", mid(target), "gray"),
        ("warped source", mid(warped), "gray"),
        ("|target - source|", np.abs(mid(target) - mid(source)), "magma"),
        ("|target - warped|", np.abs(mid(target) - mid(warped)), "magma"),
        ("DetJac(phi_1)", mid(detjac), "coolwarm"),
    ]
    fig, axes = plt.subplots(1, len(panels), figsize=(3 * len(panels), 3.3))
    vmax = max(float(np.abs(mid(target) - mid(source)).max()), 1e-6)
    for ax, (title, img, cmap) in zip(axes, panels):
        kw = {}
        if cmap == "magma":
            kw = {"vmin": 0, "vmax": vmax}
        if cmap == "coolwarm":
            dev = max(float(np.abs(img - 1).max()), 1e-3)
            kw = {"vmin": 1 - dev, "vmax": 1 + dev}
        im = ax.imshow(np.rot90(img), cmap=cmap, **kw)
        ax.set_title(title, fontsize=9)
        ax.axis("off")
        if cmap == "coolwarm":
            fig.colorbar(im, ax=ax, fraction=0.046)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def _resolve_device(name: str) -> torch.device:
    """``--device`` as a usable ``torch.device``; ``ValueError`` with one line otherwise."""
    try:
        device = torch.device(name)
    except (RuntimeError, ValueError) as err:
        raise ValueError(f"--device {name!r} is not a torch device: {str(err).splitlines()[0]}") from err
    if device.type == "cuda":
        if not torch.cuda.is_available():
            raise ValueError(
                f"--device {name!r}: CUDA is not available here (torch {torch.__version__}); use --device cpu."
            )
        if device.index is not None and device.index >= torch.cuda.device_count():
            raise ValueError(f"--device {name!r}: only {torch.cuda.device_count()} CUDA device(s) are visible.")
    try:  # other backends (mps, xpu, ...) only fail on first use
        torch.zeros(1, device=device)
    except Exception as err:  # the backends raise RuntimeError, AssertionError, NotImplementedError ...
        raise ValueError(f"--device {name!r} cannot be used: {str(err).splitlines()[0]}") from err
    return device


def _check_outputs(out: Path, names: Sequence[str], inputs: dict[str, str]) -> list[Path]:
    """Refuse, before anything is written, outputs that would destroy an input or cannot be files.

    Args:
        out: the ``--out`` directory (may not exist yet).
        names: file names that will be written in ``out``.
        inputs: ``{"source": path, "target": path}`` of the images read.

    Returns:
        the output paths, in the order of ``names``.

    Raises:
        ValueError: ``out`` is an existing non-directory, an output path is an existing directory, or
            an output resolves to (or is a hard link of) an input.
    """
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {out} exists and is not a directory.")
    resolved = {role: Path(p).resolve() for role, p in inputs.items()}
    paths = []
    for name in names:
        path = out / name
        if path.is_dir():
            raise ValueError(f"output {path} is an existing directory; remove it or choose another --out.")
        for role, src in resolved.items():
            same = path.resolve() == src or (path.exists() and src.exists() and os.path.samefile(path, src))
            if same:
                raise ValueError(
                    f"output {path} would overwrite the {role} image {inputs[role]}; choose another --out."
                )
        paths.append(path)
    return paths


def _write_all(writers: dict[Path, Callable[[Path], None]]) -> None:
    """Write every output under a temporary name, then rename all of them into place.

    The temporary names live in the destination folder (``os.replace`` is atomic only within one
    file system) and end with the final name (nibabel and matplotlib pick the format from it). A
    failure at any point removes the temporary files and leaves earlier outputs untouched.
    """
    token = uuid.uuid4().hex[:8]
    staged: list[tuple[Path, Path]] = []
    try:
        for final, write in writers.items():
            tmp = final.with_name(f".{token}.{final.name}")
            staged.append((tmp, final))
            write(tmp)
        for tmp, final in staged:
            os.replace(tmp, final)
    finally:
        for tmp, _ in staged:
            tmp.unlink(missing_ok=True)


class _IterationBar:
    """The progress bar of ``register``: optimiser iterations, summed over the levels and fold retries.

    ``register`` runs one torch optimiser per pyramid level and per fold retry, and reports nothing while it
    runs; the bar reads the optimisers through torch's global step hook while it is entered. Its total is
    ``max_iter`` per level (one more ``max_iter`` for each fold retry that starts); an L-BFGS ``step`` runs several
    iterations (its state's ``n_iter``), an Adam ``step`` one. L-BFGS stops on a convergence test made at the
    start of a ``step``, which may leave the iterations of the last ``step`` uncounted in the result: a ``step`` is
    counted when the next one of the same optimiser ends, and :meth:`finish` sets the count to the result's
    ``sum(iterations)``, the ``iterations`` of ``summary.json``. The bar is drawn before the first, slow
    iteration, with a note of what it does.

    Args:
        max_iter: iterations per level (the resolved ``--max-iter``).
        levels: pyramid levels.
        enabled: False: no bar and no hook.
        compiles: the first iteration compiles (or loads) the CPU kernels; said in the bar until it ends.
    """

    def __init__(self, max_iter: int, levels: int, enabled: bool = True, compiles: bool = False):
        from tqdm.auto import tqdm

        self.max_iter, self.levels, self.enabled = int(max_iter), int(levels), bool(enabled)
        self.bar = tqdm(total=self.max_iter * self.levels, desc="LDDMM", unit="it", disable=not enabled,
                        dynamic_ncols=True)
        first = "first iteration: compiling the CPU kernels on a first run" if compiles else "first iteration"
        self.bar.set_postfix_str(first)
        self._handle = None
        self._current: torch.optim.Optimizer | None = None
        self._runs = 0
        self._seen = self._pending = 0
        self._label = ""

    def __enter__(self) -> _IterationBar:
        if self.enabled:
            from torch.optim.optimizer import register_optimizer_step_post_hook

            self._handle = register_optimizer_step_post_hook(self._step)
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if self._handle is not None:
            self._handle.remove()
            self._handle = None
        self._current = None
        if exc_type is not None:
            self.bar.leave = False  # the error is the one line left on stderr
        self.bar.close()

    def _step(self, opt: torch.optim.Optimizer, args, kwargs) -> None:
        if opt is not self._current:  # the next level or fold retry
            self._current, self._seen, self._pending = opt, 0, 0
            self._runs += 1
            if self._runs > self.levels:
                self.bar.total += self.max_iter
            self._label = (
                f"level {self._runs}/{self.levels}" if self._runs <= self.levels
                else f"fold retry {self._runs - self.levels}"
            )
        postfix = self._label
        if isinstance(opt, torch.optim.LBFGS):
            state = next(iter(opt.state.values()), {})
            n_iter = int(state.get("n_iter", 0))
            done, (self._seen, self._pending) = self._pending, (n_iter, n_iter - self._seen)
            loss = state.get("prev_loss")
            if isinstance(loss, float) and math.isfinite(loss) and loss < 1e6:
                postfix += f", rel. energy {loss:.3g}"
        else:
            done = 1
        self.bar.set_postfix_str(postfix, refresh=False)
        if done:
            self.bar.update(done)
        else:
            self.bar.refresh()

    def finish(self, iterations: int, converged: bool) -> None:
        """Show the result's count of iterations (``summary.json``'s ``iterations``).

        Args:
            iterations: ``sum(result.iterations)``.
            converged: whether the last level or retry converged.
        """
        self.bar.n = int(iterations)
        self.bar.set_postfix_str(f"{self._label or 'done'}, {'converged' if converged else 'not converged'}",
                                 refresh=True)


def _run_register(args) -> dict:
    from monai_igg.geodesic import EnergyDriftWarning, FluidMetric, register

    names = ["v0.nii.gz", "warped.nii.gz", "detjac.nii.gz", "overview.png", "summary.json"]
    if args.demo:
        names += ["source.nii.gz", "target.nii.gz"]
        inputs = {}
    else:
        if not args.source or not args.target:
            raise ValueError("give SOURCE and TARGET NIfTI paths, or --demo")
        inputs = {"source": args.source, "target": args.target}
    out = Path(args.out)
    paths = dict(zip(names, _check_outputs(out, names, inputs)))
    device = _resolve_device(args.device)
    input_notes: list[str] = []
    if args.demo:
        from monai_igg.data import demo_pair

        pair = demo_pair(spatial_dims=2, size=args.demo_size)
        affine = np.asarray(pair["source"].affine, dtype=np.float64)
        source = pair["source"].as_tensor()[0].numpy().astype(np.float32)
        target = pair["target"].as_tensor()[0].numpy().astype(np.float32)
        true_v0 = pair["v0"].numpy()
    else:
        source, affine = _load_nifti(args.source, "source", input_notes)
        target, target_affine = _load_nifti(args.target, "target", input_notes)
        if source.shape != target.shape:
            raise ValueError(
                f"source {args.source} has shape {source.shape} but target {args.target} has shape {target.shape}; "
                "resample both onto one grid first (e.g. monai_igg.transforms affine alignment)."
            )
        moved = _check_same_grid(args.source, affine, args.target, target_affine, source.ndim)
        if moved:
            input_notes.append(moved)
    try:
        out.mkdir(parents=True, exist_ok=True)
        probe = out / f".write_test.{uuid.uuid4().hex[:8]}"
        probe.write_text("")
        probe.unlink()
    except OSError as err:
        raise PermissionError(f"cannot write to output directory {out}: {err}") from err

    scale_lo, scale_hi = 0.0, 1.0
    if not args.no_normalize:
        both = np.concatenate([source.ravel(), target.ravel()])
        scale_lo, scale_hi = float(both.min()), float(np.percentile(both, 99.5))
        if scale_hi <= scale_lo:
            scale_hi = scale_lo + 1.0
    src = torch.from_numpy((source - scale_lo) / (scale_hi - scale_lo))[None, None].to(device)
    tgt = torch.from_numpy((target - scale_lo) / (scale_hi - scale_lo))[None, None].to(device)
    metric = None  # the size rule of monai_igg.geodesic.default_metric
    if any(x is not None for x in (args.alpha, args.gamma, args.power)):
        metric = FluidMetric(
            alpha=3.0 if args.alpha is None else args.alpha,
            gamma=1.0 if args.gamma is None else args.gamma,
            power=3.0 if args.power is None else args.power,
        )
    if args.fold_retries < 0:
        raise ValueError(f"--fold-retries must be >= 0, got {args.fold_retries}")
    optimizer = args.optimizer or ("adam" if args.lr is not None else "lbfgs")
    max_iter = args.max_iter or (100 if optimizer == "lbfgs" else 150)
    bar = _IterationBar(max_iter, args.levels or 1, enabled=not args.quiet, compiles=device.type == "cpu")
    with warnings.catch_warnings(record=True) as caught, bar:
        warnings.simplefilter("always", EnergyDriftWarning)
        res = register(
            src,
            tgt,
            metric,
            num_steps=args.num_steps,
            sigma=args.sigma,
            max_iter=args.max_iter,
            method=args.method,
            lr=args.lr,
            tol=args.tol,
            optimizer=args.optimizer,
            levels=args.levels,
            modes=args.modes,
            courant=args.courant,
            max_steps=args.max_steps,
            fold_retries=args.fold_retries,
            fft_pad=args.fft_pad,
            progress=False,  # the bar above counts the iterations of every level
        )
        bar.finish(sum(res.iterations), res.converged)
    notes = input_notes + [f"folded result registered again: {r}" for r in res.retries]
    for w in caught:  # the diverged-integration warning becomes a summary entry; others go out as usual
        if issubclass(w.category, EnergyDriftWarning):
            notes.append(str(w.message))
        else:
            warnings.showwarning(w.message, w.category, w.filename, w.lineno)
    v0 = res.v0[0].movedim(0, -1).cpu().numpy()  # (*S, D): NIfTI vector convention, components last
    warped = res.warped[0, 0].cpu().numpy() * (scale_hi - scale_lo) + scale_lo
    detjac = res.detjac[0, 0].cpu().numpy()
    if v0.ndim == 3:  # 2D: NIfTI wants (X, Y, Z=1, D) for a vector image
        v0 = v0[:, :, None, :]
    folded_voxels = int((detjac <= 0).sum())
    folded_fraction = folded_voxels / detjac.size
    if folded_voxels:
        notes.append(
            f"{100 * folded_fraction:.2f} % of the voxels are folded (DetJac <= 0, min {float(detjac.min()):.3g}): "
            "phi_1 is not a diffeomorphism; use a smoother metric (larger --alpha / --power), a larger --sigma, "
            "more --num-steps (or a smaller --courant) or more --fold-retries."
        )
    before = float(((src - tgt) ** 2).sum())
    summary = {
        "status": "folded" if folded_voxels else "registered",
        "source": "demo" if args.demo else str(args.source),
        "target": "demo" if args.demo else str(args.target),
        "shape": list(source.shape),
        "iterations": sum(res.iterations),
        "energy_v0": float(res.energy[0]),
        "image_error_before": before,
        "image_error_after": float(res.image_error[0]),
        "image_error_ratio": float(res.image_error[0]) / max(before, 1e-12),
        "detjac_min": float(detjac.min()),
        "detjac_max": float(detjac.max()),
        "folded_fraction": folded_fraction,
        "folded_voxels": folded_voxels,
        "folding_fraction": folded_fraction,  # the name of the first releases, kept for existing readers
        "warnings": notes,
        "metric": res.metric.config(),
        "sigma": args.sigma,
        "lr": args.lr,
        "num_steps": res.num_steps,
        "method": res.method,
        "fft_pad": args.fft_pad,
        "optimizer": optimizer,
        "levels": len(res.iterations) - len(res.retries),
        "modes": list(res.modes),
        "iterations_per_level": res.iterations,
        "converged": res.converged,
        "fold_retries": res.retries,
    }
    if args.demo:
        est = res.v0[0].cpu().numpy()
        summary["v0_relative_error_vs_ground_truth"] = float(np.linalg.norm(est - true_v0) / np.linalg.norm(true_v0))

    writers: dict[Path, Callable[[Path], None]] = {
        paths["v0.nii.gz"]: lambda p: _save_nifti(v0, affine, p),
        paths["warped.nii.gz"]: lambda p: _save_nifti(warped, affine, p),
        paths["detjac.nii.gz"]: lambda p: _save_nifti(detjac, affine, p),
        paths["overview.png"]: lambda p: _overview_png(source, target, warped, detjac, p),
        paths["summary.json"]: lambda p: p.write_text(json.dumps(summary, indent=2)),
    }
    if args.demo:
        writers[paths["source.nii.gz"]] = lambda p: _save_nifti(source, affine, p)
        writers[paths["target.nii.gz"]] = lambda p: _save_nifti(target, affine, p)
    _write_all(writers)
    return summary


def _one_line(err: BaseException) -> str:
    text = str(err).strip().splitlines()
    return text[0] if text else type(err).__name__


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command line; returns the exit status (see the module docstring)."""
    from monai_igg.geodesic import NonFiniteError

    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        if args.command == "register":
            summary = _run_register(args)
            for note in summary["warnings"]:
                print(f"warning: {note}", file=sys.stderr)
            print(
                f"{summary['status']} {summary['source']} -> {summary['target']}: image error x"
                f"{summary['image_error_ratio']:.3f}, DetJac in [{summary['detjac_min']:.3f}, "
                f"{summary['detjac_max']:.3f}], folded {100 * summary['folded_fraction']:.2f} %, outputs in {args.out}"
            )
            if summary["status"] == "folded":
                return EXIT_FOLDED
        elif args.command == "generate":
            summary = _run_generate(args)
            vent = summary["regions"]["ventricles"]
            print(
                f"generated {summary['model']['num_samples']} futures of {args.scan} over "
                f"{summary['frame_times_years'][-1]:g} years: ventricles x{vent['volume_ratio_mean'][-1]:.3f} "
                f"(band {vent['volume_ratio_band'][-1][0]:.3f}-{vent['volume_ratio_band'][-1][1]:.3f}), "
                f"{summary['folding']['scan_grid_folded_voxels']} folded voxels; outputs in {args.output_dir}"
            )
    except NonFiniteError as err:
        option = _OPTION_OF.get(err.parameter or "")
        value = getattr(args, err.parameter, None) if option else None
        hint = f" [option {option} {'auto' if value is None else value}]" if option else ""
        print(f"error: {_one_line(err)}{hint}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except (ValueError, FileNotFoundError, PermissionError) as err:
        print(f"error: {_one_line(err)}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except (OSError, RuntimeError, MemoryError) as err:  # disk full, out of (GPU) memory, backend failures
        print(f"error: {type(err).__name__}: {_one_line(err)}", file=sys.stderr)
        return EXIT_FAILED
    return EXIT_OK


if __name__ == "__main__":
    sys.exit(main())
