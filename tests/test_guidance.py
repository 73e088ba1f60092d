"""Dual classifier-free guidance, the batched three-condition call, schedulers and EMA."""

import pytest
import torch
from monai.networks.schedulers import DDIMScheduler, DDPMScheduler

from monai_igg.engines.common import EMAModel
from monai_igg.networks.diffusion import LatentGeodesicDiffusion
from monai_igg.networks.guidance import dual_guidance, guided_noise
from monai_igg.networks.schedulers import StridedDDIMScheduler, build_scheduler, set_inference_timesteps
from monai_igg.networks.text import TextEmbedding


def tiny():
    net = LatentGeodesicDiffusion(2, 2, 3, (4, 4), (16, 16), text_embed_dim=5, cross_attention_dim=8,
                                  channels=(8, 8), attention_levels=(False, True), num_head_channels=8,
                                  norm_num_groups=8, num_train_timesteps=50)
    for p in net.unet.parameters():
        if p.ndim > 1 and bool((p == 0).all()):
            torch.nn.init.normal_(p, std=0.05)
    with torch.no_grad():  # distinct null embeddings so that the three conditions really differ
        net.null_template.normal_()
    return net.eval()


def test_dual_guidance_limits_and_formula():
    e_n, e_i, e_f = torch.randn(3, 2, 4, 5)
    assert torch.equal(dual_guidance(e_n, e_i, e_f, 1.0, 1.0), e_f)
    assert torch.equal(dual_guidance(e_n, e_i, e_f, 0.0, 0.0), e_n)
    assert torch.equal(dual_guidance(e_n, e_i, e_f, 1.0, 0.0), e_i)
    s_i, s_t = 2.5, 7.0
    assert torch.allclose(dual_guidance(e_n, e_i, e_f, s_i, s_t),
                          e_n + s_i * (e_i - e_n) + s_t * (e_f - e_i))
    for bad in ((-0.1, 1.0), (1.0, -2.0), (float("nan"), 1.0)):
        with pytest.raises(ValueError, match="scale"):
            dual_guidance(e_n, e_i, e_f, *bad)
    with pytest.raises(ValueError, match="share a shape"):
        dual_guidance(e_n, e_i[:1], e_f, 1.0, 1.0)


@pytest.mark.parametrize("scales", [(2.5, 4.0), (1.0, 1.0), (0.0, 0.0), (1.0, 0.0)])
def test_batched_three_conditions_equal_separate_calls(scales):
    net = tiny()
    b = 2
    x = torch.randn(b, 3, 2, 4, 4)
    t = torch.tensor([5, 30])
    tmpl = torch.rand(b, 1, 16, 16)
    txt = TextEmbedding(torch.randn(b, 2, 5), torch.ones(b, 2, dtype=torch.bool), torch.randn(b, 5))
    cond, ctx = net.encode_conditions(tmpl, txt)
    calls = []
    real = net.denoise

    def spy(xb, *args):
        calls.append(xb.shape[0])
        return real(xb, *args)

    net.denoise = spy
    with torch.no_grad():
        got = guided_noise(net, x, t, cond, ctx, *scales)
    net.denoise = real
    assert len(calls) == 1  # one batched UNet call
    with torch.no_grad():
        e_n = net.denoise(x, t, net.null_template_condition(b), net.null_context(b))
        e_i = net.denoise(x, t, cond, net.null_context(b))
        e_f = net.denoise(x, t, cond, ctx)
    assert not torch.allclose(e_n, e_i) and not torch.allclose(e_i, e_f)
    assert torch.allclose(got, dual_guidance(e_n, e_i, e_f, *scales), atol=1e-5)
    # only the conditions with non-zero weight are evaluated: (1,1) and (0,0), (1,0) need one each
    assert calls[0] == (3 * b if scales == (2.5, 4.0) else b)


