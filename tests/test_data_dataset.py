"""LongitudinalDataset: items, covariate encoding, text, ground truth, and loading errors."""

import gzip

import numpy as np
import pytest
import torch

from monai_igg.data import (
    DataLoadError,
    LongitudinalDataset,
    PersistentLongitudinalDataset,
    build_text,
    encode_covariates,
    load_field,
    save_field,
    save_image,
    write_datalist,
)

AFFINE = np.array([[0.0, -1.2, 0.0, 10.0], [0.9, 0.0, 0.0, -5.0], [0.0, 0.0, 2.0, 3.0], [0, 0, 0, 1.0]])


def _cohort(tmp_path, n=3, shape=(12, 10)):
    rng = np.random.default_rng(0)
    entries = []
    for i in range(n):
        src = save_image(rng.random(shape), tmp_path / f"s{i}" / "a.nii.gz", AFFINE)
        tgt = save_image(rng.random(shape), tmp_path / f"s{i}" / "b.nii.gz", AFFINE)
        vel = save_field(torch.randn(4, len(shape), *shape), tmp_path / f"s{i}" / "v.nii.gz", AFFINE)
        entries.append(
            {
                "source": str(src),
                "target": str(tgt),
                "subject": f"s{i}",
                "age": 60.0 + 5 * i,
                "sex": "MF"[i % 2],
                "diagnosis": ("CN", "MCI", "AD")[i % 3],
                "interval_years": 1.0 + i,
                "velocity": str(vel),
            }
        )
    return entries


def test_items_covariates_text_and_ground_truth(tmp_path):
    entries = _cohort(tmp_path)
    entries[2]["text"] = "custom instruction"
    path = write_datalist(tmp_path / "dl.json", entries, metadata={"task": "brain"})
    ds = LongitudinalDataset(path)
    assert len(ds) == 3
    assert ds.covariate_names == [
        "interval_years",
        "age",
        "sex_F",
        "sex_M",
        "diagnosis_CN",
        "diagnosis_MCI",
        "diagnosis_AD",
    ]
    it = ds[1]
    assert it["source"].shape == (1, 12, 10) and it["target"].shape == (1, 12, 10)
    assert np.allclose(it["source"].affine.numpy(), AFFINE)  # the affine travels with the image
    # the same centring and scale as the model's covariate tokens (networks.covariates): interval / 5,
    # (age - 75) / 10, one-hot sex and diagnosis
    assert torch.allclose(it["covariates"], torch.tensor([0.4, -1.0, 1.0, 0.0, 0.0, 1.0, 0.0]))
    assert it["text"] == "65-year-old female, mild cognitive impairment; follow-up after 2.0 years"
    assert ds[2]["text"] == "custom instruction"
    assert it["velocity"].shape == (4, 2, 12, 10)
    assert torch.allclose(it["velocity"], load_field(entries[1]["velocity"]))
    # custom wording from arguments, not code
    ds2 = LongitudinalDataset(
        path, text_templates={"progression": "{diagnosis} +{interval_years:.0f}y"}, cache_rate=0.0
    )
    assert ds2[0]["text"] == "CN +1y"


def test_encoders_reject_unknown_values():
    e = {"interval_years": 1.0, "age": 70.0, "sex": "M", "diagnosis": "FTD"}
    with pytest.raises(ValueError, match=r"allowed labels are \['CN', 'MCI', 'AD'\]"):
        encode_covariates(e)
    with pytest.raises(ValueError, match="field"):
        build_text({"age": 1}, templates={"description": "{nope}"})


def test_missing_file_is_named_with_entry(tmp_path):
    entries = _cohort(tmp_path)
    (tmp_path / "s2" / "b.nii.gz").unlink()
    with pytest.raises(FileNotFoundError, match=r"entry 2 \(subject 's2', key 'target'\).*s2/b\.nii\.gz"):
        LongitudinalDataset(entries)


