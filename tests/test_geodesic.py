"""Properties of the geodesic core that would break if the mathematics were wrong."""

import math
import os
import shutil
import warnings

import pytest
import torch

from monai_igg.geodesic import (
    FluidMetric,
    compose,
    energy_drift,
    integrate,
    jacobian_determinant,
    register,
    shoot,
    spatial_gradient,
    warp,
)

METRIC = FluidMetric(alpha=3.0, gamma=1.0, power=3)
SHAPES = [(64, 64), (32, 32, 32)]


def smooth_field(shape, max_disp=3.0, seed=0, dtype=torch.float64, batch=1):
    g = torch.Generator().manual_seed(seed)
    return METRIC.random_velocity(batch, shape, max_displacement=max_disp, smoothness=2.0, generator=g, dtype=dtype)


def texture(shape, seed=0, roughness=0.5, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    x = METRIC.apply(torch.randn(1, 1, *shape, generator=g, dtype=dtype), -roughness)
    return (x - x.min()) / (x.max() - x.min())


def rel(a, b):
    return float((a - b).norm() / b.norm())


@pytest.mark.parametrize("shape", [(20, 17), (8, 9, 10)])
def test_velocity_inverts_momentum(shape):
    v = torch.randn(2, len(shape), *shape, dtype=torch.float64)
    assert torch.allclose(METRIC.velocity(METRIC.momentum(v)), v, atol=1e-10, rtol=0)
    assert torch.allclose(METRIC.momentum(METRIC.velocity(v)), v, atol=1e-10 * METRIC.momentum(v).abs().max(), rtol=0)


@pytest.mark.parametrize("shape", [(16, 15), (6, 7, 8)])
def test_energy_is_inner_product_and_positive(shape):
    v = torch.randn(3, len(shape), *shape, dtype=torch.float64)
    direct = (METRIC.momentum(v) * v).flatten(1).sum(1)
    assert torch.allclose(METRIC.energy(v), direct, rtol=1e-10)
    assert torch.allclose(METRIC.inner(v, v), direct, rtol=1e-10)
    assert bool((METRIC.energy(v) > 0).all())
    # constant fields: L acts as gamma^power on the zero frequency
    c = torch.ones(1, len(shape), *shape, dtype=torch.float64)
    assert torch.allclose(METRIC.momentum(c), c * METRIC.gamma**METRIC.power)


@pytest.mark.parametrize("shape", [(16, 15), (6, 7, 8)])
def test_energy_of_rfft_is_energy(shape):
    """Parseval on the half spectrum: even and odd last axes (the Nyquist bin counted once or absent)."""
    v = torch.randn(3, len(shape), *shape, dtype=torch.float64)
    vh = torch.fft.rfftn(v, dim=tuple(range(2, v.ndim)))
    direct = (METRIC.momentum(v) * v).flatten(1).sum(1)
    assert torch.allclose(METRIC.energy_of_rfft(vh, shape), direct, rtol=1e-10)


@pytest.mark.parametrize("method", ["euler", "rk4"])
def test_shoot_energy_check_uses_the_path_energies(method, monkeypatch):
    """The drift ``shoot`` checks (from the spectrum of v0 and the momentum the loop holds) is its path's."""
    import monai_igg.geodesic.epdiff as epdiff

    seen = []
    monkeypatch.setattr(epdiff, "_warn_energy_drift", lambda worst, *a: seen.append(worst))
    v0 = smooth_field((24, 20), 6.0).repeat(2, 1, 1, 1) * torch.tensor([1.0, 0.5]).view(2, 1, 1, 1)
    vs = shoot(v0.double(), METRIC, num_steps=2, method=method)
    assert len(seen) == 1
    expected = energy_drift(vs, METRIC)
    assert expected > 1 + 1e-6  # two coarse steps of a fast field: the energy does drift
    assert seen[0] == pytest.approx(expected, rel=1e-9)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64, torch.float16, torch.bfloat16, torch.complex64])
def test_all_finite_finds_every_bad_value(dtype):
    from monai_igg.geodesic._checks import all_finite

    for bad in (float("nan"), float("inf"), -float("inf")):
        for i in range(37):
            x = torch.randn(37, dtype=torch.float64).to(dtype)
            assert all_finite(x)
            x[i] = bad
            assert not all_finite(x)
            assert not all_finite(x.reshape(1, 37).expand(3, 37).t())  # strided view
    assert all_finite(torch.empty(0, dtype=dtype)) and all_finite(torch.arange(5))


