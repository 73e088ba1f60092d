"""register: coarse to fine, band-limited unknown, guarded L-BFGS, convergence stopping, CFL rule, folding."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from monai_igg.geodesic import (
    FluidMetric,
    NonFiniteError,
    cfl_num_steps,
    default_levels,
    default_metric,
    default_modes,
    from_band,
    integrate,
    register,
    registration_energy,
    shoot,
    to_band,
    warp,
)
from monai_igg.geodesic.optimizers import TrialRejected, minimize_lbfgs
from monai_igg.geodesic.registration_schedule import COURANT_BY_METHOD, level_metric, level_shapes

METRIC = FluidMetric()


def _pair(shape, displacement, seed=0, metric=METRIC, steps=10):
    """A smooth texture and its deformation along a known geodesic of ``metric``."""
    g = torch.Generator().manual_seed(seed)
    x = metric.apply(torch.randn(1, 1, *shape, generator=g, dtype=torch.float64), -0.6)
    src = ((x - x.min()) / (x.max() - x.min())).float()
    v = metric.random_velocity(1, shape, displacement, generator=g, dtype=torch.float32)
    tgt = warp(src, integrate(shoot(v, metric, num_steps=steps))[1][:, -1])
    return src, tgt, v


def _residual(res, src, tgt) -> float:
    return float((res.warped - tgt).norm() / (src - tgt).norm())


def test_cfl_rule_steps_grow_with_speed():
    v = METRIC.random_velocity(1, (16, 16), 1.0, generator=torch.Generator().manual_seed(0))
    steps = [cfl_num_steps(a * v, courant=0.5) for a in (1.0, 4.0, 16.0)]
    assert steps == [3, 8, 32]  # ceil(max|v| / 0.5) for max|v| = 1, 4, 16 voxels, at least 3
    assert [cfl_num_steps(a * v) for a in (1.0, 4.0, 16.0)] == [3, 3, 11]  # the default: RK4's 1.5 voxels per step
    assert cfl_num_steps(100 * v) == 64 and cfl_num_steps(3.0, courant=0.25) == 12
    with pytest.raises(ValueError, match="courant"):
        cfl_num_steps(v, courant=0.0)
    with pytest.raises(ValueError, match="min_steps"):
        cfl_num_steps(v, min_steps=8, max_steps=4)


def test_cfl_rule_in_register_follows_the_result():
    src, tgt, _ = _pair((24, 24), 1.0)
    small = register(src, tgt, METRIC, sigma=0.01, max_iter=15)
    src, tgt, _ = _pair((24, 24), 5.0)
    large = register(src, tgt, METRIC, sigma=0.01, max_iter=15)
    for res in (small, large):
        assert res.num_steps == cfl_num_steps(res.v0)
        assert res.velocities.shape[1] == res.num_steps + 1
    assert large.num_steps > small.num_steps
    # the Courant number follows the integrator: forward Euler keeps half a voxel per step
    euler = register(src, tgt, METRIC, sigma=0.01, max_iter=15, method="euler")
    assert euler.num_steps == cfl_num_steps(euler.v0, courant=COURANT_BY_METHOD["euler"])
    assert COURANT_BY_METHOD["euler"] < COURANT_BY_METHOD["rk4"] and euler.num_steps > cfl_num_steps(euler.v0)


def test_size_rules():
    assert default_metric((64, 64)).config() == METRIC.config() == default_metric((32, 32)).config()
    # 4x the voxels per side: a kernel 4x as long, and L weighs 4^-2 as much
    wide = default_metric((256, 200))
    assert wide.alpha / wide.gamma == pytest.approx(48.0) and wide.power == 3.0
    reference = FluidMetric(alpha=48.0)
    assert torch.allclose(wide.symbol((256, 200)), reference.symbol((256, 200)) / 16, rtol=1e-5)
    assert default_levels((16, 16)) == 1 and default_levels((64, 64)) == 2 and default_levels((257, 221)) == 3
    assert level_shapes((257, 221), 3) == [(65, 56), (129, 111), (257, 221)]
    # the same continuous operator: the coarse symbol at the coarse frequency equals the fine one
    coarse = level_metric(FluidMetric(alpha=12.0), (128, 128), (64, 64))
    assert coarse.alpha == pytest.approx(3.0)
    fine_sym = FluidMetric(alpha=12.0).symbol((128, 128))[1, 0]
    coarse_sym = coarse.symbol((64, 64))[1, 0]
    assert float(coarse_sym / fine_sym) == pytest.approx(1.0, rel=1e-3)
    # the narrow paper kernel passes every mode; a 16x wider one keeps an odd band
    assert default_modes(METRIC, (64, 64)) == (64, 64)
    wide = default_modes(FluidMetric(alpha=48.0), (256, 200))
    assert all(m % 2 == 1 and m < n for m, n in zip(wide, (256, 200)))


def test_size_rule_keeps_the_prior_of_the_anatomy():
    """The same smooth field of the anatomy (in voxels of each grid) on 64^2 and on 256^2 costs the same prior per
    voxel under ``default_metric``, so its balance with an image term, also a sum over voxels, does not change with
    the resolution. The rule before (alpha scaled, gamma kept) made it 16x dearer on the finer grid."""
    g = torch.Generator().manual_seed(0)
    # a smooth field (|k| <= 3 per axis): its series coefficients do not depend on the grid it is sampled on
    band = to_band(torch.randn(1, 2, 64, 64, dtype=torch.float64, generator=g), 7)
    coarse = from_band(band, (64, 64))
    fine = 4.0 * from_band(band, (256, 256))  # the same motion, in voxels 4x smaller
    per_voxel = [default_metric(v.shape[2:]).energy(v) / v[0, 0].numel() for v in (coarse, fine)]
    assert float(per_voxel[1] / per_voxel[0]) == pytest.approx(1.0, rel=0.03)
    kept_gamma = FluidMetric(alpha=48.0).energy(fine) / fine[0, 0].numel()
    assert float(kept_gamma / per_voxel[0]) > 10.0


def test_band_limited_unknown_stays_in_the_band():
    src, tgt, _ = _pair((32, 32), 2.0)
    res = register(src, tgt, METRIC, sigma=0.01, max_iter=40, modes=9, levels=1)
    assert res.modes == (9, 9)
    spec = torch.fft.fftn(res.v0.double(), dim=(2, 3)).abs()
    k = torch.fft.fftfreq(32, 1 / 32).abs()
    outside = (k[:, None] > 4) | (k[None, :] > 4)
    assert float(spec[..., outside].max()) < 1e-5 * float(spec.max())
    assert _residual(res, src, tgt) < 0.5
    full = register(src, tgt, METRIC, sigma=0.01, max_iter=40, levels=1, modes=32)
    assert full.modes == (32, 32) and float(torch.fft.fftn(full.v0.double(), dim=(2, 3)).abs()[..., outside].max()) > 0


@pytest.mark.slow
def test_multiresolution_recovers_the_geodesic():
    src, tgt, v_true = _pair((64, 64), 3.0, seed=1)
    res = register(src, tgt, METRIC, sigma=0.005, levels=default_levels((64, 64)))
    assert len(res.iterations) == 2  # 32^2 then 64^2
    assert _residual(res, src, tgt) < 0.1
    assert float((res.v0 - v_true).norm() / v_true.norm()) < 0.3
    assert float(res.detjac.min()) > 0
    # the coarse level did most of the work: the fine level started far below the unregistered energy
    fine_start = res.loss_history[res.evaluations[0] - res.rejected[0] + 1]  # rejected trials have no energy
    assert fine_start < 0.2 * float((src - tgt).square().sum()) / 0.005**2


def test_lbfgs_guard_backtracks_from_rejected_trials():
    # A nearly linear slope towards a minimum close to the edge of the region where the energy is defined
    # (|x| <= 2): the line search starts at 1 / |g|_1 and extrapolates up to x10 per trial, past the edge;
    # rejected trials must bring it back, not break it.
    x = torch.zeros(50, requires_grad=True)

    def energy(y):
        if float(y.detach().abs().max()) > 2.0:
            raise TrialRejected("outside")
        return 1e4 * (1.0 + (y - 1.9).square()).sqrt().sum()

    trace = minimize_lbfgs(x, energy, max_iter=50, tol=1e-9)
    assert trace.rejected >= 1
    assert torch.allclose(x.detach(), torch.full((50,), 1.9), atol=1e-3)


def test_lbfgs_never_evaluates_a_point_twice():
    # torch's LBFGS.step re-evaluates its starting point, which the previous chunk's line search had evaluated
    points: list = []

    def rosenbrock(y):
        points.append(y.detach().clone())
        return (100.0 * (y[1:] - y[:-1].square()).square() + (1.0 - y[:-1]).square()).sum()

    x = torch.zeros(10, dtype=torch.float64, requires_grad=True)
    trace = minimize_lbfgs(x, rosenbrock, max_iter=30, tol=1e-12)
    assert trace.iterations > 10  # several chunks
    assert trace.evaluations == len(points)
    assert all(not torch.equal(p, q) for i, p in enumerate(points) for q in points[:i])
    assert float(rosenbrock(x.detach())) < 0.5 * 9.0  # 9 at the start


def test_lbfgs_first_step_sets_the_first_trial():
    # On a large unknown torch's first trial, 1 / |g|_1, is tiny and the line search extrapolates through several
    # trials; `first_step` gives its length. On an isotropic quadratic the exact step along -g is 1 / (2 a).
    a, target = 3.0, torch.linspace(-1.0, 1.0, 400, dtype=torch.float64)
    runs = {}
    for given in (False, True):
        points: list = []

        def quadratic(y, points=points):
            points.append(y.detach().clone())
            return a * (y - target).square().sum()

        x = torch.zeros(400, dtype=torch.float64, requires_grad=True)
        step = (lambda g: 0.5 / a) if given else None
        trace = minimize_lbfgs(x, quadratic, max_iter=20, tol=1e-9, scale=1.0, first_step=step)
        runs[given] = (trace, points, x.detach())
    trace, points, x = runs[True]
    grad0 = -2.0 * a * target  # at y = 0
    assert torch.allclose(points[1], -grad0 / (2.0 * a))  # the first trial is the given step: the minimum itself
    assert torch.allclose(x, target) and torch.allclose(runs[False][2], target, atol=1e-6)
    assert trace.evaluations < runs[False][0].evaluations
    assert all(not torch.equal(p, q) for i, p in enumerate(points) for q in points[:i])  # nothing evaluated twice


def test_register_first_trial_moves_v0_by_one_voxel(monkeypatch):
    import monai_igg.geodesic.lddmm as lddmm

    real, speeds = lddmm.registration_energy, []

    def energy(v, *args, **kwargs):
        speeds.append(float(v.detach().square().sum(1).sqrt().max()))
        return real(v, *args, **kwargs)

    monkeypatch.setattr(lddmm, "registration_energy", energy)
    src, tgt, _ = _pair((32, 32), 3.0, seed=2)
    register(src, tgt, METRIC, sigma=0.01, max_iter=3)
    assert speeds[0] == 0.0 and speeds[1] == pytest.approx(lddmm.FIRST_TRIAL_VOXELS, rel=1e-4)
    # from a given v0 the optimiser's own first trial is kept
    speeds.clear()
    v0 = 0.5 * torch.ones(1, 2, 32, 32)
    register(src, tgt, METRIC, sigma=0.01, max_iter=3, v0_init=v0)
    assert speeds[1] == pytest.approx(0.5 * math.sqrt(2.0), rel=1e-2)  # torch's tiny trial: v0 barely moves


def test_lbfgs_register_rejects_unstable_trials_and_converges():
    # One RK4 time step resolves at most 2 voxels, the pair needs 3: the line search overshoots past 2.
    src, tgt, _ = _pair((32, 32), 3.0, seed=2)
    res = register(src, tgt, METRIC, sigma=0.005, num_steps=1, levels=1, max_iter=60)
    assert sum(res.rejected) >= 1 and float(res.v0.norm(dim=1).max()) <= 2.0
    assert all(math.isfinite(e) for e in res.loss_history)
    assert res.loss_history[-1] < 0.3 * res.loss_history[0]
    assert torch.isfinite(res.v0).all() and _residual(res, src, tgt) < 0.5


@pytest.mark.slow
def test_convergence_stops_before_max_iter():
    src, tgt, _ = _pair((32, 32), 1.0, seed=3)
    for optimizer in ("lbfgs", "adam"):
        lr = 0.05 if optimizer == "adam" else None
        res = register(src, tgt, METRIC, sigma=0.02, max_iter=300, optimizer=optimizer, lr=lr)
        assert res.converged and res.iterations[-1] < 300
        assert _residual(res, src, tgt) < 0.3


def test_default_tol_stops_early_at_the_same_accuracy():
    """The default L-BFGS tol (3e-3) against the previous 1e-4 on the 64^2 demo pair: fewer iterations, the same
    residual and map to 10 %."""
    from monai_igg.data import demo_pair

    pair = demo_pair(spatial_dims=2, size=64, max_displacement=3.0)
    src, tgt = pair["source"].as_tensor()[None].float(), pair["target"].as_tensor()[None].float()
    true = pair["phi_inv"][-1][None].float()
    default, strict = register(src, tgt, sigma=0.02), register(src, tgt, sigma=0.02, tol=1e-4)
    assert sum(default.iterations) < 0.7 * sum(strict.iterations)
    assert _residual(default, src, tgt) < 1.1 * _residual(strict, src, tgt)
    errors = [float((r.phi_inv[:, -1] - true).norm(dim=1).mean()) for r in (default, strict)]
    assert errors[0] < 1.1 * errors[1]


def test_folding_retry_reports_what_changed(monkeypatch):
    # Whether a registration folds is chaotic in its rounding (another CPU or thread count turns a small fold into
    # none), so the fold is made certain: the first ``folds`` results report min DetJac <= 0.
    import monai_igg.geodesic.lddmm as lddmm

    real = lddmm.jacobian_determinant
    src, tgt, _ = _pair((24, 24), 5.0)

    def run(folds, **kwargs):
        calls = []

        def folding(phi):
            calls.append(1)
            det = real(phi)
            return det - 2.0 * float(det.max()) if len(calls) <= folds else det

        monkeypatch.setattr(lddmm, "jacobian_determinant", folding)
        return register(src, tgt, sigma=0.01, max_iter=15, **kwargs)

    base = run(1, metric=METRIC, fold_retries=0)
    assert float(base.detjac.min()) <= 0 and base.retries == []  # returned as it is
    res = run(1, metric=METRIC, fold_retries=2)
    assert len(res.retries) == 1 and res.retries[0].endswith("<= 0: registered again with courant 1.5 -> 0.75")
    assert float(res.detjac.min()) > 0 and len(res.iterations) == 2
    assert res.num_steps == cfl_num_steps(res.v0, courant=0.75) > cfl_num_steps(res.v0)  # half the step: more steps
    # at most fold_retries, each halving again; with the metric left to the rule, the kernel widens too
    auto = run(5, metric=None, fold_retries=2)
    assert len(auto.retries) == 2 and float(auto.detjac.min()) <= 0
    assert "courant 1.5 -> 0.75, alpha 3 -> 12" in auto.retries[0] and "courant 0.75 -> 0.375" in auto.retries[1]
    assert auto.metric.alpha == 48.0


def test_fold_retry_starts_afresh_when_the_folded_v0_does_not_shoot(monkeypatch):
    # The folded v0 is the retry's starting point, but under the 4x wider kernel its momentum L v0 is rougher and
    # its geodesic can diverge (seen on a 10-voxel 64^2 pair): the retry must then start from v0 = 0, not fail
    # with an error about a `v0_init` the user never gave.
    import monai_igg.geodesic.lddmm as lddmm

    real_det, real_energy = lddmm.jacobian_determinant, lddmm.registration_energy
    src, tgt, _ = _pair((24, 24), 5.0)
    folds, starts = [], []

    def folding(phi):
        folds.append(1)
        det = real_det(phi)
        return det - 2.0 * float(det.max()) if len(folds) == 1 else det

    def energy(v, source, target, metric, *args, **kwargs):
        if metric.alpha == 12.0 and not starts:  # the retry's first evaluation: its starting point
            starts.append(float(v.detach().abs().max()))
            raise NonFiniteError("shoot('rk4') produced non-finite values")
        return real_energy(v, source, target, metric, *args, **kwargs)

    monkeypatch.setattr(lddmm, "jacobian_determinant", folding)
    monkeypatch.setattr(lddmm, "registration_energy", energy)
    res = register(src, tgt, sigma=0.01, max_iter=15, levels=1, method="rk4")
    assert starts[0] > 0  # the retry did start from the folded v0 first
    assert len(res.retries) == 1 and "alpha 3 -> 12, from v0 = 0" in res.retries[0]
    assert float(res.detjac.min()) > 0 and len(res.iterations) == 2 and res.metric.alpha == 12.0
    assert _residual(res, src, tgt) < 0.5


@pytest.mark.parametrize("shape", [(12, 10), (6, 8, 6)])
def test_checkpointed_gradient_matches_plain(shape):
    g = torch.Generator().manual_seed(5)
    v0 = METRIC.random_velocity(1, shape, 1.5, generator=g, dtype=torch.float64).requires_grad_(True)
    src = METRIC.apply(torch.randn(1, 1, *shape, generator=g, dtype=torch.float64), -0.5)
    tgt = torch.roll(src, 1, dims=2)
    grads = []
    for block in (0, 1, 2):
        total, _, _ = registration_energy(v0, src, tgt, METRIC, 0.1, 5, "rk4", checkpoint=block)
        (grad,) = torch.autograd.grad(total.sum(), v0)
        grads.append(grad)
    for grad in grads[1:]:
        assert float((grad - grads[0]).norm() / grads[0].norm()) < 1e-5


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"optimizer": "sgd"}, "optimizer"),
        ({"levels": 0}, "levels"),
        ({"levels": 6}, "levels"),
        ({"modes": 0}, "modes"),
        ({"modes": (3, 3, 3)}, "modes"),
        ({"modes": "low"}, "modes"),
        ({"courant": 0.0}, "courant"),
        ({"max_steps": 2}, "max_steps"),
        ({"fold_retries": -1}, "fold_retries"),
        ({"checkpoint": 0.5}, "checkpoint"),
        ({"checkpoint": True, "method": "lagrangian"}, "checkpoint"),
        ({"num_steps": 0}, "num_steps"),
        ({"tol": 0.0}, "tol"),
        ({"max_iter": 0}, "max_iter"),
        ({"lr": -1.0}, "lr"),
    ],
)
def test_bad_arguments_name_themselves(kwargs, match):
    img = torch.rand(1, 1, 16, 16)
    with pytest.raises(ValueError, match=match):
        register(img, img, METRIC, **kwargs)


def _bspline_pair(shape, mesh=6, displacement=2.0, seed=0):
    """MNI slice at ``shape`` and a SimpleITK B-spline deformation of it (random control points)."""
    sitk = pytest.importorskip("SimpleITK")
    from monai_igg.data.template import load_template

    img = load_template(2, size=shape, keys=("image",))["image"].as_tensor()[0].numpy().astype(np.float64)
    moving = sitk.GetImageFromArray(img.T.copy())  # SimpleITK indexes (x, y): the array axes reversed
    transform = sitk.BSplineTransformInitializer(moving, [mesh, mesh], 3)
    rng = np.random.default_rng(seed)
    transform.SetParameters(rng.normal(0.0, displacement / 2.0, len(transform.GetParameters())).tolist())
    warped = sitk.GetArrayFromImage(sitk.Resample(moving, moving, transform, sitk.sitkLinear, 0.0)).T
    return torch.from_numpy(img).float()[None, None], torch.from_numpy(warped.copy()).float()[None, None]


@pytest.mark.slow
def test_real_bspline_pair_registers_without_folding():
    src, tgt = _bspline_pair((128, 112))
    res = register(src, tgt, sigma=0.02)
    assert int((res.detjac <= 0).sum()) == 0
    # measured 0.110 (ANTs SyN with its defaults: 0.179 on the same pair)
    assert _residual(res, src, tgt) < 0.15


def test_flash_energy_is_the_rk4_energy_of_a_band_limited_v0():
    src, tgt, v = _pair((64, 64), 3.0, seed=2)
    v = from_band(to_band(v.double(), 21), (64, 64))  # a v0 in the band (21, 21)
    src, tgt = src.double(), tgt.double()
    ref = registration_energy(v, src, tgt, METRIC, 0.02, 8, "rk4")
    band = registration_energy(v, src, tgt, METRIC, 0.02, 8, "flash", modes=(21, 21))
    # the band model is the full-resolution one restricted to the band; the flow runs on 42^2
    torch.testing.assert_close(band[1], ref[1])  # the same prior
    unregistered = float((src - tgt).square().sum())
    assert float(ref[2]) < 0.01 * unregistered  # v0 explains the pair: the comparison is not trivial
    # the image terms agree to 1e-3 of the pair's unregistered mismatch (measured: 5e-5)
    assert abs(float(band[2] - ref[2])) < 1e-3 * unregistered
    with pytest.raises(ValueError, match="modes"):
        registration_energy(v, src, tgt, METRIC, 0.02, 8, "flash")


def test_flash_register_recovers_the_geodesic_like_rk4():
    from monai_igg.geodesic.lddmm import _shoots_on_band

    src, tgt, v_true = _pair((32, 32, 32), 2.0, seed=1)
    # 11 modes: the band's padded grid (16^3) is an eighth of 32^3, so the fine level is shot on the band
    ref = register(src, tgt, METRIC, sigma=0.005, method="rk4", modes=11)
    res = register(src, tgt, METRIC, sigma=0.005, method="flash", modes=11)
    assert _shoots_on_band("flash", res.modes, (32,) * 3) and res.method == "flash" and ref.method == "rk4"
    # where the band is more than an eighth of the grid, or the grid is small (overhead, not FFTs), "flash" shoots at
    # full resolution: the same result as rk4
    assert not _shoots_on_band("flash", (13,) * 3, (32,) * 3) and not _shoots_on_band("rk4", (5,) * 3, (32,) * 3)
    assert not _shoots_on_band("flash", (21, 21), (128, 128)) and _shoots_on_band("flash", (19, 17), (257, 221))
    assert _residual(res, src, tgt) < 0.1 and float(res.detjac.min()) > 0
    assert float((res.v0 - v_true).norm() / v_true.norm()) < 0.3
    # the same solution within a few percent of the displacement
    diff = float((res.phi_inv[:, -1] - ref.phi_inv[:, -1]).norm() / ref.phi_inv[:, -1].norm())
    assert diff < 0.05, diff


def test_default_shoots_on_the_band_where_it_pays_and_is_rk4_elsewhere():
    """The default ``method="flash"``: a 32^3 level's 20 % band (9 modes, padded to 15^3, a tenth of the grid) is
    shot on the band and recovers the pair as well as full-resolution RK4; on 64^2 the band would be a quarter of the
    grid (and 64^2 is below ``MIN_BAND_VOXELS``), and the default is exactly ``method="rk4"`` with the 1 % unknown."""
    from monai_igg.geodesic.lddmm import _band_of, _shoots_on_band
    from monai_igg.geodesic.registration_schedule import FLASH_MODES_RTOL

    src, tgt, _ = _pair((64, 64), 3.0, seed=2)
    auto = register(src, tgt, sigma=0.02)
    rk4 = register(src, tgt, sigma=0.02, method="rk4")
    assert auto.method == "rk4" and auto.modes == rk4.modes == default_modes(auto.metric, (64, 64))
    assert torch.equal(auto.v0, rk4.v0)
    src, tgt, v_true = _pair((32, 32, 32), 2.0, seed=0)
    auto = register(src, tgt, sigma=0.02)
    rk4 = register(src, tgt, sigma=0.02, method="rk4")
    band = default_modes(auto.metric, (32, 32, 32), rtol=FLASH_MODES_RTOL)
    assert auto.method == "flash" and auto.modes == band == (9, 9, 9) and rk4.modes == (32, 32, 32)
    assert _shoots_on_band("flash", _band_of(band, (32,) * 3), (32,) * 3)
    assert float(auto.detjac.min()) > 0
    assert _residual(auto, src, tgt) < 1.1 * _residual(rk4, src, tgt)
    # the band's v0 is the smooth part of rk4's: the same map within a few percent of its displacement
    diff = float((auto.phi_inv[:, -1] - rk4.phi_inv[:, -1]).norm() / rk4.phi_inv[:, -1].norm())
    assert diff < 0.1, diff


def test_courant_number_follows_the_path_each_level_is_shot_by(monkeypatch):
    """``courant=None`` takes the Courant number of the integrator that shoots the level: the default "flash" shoots
    a 32^3 level on the band (its number) and a 24^2 level by "rk4" (rk4's number, so exactly ``method="rk4"``).
    The numbers are patched apart so that the floor of MIN_STEPS cannot hide a wrong choice."""
    import monai_igg.geodesic.lddmm as lddmm

    monkeypatch.setattr(lddmm, "COURANT_BY_METHOD", {**COURANT_BY_METHOD, "rk4": 0.25, "flash": 1.0})
    for shape, speed, method in (((24, 24), 2.0, "rk4"), ((32, 32, 32), 2.0, "flash")):
        src, tgt, _ = _pair(shape, speed, seed=1)
        auto = register(src, tgt, sigma=0.02, max_iter=3)
        assert auto.method == method
        assert auto.num_steps == cfl_num_steps(auto.v0, courant={"rk4": 0.25, "flash": 1.0}[method])
    assert cfl_num_steps(auto.v0, courant=1.0) != cfl_num_steps(auto.v0, courant=0.25)
    explicit = register(src, tgt, sigma=0.02, max_iter=3, courant=0.5)  # an explicit number holds for every path
    assert explicit.num_steps == cfl_num_steps(explicit.v0, courant=0.5)


def test_fft_size():
    from monai_igg.geodesic.registration_schedule import fft_size

    assert fft_size(257, 8) == 264 and fft_size(221, 8) == 224 and fft_size(64) == 64 and fft_size(13) == 14
    assert fft_size(29, 4) == 32 and fft_size(1) == 1
    with pytest.raises(ValueError, match="fft_size"):
        fft_size(0)


def test_fft_pad_registers_on_a_fast_grid_and_crops_back():
    """A prime-sized pair: the fields come back on its grid, as good as without the padding; a grid that is already
    FFT-friendly is registered exactly as without the option."""
    from monai_igg.data import demo_pair

    # an image with a background margin, as the periodic model needs (a synthetic texture that fills its torus
    # would not survive the padding)
    pair = demo_pair(spatial_dims=2, size=(29, 23), max_displacement=1.5)
    src, tgt = pair["source"].as_tensor()[None].float(), pair["target"].as_tensor()[None].float()
    plain = register(src, tgt, METRIC, sigma=0.01, max_iter=30)
    padded = register(src, tgt, METRIC, sigma=0.01, max_iter=30, fft_pad=True)
    for name in ("v0", "warped", "detjac"):
        assert getattr(padded, name).shape == getattr(plain, name).shape, name
    for name in ("velocities", "phi", "phi_inv"):  # its own number of steps (the CFL rule of its v0)
        assert getattr(padded, name).shape == (1, padded.num_steps + 1, 2, 29, 23), name
    residual = lambda r: float((r.warped - tgt).norm() / (src - tgt).norm())  # noqa: E731
    assert residual(padded) < 1.2 * residual(plain) and residual(padded) < 0.5
    assert float(padded.detjac.min()) > 0
    assert padded.modes != plain.modes  # its unknown lived on the padded grid
    src, tgt, _ = _pair((24, 24), 2.0)
    a = register(src, tgt, METRIC, sigma=0.01, max_iter=10)
    b = register(src, tgt, METRIC, sigma=0.01, max_iter=10, fft_pad=True)
    assert torch.equal(a.v0, b.v0) and torch.equal(a.warped, b.warped)
    with pytest.raises(ValueError, match="v0_init"):
        register(src[..., :23], tgt[..., :23], METRIC, v0_init=torch.zeros(1, 2, 24, 24), fft_pad=True)
