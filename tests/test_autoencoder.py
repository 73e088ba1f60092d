import math

import pytest
import torch

from monai_igg.geodesic import FluidMetric, shoot
from monai_igg.geodesic.spectral import fourier_downsample
from monai_igg.networks.autoencoder import OUTPUT_KEYS, NeurEPDiffAutoencoder, fourier_upsample


def _ae(spatial_dims=2, **kw):
    args = dict(
        spatial_dims=spatial_dims, in_channels=1, latent_channels=6, downsample=4, num_steps=3,
        metric=FluidMetric(alpha=2.0, gamma=1.0, power=2), fno_modes=3, fno_width=8, fno_layers=2, channels=(8, 8),
    )
    args.update(kw)
    return NeurEPDiffAutoencoder(**args)


@pytest.mark.parametrize("spatial_dims,size", [(2, 32), (3, 16)])
def test_shapes_2d_3d(spatial_dims, size):
    ae = _ae(spatial_dims)
    shape = (size,) * spatial_dims
    s, f = torch.rand(2, 1, *shape), torch.rand(2, 1, *shape)
    small = (size // 4,) * spatial_dims
    z0 = ae.encode(s, f)
    assert z0.shape == (2, 6, *small) == (2, *ae.latent_shape(shape))
    z = ae.propagate(z0)
    assert z.shape == (2, 4, 6, *small)
    torch.testing.assert_close(z[:, 0], z0)
    v = ae.decode(z)
    assert v.shape == (2, 4, spatial_dims, *shape)
    assert ae.decode(z0).shape == (2, spatial_dims, *shape)
    out = ae(s, f)
    assert set(out) == set(OUTPUT_KEYS)
    assert out["phi"].shape == out["phi_inv"].shape == (2, 4, spatial_dims, *shape)
    assert out["warped"].shape == (2, 4, 1, *shape)
    # t = 0: identity map and undeformed source
    assert out["phi"][:, 0].abs().max() == 0 and out["phi_inv"][:, 0].abs().max() == 0
    torch.testing.assert_close(out["warped"][:, 0], s)
    torch.testing.assert_close(out["velocities"], ae.decode(out["latents"]))
    latent_only = ae(s, f, deform=False)
    assert set(latent_only) == {"latents", "velocities"}


def test_numerical_path_is_epdiff_from_decoded_v0():
    ae = _ae()
    s, f = torch.rand(1, 1, 32, 32), torch.rand(1, 1, 32, 32)
    out = ae(s, f, path="numerical", shooting_method="euler")
    v0 = ae.decode(ae.encode(s, f))
    torch.testing.assert_close(out["velocities"], shoot(v0, ae.metric, num_steps=3, method="euler"))
    assert out["latents"].shape == (1, 1, 6, 8, 8)
    assert out["velocities"].requires_grad  # differentiable: the autoencoder stage trains through it
    both = ae(s, f, path="both", shooting_method="euler")
    torch.testing.assert_close(both["numerical_velocities"], out["velocities"])
    torch.testing.assert_close(both["velocities"], ae(s, f, deform=False)["velocities"])
    assert both["numerical_warped"].shape == (1, 4, 1, 32, 32) and "warped" not in both
    torch.testing.assert_close(both["numerical_warped"], out["warped"])


def test_decoder_output_is_metric_smoothed():
    """v = K u: the same weights without smoothing give u, and K u reproduces the smoothed decoder."""
    torch.manual_seed(1)
    smooth = _ae(velocity_smoothing=1.0)
    raw = _ae(velocity_smoothing=0.0)
    raw.load_state_dict(smooth.state_dict())
    z = torch.randn(2, 6, 8, 8)
    u = raw.decode(z)
    torch.testing.assert_close(smooth.decode(z), smooth.metric.velocity(u), atol=1e-6, rtol=1e-5)
    # and K damps the higher frequencies the convolutional decoder produces
    def high_fraction(x):
        p = torch.fft.rfftn(x, dim=(2, 3)).abs().square()
        k = torch.fft.fftfreq(x.shape[2]).abs()[:, None] * x.shape[2]
        return p[:, :, (k >= 3) | (torch.arange(p.shape[-1]) >= 3)[None]].sum() / p.sum()

    assert high_fraction(smooth.decode(z)) < 0.1 * high_fraction(u)


def test_gradients_reach_every_part():
    ae = _ae()
    s, f = torch.rand(2, 1, 32, 32), torch.rand(2, 1, 32, 32)
    out = ae(s, f)
    (out["warped"][:, -1] - f).square().mean().backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in ae.encoder.parameters())
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in ae.decoder.parameters())
    assert ae.propagator.operator.project[-1].weight.grad.abs().sum() > 0


def test_config_roundtrip_and_float64():
    ae = _ae(spatial_dims=3)
    clone = NeurEPDiffAutoencoder.from_config(ae.config)
    clone.load_state_dict(ae.state_dict())
    assert clone.config == ae.config
    assert clone.config["metric"] == {"alpha": 2.0, "gamma": 1.0, "power": 2.0}
    s, f = torch.rand(1, 1, 16, 16, 16), torch.rand(1, 1, 16, 16, 16)
    torch.testing.assert_close(clone(s, f)["velocities"], ae(s, f)["velocities"])
    out = ae.double()(s.double(), f.double())
    assert out["velocities"].dtype == torch.float64 and out["warped"].dtype == torch.float64


