import math

import pytest
import torch

from monai_igg.networks.fno import FNO, FNOBlock, LatentGeodesicPropagator, SpectralConv


def _band_limited(n: int, spatial_dims: int, channels: int = 3) -> torch.Tensor:
    """A smooth periodic field with frequencies |k| <= 2, sampled on an n^d grid."""
    x = torch.arange(n, dtype=torch.float64) * 2 * math.pi / n
    grids = torch.meshgrid(*([x] * spatial_dims), indexing="ij")
    chans = []
    for c in range(channels):
        f = torch.ones_like(grids[0]) * 0.3 * c
        for d, g in enumerate(grids):
            f = f + torch.sin((d + 1) * g + c) + 0.5 * torch.cos(2 * g - d)
        chans.append(f)
    return torch.stack(chans)[None]


@pytest.mark.parametrize("spatial_dims,size", [(2, 16), (3, 8)])
def test_shapes_2d_3d(spatial_dims, size):
    x = torch.randn(2, 5, *([size] * spatial_dims))
    assert SpectralConv(spatial_dims, 5, 7, modes=4)(x).shape == (2, 7, *([size] * spatial_dims))
    assert FNOBlock(spatial_dims, 5, modes=4)(x).shape == x.shape
    assert FNO(spatial_dims, 5, 3, width=6, modes=3, num_layers=2)(x).shape == (2, 3, *([size] * spatial_dims))


@pytest.mark.parametrize("spatial_dims,sizes", [(2, (16, 32)), (3, (8, 16))])
def test_fno_layer_runs_unchanged_on_two_resolutions(spatial_dims, sizes):
    """Same weights, two grids: for a band-limited input the outputs agree on the common points."""
    layer = FNOBlock(spatial_dims, 3, modes=4).double()
    coarse_n, fine_n = sizes
    coarse = layer(_band_limited(coarse_n, spatial_dims))
    fine = layer(_band_limited(fine_n, spatial_dims))
    step = fine_n // coarse_n
    sub = fine[(slice(None), slice(None)) + (slice(None, None, step),) * spatial_dims]
    assert coarse.shape[2:] == (coarse_n,) * spatial_dims and fine.shape[2:] == (fine_n,) * spatial_dims
    torch.testing.assert_close(sub, coarse, atol=1e-10, rtol=1e-8)


