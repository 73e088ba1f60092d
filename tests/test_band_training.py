"""Stage 1 on the decoder's band: band decoding reproduces full-resolution decoding, FLASH of a decoded v0 matches
full-resolution RK4, the stage-1 losses of band paths equal those of their fields (Parseval), and a FLASH-trained
stage 1 follows the same iterations as an RK4-trained one."""

import pytest
import torch
from ignite.engine import Events

from monai_igg.engines.stage1 import Stage1Inferer, build_stage1_trainer
from monai_igg.geodesic import FluidMetric, from_band, integrate, shoot, warp
from monai_igg.losses import Stage1Loss
from monai_igg.losses.geodesic import GeodesicLoss
from monai_igg.networks.autoencoder import NeurEPDiffAutoencoder

METRIC = FluidMetric(alpha=3.0, gamma=1.0, power=3)  # the paper's operator


def _ae(spatial_dims=2, registration_features=False, max_displacement=None, **kw):
    torch.manual_seed(0)
    args = dict(spatial_dims=spatial_dims, in_channels=1, latent_channels=6, downsample=8, num_steps=4, metric=METRIC,
                fno_modes=2, fno_width=6, fno_layers=1, registration_features=registration_features)
    args.update(kw)
    ae = NeurEPDiffAutoencoder(**args).double()
    if max_displacement is not None:
        # A fresh encoder returns almost the same latent everywhere, whose decoded v0 is a near-uniform
        # translation: a trivial geodesic. Give the pair a random latent instead (an instance attribute: the
        # network's own forward still runs), scaled so that v0 moves up to max_displacement voxels.
        shape = (64, 64) if spatial_dims == 2 else (32, 32, 32)
        g = torch.Generator().manual_seed(3)
        z0 = torch.randn(2, *ae.latent_shape(shape), generator=g, dtype=torch.float64)
        with torch.no_grad():
            z0 = z0 * (max_displacement / float(ae.decode(z0).norm(dim=1).max()))
            for _ in range(20):  # the decoder is not linear: a few rescalings
                z0 = z0 * (max_displacement / float(ae.decode(z0).norm(dim=1).max())) ** 0.5
        ae.encode = lambda source, target: z0[: source.shape[0]]
    return ae


def _pair(shape, seed=0):
    g = torch.Generator().manual_seed(seed)
    return (torch.rand(2, 1, *shape, generator=g, dtype=torch.float64),
            torch.rand(2, 1, *shape, generator=g, dtype=torch.float64))


def _full(c, shape):
    return from_band(c.flatten(0, 1), shape).reshape(*c.shape[:3], *shape)


