"""The bundles' ``evaluate``: geodesic, generation and dose-response evaluators, and the report."""

from __future__ import annotations

import json
import logging
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import torch
from monai.config import PathLike
from monai.metrics import SSIMMetric
from monai.utils import convert_to_tensor
from torch import nn

from monai_igg.engines.checks import check_output_dir
from monai_igg.engines.sampler import IGGSampler
from monai_igg.evaluation.band import calibrate_band
from monai_igg.evaluation.dose import evaluate_dose_response
from monai_igg.evaluation.generation import evaluate_generation
from monai_igg.evaluation.geodesic import evaluate_geodesic
from monai_igg.evaluation.report import write_report
from monai_igg.metrics import BandCalibration, plot_band_reliability

__all__ = ["evaluate_igg", "held_out_pairs", "ssim_metric"]

logger = logging.getLogger(__name__)


def held_out_pairs(datalist: PathLike, data_list_key: str = "test", task: str = "brain",
                   max_pairs: int | None = None) -> list[dict[str, Any]]:
    """The items (images and ground truth) of a datalist split.

    Raises:
        ValueError: an empty split, naming the datalist and the split.
    """
    from monai_igg.data import LongitudinalDataset

    ds = LongitudinalDataset(datalist, data_list_key=data_list_key, task=task, load_ground_truth=True)
    items = [ds[i] for i in range(len(ds) if max_pairs is None else min(len(ds), int(max_pairs)))]
    if not items:
        raise ValueError(f"datalist '{datalist}' has no {data_list_key!r} pairs to evaluate.")
    return items


def ssim_metric(spatial_shape: Sequence[int], win_size: int = 7, data_range: float = 1.0) -> SSIMMetric:
    """MONAI ``SSIMMetric`` (``reduction="none"``) whose window is odd and fits the image."""
    win = max(3, min(int(win_size), *spatial_shape))
    win -= 1 - win % 2
    return SSIMMetric(spatial_dims=len(spatial_shape), data_range=data_range, win_size=win, reduction="none")


