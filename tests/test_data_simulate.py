"""Simulated brain cohort: ground truth consistency, progression, determinism, caching; the demo pair."""

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from monai_igg.data import LongitudinalDataset, demo_pair, load_field, load_image, simulate_brain_cohort
from monai_igg.data.__main__ import main as cli
from monai_igg.geodesic import FluidMetric, integrate, jacobian_determinant, shoot, warp

# small and fast: 2D 64^2, 2 subjects with 2-3 follow-ups each, 5 Euler steps of EPDiff
KW = dict(
    spatial_dims=2,
    size=64,
    num_subjects=2,
    seed=7,
    num_followups=(2, 3),
    num_steps=5,
    method="euler",
    noise_std=0.0,
    fractions=(1.0, 0.0, 0.0),
)


@pytest.fixture(scope="module")
def cohorts(tmp_path_factory):
    root = tmp_path_factory.mktemp("cohorts")
    ad = simulate_brain_cohort(root / "ad", diagnosis_probs=(0.0, 0.0, 1.0), **KW)
    cn = simulate_brain_cohort(root / "cn", diagnosis_probs=(1.0, 0.0, 0.0), **KW)
    return ad, cn


def _entries(datalist):
    doc = json.loads(Path(datalist).read_text())
    root = Path(datalist).parent
    out = []
    for split in ("training", "validation", "test"):
        for e in doc.get(split, []):
            e = dict(e)
            for k in ("source", "target", "v0", "velocity", "detjac", "source_ventricles", "target_ventricles"):
                e[k] = root / e[k]
            out.append(e)
    return out


def _volume(path):
    return float(load_image(path).sum())


def test_ventricles_grow_with_interval_and_more_for_ad(cohorts):
    ad, cn = (_entries(c) for c in cohorts)
    assert {e["diagnosis"] for e in ad} == {"AD"} and {e["diagnosis"] for e in cn} == {"CN"}
    growth = {}
    for name, entries in (("AD", ad), ("CN", cn)):
        for sub in sorted({e["subject"] for e in entries}):
            fus = sorted((e for e in entries if e["subject"] == sub), key=lambda e: e["interval_years"])
            assert len(fus) >= 2
            vol0 = _volume(fus[0]["source_ventricles"])
            vols = [_volume(e["target_ventricles"]) for e in fus]
            jac = [float(load_image(e["detjac"])[load_image(e["source_ventricles"]) > 0.5].mean()) for e in fus]
            assert vol0 < vols[0] and all(a < b for a, b in zip(vols, vols[1:])), (name, sub, vol0, vols)
            assert 1.0 < jac[0] and all(a < b for a, b in zip(jac, jac[1:])), (name, sub, jac)
            growth[(name, sub)] = (vols[-1] / vol0 - 1.0) / fus[-1]["interval_years"]  # relative growth per year
            assert fus[0]["ventricle_volume_target"] > fus[0]["ventricle_volume_source"]
    # same seed -> same subjects (anatomy, age, intervals); only the diagnosis differs
    for sub in {s for _, s in growth}:
        assert growth[("AD", sub)] > 2.0 * growth[("CN", sub)] > 0


def test_ground_truth_is_a_consistent_diffeomorphic_geodesic(cohorts):
    metric = FluidMetric(alpha=3.0, gamma=1.0, power=3.0)
    for e in _entries(cohorts[0]):
        detjac = load_image(e["detjac"])
        assert float(detjac.min()) > 0.0  # no folding anywhere
        v0 = load_field(e["v0"], squeeze_time=True)
        vs = load_field(e["velocity"])
        assert vs.shape == (6, 2, 64, 64) and torch.allclose(vs[0], v0)
        # re-shooting the stored v0 reproduces the stored geodesic and the target exactly (noise_std=0)
        vs2 = shoot(v0[None].double(), metric, num_steps=5, method="euler")
        assert torch.allclose(vs2[0].float(), vs, atol=1e-4)
        phi, phi_inv = integrate(vs2)
        src, tgt = load_image(e["source"]), load_image(e["target"])
        assert torch.allclose(warp(src[None].double(), phi_inv[:, -1])[0].float(), tgt, atol=1e-4)
        assert torch.allclose(jacobian_determinant(phi[:, -1])[0].float(), detjac, atol=1e-4)
        # every follow-up of a subject lies on one ray: v0 is proportional to the interval
    by_sub = {}
    for e in _entries(cohorts[0]):
        by_sub.setdefault(e["subject"], []).append(e)
    for fus in by_sub.values():
        a, b = fus[0], fus[1]
        va, vb = load_field(a["v0"], squeeze_time=True), load_field(b["v0"], squeeze_time=True)
        assert torch.allclose(va / a["interval_years"], vb / b["interval_years"], atol=1e-5)


def _digest(root):
    return {
        str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(Path(root).rglob("*"))
        if p.is_file()
    }


def test_same_seed_gives_identical_files_and_cache_is_reused(cohorts, tmp_path):
    # subject i depends only on (seed, i): a 1-subject cohort reproduces sub-000 bit for bit
    one = simulate_brain_cohort(tmp_path / "ad", diagnosis_probs=(0.0, 0.0, 1.0), **{**KW, "num_subjects": 1})
    ref = _digest(Path(cohorts[0]).parent / "sub-000")
    assert len(ref) >= 9 and _digest(Path(one).parent / "sub-000") == ref
    stamp = {p: p.stat().st_mtime_ns for p in Path(one).parent.rglob("*.nii.gz")}
    simulate_brain_cohort(tmp_path / "ad", diagnosis_probs=(0.0, 0.0, 1.0), **{**KW, "num_subjects": 1})  # cached
    assert {p: p.stat().st_mtime_ns for p in stamp} == stamp
    # a different parameter invalidates the cache
    simulate_brain_cohort(
        tmp_path / "ad", diagnosis_probs=(0.0, 0.0, 1.0), **{**KW, "num_subjects": 1, "noise_std": 0.02}
    )
    doc = json.loads(Path(one).read_text())
    assert doc["params"]["noise_std"] == 0.02
    assert all(p.stat().st_mtime_ns != t for p, t in stamp.items() if "ses-0.nii" in p.name)
    assert _digest(Path(one).parent / "sub-000") != ref  # noisy images now
    assert (Path(one).parent / "LICENSE_MNI.txt").is_file()


