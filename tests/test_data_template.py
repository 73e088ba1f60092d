"""The embedded MNI template: shapes, affines, anatomy of the derived maps, licence."""

import numpy as np
import pytest
import torch

from monai_igg.data import TEMPLATE_KEYS, load_template, template_file, template_license
from monai_igg.data.template import ASSETS_DIR


def _world(affine, index):
    return (affine.double() @ torch.tensor([*index, 1.0], dtype=torch.float64))[:3]


@pytest.mark.parametrize("spatial_dims,size,spacing", [(2, 64, 3.0), (2, 128, 1.5), (3, 32, 6.5), (3, 64, 3.25)])
def test_shapes_spacing_and_field_of_view(spatial_dims, size, spacing):
    maps = load_template(spatial_dims, size, keys=TEMPLATE_KEYS)
    native = load_template(spatial_dims, None, keys=("image",))["image"]
    for key, img in maps.items():
        assert img.shape == (1,) + (size,) * spatial_dims, key
        assert img.dtype == torch.float32
        assert float(img.min()) >= 0.0 and float(img.max()) <= 1.0
        zooms = torch.linalg.norm(img.affine[:3, :3], dim=0)[:spatial_dims]
        assert torch.allclose(zooms.double(), torch.full((spatial_dims,), spacing, dtype=torch.float64))
    # resizing keeps the field of view: the centre of the grid maps to the same world point
    c_new = _world(maps["image"].affine, [(size - 1) / 2] * spatial_dims + [0] * (3 - spatial_dims))
    n = native.shape[1]
    c_old = _world(native.affine, [(n - 1) / 2] * spatial_dims + [0] * (3 - spatial_dims))
    assert torch.allclose(c_new, c_old, atol=1e-6)
    assert set(torch.unique(maps["mask"]).tolist()) <= {0.0, 1.0}


def test_ventricles_are_bilateral_central_dark_and_inside_the_brain():
    maps = load_template(2, 128, keys=("image", "mask", "ventricles", "gm"))
    vent = maps["ventricles"][0].double()
    mask, t1 = maps["mask"][0].bool(), maps["image"][0].double()
    assert float(vent.sum()) > 50  # clearly present on the slice through the lateral ventricles
    assert float(vent[~mask].sum()) == 0.0
    aff = maps["image"].affine.double()
    ii, jj = torch.meshgrid(torch.arange(128.0), torch.arange(128.0), indexing="ij")
    x = aff[0, 0] * ii + aff[0, 3]  # world x (mm), left -> right
    y = aff[1, 1] * jj + aff[1, 3]
    left, right = float(vent[x < 0].sum()), float(vent[x > 0].sum())
    assert min(left, right) / max(left, right) > 0.8  # symmetric template: both ventricles
    cx = float((vent * x).sum() / vent.sum())
    cy = float((vent * y).sum() / vent.sum())
    assert abs(cx) < 5 and -40 < cy < 20  # near the centre of the brain
    # CSF is dark on T1: ventricle core is darker than the average brain tissue
    core = vent > 0.8
    assert float(t1[core].mean()) < 0.75 * float(t1[mask].mean())
    # grey matter is not where the ventricles are
    assert float(maps["gm"][0][core].mean()) < 0.2


def test_3d_ventricle_volume_is_plausible():
    maps = load_template(3, None, keys=("ventricles", "mask"))
    vox_ml = 8.0 / 1000.0  # 2 mm voxels
    vent_ml = float(maps["ventricles"].sum()) * vox_ml
    brain_ml = float(maps["mask"].sum()) * vox_ml
    assert 8.0 < vent_ml < 40.0  # adult lateral ventricles
    assert 1400.0 < brain_ml < 2200.0


def test_licence_and_provenance_ship_with_the_assets():
    text = template_license()
    assert "Louis Collins" in text and "McGill University" in text and "Permission to use" in text
    assert (ASSETS_DIR / "README.md").is_file() and (ASSETS_DIR / "provenance.json").is_file()
    total = sum(p.stat().st_size for p in ASSETS_DIR.iterdir())
    assert total < 4 * 2**20
    assert template_file("image", 3).name.endswith(".nii.gz")


