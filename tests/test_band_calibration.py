"""The band's calibration: Student-t factors, a conformal fit on one split that covers another, and its file."""

import json
import math

import pytest
import torch

from monai_igg.evaluation.band import band_report, calibrate_band, sample_diversity
from monai_igg.metrics import BandCalibration, band_coverage, nominal_coverage, student_band_factor

KS = (1.0, 2.0, 3.0)


def _gaussian_pairs(n, k, spread, error, seed, shape=(12, 12)):
    """n pairs, k samples each: sample = mean + spread * N(0, 1), truth = mean + error * N(0, 1), per voxel.

    Frame 0 is the template (equal in samples and truth), frame 1 the future; each voxel has its own scale.
    """
    g = torch.Generator().manual_seed(seed)
    scale = 0.5 + torch.rand((n, 1, 1, *shape), generator=g, dtype=torch.float64)
    mean = torch.rand((n, 1, 1, *shape), generator=g, dtype=torch.float64)
    samples = mean[:, None] + spread * scale[:, None] * torch.randn((n, k, 1, 1, *shape), generator=g,
                                                                    dtype=torch.float64)
    truth = mean + error * scale * torch.randn((n, 1, 1, *shape), generator=g, dtype=torch.float64)
    template = mean.expand(n, 1, 1, *shape)
    samples = torch.cat([template[:, None].expand(n, k, 1, 1, *shape), samples], dim=2)
    return samples, torch.cat([template, truth], dim=1)


def test_student_factor_is_the_t_predictive_interval():
    # K -> infinity: the Gaussian k; K = 3: t_2 quantile times sqrt(4/3) (0.9772 quantile of t_2 is 4.527)
    assert student_band_factor(2.0, 100000) == pytest.approx(2.0, abs=1e-3)
    assert student_band_factor(2.0, 3) == pytest.approx(4.527 * math.sqrt(4 / 3), rel=2e-3)
    for bad in ((0.0, 4), (2.0, 1), (2.0, True), (-1.0, 4)):
        with pytest.raises(ValueError):
            student_band_factor(*bad)


def test_student_factor_covers_a_calibrated_sampler():
    """Samples and truth from one Gaussian: the t-factor band covers the nominal fraction at any K."""
    for k in (3, 8):
        samples, truth = _gaussian_pairs(400, k, spread=1.0, error=1.0, seed=k)
        for nominal_k in KS:
            width = student_band_factor(nominal_k, k)
            mean, std = samples[:, :, 1].mean(1), samples[:, :, 1].std(1)
            inside = float(((truth[:, 1] - mean).abs() <= width * std).double().mean())
            assert inside == pytest.approx(nominal_coverage(nominal_k), abs=0.012)


@pytest.mark.parametrize("k", [3, 8])
def test_calibration_fit_on_one_split_covers_another(k):
    """An overconfident sampler (spread half the error): raw coverage far below nominal; a calibration fit on
    one set of pairs brings another set's coverage to nominal at k = 1, 2, 3."""
    val_s, val_t = _gaussian_pairs(300, k, spread=0.5, error=1.0, seed=1)
    test_s, test_t = _gaussian_pairs(300, k, spread=0.5, error=1.0, seed=2)
    raw = band_coverage(test_s, test_t, ks=KS)["coverage"]
    assert raw[1] < 0.75  # overconfident
    cal = BandCalibration.fit(val_s, val_t, subjects=["s1", "s2"])
    assert cal.num_samples == k and cal.subjects == ("s1", "s2") and cal.split == "validation"
    got = band_coverage(test_s, test_t, ks=KS, calibration=cal)
    assert got["calibrated"] and got["first_frame"] == 1
    for c, nominal_k in zip(got["coverage"], KS):
        assert c == pytest.approx(nominal_coverage(nominal_k), abs=0.015)
    # |truth - mean| / std = sqrt(error^2 + spread^2 / K) / spread * |t_{K-1}|: the fit recovers its quantile
    from scipy.stats import t as student_t

    exact = math.sqrt(1.0 + 0.25 / k) / 0.5 * student_t.ppf(0.5 + nominal_coverage(2.0) / 2, k - 1)
    assert BandCalibration.fit(val_s, val_t, floor=0.0).half_width(2.0) == pytest.approx(exact, rel=0.05)


