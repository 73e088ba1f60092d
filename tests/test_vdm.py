"""The image-space video diffusion baseline: shapes in 2D / 3D, that its conditions reach the prediction, training
with IGG's stage-2 trainer, dual guidance, the training sequences, checkpoints and bad input."""

import pytest
import torch

from monai_igg.baselines import (
    ImageSpaceCodec,
    VDMSampler,
    VideoDiffusionBaseline,
    frame_dataset,
    geodesic_frames,
    load_vdm,
)
from monai_igg.engines.bundle import export_diffusion
from monai_igg.engines.latents import LatentDataset
from monai_igg.engines.stage2 import build_stage2_trainer
from monai_igg.geodesic import FluidMetric, integrate, shoot, warp
from monai_igg.networks.diffusion import LatentGeodesicDiffusion
from monai_igg.networks.guidance import guided_noise
from monai_igg.networks.text import DEFAULT_COVARIATES, TextEmbedding

METRIC = FluidMetric(alpha=2.0, gamma=1.0, power=3)


def vdm(spatial_dims=2, size=16, frames=3, channels=1, patch=1, **kw):
    return VideoDiffusionBaseline(spatial_dims, frames, (size,) * spatial_dims, channels, patch_size=patch,
                                  text_embed_dim=6, cross_attention_dim=16, covariates=DEFAULT_COVARIATES,
                                  channels=(8, 16), attention_levels=(False, True), num_head_channels=8,
                                  norm_num_groups=8, num_train_timesteps=50, **kw)


def wake(net):
    """MONAI zero-initialises the UNet's output convolution and the attention projections (a fresh model predicts
    0 whatever its input); give every all-zero weight random values so that the conditions can show."""
    g = torch.Generator().manual_seed(1)
    with torch.no_grad():
        for p in net.parameters():
            if p.abs().sum() == 0:
                p.copy_(torch.randn(p.shape, generator=g) * 0.1)
    return net.eval()


def text(batch, seed=0):
    g = torch.Generator().manual_seed(seed)
    return TextEmbedding(torch.randn(batch, 2, 6, generator=g), torch.ones(batch, 2, dtype=torch.bool),
                         torch.randn(batch, 6, generator=g))


