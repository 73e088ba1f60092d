"""IGGSampler (Alg. 2): outputs, frame 0, DetJac / folding, streamed confidence band, bad input, writers."""

import nibabel as nib
import pytest
import torch
from monai.data import MetaTensor
from PIL import Image

from monai_igg.engines.sampler import IGGSampler, RunningMoments
from monai_igg.engines.writers import save_confidence_png, save_gif, save_montage_png, save_samples_nifti
from monai_igg.geodesic import FluidMetric, jacobian_determinant
from monai_igg.metrics import BandCalibration
from monai_igg.networks.autoencoder import NeurEPDiffAutoencoder
from monai_igg.networks.covariates import DEFAULT_COVARIATES
from monai_igg.networks.diffusion import LatentGeodesicDiffusion
from monai_igg.networks.schedulers import build_scheduler
from monai_igg.networks.text import PrecomputedTextEncoder

S = (16, 16)


@pytest.fixture(scope="module")
def parts(tmp_path_factory):
    torch.manual_seed(0)
    ae = NeurEPDiffAutoencoder(2, 1, latent_channels=2, downsample=4, num_steps=3, metric=FluidMetric(2.0, 1.0, 3),
                               fno_modes=2, fno_width=4, fno_layers=1, channels=(8, 8))
    net = LatentGeodesicDiffusion(2, 2, 4, (4, 4), S, text_embed_dim=4, cross_attention_dim=8,
                                  covariates=DEFAULT_COVARIATES[:2], channels=(8, 8),
                                  attention_levels=(False, True), num_head_channels=8, norm_num_groups=8,
                                  num_train_timesteps=20)
    for p in net.unet.parameters():
        if p.ndim > 1 and bool((p == 0).all()):
            torch.nn.init.normal_(p, std=0.05)
    # latent scale so that decoded velocities move voxels visibly; a fitted range for the z_0 clipping
    net.latent_scale.fill_(30.0)
    net.latent_bound.fill_(2.0)
    path = tmp_path_factory.mktemp("emb") / "emb.pt"
    torch.save({"grows": torch.randn(4), "shrinks": torch.randn(2, 4)}, path)
    return ae.eval(), net.eval(), PrecomputedTextEncoder(path)


def blob(n=1):
    x = torch.linspace(-1, 1, S[0])
    r2 = x[:, None] ** 2 + x[None] ** 2
    img = torch.exp(-r2 / 0.2)[None, None]
    return img.repeat(n, 1, 1, 1) * torch.linspace(0.8, 1.0, n).view(n, 1, 1, 1)


def test_sample_outputs(parts):
    ae, net, te = parts
    sampler = IGGSampler(ae, net, te, progress=False)
    tmpl = blob(2)
    g = torch.Generator().manual_seed(1)
    res = sampler.sample(tmpl, ["grows", "shrinks"], covariates={"age": [70, 90]}, num_samples=3,
                         image_scale=1.5, text_scale=2.0, num_inference_steps=3, generator=g, batch_size=4)
    assert len(res) == 6 and res.images.shape == (6, 4, 1, *S)
    assert res.velocities.shape == res.phi.shape == res.phi_inv.shape == (6, 4, 2, *S)
    assert res.detjac.shape == (6, 4, 1, *S) and res.folding_fraction.shape == (6,)
    assert res.template_index.tolist() == [0, 0, 0, 1, 1, 1]
    # phi_0 = id: frame 0 is exactly the template
    assert torch.equal(res.images[:, 0], tmpl[res.template_index])
    assert res.phi[:, 0].abs().max() == 0
    # DetJac is that of the returned flow; folding fraction counts J <= 0
    assert torch.allclose(res.detjac[:, -1], jacobian_determinant(res.phi[:, -1]), atol=1e-6)
    assert torch.equal(res.folding_fraction, (res.detjac <= 0).flatten(1).float().mean(1))
    assert res.velocities.abs().max() > 0.05 and (res.images[:, -1] - res.images[:, 0]).abs().max() > 1e-3
    # same generator -> same samples; the samples of one pair differ from each other
    g2 = torch.Generator().manual_seed(1)
    again = sampler.sample(tmpl, ["grows", "shrinks"], covariates={"age": [70, 90]}, num_samples=3,
                           image_scale=1.5, text_scale=2.0, num_inference_steps=3, generator=g2, batch_size=4)
    assert torch.equal(again.images, res.images)
    assert not torch.allclose(res.latents[0], res.latents[1])
    # the predicted z_0 is clipped to 1.25 x the fitted latent range; DDIM's last step returns it
    assert sampler.scheduler.clip_sample and sampler.clip_bound == pytest.approx(2.5)
    assert net.normalize(res.latents).abs().max() <= 2.5 + 1e-4


