"""Raw scan in, futures out on the scan's own grid: the ``generate`` walk of the 3D brain model.

:func:`generate` reads a T1 as it comes off the scanner (any orientation, spacing and field of view, with or
without its skull), preprocesses it (:mod:`.scan_input`), samples geodesic futures of it on the model's grid for
an instruction such as ``"75-year-old man with AD, 4 years later"``, carries every sampled deformation back to
the scan's grid through the affine (:class:`~monai_igg.transforms.native_space.NativeSpaceMap`) and warps the
*original* voxels with it. A 1 mm scan therefore gets 1 mm futures from a model that runs at 3.25 mm, and the
skull, neck and background stay as they were. It writes, on the scan's grid with its header::

    future.nii.gz      frames t = k / T on the 4th axis (frame 0 is the scan itself), the sample nearest the
                       samples' mean
    detjac.nii.gz      DetJac of each frame of that sample (> 1 expansion, <= 0 folding)
    band_low.nii.gz    mean - 2 std of the samples, per frame
    band_high.nii.gz   mean + 2 std of the samples, per frame
    brain_mask.nii.gz  the atlas brain mask carried to the scan
    summary.json       instruction, covariates, the transforms, folding, regional volume changes
    model_space/       template, future, DetJac and band on the model's grid (MNI affine)

All of it is written into a hidden folder beside ``output_dir`` and renamed onto it when complete, so a failed
run leaves nothing half-written; an existing ``output_dir`` is replaced only with ``overwrite``.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import os
import shutil
import time
import uuid
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

import nibabel as nib
import numpy as np
import torch

from .scan_input import Scan, ScanInputError, load_scan, prepare_scan

if TYPE_CHECKING:
    from monai_igg.metrics.calibration import BandCalibration

__all__ = ["generate", "GenerateError", "ScanInputError", "resolve_instruction", "default_model_dir", "is_native_scan",
           "REGIONS"]

logger = logging.getLogger("monai_igg.generate")

#: regions whose volume change ``summary.json`` reports: template map keys of :func:`load_template`
REGIONS = {"ventricles": "ventricles", "grey_matter": "gm"}
OUTPUT_FILES = ("future.nii.gz", "detjac.nii.gz", "band_low.nii.gz", "band_high.nii.gz", "brain_mask.nii.gz",
                "summary.json")


class GenerateError(ValueError):
    """A request that ``generate`` cannot serve (instruction, model, output folder); the message says why."""


def default_model_dir() -> Path:
    """The 3D bundle's ``models/`` folder of a source checkout (``bundles/igg_brain_mri_3d/models``)."""
    return Path(__file__).resolve().parents[2] / "bundles" / "igg_brain_mri_3d" / "models"


def is_native_scan(template: str | Path | None, image_shape) -> bool:
    """Whether a bundle's ``--template`` is a scan on its own grid (to be preprocessed and written back there)
    rather than a volume already on the model's grid.

    Args:
        template: the ``--template`` path, or None.
        image_shape: the model's grid.

    Returns:
        True when ``template`` is a NIfTI file whose spatial shape is not ``image_shape``.
    """
    if template is None:
        return False
    path = Path(template)
    if not path.is_file() or not path.name.endswith((".nii", ".nii.gz")):
        return False
    try:
        shape = tuple(int(s) for s in nib.load(str(path)).shape)
    except Exception:  # unreadable: generate's own checks name the problem
        return True
    while len(shape) > 3 and shape[-1] == 1:
        shape = shape[:-1]
    return shape != tuple(int(s) for s in image_shape)