def test_the_floor_takes_the_error_the_samples_do_not_see():
    """Truth = the samples' distribution plus noise of a fixed std: the fit finds a floor of that order, and the
    band with it is narrower on average than a pure scale of the samples' std, at the same nominal coverage."""

    def pairs(seed):
        s, t = _gaussian_pairs(300, 8, spread=0.3, error=0.3, seed=seed)
        g = torch.Generator().manual_seed(seed + 100)
        t = t.clone()
        t[:, 1] += 0.5 * torch.randn(t[:, 1].shape, generator=g, dtype=torch.float64)
        return s, t

    (vs, vt), (ts, tt) = pairs(10), pairs(11)
    cal, scale_only = BandCalibration.fit(vs, vt), BandCalibration.fit(vs, vt, floor=0.0)
    assert 0.1 < cal.floor < 2.0
    for c in (cal, scale_only):
        got = band_coverage(ts, tt, ks=KS, calibration=c)["coverage"]
        for value, nominal_k in zip(got, KS):
            assert value == pytest.approx(nominal_coverage(nominal_k), abs=0.015)
    std = ts[:, :, 1].std(1)
    width = lambda c: float((c.effective_std(std) * c.half_width(2.0)).mean())  # noqa: E731
    assert width(cal) < 0.9 * width(scale_only)
    with pytest.raises(ValueError, match="floor"):
        BandCalibration.fit(vs, vt, floor=-1.0)


def test_half_width_rescales_for_another_sample_count_and_refuses_outside_its_range():
    val_s, val_t = _gaussian_pairs(200, 8, spread=1.0, error=1.0, seed=3)
    cal = BandCalibration.fit(val_s, val_t)
    ratio = student_band_factor(2.0, 4) / student_band_factor(2.0, 8)
    std = torch.full((3,), 0.5, dtype=torch.float64)
    expected = torch.full((3,), math.sqrt((0.5 * ratio) ** 2 + cal.floor**2), dtype=torch.float64)
    assert torch.allclose(cal.effective_std(std, 2.0, 4), expected) and cal.sample_factor(2.0, 8) == 1.0
    low, high = cal.bounds(torch.zeros(3, dtype=torch.float64), std, 2.0, 4)
    assert torch.allclose(high, cal.half_width(2.0) * expected) and torch.allclose(low, -high)
    # a calibrated sampler fit at K = 8, used with K = 4: still nominal
    test_s, test_t = _gaussian_pairs(400, 4, spread=1.0, error=1.0, seed=4)
    got = band_coverage(test_s, test_t, ks=KS, calibration=cal)["coverage"]
    assert got[1] == pytest.approx(nominal_coverage(2.0), abs=0.015)
    for bad in (0.0, 5.0, True, "2"):
        with pytest.raises(ValueError, match="calibrated range"):
            cal.half_width(bad)


def test_first_frame_is_left_out_of_the_pooled_figure():
    samples, truth = _gaussian_pairs(50, 4, spread=0.5, error=1.0, seed=5)
    with_template = band_coverage(samples, truth, ks=(2.0,), first_frame=0)
    without = band_coverage(samples, truth, ks=(2.0,))
    assert with_template["coverage_per_frame"][0][0] == 1.0  # the template covers itself
    assert without["coverage"][0] == pytest.approx(without["coverage_per_frame"][0][1])
    assert with_template["coverage"][0] == pytest.approx((1.0 + without["coverage"][0]) / 2)
    with pytest.raises(ValueError, match="first_frame"):
        band_coverage(samples, truth, first_frame=2)


def test_voxels_equal_in_truth_and_every_sample_count_as_covered_in_the_fit_too():
    """Label-like futures: 60 % of the voxels are the same in the truth and every sample (inside any band, as
    band_coverage counts them). The fit must aim at the nominal share of all scored voxels, so another set of
    such pairs is covered at the nominal fraction, not at 0.6 + 0.4 x nominal."""
    def labelled(seed):
        samples, truth = _gaussian_pairs(300, 4, spread=0.5, error=1.0, seed=seed)
        g = torch.Generator().manual_seed(100 + seed)
        same = torch.rand(truth[:, 1:].shape, generator=g) < 0.6
        samples[:, :, 1:] = torch.where(same[:, None], torch.ones_like(samples[:, :, 1:]), samples[:, :, 1:])
        truth[:, 1:] = torch.where(same, torch.ones_like(truth[:, 1:]), truth[:, 1:])
        return samples, truth

    cal = BandCalibration.fit(*labelled(1))
    got = band_coverage(*labelled(2), ks=KS, calibration=cal)["coverage"]
    for c, nominal_k in zip(got, KS):
        assert c == pytest.approx(nominal_coverage(nominal_k), abs=0.015)
    with pytest.warns(UserWarning, match="at any width"):  # 80 % equal: k = 1 cannot be reached
        s, t = labelled(3)
        s[:, :, 1, ..., :10, :] = 1.0
        t[:, 1, ..., :10, :] = 1.0
        BandCalibration.fit(s, t)