def test_schedulers_and_timesteps():
    ddpm = build_scheduler("ddpm", 500)
    assert isinstance(ddpm, DDPMScheduler) and not ddpm.clip_sample and ddpm.num_train_timesteps == 500
    with pytest.raises(ValueError, match="DDIMScheduler"):
        set_inference_timesteps(ddpm, 50)
    assert len(set_inference_timesteps(ddpm, None)) == 500
    ddim = build_scheduler("ddim", 500, schedule="cosine")
    assert isinstance(ddim, DDIMScheduler)
    ts = set_inference_timesteps(ddim, 50)
    assert len(ts) == 50 and int(ts[0]) == 499
    # every step of DDIMScheduler.step goes to t - T // n: that must be the next timestep in the list
    stride = 500 // 50
    assert torch.equal(ts[:-1] - stride, ts[1:]) and int(ts[-1]) - stride == -1
    ts = set_inference_timesteps(build_scheduler("ddim", 20), 3)  # 3 does not divide 20
    assert ts.tolist() == [17, 11, 5]
    # the subclass's own set_timesteps gives the strides; MONAI's spacing does not, and a plain MONAI
    # DDIMScheduler given by a user gets the strided timesteps from set_inference_timesteps
    strided = build_scheduler("ddim", 20)
    assert isinstance(strided, StridedDDIMScheduler)
    strided.set_timesteps(3)
    plain = DDIMScheduler(num_train_timesteps=20)
    plain.set_timesteps(3)
    assert strided.timesteps.tolist() == [17, 11, 5] and plain.timesteps.tolist() != [17, 11, 5]
    assert set_inference_timesteps(plain, 3).tolist() == [17, 11, 5]
    with pytest.raises(ValueError, match="name"):
        build_scheduler("euler")
    with pytest.raises(ValueError, match="num_inference_steps"):
        set_inference_timesteps(ddim, 0)


def test_ema_average_buffers_and_state():
    net = tiny()
    ema = EMAModel(net, decay=0.9, warmup=False)
    before = {k: v.clone() for k, v in ema.module.state_dict().items()}
    with torch.no_grad():
        for p in net.parameters():
            p.add_(1.0)
        net.latent_scale.fill_(3.0)
    ema.update(net)
    p_name = "text_proj.weight"
    expected = 0.9 * before[p_name] + 0.1 * dict(net.named_parameters())[p_name]
    assert torch.allclose(dict(ema.module.named_parameters())[p_name], expected, atol=1e-6)
    assert torch.equal(ema.module.latent_scale, net.latent_scale)  # buffers copied, not averaged
    assert not any(p.requires_grad for p in ema.module.parameters())
    ema.train()
    assert not ema.module.training
    other = EMAModel(tiny(), decay=0.9)
    other.load_state_dict(ema.state_dict())
    assert other.num_updates == 1
    assert torch.equal(dict(other.module.named_parameters())[p_name], dict(ema.module.named_parameters())[p_name])
    # a checkpoint of the former ExponentialMovingAverage (num_updates / num_calls) loads with its count
    legacy = {k: v for k, v in ema.state_dict().items() if k != "n_averaged"}
    legacy.update(num_updates=torch.tensor(5), num_calls=torch.tensor(5))
    other.load_state_dict(legacy)
    assert other.num_updates == 5
    # warm-up: the n-th update (0-based) averages with decay min(d, (1 + n) / (10 + n)), the first one already
    warm = EMAModel(net, decay=0.999)
    assert warm.current_decay() == pytest.approx(0.1)
    start = dict(warm.module.named_parameters())[p_name].clone()
    with torch.no_grad():
        dict(net.named_parameters())[p_name].add_(2.0)
    warm.update(net)
    expected = 0.1 * start + 0.9 * dict(net.named_parameters())[p_name]
    assert torch.allclose(dict(warm.module.named_parameters())[p_name], expected, atol=1e-6)
    assert warm.current_decay() == pytest.approx(2 / 11)
    with pytest.raises(ValueError, match="decay"):
        EMAModel(net, decay=1.0)
