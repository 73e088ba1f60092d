"""MONAI (RAS affine) <-> SimpleITK (LPS origin/spacing/direction) conversion."""

from __future__ import annotations

import numpy as np
import pytest
import SimpleITK as sitk
import torch
from monai.transforms import LoadImage
from test_transforms_phantom import centered_affine, rotation, save_nifti

from monai_igg.transforms import affine_to_sitk_geometry, array_to_sitk, sitk_geometry_to_affine, sitk_to_array
from monai_igg.transforms._sitk import get_affine, resample_channels


@pytest.mark.parametrize("spatial_dims", [2, 3])
def test_geometry_matches_itk_own_nifti_reader(tmp_path, spatial_dims):
    """Our conversion of MONAI's loaded affine must equal what ITK itself reads from the file."""
    rng = np.random.default_rng(0)
    shape = (7, 8, 9)[:spatial_dims]
    if spatial_dims == 3:
        aff = centered_affine(shape, (1.2, 0.9, 2.0), rot=rotation("z", 30) @ rotation("x", 20), flips=(-1, 1, 1),
                              center=(10.0, -20.0, 5.0))
    else:
        aff = np.eye(4)
        aff[:2, :2] = rotation("z", 35)[:2, :2] @ np.diag([1.2, 1.5])
        aff[:2, 3] = (3.0, -4.0)
    arr = rng.random(shape).astype(np.float32)
    path = save_nifti(tmp_path / "a.nii.gz", arr, aff)
    img = LoadImage(image_only=True, ensure_channel_first=True)(path)
    ours = array_to_sitk(img[0], get_affine(img, spatial_dims))
    itk = sitk.ReadImage(path)
    np.testing.assert_allclose(ours.GetOrigin(), itk.GetOrigin(), atol=1e-4)
    np.testing.assert_allclose(ours.GetSpacing(), itk.GetSpacing(), atol=1e-5)
    np.testing.assert_allclose(ours.GetDirection(), itk.GetDirection(), atol=1e-5)
    np.testing.assert_array_equal(sitk.GetArrayFromImage(ours), sitk.GetArrayFromImage(itk))
    np.testing.assert_array_equal(sitk_to_array(ours), img[0].numpy())


def test_affine_round_trip_including_shear():
    aff = np.array([[1.1, 0.3, 0.0, 4.0], [0.0, -0.9, 0.2, -2.0], [0.1, 0.0, 2.0, 7.0], [0, 0, 0, 1]])
    o, s, d = affine_to_sitk_geometry(aff, 3)
    np.testing.assert_allclose(sitk_geometry_to_affine(o, s, d), aff, atol=1e-12)
    with pytest.raises(ValueError, match="invertible"):
        affine_to_sitk_geometry(np.diag([1.0, 0.0, 1.0, 1.0]), 3)


def test_identity_resampling_through_world_coordinates_moves_content_to_new_grid():
    """A voxel at world point p must land on the output voxel whose world position is p."""
    src_aff = centered_affine((9, 9, 9), (2.0, 2.0, 2.0), flips=(-1, 1, 1))
    arr = np.zeros((1, 9, 9, 9), np.float32)
    arr[0, 2, 6, 4] = 1.0
    world = src_aff @ np.array([2, 6, 4, 1.0])
    dst_aff = centered_affine((18, 18, 18), (1.0, 1.0, 1.0))
    out = resample_channels(torch.as_tensor(arr), src_aff, (18, 18, 18), dst_aff, None, "nearest")
    idx = np.argwhere(out[0] > 0.5).mean(0)
    np.testing.assert_allclose(dst_aff @ np.r_[idx, 1.0], world, atol=1.0)