def test_fit_refuses_any_split_but_validation_and_a_spread_of_zero():
    samples, truth = _gaussian_pairs(10, 4, spread=1.0, error=1.0, seed=6)
    for split in ("test", "training"):
        with pytest.raises(ValueError, match="validation split only"):
            BandCalibration.fit(samples, truth, split=split)
    flat = samples.clone()
    flat[:, :, 1] = flat[:, :1, 1]  # every sample the same: no spread, the truth differs everywhere
    with pytest.raises(ValueError, match="std is 0"):
        BandCalibration.fit(flat, truth, floor=0.0)
    assert BandCalibration.fit(flat, truth).floor > 0  # the floor alone makes the band
    some = samples.clone()
    some[:5, :, 1] = some[:5, :1, 1]  # half the pairs without spread: fit, with a warning of what it cannot cover
    with pytest.warns(UserWarning, match="cannot cover more than 0.5"):
        cal = BandCalibration.fit(some, truth, floor=0.0)
    assert all(math.isfinite(m) for m in cal.multipliers)


def test_file_round_trip_and_a_bad_file_names_itself(tmp_path):
    samples, truth = _gaussian_pairs(40, 4, spread=0.7, error=1.0, seed=7)
    cal = BandCalibration.fit(samples, truth, subjects=["a"])
    path = cal.save(tmp_path / "models" / "band_calibration.json")
    back = BandCalibration.load(path)
    assert back == cal
    assert json.loads(path.read_text())["calibrated_widths"]["2"] == pytest.approx(cal.half_width(2.0))
    bad = tmp_path / "bad.json"
    for text in ("not json", json.dumps({"ks": [1, 2]}), json.dumps({"ks": [2, 1], "multipliers": [1, 2],
                                                                    "num_samples": 4})):
        bad.write_text(text)
        with pytest.raises(ValueError, match="bad.json"):
            BandCalibration.load(bad)


def test_sample_diversity_equals_the_distance_to_the_truth_when_calibrated():
    samples, truth = _gaussian_pairs(300, 6, spread=1.0, error=1.0, seed=8)
    div = sample_diversity(samples[:, :, 1], truth[:, 1])
    assert div["ratio"] == pytest.approx(1.0, abs=0.03)
    half = sample_diversity(samples[:, :, 1] * 0.5 + 0.5 * samples[:, :, 1].mean(1, keepdim=True), truth[:, 1])
    assert half["pairwise_rms"] == pytest.approx(0.5 * div["pairwise_rms"], rel=1e-6)
    x = samples[:, :, 1]
    explicit = torch.stack([((x[:, a] - x[:, b]) ** 2) for a in range(6) for b in range(a + 1, 6)]).mean().sqrt()
    assert div["pairwise_rms"] == pytest.approx(float(explicit), rel=1e-9)


class _FakeSampler:
    """Draws futures around the template: enough of the IGGSampler interface for calibrate_band."""

    class diffusion:  # noqa: N801 - the attribute the evaluation reads
        covariate_embedding = None

    def sample(self, source, texts, covs, num_samples, generator=None, **kw):
        n = source.shape[0]
        noise = 0.05 * torch.randn((n * num_samples, 2, *source.shape[1:]), generator=generator)
        base = source.repeat_interleave(num_samples, 0)[:, None]
        return type("R", (), {"images": (base + noise).clamp(0, 1)})()


def test_calibrate_band_keeps_the_subjects_and_fits_validation_only():
    g = torch.Generator().manual_seed(0)
    src = 0.2 + 0.6 * torch.rand((6, 1, 8, 8), generator=g)
    tgt = (src + 0.1 * torch.randn(src.shape, generator=g)).clamp(0, 1)
    items = [{"subject": f"sub-{i // 2}", "text": "x"} for i in range(6)]
    cal = calibrate_band(_FakeSampler(), src, tgt, items, num_samples=4, generator=g)
    assert cal.subjects == ("sub-0", "sub-1", "sub-2") and cal.num_pairs == 6
    rep = band_report(_FakeSampler().sample(src, None, None, 4, generator=g).images[:, -1].reshape(6, 4, 1, 8, 8),
                      src, tgt, calibration=cal)
    assert rep["raw"]["coverage"][1] < rep["calibrated"]["coverage"][1]
    with pytest.raises(ValueError, match="validation split only"):
        calibrate_band(_FakeSampler(), src, tgt, items, split="test")