@pytest.mark.parametrize("spatial_dims,shape", [(2, (64, 48)), (3, (32, 32, 16))])
@pytest.mark.parametrize("registration_features", [False, True])
def test_band_decoding_is_the_full_resolution_decoding(spatial_dims, shape, registration_features):
    ae = _ae(spatial_dims, registration_features)
    s, f = _pair(shape)
    z = ae.propagate(ae.encode(s, f))
    modes = ae.band_modes(shape)
    # the decoder learns on S / 4 (downsample 8, one learned level) and keeps frequencies below its Nyquist
    assert modes == tuple(n // 4 - 1 for n in shape)
    c = ae.decode(z, band=True)
    assert c.is_complex() and c.shape == (2, 5, spatial_dims, *modes)
    v = ae.decode(z)
    torch.testing.assert_close(_full(c, shape), v, atol=1e-12 * float(v.detach().abs().max()), rtol=0)
    torch.testing.assert_close(from_band(ae.decode(z[:, 0], band=True), shape), v[:, 0])


@pytest.mark.parametrize("spatial_dims,shape", [(2, (64, 64)), (3, (32, 32, 32))])
def test_flash_numerical_path_matches_full_resolution_rk4(spatial_dims, shape):
    ae = _ae(spatial_dims, max_displacement=3.0)
    s, f = _pair(shape, seed=1)
    with torch.no_grad():
        ref = ae(s, f, path="numerical", shooting_method="rk4")
        fl = ae(s, f, path="numerical", shooting_method="flash")
        band = ae(s, f, path="numerical", shooting_method="flash", band=True)
    v = ref["velocities"]
    change = float((v[:, -1] - v[:, 0]).norm() / v[:, 0].norm())
    assert change > 0.05, change  # the geodesic is far from a straight line: the comparison means something
    # FLASH truncates the products of EPDiff to the band: measured 0.4 % (2D) and 0.2 % (3D) at t = 1 here
    err = (fl["velocities"] - v).flatten(2).norm(dim=2) / v.flatten(2).norm(dim=2)
    assert float(err.max()) < 0.01, (float(err.max()), change)
    assert float(err[:, -1].max()) > float(err[:, 1].max())  # an integration error, growing along the path
    torch.testing.assert_close(_full(band["velocities"], shape), fl["velocities"])
    torch.testing.assert_close(band["warped"], fl["warped"])


def test_stage1_losses_of_band_paths_equal_those_of_their_fields():
    ae = _ae(max_displacement=3.0)
    s, f = _pair((64, 64), seed=2)
    for stage, kw in (("autoencoder", {"path": "numerical"}), ("propagator", {"path": "both", "deform": False}),
                      ("joint", {"path": "both"})):
        full = ae(s, f, shooting_method="flash", **kw)
        band = ae(s, f, shooting_method="flash", band=True, **kw)
        tf = Stage1Loss(METRIC, geodesic_method="rk4").terms(full, f, stage)
        tb = Stage1Loss(METRIC, geodesic_method="flash").terms(band, f, stage)
        for key in tf:
            if key != "reference":
                torch.testing.assert_close(tb[key], tf[key], rtol=1e-9, atol=1e-12)
    # the geodesic loss of a band path shoots its own reference on the band, as the autoencoder does
    out = ae(s, f, path="both", shooting_method="flash", band=True, deform=False)
    loss = GeodesicLoss(METRIC, method="flash")
    own = loss.terms(out["velocities"], spatial_shape=(64, 64))
    given = loss.terms(out["velocities"], out["numerical_velocities"])
    torch.testing.assert_close(own["mse"], given["mse"])
    # mse and relative L2 of the band equal those of the fields
    vf, rf = _full(out["velocities"], (64, 64)), _full(out["numerical_velocities"], (64, 64))
    ref = GeodesicLoss(METRIC).terms(vf, rf)
    torch.testing.assert_close(given["mse"], ref["mse"])
    torch.testing.assert_close(given["relative_l2"], ref["relative_l2"], rtol=1e-6, atol=1e-9)


def test_band_flow_equals_the_flow_of_the_fields():
    ae = _ae(max_displacement=3.0)
    s, f = _pair((64, 64), seed=3)
    c = ae.decode(ae.propagate(ae.encode(s, f)), band=True)
    full = ae.flow(s, _full(c, (64, 64)))
    band = ae.flow(s, c)
    assert band["warped"].dtype == torch.float64
    for key in ("phi", "phi_inv", "warped"):
        torch.testing.assert_close(band[key], full[key])


def test_flash_stage1_training_follows_the_rk4_iterations():
    yy, xx = torch.meshgrid(torch.arange(32.0), torch.arange(32.0), indexing="ij")
    img = METRIC.apply(((((yy - 16) ** 2 + (xx - 16) ** 2) < 64).float())[None, None], -0.2).repeat(2, 1, 1, 1)
    v0 = METRIC.random_velocity(2, (32, 32), max_displacement=2.0, generator=torch.Generator().manual_seed(1))
    _, phi_inv = integrate(shoot(v0, METRIC, num_steps=4))
    data = [{"source": img, "target": warp(img, phi_inv[:, -1])}]
    losses = {}
    for method in ("rk4", "flash"):
        torch.manual_seed(0)
        ae = NeurEPDiffAutoencoder(2, 1, latent_channels=6, downsample=4, num_steps=4, metric=METRIC, fno_modes=4,
                                   fno_width=6, fno_layers=1, channels=(8, 16))
        trainer = build_stage1_trainer(ae, data, schedule=[("autoencoder", 6), ("propagator", 2), ("joint", 2)],
                                       lr=5e-3, shooting_method=method, progress=False)
        log = []
        trainer.add_event_handler(Events.ITERATION_COMPLETED,
                                  lambda e, log=log: log.append(float(e.state.output[0]["loss"])))
        trainer.run()
        losses[method] = log
    assert losses["flash"][5] < losses["flash"][0]  # it trains
    # the same data, initialisation and batches: the runs differ by FLASH's truncation of EPDiff's products alone
    for a, b in zip(losses["rk4"], losses["flash"]):
        assert abs(a - b) <= 0.02 * abs(a) + 1e-6, (losses["rk4"], losses["flash"])


def test_band_errors_name_the_argument():
    ae = _ae()
    s, f = _pair((64, 64))
    with pytest.raises(ValueError, match="shooting_method"):
        ae(s, f, path="numerical", shooting_method="rk4", band=True)
    out = ae(s, f, path="latent", band=True, deform=False)
    with pytest.raises(ValueError, match="band"):
        GeodesicLoss(METRIC, method="rk4").terms(out["velocities"], spatial_shape=(64, 64))
    with pytest.raises(ValueError, match="spatial_shape"):
        GeodesicLoss(METRIC, method="flash").terms(out["velocities"])
    with pytest.raises(ValueError, match="full-resolution"):
        GeodesicLoss(METRIC, method="flash").terms(ae(s, f, path="latent", deform=False)["velocities"])
    assert Stage1Inferer("flash").shooting_method == "flash"


def test_coarse_flow_of_the_autoencoder_is_close_to_the_full_one_and_trains():
    ae = _ae(max_displacement=3.0)
    s, f = _pair((64, 64), seed=3)
    c = ae.decode(ae.propagate(ae.encode(s, f)), band=True)
    assert ae.band_modes((64, 64)) == (15, 15)  # 16^2 of the decoder's last grid, below Nyquist
    full = ae.flow(s, c, final_only=True)
    coarse = ae.flow(s, c, final_only=True, flow_downsample=2)  # 32^2 holds the 15-mode band
    assert coarse["warped"].shape == full["warped"].shape
    moved = float((full["warped"][:, -1] - s).norm())
    assert float((coarse["warped"][:, -1] - full["warped"][:, -1]).norm()) < 0.05 * moved
    with pytest.raises(ValueError, match="flow_downsample"):
        ae(s, f, deform="final", flow_downsample=8)  # 8^2 is smaller than the band
    with pytest.raises(ValueError, match="flow_downsample"):
        ae(s, f, flow_downsample=3)  # does not divide 64
    with pytest.raises(ValueError, match="flow_downsample"):
        Stage1Inferer(flow_downsample=0)
    # the trainer's inferer passes it on: one joint step runs with the coarse flow and its loss is close
    out = Stage1Inferer("flash", flow_downsample=2)(s, ae, f, stage="joint")
    ref = Stage1Inferer("flash")(s, ae, f, stage="joint")
    assert out["numerical_warped"].shape == ref["numerical_warped"].shape
    diff = float((out["numerical_warped"] - ref["numerical_warped"]).norm())
    assert diff < 0.05 * float((ref["numerical_warped"][:, -1] - s).norm())
