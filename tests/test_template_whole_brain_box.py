"""Whole-brain boxes of the embedded template: centred on the brain, zero-padded beyond the shipped grid.

Also the 3D bundle's whole-brain grid overlays (``configs/grid_2mm.json``, ``configs/grid_1p5mm.json``): their
grids are the boxes they simulate in, and the networks accept them without padding.
"""

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from monai.bundle import ConfigParser

from monai_igg.data import simulate_brain_cohort
from monai_igg.data.template import BOX_CENTRES, brain_box, load_template, ventricle_box

CONFIGS = Path(__file__).resolve().parents[1] / "bundles" / "igg_brain_mri_3d" / "configs"
KEYS = ("image", "mask", "ventricles", "gm")


def _offset(box, full) -> torch.Tensor:
    """Index in ``full``'s grid of ``box``'s voxel 0 (the world point of its affine's origin)."""
    return torch.linalg.solve(full.affine.double(), box.affine.double()[:, 3])


def _centroid_mm(img) -> torch.Tensor:
    """World coordinates (mm) of the centroid of a ``(1, *S)`` map."""
    w = img[0].double()
    grids = torch.meshgrid(*[torch.arange(n, dtype=torch.float64) for n in w.shape], indexing="ij")
    index = [(g * w).sum() / w.sum() for g in grids] + [torch.zeros((), dtype=torch.float64)] * (3 - w.ndim)
    return (img.affine.double() @ torch.stack([*index, torch.ones((), dtype=torch.float64)]))[:3]


@pytest.mark.parametrize("spatial_dims,fov", [(3, (192, 256, 192)), (3, (192, 224, 192)), (2, (220, 240))])
def test_the_padded_box_shows_each_world_point_with_its_shipped_value_and_zero_beyond(spatial_dims, fov):
    full = load_template(spatial_dims, None, keys=KEYS)
    box = load_template(spatial_dims, None, keys=KEYS, field_of_view_mm=fov, box_centre="brain")
    voxel = 2.0 if spatial_dims == 3 else 1.0
    counts = tuple(int(f / voxel) for f in fov)
    for key in KEYS:
        b, f = box[key], full[key]
        assert b.shape == (1, *counts), key
        torch.testing.assert_close(b.affine[:3, :3].double(), f.affine[:3, :3].double())  # same voxels
        offset = _offset(b, f)
        start = [int(round(float(o))) for o in offset[:spatial_dims]]
        assert torch.allclose(offset[:spatial_dims], torch.tensor(start, dtype=torch.float64), atol=1e-9)
        assert min(start) < 0 or any(s + n > m for s, n, m in zip(start, counts, f.shape[1:]))  # it is padded
        # the box holds the shipped values where it overlaps the grid, and zeros everywhere else
        lo = [max(0, s) for s in start]
        hi = [min(m, s + n) for s, n, m in zip(start, counts, f.shape[1:])]
        inner = tuple(slice(a - s, c - s) for a, c, s in zip(lo, hi, start))
        torch.testing.assert_close(b[0][inner], f[0][tuple(slice(a, c) for a, c in zip(lo, hi))])
        outside = torch.ones(counts, dtype=torch.bool)
        outside[inner] = False
        assert outside.any() and float(b[0][outside].abs().max()) == 0.0, key
        assert float(b[0].sum()) == pytest.approx(float(f[0].sum()), rel=1e-6)  # nothing of any map is cut


@pytest.mark.parametrize("size,fov", [((96, 128, 96), (192, 256, 192)), ((128, 160, 128), (192, 240, 192))])
def test_the_ventricles_stay_where_they_are_in_world_mm(size, fov):
    full = load_template(3, None, keys=("ventricles",))["ventricles"]
    box = load_template(3, size, keys=("ventricles",), field_of_view_mm=fov, box_centre="brain")["ventricles"]
    spacing = torch.linalg.norm(box.affine[:3, :3].double(), dim=0)
    torch.testing.assert_close(spacing, torch.tensor([f / n for f, n in zip(fov, size)], dtype=torch.float64))
    # resampling (identity at 2 mm, trilinear at 1.5 mm) moves the centroid by far less than a voxel
    assert float((_centroid_mm(box) - _centroid_mm(full)).abs().max()) < 0.05


