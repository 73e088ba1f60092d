"""Affine pre-alignment to a template: recovery of a known affine, shared transform, metadata, inverse."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from monai.data import MetaTensor
from monai.transforms import Compose
from test_transforms_phantom import (
    MARKER_CENTER,
    MARKER_RADIUS,
    VENTRICLES,
    _soft_ellipsoid,
    centered_affine,
    dice,
    grid_points,
    head_phantom,
    rotation,
    sample,
)

from monai_igg.transforms import (
    DEFAULT_ALIGN_META_KEY,
    AffineAlign,
    AffineAlignd,
    apply_template_alignment,
    invert_template_alignment,
    transform_points,
)
from monai_igg.transforms._sitk import ras_to_lps_matrix

TPL_SHAPE = (32, 32, 32)
TPL_SPACING = 1.5
TPL_AFF = centered_affine(TPL_SHAPE, (TPL_SPACING,) * 3)
SRC_SHAPE = (36, 34, 30)
# oblique, anisotropic, axis-flipped subject grid
SRC_AFF = centered_affine(SRC_SHAPE, (1.6, 1.7, 1.9), rot=rotation("y", 12) @ rotation("z", -8), flips=(1, -1, 1))


def _axis_rotation(axis, degrees):
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    k = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    t = np.deg2rad(degrees)
    return np.eye(3) + np.sin(t) * k + (1 - np.cos(t)) * k @ k


def known_affine(spatial_dims=3):
    """World map M (RAS): 10 deg rotation, 1.1 isotropic scale, 5 mm shift; subject(M x) = template(x)."""
    m = np.eye(spatial_dims + 1)
    if spatial_dims == 3:
        m[:3, :3] = 1.1 * _axis_rotation((0.3, -0.4, 1.0), 10.0)
        shift = np.array([3.0, -2.0, 3.5])
    else:
        m[:2, :2] = 1.1 * rotation("z", 10.0)[:2, :2]
        shift = np.array([4.0, -3.0])
    m[:spatial_dims, spatial_dims] = 5.0 * shift / np.linalg.norm(shift)
    return m


def label_phantom(points):
    """0 background, 1/2 ventricles, 3 marker."""
    lab = np.zeros(len(points))
    for i, (c, a) in enumerate(VENTRICLES):
        lab[_soft_ellipsoid(points, c, a) > 0.5] = i + 1
    lab[_soft_ellipsoid(points, MARKER_CENTER, (MARKER_RADIUS,) * 3) > 0.5] = 3
    return lab


@pytest.fixture(scope="module")
def pair3d():
    m = known_affine(3)
    m_inv = np.linalg.inv(m)
    tpl = MetaTensor(torch.from_numpy(sample(head_phantom, TPL_SHAPE, TPL_AFF))[None], affine=torch.tensor(TPL_AFF))
    src = sample(head_phantom, SRC_SHAPE, SRC_AFF, world_map=m_inv)
    lab = sample(label_phantom, SRC_SHAPE, SRC_AFF, world_map=m_inv)
    meta = {"filename_or_obj": "subject.nii.gz"}
    data = {
        "source": MetaTensor(torch.from_numpy(src)[None], affine=torch.tensor(SRC_AFF), meta=dict(meta)),
        # another contrast of the same session: MI must not care about the intensity mapping
        "target": MetaTensor(torch.from_numpy(1.0 - src / src.max())[None], affine=torch.tensor(SRC_AFF)),
        "label": MetaTensor(torch.from_numpy(lab)[None], affine=torch.tensor(SRC_AFF)),
    }
    return tpl, data, m


def _mean_displacement_vox(info, m, shape, aff, spacing):
    fg = sample(lambda p: head_phantom(p) > 0.05, shape, aff).ravel() > 0
    pts = grid_points(shape, aff)[fg]
    r = pts.shape[1]
    true = pts @ m[:r, :r].T + m[:r, r]
    return float(np.linalg.norm(transform_points(pts, info) - true, axis=1).mean() / spacing)


def test_recovers_known_affine_3d_and_resamples_onto_template_grid(pair3d):
    tpl, data, m = pair3d
    align = AffineAlign(tpl)
    out = align(data["source"])
    info = out.meta[DEFAULT_ALIGN_META_KEY]
    err = _mean_displacement_vox(info, m, TPL_SHAPE, TPL_AFF, TPL_SPACING)
    assert err <= 1.0, f"mean displacement {err:.3f} voxels"
    # output lives on the template grid and looks like the template
    assert out.shape == (1, *TPL_SHAPE)
    np.testing.assert_allclose(out.affine.numpy(), TPL_AFF, atol=1e-6)
    assert np.corrcoef(out.numpy().ravel(), tpl.numpy().ravel())[0, 1] > 0.97
    assert out.meta["filename_or_obj"] == "subject.nii.gz"


def test_stored_matrices_are_consistent(pair3d):
    tpl, data, m = pair3d
    info = AffineAlign(tpl).estimate(data["source"])
    flip = ras_to_lps_matrix(3)
    np.testing.assert_allclose(info["world_lps"], flip @ info["world_ras"] @ flip, atol=1e-9)
    # ITK parameters reproduce the homogeneous LPS map: T(x) = A (x - c) + c + t
    a, c, t = info["matrix"], info["center"], info["translation"]
    np.testing.assert_allclose(info["world_lps"][:3, 3], t + c - a @ c, atol=1e-9)
    # the voxel matrix maps template voxels to the source voxels of the TRUE map (within a voxel)
    idx = np.array([[16, 16, 16, 1.0], [8, 20, 12, 1.0], [22, 10, 18, 1.0]])
    true_vox = (np.linalg.inv(SRC_AFF) @ m @ TPL_AFF @ idx.T).T
    est_vox = (info["voxel"] @ idx.T).T
    assert np.abs(est_vox - true_vox)[:, :3].max() < 1.0
    back = transform_points(transform_points(idx[:, :3], info), info, inverse=True)
    np.testing.assert_allclose(back, idx[:, :3], atol=1e-9)


def test_dict_applies_the_same_transform_to_every_key_and_labels_stay_labels(pair3d):
    tpl, data, _ = pair3d
    out = AffineAlignd(["source", "target", "label"], tpl, mode=("bilinear", "bilinear", "nearest"))(dict(data))
    infos = [out[k].meta[DEFAULT_ALIGN_META_KEY] for k in ("source", "target", "label")]
    for info in infos[1:]:
        np.testing.assert_allclose(info["world_ras"], infos[0]["world_ras"])
    lab = out["label"].numpy()[0]
    assert set(np.unique(lab).tolist()) <= {0.0, 1.0, 2.0, 3.0}
    tpl_lab = sample(label_phantom, TPL_SHAPE, TPL_AFF)
    for v in (1, 2, 3):
        assert dice(lab == v, tpl_lab == v) > 0.7, f"label {v}"
    # the inverted contrast, aligned with the source's transform, is the inverted template (inside
    # the head; outside the subject's field of view the padding value 0 is not "inverted")
    head = sample(lambda p: head_phantom(p) > 0.05, TPL_SHAPE, TPL_AFF) > 0
    assert np.corrcoef(out["target"].numpy()[0][head], tpl.numpy()[0][head])[0, 1] < -0.95


def test_inverse_returns_to_the_source_grid(pair3d):
    tpl, data, _ = pair3d
    pipe = Compose([AffineAlignd(["source"], tpl)])
    out = pipe(dict(data))
    back = pipe.inverse(out)["source"]
    assert back.shape == data["source"].shape
    np.testing.assert_allclose(back.affine.numpy(), SRC_AFF, atol=1e-6)
    assert DEFAULT_ALIGN_META_KEY not in back.meta
    src = data["source"].numpy()[0]
    inside = back.numpy()[0] > 0  # source voxels whose template pre-image was inside the template FOV
    assert np.corrcoef(back.numpy()[0][inside], src[inside])[0, 1] > 0.98
    # the functional helpers agree with the transform
    info = out["source"].meta[DEFAULT_ALIGN_META_KEY]
    again = invert_template_alignment(out["source"], info)
    np.testing.assert_allclose(again.numpy(), back.numpy(), atol=1e-5)
    fwd = apply_template_alignment(data["source"], info)
    np.testing.assert_allclose(fwd.numpy(), out["source"].numpy(), atol=1e-5)


def test_resample_false_keeps_the_source_grid_and_records_the_estimate(pair3d):
    tpl, data, _ = pair3d
    out = AffineAlign(tpl, resample=False, shrink_factors=(2, 1), smoothing_sigmas=(1.0, 0.0))(data["source"])
    assert out.shape == data["source"].shape
    np.testing.assert_allclose(out.affine.numpy(), SRC_AFF)
    assert out.meta[DEFAULT_ALIGN_META_KEY]["output_space"] == "source"


def test_recovers_known_affine_2d():
    shape, spacing = (40, 40), 1.25
    aff = centered_affine(shape, (spacing, spacing))
    m = known_affine(2)
    s_shape = (44, 40)
    s_aff = centered_affine(s_shape, (1.4, 1.5), rot=rotation("z", 15))
    tpl = MetaTensor(torch.from_numpy(sample(head_phantom, shape, aff))[None], affine=torch.tensor(aff))
    src = sample(head_phantom, s_shape, s_aff, world_map=np.linalg.inv(m))
    out = AffineAlign(tpl)(MetaTensor(torch.from_numpy(src)[None], affine=torch.tensor(s_aff)))
    assert out.shape == (1, *shape)
    err = _mean_displacement_vox(out.meta[DEFAULT_ALIGN_META_KEY], m, shape, aff, spacing)
    assert err <= 1.0, f"mean displacement {err:.3f} pixels"


def test_each_level_draws_at_least_min_samples_of_the_fixed_voxels():
    import SimpleITK as sitk

    from monai_igg.transforms.affine_registration import level_sampling_percentages

    big = sitk.Image([200, 200, 160], sitk.sitkFloat32)  # 6.4e6 voxels; level 4: 50 x 50 x 40 = 1e5
    assert level_sampling_percentages(big, None, (4, 2, 1), 0.25, 5000) == [0.25, 0.25, 0.25]
    assert level_sampling_percentages(big, None, (8, 1), 0.25, 5000) == [5000 / (25 * 25 * 20), 0.25]
    small = sitk.Image([40, 40], sitk.sitkFloat32)
    assert level_sampling_percentages(small, None, (4, 2, 1), 0.25, 5000) == [1.0, 1.0, 1.0]
    assert level_sampling_percentages(small, None, (4, 2, 1), 0.25, 0) == [0.25, 0.25, 0.25]
    # a mask on its own grid: a quarter of its voxels inside, so a level draws 4x the share of its voxels
    mask = sitk.Image([20, 40, 10], sitk.sitkUInt8)
    mask[0:10, 0:20, 0:10] = 1
    mid = sitk.Image([100, 100, 100], sitk.sitkFloat32)  # level 2: 50^3 = 125000 voxels, 31250 inside
    assert level_sampling_percentages(mid, mask, (2,), 0.05, 5000) == [pytest.approx(5000 / 31250)]


def test_a_small_image_reads_every_voxel_and_a_seed_draws_the_same_points():
    """40 x 40 gives a 10 x 10 coarsest level: a 25 % draw there is 25 samples for a 32 x 32 joint histogram."""
    import SimpleITK as sitk

    shape = (40, 40)
    aff = centered_affine(shape, (1.25, 1.25))
    m = known_affine(2)
    s_aff = centered_affine((44, 40), (1.4, 1.5), rot=rotation("z", 15))
    tpl = MetaTensor(torch.from_numpy(sample(head_phantom, shape, aff))[None], affine=torch.tensor(aff))
    src = MetaTensor(torch.from_numpy(sample(head_phantom, (44, 40), s_aff, world_map=np.linalg.inv(m)))[None],
                     affine=torch.tensor(s_aff))

    def estimate(min_samples, seed):
        out = AffineAlign(tpl, random_seed=seed, min_samples=min_samples)(src)
        return out.meta[DEFAULT_ALIGN_META_KEY]["world_ras"]

    threads = sitk.ProcessObject.GetGlobalDefaultNumberOfThreads()
    sitk.ProcessObject.SetGlobalDefaultNumberOfThreads(1)  # ITK's multi-threaded sums differ at rounding level
    try:
        every = [estimate(5000, seed) for seed in (0, 1, None)]
        drawn = [estimate(0, seed) for seed in (0, 0, 1)]
    finally:
        sitk.ProcessObject.SetGlobalDefaultNumberOfThreads(threads)
    # every voxel is read: no draw, so neither the seed nor None moves the estimate
    np.testing.assert_array_equal(every[0], every[1])
    np.testing.assert_array_equal(every[0], every[2])
    # 25 % draws: seed 0 draws the same points each run (passed to ITK as it is, 0 would mean its wall clock)
    np.testing.assert_array_equal(drawn[0], drawn[1])
    assert np.abs(drawn[0] - drawn[2]).max() > 1e-6


def test_bad_arguments():
    tpl = MetaTensor(torch.rand(1, 8, 8, 8))
    with pytest.raises(ValueError, match="min_samples"):
        AffineAlign(tpl, min_samples=-1)(MetaTensor(torch.rand(1, 8, 8, 8)))
    with pytest.raises(ValueError, match="random_seed"):
        AffineAlign(tpl, random_seed=2**32)(MetaTensor(torch.rand(1, 8, 8, 8)))
    with pytest.raises(ValueError, match="spatial dims"):
        AffineAlign(tpl)(MetaTensor(torch.rand(1, 8, 8)))
    with pytest.raises(ValueError, match="stages"):
        AffineAlign(tpl, stages=("affine", "rigid"))(MetaTensor(torch.rand(1, 8, 8, 8)))
    with pytest.raises(FileNotFoundError, match="nowhere.nii"):
        AffineAlign("/nowhere.nii.gz")
    with pytest.raises(ValueError, match="ref_key"):
        AffineAlignd(["source"], tpl, ref_key="baseline")({"source": MetaTensor(torch.rand(1, 8, 8, 8))})
