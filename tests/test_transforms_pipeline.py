"""The longitudinal preprocessing factory on NIfTI files with oblique, anisotropic, non-RAS affines."""

from __future__ import annotations

import nibabel as nib
import numpy as np
import pytest
from monai.data.utils import affine_to_spacing, to_affine_nd
from test_transforms_alignment import label_phantom
from test_transforms_phantom import (
    MARKER_CENTER,
    brain_indicator,
    centered_affine,
    dice,
    grid_points,
    head_phantom,
    rotation,
    sample,
    save_nifti,
)

from monai_igg.transforms import DEFAULT_ALIGN_META_KEY, SLICE_META_KEY, longitudinal_preprocessing, prepare_template

SUBJ_SHAPE = (30, 26, 22)
# oblique (rotated direction cosines), anisotropic, stored as L-A-I (not RAS), off-centre origin
SUBJ_AFF = centered_affine(SUBJ_SHAPE, (1.6, 1.8, 2.3), rot=rotation("z", 20) @ rotation("x", 12), flips=(-1, 1, -1),
                           center=(1.5, -1.0, 2.0))
# the subject's head sits 6 deg rotated, 1.05 scaled and shifted relative to the template
MOVE = np.eye(4)
MOVE[:3, :3] = 1.05 * rotation("z", 6.0)
MOVE[:3, 3] = (2.0, 1.5, -1.0)


def _world_codes(aff):
    return "".join(nib.aff2axcodes(np.asarray(aff)))


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    root = tmp_path_factory.mktemp("nifti")
    inv = np.linalg.inv(MOVE)
    # template stored L-P-S at 1.5 mm, with a translated origin
    t_shape = (32, 32, 32)
    t_aff = centered_affine(t_shape, (1.5, 1.5, 1.5), flips=(-1, -1, 1))
    out = {
        "template": save_nifti(root / "template.nii.gz", sample(head_phantom, t_shape, t_aff), t_aff),
        "template_mask": save_nifti(
            root / "template_mask.nii.gz", sample(brain_indicator, t_shape, t_aff) > 0.5, t_aff
        ),
        "source": save_nifti(root / "sub01_ses1.nii.gz", sample(head_phantom, SUBJ_SHAPE, SUBJ_AFF, inv), SUBJ_AFF),
        "target": save_nifti(root / "sub01_ses2.nii.gz", 0.9 * sample(head_phantom, SUBJ_SHAPE, SUBJ_AFF, inv),
                             SUBJ_AFF),
        "label": save_nifti(root / "sub01_label.nii.gz", sample(label_phantom, SUBJ_SHAPE, SUBJ_AFF, inv), SUBJ_AFF),
        "root": root,
    }
    assert _world_codes(SUBJ_AFF) == "LAI" and _world_codes(t_aff) == "LPS"
    return out


def _entry(files, **extra):
    return {"source": files["source"], "target": files["target"], "subject": "sub01", **extra}


def test_3d_pipeline_gives_ras_requested_spacing_and_shape_and_keeps_anatomy(files):
    pipe = longitudinal_preprocessing(
        spatial_dims=3, label_keys=["label"], spacing=(1.5, 1.5, 1.5), spatial_size=(40, 36, 32),
        resize_mode="pad_crop", n4=False, align=False, skull_strip=False,
    )
    out = pipe(_entry(files, label=files["label"]))
    for key in ("source", "target", "label"):
        img = out[key]
        assert img.shape == (1, 40, 36, 32)
        aff = img.affine.numpy()
        assert _world_codes(aff) == "RAS"
        np.testing.assert_allclose(affine_to_spacing(aff, 3), [1.5, 1.5, 1.5], atol=1e-6)
    src = out["source"].numpy()
    assert src.min() >= 0.0 and src.max() <= 1.0 and src.max() > 0.99  # percentile scaling
    lab = out["label"].numpy()[0]
    assert set(np.unique(lab).tolist()) <= {0.0, 1.0, 2.0, 3.0}
    # the marker label sits where the anatomy puts it in the world (catches any flip or swap)
    marker = grid_points(lab.shape, out["label"].affine.numpy())[lab.ravel() == 3].mean(0)
    np.testing.assert_allclose(marker, MOVE[:3, :3] @ MARKER_CENTER + MOVE[:3, 3], atol=1.5)


