"""The model's deformations carried to a scan's own grid (monai_igg.transforms.native_space)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from monai_igg.data.scanner_scan import rotation_matrix
from monai_igg.geodesic import jacobian_determinant
from monai_igg.transforms.native_space import NativeSpaceMap, taper_weight, voxel_map

MODEL_SHAPE = (16, 16, 16)


def _model_affine():
    aff = np.diag([6.0, 6.0, 6.0, 1.0])
    aff[:3, 3] = -45.0  # 96 mm cube centred on the origin
    return aff


def _scan():
    """An oblique, anisotropic, LPI scan grid around the same head, and scan world -> template world."""
    shape = (30, 34, 26)
    aff = np.eye(4)
    aff[:3, :3] = rotation_matrix((12.0, -9.0, 20.0)) @ np.diag([-2.5, -2.2, -3.0])
    aff[:3, 3] = rotation_matrix((12.0, -9.0, 20.0)) @ np.array([37.0, 36.0, 39.0]) + np.array([4.0, -3.0, 6.0])
    world_to_template = np.eye(4)
    world_to_template[:3, :3] = rotation_matrix((-5.0, 4.0, 7.0)) * 1.05
    world_to_template[:3, 3] = [2.0, -1.0, 3.0]
    return shape, aff, world_to_template


def _smooth_field(shape, amplitude):
    """A smooth periodic displacement (model voxels) with a DetJac of order 1 +- 0.3."""
    grids = torch.meshgrid(*(torch.arange(n, dtype=torch.float64) * 2 * np.pi / n for n in shape), indexing="ij")
    u = torch.stack([
        amplitude * torch.sin(grids[0]) * torch.cos(grids[1]),
        amplitude * torch.sin(grids[1] + 0.3) * torch.cos(grids[2]),
        amplitude * torch.sin(grids[2] + 0.7) * torch.cos(grids[0]),
    ])
    return u[None].float()


def test_detjac_is_invariant_under_the_affine_conjugation():
    """det(L^-1 J L) = det J for any J and invertible L: the volume change read on the model grid is the scan's."""
    rng = np.random.default_rng(0)
    for _ in range(20):
        j = np.eye(3) + 0.3 * rng.normal(size=(3, 3))
        lin = rng.normal(size=(3, 3)) + 2 * np.eye(3)
        assert np.isclose(np.linalg.det(np.linalg.inv(lin) @ j @ lin), np.linalg.det(j), rtol=1e-10)


def test_scan_grid_detjac_equals_the_model_detjac_carried_over():
    shape, aff, w2t = _scan()
    mask = np.zeros(shape, bool)
    mask[5:-5, 5:-5, 5:-5] = True
    nmap = NativeSpaceMap(shape, aff, MODEL_SHAPE, _model_affine(), w2t, brain_mask=mask, taper_mm=0.0)
    u = _smooth_field(MODEL_SHAPE, 0.6)
    model_detjac = jacobian_determinant(u)
    carried = nmap.sample_model_field(model_detjac)[0]
    native = nmap.jacobian_determinant(nmap.carry(u))[0]
    inner = np.zeros(shape, bool)
    inner[7:-7, 7:-7, 7:-7] = True  # central differences need the mask on both sides
    spread = float(np.abs(carried[inner] - 1).mean())
    err = float(np.abs(native[inner] - carried[inner]).mean())
    assert spread > 0.1, spread  # the field changes volumes, so agreeing is not trivial
    assert err < 0.1 * spread, (err, spread)
    # nothing moves outside the mask (taper 0): DetJac is 1 a voxel beyond it (central differences)
    near = np.zeros(shape, bool)
    near[4:-4, 4:-4, 4:-4] = True
    np.testing.assert_array_equal(native[~near], 1.0)


def test_model_to_scan_round_trip_of_a_world_function_is_within_interpolation_error():
    """M maps scan voxels to the model voxels of the same anatomical point: a function of template-world position
    sampled on the model grid and read back at each scan voxel equals the function at that voxel's position."""
    shape, aff, w2t = _scan()
    nmap = NativeSpaceMap(shape, aff, MODEL_SHAPE, _model_affine(), w2t)

    def f(p):  # a smooth function of template-world mm
        return np.sin(p[..., 0] / 15.0) + np.cos(p[..., 1] / 20.0) * np.sin(p[..., 2] / 25.0 + 0.5)

    idx = np.stack(np.meshgrid(*(np.arange(n) for n in MODEL_SHAPE), indexing="ij"), -1).astype(np.float64)
    model_vals = f(idx @ _model_affine()[:3, :3].T + _model_affine()[:3, 3])
    back = nmap.sample_model_field(torch.from_numpy(model_vals)[None, None].float())[0]
    sidx = np.stack(np.meshgrid(*(np.arange(n) for n in shape), indexing="ij"), -1).astype(np.float64)
    world = sidx @ aff[:3, :3].T + aff[:3, 3]
    truth = f(world @ w2t[:3, :3].T + w2t[:3, 3])
    # compare where the model box covers the point with a voxel to spare
    y = sidx @ nmap.matrix[:3, :3].T + nmap.matrix[:3, 3]
    inside = np.all((y > 1) & (y < np.array(MODEL_SHAPE) - 2), -1)
    assert inside.mean() > 0.3
    err = np.abs(back[inside] - truth[inside])
    assert err.max() < 0.05, err.max()  # trilinear error of a 6 mm grid on these wavelengths
    wrong = voxel_map(aff, _model_affine(), np.eye(4))  # without the registration the points do not match
    assert not np.allclose(wrong, nmap.matrix)


def test_identity_future_returns_the_scan_and_outside_the_taper_nothing_changes():
    shape, aff, w2t = _scan()
    rng = np.random.default_rng(1)
    scan = rng.random(shape).astype(np.float32)
    mask = np.zeros(shape, bool)
    mask[8:-8, 8:-8, 8:-8] = True
    nmap = NativeSpaceMap(shape, aff, MODEL_SHAPE, _model_affine(), w2t, brain_mask=mask, taper_mm=5.0)
    zero = torch.zeros((2, 3, *MODEL_SHAPE))
    # the identity future is the scan, up to the rounding of grid_sample's normalised coordinates
    np.testing.assert_allclose(nmap.warp(scan, nmap.carry(zero)), np.stack([scan, scan]), atol=2e-6)
    moved = nmap.warp(scan, nmap.carry(_smooth_field(MODEL_SHAPE, 0.8)))[0]
    w = taper_weight(mask, nmap.spacing, 5.0)
    assert np.abs(moved[mask] - scan[mask]).mean() > 0.05  # the brain moved
    np.testing.assert_array_equal(moved[w == 0], scan[w == 0])  # outside the brain + taper: bit for bit
    assert w[mask].min() == 1.0 and 0 < w[~mask].max() < 1.0


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"scan_shape": (30, 34)}, "must be 3D"),
        ({"brain_mask": np.ones((3, 3, 3), bool)}, "brain_mask has shape"),
    ],
)
def test_bad_geometry_is_refused(kwargs, match):
    shape, aff, w2t = _scan()
    args = {"scan_shape": shape, "scan_affine": aff, "model_shape": MODEL_SHAPE, "model_affine": _model_affine(),
            "world_to_template": w2t}
    args.update(kwargs)
    with pytest.raises(ValueError, match=match):
        NativeSpaceMap(**args)
