"""LatentGeodesicDiffusion: layouts (2D frames-as-axis, 3D frames-as-channels), conditioning dropout with
learned null embeddings, empty text, normalisation buffers and bad input."""

import pytest
import torch

from monai_igg.networks.covariates import DEFAULT_COVARIATES
from monai_igg.networks.diffusion import LatentGeodesicDiffusion, template_gradient
from monai_igg.networks.text import TextEmbedding

E = 6


def tiny(spatial_dims=2, frames=5, covariates=DEFAULT_COVARIATES, **kw):
    s = (4,) * spatial_dims
    big = (16,) * spatial_dims
    args = dict(text_embed_dim=E, cross_attention_dim=16, covariates=covariates, channels=(8, 16),
                attention_levels=(False, True), num_head_channels=8, norm_num_groups=8, num_train_timesteps=50)
    args.update(kw)
    net = LatentGeodesicDiffusion(spatial_dims, 3, frames, s, big, **args)
    # MONAI zero-initialises the output convolution; give it weights so outputs depend on the inputs
    for p in net.unet.parameters():
        if p.ndim > 1 and bool((p == 0).all()):
            torch.nn.init.normal_(p, std=0.05)
    return net


def text(b, length=3, null_rows=()):
    mask = torch.ones(b, length, dtype=torch.bool)
    mask[0, -1] = False
    for r in null_rows:
        mask[r] = False
    tokens = torch.randn(b, length, E) * mask[..., None]
    pooled = torch.randn(b, E) * mask.any(1, keepdim=True)
    return TextEmbedding(tokens, mask, pooled)


@pytest.mark.parametrize("spatial_dims,fold", [(2, False), (2, True), (3, True)])
def test_shapes_and_frame_padding(spatial_dims, fold):
    net = tiny(spatial_dims, frames=5, fold_frames=fold).eval()
    b = 2
    x = torch.randn(b, 5, 3, *net.latent_shape)
    tmpl = torch.rand(b, 1, *net.image_shape)
    t = text(b)
    out = net(x, torch.tensor([3, 40]), tmpl, t, {"age": [70, 80]})
    assert out.shape == x.shape
    # the prediction for a sample depends on that sample only (padding / batching do not mix items)
    out0 = net(x[:1], torch.tensor([3]), tmpl[:1], t[:1], {"age": [70]})
    assert torch.allclose(out0, out[:1], atol=1e-5)
    # and it depends on the template condition
    out1 = net(x[:1], torch.tensor([3]), tmpl[1:], t[:1], {"age": [70]})
    assert not torch.allclose(out1, out0, atol=1e-5)


def test_template_gradient_is_area_downsampled():
    img = torch.rand(2, 1, 16, 16)
    g = template_gradient(img, (4, 4))
    assert g.shape == (2, 2, 4, 4)
    # periodic central difference along axis 0, averaged over 4x4 cells
    full = (torch.roll(img, -1, 2) - torch.roll(img, 1, 2)) / 2
    assert torch.allclose(g[:, 0], full[:, 0].reshape(2, 4, 4, 4, 4).mean((2, 4)), atol=1e-6)


def test_conditioning_dropout_rates_and_independence():
    p_img, p_txt = 0.3, 0.2
    net = tiny(template_drop_prob=p_img, text_drop_prob=p_txt).train()
    n = 4000
    tmpl = torch.rand(n, 1, 16, 16) + 0.1
    cond, ctx = net.encode_conditions(tmpl, text(n), {"age": torch.full((n,), 75.0)})
    null_c = net.null_template_condition(n)
    null_k = net.null_context(n)
    dropped_img = (cond == null_c).flatten(1).all(1)
    dropped_txt = (ctx == null_k).flatten(1).all(1)
    sd = lambda p: 4 * (p * (1 - p) / n) ** 0.5  # noqa: E731
    assert abs(dropped_img.float().mean() - p_img) < sd(p_img)
    assert abs(dropped_txt.float().mean() - p_txt) < sd(p_txt)
    both = (dropped_img & dropped_txt).float().mean()
    assert abs(both - p_img * p_txt) < sd(p_img * p_txt)
    # rows that were not dropped carry the real conditions
    assert torch.allclose(cond[~dropped_img], net.template_condition(tmpl)[~dropped_img])
    # eval mode: nothing dropped
    net.eval()
    cond_e, ctx_e = net.encode_conditions(tmpl[:50], text(50), None)
    assert not (cond_e == null_c[:50]).flatten(1).all(1).any()


def test_null_embeddings_receive_gradients():
    net = tiny().train()
    b = 3
    x = torch.randn(b, 5, 3, 4, 4)
    drop = torch.ones(b, dtype=torch.bool)
    out = net(x, torch.tensor([1, 2, 3]), torch.rand(b, 1, 16, 16), text(b), {"age": [60, 70, 80]},
              drop_template=drop, drop_text=drop)
    out.square().mean().backward()
    for p in (net.null_template, net.null_text, net.covariate_embedding.null):
        assert p.grad is not None and p.grad.abs().sum() > 0
    # the real-text projection got no gradient: its rows were all replaced by the null text
    assert net.text_proj.weight.grad is None or net.text_proj.weight.grad.abs().sum() == 0