def test_2d_pipeline_with_every_step(files):
    spacing = 2.0
    pipe = longitudinal_preprocessing(
        spatial_dims=2, template=files["template"], template_mask=files["template_mask"], spacing=spacing,
        spatial_size=(32, 32), n4=True, n4_kwargs={"shrink_factor": 2, "num_fitting_levels": 3},
        slice_axis=2, slice_index="center", instruction="brain",
    )
    out = pipe(_entry(files, age=70.4, sex="M", diagnosis="AD", interval_years=2.0))
    tpl, tpl_mask = prepare_template(files["template"], files["template_mask"], spacing=spacing)
    assert _world_codes(tpl.affine.numpy()) == "RAS"
    for key in ("source", "target", "brain_mask"):
        img = out[key]
        assert img.shape == (1, 32, 32)
        assert _world_codes(img.affine.numpy()) == "RAS"
        # resized from the template's in-plane grid: same field of view
        sp = affine_to_spacing(to_affine_nd(2, img.affine.numpy()), 2)
        np.testing.assert_allclose(sp * 32, spacing * np.asarray(tpl.shape[1:3]), rtol=1e-5)
        assert img.meta[SLICE_META_KEY]["axis"] == 2
    info = out["source"].meta[DEFAULT_ALIGN_META_KEY]
    np.testing.assert_allclose(info["world_ras"], out["target"].meta[DEFAULT_ALIGN_META_KEY]["world_ras"])
    # the recovered template -> subject map is the known head motion (within ~a voxel at the centre)
    centre = np.array([[0.0, 0.0, 0.0], [5.0, 5.0, 5.0]])
    from monai_igg.transforms import transform_points

    np.testing.assert_allclose(transform_points(centre, info), centre @ MOVE[:3, :3].T + MOVE[:3, 3], atol=2.0)
    # skull stripped: nothing outside the brain mask; the mask is the template's slice
    src, mask = out["source"].numpy()[0], out["brain_mask"].numpy()[0]
    assert np.all(src[mask == 0] == 0) and src[mask > 0].mean() > 0.3
    k = out["source"].meta[SLICE_META_KEY]["index"]
    from monai.transforms import Resize

    tpl_slice = Resize((32, 32), mode="nearest")(tpl_mask[..., k]).numpy()[0]
    assert dice(mask, tpl_slice) > 0.95
    assert out["text"] == "70-year-old male, Alzheimer's disease; follow-up after 2.0 years"


def test_3d_pipeline_every_step_with_labels(files):
    pipe = longitudinal_preprocessing(
        spatial_dims=3, template=files["template"], template_mask=files["template_mask"], label_keys=["label"],
        spacing=1.5, spatial_size=24, n4_kwargs={"shrink_factor": 2, "num_fitting_levels": 2},
        align_kwargs={"shrink_factors": (2, 1), "smoothing_sigmas": (1.0, 0.0)},
    )
    out = pipe(_entry(files, label=files["label"]))
    for key in ("source", "target", "label", "brain_mask"):
        assert out[key].shape == (1, 24, 24, 24)
        assert _world_codes(out[key].affine.numpy()) == "RAS"
    assert set(np.unique(out["label"].numpy()).tolist()) <= {0.0, 1.0, 2.0, 3.0}
    assert (out["label"].numpy() == 3).sum() > 0


