"""The linearised registration step and the encoder input it feeds."""

import pytest
import torch

from monai_igg.geodesic import FluidMetric, integrate, linearized_registration_step, shoot, warp
from monai_igg.geodesic.spectral import fourier_downsample, fourier_upsample
from monai_igg.networks.autoencoder import NeurEPDiffAutoencoder

METRIC = FluidMetric(alpha=3.0, gamma=1.0, power=3.0)


def _pair(spatial_dims, size, max_displacement, seed=0):
    """A smooth source and its exact warp along the geodesic of a smooth ground-truth v0."""
    shape = (size,) * spatial_dims
    gen = torch.Generator().manual_seed(seed)
    s = METRIC.apply(torch.rand(1, 1, *shape, generator=gen, dtype=torch.float64), exponent=-0.3)
    s = (s - s.min()) / (s.max() - s.min())
    v0 = METRIC.random_velocity(1, shape, max_displacement=max_displacement, generator=gen, dtype=torch.float64)
    _, phi_inv = integrate(shoot(v0, METRIC, num_steps=5))
    return s, warp(s, phi_inv[:, -1]), v0


@pytest.mark.parametrize("spatial_dims,size", [(2, 32), (3, 16)])
def test_recovers_a_small_ground_truth_and_reduces_the_residual(spatial_dims, size):
    s, f, v0 = _pair(spatial_dims, size, max_displacement=0.3)
    step = linearized_registration_step(s, f, METRIC)
    assert step.shape == v0.shape
    cosine = float((step * v0).sum() / (step.norm() * v0.norm()))
    assert cosine > 0.85
    assert 0.5 < float(step.norm() / v0.norm()) < 1.2
    # s o phi^-1 ~ s(x - v): warping by the step brings the source towards the target
    residual = float((warp(s, -step) - f).norm() / (s - f).norm())
    assert residual < 0.5


@pytest.mark.parametrize("spatial_dims,size", [(2, 16), (3, 8)])
def test_identity_pair_gives_exactly_zero(spatial_dims, size):
    s = torch.rand(2, 1, *(size,) * spatial_dims)
    step = linearized_registration_step(s, s.clone(), METRIC)
    assert step.shape == (2, spatial_dims, *(size,) * spatial_dims)
    assert float(step.abs().max()) == 0.0
    constant = torch.ones(1, 1, *(size,) * spatial_dims)
    assert float(linearized_registration_step(constant, 0.5 * constant, METRIC).abs().max()) == 0.0


def test_invariant_to_intensity_scale_and_equivariant_to_shift():
    s, f, _ = _pair(2, 32, max_displacement=0.5, seed=1)
    step = linearized_registration_step(s, f, METRIC)
    # the optimal length absorbs any contrast: the step is a displacement, in voxels
    torch.testing.assert_close(linearized_registration_step(7.0 * s, 7.0 * f, METRIC), step)
    # the torus has no preferred origin
    rolled = linearized_registration_step(s.roll(5, dims=2), f.roll(5, dims=2), METRIC)
    torch.testing.assert_close(rolled, step.roll(5, dims=2))


def test_iterations_approach_the_ground_truth():
    s, f, v0 = _pair(2, 32, max_displacement=1.0, seed=4)
    errors, residuals = [], []
    for n in (1, 2, 4, 8):
        v = linearized_registration_step(s, f, METRIC, num_iterations=n)
        errors.append(float((v - v0).norm() / v0.norm()))
        residuals.append(float((warp(s, -v) - f).norm() / (s - f).norm()))
    assert errors[-1] < 0.7 * errors[0]
    assert residuals == sorted(residuals, reverse=True) and residuals[-1] < 0.5 * residuals[0]
    for bad in (0, 1.5, True):
        with pytest.raises(ValueError, match="num_iterations"):
            linearized_registration_step(s, f, METRIC, num_iterations=bad)


