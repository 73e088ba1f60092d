import pytest
import torch

from monai_igg.geodesic import FluidMetric, integrate, shoot, warp
from monai_igg.losses.geodesic import GeodesicLoss
from monai_igg.losses.registration import RegistrationLoss
from monai_igg.losses.stage1 import Stage1Loss

METRIC = FluidMetric(alpha=2.0, gamma=1.0, power=2)


def _geodesic(spatial=(24, 24), steps=4, batch=2, seed=0):
    g = torch.Generator().manual_seed(seed)
    v0 = METRIC.random_velocity(batch, spatial, max_displacement=3.0, generator=g, dtype=torch.float64)
    return shoot(v0, METRIC, num_steps=steps, method="rk4")


@pytest.mark.parametrize("spatial", [(24, 24), (12, 12, 12)])
def test_geodesic_loss_zero_on_numerical_geodesic_and_positive_when_shifted(spatial):
    vs = _geodesic(spatial)
    loss = GeodesicLoss(METRIC, method="rk4", reduction="none")
    exact = loss(vs)
    assert exact.shape == (2,)
    assert exact.abs().max() < 1e-10
    # the authors' off-by-one: v0 twice, the last step missing
    shifted = torch.cat([vs[:, :1], vs[:, :-1]], dim=1)
    off = loss(shifted)
    rel = GeodesicLoss(METRIC, mse_weight=0.0, relative_weight=1.0, reduction="none")(shifted)
    assert (off > 1e-3).all()
    assert (rel > 0.01).all()  # a one-step shift is a percent-level relative error here
    # a different scheme is a different target: the rk4 path is not an exact euler geodesic
    assert GeodesicLoss(METRIC, method="euler")(vs) > 1e-3


def test_geodesic_loss_target_is_detached_and_reusable():
    vs = _geodesic().clone().requires_grad_(True)
    loss_fn = GeodesicLoss(METRIC, mse_weight=1.0, relative_weight=0.5)
    perturbed = vs + 0.01 * torch.randn_like(vs)
    loss_fn(perturbed).backward()
    # no gradient flows through the EPDiff solver into v0 (t = 0 is not compared either)
    assert vs.grad[:, 0].abs().max() == 0
    assert vs.grad[:, 1:].abs().max() > 0
    ref = loss_fn.reference(perturbed)
    torch.testing.assert_close(ref[:, 0], perturbed[:, 0].detach())
    assert not ref.requires_grad
    torch.testing.assert_close(loss_fn(perturbed, reference=ref), loss_fn(perturbed))
    terms = loss_fn.terms(perturbed)
    torch.testing.assert_close(terms["loss"], terms["mse"] + 0.5 * terms["relative_l2"])


def test_geodesic_loss_reductions_and_errors():
    vs = _geodesic()
    per = GeodesicLoss(METRIC, reduction="none")(vs + 0.1)
    torch.testing.assert_close(GeodesicLoss(METRIC, reduction="sum")(vs + 0.1), per.sum())
    torch.testing.assert_close(GeodesicLoss(METRIC)(vs + 0.1), per.mean())
    with pytest.raises(ValueError, match=r"\(2, 2, 24, 24\)"):
        GeodesicLoss(METRIC)(vs[:, 0])
    with pytest.raises(ValueError, match=r"T >= 1"):
        GeodesicLoss(METRIC)(vs[:, :1])
    with pytest.raises(ValueError, match="reference"):
        GeodesicLoss(METRIC)(vs, reference=vs[:, :2])
    with pytest.raises(ValueError, match="method"):
        GeodesicLoss(METRIC, method="midpoint")


def test_registration_loss_formula_and_normalisation():
    torch.manual_seed(0)
    warped, target = torch.rand(2, 1, 16, 16, dtype=torch.float64), torch.rand(2, 1, 16, 16, dtype=torch.float64)
    v0 = METRIC.random_velocity(2, (16, 16), max_displacement=1.0, dtype=torch.float64)
    raw = RegistrationLoss(METRIC, sigma=0.1, normalize=False, reduction="none")(warped, target, v0)
    expected = (warped - target).square().flatten(1).sum(1) / 0.01 + 0.5 * METRIC.energy(v0)
    torch.testing.assert_close(raw, expected)
    normalised = RegistrationLoss(METRIC, sigma=0.1, reduction="none")(warped, target, v0)
    torch.testing.assert_close(normalised * 256, raw)  # same functional, per voxel
    assert RegistrationLoss(METRIC)(target, target, torch.zeros_like(v0)) == 0
    terms = RegistrationLoss(METRIC, sigma=0.1, energy_weight=2.0).terms(warped, target, v0)
    torch.testing.assert_close(terms["energy"], 2.0 * METRIC.energy(v0) / 256)
    with pytest.raises(ValueError, match=r"\(2, 1, 16, 16\).*\(2, 1, 16, 8\)"):
        RegistrationLoss(METRIC)(warped, target[..., :8], v0)
    with pytest.raises(ValueError, match=r"v0 must have shape \(2, 2, 16, 16\)"):
        RegistrationLoss(METRIC)(warped, target, v0[:, :1])
    with pytest.raises(ValueError, match="sigma"):
        RegistrationLoss(METRIC, sigma=0.0)