def test_empty_text_is_null_and_bad_input(parts):
    ae, net, te = parts
    sampler = IGGSampler(ae, net, te, progress=False)
    kw = dict(num_samples=2, num_inference_steps=2)
    a = sampler.sample(blob(), "", generator=torch.Generator().manual_seed(3), **kw)
    b = sampler.sample(blob(), None, generator=torch.Generator().manual_seed(3), **kw)
    c = sampler.sample(blob(), "grows", generator=torch.Generator().manual_seed(3), **kw)
    assert torch.equal(a.latents, b.latents) and not torch.allclose(a.latents, c.latents)
    with pytest.raises(ValueError, match="trained for"):
        sampler.sample(torch.rand(1, 1, 32, 32), "grows", **kw)
    with pytest.raises(ValueError, match="2 template"):
        sampler.sample(blob(2), ["grows", "shrinks", "grows"], **kw)
    with pytest.raises(ValueError, match="image_scale"):
        sampler.sample(blob(), "grows", image_scale=-1.0, **kw)
    with pytest.raises(ValueError, match="text_scale"):
        sampler.confidence(blob(), "grows", text_scale=-0.5, num_samples=2)
    with pytest.raises(ValueError, match="num_samples"):
        sampler.sample(blob(), "grows", num_samples=0)
    with pytest.raises(ValueError, match="text_encoder"):
        IGGSampler(ae, net, None, progress=False).sample(blob(), "grows", **kw)
    with pytest.raises(ValueError, match="DDIMScheduler"):
        ddpm = build_scheduler("ddpm", 20, prediction_type=net.prediction_type)
        IGGSampler(ae, net, te, scheduler=ddpm, progress=False).sample(blob(), "grows", **kw)
    with pytest.raises(ValueError, match="num_train_timesteps"):
        IGGSampler(ae, net, te, scheduler=build_scheduler("ddim", 30))


def test_running_moments_match_direct_statistics():
    x = torch.randn(37, 3, 4) * 5 + 2
    rm = RunningMoments()
    for chunk in x.split(8):
        rm.update(chunk)
    assert rm.count == 37
    assert torch.allclose(rm.mean, x.double().mean(0)) and torch.allclose(rm.variance(), x.double().var(0))