def test_batch_items_are_independent():
    a, fa, _ = _pair(2, 16, 0.4, seed=2)
    b, fb, _ = _pair(2, 16, 0.4, seed=3)
    both = linearized_registration_step(torch.cat([a, b]), torch.cat([fa, fb]), METRIC)
    torch.testing.assert_close(both[1:], linearized_registration_step(b, fb, METRIC))


def test_bad_inputs_name_the_argument():
    with pytest.raises(ValueError, match="same shape"):
        linearized_registration_step(torch.rand(1, 1, 8, 8), torch.rand(1, 1, 8, 6), METRIC)
    with pytest.raises(ValueError, match="source"):
        linearized_registration_step(torch.rand(8, 8), torch.rand(8, 8), METRIC)


def _ae(**kw):
    return NeurEPDiffAutoencoder(
        spatial_dims=kw.pop("spatial_dims", 2), latent_channels=4, downsample=4, num_steps=2, metric=METRIC,
        fno_modes=2, fno_width=4, fno_layers=1, channels=(4, 4), **kw,
    )


@pytest.mark.parametrize("spatial_dims,size", [(2, 16), (3, 8)])
def test_encoder_reads_the_step(spatial_dims, size):
    ae = _ae(spatial_dims=spatial_dims, registration_features=True)
    first = ae.encoder.features[0][0]
    assert first.in_channels == 2 + spatial_dims
    assert ae.config["registration_features"] is True
    rebuilt = NeurEPDiffAutoencoder.from_config(ae.config)
    rebuilt.load_state_dict(ae.state_dict())
    s, f = torch.rand(2, 1, *(size,) * spatial_dims), torch.rand(2, 1, *(size,) * spatial_dims)
    torch.testing.assert_close(rebuilt.encode(s, f), ae.encode(s, f))
    # the step is an input, not a constant: another target changes it and hence z0
    assert not torch.allclose(ae.encode(s, f), ae.encode(s, f.flip(-1)))


@pytest.mark.parametrize("spatial_dims,size", [(2, 16), (3, 8)])
def test_an_untrained_correction_returns_the_band_limited_step(spatial_dims, size):
    ae = _ae(spatial_dims=spatial_dims, registration_features=True, registration_iterations=3)
    assert ae.config["registration_iterations"] == 3
    with torch.no_grad():  # no correction: the encoder head and the decoder's last convolution give zero
        for conv in (ae.encoder.head, ae.decoder.features[-1][0]):
            conv.weight.zero_()
            conv.bias.zero_()
    s, f, _ = _pair(spatial_dims, size, max_displacement=0.5, seed=5)
    s, f = s.float(), f.float()
    step = linearized_registration_step(s, f, METRIC, num_iterations=3)
    with torch.no_grad():
        z0 = ae.encode(s, f)
    assert float(z0[:, spatial_dims:].abs().max()) == 0.0
    expected = fourier_upsample(fourier_downsample(step, z0.shape[2:]), step.shape[2:])
    torch.testing.assert_close(ae.decode(z0), expected)
    # the latent geodesic decodes through the same skip at every time point
    torch.testing.assert_close(ae.decode(z0[:, None].expand(-1, 2, *z0.shape[1:]))[:, 1], expected)
    with pytest.raises(ValueError, match="latent_channels"):
        NeurEPDiffAutoencoder(spatial_dims=3, latent_channels=2, downsample=4, registration_features=True)
    with pytest.raises(ValueError, match="registration_iterations"):
        _ae(registration_features=True, registration_iterations=0)


def test_default_config_is_unchanged_so_older_checkpoints_resume():
    ae = _ae()
    assert "registration_features" not in ae.config
    assert ae.encoder.features[0][0].in_channels == 2
    with pytest.raises(ValueError, match="features must have 0 channels"):
        ae.encoder(torch.rand(1, 1, 16, 16), torch.rand(1, 1, 16, 16), torch.rand(1, 2, 16, 16))