@pytest.mark.parametrize("shape", SHAPES)
def test_energy_conserved_along_rk4_geodesic(shape):
    v0 = smooth_field(shape, 3.0)
    vs = shoot(v0, METRIC, num_steps=10, method="rk4")
    assert vs.shape == (1, 11, len(shape), *shape)
    assert torch.equal(vs[:, 0], v0)
    e = torch.stack([METRIC.energy(vs[:, k]) for k in range(11)])
    drift = float((e - e[0]).abs().max() / e[0])
    assert drift <= 0.01
    # the geodesic really moves (a no-op shooter would conserve energy trivially)
    assert rel(vs[:, -1], v0) > 0.05


@pytest.mark.parametrize("shape", [(48, 48), (20, 20, 20)])
def test_methods_converge_to_each_other(shape):
    v0 = smooth_field(shape, 3.0)
    rk4 = shoot(v0, METRIC, num_steps=10, method="rk4")
    lag = shoot(v0, METRIC, num_steps=10, method="lagrangian")
    assert rel(lag[:, -1], rk4[:, -1]) < 0.03
    ref = shoot(v0, METRIC, num_steps=40, method="rk4")[:, -1]
    e10 = rel(shoot(v0, METRIC, num_steps=10, method="euler")[:, -1], ref)
    e20 = rel(shoot(v0, METRIC, num_steps=20, method="euler")[:, -1], ref)
    # first order: halving dt halves the error (ratio 2, tolerance for higher-order terms)
    assert 1.6 < e10 / e20 < 2.5


@pytest.mark.parametrize("shape", SHAPES)
def test_inverse_map_and_positive_jacobian(shape):
    vs = shoot(smooth_field(shape, 3.0), METRIC, num_steps=10)
    phi, phi_inv = integrate(vs)
    assert phi.shape == vs.shape and phi_inv.shape == vs.shape
    assert float(phi[:, 0].abs().max()) == 0.0 and float(phi_inv[:, 0].abs().max()) == 0.0
    for k in (5, 10):
        residual = compose(phi_inv[:, k], phi[:, k]).norm(dim=1)
        assert float(residual.max()) <= 0.15
        residual = compose(phi[:, k], phi_inv[:, k]).norm(dim=1)
        assert float(residual.max()) <= 0.15
        assert float(jacobian_determinant(phi[:, k]).min()) > 0
        assert float(jacobian_determinant(phi_inv[:, k]).min()) > 0
    # a constant velocity c integrates to the translation t*c
    c = torch.zeros_like(vs)
    c[:, :, 0] = 1.25
    phi_c, phi_inv_c = integrate(c)
    t = torch.linspace(0, 1, vs.shape[1], dtype=vs.dtype)
    assert torch.allclose(phi_c[0, :, 0].flatten(1).mean(1), 1.25 * t)
    assert torch.allclose(phi_inv_c, -phi_c, atol=1e-12)


@pytest.mark.parametrize("dims", [2, 3])
def test_jacobian_determinant_matches_closed_form(dims):
    n = 64 if dims == 2 else 32
    shape = (n,) * dims
    x = torch.arange(n, dtype=torch.float64) * 2 * math.pi / n
    a = 2.0
    ddf = torch.zeros(1, dims, *shape, dtype=torch.float64)
    view = [1] * dims
    view[0] = -1
    # u_0 = a sin(2 pi x_0 / n): det = 1 + a (2 pi / n) cos(2 pi x_0 / n) in the continuum;
    # the central difference replaces 2 pi / n by sin(2 pi / n).
    ddf[0, 0] = (a * torch.sin(x)).reshape(view).expand(shape)
    expected = (1 + a * math.sin(2 * math.pi / n) * torch.cos(x)).reshape(view).expand(shape)
    assert torch.allclose(jacobian_determinant(ddf)[0, 0], expected, atol=1e-12)
    continuum = (1 + a * (2 * math.pi / n) * torch.cos(x)).reshape(view).expand(shape)
    assert torch.allclose(jacobian_determinant(ddf)[0, 0], continuum, atol=5e-3)
    # separable displacement: the Jacobian is diagonal and its determinant the product of the factors
    ddf2 = torch.zeros_like(ddf)
    for d in range(dims):
        v = [1] * dims
        v[d] = -1
        ddf2[0, d] = (a * torch.sin(x)).reshape(v).expand(shape)
    prod = torch.ones(shape, dtype=torch.float64)
    for d in range(dims):
        v = [1] * dims
        v[d] = -1
        prod = prod * (1 + a * math.sin(2 * math.pi / n) * torch.cos(x)).reshape(v)
    assert torch.allclose(jacobian_determinant(ddf2)[0, 0], prod, atol=1e-12)