@pytest.mark.parametrize("spatial_dims,size,fov", [(3, (96, 128, 96), (192, 256, 192)),
                                                   (3, (128, 160, 128), (192, 240, 192)), (2, None, (220, 240))])
def test_the_whole_brain_is_inside_with_the_stated_margins(spatial_dims, size, fov):
    _, extent, margins = brain_box(fov, spatial_dims)
    assert extent == tuple(float(f) for f in fov)
    resampled = size is not None
    mask = load_template(spatial_dims, size, keys=("mask",), field_of_view_mm=fov, box_centre="brain")["mask"][0]
    size = tuple(mask.shape)
    voxel = [f / n for f, n in zip(fov, size)]
    shipped_voxel = 2.0 if spatial_dims == 3 else 1.0
    inside = torch.nonzero(mask > 0.5)
    for d in range(spatial_dims):
        low = float(inside[:, d].min()) * voxel[d]
        high = float(size[d] - 1 - inside[:, d].max()) * voxel[d]
        assert min(low, high) >= 8.0, (d, low, high)
        # the margins brain_box states (on the shipped grid) are those of the box it returns (exactly on the
        # shipped grid, within a voxel after resampling)
        tol = voxel[d] if resampled else 0.0
        assert abs(low - margins[d][0]) <= tol and abs(high - margins[d][1]) <= tol, (d, low, high, margins)
        # centred on the brain: the background is shared out evenly, to within a voxel of the shipped grid
        assert abs(margins[d][0] - margins[d][1]) <= shipped_voxel, margins
    # the brain is whole: the brain mask's volume (mm^3) is that of the shipped mask
    shipped = load_template(spatial_dims, None, keys=("mask",))["mask"]
    assert float(mask.sum()) * np.prod(voxel) == pytest.approx(float(shipped.sum()) * shipped_voxel**spatial_dims,
                                                                rel=0.02)


def test_a_box_that_cuts_the_brain_reports_negative_margins():
    _, _, margins = brain_box((100, 256, 192), 3)
    assert margins[0][0] < 0 and margins[0][1] < 0 and min(margins[1] + margins[2]) > 0


def test_the_ventricle_box_is_unchanged():
    explicit = load_template(3, 32, keys=KEYS, field_of_view_mm=104, box_centre="ventricles")
    default = load_template(3, 32, keys=KEYS, field_of_view_mm=104)
    full = load_template(3, None, keys=KEYS)
    crop, fov = ventricle_box(104, 3)
    assert fov == (104.0,) * 3
    for key in KEYS:
        assert torch.equal(explicit[key], default[key]) and torch.equal(explicit[key].affine, default[key].affine)
    # the box of the shipped grid around the ventricles' centroid, exactly as before
    start = [int(round(float(o))) for o in _offset(crop(full["image"]), full["image"])[:3]]
    assert start == [26, 26, 30]
    assert torch.equal(crop(full["image"]), full["image"][:, 26:78, 26:78, 30:82])
    with pytest.raises(ValueError, match="field_of_view_mm.*leaves the template"):
        load_template(3, 32, field_of_view_mm=300)
    wide = load_template(3, 32, keys=("mask",), field_of_view_mm=300, box_centre="brain")["mask"]
    assert wide.shape == (1, 32, 32, 32)  # a brain box may exceed the shipped grid


def test_box_centre_errors_name_the_argument():
    for bad in ("head", None, 1):
        with pytest.raises(ValueError, match="box_centre"):
            load_template(3, 32, field_of_view_mm=200, box_centre=bad)
    with pytest.raises(ValueError, match="box_centre.*needs `field_of_view_mm`"):
        load_template(3, 32, box_centre="brain")
    for bad in (0, -5, "wide", (100, 100)):
        with pytest.raises(ValueError, match="field_of_view_mm"):
            brain_box(bad, 3)
    assert BOX_CENTRES == ("ventricles", "brain")


