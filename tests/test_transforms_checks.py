"""Bad input: non-finite voxels, disagreeing shapes, missing files -> errors naming what and where."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from monai.data import MetaTensor
from monai.transforms import EnsureChannelFirstd, LoadImaged
from test_transforms_phantom import centered_affine, save_nifti

from monai_igg.transforms import CheckFilesExistd, CheckSameShape, CheckSameShaped, EnsureFinite, EnsureFinited


def _load(path, key="source"):
    d = LoadImaged([key], image_only=True)({key: path})
    return EnsureChannelFirstd([key])(d)


def test_nan_and_inf_voxels_raise_naming_key_file_and_count(tmp_path):
    arr = np.random.default_rng(0).random((6, 7, 8)).astype(np.float32)
    arr[1, 2, 3] = np.nan
    arr[4, 4, 4] = np.nan
    arr[0, 0, 0] = np.inf
    path = save_nifti(tmp_path / "scan_with_nan.nii.gz", arr, centered_affine((6, 7, 8), (1, 1, 1)))
    data = _load(path)
    with pytest.raises(ValueError) as err:
        EnsureFinited(["source"])(data)
    msg = str(err.value)
    assert "scan_with_nan.nii.gz" in msg and "'source'" in msg
    assert "3 non-finite voxel(s) (2 NaN, 1 Inf)" in msg
    assert "replace_with" in msg  # tells the user about the explicit option


def test_replace_with_repairs_only_the_bad_voxels(tmp_path, caplog):
    arr = np.ones((5, 5, 5), np.float32)
    arr[2, 2, 2] = np.nan
    arr[0, 1, 2] = -np.inf
    path = save_nifti(tmp_path / "b.nii.gz", arr, np.eye(4))
    data = _load(path)
    with caplog.at_level("WARNING"):
        out = EnsureFinited(["source"], replace_with=0.0)(data)
    img = out["source"]
    assert isinstance(img, MetaTensor) and torch.isfinite(img).all()
    assert img[0, 2, 2, 2] == 0 and img[0, 0, 1, 2] == 0 and img.sum() == 125 - 2
    assert "b.nii.gz" in caplog.text and "2 non-finite" in caplog.text
    # the input is not modified in place, numpy works too
    assert torch.isnan(data["source"]).any()
    np.testing.assert_array_equal(EnsureFinite(replace_with=-1.0)(np.array([np.nan, 1.0])), [-1.0, 1.0])
    with pytest.raises(ValueError, match="finite number"):
        EnsureFinite(replace_with=float("nan"))


def test_shape_mismatch_names_both_keys_shapes_and_files():
    a = MetaTensor(torch.zeros(1, 32, 32), meta={"filename_or_obj": "/data/s1_baseline.nii.gz"})
    b = MetaTensor(torch.zeros(1, 32, 30), meta={"filename_or_obj": "/data/s1_followup.nii.gz"})
    with pytest.raises(ValueError) as err:
        CheckSameShaped(["source", "target"])({"source": a, "target": b})
    msg = str(err.value)
    for part in ("'source'", "'target'", "(32, 32)", "(32, 30)", "s1_baseline.nii.gz", "s1_followup.nii.gz"):
        assert part in msg
    # same shape passes; different grids are caught only when asked
    c = MetaTensor(torch.zeros(1, 32, 32), affine=torch.diag(torch.tensor([2.0, 2.0, 1.0, 1.0])))
    assert CheckSameShaped(["source", "target"])({"source": a, "target": c})["target"] is c
    with pytest.raises(ValueError, match="grids disagree"):
        CheckSameShape(check_affine=True)(a, c)


def test_missing_file_names_key_path_and_entry(tmp_path):
    good = save_nifti(tmp_path / "ok.nii.gz", np.zeros((4, 4, 4)), np.eye(4))
    entry = {"source": good, "target": str(tmp_path / "gone.nii.gz"), "subject": "OAS30001"}
    with pytest.raises(FileNotFoundError) as err:
        CheckFilesExistd(["source", "target"])(entry)
    msg = str(err.value)
    assert "'target'" in msg and "gone.nii.gz" in msg and "OAS30001" in msg
    assert CheckFilesExistd(["source"])(entry)["source"] == good
