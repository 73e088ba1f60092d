"""Dose-response evaluation with known answers, and the simulator's counterfactual ground truth."""

from __future__ import annotations

import json
import os
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from monai_igg.data import simulate_brain_cohort
from monai_igg.data.datalist import load_longitudinal_datalist
from monai_igg.data.io import load_field, load_image
from monai_igg.data.simulate import ground_truth_response, progression_velocity
from monai_igg.evaluation import evaluate_dose_response, report_summary

S = (8, 8)


class StubSampler:
    """Stands in for IGGSampler: the DetJac of every sample is set by the requested covariates."""

    def __init__(self, follows: bool, noise: float = 0.01):
        self.follows = follows
        self.noise = noise
        self.device = torch.device("cpu")
        self.diffusion = SimpleNamespace(covariate_embedding=object())

    def sample(self, templates, texts, covariates, num_samples=1, generator=None, **kwargs):
        n = templates.shape[0]
        rate = {"CN": 0.02, "MCI": 0.05, "AD": 0.10}
        if self.follows:
            level = torch.tensor([1.0 + rate[c["diagnosis"]] * c["interval_years"] for c in covariates])
        else:  # ignores the instruction: a subject-independent random change
            level = 1.05 + 0.05 * torch.rand(n, generator=generator)
        level = level.repeat_interleave(num_samples)
        level = level + self.noise * torch.randn(level.shape, generator=generator)
        detjac = level.reshape(-1, 1, 1, 1, 1).expand(-1, 3, 1, *S).clone()
        return SimpleNamespace(detjac=detjac, template_index=torch.arange(n).repeat_interleave(num_samples))


def _items(num_subjects: int = 12):
    gen = torch.Generator().manual_seed(0)
    out = []
    for i in range(num_subjects):
        region = torch.zeros(1, *S)
        region[:, 2:5, 3:6] = 1.0
        out.append({"subject": f"s{i}", "source": torch.rand(1, *S, generator=gen), "source_ventricles": region,
                    "age": 70.0 + i, "sex": "F", "diagnosis": "MCI", "interval_years": 1.0})
    return out


def _run(sampler, **kw):
    return evaluate_dose_response(
        sampler, _items(), dose_values=(0.5, 1.0, 2.0, 3.0, 4.0, 5.0), dose_groups={"diagnosis": ["CN", "AD"]},
        dose_samples=2, seed=0, **kw,
    )


def test_a_sampler_that_follows_the_dose_gives_rho_one(tmp_path):
    rep = _run(StubSampler(follows=True, noise=0.0), plot_path=tmp_path / "dose.png", training_range=(0.5, 4.5))
    for g in ("CN", "AD"):
        assert rep["groups"][g]["spearman"] == pytest.approx(1.0, abs=0.05)  # ties only between templates
        assert rep["groups"][g]["spearman_of_means"] == pytest.approx(1.0)
    assert rep["last_group_above_first_fraction"] == 1.0
    assert rep["groups"]["AD"]["mean_response_per_value"][-1] == pytest.approx(1.5)
    assert rep["training_range"] == [0.5, 4.5]
    assert (tmp_path / "dose.png").stat().st_size > 1000


def test_a_sampler_that_ignores_the_dose_gives_rho_near_zero():
    rep = _run(StubSampler(follows=False))
    for g in ("CN", "AD"):
        assert abs(rep["groups"][g]["spearman"]) < 0.3
    assert 0.25 < rep["last_group_above_first_fraction"] < 0.75
    assert "ground_truth" not in rep  # no simulated cohort: no ground truth is invented


def test_dose_groups_take_one_covariate():
    with pytest.raises(ValueError, match="one covariate"):
        evaluate_dose_response(StubSampler(True), _items(), dose_groups={"diagnosis": ["CN"], "sex": ["F"]})


@pytest.fixture(scope="module")
def cohort(tmp_path_factory):
    return simulate_brain_cohort(tmp_path_factory.mktemp("gt") / "c", size=32, num_subjects=3, seed=5)