def test_cohort_feeds_the_dataset(cohorts):
    ds = LongitudinalDataset(cohorts[0], cache_rate=0.0)
    it = ds[0]
    assert it["source"].shape == (1, 64, 64) and it["velocity"].shape == (6, 2, 64, 64)
    assert it["v0"].shape == (2, 64, 64)
    assert "Alzheimer's disease" in it["text"]
    assert float(it["covariates"][0]) == pytest.approx(it["interval_years"] / 5.0)  # DEFAULT_COVARIATES scale
    assert it["covariates"][-1] == 1.0  # one-hot AD
    zooms = torch.linalg.norm(it["source"].affine[:3, :3], dim=0)[:2]
    assert torch.allclose(zooms.double(), torch.tensor([3.0, 3.0], dtype=torch.float64))


def test_3d_cohort_and_cli(tmp_path):
    out = tmp_path / "c3"
    rc = cli(
        [
            "simulate-brain",
            "--out",
            str(out),
            "--spatial-dims",
            "3",
            "--size",
            "32",
            "--num-subjects",
            "1",
            "--seed",
            "3",
            "--num-steps",
            "4",
            "--method",
            "euler",
            "--num-followups",
            "1",
            "1",
            "--val-fraction",
            "0",
            "--test-fraction",
            "0",
        ]
    )
    assert rc == 0
    (e,) = _entries(out / "datalist.json")
    assert load_image(e["source"]).shape == (1, 32, 32, 32)
    assert load_field(e["velocity"]).shape == (5, 3, 32, 32, 32)
    assert float(load_image(e["detjac"]).min()) > 0
    assert _volume(e["target_ventricles"]) > _volume(e["source_ventricles"])
    assert cli(["simulate-brain", "--out", str(out), "--size", "2"]) == 2  # bad size: clear error, exit 2


def test_field_of_view_cohort_has_finer_voxels_and_its_own_hash(tmp_path):
    common = dict(spatial_dims=3, size=16, num_subjects=1, seed=3, num_steps=4, method="euler",
                  num_followups=(1, 1), fractions=(1.0, 0.0, 0.0))
    whole = simulate_brain_cohort(tmp_path / "whole", **common)
    boxed = simulate_brain_cohort(tmp_path / "boxed", field_of_view_mm=104, **common)
    doc_whole, doc_boxed = json.loads(whole.read_text()), json.loads(boxed.read_text())
    assert "field_of_view_mm" not in doc_whole["params"]  # cohorts cached before the option keep their hash
    assert doc_boxed["params"]["field_of_view_mm"] == [104.0] * 3
    assert doc_boxed["params_hash"] != doc_whole["params_hash"]
    assert doc_whole["voxel_mm"] == pytest.approx(13.0) and doc_boxed["voxel_mm"] == pytest.approx(6.5)
    (e,) = _entries(boxed)
    assert _volume(e["target_ventricles"]) > _volume(e["source_ventricles"])
    with pytest.raises(ValueError, match="field_of_view_mm"):
        simulate_brain_cohort(tmp_path / "bad", field_of_view_mm=500, **common)
    assert not (tmp_path / "bad").exists()


def test_demo_pair():
    d = demo_pair(spatial_dims=2, size=64, seed=0, num_steps=4)
    assert d["source"].shape == d["target"].shape == (1, 64, 64)
    assert d["velocities"].shape == (5, 2, 64, 64) and torch.equal(d["velocities"][0], d["v0"])
    speed = d["v0"].square().sum(0).sqrt().max()
    assert float(speed) == pytest.approx(3.0, rel=1e-5)
    assert float(d["detjac"].min()) > 0
    assert torch.allclose(warp(d["source"][None].as_tensor(), d["phi_inv"][None, -1])[0], d["target"].as_tensor())
    grown = warp(d["ventricles"][None].as_tensor(), d["phi_inv"][None, -1]).sum()
    assert float(grown) > 1.1 * float(d["ventricles"].sum())
    assert not torch.allclose(d["source"], d["target"])
    d2 = demo_pair(seed=0, num_steps=4)
    assert torch.equal(d["target"], d2["target"])
    assert np.allclose(d["target"].affine, d["source"].affine)


def test_bad_arguments_and_folding_guard(tmp_path):
    with pytest.raises(ValueError, match="spatial_dims"):
        simulate_brain_cohort(tmp_path, spatial_dims=4)
    with pytest.raises(ValueError, match=r"no rate for diagnosis labels \['PD'\]"):
        simulate_brain_cohort(tmp_path, diagnosis_labels=("CN", "PD"), diagnosis_probs=None)
    with pytest.raises(ValueError, match="diagnosis_probs"):
        simulate_brain_cohort(tmp_path, diagnosis_probs=(0.5, 0.5))
    # absurd rates would fold the "ground truth": refused instead of written
    with pytest.raises(ValueError, match="folds"):
        simulate_brain_cohort(
            tmp_path / "fold",
            **{**KW, "num_subjects": 1, "num_followups": (1, 1)},
            interval_range=(1.5, 1.5),
            diagnosis_probs=(0, 0, 1),
            ventricle_rate_mm={"CN": 1, "MCI": 1, "AD": 40.0},
        )
