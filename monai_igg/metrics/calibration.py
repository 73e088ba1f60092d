"""Calibration of the confidence band ``mean ± k·std`` of generated samples (the paper's "95 % band", k = 2).

For each held-out pair, K samples give a voxel-wise mean and std per frame; the band is calibrated when the
true follow-up lies inside ``mean ± k·std`` for the nominal Gaussian fraction of voxels, ``erf(k / √2)``
(0.683, 0.954, 0.997 for k = 1, 2, 3). The std is the sample std over the K samples (unbiased), as the
sampler reports it; with few samples even an exact Gaussian predictive covers a little less than nominal
(the band ignores the error of the estimated mean, a factor ``√(1 + 1/K)``).

Voxels where the std is zero count as inside exactly when the truth equals the mean there. Frame 0 is the
template itself in every sample and in the truth, so it is inside every band by construction: the pooled figure
leaves it out (``first_frame=1``), or it would add ``1 / (T+1)`` of trivially covered voxels.

A sampler's band can be too narrow for reasons no sampler setting changes: the samples differ only by what
stage 2 learned, while the distance to the truth also holds stage 1's reconstruction error. A
:class:`BandCalibration` is the post-hoc fix: the quantiles of the standardised error ``|truth - mean| / std``
on the validation split, read as the half-width (in sample stds) that covers the nominal fraction there. It is
a split-conformal band per level (Vovk et al. 2005; Angelopoulos & Bates 2021): fit on pairs that neither
training nor the test saw, it covers the nominal fraction of exchangeable new pairs.
"""

from __future__ import annotations

import json
import math
import os
import tempfile
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

__all__ = ["band_coverage", "plot_band_reliability", "nominal_coverage", "BandCalibration", "student_band_factor"]

# the half-widths a calibration knows, in Gaussian standard deviations (k = 3 is nominal 0.9973)
CALIBRATION_KS = tuple(round(0.1 * i, 1) for i in range(1, 36))


def nominal_coverage(k: float) -> float:
    """Probability that a Gaussian lies within ``k`` standard deviations of its mean, ``erf(k / √2)``."""
    return math.erf(k / math.sqrt(2.0))


def student_band_factor(k: float, num_samples: int) -> float:
    """Half-width, in sample stds of ``num_samples`` Gaussian draws, that covers a new draw with probability
    ``erf(k / √2)``: ``t_{K-1}^{-1}((1 + p) / 2) · √(1 + 1/K)`` (the Student-t predictive interval).

    Args:
        k: nominal half-width in standard deviations (> 0).
        num_samples: K >= 2.

    Returns:
        the factor (it tends to ``k`` as K grows; 2 -> 2.98 for K = 3, 2.51 for K = 8).

    Raises:
        ValueError: ``k <= 0`` or ``num_samples < 2``.
    """
    from scipy.stats import t as student_t

    if not (isinstance(k, (int, float)) and math.isfinite(k) and k > 0):
        raise ValueError(f"k must be a positive finite number, got {k!r}.")
    if isinstance(num_samples, bool) or int(num_samples) != num_samples or num_samples < 2:
        raise ValueError(f"num_samples must be an integer >= 2, got {num_samples!r}.")
    p = nominal_coverage(float(k))
    return float(student_t.ppf(0.5 + p / 2, int(num_samples) - 1) * math.sqrt(1 + 1 / int(num_samples)))


def _standardised(d: torch.Tensor, s: torch.Tensor, floor: float, trivial: torch.Tensor) -> torch.Tensor:
    """``d / √(s² + floor²)``, inf where that std is 0 and ``d > 0``, 0 where ``trivial`` (``d = s = 0``)."""
    scale = torch.sqrt(s * s + floor * floor) if floor > 0 else s
    z = torch.where(scale > 0, d / scale.clamp_min(torch.finfo(torch.float64).tiny), torch.full_like(d, math.inf))
    return z.masked_fill(trivial, 0.0)