def test_counterfactual_ground_truth_reproduces_the_simulated_follow_ups(cohort):
    doc = json.loads(cohort.read_text())
    entries = load_longitudinal_datalist(cohort, "training")
    assert entries, "the tiny cohort has training pairs"
    for e in entries:
        d = load_field(e["progression"])
        mask = (load_image(e["source_ventricles"]).as_tensor() > 0.5).to(torch.float64)
        truth = ground_truth_response(d, mask, doc["params"], doc["voxel_mm"], e["diagnosis"], e["age"],
                                      e["interval_years"])
        assert truth == pytest.approx(e["detjac_mean_ventricles"], abs=1e-5)
        v0 = progression_velocity(d, doc["params"], doc["voxel_mm"], e["diagnosis"], e["age"], e["interval_years"])
        gt_v0 = load_field(e["v0"], squeeze_time=True)
        assert torch.allclose(v0[0].float(), gt_v0, atol=1e-5)
    # more years, or a faster diagnosis, expand the ventricles more
    e = entries[0]
    d = load_field(e["progression"])
    region = load_image(e["source_ventricles"]).as_tensor()
    resp = [ground_truth_response(d, region, doc["params"], doc["voxel_mm"], dx, e["age"], t)
            for dx in ("CN", "AD") for t in (1.0, 3.0)]
    assert resp[0] < resp[1] and resp[2] < resp[3] and resp[0] < resp[2]
    with pytest.raises(ValueError, match="unknown diagnosis"):
        progression_velocity(d, doc["params"], doc["voxel_mm"], "PD", 70.0, 1.0)
    with pytest.raises(ValueError, match="directions"):
        progression_velocity(d[0], doc["params"], doc["voxel_mm"], "CN", 70.0, 1.0)


def test_dose_response_reports_the_simulated_truth(cohort):
    from monai_igg.data import LongitudinalDataset

    ds = LongitudinalDataset(cohort, data_list_key="training", load_ground_truth=True)
    items = [ds[i] for i in range(len(ds))]

    class TruthSampler(StubSampler):
        """Returns the true DetJac map of each requested future, so that the error must be ~0."""

        def sample(self, templates, texts, covariates, num_samples=1, generator=None, **kwargs):
            from monai_igg import geodesic as g

            doc = json.loads(cohort.read_text())
            rows = []
            for c in covariates:
                item = next(i for i in items if abs(i["age"] - c["age"]) < 1e-9)
                d = load_field(item["progression"])
                v0 = progression_velocity(d, doc["params"], doc["voxel_mm"], c["diagnosis"], c["age"],
                                          c["interval_years"])
                m = doc["params"]["metric"]
                metric = g.FluidMetric(m["alpha"], m["gamma"], m["power"])
                phi, _ = g.integrate(g.shoot(v0, metric, num_steps=doc["params"]["num_steps"], method="rk4"))
                dj = g.jacobian_determinant(phi[:, -1]).float()
                rows.append(dj[:, None].expand(1, 3, *dj.shape[1:]))
            detjac = torch.cat(rows).repeat_interleave(num_samples, dim=0)
            idx = torch.arange(len(covariates)).repeat_interleave(num_samples)
            return SimpleNamespace(detjac=detjac, template_index=idx)

    rep = evaluate_dose_response(TruthSampler(True), items, datalist=cohort, dose_values=(1.0, 2.0),
                                 dose_groups={"diagnosis": ["CN", "AD"]}, dose_samples=1)
    assert rep["ground_truth"]["mean_absolute_error"] < 1e-4
    assert rep["ground_truth"]["spearman_vs_ground_truth"] == pytest.approx(1.0)
    assert rep["groups"]["AD"]["ground_truth_per_value"][1] > rep["groups"]["CN"]["ground_truth_per_value"][1]


def test_report_summary_names_every_figure(tmp_path):
    dose = _run(StubSampler(follows=True, noise=0.0))
    report = {
        "pairs": 4,
        "geodesic": {"v0_relative_l2_vs_ground_truth": 0.4},
        "generation": {"fraction_samples_without_folding": 1.0, "detjac_min": 0.8, "detjac_max": 1.3,
                       "ssim_mean_sample": 0.97, "ssim_template": 0.95,
                       "region_response": {"region": "ventricles", "spearman_vs_ground_truth": 0.9,
                                           "mean_absolute_error": 0.01, "mean_true_change": 0.1}},
        "dose_response": dose,
    }
    text = report_summary(report, os.path.join("out", "report.md"))
    for needle in ("dose-response CN: Spearman rho 1.00", "AD > CN", "100 %", "relative L2 0.40",
                   "fold-free", "Spearman 0.90", os.path.join("out", "report.md")):
        assert needle in text, needle
    assert np.isfinite(dose["groups"]["CN"]["std_response_per_value"]).all()