def resolve_instruction(instruction: str, covariates: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """Covariates of a typed instruction (explicit ``covariates`` win), checked.

    Args:
        instruction: free text, e.g. ``"72-year-old woman with MCI, follow-up after 3 years"``.
        covariates: explicit values (``age``, ``sex``, ``diagnosis``, ``interval_years``; None = not given).

    Returns:
        dict of the covariates the instruction and the flags set.

    Raises:
        GenerateError: an instruction the parser cannot read, or no interval (a future needs one).
    """
    import warnings

    from monai_igg.transforms.instruction_parser import merge_covariates, parse_instruction

    if not isinstance(instruction, str) or not instruction.strip():
        raise GenerateError("--instruction is empty; say who and how far ahead, e.g. '75-year-old man with AD, "
                            "4 years later'.")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the parser's own warning says what the error below says
        parsed = parse_instruction(instruction, task="brain")
    given = {k: v for k, v in dict(covariates or {}).items() if v is not None}
    cov = merge_covariates(parsed, given)
    if not parsed and not given:
        raise GenerateError(
            f"could not read the instruction {instruction!r}: it names no age ('75-year-old'), sex ('man', "
            "'female'), diagnosis (CN, MCI, AD) or interval ('4 years later'); e.g. '75-year-old man with AD, 4 "
            "years later'."
        )
    if cov.get("interval_years") is None:
        raise GenerateError(
            f"the instruction {instruction!r} gives no interval: say how far ahead ('in 3 years', 'follow-up "
            "after 18 months') or pass --interval-years."
        )
    interval = float(cov["interval_years"])
    if not math.isfinite(interval) or interval <= 0 or interval > 30:
        raise GenerateError(f"interval {cov['interval_years']!r} years is not a follow-up interval (0 < years <= 30).")
    if cov.get("age") is not None:
        age = float(cov["age"])
        if not math.isfinite(age) or not 18 <= age <= 110:
            raise GenerateError(f"age {cov['age']!r} is outside the adult range the model covers (18-110 years).")
    return cov


def _load_models(model_dir: Path, device: torch.device):
    from monai_igg.engines.stage1 import load_autoencoder
    from monai_igg.engines.stage2 import load_diffusion

    files = {"autoencoder": model_dir / "model_autoencoder.pt", "diffusion": model_dir / "model.pt"}
    missing = [str(p) for p in files.values() if not p.is_file()]
    if missing:
        raise GenerateError(f"no trained 3D model in '{model_dir}': missing {missing}; pass --model-dir with "
                            "model.pt and model_autoencoder.pt (the 3D bundle's models/ folder).")
    ae = load_autoencoder(files["autoencoder"], map_location=device).eval()
    diff = load_diffusion(files["diffusion"], map_location=device).eval()
    if int(ae.spatial_dims) != 3 or len(diff.image_shape) != 3:
        raise GenerateError(
            f"the model in '{model_dir}' is {ae.spatial_dims}D (images {tuple(diff.image_shape)}); a 3D scan needs "
            "the 3D brain model (bundles/igg_brain_mri_3d/models)."
        )
    return ae, diff


def _shown(path: Path) -> str:
    """``path`` as a user reads it in a log line: relative to the working folder when it lies below it."""
    try:
        return os.path.relpath(path)
    except ValueError:  # another drive (Windows)
        return str(path)


def _nifti(data: np.ndarray, affine: np.ndarray, header: Any = None) -> nib.Nifti1Image:
    """float32 NIfTI with ``header``'s geometry and codes kept (scaling reset: the values are float)."""
    hdr = header.copy() if header is not None else None
    img = nib.Nifti1Image(np.asarray(data, np.float32), affine, header=hdr)
    img.header.set_data_dtype(np.float32)
    img.header.set_slope_inter(1.0, 0.0)
    if header is None:
        img.set_qform(affine, code=4)  # MNI space
        img.set_sform(affine, code=4)
    return img


def _frames_last(x: np.ndarray) -> np.ndarray:
    """``(F, X, Y, Z)`` -> ``(X, Y, Z, F)``: NIfTI puts time on the 4th axis."""
    return np.moveaxis(np.asarray(x), 0, -1)


def _staging(output_dir: Path, overwrite: bool) -> Path:
    if output_dir.exists() and not output_dir.is_dir():
        raise GenerateError(f"--output_dir '{output_dir}' is a file, not a folder.")
    if output_dir.is_dir() and any(output_dir.iterdir()) and not overwrite:
        raise GenerateError(f"--output_dir '{output_dir}' exists and is not empty; pass --overwrite to replace it, "
                            "or choose a new folder.")
    output_dir.parent.mkdir(parents=True, exist_ok=True)
    if not os.access(output_dir.parent, os.W_OK):
        raise GenerateError(f"cannot write into '{output_dir.parent}'.")
    return output_dir.parent / f".{output_dir.name}.partial-{uuid.uuid4().hex[:8]}"


def _commit(staging: Path, output_dir: Path) -> None:
    """Put the complete staging folder where ``output_dir`` is (the old one removed only now)."""
    if output_dir.exists():
        old = output_dir.parent / f".{output_dir.name}.old-{uuid.uuid4().hex[:8]}"
        os.replace(output_dir, old)
        os.replace(staging, output_dir)
        shutil.rmtree(old, ignore_errors=True)
    else:
        os.replace(staging, output_dir)


def _regional_changes(detjac: torch.Tensor, shape: tuple, scale: float, template_box: Mapping | None) -> dict:
    """Volume of each region at baseline (mL, on the scan) and its ratio per frame over the samples."""
    from monai_igg.data.template import load_template

    maps = load_template(3, size=shape, keys=tuple(REGIONS.values()), **dict(template_box or {}))
    voxel_mm3 = float(abs(np.linalg.det(maps[REGIONS["ventricles"]].affine.numpy()[:3, :3])))
    out = {}
    for name, key in REGIONS.items():
        p = maps[key].as_tensor()[0].to(detjac.dtype)
        ratio = (detjac[:, :, 0] * p).flatten(2).sum(-1) / p.sum()  # (samples, frames)
        mean, std = ratio.mean(0), ratio.std(0) if ratio.shape[0] > 1 else torch.zeros_like(ratio[0])
        out[name] = {
            "baseline_volume_ml": round(float(p.sum()) * voxel_mm3 * scale**3 / 1000.0, 2),
            "volume_ratio_mean": [round(float(v), 4) for v in mean],
            "volume_ratio_band": [[round(float(m - 2 * s), 4), round(float(m + 2 * s), 4)] for m, s in zip(mean, std)],
        }
    return out


def _intensity_scale(scan: np.ndarray, brain_mask: np.ndarray, model_image: np.ndarray) -> float:
    """Scan intensities per model-grid intensity: the ratio of the 99th percentiles inside the brain (the
    model image is the histogram-matched brain in [0, 1])."""
    inside = np.asarray(scan)[brain_mask]
    model = np.asarray(model_image)[np.asarray(model_image) > 0.05]
    if inside.size == 0 or model.size == 0:
        return 1.0
    denominator = float(np.percentile(model, 99))
    return float(np.percentile(inside, 99)) / denominator if denominator > 0 else 1.0


def _band_calibration(model_dir: Path) -> BandCalibration | None:
    """The model's band calibration (``band_calibration.json`` beside the weights), or None with a log line."""
    from monai_igg.metrics.calibration import BandCalibration

    path = model_dir / "band_calibration.json"
    if not path.is_file():
        logger.info("no band_calibration.json in %s: the band is the raw mean -/+ 2 sd of the samples",
                    _shown(model_dir))
        return None
    return BandCalibration.load(path)


def _band_summary(calibration: BandCalibration | None, width: float, num_samples: int, images: torch.Tensor,
                  model_image: np.ndarray) -> dict:
    """How the band was made and how far apart the samples are (the last frame, in the brain, model grid)."""
    inside = torch.from_numpy(np.asarray(model_image[0]) > 0.05)
    last = images[:, -1][:, inside].double()  # (N, voxels)
    spread = float((2.0 * last.var(0, unbiased=True)).mean().sqrt()) if last.shape[0] > 1 else 0.0
    if calibration is not None:
        raw = calibration.raw_coverage[1] if len(calibration.raw_coverage) > 1 else float("nan")
        line = (f"mean -/+ {width:.2f} x sqrt(sd^2 + {calibration.floor:.3g}^2) of {num_samples} samples: the band "
                f"that covered 95.4 % of the follow-ups of {calibration.num_pairs} validation pairs (mean -/+ 2 sd "
                f"covered {raw:.2f} there)")
    else:
        line = f"mean -/+ 2 sd of {num_samples} samples, not calibrated (no band_calibration.json with the model)"
    return {"summary": line, "half_width": round(width, 4), "calibrated": calibration is not None,
            "floor": calibration.floor if calibration is not None else 0.0,
            "sample_spread_rms": round(spread, 6),
            "calibration": calibration.to_dict() if calibration is not None else None}


def generate(
    scan: str | Path,
    instruction: str,
    output_dir: str | Path,
    model_dir: str | Path | None = None,
    covariates: Mapping[str, Any] | None = None,
    num_samples: int = 8,
    num_inference_steps: int = 25,
    scheduler: str = "ddim",
    image_scale: float = 1.0,
    text_scale: float = 1.0,
    text_encoder: str = "minilm",
    taper_mm: float = 6.0,
    seed: int = 0,
    overwrite: bool = False,
    device: str | torch.device = "cpu",
    progress: bool = True,
    template_box: Mapping[str, Any] | None = None,
) -> dict:
    """Sample futures of one raw T1 for one instruction and write them on the scan's own grid.

    Args:
        scan: a 3D NIfTI T1 (any orientation, spacing, field of view; skull on or off).
        instruction: e.g. ``"75-year-old man with AD, 4 years later"``; its covariates are parsed from it.
        output_dir: the folder to write (see the module docstring).
        model_dir: folder with the 3D model's ``model.pt`` and ``model_autoencoder.pt`` (default: the 3D bundle's).
        covariates: explicit covariates that win over the parsed ones.
        num_samples: sampled futures (the band is their mean -/+ 2 std, or the width of the model's
            ``band_calibration.json`` where it has one).
        num_inference_steps, scheduler, image_scale, text_scale: sampling settings (:class:`IGGSampler`).
        text_encoder: ``"minilm"`` (the bundles' encoder) or ``"none"``.
        taper_mm: band outside the brain mask over which the deformation falls to zero.
        seed: seed of the sampling noise.
        overwrite: replace a non-empty ``output_dir``.
        device: where the model runs.
        progress: progress bars.
        template_box: how the model's grid was cut from the embedded template (:func:`~monai_igg.data.load_template`'s
            ``field_of_view_mm``, ``box_centre``), as the model's training data were; None: the whole 208 mm cube.

    Returns:
        the ``summary.json`` content.

    Raises:
        FileNotFoundError: no such scan.
        ScanInputError: a scan that cannot be a brain T1 (the message says which check it failed).
        GenerateError: an unreadable instruction, a missing or 2D model, an existing ``output_dir``.
    """
    from tqdm.auto import tqdm

    from monai_igg.data.template import load_template
    from monai_igg.engines.inference import build_text_encoder
    from monai_igg.engines.sample_results import RunningMoments
    from monai_igg.engines.sampler import IGGSampler
    from monai_igg.networks.schedulers import build_scheduler
    from monai_igg.transforms.native_space import NativeSpaceMap

    start = time.perf_counter()
    if isinstance(num_samples, bool) or not isinstance(num_samples, int) or num_samples < 2:
        raise GenerateError(f"--num-samples must be an integer >= 2 (the band needs a spread), got {num_samples!r}.")
    output_dir = Path(output_dir)
    cov = resolve_instruction(instruction, covariates)  # text first: nothing else runs on a bad request
    staging = _staging(output_dir, overwrite)
    raw: Scan = load_scan(scan)  # the scan's own checks run before any model is loaded
    device = torch.device(device)
    model_dir = Path(model_dir) if model_dir is not None else default_model_dir()
    t = time.perf_counter()
    ae, diff = _load_models(model_dir, device)
    grid = "x".join(map(str, diff.image_shape))
    logger.info("loaded the 3D model from %s (%s grid): %.1f s", _shown(model_dir), grid, time.perf_counter() - t)
    model_shape = tuple(int(s) for s in diff.image_shape)
    logger.info("scan %s: %s voxels of %s mm, %s", raw.path, "x".join(map(str, raw.data.shape)),
                "x".join(f"{s:.2f}" for s in raw.spacing), "".join(nib.aff2axcodes(raw.affine)))
    template_box = {k: v for k, v in dict(template_box or {}).items() if v is not None}
    prepared = prepare_scan(raw, model_shape, random_seed=seed, template_box=template_box)

    t = time.perf_counter()
    enc = build_text_encoder(text_encoder, device=device)
    sched = build_scheduler(scheduler, diff.num_train_timesteps, diff.schedule, prediction_type=diff.prediction_type)
    calibration = _band_calibration(model_dir)
    sampler = IGGSampler(ae, diff, enc, scheduler=sched, device=device, progress=progress, calibration=calibration)
    gen = torch.Generator(device=device).manual_seed(int(seed))
    template = torch.from_numpy(prepared.model_image).to(device)
    res = sampler.sample(template, instruction if enc is not None else None, [cov], num_samples=num_samples,
                         num_inference_steps=num_inference_steps, image_scale=image_scale, text_scale=text_scale,
                         generator=gen)
    logger.info("sampled %d futures on the model grid: %.1f s", num_samples, time.perf_counter() - t)

    images = res.images[:, :, 0].float().cpu()  # (N, F, *model)
    mean_last = images[:, -1].mean(0)
    medoid = int(((images[:, -1] - mean_last) ** 2).flatten(1).sum(1).argmin())

    t = time.perf_counter()
    model_affine = load_template(3, size=model_shape, keys=("image",), **template_box)["image"].affine.numpy()
    nmap = NativeSpaceMap(raw.data.shape, raw.affine, model_shape, model_affine, prepared.world_to_template,
                          prepared.brain_mask, taper_mm=taper_mm)
    frames = images.shape[1]
    moments = RunningMoments()  # the sampler's streaming mean / variance, over the samples' scan-grid frames
    future = None
    for s in tqdm(range(num_samples), desc="futures on the scan grid", total=num_samples, disable=not progress):
        x = nmap.warp_values(raw.data, nmap.carry(res.phi_inv[s, 1:].cpu()))  # (F-1, n)
        moments.update(x[None])
        if s == medoid:
            future = x
    assert moments.mean is not None and future is not None
    mean, std = moments.mean.float(), moments.variance().sqrt().float()

    def dense(values: torch.Tensor) -> np.ndarray:
        return np.concatenate([raw.data[None].astype(np.float32), nmap.fill(raw.data, values)])

    native_future = dense(future)
    if calibration is not None:
        # the floor is in the model grid's [0, 1] intensities; the scan's own voxels have the scanner's scale
        scale = _intensity_scale(raw.data, prepared.brain_mask, prepared.model_image)
        native_cal = dataclasses.replace(calibration, floor=calibration.floor * scale)
        low, high = native_cal.bounds(mean, std, 2.0, num_samples)
    else:
        low, high = sampler.band_bounds(mean, std, num_samples)
    native_low, native_high = dense(low), dense(high)
    detjac = nmap.jacobian_determinant(nmap.carry(res.phi[medoid].cpu()))
    native_folded = int((detjac <= 0).sum())
    logger.info("carried %d futures to the scan grid (%s voxels move): %.1f s", num_samples, f"{nmap.moving.size:,}",
                time.perf_counter() - t)

    scale = float(abs(np.linalg.det(prepared.world_to_template[:3, :3])) ** (-1.0 / 3.0))
    interval = float(cov["interval_years"])
    summary = {
        "scan": str(Path(raw.path).resolve()),
        "instruction": instruction,
        "covariates": {k: (float(v) if isinstance(v, (int, float)) and not isinstance(v, bool) else v)
                       for k, v in cov.items()},
        "model": {"dir": str(model_dir.resolve()), "grid": list(model_shape),
                  "voxel_mm": round(float(np.linalg.norm(model_affine[:3, 0])), 3), "frames": frames,
                  "sampler": scheduler, "num_inference_steps": num_inference_steps, "num_samples": num_samples,
                  "image_scale": image_scale, "text_scale": text_scale, "seed": seed, "template_box": template_box},
        "frame_times_years": [round(interval * k / (frames - 1), 4) for k in range(frames)],
        "future_sample": medoid,
        "preprocessing": prepared.steps,
        "affine_fit": prepared.fit,
        "scan_voxel_to_model_voxel": nmap.matrix.tolist(),
        "deformed_region": {"brain_mask_voxels": int(prepared.brain_mask.sum()), "taper_mm": taper_mm,
                            "moving_voxels": int(nmap.moving.size)},
        "folding": {"model_space_fraction_per_sample": [round(float(f), 6) for f in res.folding_fraction],
                    "scan_grid_folded_voxels": native_folded,
                    "scan_grid_detjac_range": [round(float(detjac.min()), 4), round(float(detjac.max()), 4)]},
        "band": _band_summary(calibration, sampler.band_half_width(), num_samples, images, prepared.model_image),
        "regions": _regional_changes(res.detjac.float().cpu(), model_shape, scale, template_box),
        "outputs": list(OUTPUT_FILES) + ["model_space/"],
    }

    t = time.perf_counter()
    try:
        staging.mkdir()
        nib.save(_nifti(_frames_last(native_future), raw.affine, raw.header), str(staging / "future.nii.gz"))
        nib.save(_nifti(_frames_last(detjac), raw.affine, raw.header), str(staging / "detjac.nii.gz"))
        nib.save(_nifti(_frames_last(native_low), raw.affine, raw.header), str(staging / "band_low.nii.gz"))
        nib.save(_nifti(_frames_last(native_high), raw.affine, raw.header), str(staging / "band_high.nii.gz"))
        nib.save(_nifti(prepared.brain_mask.astype(np.float32), raw.affine, raw.header),
                 str(staging / "brain_mask.nii.gz"))
        ms = staging / "model_space"
        ms.mkdir()
        band_mean, band_std = images.mean(0), images.std(0)
        nib.save(_nifti(prepared.model_image[0], model_affine), str(ms / "template.nii.gz"))
        nib.save(_nifti(_frames_last(images[medoid].numpy()), model_affine), str(ms / "future.nii.gz"))
        nib.save(_nifti(_frames_last(res.detjac[medoid, :, 0].float().cpu().numpy()), model_affine),
                 str(ms / "detjac.nii.gz"))
        model_low, model_high = sampler.band_bounds(band_mean, band_std, num_samples)
        nib.save(_nifti(_frames_last(model_low.numpy()), model_affine), str(ms / "band_low.nii.gz"))
        nib.save(_nifti(_frames_last(model_high.numpy()), model_affine), str(ms / "band_high.nii.gz"))
        summary["seconds"] = round(time.perf_counter() - start, 1)
        (staging / "summary.json").write_text(json.dumps(summary, indent=2))
        _commit(staging, output_dir)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    logger.info("wrote %s: %.1f s (%.1f s in all)", output_dir, time.perf_counter() - t, time.perf_counter() - start)
    return summary