def test_bad_inputs_raise_with_shapes():
    ae = _ae()
    good = torch.rand(2, 1, 32, 32)
    with pytest.raises(ValueError, match=r"same shape.*\(2, 1, 32, 32\).*\(2, 1, 32, 64\)"):
        ae.encode(good, torch.rand(2, 1, 32, 64))
    with pytest.raises(ValueError, match=r"multiple of downsample=4.*\(30, 30\)"):
        ae.encode(torch.rand(2, 1, 30, 30), torch.rand(2, 1, 30, 30))
    with pytest.raises(ValueError, match=r"in_channels=1.*\(2, 3, 32, 32\)"):
        ae(torch.rand(2, 3, 32, 32), torch.rand(2, 3, 32, 32))
    with pytest.raises(ValueError, match=r"spatial dims.*\(2, 1, 32, 32, 32\)"):
        ae.encode(torch.rand(2, 1, 32, 32, 32), torch.rand(2, 1, 32, 32, 32))
    with pytest.raises(ValueError, match=r"C=6.*\(2, 4, 5, 8, 8\)"):
        ae.decode(torch.rand(2, 4, 5, 8, 8))
    with pytest.raises(ValueError, match=r"C=6.*\(2, 5, 8, 8\)"):
        ae.propagate(torch.rand(2, 5, 8, 8))
    with pytest.raises(ValueError, match="multiple of downsample"):
        ae.latent_shape((36, 30))
    with pytest.raises(ValueError, match="power of two"):
        _ae(downsample=6)
    with pytest.raises(ValueError, match="path"):
        ae(good, good, path="stationary")
    with pytest.raises(ValueError, match="metric"):
        _ae(metric="fluid")


@pytest.mark.parametrize("small,big", [((8, 10), (32, 40)), ((6, 5, 6), (12, 10, 12))])
def test_fourier_upsample_is_exact_for_band_limited_fields(small, big):
    def field(shape):
        grids = torch.meshgrid(*[torch.arange(n, dtype=torch.float64) * 2 * math.pi / n for n in shape], indexing="ij")
        f = 0.5 + sum(torch.cos(g + d) for d, g in enumerate(grids)) + torch.sin(grids[0] - 2 * grids[-1])
        return f[None, None]

    torch.testing.assert_close(fourier_upsample(field(small), big), field(big))
    x = torch.randn(2, 3, *small, dtype=torch.float64)
    shift = (1,) * len(small)
    factor = big[0] // small[0]
    up = fourier_upsample(x, big)
    torch.testing.assert_close(  # commutes with periodic shifts
        fourier_upsample(torch.roll(x, shift, dims=tuple(range(2, x.ndim))), big),
        torch.roll(up, tuple(factor * s for s in shift), dims=tuple(range(2, x.ndim))),
    )
    torch.testing.assert_close(up.mean(), x.mean())
    with pytest.raises(ValueError, match="spatial_size"):
        fourier_upsample(x, small[:-1])


@pytest.mark.parametrize("small,big", [((8, 10), (32, 40)), ((6, 5, 6), (12, 10, 12))])
def test_fourier_downsample_is_the_band_projection(small, big):
    x = torch.randn(2, 3, *big, dtype=torch.float64)
    down = fourier_downsample(x, small)
    assert down.shape == (2, 3, *small)
    projected = fourier_upsample(down, big)
    # idempotent and orthogonal: what it removes is orthogonal to what it keeps
    torch.testing.assert_close(fourier_upsample(fourier_downsample(projected, small), big), projected)
    assert abs(float((projected * (x - projected)).sum())) < 1e-9 * float(x.square().sum())
    # a field of the band comes back exactly on the coarse grid, and the mean is kept
    band = fourier_upsample(torch.randn(1, 2, *small, dtype=torch.float64), big)
    torch.testing.assert_close(fourier_upsample(fourier_downsample(band, small), big), band)
    torch.testing.assert_close(down.mean(), x.mean())
    with pytest.raises(ValueError, match="spatial_size"):
        fourier_downsample(x, big[:-1])
    with pytest.raises(ValueError, match="spatial_size"):
        fourier_downsample(x, tuple(n + 1 for n in big))


def test_decoder_levels():
    fast = _ae(downsample=8, channels=(8, 8, 8))
    assert fast.decoder.learned_levels == 1 and fast.decoder.spectral_factor == 4
    full = _ae(downsample=8, channels=(8, 8, 8), decoder_levels=3)
    assert full.decoder.spectral_factor == 1
    z = torch.randn(1, 6, 4, 4)
    assert fast.decode(z).shape == full.decode(z).shape == (1, 2, 32, 32)
    with pytest.raises(ValueError, match="learned_levels"):
        _ae(decoder_levels=5)