@pytest.mark.parametrize("shape", [(12, 10), (6, 8, 5)])
def test_warp_identity_and_integer_translation(shape):
    img = torch.randn(2, 3, *shape, dtype=torch.float64)
    zero = torch.zeros(2, len(shape), *shape, dtype=torch.float64)
    assert torch.allclose(warp(img, zero), img, atol=1e-12)
    for axis in range(len(shape)):
        for k in (1, -2, 3):
            ddf = zero.clone()
            ddf[:, axis] = float(k)
            # image(x + k e_axis) is a roll by -k
            assert torch.allclose(warp(img, ddf), torch.roll(img, shifts=-k, dims=2 + axis), atol=1e-10)
            assert torch.equal(warp(img, ddf, mode="nearest"), torch.roll(img, shifts=-k, dims=2 + axis))


def test_spatial_gradient_is_periodic_central_difference():
    n = 32
    x = torch.arange(n, dtype=torch.float64) * 2 * math.pi / n
    f = torch.sin(x).reshape(1, 1, n, 1).expand(1, 1, n, 5)
    g = spatial_gradient(f)
    assert g.shape == (1, 1, 2, n, 5)
    assert torch.allclose(g[0, 0, 0], (math.sin(2 * math.pi / n) * torch.cos(x)).reshape(n, 1).expand(n, 5))
    assert float(g[0, 0, 1].abs().max()) < 1e-12


def test_gradcheck_through_shoot_integrate_warp():
    # linear interpolation has kinks at grid nodes; a random smooth case avoids landing on one
    shape = (8, 8)
    g = torch.Generator().manual_seed(4)
    v0 = (0.3 * METRIC.apply(torch.randn(1, 2, *shape, generator=g, dtype=torch.float64), -0.3)).requires_grad_(True)
    img = torch.randn(1, 1, *shape, generator=g, dtype=torch.float64).requires_grad_(True)

    def fn(v0, img):
        for method in ("rk4", "lagrangian"):
            vs = shoot(v0, METRIC, num_steps=2, method=method)
            phi, phi_inv = integrate(vs)
            out = warp(img, phi_inv[:, -1])
        return out, phi

    assert torch.autograd.gradcheck(fn, (v0, img), eps=1e-6, atol=1e-5)


@pytest.mark.parametrize("shape, max_iter", [((32, 32), 80), ((16, 16, 16), 100)])
def test_register_recovers_known_geodesic(shape, max_iter):
    src = texture(shape, seed=1, roughness=0.5)
    v_true = smooth_field(shape, 1.5, seed=2)
    steps = 10 if len(shape) == 2 else 5
    target = warp(src, integrate(shoot(v_true, METRIC, num_steps=steps))[1][:, -1])
    res = register(src, target, METRIC, num_steps=steps, sigma=0.002, max_iter=max_iter)
    before = float((src - target).square().sum())
    assert float(res.image_error.sum()) <= 0.05 * before
    assert rel(res.v0, v_true) <= 0.15
    assert res.velocities.shape == (1, steps + 1, len(shape), *shape)
    assert torch.allclose(res.warped, warp(src, res.phi_inv[:, -1]))
    assert float(res.detjac.min()) > 0
    assert res.loss_history[-1] < res.loss_history[0]


def test_float32_and_batch_independence():
    v = smooth_field((24, 24), 2.0, batch=3, dtype=torch.float32)
    vs = shoot(v, METRIC, num_steps=4)
    assert vs.dtype == torch.float32
    single = shoot(v[1:2], METRIC, num_steps=4)
    assert torch.allclose(vs[1:2], single, atol=1e-5)


