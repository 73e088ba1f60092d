"""The confidence band of sampled futures against the real follow-up: its coverage, its calibration on the
validation split, and the diversity of the samples beside their distance to the truth.

:func:`calibrate_band` samples the validation pairs, scores the band of the last frame (the sampled future at
the pair's own interval) against the real follow-up image and fits a
:class:`~monai_igg.metrics.BandCalibration`; :func:`band_report` scores the test pairs' samples raw and
calibrated. Both score the foreground of the template (``source`` above ``foreground_threshold`` in any
channel): the background is zero in every sample and in the truth.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import torch

from monai_igg.metrics import BandCalibration, band_coverage
from monai_igg.networks.covariates import covariate_keys

__all__ = ["calibrate_band", "band_report", "sample_diversity", "foreground_mask", "FOREGROUND_THRESHOLD"]

#: the intensity above which a template voxel is scored (brain tissue and CSF in [0, 1]; plant labels)
FOREGROUND_THRESHOLD: dict[str, float] = {"brain": 0.05, "plant": 0.5}


def foreground_mask(source: torch.Tensor, task: str = "brain") -> torch.Tensor:
    """``(N, 1, *S)`` mask of the templates' foreground.

    Args:
        source: ``(N, C, *S)`` templates.
        task: ``"brain"`` or ``"plant"`` (:data:`FOREGROUND_THRESHOLD`).

    Returns:
        a bool tensor ``(N, 1, *S)``.

    Raises:
        ValueError: an unknown task.
    """
    if task not in FOREGROUND_THRESHOLD:
        raise ValueError(f"task must be one of {sorted(FOREGROUND_THRESHOLD)}, got {task!r}.")
    return source.amax(1, keepdim=True) > FOREGROUND_THRESHOLD[task]


def sample_diversity(samples: torch.Tensor, truth: torch.Tensor, mask: torch.Tensor | None = None) -> dict[str, float]:
    """Root-mean-square distance between the samples of a pair, beside their distance to the truth.

    For samples drawn from the true predictive, both are ``√2`` times its std: a diversity well below the
    distance to the truth means that the samples are too alike (an overconfident band).

    Args:
        samples: ``(N, K, *F)`` with K >= 2 (``F`` any frame shape, e.g. ``(C, *S)``).
        truth: ``(N, *F)``.
        mask: optional bool mask broadcastable to ``(N, *F)``.

    Returns:
        ``{"pairwise_rms", "to_truth_rms", "ratio"}`` (``ratio`` = pairwise / to-truth, 1 when calibrated).

    Raises:
        ValueError: fewer than 2 samples or mismatched shapes.
    """
    if samples.ndim < 3 or samples.shape[1] < 2:
        raise ValueError(f"samples must be (N, K, ...) with K >= 2, got {tuple(samples.shape)}.")
    if tuple(truth.shape) != (samples.shape[0], *samples.shape[2:]):
        raise ValueError(f"truth must have shape {(samples.shape[0], *samples.shape[2:])}, got {tuple(truth.shape)}.")
    w = (torch.ones_like(truth, dtype=torch.bool) if mask is None else mask.expand_as(truth)).to(torch.float64)
    k = samples.shape[1]
    x = samples.to(torch.float64)
    # mean over pairs a < b of |x_a - x_b|^2 = 2 K / (K - 1) * (the per-voxel variance over samples)
    pair_sq = 2.0 * k / (k - 1) * x.var(1, unbiased=False)
    truth_sq = ((x - truth.to(torch.float64)[:, None]) ** 2).mean(1)
    total = w.sum().clamp_min(1.0)
    pairwise = float(((pair_sq * w).sum() / total).sqrt())
    to_truth = float(((truth_sq * w).sum() / total).sqrt())
    return {"pairwise_rms": pairwise, "to_truth_rms": to_truth,
            "ratio": pairwise / to_truth if to_truth > 0 else float("inf")}


def _last_frames(sampler: Any, source: torch.Tensor, items: Sequence[Mapping[str, Any]], task: str, use_text: bool,
                 num_samples: int, generator: torch.Generator | None, sample_kwargs: Mapping[str, Any]) -> torch.Tensor:
    keys = covariate_keys(task)
    texts = [str(i.get("text") or "") for i in items] if use_text else None
    covs = [{k: i[k] for k in keys if i.get(k) is not None} for i in items]
    if getattr(sampler.diffusion, "covariate_embedding", None) is None:
        covs = None
    res = sampler.sample(source, texts, covs, num_samples=num_samples, generator=generator, **sample_kwargs)
    last = res.images[:, -1]
    return last.reshape(len(items), num_samples, *last.shape[1:])


def _as_sequences(last: torch.Tensor, source: torch.Tensor, target: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(N, K, 2, C, *S) samples and (N, 2, C, *S) truth: frame 0 the template, frame 1 the future."""
    n, k = last.shape[:2]
    samples = torch.stack([source[:, None].expand(n, k, *source.shape[1:]), last], dim=2)
    return samples, torch.stack([source, target.to(source.dtype)], dim=1)


