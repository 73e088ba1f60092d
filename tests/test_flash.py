"""Band-limited (FLASH) geodesics: layout, projections, agreement with full-resolution shooting."""

import math

import pytest
import torch

from monai_igg.geodesic import (
    FluidMetric,
    band_energy,
    from_band,
    integrate,
    shoot,
    shoot_band,
    to_band,
)

METRIC = FluidMetric(alpha=3.0, gamma=1.0, power=3)


def smooth_field(shape, max_disp=3.0, seed=0, dtype=torch.float64, batch=1):
    g = torch.Generator().manual_seed(seed)
    return METRIC.random_velocity(batch, shape, max_displacement=max_disp, smoothness=2.0, generator=g, dtype=dtype)


def rel(a, b):
    return float((a - b).norm() / b.norm())


@pytest.mark.parametrize("shape,modes", [((9, 10), (5, 4)), ((6, 7, 8), (3, 4, 5))])
def test_band_layout_is_the_centred_fourier_series(shape, modes):
    # v(x) = sum_k c_k exp(2 pi i k.x / S), entry j of an axis of M modes holding k = j - M // 2
    g = torch.Generator().manual_seed(1)
    c = to_band(torch.randn(2, len(shape), *shape, generator=g, dtype=torch.float64), modes)
    phase = torch.zeros(shape, dtype=torch.float64)
    expected = torch.zeros(2, len(shape), *shape, dtype=torch.complex128)
    for idx in torch.cartesian_prod(*[torch.arange(m) for m in modes]).reshape(-1, len(shape)):
        k = [int(j) - m // 2 for j, m in zip(idx, modes)]
        phase = sum(
            2
            * math.pi
            * kd
            * torch.arange(n, dtype=torch.float64).reshape([-1 if a == d else 1 for a in range(len(shape))])
            / n
            for d, (kd, n) in enumerate(zip(k, shape))
        )
        expected = expected + c[(slice(None), slice(None), *idx.tolist())].reshape(
            2, -1, *[1] * len(shape)
        ) * torch.exp(1j * phase)
    assert expected.imag.abs().max() < 1e-12  # the band of a real field is Hermitian
    assert torch.allclose(from_band(c, shape), expected.real, atol=1e-12)
    # an even axis holds its unpaired k = -M/2 entry at zero
    for d, m in enumerate(modes):
        if m % 2 == 0:
            assert float(c.select(2 + d, 0).abs().max()) == 0.0


@pytest.mark.parametrize("shape,modes", [((32, 30), 12), ((16, 18, 20), (7, 8, 9))])
def test_round_trip_is_exact_for_band_limited_fields(shape, modes):
    v = smooth_field(shape, batch=2)
    c = to_band(v, modes)
    vb = from_band(c, shape)
    assert torch.allclose(to_band(vb, modes), c, atol=1e-13)
    assert torch.allclose(from_band(to_band(vb, modes), shape), vb, atol=1e-12)
    # to_band is the orthogonal projection: the residual has no band component
    assert float(to_band(v - vb, modes).abs().max()) < 1e-13
    # Parseval on the band is the metric's energy of the full-resolution field
    assert torch.allclose(band_energy(c, METRIC, shape), METRIC.energy(vb), rtol=1e-12)


@pytest.mark.parametrize("shape,modes", [((64, 64), 16), ((24, 24, 24), 10)])
def test_flash_agrees_with_full_resolution_rk4(shape, modes):
    v0 = from_band(to_band(smooth_field(shape, 3.0), modes), shape)  # band-limited v0
    ref = shoot(v0, METRIC, num_steps=10, method="rk4")
    vs = shoot(v0, METRIC, num_steps=10, method="flash", modes=modes)
    assert vs.shape == ref.shape
    assert torch.allclose(vs[:, 0], v0, atol=1e-12)
    assert rel(ref[:, -1], v0) > 0.05  # the geodesic moves: agreement is not trivial
    assert rel(vs[:, -1], ref[:, -1]) <= 0.02
    # the same geodesic, staying in the band, then brought to full resolution only for the flow
    cs = shoot_band(to_band(v0, modes), METRIC, shape, num_steps=10)
    phi_band, phi_inv_band = integrate(cs, spatial_size=shape)
    phi, phi_inv = integrate(vs)
    assert torch.allclose(phi_band, phi, atol=1e-10) and torch.allclose(phi_inv_band, phi_inv, atol=1e-10)


@pytest.mark.parametrize("shape,modes", [((48, 48), 12), ((20, 20, 20), 8)])
def test_band_energy_is_conserved(shape, modes):
    c0 = to_band(smooth_field(shape, 3.0), modes)
    cs = shoot_band(c0, METRIC, shape, num_steps=10)
    assert cs.shape == (1, 11, len(shape), *((modes,) * len(shape)))
    e = torch.stack([band_energy(cs[:, k], METRIC, shape) for k in range(11)])
    # spectral derivatives and dealiased products: the semi-discrete band system conserves
    # (L v, v) exactly, so only RK4's time error remains
    assert float((e - e[0]).abs().max() / e[0]) < 1e-6
    assert rel(cs[:, -1], c0) > 0.05


@pytest.mark.parametrize("shape,mode_list", [((64, 64), (8, 12, 16)), ((24, 24, 24), (4, 6, 8))])
def test_flash_converges_as_modes_grow(shape, mode_list):
    # v0 is not band-limited: the truncation error shrinks with the band, down to the ~0.3 % by which
    # spectral derivatives (band) and central differences (full resolution) differ on this field
    v0 = smooth_field(shape, 3.0)
    ref = shoot(v0, METRIC, num_steps=10, method="rk4")[:, -1]
    errors = [rel(shoot(v0, METRIC, num_steps=10, method="flash", modes=m)[:, -1], ref) for m in mode_list]
    assert all(b < a for a, b in zip(errors, errors[1:])), errors
    assert errors[-1] < 0.3 * errors[0]


def test_central_derivative_band_converges_to_the_full_resolution_model():
    # with the central-difference symbol the band integrates the full-resolution scheme itself
    shape = (32, 32)
    v0 = smooth_field(shape, 3.0)
    ref = shoot(v0, METRIC, num_steps=10, method="rk4")[:, -1]
    errs = []
    for m in (16, 24, 31):
        cs = shoot_band(to_band(v0, m), METRIC, shape, num_steps=10, derivative="central")
        errs.append(rel(from_band(cs[:, -1], shape), ref))
    assert errs[0] > errs[1] > errs[2] and errs[2] < 1e-3, errs


def test_flash_commutes_with_periodic_shifts_and_rk4_is_fourth_order():
    shape = (32, 28)
    v0 = smooth_field(shape, 3.0)
    a = shoot(torch.roll(v0, (5, -3), (2, 3)), METRIC, 6, "flash", modes=10)
    b = torch.roll(shoot(v0, METRIC, 6, "flash", modes=10), (5, -3), (3, 4))
    assert torch.allclose(a, b, atol=1e-10)
    c0 = to_band(v0, 10)
    ref = shoot_band(c0, METRIC, shape, 32)[:, -1]
    e4 = rel(shoot_band(c0, METRIC, shape, 4)[:, -1], ref)
    e8 = rel(shoot_band(c0, METRIC, shape, 8)[:, -1], ref)
    assert e4 / e8 > 10  # 2^4 = 16 for a fourth-order method; Euler would give 2
    eu4 = rel(shoot_band(c0, METRIC, shape, 4, integrator="euler")[:, -1], ref)
    eu8 = rel(shoot_band(c0, METRIC, shape, 8, integrator="euler")[:, -1], ref)
    assert 1.6 < eu4 / eu8 < 2.5


def test_flash_dtypes_empty_batch_and_gradients():
    shape = (16, 16)
    v32 = smooth_field(shape, 2.0, dtype=torch.float32)
    out = shoot(v32, METRIC, 4, "flash", modes=6)
    assert out.dtype == torch.float32
    assert shoot(v32.half(), METRIC, 4, "flash", modes=6).dtype == torch.float16
    assert shoot(v32[:0], METRIC, 4, "flash", modes=6).shape == (0, 5, 2, *shape)
    v = smooth_field((6, 6), 1.0).requires_grad_(True)
    assert torch.autograd.gradcheck(lambda x: shoot(x, METRIC, 2, "flash", modes=5)[:, -1], (v,))


def test_bad_input_names_the_argument():
    shape = (16, 16)
    v0 = smooth_field(shape)
    c = to_band(v0, 6)
    with pytest.raises(ValueError, match="modes"):
        shoot(v0, METRIC, 4, "flash")
    with pytest.raises(ValueError, match="modes"):
        shoot(v0, METRIC, 4, "flash", modes=17)
    with pytest.raises(ValueError, match="modes"):
        to_band(v0, (4, 4, 4))
    with pytest.raises(ValueError, match="modes"):
        to_band(v0, 0)
    with pytest.raises(ValueError, match="modes"):
        shoot(v0, METRIC, 4, "rk4", modes=6)
    with pytest.raises(ValueError, match="vh"):
        from_band(v0, shape)  # a real field is not a band
    with pytest.raises(ValueError, match="vh"):
        from_band(c[:, :1], shape)  # wrong channel count
    with pytest.raises(ValueError, match="vh"):
        from_band(c, (5, 16))  # more modes than the grid
    with pytest.raises(ValueError, match="spatial_shape"):
        shoot_band(c, METRIC, (16, 16, 16))
    with pytest.raises(ValueError, match="derivative"):
        shoot_band(c, METRIC, shape, derivative="forward")
    with pytest.raises(ValueError, match="num_steps"):
        shoot_band(c, METRIC, shape, num_steps=0)
    with pytest.raises(ValueError, match="spatial_size"):
        integrate(shoot_band(c, METRIC, shape, 2))


@pytest.mark.parametrize("shape,modes", [((16, 12), (7, 6)), ((8, 10, 12), (5, 6, 7))])
def test_band_symbol_is_the_metric_on_the_band(shape, modes):
    from monai_igg.geodesic import band_symbol

    c = to_band(smooth_field(shape, dtype=torch.float64), modes)
    v = from_band(c, shape)
    for exponent in (1.0, -1.0, 0.5):
        sym = band_symbol(METRIC, modes, shape, exponent, dtype=torch.float64)
        assert sym.shape == modes
        torch.testing.assert_close(from_band(c * sym, shape), METRIC.apply(v, exponent))
    with pytest.raises(ValueError, match="modes"):
        band_symbol(METRIC, (40,) * len(shape), shape)


def test_pad_band_keeps_the_field():
    from monai_igg.geodesic import pad_band

    shape = (16, 15)
    for small in ((5, 4), (6, 7)):
        c = to_band(smooth_field(shape, seed=2), small)
        big = pad_band(c, (11, 10))
        assert big.shape == (1, 2, 11, 10)
        torch.testing.assert_close(from_band(big, shape), from_band(c, shape))
        torch.testing.assert_close(to_band(from_band(big, shape), small), c)
    with pytest.raises(ValueError, match="modes"):
        pad_band(c, (3, 3))


@pytest.mark.parametrize("shape,modes", [((64, 64), 15), ((32, 32, 32), 7)])
def test_flow_on_a_coarser_grid_converges_to_the_full_resolution_flow(shape, modes):
    cs = shoot_band(to_band(smooth_field(shape, 3.0), modes), METRIC, shape, num_steps=6)
    phi, phi_inv = integrate(cs, spatial_size=shape)
    assert float(phi_inv[:, -1].abs().max()) > 1.0  # the flow moves by more than a voxel
    errors = []
    for factor in (4, 2):
        grid = tuple(n // factor for n in shape)
        phi_c, phi_inv_c = integrate(cs, spatial_size=shape, grid_size=grid)
        assert phi_c.shape == phi.shape and phi_inv_c.shape == phi_inv.shape
        assert float(phi_inv_c[:, 0].abs().max()) == 0.0  # phi_0^-1 = id exactly
        errors.append((rel(phi_c[:, -1], phi[:, -1]), rel(phi_inv_c[:, -1], phi_inv[:, -1])))
    # a grid that holds the band twice over: within 2 % of the full-resolution flow, and closer than the 4x one
    assert max(errors[1]) <= 0.02, errors
    assert errors[1][0] < errors[0][0] and errors[1][1] < errors[0][1], errors
    # real velocities are taken to the coarse grid by spectral truncation: the same flow for band-limited ones
    vs = from_band(cs.flatten(0, 1), shape).reshape(*cs.shape[:3], *shape)
    grid = tuple(n // 2 for n in shape)
    for a, b in zip(integrate(vs, grid_size=grid), integrate(cs, spatial_size=shape, grid_size=grid)):
        torch.testing.assert_close(a, b, rtol=1e-9, atol=1e-10)
    # last_only: the t = 1 displacements alone, on the coarse grid as on the full one
    for g in (grid, shape):
        phi_l, phi_inv_l = integrate(cs, spatial_size=shape, grid_size=g, last_only=True)
        phi_a, phi_inv_a = integrate(cs, spatial_size=shape, grid_size=g)
        assert phi_l.shape[1] == 1 and phi_inv_l.shape[1] == 1
        torch.testing.assert_close(phi_l, phi_a[:, -1:], rtol=0, atol=1e-12)
        torch.testing.assert_close(phi_inv_l, phi_inv_a[:, -1:], rtol=0, atol=1e-12)
    # an empty batch gives empty maps of the image grid
    empty = integrate(cs[:0], spatial_size=shape, grid_size=grid)
    assert empty[0].shape == (0, *phi.shape[1:]) and empty[1].shape == (0, *phi_inv.shape[1:])
    # grid_size = S is the full-resolution flow itself
    for a, b in zip(integrate(cs, spatial_size=shape, grid_size=shape), (phi, phi_inv)):
        assert torch.equal(a, b)


def test_coarse_flow_bad_grid_names_the_argument():
    shape = (32, 32)
    cs = shoot_band(to_band(smooth_field(shape, 2.0), 15), METRIC, shape, num_steps=2)
    with pytest.raises(ValueError, match="grid_size"):
        integrate(cs, spatial_size=shape, grid_size=(16, 16, 16))
    with pytest.raises(ValueError, match="grid_size"):
        integrate(cs, spatial_size=shape, grid_size=(64, 32))
    with pytest.raises(ValueError, match="more than the grid"):
        integrate(cs, spatial_size=shape, grid_size=(8, 8))  # 15 modes do not fit 8 points
