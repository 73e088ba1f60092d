"""Stage-2 evaluation: sampled follow-ups against the real ones, folding, and the sampled regional change."""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np
import torch

from monai_igg.evaluation.band import band_report
from monai_igg.evaluation.dose import region_expansion, region_map, spearman
from monai_igg.networks.covariates import covariate_keys

__all__ = ["evaluate_generation"]


def evaluate_generation(
    sampler: Any,
    source: torch.Tensor,
    target: torch.Tensor,
    items: Sequence[Mapping[str, Any]],
    ssim: Callable[[torch.Tensor, torch.Tensor], torch.Tensor],
    task: str = "brain",
    use_text: bool = True,
    num_samples: int = 8,
    region: str = "ventricles",
    generator: torch.Generator | None = None,
    calibration: Any = None,
    **sample_kwargs: Any,
) -> dict[str, Any]:
    """Sample ``num_samples`` sequences per held-out pair with the pair's own instruction and covariates.

    Reported: SSIM of the mean last frame and of each sample against the real follow-up, beside the SSIM of
    the template itself (the no-change baseline); the fraction of samples without a folded voxel and the
    DetJac range; and, where the items have ``region`` maps for source and target, the sampled response of the
    region (mean DetJac of ``phi_1`` over it) against its true volume ratio.

    Args:
        sampler: an :class:`~monai_igg.engines.sampler.IGGSampler`.
        source, target: ``(N, C, *S)`` held-out pairs on the sampler's device.
        items: the N dataset items (``text`` and covariate keys; region maps).
        ssim: a MONAI ``SSIMMetric`` with ``reduction="none"``.
        task: ``"brain"`` or ``"plant"`` (the covariate keys).
        use_text: pass the instructions (False: the null text; covariate tokens still apply).
        num_samples: samples per pair.
        region: ``"ventricles"`` (brain) or ``"foreground"`` (plant).
        generator: RNG of the sampling device.
        calibration: the validation split's :class:`~monai_igg.metrics.BandCalibration` (None: the band is
            scored raw only).
        sample_kwargs: further :meth:`IGGSampler.sample` arguments (guidance scales, steps, batch size).

    Returns:
        ``{"samples_per_pair", "ssim_mean_sample", "ssim_per_sample", "ssim_template",
        "fraction_samples_without_folding", "detjac_min", "detjac_max"[, "band"][, "region_response"]}``;
        ``band`` (for ``num_samples >= 2``): :func:`~monai_igg.evaluation.band.band_report` of the sampled
        futures against the follow-ups.
    """
    keys = covariate_keys(task)
    texts = [str(i.get("text") or "") for i in items] if use_text else None
    covs = [{k: i[k] for k in keys if i.get(k) is not None} for i in items]
    if getattr(sampler.diffusion, "covariate_embedding", None) is None:
        covs = None  # a model trained without covariate tokens
    res = sampler.sample(source, texts, covs, num_samples=num_samples, generator=generator, **sample_kwargs)
    last = res.images[:, -1]
    mean_last = last.reshape(len(items), num_samples, *last.shape[1:]).mean(1)
    folded = res.folding_fraction > 0
    report: dict[str, Any] = {
        "samples_per_pair": num_samples,
        "ssim_mean_sample": float(ssim(mean_last, target).reshape(-1).mean()),
        "ssim_per_sample": float(ssim(last, target[res.template_index]).reshape(-1).mean()),
        "ssim_template": float(ssim(source, target).reshape(-1).mean()),
        "fraction_samples_without_folding": float(1.0 - folded.float().mean()),
        "detjac_min": float(res.detjac.min()),
        "detjac_max": float(res.detjac.max()),
    }
    if num_samples >= 2:
        futures = last.reshape(len(items), num_samples, *last.shape[1:]).clamp(0, 1)
        report["band"] = band_report(futures, source, target, task=task, calibration=calibration)
    sampled, truth = [], []
    for j, item in enumerate(items):
        r_s = region_map(item, region, task, "source")
        r_t = region_map(item, region, task, "target")
        if r_s is None or r_t is None or float(r_s.sum()) <= 0:
            continue
        rows = res.template_index == j
        weights = r_s.to(res.detjac.device)[None].expand(int(rows.sum()), *r_s.shape)
        resp = region_expansion(res.detjac[rows, -1], weights)
        sampled.append(float(resp.mean()))
        truth.append(float(r_t.sum() / r_s.sum()))
    if sampled:
        report["region_response"] = {
            "region": region,
            "sampled_mean": float(np.mean(sampled)),
            "ground_truth_mean": float(np.mean(truth)),
            "mean_absolute_error": float(np.mean(np.abs(np.subtract(sampled, truth)))),
            "mean_true_change": float(np.mean(np.abs(np.asarray(truth) - 1.0))),
            "spearman_vs_ground_truth": spearman(sampled, truth) if len(truth) > 1 else None,
        }
    return report