def test_bad_arguments():
    with pytest.raises(ValueError, match="spatial_dims"):
        load_template(4, 32)
    with pytest.raises(ValueError, match="size"):
        load_template(2, (64, 64, 64))
    with pytest.raises(ValueError, match="keys"):
        load_template(2, 64, keys=("image", "skull"))


def test_upsampling_is_allowed_and_smooth():
    img = load_template(2, 256, keys=("image",))["image"][0].numpy()
    assert img.shape == (256, 256)
    assert np.isfinite(img).all()
    half = load_template(2, 128, keys=("image",))["image"][0].numpy()
    # the same anatomy: 2x2 block means of the 256 grid reproduce the 128 grid
    blocks = img.reshape(128, 2, 128, 2).mean((1, 3))
    assert np.corrcoef(blocks.ravel(), half.ravel())[0, 1] > 0.99
    # smooth, not blocky: nearest-neighbour doubling of the 128 image has about 3x the curvature
    # (mean |second difference|); a smooth interpolation stays well below it
    nearest = half.repeat(2, 0).repeat(2, 1)

    def curvature(x):
        return np.abs(np.diff(x, 2, axis=0)).mean() + np.abs(np.diff(x, 2, axis=1)).mean()

    assert curvature(img) < 0.6 * curvature(nearest)


@pytest.mark.parametrize("spatial_dims,fov,voxel", [(2, 96, 1.0), (3, 52, 2.0)])
def test_field_of_view_is_an_exact_box_around_the_ventricles(spatial_dims, fov, voxel):
    full = load_template(spatial_dims, None, keys=("image", "ventricles"))
    box = load_template(spatial_dims, None, keys=("image", "ventricles"), field_of_view_mm=fov)
    n = int(fov / voxel)
    assert box["image"].shape == (1,) + (n,) * spatial_dims
    # the crop's affine places its first voxel where it sits in the full grid, and the values are that block's
    origin = torch.linalg.solve(full["image"].affine.double(), box["image"].affine.double()[:, 3])[:spatial_dims]
    start = [int(round(float(o))) for o in origin]
    assert torch.allclose(origin, torch.tensor(start, dtype=torch.float64), atol=1e-6)
    block = full["image"][(0, *[slice(s, s + n) for s in start])]
    torch.testing.assert_close(box["image"][0], block)
    # centred on the ventricles: the centroid of the whole ventricle map lies within a voxel of the box centre
    vent = full["ventricles"][0].double()
    grids = torch.meshgrid(*[torch.arange(k, dtype=torch.float64) for k in vent.shape], indexing="ij")
    centroid = torch.stack([(g * vent).sum() / vent.sum() for g in grids])
    assert float((centroid - (origin + (n - 1) / 2)).abs().max()) <= 1.0


def test_field_of_view_sets_the_voxel_size_and_keeps_the_ventricles_visible():
    coarse = load_template(3, 32, keys=("ventricles",))["ventricles"]
    boxed = load_template(3, 32, keys=("ventricles",), field_of_view_mm=104)["ventricles"]
    zooms = torch.linalg.norm(boxed.affine[:3, :3], dim=0)
    assert torch.allclose(zooms.double(), torch.full((3,), 3.25, dtype=torch.float64))
    # the same anatomy at half the voxel width covers about 2^3 as many voxels
    assert int((boxed > 0.5).sum()) > 6 * int((coarse > 0.5).sum())


def test_field_of_view_errors_name_the_argument():
    with pytest.raises(ValueError, match="field_of_view_mm.*leaves the template"):
        load_template(3, 32, field_of_view_mm=300)
    for bad in (0, -5, "wide", (100, 100)):
        with pytest.raises(ValueError, match="field_of_view_mm"):
            load_template(3, 32, field_of_view_mm=bad)