def test_spectral_conv_is_circular_convolution_with_all_modes():
    """With every frequency retained and weights = FFT of a kernel, H is exactly circular convolution."""
    n, m = 8, 6  # m > n/2 exercises the mapping of negative frequencies onto the weight corners
    conv = SpectralConv(2, 1, 1, modes=m).double()
    kernel = torch.zeros(n, n, dtype=torch.float64)
    kernel[0, 0], kernel[1, 0], kernel[0, n - 1], kernel[2, 3] = 1.0, -0.5, 0.25, 0.7
    khat = torch.fft.rfftn(kernel)
    with torch.no_grad():
        w = torch.zeros_like(conv.weight)
        for j in range(2 * m):
            freq = j if j < m else j - 2 * m
            w[0, 0, j, : n // 2 + 1, 0] = khat[freq % n].real
            w[0, 0, j, : n // 2 + 1, 1] = khat[freq % n].imag
        conv.weight.copy_(w)
    x = torch.randn(1, 1, n, n, dtype=torch.float64)
    expected = sum(
        kernel[a, b] * torch.roll(x, shifts=(a, b), dims=(2, 3)) for a in range(n) for b in range(n) if kernel[a, b]
    )
    torch.testing.assert_close(conv(x), expected, atol=1e-12, rtol=1e-10)


def test_spectral_conv_translation_equivariant_and_low_pass():
    conv = SpectralConv(2, 2, 2, modes=3).double()
    x = torch.randn(1, 2, 16, 16, dtype=torch.float64)
    shifted = torch.roll(x, shifts=(3, -5), dims=(2, 3))
    torch.testing.assert_close(conv(shifted), torch.roll(conv(x), shifts=(3, -5), dims=(2, 3)))
    # a pure frequency above the retained band is annihilated
    k = torch.arange(16, dtype=torch.float64) * 2 * math.pi / 16
    high = torch.cos(6 * k)[None, None, :, None].expand(1, 2, 16, 16)
    assert conv(high).abs().max() < 1e-12


def test_spectral_weights_get_gradients_and_follow_dtype():
    conv = SpectralConv(3, 2, 2, modes=2)
    conv(torch.randn(1, 2, 8, 8, 8)).square().sum().backward()
    assert conv.weight.grad is not None and conv.weight.grad.abs().sum() > 0
    assert conv.double()(torch.randn(1, 2, 8, 8, 8, dtype=torch.float64)).dtype == torch.float64


def test_propagator_path_and_residual_start():
    prop = LatentGeodesicPropagator(2, channels=4, num_steps=5, width=8, modes=3, num_layers=2)
    z0 = torch.randn(3, 4, 8, 8)
    z = prop(z0)
    assert z.shape == (3, 6, 4, 8, 8)
    torch.testing.assert_close(z[:, 0], z0)
    # zero-initialised head: an untrained residual propagator gives the stationary path
    torch.testing.assert_close(z[:, -1], z0)
    assert prop(z0, num_steps=2).shape == (3, 3, 4, 8, 8)
    with torch.no_grad():
        prop.operator.project[-1].weight.normal_()
    z = prop(z0)
    assert not torch.allclose(z[:, 1], z0)
    torch.testing.assert_close(z[:, 2], prop.step(z[:, 1]))  # the same operator at every step


def test_fno_bad_input():
    with pytest.raises(ValueError, match=r"\(2, 3, 8, 8\)"):
        FNOBlock(2, 5, modes=4)(torch.randn(2, 3, 8, 8))
    with pytest.raises(ValueError, match="spatial dims"):
        FNOBlock(2, 5, modes=4)(torch.randn(2, 5, 8, 8, 8))
    with pytest.raises(ValueError, match="spatial_dims"):
        SpectralConv(1, 2, 2, modes=4)
    with pytest.raises(ValueError, match="modes"):
        SpectralConv(2, 2, 2, modes=0)
    with pytest.raises(ValueError, match="num_steps"):
        LatentGeodesicPropagator(2, 4, num_steps=0)


@pytest.mark.parametrize("spatial_dims", [2, 3])
def test_spectral_conv_batched_matches_single_samples(spatial_dims):
    """A batch large enough for the real-matmul channel mixing gives each sample's own (broadcast-path) result,
    values and gradients."""
    conv = SpectralConv(spatial_dims, 3, 4, modes=3).double()
    x = torch.randn(9, 3, *([8] * spatial_dims), dtype=torch.float64, requires_grad=True)
    y = conv(x)
    (gx,) = torch.autograd.grad(y.square().sum(), x)
    for b in (0, 8):
        xb = x[b : b + 1].detach().requires_grad_(True)
        yb = conv(xb)
        (gb,) = torch.autograd.grad(yb.square().sum(), xb)
        torch.testing.assert_close(y[b : b + 1], yb, atol=1e-12, rtol=1e-10)
        torch.testing.assert_close(gx[b : b + 1], gb, atol=1e-12, rtol=1e-10)


def test_spectral_conv_inference_cache_follows_weight_updates():
    """Without autograd the compact weight block is reused across calls, but never after the weights change (an
    optimiser step, load_state_dict): the result is always that of the current weights."""
    conv = SpectralConv(3, 2, 2, modes=4).double()  # an 8^3 grid keeps a sub-block of the 8-per-axis weights
    fresh = SpectralConv(3, 2, 2, modes=4).double()
    x = torch.randn(1, 2, 6, 6, 6, dtype=torch.float64)
    with torch.no_grad():
        first = conv(x)
        torch.testing.assert_close(conv(x), first)
        conv.weight.mul_(2.0)
        torch.testing.assert_close(conv(x), 2.0 * first)
        conv.load_state_dict(fresh.state_dict())
        torch.testing.assert_close(conv(x), fresh(x))
    opt = torch.optim.SGD(conv.parameters(), lr=1.0)
    conv(x).square().sum().backward()
    opt.step()
    with torch.no_grad():
        stepped = conv(x)
    assert not torch.allclose(stepped, fresh(x).detach())
    uncached = SpectralConv(3, 2, 2, modes=4).double()
    uncached.load_state_dict(conv.state_dict())
    torch.testing.assert_close(stepped, uncached(x).detach())  # with autograd: nothing cached