@pytest.mark.parametrize("max_text_tokens", [None, 4])
def test_empty_text_is_null_text(max_text_tokens):
    net = tiny(max_text_tokens=max_text_tokens, covariates=None).eval()
    t = text(3, null_rows=(1,))
    ctx = net.text_context(t, None, 3)
    null = net.null_context(3)
    assert torch.equal(ctx[1], null[1])
    assert not torch.allclose(ctx[0], null[0]) and not torch.allclose(ctx[2], null[2])
    assert torch.equal(net.text_context(None, None, 3), null)


def test_normalisation_buffers_roundtrip():
    net = tiny()
    z = torch.randn(20, 5, 3, 4, 4) * torch.tensor([2.0, 0.5, 3.0]).view(1, 1, 3, 1, 1) + 4.0
    net.fit_normalization(z, torch.rand(20, 1, 16, 16))
    zn = net.normalize(z)
    assert torch.allclose(zn.mean((0, 1, 3, 4)), torch.zeros(3), atol=1e-5)
    assert torch.allclose(zn.std((0, 1, 3, 4)), torch.ones(3), atol=1e-4)
    assert torch.allclose(net.denormalize(zn), z, atol=1e-5)
    sd = net.state_dict()
    assert {"latent_shift", "latent_scale", "template_scale", "normalization_fitted"} <= set(sd)
    other = LatentGeodesicDiffusion.from_config(net.config)
    other.load_state_dict(sd)
    assert torch.equal(other.latent_scale, net.latent_scale) and bool(other.normalization_fitted)


def test_bad_input():
    net = tiny().eval()
    x = torch.randn(1, 5, 3, 4, 4)
    with pytest.raises(ValueError, match="trained for"):
        net(x, torch.tensor([1]), torch.rand(1, 1, 32, 32))
    with pytest.raises(ValueError, match="dimension"):
        net(x, torch.tensor([1]), None, TextEmbedding.null(1, E + 1))
    with pytest.raises(ValueError, match=r"\(B, T\+1, C, \*s\)"):
        net(torch.randn(1, 4, 3, 4, 4), torch.tensor([1]))
    with pytest.raises(ValueError, match="drop_prob"):
        tiny(text_drop_prob=1.5)
    with pytest.raises(ValueError, match="fold_frames"):
        tiny(3, fold_frames=False)


def test_context_reaches_every_block_through_the_timestep_embedding():
    """The flattened context is added to the timestep embedding (which every ResNet block reads)."""
    x = torch.randn(2, 5, 3, 4, 4)
    t = torch.tensor([3, 3])
    seen = {}
    for on in (False, True):
        net = tiny(context_to_timestep=on).eval()
        real = net.unet.forward

        def spy(*args, _on=on, _real=real, **kwargs):
            seen[_on] = kwargs.get("class_labels")
            return _real(*args, **kwargs)

        net.unet.forward = spy
        cond, ctx = net.encode_conditions(None, None, {"interval_years": [0.5, 5.0]}, batch_size=2)
        net.denoise(x, t, cond, ctx)
        if on:
            assert torch.equal(seen[True], ctx.flatten(1))
            # once trained (non-zero output layer) the timestep path alone separates the two intervals
            torch.nn.init.normal_(net.unet.class_embedding[-1].weight, std=0.5)
            emb = net.unet.class_embedding(ctx.flatten(1))
            assert emb.shape == (2, 8 * 4) and not torch.allclose(emb[0], emb[1])
    assert seen[False] is None
    args = dict(text_embed_dim=E, cross_attention_dim=16, covariates=DEFAULT_COVARIATES, channels=(8, 16),
                attention_levels=(False, True), num_head_channels=8, norm_num_groups=8, num_train_timesteps=50)
    fresh = LatentGeodesicDiffusion(2, 3, 5, (4, 4), (16, 16), context_to_timestep=True, **args).eval()
    base = LatentGeodesicDiffusion(2, 3, 5, (4, 4), (16, 16), context_to_timestep=False, **args).eval()
    base.load_state_dict({k: v for k, v in fresh.state_dict().items() if "class_embedding" not in k})
    for p in base.unet.out.parameters():  # MONAI zero-initialises the output: make the comparison informative
        torch.nn.init.normal_(p, std=0.05)
    fresh.unet.out.load_state_dict(base.unet.out.state_dict())
    # zero-initialised: a new model starts as the plain UNet
    cov = {"interval_years": [0.5, 5.0]}
    assert torch.allclose(fresh(x, t, None, None, cov), base(x, t, None, None, cov), atol=1e-6)
    with pytest.raises(ValueError, match="tokens"):
        fresh.denoise(x, t, fresh.null_template_condition(2), torch.zeros(2, 2, 16))