def test_confidence_band_equals_statistics_of_the_samples(parts):
    ae, net, te = parts
    sampler = IGGSampler(ae, net, te, progress=False)
    kw = dict(image_scale=1.0, text_scale=3.0, num_inference_steps=2)
    band = sampler.confidence(blob(), "grows", num_samples=5, batch_size=3,
                              generator=torch.Generator().manual_seed(7), **kw)
    res = sampler.sample(blob(), "grows", num_samples=5, batch_size=3, generator=torch.Generator().manual_seed(7),
                         **kw)
    assert band.mean.shape == band.std.shape == (4, 1, *S) and band.num_samples == 5
    assert torch.allclose(band.mean, res.images.mean(0), atol=1e-6)
    assert torch.allclose(band.std, res.images.std(0), atol=1e-6)
    assert torch.allclose(band.lower, band.mean - 2 * band.std) and torch.allclose(band.upper, band.mean + 2 * band.std)
    assert torch.allclose(band.detjac_mean, res.detjac.mean(0), atol=1e-6)
    assert band.std[0].abs().max() == 0 and band.std[-1].max() > 0  # frame 0 is always the template
    assert band.half_width == 2.0 and not band.calibrated
    with pytest.raises(ValueError, match="one template"):
        sampler.confidence(blob(2), "grows", num_samples=2)
    # with a validation calibration the band is mean -/+ its half-width at K = 5, the statistics unchanged
    cal = BandCalibration(ks=(1.0, 2.0, 3.0), multipliers=(2.5, 6.0, 15.0), num_samples=5, floor=0.01)
    calibrated = IGGSampler(ae, net, te, progress=False, calibration=cal).confidence(
        blob(), "grows", num_samples=5, batch_size=3, generator=torch.Generator().manual_seed(7), **kw)
    assert calibrated.calibrated and calibrated.half_width == pytest.approx(6.0) and calibrated.band_floor == 0.01
    width = 6.0 * torch.sqrt(band.std**2 + 0.01**2)
    assert torch.allclose(calibrated.std, band.std) and torch.allclose(calibrated.upper, band.mean + width)
    with pytest.raises(TypeError, match="BandCalibration"):
        IGGSampler(ae, net, te, calibration={"ks": [1, 2]})


def test_writers(parts, tmp_path):
    ae, net, te = parts
    sampler = IGGSampler(ae, net, te, progress=False)
    affine = torch.tensor([[1.5, 0, 0, -10.0], [0, 2.0, 0, 4.0], [0, 0, 3.0, 1.0], [0, 0, 0, 1.0]])
    tmpl = MetaTensor(blob()[0], affine=affine)
    res = sampler.sample(tmpl, "grows", num_samples=2, num_inference_steps=2)
    paths = save_samples_nifti(res, tmp_path / "nii", template=tmpl)
    assert len(paths) == 4 and all(p.is_file() for p in paths)
    img = nib.load(str(paths[0]))
    assert img.shape == (*S, 1, 4)  # frames on the NIfTI time axis
    assert torch.allclose(torch.as_tensor(img.affine, dtype=torch.float32), affine)
    assert torch.allclose(torch.as_tensor(img.get_fdata()[..., 0, 2], dtype=torch.float32), res.images[0, 2, 0],
                          atol=1e-5)
    png = save_montage_png(res.images[0], tmp_path / "m.png", detjac=res.detjac[0], zoom=2)
    with Image.open(png) as im:
        assert im.size[0] > 4 * 2 * S[1] and im.size[1] > 2 * 2 * S[0]  # 4 columns, frames + DetJac rows
    gif = save_gif(res.images[0], tmp_path / "seq.gif")
    with Image.open(gif) as im:
        assert im.n_frames == 4
    band = sampler.confidence(tmpl, "grows", num_samples=3, batch_size=3, num_inference_steps=2)
    conf = save_confidence_png(band, tmp_path / "conf.png", zoom=1)
    with Image.open(conf) as im:
        assert im.size[1] > 4 * S[0]  # LB, mean, UB and CI rows


def test_3d_sampling_and_slice_montage(tmp_path):
    shape = (16, 16, 16)
    ae = NeurEPDiffAutoencoder(3, 1, latent_channels=2, downsample=4, num_steps=2, metric=FluidMetric(2.0, 1.0, 3),
                               fno_modes=2, fno_width=4, fno_layers=1, channels=(4, 4)).eval()
    net = LatentGeodesicDiffusion(3, 2, 3, (4, 4, 4), shape, text_embed_dim=4, cross_attention_dim=8,
                                  channels=(8, 8), attention_levels=(False, True), num_head_channels=8,
                                  norm_num_groups=8, num_train_timesteps=20).eval()
    tmpl = torch.rand(1, *shape)
    sampler = IGGSampler(ae, net, None, progress=False, clip_latents=None)
    res = sampler.sample(tmpl, None, num_samples=2, num_inference_steps=2)
    assert res.images.shape == (2, 3, 1, *shape) and res.detjac.shape == (2, 3, 1, *shape)
    assert res.velocities.shape == (2, 3, 3, *shape)
    assert torch.equal(res.images[:, 0], tmpl.expand(2, *tmpl.shape))
    png = save_montage_png(res.images[0], tmp_path / "m3.png", detjac=res.detjac[0], zoom=1, slice_axis=0)
    with Image.open(png) as im:
        assert im.size[0] >= 3 * shape[1]


