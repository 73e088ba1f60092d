"""Coverage of the band mean ± k·std: exact cases, Gaussian nominal values, masks, and the reliability plot."""

from __future__ import annotations

import math

import pytest
import torch

from monai_igg.metrics import band_coverage, nominal_coverage, plot_band_reliability


def _samples(n=2, k=8, t=3, shape=(12, 12), seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.randn(n, k, t, 1, *shape, generator=g)


def test_nominal_values():
    assert [round(nominal_coverage(k), 3) for k in (1, 2, 3)] == [0.683, 0.954, 0.997]


def test_truth_at_the_mean_is_always_covered():
    samples = _samples()
    out = band_coverage(samples, samples.mean(1))
    assert out["coverage"] == [1.0, 1.0, 1.0]
    assert all(v == 1.0 for frames in out["coverage_per_frame"] for v in frames)
    assert len(out["coverage_per_frame"][0]) == 3


def test_truth_far_outside_is_never_covered():
    samples = _samples()
    truth = samples.mean(1) + 100.0
    out = band_coverage(samples, truth)
    assert out["coverage"] == [0.0, 0.0, 0.0]


def test_gaussian_truth_matches_the_nominal_coverage():
    # truth from the same Gaussian as the samples, per voxel its own mean and std; with K samples the band
    # m ± k s covers X ~ N(m, σ²) with probability ≈ erf(k / √(2 (1 + 1/K))) (the error of m̂ adds 1/K)
    g = torch.Generator().manual_seed(1)
    n, k, t, shape = 2, 200, 2, (40, 40)
    mu = torch.randn(n, 1, t, 1, *shape, generator=g)
    sigma = torch.rand(n, 1, t, 1, *shape, generator=g) + 0.5
    samples = mu + sigma * torch.randn(n, k, t, 1, *shape, generator=g, dtype=torch.float64)
    truth = (mu + sigma * torch.randn(n, 1, t, 1, *shape, generator=g, dtype=torch.float64))[:, 0]
    out = band_coverage(samples, truth)
    for kk, observed in zip(out["ks"], out["coverage"]):
        expected = math.erf(kk / math.sqrt(2 * (1 + 1 / k)))
        assert observed == pytest.approx(expected, abs=0.012)
        assert observed == pytest.approx(nominal_coverage(kk), abs=0.015)
    # coverage grows with k
    assert out["coverage"][0] < out["coverage"][1] < out["coverage"][2]


def test_mask_restricts_the_voxels():
    samples = _samples(n=1, t=2, shape=(8, 8))
    truth = samples.mean(1).clone()
    truth[..., :4] += 100.0  # left half far outside, right half at the mean
    mask = torch.zeros(1, 1, 8, 8)
    mask[..., 4:] = 1
    assert band_coverage(samples, truth, mask=mask)["coverage"] == [1.0, 1.0, 1.0]
    assert band_coverage(samples, truth, mask=1 - mask)["coverage"] == [0.0, 0.0, 0.0]
    unmasked = band_coverage(samples, truth)
    assert unmasked["coverage"] == [0.5, 0.5, 0.5]
    assert unmasked["num_voxels"] == [64.0, 64.0]


def test_3d_and_errors():
    samples = _samples(n=1, k=3, t=2, shape=(4, 5, 6))
    assert band_coverage(samples, samples.mean(1), ks=(2,))["coverage"] == [1.0]
    with pytest.raises(ValueError, match="truth must have shape"):
        band_coverage(samples, samples[:, 0, :1])
    with pytest.raises(ValueError, match="K >= 2"):
        band_coverage(samples[:, :1], samples.mean(1))
    with pytest.raises(ValueError, match="mask must have shape"):
        band_coverage(samples, samples.mean(1), mask=torch.ones(1, 4, 5, 6))
    with pytest.raises(ValueError, match="no voxel"):
        band_coverage(samples, samples.mean(1), mask=torch.zeros(1, 1, 4, 5, 6))
    with pytest.raises(ValueError, match="ks"):
        band_coverage(samples, samples.mean(1), ks=(0,))


def test_reliability_plot_is_written(tmp_path):
    samples = _samples()
    cov = band_coverage(samples, samples[:, 0])
    path = plot_band_reliability({"IGG": cov, "VDM": band_coverage(samples, samples.mean(1))}, tmp_path / "r.png")
    assert path.is_file() and path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert plot_band_reliability(cov, tmp_path / "one.png").is_file()
    with pytest.raises(ValueError, match="band_coverage"):
        plot_band_reliability({"x": {"ks": [1]}}, tmp_path / "bad.png")