def test_corrupt_nifti_is_named_with_entry(tmp_path):
    entries = _cohort(tmp_path)
    path = tmp_path / "s1" / "a.nii.gz"
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])  # truncated gzip stream
    with pytest.raises(DataLoadError, match=r"s1/a\.nii\.gz.*entry 1 \(subject 's1', key 'source'\)"):
        LongitudinalDataset(entries)
    # lazily loaded (no cache): the error appears on access, equally clear
    ds = LongitudinalDataset(entries, cache_rate=0.0)
    ds[0]
    with pytest.raises(DataLoadError, match=r"entry 1"):
        ds[1]


def test_gzip_payload_corruption_is_detected(tmp_path):
    entries = _cohort(tmp_path, n=1)
    path = tmp_path / "s0" / "b.nii.gz"
    raw = bytearray(gzip.decompress(path.read_bytes()))
    comp = bytearray(gzip.compress(bytes(raw)))
    comp[-6] ^= 0xFF  # break the CRC / length trailer
    path.write_bytes(bytes(comp))
    with pytest.raises(DataLoadError, match=r"b\.nii\.gz"):
        LongitudinalDataset(entries)[0]


def test_nan_voxels_error_or_explicit_replacement(tmp_path):
    entries = _cohort(tmp_path, n=2)
    img = np.random.default_rng(1).random((12, 10))
    img[3, 4] = np.nan
    img[5, 5] = np.inf
    save_image(img, entries[1]["target"], AFFINE)
    with pytest.raises(DataLoadError, match=r"entry 1 \(subject 's1', key 'target'\)\] contains 1 NaN and 1 Inf"):
        LongitudinalDataset(entries)
    ds = LongitudinalDataset(entries, nan_policy="replace", nan_value=-1.0)
    t = ds[1]["target"]
    assert torch.isfinite(t).all() and float(t[0, 3, 4]) == -1.0 and float(t[0, 5, 5]) == -1.0
    with pytest.raises(ValueError, match="nan_policy"):
        LongitudinalDataset(entries, nan_policy="ignore")


def test_shape_mismatch_is_reported(tmp_path):
    entries = _cohort(tmp_path, n=2)
    save_image(np.zeros((12, 11)), entries[0]["target"], AFFINE)
    ds = LongitudinalDataset(entries, load_ground_truth=False)
    with pytest.raises(ValueError, match=r"entry 0 \(subject 's0'\).*\(12, 10\) vs \(12, 11\)"):
        ds[0]


def test_user_transforms_and_persistent_cache(tmp_path):
    from monai.transforms import Lambdad

    entries = _cohort(tmp_path, n=2)
    scale = Lambdad(keys=("source",), func=lambda x: 2 * x)
    ds = PersistentLongitudinalDataset(entries, cache_dir=tmp_path / "cache", transform=scale)
    a = ds[0]
    assert any((tmp_path / "cache").iterdir())  # the deterministic part is on disk
    ds_again = PersistentLongitudinalDataset(entries, cache_dir=tmp_path / "cache", transform=scale)
    b = ds_again[0]
    assert torch.allclose(a["source"], b["source"])
    plain = LongitudinalDataset(entries, cache_rate=0.0)[0]
    assert torch.allclose(a["source"], 2 * plain["source"])


@pytest.mark.parametrize("shape", [(2, 8, 9), (3, 2, 8, 9), (1, 2, 8, 9), (3, 5, 6, 7), (4, 3, 5, 6, 7)])
def test_field_roundtrip_keeps_layout_and_affine(tmp_path, shape):
    f = torch.randn(*shape)
    path = save_field(f, tmp_path / "f.nii.gz", AFFINE)
    geodesic = len(shape) == 5 or (len(shape) == 4 and shape[1] == 2)
    g = load_field(path, squeeze_time=not geodesic)
    assert g.shape == f.shape and torch.equal(g, f)
    import nibabel as nib

    img = nib.load(str(path))
    assert np.allclose(img.affine, AFFINE) and img.header.get_intent()[0] == "vector"
    with pytest.raises(ValueError, match="field"):
        save_field(torch.randn(3, 8, 9), tmp_path / "bad.nii.gz")