@pytest.mark.parametrize(
    "call, match",
    [
        (lambda: shoot(torch.zeros(1, 3, 8, 8), METRIC), "channels"),
        (lambda: shoot(torch.zeros(1, 2, 8), METRIC), "shape"),
        (lambda: shoot(torch.full((1, 2, 8, 8), float("nan")), METRIC), "non-finite"),
        (lambda: shoot(torch.zeros(1, 2, 8, 8), METRIC, num_steps=0), "num_steps"),
        (lambda: shoot(torch.zeros(1, 2, 8, 8), METRIC, method="heun"), "method"),
        (lambda: FluidMetric(alpha=0.0), "alpha"),
        (lambda: FluidMetric(gamma=-1.0), "gamma"),
        (lambda: FluidMetric(power=float("inf")), "power"),
        (lambda: integrate(torch.zeros(1, 3, 2, 8, 8)[:, :1]), "time points"),
        (lambda: integrate(torch.zeros(1, 3, 3, 8, 8)), "components"),
        (lambda: warp(torch.zeros(1, 1, 8, 8), torch.zeros(1, 2, 8, 9)), "spatial shape"),
        (lambda: warp(torch.zeros(1, 1, 8, 8), torch.zeros(1, 2, 8, 8), mode="cubic"), "mode"),
        (lambda: jacobian_determinant(torch.zeros(1, 2, 4, 4, 4)), "channels"),
        (lambda: register(torch.zeros(1, 1, 8, 8), torch.zeros(1, 1, 8, 6), METRIC), "spatial shape"),
        (lambda: register(torch.zeros(1, 1, 8, 8), torch.zeros(1, 1, 8, 8), METRIC, sigma=0), "sigma"),
    ],
)
def test_bad_input_raises_value_error(call, match):
    with pytest.raises(ValueError, match=match):
        call()


@pytest.mark.parametrize("shape", [(12, 10), (6, 7, 8)])
def test_coadjoint_matches_its_definition_with_jacobians(shape):
    from monai_igg.geodesic import coadjoint, divergence

    g = torch.Generator().manual_seed(5)
    v = torch.randn(2, len(shape), *shape, generator=g, dtype=torch.float64)
    m = torch.randn(2, len(shape), *shape, generator=g, dtype=torch.float64)
    dv, dm = spatial_gradient(v), spatial_gradient(m)  # [:, i, d] = d_d x_i
    expected = (dv * m.unsqueeze(2)).sum(1) + (dm * v.unsqueeze(1)).sum(2) + m * divergence(v)
    assert torch.allclose(coadjoint(v, m), expected, atol=1e-12)
    # under autograd (another code path for the differences) the values are the same
    assert torch.allclose(coadjoint(v.requires_grad_(True), m), expected, atol=1e-12)


@pytest.mark.parametrize("shape", [(24, 20), (10, 12, 8)])
def test_fourier_state_integrators_are_textbook_schemes_on_epdiff_rhs(shape):
    from monai_igg.geodesic import epdiff_rhs

    v0 = smooth_field(shape, 3.0)
    dt = 1.0 / 4
    v_euler, v_rk4 = v0, v0
    for _ in range(4):
        v_euler = v_euler + dt * epdiff_rhs(v_euler, METRIC)
        k1 = epdiff_rhs(v_rk4, METRIC)
        k2 = epdiff_rhs(v_rk4 + 0.5 * dt * k1, METRIC)
        k3 = epdiff_rhs(v_rk4 + 0.5 * dt * k2, METRIC)
        k4 = epdiff_rhs(v_rk4 + dt * k3, METRIC)
        v_rk4 = v_rk4 + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    assert rel(shoot(v0, METRIC, 4, "euler")[:, -1], v_euler) < 1e-12
    assert rel(shoot(v0, METRIC, 4, "rk4")[:, -1], v_rk4) < 1e-12
    # and the right-hand side is -K ad*_v (L v)
    from monai_igg.geodesic import coadjoint

    expected = -METRIC.velocity(coadjoint(v0, METRIC.momentum(v0)))
    assert torch.allclose(epdiff_rhs(v0, METRIC), expected, atol=1e-12 * float(expected.abs().max()))