PARAPHRASES = [
    "75-year-old male, Alzheimer's disease; follow-up after 4 years",
    "male, 75, AD, 4 years later",
    "A 75 yo man with Alzheimer's, in 48 months",
    "Alzheimer's disease, M, age 75, after 4.0 yrs",
    "75-year-old man with AD; +4 years",
]


@pytest.fixture(scope="module")
def covariate_model(tmp_path_factory):
    """A tiny model whose text tokens carry nothing (text projection zeroed): only covariates condition it."""
    torch.manual_seed(0)
    ae = NeurEPDiffAutoencoder(2, 1, latent_channels=2, downsample=4, num_steps=3, metric=FluidMetric(2.0, 1.0, 3),
                               fno_modes=2, fno_width=4, fno_layers=1, channels=(8, 8))
    net = LatentGeodesicDiffusion(2, 2, 4, (4, 4), S, text_embed_dim=4, cross_attention_dim=8,
                                  covariates=DEFAULT_COVARIATES, channels=(8, 8),
                                  attention_levels=(False, True), num_head_channels=8, norm_num_groups=8,
                                  num_train_timesteps=20)
    for p in net.parameters():
        if p.ndim > 1 and bool((p == 0).all()):
            torch.nn.init.normal_(p, std=0.05)
    with torch.no_grad():
        net.text_proj.weight.zero_()
        net.latent_scale.fill_(30.0)
        net.latent_bound.fill_(2.0)
        net.fit_covariate_range(torch.tensor([[0.5, 60.0, 0.0, 0.0], [4.5, 85.0, 1.0, 2.0]]))
    path = tmp_path_factory.mktemp("emb") / "para.pt"
    canonical = ["75-year-old male, Alzheimer's disease; follow-up after 4.0 years",
                 "75-year-old male, Alzheimer's disease; follow-up after 1.0 years",
                 "70-year-old female, cognitively normal; follow-up after 6.0 years",
                 "70-year-old female, cognitively normal; follow-up after 2.0 years"]
    torch.save({t: torch.randn(4) for t in PARAPHRASES + ["a scan"] + canonical}, path)
    return ae.eval(), net.eval(), PrecomputedTextEncoder(path)


def _sample(sampler, text, covariates=None, seed=3):
    g = torch.Generator().manual_seed(seed)
    return sampler.sample(blob(1), [text], covariates, num_samples=1, num_inference_steps=3, generator=g).latents


def test_paraphrases_give_the_same_covariates_and_samples(covariate_model):
    ae, net, te = covariate_model
    sampler = IGGSampler(ae, net, te, progress=False)
    explicit = _sample(sampler, "a scan", {"age": 75, "sex": "M", "diagnosis": "AD", "interval_years": 4.0})
    for text in PARAPHRASES:
        assert torch.allclose(_sample(sampler, text), explicit, atol=1e-5), text
    # explicit covariates win over what the text says
    other = _sample(sampler, PARAPHRASES[0], {"interval_years": 1.0})
    want = _sample(sampler, "a scan", {"age": 75, "sex": "M", "diagnosis": "AD", "interval_years": 1.0})
    assert torch.allclose(other, want, atol=1e-5) and not torch.allclose(other, explicit, atol=1e-2)
    # without the parser the same instruction leaves the covariates missing: another sample
    bare = IGGSampler(ae, net, te, progress=False, parse_instructions=False)
    assert not torch.allclose(_sample(bare, PARAPHRASES[0]), explicit, atol=1e-2)


