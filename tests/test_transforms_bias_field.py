"""N4 bias-field correction removes an imposed smooth multiplicative bias."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from monai.data import MetaTensor
from test_transforms_phantom import (
    VENTRICLES,
    _pts3,
    _soft_ellipsoid,
    centered_affine,
    grid_points,
    head_phantom,
    rotation,
    sample,
)

from monai_igg.transforms import N4BiasFieldCorrection, N4BiasFieldCorrectiond


def _bias(points):
    """Smooth multiplicative field, about +-35 % over the head."""
    p = _pts3(points)
    return np.exp(0.35 * np.tanh(p @ np.array([0.05, 0.03, -0.04])) + 0.15 * np.cos(p[:, 1] / 12.0))


def _tissue(shape, aff):
    """One tissue class: brain minus (dilated) ventricles and eroded from its border."""
    brain = sample(lambda p: _soft_ellipsoid(_pts3(p), (0, 0, 0), (10.0, 13.0, 9.0)), shape, aff) > 0.5
    vent = sum(sample(lambda p, c=c, a=a: _soft_ellipsoid(_pts3(p), c, np.asarray(a) + 1.5), shape, aff)
               for c, a in VENTRICLES)
    return brain & (vent < 0.05)


def _cv(x, m):
    v = np.asarray(x)[m]
    return float(v.std() / v.mean())


@pytest.fixture(scope="module")
def biased3d():
    shape = (32, 32, 32)
    aff = centered_affine(shape, (1.5, 1.5, 1.5), rot=rotation("x", 20))
    clean = sample(lambda p: head_phantom(p, texture=0.0, marker=False), shape, aff)
    bias = _bias(grid_points(shape, aff)).reshape(shape)
    noise = np.random.default_rng(0).normal(0.0, 0.005, shape)
    img = MetaTensor(torch.from_numpy((clean * bias + noise).astype(np.float32))[None], affine=torch.tensor(aff),
                     meta={"filename_or_obj": "biased.nii.gz"})
    return img, clean, _tissue(shape, aff)


def test_n4_reduces_in_tissue_coefficient_of_variation_by_half(biased3d):
    img, clean, tissue = biased3d
    before = _cv(img.numpy()[0], tissue)
    assert before > 5 * _cv(clean, tissue)  # the imposed bias dominates the tissue's variation
    out = N4BiasFieldCorrection(shrink_factor=2, num_iterations=50, num_fitting_levels=3)(img)  # Otsu mask
    after = _cv(out.numpy()[0], tissue)
    assert after <= 0.5 * before, f"CV {before:.3f} -> {after:.3f}"
    # estimated on the shrunk image, applied at full resolution; geometry and metadata are kept
    assert out.shape == img.shape and isinstance(out, MetaTensor)
    np.testing.assert_allclose(out.affine.numpy(), img.affine.numpy())
    assert out.meta["filename_or_obj"] == "biased.nii.gz"


def test_dict_version_with_mask_key_and_bias_output(biased3d):
    img, _, tissue = biased3d
    head = (img.numpy() > 0.1).astype(np.float32)
    data = {"source": img, "head": MetaTensor(torch.from_numpy(head), affine=img.affine)}
    out = N4BiasFieldCorrectiond(["source"], mask_key="head", bias_key_postfix="bias", shrink_factor=2,
                                 num_iterations=(50, 50, 50))(data)
    assert _cv(out["source"].numpy()[0], tissue) <= 0.5 * _cv(img.numpy()[0], tissue)
    # corrected * bias reconstructs the input exactly
    np.testing.assert_allclose(out["source"].numpy() * out["source_bias"].numpy(), img.numpy(), rtol=1e-4, atol=1e-6)


def test_2d_correction():
    shape = (48, 48)
    aff = centered_affine(shape, (1.0, 1.0))
    clean = sample(lambda p: head_phantom(p, texture=0.0, marker=False), shape, aff)
    bias = _bias(grid_points(shape, aff)).reshape(shape)
    img = MetaTensor(torch.from_numpy((clean * bias).astype(np.float32))[None], affine=torch.tensor(aff))
    tissue = _tissue(shape, aff)
    out = N4BiasFieldCorrection(shrink_factor=2, num_fitting_levels=3)(img)
    assert _cv(out.numpy()[0], tissue) <= 0.5 * _cv(img.numpy()[0], tissue)


def test_errors():
    with pytest.raises(ValueError, match="shrink_factor"):
        N4BiasFieldCorrection(shrink_factor=0)
    with pytest.raises(ValueError, match="num_control_points"):
        N4BiasFieldCorrection(num_control_points=2, spline_order=3)
    img = MetaTensor(torch.rand(1, 16, 16, 16) + 0.1)
    with pytest.raises(ValueError, match="positive voxels"):
        N4BiasFieldCorrection(shrink_factor=1)(img, mask=torch.zeros(16, 16, 16))
    with pytest.raises(ValueError, match="mask spatial shape"):
        N4BiasFieldCorrection(shrink_factor=1)(img, mask=torch.ones(8, 8, 8))