def test_compiled_coadjoint_is_the_eager_one_and_falls_back_loudly(monkeypatch):
    from monai_igg.geodesic import coadjoint, epdiff, use_compiled_kernels

    g = torch.Generator().manual_seed(7)
    for shape in ((12, 10), (6, 7, 8)):
        v, m = (torch.randn(2, len(shape), *shape, generator=g, dtype=torch.float64) for _ in "vm")
        # the functional form that torch.compile fuses is the same arithmetic as the in-place eager kernel
        torch.testing.assert_close(0.5 * epdiff._coadjoint_functional(v, m), coadjoint(v, m))
    # the compiled kernel serves where the fused CPU loop does not (autograd, CUDA): take the loop away here
    monkeypatch.setattr(epdiff, "fused_coadjoint", lambda v, m: None)
    v0 = smooth_field((16, 16), 2.0)
    ref = shoot(v0, METRIC, num_steps=4)
    # a private switch for this test, so that the suite's own setting is untouched
    monkeypatch.setattr(epdiff, "_COMPILE", {"enabled": False, "fn": None, "failed": False})
    assert use_compiled_kernels(True) is False

    def broken(*args, **kwargs):
        raise RuntimeError("no C++ compiler")

    monkeypatch.setattr(torch, "compile", broken)
    # without a working compiler: one warning, then the eager values
    with pytest.warns(RuntimeWarning, match="no C\\+\\+ compiler"):
        out = shoot(v0, METRIC, num_steps=4)
    assert torch.equal(out, ref)
    assert epdiff._COMPILE["failed"]
    assert use_compiled_kernels(False) is True


@pytest.mark.slow
@pytest.mark.skipif(
    not any(shutil.which(c) for c in ("c++", "g++", "clang++")),
    reason="torch.compile on CPU needs a C++ compiler (the fallback test covers machines without one)",
)
def test_compiled_coadjoint_shoots_the_same_geodesic(monkeypatch):
    from monai_igg.geodesic import epdiff

    monkeypatch.setattr(epdiff, "fused_coadjoint", lambda v, m: None)  # as above: the compiled path itself
    v0 = smooth_field((24, 20), 2.0, dtype=torch.float32)
    ref = shoot(v0, METRIC, num_steps=4)
    monkeypatch.setattr(epdiff, "_COMPILE", {"enabled": True, "fn": None, "failed": False})
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        out = shoot(v0, METRIC, num_steps=4)
    # with a compiler present, compiling must work: a silent fallback here would be a regression
    assert not epdiff._COMPILE["failed"], [str(w.message) for w in caught]
    assert epdiff._COMPILE["fn"] is not None  # the compiled kernel ran
    assert rel(out, ref) < 1e-5
    # and its backward: the gradient of the compiled geodesic is the eager one (float64: rounding only)
    v = smooth_field((16, 16), 2.0).requires_grad_(True)
    grad = torch.autograd.grad(shoot(v, METRIC, num_steps=4)[:, -1].square().sum(), v)[0]
    monkeypatch.setattr(epdiff, "_COMPILE", {"enabled": False, "fn": None, "failed": False})
    ref_grad = torch.autograd.grad(shoot(v, METRIC, num_steps=4)[:, -1].square().sum(), v)[0]
    assert rel(grad, ref_grad) < 1e-10


@pytest.mark.parametrize("shape", [(12, 10), (7, 1), (2, 5), (6, 7, 8), (3, 1, 4)])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_fused_coadjoint_is_the_eager_one(shape, dtype):
    """The fused CPU loop (no autograd) gives the eager kernel's values to rounding, wrapped borders and axes of
    1 or 2 voxels included; under autograd it steps aside for the differentiable kernel."""
    from monai_igg.geodesic import epdiff
    from monai_igg.geodesic._coadjoint_cpu import fused_coadjoint

    g = torch.Generator().manual_seed(3)
    v, m = (torch.randn(2, len(shape), *shape, generator=g, dtype=dtype) for _ in "vm")
    fused = fused_coadjoint(v, m)
    assert fused is not None and fused.dtype == dtype and fused.shape == v.shape
    eager = epdiff._coadjoint_eager(v, m)
    tol = 1e-6 if dtype == torch.float32 else 1e-13
    assert float((fused - eager).abs().max()) <= tol * float(eager.abs().max())
    # a non-contiguous input is read as the field it is
    vt = v.transpose(-1, -2).contiguous().transpose(-1, -2)
    torch.testing.assert_close(fused_coadjoint(vt, m), fused)
    assert fused_coadjoint(v.detach().to(torch.float16), m.to(torch.float16)) is None