@pytest.mark.parametrize("spatial_dims,size,patch", [(2, 16, 1), (2, 16, 4), (3, 8, 1), (3, 8, 2)])
def test_shapes_2d_3d(spatial_dims, size, patch):
    net = vdm(spatial_dims, size, patch=patch, channels=1)
    lat = (size // patch,) * spatial_dims
    assert net.latent_channels == patch**spatial_dims and net.latent_shape == lat
    assert net.fold_frames == (spatial_dims == 3)  # 2D: a 3D UNet over (frames, H, W); 3D: frames in channels
    assert net.template_channels == net.latent_channels  # the template image itself, concatenated
    x = torch.randn(2, 3, net.latent_channels, *lat)
    out = net(x, torch.tensor([1, 7]), template=torch.rand(2, 1, *(size,) * spatial_dims), text=text(2))
    assert out.shape == x.shape


def test_template_text_and_covariates_reach_the_prediction():
    torch.manual_seed(0)
    net = wake(vdm(patch=2))
    x = torch.randn(2, 3, 4, 8, 8)
    t = torch.tensor([10, 30])
    tmpl = torch.rand(2, 1, 16, 16)
    cov = [{"interval_years": 1.0, "diagnosis": "CN"}, {"interval_years": 4.0, "diagnosis": "AD"}]
    base = net(x, t, template=tmpl, text=text(2), covariates=cov)
    assert not torch.allclose(base, net(x, t, template=tmpl.flip(-1), text=text(2), covariates=cov))
    assert not torch.allclose(base, net(x, t, template=tmpl, text=text(2, seed=5), covariates=cov))
    assert not torch.allclose(base, net(x, t, template=tmpl, text=text(2), covariates=cov[::-1]))
    # the same call is deterministic in eval mode (no conditioning dropout)
    torch.testing.assert_close(base, net(x, t, template=tmpl, text=text(2), covariates=cov))


def test_guidance_scales_zero_is_the_unconditional_prediction():
    net = wake(vdm())
    x = torch.randn(2, 3, 1, 16, 16)
    t = torch.tensor([5, 40])
    cond, ctx = net.encode_conditions(torch.rand(2, 1, 16, 16), text(2), None)
    uncond = net.denoise(x, t, net.null_template_condition(2), net.null_context(2))
    torch.testing.assert_close(guided_noise(net, x, t, cond, ctx, 0.0, 0.0), uncond)
    torch.testing.assert_close(guided_noise(net, x, t, cond, ctx, 1.0, 1.0), net.denoise(x, t, cond, ctx))
    assert not torch.allclose(uncond, net.denoise(x, t, cond, ctx))


@pytest.mark.parametrize("spatial_dims,patch", [(2, 4), (3, 2)])
def test_codec_is_lossless(spatial_dims, patch):
    codec = ImageSpaceCodec(3, 2, patch_size=patch)
    frames = torch.rand(2, 3, 3, *(8,) * spatial_dims)
    z = codec.encode(frames[:, 0], frames)
    assert z.shape == (2, 3, *codec.latent_shape((8,) * spatial_dims))
    assert torch.equal(codec.decode(z), frames)
    with pytest.raises(ValueError, match="frames must be"):
        codec.encode(frames[:, 0], frames[:, :2])


def test_geodesic_frames_follow_the_warp_of_the_template():
    g = torch.Generator().manual_seed(0)
    src = torch.rand(2, 1, 16, 16, generator=g)
    v0 = METRIC.random_velocity(2, (16, 16), max_displacement=1.5, generator=g)
    frames = geodesic_frames(src, v0, METRIC, num_steps=4)
    assert frames.shape == (2, 5, 1, 16, 16)
    assert torch.equal(frames[:, 0], src)
    _, phi_inv = integrate(shoot(v0, METRIC, num_steps=4))
    torch.testing.assert_close(frames[:, -1], warp(src, phi_inv[:, -1]))
    # a zero velocity leaves every frame equal to the template
    torch.testing.assert_close(geodesic_frames(src, torch.zeros_like(v0), METRIC, 4), src[:, None].expand(-1, 5, -1,
                                                                                                          -1, -1))
    with pytest.raises(ValueError, match="source"):
        geodesic_frames(src, v0[:1], METRIC, 4)


def items(n=4, size=16, seed=0, with_v0=True):
    g = torch.Generator().manual_seed(seed)
    x = torch.linspace(-1, 1, size)
    blob = torch.exp(-(x[:, None] ** 2 + x[None] ** 2) / 0.2)[None] * 0.9
    v0 = METRIC.random_velocity(n, (size, size), max_displacement=1.5, generator=g)
    tgt = geodesic_frames(blob[None].expand(n, -1, -1, -1), v0, METRIC, 4)[:, -1]
    out = []
    for i in range(n):
        it = {"source": blob.clone(), "target": tgt[i], "text": "", "interval_years": 1.0 + i,
              "diagnosis": "AD" if i % 2 else "CN", "age": 70.0}
        if with_v0:
            it["v0"] = v0[i]
        out.append(it)
    return out


def test_frame_dataset_uses_v0_or_registers(tmp_path):
    data = items(3)
    ds = frame_dataset(data, METRIC, 4, covariates=DEFAULT_COVARIATES, patch_size=2, cache_file=tmp_path / "f.pt")
    assert isinstance(ds, LatentDataset) and ds.latents.shape == (3, 5, 4, 8, 8)
    assert ds.targets.shape == (3, 5, 1, 16, 16) and ds.covariates.shape[0] == 3
    torch.testing.assert_close(ds.targets[:, -1], torch.stack([d["target"] for d in data]))
    assert (tmp_path / "f.pt").is_file()
    torch.testing.assert_close(frame_dataset(data, METRIC, 4, covariates=DEFAULT_COVARIATES, patch_size=2,
                                             cache_file=tmp_path / "f.pt").latents, ds.latents)
    # without v0 the pair is registered (LDDMM): the last frame moves towards the target
    reg = frame_dataset(items(1, with_v0=False), METRIC, 4, register_kwargs={"max_iter": 30, "sigma": 0.05})
    src, tgt = data[0]["source"], items(1)[0]["target"]
    assert (reg.targets[0, -1] - tgt).abs().mean() < (src - tgt).abs().mean()


def _fixed_loss(net, ds, scheduler):
    g = torch.Generator().manual_seed(3)
    z = net.normalize(ds.latents)
    noise = torch.randn(z.shape, generator=g)
    t = torch.randint(0, net.num_train_timesteps, (z.shape[0],), generator=g)
    net.eval()
    with torch.no_grad():
        pred = net(scheduler.add_noise(z, noise, t), t, template=ds.templates, covariates=ds.covariates)
        loss = float(((pred - scheduler.get_velocity(z, noise, t)) ** 2).mean())
    net.train()
    return loss


def test_one_epoch_of_the_stage2_trainer_lowers_the_loss(tmp_path):
    torch.manual_seed(0)
    base = frame_dataset(items(4), METRIC, 4, covariates=DEFAULT_COVARIATES, patch_size=4)
    rep = list(range(4)) * 8  # one epoch of 16 optimiser steps on the four sequences
    ds = base.subset(rep)
    net = vdm(patch=4, frames=5)
    trainer = build_stage2_trainer(net, ds, max_epochs=1, batch_size=2, lr=3e-3, progress=False,
                                   checkpoint_dir=tmp_path / "ckpt", train_handlers=[])
    before = _fixed_loss(net, base, trainer.noise_scheduler)
    trainer.run()
    assert bool(net.normalization_fitted)
    after = _fixed_loss(net, base, trainer.noise_scheduler)
    assert after < 0.8 * before, (before, after)
    # the exported EMA weights load back as a VDM with the same predictions
    path = export_diffusion(trainer, tmp_path / "vdm.pt")
    back = load_vdm(path)
    assert isinstance(back, VideoDiffusionBaseline) and back.patch_size == 4
    x = torch.randn(1, 5, 16, 4, 4)
    kw = {"template": base.templates[:1], "covariates": base.covariates[:1]}
    torch.testing.assert_close(back(x, torch.tensor([3]), **kw), trainer.ema.module(x, torch.tensor([3]), **kw))
    # sampling: (M, K, T+1, C, *S), frame 0 the template
    frames = back.sample(base.templates[:2], None, base.covariates[:2], num_samples=3, num_inference_steps=4,
                         generator=torch.Generator().manual_seed(0))
    assert frames.shape == (2, 3, 5, 1, 16, 16) and torch.isfinite(frames).all()
    assert torch.equal(frames[:, :, 0], base.templates[:2, None].expand(-1, 3, -1, -1, -1))


def test_bad_input_errors():
    with pytest.raises(ValueError, match="patch_size"):
        vdm(size=18, patch=4)
    with pytest.raises(ValueError, match="patch_size"):
        vdm(patch=0)
    net = vdm()
    with pytest.raises(ValueError, match="template"):
        net(torch.randn(1, 3, 1, 16, 16), torch.tensor([1]), template=torch.rand(1, 1, 8, 8))
    with pytest.raises(ValueError, match=r"\(B, T\+1, C"):
        net(torch.randn(1, 4, 1, 16, 16), torch.tensor([1]))
    other = LatentGeodesicDiffusion(2, 4, 3, (4, 4), (16, 16), text_embed_dim=6, cross_attention_dim=16,
                                    channels=(8, 16), attention_levels=(False, True), num_head_channels=8,
                                    norm_num_groups=8, num_train_timesteps=50)
    with pytest.raises(ValueError, match="VideoDiffusionBaseline"):
        VDMSampler(other)
    with pytest.raises(ValueError, match="num_samples"):
        net.sample(torch.rand(1, 16, 16), num_samples=0)


def test_residual_codec_and_model_generate_around_the_template(tmp_path):
    codec = ImageSpaceCodec(1, 4, patch_size=4, residual=True)
    data = items(4)
    base = frame_dataset(data, METRIC, 4, covariates=DEFAULT_COVARIATES, patch_size=4, residual=True)
    plain = frame_dataset(data, METRIC, 4, covariates=DEFAULT_COVARIATES, patch_size=4)
    torch.testing.assert_close(base.targets, plain.targets)  # the same sequences ...
    # ... stored as their change from the template: frame 0 is exactly zero, and decode + template gives them back
    assert base.latents[:, 0].abs().max() == 0
    torch.testing.assert_close(codec.decode(base.latents) + base.templates[:, None], base.targets)
    net = vdm(patch=4, frames=5, residual=True)
    assert net.config["residual"] is True and "residual" not in vdm(patch=4, frames=5).config
    with pytest.raises(ValueError, match="templates"):
        net.fit_normalization(base.latents)
    trainer = build_stage2_trainer(net, base.subset(list(range(4)) * 4), max_epochs=1, batch_size=2, lr=3e-3,
                                   progress=False, train_handlers=[])
    trainer.run()
    # the template condition is normalised with the templates' own statistics
    assert float(net.template_shift) == pytest.approx(float(base.templates.mean()), rel=1e-5)
    back = load_vdm(export_diffusion(trainer, tmp_path / "vdmr.pt"))
    assert back.residual and float(back.template_shift) == pytest.approx(float(net.template_shift))
    frames = back.sample(base.templates[:2], None, base.covariates[:2], num_samples=2, num_inference_steps=4,
                         generator=torch.Generator().manual_seed(0))
    assert frames.shape == (2, 2, 5, 1, 16, 16)
    # samples are the template plus a generated change, whose size the training data bound (clip_latents)
    change = (frames - base.templates[:2, None, None]).abs().amax()
    assert float(change) <= 1.25 * float(base.latents.abs().max()) * 2 + 1e-6
    assert torch.equal(frames[:, :, 0], base.templates[:2, None].expand(-1, 2, -1, -1, -1))


def test_geodesic_frames_take_enough_steps_for_a_large_velocity():
    g = torch.Generator().manual_seed(4)
    src = torch.rand(1, 1, 32, 32, generator=g)
    v0 = METRIC.random_velocity(1, (32, 32), max_displacement=6.0, generator=g)
    # two steps of 3 voxels each are beyond the integrator; the frames use 2 r steps, r from the CFL rule of RK4
    # (1.5 voxels per step: 4 steps)
    frames = geodesic_frames(src, v0, METRIC, num_steps=2)
    _, phi_inv = integrate(shoot(v0, METRIC, num_steps=4))
    torch.testing.assert_close(frames[:, 1], warp(src, phi_inv[:, 2]))
    torch.testing.assert_close(frames[:, 2], warp(src, phi_inv[:, 4]))
    # Euler keeps half a voxel per step: 12
    frames = geodesic_frames(src, v0, METRIC, num_steps=2, method="euler")
    _, phi_inv = integrate(shoot(v0, METRIC, num_steps=12, method="euler"))
    torch.testing.assert_close(frames[:, 2], warp(src, phi_inv[:, 12]))
