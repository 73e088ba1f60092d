"""Calibration of the confidence band ``mean ± k·std`` of generated samples (the paper's "95 % band", k = 2).

For each held-out pair, K samples give a voxel-wise mean and std per frame; the band is calibrated when the
true follow-up lies inside ``mean ± k·std`` for the nominal Gaussian fraction of voxels, ``erf(k / √2)``
(0.683, 0.954, 0.997 for k = 1, 2, 3). The std is the sample std over the K samples (unbiased), as the
sampler reports it; with few samples even an exact Gaussian predictive covers a little less than nominal
(the band ignores the error of the estimated mean, a factor ``√(1 + 1/K)``).

Voxels where the std is zero (e.g. frame 0, the template itself) count as inside exactly when the truth equals
the mean there.
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import torch

__all__ = ["band_coverage", "plot_band_reliability", "nominal_coverage"]


def nominal_coverage(k: float) -> float:
    """Probability that a Gaussian lies within ``k`` standard deviations of its mean, ``erf(k / √2)``."""
    return math.erf(k / math.sqrt(2.0))


def band_coverage(
    samples: torch.Tensor,
    truth: torch.Tensor,
    mask: torch.Tensor | None = None,
    ks: Sequence[float] = (1, 2, 3),
) -> dict[str, Any]:
    """Observed coverage of the bands ``mean ± k·std`` over the true sequences, per frame and pooled.

    Args:
        samples: ``(N, K, T+1, C, *S)``, K >= 2 generated samples per pair.
        truth: ``(N, T+1, C, *S)`` the true sequences.
        mask: optional ``(N, 1, *S)`` region (brain or leaf voxels) to score; all voxels when ``None``.
        ks: band half-widths in standard deviations.

    Returns:
        ``ks``; ``nominal`` (Gaussian coverage per k); ``coverage`` (pooled over pairs, frames, channels and
        voxels, per k); ``coverage_per_frame`` (per k, a list of ``T+1``); ``num_voxels`` (voxels scored per
        frame). Plain floats and lists.

    Raises:
        ValueError: mismatched shapes, fewer than 2 samples, an empty mask, or non-positive ``ks``.
    """
    if not isinstance(samples, torch.Tensor) or samples.ndim not in (6, 7):
        shape = tuple(samples.shape) if isinstance(samples, torch.Tensor) else type(samples).__name__
        raise ValueError(f"samples must have shape (N, K, T+1, C, *S) with 2 or 3 spatial dims, got {shape}.")
    if samples.shape[1] < 2:
        raise ValueError(f"samples needs K >= 2 samples per pair for a std, got shape {tuple(samples.shape)}.")
    expected = (samples.shape[0], *samples.shape[2:])
    if not isinstance(truth, torch.Tensor) or tuple(truth.shape) != expected:
        shape = tuple(truth.shape) if isinstance(truth, torch.Tensor) else type(truth).__name__
        raise ValueError(f"truth must have shape {expected} (N, T+1, C, *S), got {shape}.")
    ks = [float(k) for k in ks]
    if not ks or any(not k > 0 for k in ks):
        raise ValueError(f"ks must be positive numbers, got {ks}.")
    n, spatial = samples.shape[0], samples.shape[4:]
    if mask is None:
        weight = torch.ones((n, 1, 1, *spatial), dtype=torch.float64, device=samples.device)
    else:
        if not isinstance(mask, torch.Tensor) or tuple(mask.shape) != (n, 1, *spatial):
            shape = tuple(mask.shape) if isinstance(mask, torch.Tensor) else type(mask).__name__
            raise ValueError(f"mask must have shape {(n, 1, *spatial)} (N, 1, *S), got {shape}.")
        weight = (mask != 0).to(torch.float64, copy=True).unsqueeze(1)  # (N, 1, 1, *S): every frame and channel
        if weight.sum() == 0:
            raise ValueError("mask selects no voxel.")
    mean = samples.mean(1)
    std = samples.std(1)
    dist = (truth.to(mean.dtype) - mean).abs()
    weight = weight.expand_as(dist)
    reduce_dims = [0, *range(2, dist.ndim)]  # all but frames
    per_voxels = weight.sum(reduce_dims)
    per_frame, pooled = [], []
    for k in ks:
        inside = (dist <= k * std).to(torch.float64) * weight
        per_frame.append((inside.sum(reduce_dims) / per_voxels).tolist())
        pooled.append(float(inside.sum() / weight.sum()))
    return {
        "ks": ks,
        "nominal": [nominal_coverage(k) for k in ks],
        "coverage": pooled,
        "coverage_per_frame": per_frame,
        "num_voxels": per_voxels.tolist(),
    }


def plot_band_reliability(
    coverage: Mapping[str, Any] | Mapping[str, Mapping[str, Any]],
    path: str | os.PathLike,
    title: str | None = None,
    dpi: int = 120,
) -> Path:
    """Reliability plot of a band: nominal against observed coverage (the diagonal is perfect calibration).

    Args:
        coverage: the dict of :func:`band_coverage`, or a mapping ``label -> such dict`` (one curve each, e.g.
            per model or data set). Pooled coverage is drawn as a line, per-frame coverage as small dots.
        path: PNG file to write (folders are created).
        title: optional title.
        dpi: resolution.

    Returns:
        ``path`` as a ``Path``.

    Raises:
        ValueError: ``coverage`` lacks the ``nominal`` / ``coverage`` entries.
    """
    # the object API with the Agg canvas: no global backend change, no display needed
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    curves = {"": coverage} if "coverage" in coverage else dict(coverage)
    for label, c in curves.items():
        if not isinstance(c, Mapping) or "nominal" not in c or "coverage" not in c:
            raise ValueError(f"coverage {label!r} must be a dict of band_coverage (with 'nominal' and 'coverage').")
    fig = Figure(figsize=(4.2, 4.0))
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    ax.plot([0, 1], [0, 1], color="0.6", linestyle="--", linewidth=1, label="ideal (calibrated)")
    for label, c in curves.items():
        line = ax.plot(c["nominal"], c["coverage"], marker="o", label=label or "observed")[0]
        for nominal, frames in zip(c["nominal"], c.get("coverage_per_frame", [])):
            ax.scatter([nominal] * len(frames), frames, s=8, color=line.get_color(), alpha=0.4)
        for k, x, y in zip(c.get("ks", []), c["nominal"], c["coverage"]):
            ax.annotate(f"{k:g}σ", (x, y), textcoords="offset points", xytext=(4, -10), fontsize=8)
    ax.set_xlim(0, 1.02)
    ax.set_ylim(0, 1.02)
    ax.set_xlabel("nominal coverage (Gaussian)")
    ax.set_ylabel("observed coverage of the true frames")
    if title:
        ax.set_title(title)
    ax.legend(loc="upper left", fontsize=8)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=dpi)
    return path