def calibrate_band(
    sampler: Any,
    source: torch.Tensor,
    target: torch.Tensor,
    items: Sequence[Mapping[str, Any]],
    task: str = "brain",
    use_text: bool = True,
    num_samples: int = 4,
    generator: torch.Generator | None = None,
    split: str = "validation",
    **sample_kwargs: Any,
) -> BandCalibration:
    """Fit the band's calibration on the validation pairs: their sampled futures against their follow-ups.

    Args:
        sampler: an :class:`~monai_igg.engines.sampler.IGGSampler` (without a calibration of its own).
        source, target: ``(N, C, *S)`` validation pairs on the sampler's device.
        items: their N dataset items (``text``, covariates, ``subject``).
        task: ``"brain"`` or ``"plant"``.
        use_text: pass the instructions (False: the null text).
        num_samples: samples per pair (>= 2); the band of inference uses its own K through the calibration's
            Student-t rescaling.
        generator: RNG of the sampling device.
        split: the items' split; anything but ``"validation"`` is refused (see :meth:`BandCalibration.fit`).
        sample_kwargs: further :meth:`IGGSampler.sample` arguments (guidance scales, steps, batch size).

    Returns:
        the :class:`~monai_igg.metrics.BandCalibration`, with the subjects it saw.

    Raises:
        ValueError: a split other than validation, fewer than 2 samples, or the errors of the fit.
    """
    if split != "validation":
        raise ValueError(f"calibrate_band fits on the validation split only, got split={split!r}.")
    if int(num_samples) < 2:
        raise ValueError(f"num_samples must be >= 2 for a spread, got {num_samples}.")
    last = _last_frames(sampler, source, items, task, use_text, int(num_samples), generator, sample_kwargs)
    samples, truth = _as_sequences(last.clamp(0, 1), source, target)
    subjects = sorted({str(i.get("subject", "")) for i in items} - {""})
    return BandCalibration.fit(samples, truth, mask=foreground_mask(source, task), subjects=subjects, split=split)


def band_report(
    last: torch.Tensor,
    source: torch.Tensor,
    target: torch.Tensor,
    task: str = "brain",
    calibration: BandCalibration | None = None,
) -> dict[str, Any]:
    """Coverage of the future's band over the real follow-ups (raw and, with a calibration, calibrated) and the
    samples' diversity beside their distance to the follow-up.

    Args:
        last: ``(N, K, C, *S)`` sampled futures at each pair's interval, K >= 2.
        source, target: ``(N, C, *S)``.
        task: ``"brain"`` or ``"plant"`` (the scored foreground).
        calibration: the validation split's calibration (None: raw only).

    Returns:
        ``{"num_samples", "raw": band_coverage dict, "calibrated": band_coverage dict or None,
        "diversity": sample_diversity dict, "calibration": its to_dict() or None}``.

    Raises:
        ValueError: the errors of :func:`~monai_igg.metrics.band_coverage`.
    """
    samples, truth = _as_sequences(last, source, target)
    mask = foreground_mask(source, task)
    raw = band_coverage(samples, truth, mask=mask)
    cal = band_coverage(samples, truth, mask=mask, calibration=calibration) if calibration is not None else None
    div = sample_diversity(last, target.to(last.dtype), mask)
    return {"num_samples": int(last.shape[1]), "raw": raw, "calibrated": cal, "diversity": div,
            "calibration": calibration.to_dict() if calibration is not None else None}