def _floor_candidates(d: torch.Tensor, s: torch.Tensor) -> list[float]:
    """0 and a few quantiles of the error and of the positive spread: the floors :meth:`BandCalibration.fit`
    compares (each a std the samples might miss)."""
    found = {0.0}
    probe = torch.tensor([0.1, 0.25, 0.5, 0.75, 0.9], dtype=torch.float64)
    for x in (d, s[s > 0]):
        if x.numel():
            found.update(float(v) for v in torch.quantile(x[: 1_000_000], probe) if float(v) > 0)
    return sorted(found)


def _check_finite(x: torch.Tensor, name: str) -> None:
    if x.is_floating_point() and not bool(torch.isfinite(x).all()):
        bad = int((~torch.isfinite(x)).sum())
        raise ValueError(
            f"{name} must be finite, got {bad} NaN or Inf values of {x.numel()}, shape {tuple(x.shape)}."
        )


def band_coverage(
    samples: torch.Tensor,
    truth: torch.Tensor,
    mask: torch.Tensor | None = None,
    ks: Sequence[float] = (1, 2, 3),
    calibration: BandCalibration | None = None,
    first_frame: int = 1,
) -> dict[str, Any]:
    """Observed coverage of the bands ``mean ± k·std`` over the true sequences, per frame and pooled.

    Args:
        samples: ``(N, K, T+1, C, *S)``, K >= 2 generated samples per pair.
        truth: ``(N, T+1, C, *S)`` the true sequences.
        mask: optional ``(N, 1, *S)`` region (brain or leaf voxels) to score; all voxels when ``None``.
        ks: band half-widths in standard deviations.
        calibration: score the calibrated bands of :meth:`BandCalibration.bounds` instead.
        first_frame: the first frame pooled into ``coverage`` (default 1: frame 0 is the template, inside
            every band by construction); ``coverage_per_frame`` lists every frame.

    Returns:
        ``ks``; ``nominal`` (Gaussian coverage per k); ``half_widths`` (in sample stds, or in the calibration's
        effective stds, per k);
        ``coverage`` (pooled over pairs, frames ``first_frame..T``, channels and voxels, per k);
        ``coverage_per_frame`` (per k, a list of ``T+1``); ``num_voxels`` (voxels scored per frame);
        ``calibrated`` (bool). Plain floats and lists.

    Raises:
        ValueError: mismatched shapes, fewer than 2 samples, no pair, frame, channel or voxel, an empty mask,
            non-positive ``ks``, or NaN / Inf in ``samples``, ``truth`` or ``mask`` (anywhere, also outside the
            mask).
    """
    if not isinstance(samples, torch.Tensor) or samples.ndim not in (6, 7):
        shape = tuple(samples.shape) if isinstance(samples, torch.Tensor) else type(samples).__name__
        raise ValueError(f"samples must have shape (N, K, T+1, C, *S) with 2 or 3 spatial dims, got {shape}.")
    if samples.shape[1] < 2:
        raise ValueError(f"samples needs K >= 2 samples per pair for a std, got shape {tuple(samples.shape)}.")
    if samples.numel() == 0:  # no pair, frame, channel or voxel: every coverage would be 0 / 0
        raise ValueError(f"samples must hold at least one pair, frame, channel and voxel, got {tuple(samples.shape)}.")
    expected = (samples.shape[0], *samples.shape[2:])
    if not isinstance(truth, torch.Tensor) or tuple(truth.shape) != expected:
        shape = tuple(truth.shape) if isinstance(truth, torch.Tensor) else type(truth).__name__
        raise ValueError(f"truth must have shape {expected} (N, T+1, C, *S), got {shape}.")
    # a NaN voxel compares False with every band, so it would count as "outside" and lower the coverage
    # without a word (and an Inf sample makes the std NaN): refuse it, as every other figure does
    for name, x in (("samples", samples), ("truth", truth)):
        _check_finite(x, name)
    ks = [float(k) for k in ks]
    if not ks or any(not k > 0 for k in ks):
        raise ValueError(f"ks must be positive numbers, got {ks}.")
    num_frames = samples.shape[2]
    if isinstance(first_frame, bool) or not isinstance(first_frame, int) or not 0 <= first_frame < num_frames:
        raise ValueError(f"first_frame must be an integer in [0, {num_frames - 1}] (T+1 = {num_frames}), "
                         f"got {first_frame!r}.")
    if calibration is not None and not isinstance(calibration, BandCalibration):
        raise TypeError(f"calibration must be a BandCalibration, got {type(calibration).__name__}.")
    widths = [calibration.half_width(k) if calibration is not None else k for k in ks]
    n, spatial = samples.shape[0], samples.shape[4:]
    if mask is None:
        weight = torch.ones((n, 1, 1, *spatial), dtype=torch.float64, device=samples.device)
    else:
        if not isinstance(mask, torch.Tensor) or tuple(mask.shape) != (n, 1, *spatial):
            shape = tuple(mask.shape) if isinstance(mask, torch.Tensor) else type(mask).__name__
            raise ValueError(f"mask must have shape {(n, 1, *spatial)} (N, 1, *S), got {shape}.")
        _check_finite(mask, "mask")  # NaN != 0 is True: a NaN voxel would be scored as inside the region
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
    pooled_voxels = per_voxels[first_frame:].sum()
    for k, width in zip(ks, widths):
        scale = calibration.effective_std(std, k, samples.shape[1]) if calibration is not None else std
        inside = (dist <= width * scale).to(torch.float64) * weight
        per_frame_inside = inside.sum(reduce_dims)
        per_frame.append((per_frame_inside / per_voxels).tolist())
        pooled.append(float(per_frame_inside[first_frame:].sum() / pooled_voxels))
    return {
        "ks": ks,
        "nominal": [nominal_coverage(k) for k in ks],
        "half_widths": [float(w) for w in widths],
        "coverage": pooled,
        "coverage_per_frame": per_frame,
        "num_voxels": per_voxels.tolist(),
        "first_frame": first_frame,
        "calibrated": calibration is not None,
    }