def test_the_brain_box_enters_the_cohort_hash_only_when_set(tmp_path):
    common = dict(spatial_dims=3, size=(16, 20, 16), num_subjects=1, seed=3, num_steps=2, method="euler",
                  num_followups=(1, 1), fractions=(1.0, 0.0, 0.0), save_velocities=False)
    default = simulate_brain_cohort(tmp_path / "default", field_of_view_mm=(96, 120, 96), **common)
    explicit = simulate_brain_cohort(tmp_path / "explicit", field_of_view_mm=(96, 120, 96),
                                     box_centre="ventricles", **common)
    brain = simulate_brain_cohort(tmp_path / "brain", field_of_view_mm=(192, 240, 192), box_centre="brain",
                                  **common)
    docs = {k: json.loads(p.read_text()) for k, p in (("default", default), ("explicit", explicit), ("brain", brain))}
    assert "box_centre" not in docs["default"]["params"] and "box_centre" not in docs["explicit"]["params"]
    assert docs["default"]["params_hash"] == docs["explicit"]["params_hash"]
    assert docs["brain"]["params"]["box_centre"] == "brain"
    assert docs["brain"]["params"]["field_of_view_mm"] == [192.0, 240.0, 192.0]
    assert docs["brain"]["voxel_mm"] == pytest.approx(12.0)
    with pytest.raises(ValueError, match="box_centre"):
        simulate_brain_cohort(tmp_path / "bad", box_centre="brain", **common)
    assert not (tmp_path / "bad").exists()


def _parser(names) -> ConfigParser:
    parser = ConfigParser()
    parser.read_config([str(CONFIGS / n) for n in names])
    parser.update({"bundle_root": str(CONFIGS.parent), "text_encoder_name": "none", "output_dir": "/nonexistent"})
    return parser


@pytest.mark.filterwarnings("ignore:Can't merge entry")
@pytest.mark.parametrize("overlay,shape,voxel", [("grid_2mm.json", [96, 128, 96], 2.0),
                                                 ("grid_1p5mm.json", [128, 160, 128], 1.5)])
def test_the_grid_overlays_simulate_their_grid_and_suit_the_networks(overlay, shape, voxel):
    train, inference = _parser(("train.json", overlay)), _parser(("inference.json", overlay))
    for p in (train, inference):
        assert p.get_parsed_content("image_shape") == shape
        sim = p.get_parsed_content("simulation")
        assert list(sim["size"]) == shape and sim["box_centre"] == "brain"
        assert sim["field_of_view_mm"] == pytest.approx([n * voxel for n in shape])
    assert json.dumps(train.get_parsed_content("simulation"), sort_keys=True) == json.dumps(
        inference.get_parsed_content("simulation"), sort_keys=True)
    assert train.get_parsed_content("simulation_dir") == inference.get_parsed_content("simulation_dir")
    assert "64" not in train.get_parsed_content("simulation_dir").rsplit("/", 1)[-1]
    # the whole brain with >= 8 mm of background on every face
    _, _, margins = brain_box(train.get_parsed_content("simulation")["field_of_view_mm"], 3)
    assert min(min(m) for m in margins) >= 8.0
    # stage 1 on the Fourier band with the coarse flow; its grid holds the decoder's band
    tr = train.get_parsed_content("autoencoder_training")
    assert tr["shooting_method"] == "flash" and tr["flow_downsample"] == 2
    ae = train.get_parsed_content("train#network_def")
    assert all(n // 2 >= m for n, m in zip(shape, ae.band_modes(shape)))
    # the latents halve cleanly at every level of the stage-2 UNet (no padding inside the UNet)
    latent = ae.latent_shape(shape)[1:]
    levels = len(train.get_parsed_content("diffusion_config#channels"))
    assert all(n % 2 ** (levels - 1) == 0 for n in latent), latent