def test_requests_outside_the_training_range_warn(covariate_model):
    ae, net, te = covariate_model
    assert net.training_ranges() == {"interval_years": (0.5, 4.5), "age": (60.0, 85.0)}
    sampler = IGGSampler(ae, net, te, progress=False)
    with pytest.warns(UserWarning, match=r"'interval_years' = \[6.0\].*\[0.5, 4.5\]"):
        _sample(sampler, "a scan", {"interval_years": 6.0, "age": 70, "sex": "F", "diagnosis": "CN"})
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        _sample(sampler, "a scan", {"interval_years": 2.0, "age": 70, "sex": "F", "diagnosis": "CN"})
    # the range travels with the weights
    clone = LatentGeodesicDiffusion.from_config(net.config)
    clone.load_state_dict(net.state_dict())
    assert clone.training_ranges() == net.training_ranges()


def test_paraphrases_are_encoded_in_the_training_wording(covariate_model):
    """With a text pathway that matters, paraphrases still give one sample: the text is rebuilt canonically."""
    ae, net, te = covariate_model
    saved = net.text_proj.weight.detach().clone()
    try:
        with torch.no_grad():
            torch.nn.init.normal_(net.text_proj.weight, std=1.0)
        on = IGGSampler(ae, net, te, progress=False)
        off = IGGSampler(ae, net, te, progress=False, canonical_instructions=False)
        ref = _sample(on, PARAPHRASES[0])
        assert all(torch.allclose(_sample(on, t), ref, atol=1e-5) for t in PARAPHRASES[1:])
        assert not torch.allclose(_sample(off, PARAPHRASES[1]), _sample(off, PARAPHRASES[2]), atol=1e-4)
    finally:
        with torch.no_grad():
            net.text_proj.weight.copy_(saved)


def test_latent_time_covariate_scales_the_sample_by_the_interval(parts):
    """The same network, noise and request: a model that learned the change per year returns the latent of no
    change plus the per-year change times the requested interval; a request without an interval is refused
    before any sampling."""
    ae, net, te = parts
    timed = LatentGeodesicDiffusion.from_config({**net.config, "latent_time_covariate": "interval_years"})
    timed.load_state_dict({**net.state_dict(), "latent_origin": torch.randn(timed.latent_origin.shape)})
    timed.eval()
    tmpl = blob(2)
    kw = dict(num_samples=2, num_inference_steps=3, batch_size=4)
    cov = {"interval_years": [3.0, 0.1], "age": [70, 80]}
    plain = IGGSampler(ae, net, te, progress=False).sample(tmpl, ["grows", "shrinks"], cov,
                                                           generator=torch.Generator().manual_seed(3), **kw)
    per_time = IGGSampler(ae, timed, te, progress=False).sample(tmpl, ["grows", "shrinks"], cov,
                                                                generator=torch.Generator().manual_seed(3), **kw)
    factor = torch.tensor([3.0, 3.0, 0.25, 0.25]).view(-1, 1, 1, 1, 1)  # 0.1 years is floored at 0.25
    assert torch.allclose(per_time.latents, timed.latent_origin + plain.latents * factor, atol=1e-5)
    band = IGGSampler(ae, timed, te, progress=False).confidence(
        tmpl[0], "grows", {"interval_years": 3.0, "age": 70}, num_samples=2, batch_size=2, num_inference_steps=3)
    assert band.mean.shape == (4, 1, *S)
    with pytest.raises(ValueError, match="per unit of 'interval_years'"):
        IGGSampler(ae, timed, te, progress=False, parse_instructions=False).sample(tmpl[0], "grows", {"age": 70},
                                                                                  **kw)