@dataclass(frozen=True)
class BandCalibration:
    """Half-widths of the band ``mean ± w·√(std² + floor²)`` that cover the nominal fraction on the validation split.

    ``multipliers[i]`` is the ``erf(ks[i] / √2)`` quantile of the standardised error
    ``|truth - mean| / √(std² + floor²)`` over the validation pairs' scored voxels (frames 1..T), for
    ``num_samples`` samples per pair: a split-conformal half-width per level. The ``floor`` (intensity units) is
    the part of the error the samples do not see at all, e.g. the scanner noise of a real follow-up or the
    autoencoder's own reconstruction error: without it a voxel where all samples agree would need an unbounded
    width. A voxel where the truth and every sample are equal (most of a label image) is inside the band at any
    width; it keeps its score of 0 in the quantiles, as :func:`band_coverage` counts it. :meth:`fit` picks the
    floor of the narrowest mean band at k = 2 among a few candidates (0, and quantiles of the error and of the
    spread); whatever it picks, the quantiles make the band cover the nominal fraction of the validation voxels.
    :meth:`half_width` interpolates between the levels; for another number of samples K' the samples' std is
    scaled by the Student-t factors (:func:`student_band_factor`) of K' over K before the floor is added
    (:meth:`effective_std`). Fit at the K you sample with for the closest figure.

    Attributes:
        ks: the nominal half-widths (Gaussian stds) of the table, increasing.
        multipliers: the calibrated half-widths in sample stds, non-decreasing, one per ``ks``.
        num_samples: K, the samples per pair of the fit.
        split: the data split of the fit (``"validation"``).
        subjects: the subjects whose pairs were used (so that a test can assert it never saw a test subject).
        num_pairs: pairs of the fit.
        num_voxels: voxels of the fit (after any subsampling).
        raw_coverage: the coverage of ``mean ± k·std`` at k = 1, 2, 3 on the fit data, before calibration.
        floor: the std added in quadrature to the samples' (intensity units, >= 0).
    """

    ks: tuple[float, ...]
    multipliers: tuple[float, ...]
    num_samples: int
    split: str = "validation"
    subjects: tuple[str, ...] = ()
    num_pairs: int = 0
    num_voxels: int = 0
    raw_coverage: tuple[float, ...] = field(default=())
    floor: float = 0.0

    def __post_init__(self) -> None:
        ks, mult = tuple(float(k) for k in self.ks), tuple(float(m) for m in self.multipliers)
        if len(ks) < 2 or len(ks) != len(mult):
            raise ValueError(f"ks and multipliers must have the same length >= 2, got {len(ks)} and {len(mult)}.")
        if any(b <= a for a, b in zip(ks, ks[1:])) or ks[0] <= 0:
            raise ValueError(f"ks must be positive and increasing, got {ks}.")
        if not all(math.isfinite(m) and m >= 0 for m in mult) or any(b < a for a, b in zip(mult, mult[1:])):
            raise ValueError(f"multipliers must be finite, >= 0 and non-decreasing, got {mult}.")
        if isinstance(self.num_samples, bool) or int(self.num_samples) != self.num_samples or self.num_samples < 2:
            raise ValueError(f"num_samples must be an integer >= 2, got {self.num_samples!r}.")
        if not (isinstance(self.floor, (int, float)) and math.isfinite(self.floor) and self.floor >= 0):
            raise ValueError(f"floor must be a finite number >= 0, got {self.floor!r}.")
        object.__setattr__(self, "floor", float(self.floor))
        object.__setattr__(self, "ks", ks)
        object.__setattr__(self, "multipliers", mult)
        object.__setattr__(self, "subjects", tuple(str(s) for s in self.subjects))
        object.__setattr__(self, "raw_coverage", tuple(float(c) for c in self.raw_coverage))

    @classmethod
    def fit(
        cls,
        samples: torch.Tensor,
        truth: torch.Tensor,
        mask: torch.Tensor | None = None,
        subjects: Sequence[str] = (),
        split: str = "validation",
        max_voxels: int = 4_000_000,
        seed: int = 0,
        floor: float | None = None,
    ) -> BandCalibration:
        """Fit the half-widths on one split's samples and true sequences.

        Args:
            samples: ``(N, K, T+1, C, *S)``, K >= 2 samples per pair (the validation pairs).
            truth: ``(N, T+1, C, *S)``.
            mask: optional ``(N, 1, *S)`` region to fit on.
            subjects: the subjects of the N pairs (kept in the result; see the class docstring).
            split: the split's name; only ``"validation"`` is accepted, the split no model or test saw.
            max_voxels: a uniform random subset of at most this many voxels is used (``torch.quantile``'s size
                limit); ``seed`` fixes it.
            seed: seed of that subset.
            floor: the std added in quadrature (None: chosen, see the class docstring; 0: a pure scale of the
                samples' std).

        Returns:
            the calibration.

        Raises:
            ValueError: the errors of :func:`band_coverage`, a split other than ``"validation"``, or a spread of
                zero in every voxel where the truth differs (where only some are, a warning says which fraction no
                width can cover).
        """
        if split != "validation":
            raise ValueError(f"a band calibration is fit on the validation split only, got split={split!r}: "
                             "the training pairs are what the model fit, the test pairs what it is scored on.")
        raw = band_coverage(samples, truth, mask=mask, ks=(1, 2, 3))  # every shape and finiteness check
        mean, std = samples.mean(1), samples.std(1)
        dist = (truth.to(mean.dtype) - mean).abs()
        keep = torch.ones_like(dist, dtype=torch.bool) if mask is None else (mask != 0).unsqueeze(1).expand_as(dist)
        keep = keep.clone()
        keep[:, 0] = False  # the template frame (see band_coverage's first_frame)
        d, s = dist[keep].double(), std[keep].double()
        if d.numel() > max_voxels:
            g = torch.Generator().manual_seed(int(seed))
            pick = torch.randperm(d.numel(), generator=g)[:max_voxels]
            d, s = d[pick], s[pick]
        # voxels where the truth equals every sample are inside the band at any width, and band_coverage counts
        # them so: they stay in the quantiles with a score of 0. (Dropping them would fit the nominal fraction
        # of the other voxels only, and over-cover by the share of such voxels: 0.82 at k = 1 on the plant's
        # label images, where most of a leaf is the same in truth and samples.)
        trivial = (d == 0) & (s == 0)
        if bool(trivial.all()):
            raise ValueError("no voxel of frames 1..T differs from the samples' mean: nothing to calibrate on.")
        levels = torch.tensor([nominal_coverage(k) for k in CALIBRATION_KS], dtype=torch.float64)
        share = float(trivial.double().mean())
        if share >= nominal_coverage(1.0):
            warnings.warn(f"the truth equals every sample in {share:.4f} of the voxels: the band covers at least "
                          f"that fraction at any width, more than the nominal {nominal_coverage(1.0):.4f} at "
                          "k = 1.", stacklevel=2)
        if floor is None:
            chosen, best = 0.0, math.inf
            for c in _floor_candidates(d[~trivial], s[~trivial]):
                z = _standardised(d, s, c, trivial)
                q2 = float(torch.quantile(z, nominal_coverage(2.0)))
                width = q2 * float(torch.sqrt(s**2 + c**2).mean())
                if math.isfinite(width) and width < best:
                    chosen, best = c, width
        else:
            if not (isinstance(floor, (int, float)) and math.isfinite(floor) and floor >= 0):
                raise ValueError(f"floor must be None or a finite number >= 0, got {floor!r}.")
            chosen = float(floor)
        z = _standardised(d, s, chosen, trivial)
        finite = torch.isfinite(z)
        if not bool(finite[~trivial].any()):
            raise ValueError("the samples' std is 0 in every voxel where the truth differs from their mean: no "
                             "half-width covers any of it; draw more samples or check the model.")
        q = torch.quantile(z, levels)
        if not bool(torch.isfinite(q).all()):
            # zero-spread voxels with a floor of 0 that the truth leaves: no width covers them, so the widest
            # levels take the largest finite error and fall short by that fraction
            frac = 1.0 - float(finite.double().mean())
            warnings.warn(f"the samples' std is 0 where the truth differs in {frac:.4f} of the voxels: the band "
                          f"cannot cover more than {1 - frac:.4f} of them at any width.", stacklevel=2)
            q = torch.where(torch.isfinite(q), q, z[finite].max())
        mult = torch.cummax(q, 0).values  # quantiles are non-decreasing; cummax removes interpolation jitter
        return cls(ks=CALIBRATION_KS, multipliers=tuple(mult.tolist()), num_samples=int(samples.shape[1]),
                   split=split, subjects=tuple(subjects), num_pairs=int(samples.shape[0]), num_voxels=int(z.numel()),
                   raw_coverage=tuple(raw["coverage"]), floor=chosen)

    def half_width(self, k: float) -> float:
        """Half-width, in effective stds (:meth:`effective_std`), of the band of nominal coverage ``erf(k / √2)``.

        Args:
            k: nominal half-width in Gaussian stds, within ``[ks[0], ks[-1]]``.

        Returns:
            the multiplier ``w`` of the band ``mean ± w·effective_std``.

        Raises:
            ValueError: ``k`` outside the calibrated range.
        """
        if not (isinstance(k, (int, float)) and not isinstance(k, bool) and self.ks[0] <= k <= self.ks[-1]):
            raise ValueError(f"k must be a number in the calibrated range [{self.ks[0]}, {self.ks[-1]}], got {k!r}.")
        return float(np.interp(float(k), self.ks, self.multipliers))

    def sample_factor(self, k: float, num_samples: int | None = None) -> float:
        """How much the samples' std of ``num_samples`` draws is widened against the fit's K at level k: the ratio
        of their Student-t factors (:func:`student_band_factor`), 1 at the fit's K. Fewer samples estimate the
        spread less well, so their std needs a wider band; the floor does not depend on K."""
        if num_samples is None or int(num_samples) == self.num_samples:
            return 1.0
        return student_band_factor(k, int(num_samples)) / student_band_factor(k, self.num_samples)

    def effective_std(self, std: torch.Tensor, k: float = 2.0, num_samples: int | None = None) -> torch.Tensor:
        """``√((r·std)² + floor²)`` with ``r = sample_factor(k, num_samples)``: the std the half-widths multiply."""
        r = self.sample_factor(k, num_samples)
        scaled = std * r if r != 1.0 else std
        return torch.sqrt(scaled * scaled + self.floor**2) if self.floor > 0 else scaled

    def bounds(self, mean: torch.Tensor, std: torch.Tensor, k: float = 2.0,
               num_samples: int | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """The calibrated band ``mean ± half_width(k) · effective_std(std, k, num_samples)``.

        Args:
            mean, std: the samples' voxel-wise mean and (unbiased) std, any shape.
            k: nominal half-width in Gaussian stds.
            num_samples: the samples behind ``std`` (default: the fit's K).

        Returns:
            ``(lower, upper)``, shaped like ``mean``.
        """
        width = self.effective_std(std, k, num_samples) * self.half_width(k)
        return mean - width, mean + width

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form (:meth:`from_dict` reads it back)."""
        return {"ks": list(self.ks), "multipliers": list(self.multipliers), "num_samples": self.num_samples,
                "split": self.split, "subjects": list(self.subjects), "num_pairs": self.num_pairs,
                "num_voxels": self.num_voxels, "raw_coverage": list(self.raw_coverage), "floor": self.floor,
                "calibrated_widths": {f"{k:g}": self.half_width(k) for k in (1.0, 2.0, 3.0)}}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> BandCalibration:
        """Read :meth:`to_dict`'s form.

        Raises:
            ValueError: a missing or invalid entry.
        """
        if not isinstance(data, Mapping):
            raise ValueError(f"a band calibration must be a JSON object, got {type(data).__name__}.")
        missing = [key for key in ("ks", "multipliers", "num_samples") if key not in data]
        if missing:
            raise ValueError(f"a band calibration needs the entries {missing}.")
        return cls(ks=tuple(data["ks"]), multipliers=tuple(data["multipliers"]), num_samples=data["num_samples"],
                   split=str(data.get("split", "validation")), subjects=tuple(data.get("subjects", ())),
                   num_pairs=int(data.get("num_pairs", 0)), num_voxels=int(data.get("num_voxels", 0)),
                   raw_coverage=tuple(data.get("raw_coverage", ())), floor=data.get("floor", 0.0))

    def save(self, path: str | os.PathLike) -> Path:
        """Write the JSON file atomically (a temporary file in the same folder, then renamed)."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile("w", dir=path.parent, suffix=".tmp", delete=False) as f:
            json.dump(self.to_dict(), f, indent=2)
        os.replace(f.name, path)
        return path

    @classmethod
    def load(cls, path: str | os.PathLike) -> BandCalibration:
        """Read a file of :meth:`save`.

        Raises:
            ValueError: the file is not valid JSON or not a band calibration (the message names it).
        """
        path = Path(path)
        try:
            data = json.loads(path.read_text(encoding="utf-8"))
            return cls.from_dict(data)
        except (json.JSONDecodeError, UnicodeDecodeError, ValueError, TypeError) as e:
            raise ValueError(f"{path} is not a band calibration file: {e}") from e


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