def evaluate_igg(
    autoencoder: nn.Module,
    diffusion: nn.Module,
    datalist: PathLike,
    output_dir: PathLike,
    text_encoder: Any = None,
    data_list_key: str = "test",
    task: str = "brain",
    device: Any = "cpu",
    scheduler: Any = None,
    num_samples: int = 8,
    num_inference_steps: int | None = 50,
    image_scale: float = 1.0,
    text_scale: float = 1.0,
    batch_size: int = 16,
    max_pairs: int | None = None,
    ssim_win_size: int = 7,
    data_range: float = 1.0,
    shooting_method: str = "rk4",
    dose_covariate: str = "interval_years",
    dose_values: Sequence[float] = (0.5, 1.0, 2.0, 3.0, 4.0, 5.0),
    dose_groups: Mapping[str, Sequence[Any]] | None = None,
    dose_region: str = "ventricles",
    dose_samples: int = 4,
    max_templates: int | None = None,
    seed: int = 0,
    plot: bool = True,
    calibration_split: str | None = "validation",
    calibration_file: PathLike | None = None,
    progress: bool = True,
) -> dict[str, Any]:
    """Evaluate a trained IGG model on the held-out pairs; write ``report.json`` and ``report.md``.

    1. **Geodesic error** (stage 1, :func:`~monai_igg.evaluation.evaluate_geodesic`).
    2. **Generation** (stage 2, :func:`~monai_igg.evaluation.evaluate_generation`): ``num_samples`` sequences
       per pair with its real instruction and covariates, SSIM against the real follow-up beside the
       template's, folding, and the sampled regional change against the truth.
    2b. **The band** of the sampled futures: a :class:`~monai_igg.metrics.BandCalibration` is fit on the
       ``calibration_split`` pairs (:func:`~monai_igg.evaluation.band.calibrate_band`) and the held-out pairs'
       band is scored raw and calibrated, with the samples' diversity; ``band_reliability.png`` shows both.
    3. **Dose-response** (:func:`~monai_igg.evaluation.evaluate_dose_response`) over ``dose_values`` of
       ``dose_covariate`` per group (e.g. diagnosis CN / AD), ``dose_samples`` sequences per cell.

    Args:
        autoencoder, diffusion, text_encoder: the trained models.
        datalist, data_list_key, task: the held-out pairs (with targets).
        output_dir: report folder.
        device, scheduler, num_inference_steps, image_scale, text_scale, batch_size: sampling settings.
        num_samples: samples per pair for the generation metrics.
        max_pairs: evaluate the first N pairs (None: all).
        ssim_win_size, data_range: SSIM settings (the window shrinks to fit small images).
        shooting_method: EPDiff integrator of the numerical reference.
        dose_covariate, dose_values, dose_groups, dose_region, dose_samples, max_templates: dose-response.
        seed: sampling seed.
        plot: also write ``geodesic_error.png``, ``dose_response.png`` and ``band_reliability.png``.
        calibration_split: the split the band is calibrated on (only ``"validation"``; None: no calibration,
            and a datalist without that split gets none, with a log line).
        calibration_file: also write the calibration there (e.g. beside the weights, where inference finds it);
            it is always written to ``output_dir/band_calibration.json``.
        progress: a progress bar over the denoising steps of every sampled batch (the phases are logged either
            way): a 3D evaluation samples for tens of minutes on a CPU.

    Returns:
        the report dict (also in ``report.json``).

    Raises:
        ValueError: an empty split.
    """
    device = torch.device(device)
    out_dir = Path(check_output_dir(output_dir))
    items = held_out_pairs(datalist, data_list_key, task, max_pairs)
    plain = lambda x: convert_to_tensor(x, device=device, dtype=torch.float32, track_meta=False)  # noqa: E731
    src = torch.stack([plain(i["source"]) for i in items])
    tgt = torch.stack([plain(i["target"]) for i in items])
    ssim = ssim_metric(src.shape[2:], ssim_win_size, data_range)
    ae = autoencoder.to(device).eval()
    diffusion = diffusion.to(device).eval()
    report: dict[str, Any] = {
        "datalist": str(datalist),
        "split": data_list_key,
        "task": task,
        "pairs": len(items),
        "image_shape": list(src.shape[2:]),
        "device": str(device),
    }
    logger.info("evaluate: stage-1 geodesic error on %d %s pairs", len(items), data_list_key)
    report["geodesic"] = evaluate_geodesic(
        ae, src, tgt, items, ssim=ssim, batch_size=batch_size, shooting_method=shooting_method,
        plot_path=out_dir / "geodesic_error.png" if plot else None,
    )
    sampler = IGGSampler(ae, diffusion, text_encoder, scheduler=scheduler, device=device, progress=bool(progress))
    kw = dict(image_scale=image_scale, text_scale=text_scale, num_inference_steps=num_inference_steps,
              batch_size=batch_size)
    calibration = None
    if calibration_split is not None and num_samples >= 2:
        calibration = _fit_calibration(sampler, datalist, calibration_split, task, text_encoder is not None,
                                       num_samples, max_pairs, device, plain, seed, kw)
        if calibration is not None:
            calibration.save(out_dir / "band_calibration.json")
            if calibration_file is not None:
                calibration.save(calibration_file)
    logger.info("evaluate: sampling %d %s pairs x %d samples (%s inference steps)", len(items), data_list_key,
                num_samples, num_inference_steps)
    report["generation"] = evaluate_generation(
        sampler, src, tgt, items, ssim, task=task, use_text=text_encoder is not None, num_samples=num_samples,
        region=dose_region, generator=torch.Generator(device=device).manual_seed(seed), calibration=calibration,
        **kw,
    )
    report["band"] = report["generation"].pop("band", None)
    if plot and report["band"] is not None:
        curves = {"raw": report["band"]["raw"]}
        if report["band"]["calibrated"] is not None:
            curves["calibrated (validation fit)"] = report["band"]["calibrated"]
        plot_band_reliability(curves, out_dir / "band_reliability.png",
                              title=f"band of the sampled futures, K = {num_samples}")
    ranges = diffusion.training_ranges() if hasattr(diffusion, "training_ranges") else {}
    logger.info("evaluate: dose-response over %s = %s, %d samples per cell", dose_covariate, list(dose_values),
                dose_samples)
    report["dose_response"] = evaluate_dose_response(
        sampler, items, task=task, text_encoder=text_encoder, datalist=datalist, dose_covariate=dose_covariate,
        dose_values=dose_values, dose_groups=dose_groups, dose_region=dose_region, dose_samples=dose_samples,
        max_templates=max_templates, seed=seed, training_range=ranges.get(dose_covariate),
        plot_path=out_dir / "dose_response.png" if plot else None, **kw,
    )
    write_report(report, out_dir)
    return report


def _fit_calibration(sampler: Any, datalist: PathLike, split: str, task: str, use_text: bool, num_samples: int,
                     max_pairs: int | None, device: torch.device, plain: Any, seed: int,
                     kw: Mapping[str, Any]) -> BandCalibration | None:
    if not json.loads(Path(datalist).read_text(encoding="utf-8")).get(split):
        logger.info("datalist %s has no %r pairs: the band stays uncalibrated", datalist, split)
        return None
    items = held_out_pairs(datalist, split, task, max_pairs)
    logger.info("calibrating the band on %d %s pairs (%d samples each)", len(items), split, num_samples)
    src = torch.stack([plain(i["source"]) for i in items])
    tgt = torch.stack([plain(i["target"]) for i in items])
    # another seed than the test's: the calibration must not share the test samples' noise
    gen = torch.Generator(device=device).manual_seed(seed + 7919)
    return calibrate_band(sampler, src, tgt, items, task=task, use_text=use_text, num_samples=num_samples,
                          generator=gen, split=split, **kw)