@pytest.mark.parametrize("shape", [(5, 6), (2, 7), (4, 3, 5), (1, 4, 3)])
def test_fused_coadjoint_gradient(shape):
    """Under autograd the fused forward and backward loops: gradcheck in float64, and the eager kernel's
    gradients to rounding (wrapped borders and axes of 1 or 2 voxels included)."""
    from monai_igg.geodesic import epdiff
    from monai_igg.geodesic._coadjoint_cpu import fused_coadjoint

    g = torch.Generator().manual_seed(11)
    v, m, w = (torch.randn(2, len(shape), *shape, generator=g, dtype=torch.float64) for _ in "vmw")
    v.requires_grad_(True)
    m.requires_grad_(True)
    assert torch.autograd.gradcheck(fused_coadjoint, (v, m))
    fused = torch.autograd.grad((fused_coadjoint(v, m) * w).sum(), (v, m))
    eager = torch.autograd.grad((epdiff._coadjoint_eager(v, m) * w).sum(), (v, m))
    for a, b in zip(fused, eager):
        torch.testing.assert_close(a, b, atol=1e-12, rtol=1e-10)


def test_fused_coadjoint_from_two_threads_at_once():
    """Launches from concurrent Python threads (a thread-based data loader) are serialised, not a crash."""
    import threading

    from monai_igg.geodesic._coadjoint_cpu import fused_coadjoint

    v, m = torch.randn(2, 2, 2, 32, 32)
    expected = fused_coadjoint(v, m)
    results = []
    threads = [threading.Thread(target=lambda: results.append(fused_coadjoint(v, m))) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(results) == 4 and all(torch.equal(r, expected) for r in results)


def test_shoot_without_numba_is_the_same_geodesic(monkeypatch):
    """Without numba (a trimmed environment) the eager kernel shoots the same geodesic."""
    from monai_igg.geodesic import _coadjoint_cpu

    v0 = smooth_field((16, 12), 2.0)
    ref = shoot(v0, METRIC, num_steps=4)
    monkeypatch.setattr(_coadjoint_cpu, "_STATE", {"kernels": None, "failed": True})
    assert _coadjoint_cpu.fused_coadjoint(v0, v0) is None
    assert rel(shoot(v0, METRIC, num_steps=4), ref) < 1e-12


def _true_in_a_forked_child(check) -> bool:
    """Run ``check()`` in a forked child (it never returns into pytest); whether it exited cleanly with True."""
    read, write = os.pipe()
    pid = os.fork()
    if pid == 0:
        try:
            os.close(read)
            os.write(write, b"1" if check() else b"0")
        finally:
            os._exit(0)
    os.close(write)
    answer = os.read(read, 1)
    os.close(read)
    status = os.waitpid(pid, 0)[1]
    assert os.WIFEXITED(status) and os.WEXITSTATUS(status) == 0, status
    return answer == b"1"


@pytest.mark.skipif(not hasattr(os, "fork"), reason="needs os.fork")
def test_fused_coadjoint_in_a_forked_child():
    """A process forked after the fused loop ran (a DataLoader worker) runs it too: GNU OpenMP's threading layer
    would terminate such a child."""
    from monai_igg.geodesic._coadjoint_cpu import fused_coadjoint

    v, m = torch.randn(2, 1, 2, 16, 16)
    expected = fused_coadjoint(v, m)
    assert _true_in_a_forked_child(lambda: torch.equal(fused_coadjoint(v, m), expected))


def _grid_sample_path(field, coords):
    """sample_periodic by grid_sample (the path without the fused loop)."""
    import monai_igg.geodesic.interpolation as interpolation

    fused = interpolation.fused_sample_periodic
    interpolation.fused_sample_periodic = lambda f, c: None
    try:
        return interpolation.sample_periodic(field, coords)
    finally:
        interpolation.fused_sample_periodic = fused


def _off_grid_coords(shape, batch, spread, dtype, seed=0):
    from monai_igg.geodesic.interpolation import _identity_grid

    g = torch.Generator().manual_seed(seed)
    noise = torch.randn(batch, len(shape), *shape, generator=g, dtype=torch.float64).to(dtype)
    return _identity_grid(shape, None, dtype).unsqueeze(0) + spread * noise


@pytest.mark.parametrize("shape", [(9, 7), (5, 6, 7)])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_fused_sampling_is_grid_sample(shape, dtype):
    """Values of the fused periodic interpolation equal grid_sample's on the padded field, for coordinates far
    outside the grid (both signs) and an output grid of another shape; gradients too."""
    from monai_igg.geodesic._sampling_cpu import fused_sample_periodic

    field = torch.randn(2, 3, *shape, dtype=torch.float64).to(dtype)
    coords = _off_grid_coords(shape, 2, 5.0, dtype)
    for c in (coords, coords[..., :4].contiguous()):
        out = fused_sample_periodic(field, c)
        assert out is not None and out.shape == (2, 3, *c.shape[2:])
        torch.testing.assert_close(out, _grid_sample_path(field, c), atol=20 * torch.finfo(dtype).eps, rtol=0)
    f = field.double().requires_grad_(True)
    c = coords.double().requires_grad_(True)
    w = torch.randn(2, 3, *shape, dtype=torch.float64)
    fused = torch.autograd.grad((fused_sample_periodic(f, c) * w).sum(), (f, c))
    reference = torch.autograd.grad((_grid_sample_path(f, c) * w).sum(), (f, c))
    for a, b in zip(fused, reference):
        torch.testing.assert_close(a, b, atol=1e-12, rtol=1e-10)
    # one input without gradient: the other's is the same
    assert torch.equal(torch.autograd.grad((fused_sample_periodic(f.detach(), c) * w).sum(), c)[0], fused[1])
    assert torch.equal(torch.autograd.grad((fused_sample_periodic(f, c.detach()) * w).sum(), f)[0], fused[0])


@pytest.mark.parametrize("shape", [(6, 7), (4, 5, 6)])
def test_fused_sampling_gradient_on_grid_lines_is_the_central_difference(shape):
    """At the identity every coordinate lies on grid lines, where the interpolant has a kink: its coordinate
    gradient is the mean of both sides (gradcheck's finite differences agree), i.e. the central difference."""
    from monai_igg.geodesic._sampling_cpu import fused_sample_periodic
    from monai_igg.geodesic.interpolation import _identity_grid

    d = len(shape)
    field = torch.randn(2, 2, *shape, dtype=torch.float64)
    coords = _identity_grid(shape, None, torch.float64).unsqueeze(0).repeat(2, *[1] * (d + 1))
    coords[:, 0, 0] += 0.3  # one slab off the grid lines
    coords.requires_grad_(True)
    grad = torch.autograd.grad(fused_sample_periodic(field, coords).sum(), coords)[0]
    central = torch.stack([(field.roll(-1, 2 + a) - field.roll(1, 2 + a)).sum(1) / 2 for a in range(d)], 1)
    torch.testing.assert_close(grad[:, :, 1:], central[:, :, 1:], atol=1e-14, rtol=0)
    assert torch.autograd.gradcheck(lambda c: fused_sample_periodic(field, c), (coords,))
    f = field.clone().requires_grad_(True)
    assert torch.autograd.gradcheck(lambda x, c: fused_sample_periodic(x, c), (f, _off_grid_coords(shape, 2, 3.0,
                                    torch.float64).requires_grad_(True)))


def test_fused_sampling_leaves_bad_coordinates_to_grid_sample():
    """NaN, Inf and coordinates too large for an integer index take the grid_sample path, unchanged."""
    from monai_igg.geodesic._sampling_cpu import fused_sample_periodic
    from monai_igg.geodesic.interpolation import sample_periodic

    field = torch.randn(1, 2, 8, 8)
    for bad in (float("nan"), float("inf"), -float("inf"), 1e20):
        coords = _off_grid_coords((8, 8), 1, 1.0, torch.float32)
        coords[0, 1, 3, 3] = bad
        assert fused_sample_periodic(field, coords) is None
        assert torch.equal(sample_periodic(field, coords), _grid_sample_path(field, coords))
    # mixed dtypes are not its business either
    assert fused_sample_periodic(field.double(), _off_grid_coords((8, 8), 1, 1.0, torch.float32)) is None


@pytest.mark.skipif(not hasattr(os, "fork"), reason="needs os.fork")
def test_fused_sampling_in_a_forked_child():
    """A child forked after numba's pool started (the pool does not survive a fork) runs the serial build: the same
    values and gradients to the bit, so that a training resumed in another process repeats the same arithmetic."""
    from monai_igg.geodesic._sampling_cpu import fused_sample_periodic

    field = torch.randn(2, 2, 16, 16).requires_grad_(True)
    coords = _off_grid_coords((16, 16), 2, 2.0, torch.float32).requires_grad_(True)
    expected = fused_sample_periodic(field, coords)  # the parent runs the threaded build: its pool started
    grads = torch.autograd.grad(expected.square().sum(), (field, coords))

    def same():
        out = fused_sample_periodic(field, coords)
        return torch.equal(out, expected) and all(
            torch.equal(a, b) for a, b in zip(torch.autograd.grad(out.square().sum(), (field, coords)), grads))

    assert _true_in_a_forked_child(same)


@pytest.mark.parametrize("shape, batch", [((9, 7), 1), ((6, 7, 5), 1), ((6, 7, 5), 2)])
def test_fused_sampling_split_scatter(monkeypatch, shape, batch):
    """With fewer batch items than threads, each item's scatter of the field's gradient runs in several parts (own
    zeroed copies, summed after): the same gradients to rounding, and in a forked child (serial build) to the bit."""
    from monai_igg.geodesic import _sampling_cpu

    g = torch.Generator().manual_seed(5)
    field = torch.randn(batch, 3, *shape, generator=g, dtype=torch.float64).requires_grad_(True)
    coords = _off_grid_coords(shape, batch, 2.0, torch.float64).requires_grad_(True)
    w = torch.randn(batch, 3, *shape, generator=g, dtype=torch.float64)

    def grads():
        return torch.autograd.grad(_sampling_cpu.fused_sample_periodic(field, coords), (field, coords), w)

    whole = grads()
    monkeypatch.setattr(_sampling_cpu, "MIN_POINTS_PER_PART", 4)
    monkeypatch.setattr(_sampling_cpu, "launch_threads", lambda: 4)
    assert _sampling_cpu._scatter_parts(batch, math.prod(shape)) == 4 // batch
    split = grads()
    torch.testing.assert_close(split[0], whole[0], rtol=1e-12, atol=1e-12)
    assert not torch.equal(split[0], whole[0])  # the parts really changed the order of the sums
    assert torch.equal(split[1], whole[1])  # the coordinates' gradient is a gather: untouched
    assert _true_in_a_forked_child(lambda: all(torch.equal(a, b) for a, b in zip(grads(), split)))


def test_integrate_without_numba_is_the_same_flow(monkeypatch):
    """Without numba the flow is integrated by grid_sample, to rounding the same."""
    from monai_igg.geodesic import _sampling_cpu

    vs = shoot(smooth_field((16, 12), 2.0), METRIC, num_steps=4)
    ref = integrate(vs)
    monkeypatch.setattr(_sampling_cpu, "_STATE", {"kernels": None, "failed": True})
    assert _sampling_cpu.fused_sample_periodic(vs[:, 0], vs[:, 0]) is None
    for a, b in zip(integrate(vs), ref):
        assert rel(a, b) < 1e-12


def test_fused_kernels_keep_torch_thread_count():
    """numba's OpenMP pool sets the OpenMP thread count that torch shares when it starts: a process at
    ``torch.set_num_threads(1)`` ran at 2 threads after its first fused launch (in a fresh process, where the pool
    starts)."""
    import subprocess
    import sys

    code = (
        "import torch\n"
        "torch.set_num_threads(1)\n"
        "from monai_igg.geodesic._coadjoint_cpu import fused_coadjoint\n"
        "from monai_igg.geodesic._sampling_cpu import fused_sample_periodic\n"
        "v = torch.randn(1, 2, 8, 8)\n"
        "assert fused_coadjoint(v, v) is not None and fused_sample_periodic(v, v.abs()) is not None\n"
        "print(torch.get_num_threads())\n"
    )
    env = {**os.environ, "NUMBA_NUM_THREADS": "2", "OMP_NUM_THREADS": "2"}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=300)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split()[-1] == "1"


@pytest.mark.parametrize("forward", [True, False])
def test_integrate_last_only_keeps_no_history_and_the_same_maps(forward):
    vs = shoot(smooth_field((20, 17), 2.0, batch=2), METRIC, num_steps=5)
    phi, phi_inv = integrate(vs, forward=forward)
    phi_l, phi_inv_l = integrate(vs, forward=forward, last_only=True)
    assert phi_inv_l.shape == (2, 1, 2, 20, 17) and torch.equal(phi_inv_l, phi_inv[:, -1:])
    assert (phi_l is None) == (not forward) and (phi_l is None or torch.equal(phi_l, phi[:, -1:]))