def test_pipeline_bad_input_errors_name_the_file(files, tmp_path):
    arr = nib.load(files["source"]).get_fdata().astype(np.float32)
    arr[5, 5, 5] = np.nan
    bad = save_nifti(tmp_path / "sub02_nan.nii.gz", arr, SUBJ_AFF)
    pipe = longitudinal_preprocessing(spatial_dims=3, spatial_size=16, n4=False, align=False, skull_strip=False)
    # MONAI's Compose re-raises as RuntimeError *from* our ValueError
    with pytest.raises(RuntimeError) as err:
        pipe({"source": bad, "target": files["target"]})
    assert isinstance(err.value.__cause__, ValueError)
    assert "sub02_nan.nii.gz" in str(err.value.__cause__) and "1 non-finite" in str(err.value.__cause__)
    # the documented option replaces them instead
    fixed = longitudinal_preprocessing(spatial_dims=3, spatial_size=16, n4=False, align=False, skull_strip=False,
                                       replace_nonfinite=0.0)({"source": bad, "target": files["target"]})
    assert np.isfinite(fixed["source"].numpy()).all()
    # different fields of view, no alignment and no resize: the shapes disagree at the end
    small = save_nifti(tmp_path / "sub01_small.nii.gz", np.ones((20, 20, 16)), SUBJ_AFF)
    pipe = longitudinal_preprocessing(spatial_dims=3, resize_mode=None, n4=False, align=False, skull_strip=False,
                                      intensity_percentiles=None)
    with pytest.raises(RuntimeError) as err:
        pipe({"source": files["source"], "target": small})
    msg = str(err.value.__cause__)
    assert "sub01_ses1.nii.gz" in msg and "sub01_small.nii.gz" in msg and "spatial shapes disagree" in msg
    with pytest.raises(RuntimeError) as err:
        pipe({"source": files["source"], "target": str(tmp_path / "nope.nii.gz"), "subject": "sub03"})
    assert isinstance(err.value.__cause__, FileNotFoundError) and "sub03" in str(err.value.__cause__)


def test_factory_argument_errors(files):
    with pytest.raises(ValueError, match="needs `template`"):
        longitudinal_preprocessing(align=True, template=None, skull_strip=False)
    with pytest.raises(ValueError, match="needs `template_mask`"):
        longitudinal_preprocessing(align=False, skull_strip=True)
    with pytest.raises(ValueError, match="spacing needs 1 or 3"):
        longitudinal_preprocessing(spacing=(1.0, 1.0), align=False, skull_strip=False)
    with pytest.raises(ValueError, match="spatial_size needs 1 or 3"):
        longitudinal_preprocessing(spatial_dims=3, spatial_size=(8, 8), align=False, skull_strip=False)
    with pytest.raises(ValueError, match="template must be 2D"):
        longitudinal_preprocessing(spatial_dims=2, slice_axis=None, template=files["template"], skull_strip=False)


def test_2d_inputs_without_slicing_and_batching(tmp_path):
    """2D images (e.g. slices exported offline) run every step in 2D; outputs collate in a DataLoader."""
    from monai.data import DataLoader, Dataset

    t_shape = (40, 40)
    t_aff = np.eye(4)
    t_aff[:2, :2] = np.diag([1.25, 1.25])
    t_aff[:2, 3] = -1.25 * (np.asarray(t_shape) - 1) / 2
    tpl = save_nifti(tmp_path / "t2d.nii.gz", sample(head_phantom, t_shape, t_aff), t_aff)
    tpl_mask = save_nifti(tmp_path / "m2d.nii.gz", sample(brain_indicator, t_shape, t_aff) > 0.5, t_aff)
    s_aff = np.eye(4)
    s_aff[:2, :2] = rotation("z", 15)[:2, :2] @ np.diag([-1.4, 1.5])  # rotated, flipped, anisotropic
    s_aff[:2, 3] = (25.0, -28.0)
    move = np.eye(3)
    move[:2, :2] = 1.05 * rotation("z", 5)[:2, :2]
    src = save_nifti(tmp_path / "s2d.nii.gz", sample(head_phantom, (44, 40), s_aff, np.linalg.inv(move)), s_aff)
    pipe = longitudinal_preprocessing(
        spatial_dims=2, slice_axis=None, template=tpl, template_mask=tpl_mask, spacing=1.0, spatial_size=(32, 32),
        n4_kwargs={"shrink_factor": 2, "num_fitting_levels": 3},
    )
    loader = DataLoader(Dataset([{"source": src, "target": src}] * 2, transform=pipe), batch_size=2)
    batch = next(iter(loader))
    for key in ("source", "target", "brain_mask"):
        assert batch[key].shape == (2, 1, 32, 32)
    one = pipe({"source": src, "target": src})
    assert _world_codes(one["source"].affine.numpy())[:2] == "RA"
    info = one["source"].meta[DEFAULT_ALIGN_META_KEY]
    np.testing.assert_allclose(info["world_ras"][:2, :2], move[:2, :2], atol=0.05)
    assert dice(one["brain_mask"].numpy()[0] > 0, one["source"].numpy()[0] > 0) > 0.9