def test_covariates_drop_on_their_own():
    net = tiny(covariate_drop_prob=0.5).train()
    n = 4000
    g = torch.Generator().manual_seed(0)
    cov = {"age": torch.full((n,), 75.0), "interval_years": torch.full((n,), 2.0)}
    # never drop text/template here: only the covariate-only dropout acts
    tx = text(n)
    _, ctx = net.encode_conditions(None, tx, cov, drop_template=torch.zeros(n, dtype=torch.bool),
                                   drop_text=torch.zeros(n, dtype=torch.bool), generator=g)
    k = net.covariate_embedding.num_tokens
    null_cov = net.covariate_embedding.null_tokens(n)
    dropped = (ctx[:, -k:] - null_cov).abs().flatten(1).amax(1) < 1e-7
    assert 0.45 < dropped.float().mean() < 0.55
    # the text tokens are untouched in every row
    _, ref = net.eval().encode_conditions(None, tx, cov)
    assert torch.equal(ref[:, :-k], ctx[:, :-k])
    assert torch.equal(ref[~dropped, -k:], ctx[~dropped, -k:])
    with pytest.raises(ValueError, match="covariate_drop_prob"):
        tiny(covariate_drop_prob=1.5)


def test_latent_time_covariate_models_the_change_per_unit_time():
    net = tiny(latent_time_covariate="interval_years", latent_time_floor=0.5)
    assert net.config["latent_time_covariate"] == "interval_years"
    origin = torch.randn(5, 3, 4, 4) * 3.0  # the latent of no change, which the encoder does not map to zero
    rate = torch.randn(6, 5, 3, 4, 4) * 2.0 + 1.0
    tau = torch.tensor([0.5, 1.0, 2.0, 3.0, 4.0, 5.0])
    cov = torch.full((6, len(DEFAULT_COVARIATES)), float("nan"))
    cov[:, 0] = tau
    z = origin + rate * tau.view(-1, 1, 1, 1, 1)  # latents whose change grows in proportion to the interval
    net.fit_normalization(z, torch.rand(6, 1, 16, 16), covariates=cov, origin=origin)
    assert torch.equal(net.latent_origin, origin)
    # the statistics are those of the rate: the same network fit on the rates agrees
    ref = tiny()
    ref.fit_normalization(rate, torch.rand(6, 1, 16, 16))
    assert torch.allclose(net.latent_shift, ref.latent_shift, atol=1e-5)
    assert torch.allclose(net.latent_scale, ref.latent_scale, atol=1e-5)
    zn = net.normalize(z, cov)
    assert torch.allclose(zn, ref.normalize(rate), atol=1e-5)
    assert torch.allclose(net.denormalize(zn, cov), z, atol=1e-4)
    # an interval below the floor divides by the floor (interval 0 is not a division by zero)
    cov0 = cov.clone()
    cov0[:, 0] = 0.0
    assert torch.allclose(net.denormalize(zn, cov0), origin + ref.denormalize(zn) * 0.5, atol=1e-4)
    assert net.time_factor(cov0).tolist() == [0.5] * 6
    assert tiny().time_factor(cov) is None and "latent_origin" not in tiny().state_dict()
    # without a given origin it is the intercept at interval 0 of the latents' line in the interval
    common = origin + torch.randn(5, 3, 4, 4)[None] * tau.view(-1, 1, 1, 1, 1)
    fitted = tiny(latent_time_covariate="interval_years")
    fitted.fit_normalization(common, torch.rand(6, 1, 16, 16), covariates=cov)
    assert torch.allclose(fitted.latent_origin, origin, atol=1e-4)
    with pytest.raises(ValueError, match="at least two intervals"):
        fitted.fit_normalization(common, None, covariates=torch.where(torch.isnan(cov), cov, 2.0))
    with pytest.raises(ValueError, match="origin must be one latent geodesic"):
        fitted.fit_normalization(common, None, covariates=cov, origin=origin[0])


def test_latent_time_covariate_bad_input():
    with pytest.raises(ValueError, match="'weeks' is not one of the model's covariates"):
        tiny(latent_time_covariate="weeks")
    with pytest.raises(ValueError, match="'diagnosis' must be a continuous covariate"):
        tiny(latent_time_covariate="diagnosis")
    with pytest.raises(ValueError, match="latent_time_floor must be a positive"):
        tiny(latent_time_covariate="interval_years", latent_time_floor=0.0)
    net = tiny(latent_time_covariate="interval_years")
    z = torch.randn(2, 5, 3, 4, 4)
    with pytest.raises(ValueError, match="needs the covariates as a \\(B, 4\\) tensor, got NoneType"):
        net.normalize(z)
    cov = torch.tensor([[2.0, 70.0, 0.0, 0.0], [float("nan"), 70.0, 0.0, 0.0]])
    with pytest.raises(ValueError, match="rows \\[1\\] do not give: say the interval"):
        net.denormalize(z, cov)
    with pytest.raises(ValueError, match="'interval_years'"):
        net.fit_normalization(z, torch.rand(2, 1, 16, 16))