def test_registration_loss_prefers_the_true_deformation():
    """The true geodesic beats both no deformation and a 'more of the same' overshoot."""
    g = torch.Generator().manual_seed(3)
    source = METRIC.apply(torch.rand(1, 1, 24, 24, generator=g, dtype=torch.float64), -1.0)
    source = (source - source.min()) / (source.max() - source.min())
    v0 = METRIC.random_velocity(1, (24, 24), max_displacement=2.0, generator=g, dtype=torch.float64)
    loss = RegistrationLoss(METRIC, sigma=0.02)

    def value(scale):
        _, phi_inv = integrate(shoot(scale * v0, METRIC, num_steps=4))
        return loss(warp(source, phi_inv[:, -1]), target, scale * v0)

    _, phi_inv = integrate(shoot(v0, METRIC, num_steps=4))
    target = warp(source, phi_inv[:, -1])
    assert value(1.0) < value(0.0) and value(1.0) < value(1.5)


def test_stage1_loss_terms_per_stage():
    torch.manual_seed(0)
    vs = _geodesic((16, 16), steps=3)
    vs = vs + 0.05 * torch.randn_like(vs)
    phi, phi_inv = integrate(vs)
    source = torch.rand(2, 1, 16, 16, dtype=torch.float64)
    warped = torch.stack([warp(source, phi_inv[:, t]) for t in range(4)], 1)
    target = torch.rand(2, 1, 16, 16, dtype=torch.float64)
    output = {"velocities": vs, "warped": warped}
    loss = Stage1Loss(METRIC, sigma=0.1, eta=3.0, reduction="none")
    reg = RegistrationLoss(METRIC, sigma=0.1, reduction="none")(warped[:, -1], target, vs[:, 0])
    geo = GeodesicLoss(METRIC, reduction="none")(vs)
    ae = loss.terms(output, target, stage="autoencoder")
    assert "geodesic" not in ae
    torch.testing.assert_close(ae["loss"], reg)
    prop = loss.terms({"velocities": vs}, target, stage="propagator")
    assert set(prop) == {"geodesic", "loss", "reference"}
    torch.testing.assert_close(prop["loss"], 3.0 * geo)
    torch.testing.assert_close(loss(output, target, stage="joint"), reg + 3.0 * geo)
    with pytest.raises(ValueError, match="stage"):
        loss(output, target, stage="decoder")
    with pytest.raises(ValueError, match="warped"):
        loss({"velocities": vs}, target, stage="joint")


def test_stage1_loss_uses_numerical_path_when_given():
    """path="both": the image term deforms with the EPDiff flow, the geodesic target is that path."""
    torch.manual_seed(0)
    numerical = _geodesic((16, 16), steps=3)
    learned = numerical + 0.05 * torch.randn_like(numerical)
    learned[:, 0] = numerical[:, 0]
    _, phi_inv = integrate(numerical)
    source = torch.rand(2, 1, 16, 16, dtype=torch.float64)
    num_warped = torch.stack([warp(source, phi_inv[:, t]) for t in range(4)], 1)
    target = num_warped[:, -1].clone()
    output = {"velocities": learned, "numerical_velocities": numerical, "numerical_warped": num_warped,
              "warped": torch.zeros_like(num_warped)}
    loss = Stage1Loss(METRIC, sigma=0.1, eta=2.0, geodesic_method="euler", reduction="none")
    terms = loss.terms(output, target, stage="joint")
    assert terms["similarity"].abs().max() == 0  # the numerical warp is used, not output["warped"]
    # the given numerical path is the target (an euler reference would differ from the rk4 path)
    expected = 2.0 * GeodesicLoss(METRIC, reduction="none")(learned, reference=numerical)
    torch.testing.assert_close(terms["geodesic"], expected)
    torch.testing.assert_close(terms["reference"], numerical)
