"""Stage 2 end to end on CPU: stage-1 training, latents computed once (and cached), stage-2 training with
MONAI handlers, validation by sampling, checkpoint / resume, and sampling from the result."""

import math

import pytest
import torch
from ignite.engine import Events
from torch.utils.data import DataLoader

from monai_igg.engines.latents import LatentRefinement, no_change_latent
from monai_igg.engines.sampler import IGGSampler
from monai_igg.engines.stage1 import build_stage1_trainer
from monai_igg.engines.stage2 import (
    LatentDataset,
    build_stage2_trainer,
    compute_latents,
    find_last_checkpoint,
    load_diffusion,
)
from monai_igg.geodesic import FluidMetric, integrate, shoot, warp
from monai_igg.networks.autoencoder import NeurEPDiffAutoencoder
from monai_igg.networks.diffusion import LatentGeodesicDiffusion
from monai_igg.networks.text import DEFAULT_COVARIATES, PrecomputedTextEncoder

S = (32, 32)
METRIC = FluidMetric(alpha=2.0, gamma=1.0, power=3)


def pairs(n=6, seed=0):
    """Blob templates and their follow-ups along true EPDiff geodesics (larger for 'AD')."""
    g = torch.Generator().manual_seed(seed)
    x = torch.linspace(-1, 1, S[0])
    r2 = x[:, None] ** 2 + x[None] ** 2
    width = 0.15 + 0.05 * torch.rand(n, 1, 1, 1, generator=g)
    src = torch.exp(-r2 / width) * 0.9
    amp = torch.tensor([1.0 + 1.5 * (i % 2) for i in range(n)]).view(n, 1, 1, 1)
    v0 = METRIC.random_velocity(n, S, max_displacement=1.0, generator=g) * amp
    _, phi_inv = integrate(shoot(v0, METRIC, num_steps=4))
    tgt = warp(src, phi_inv[:, -1])
    return [{"source": src[i], "target": tgt[i], "text": "atrophy" if i % 2 else "stable",
             "diagnosis": "AD" if i % 2 else "CN", "age": 70.0 + i, "interval_years": 1.0 + i} for i in range(n)]


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    torch.manual_seed(0)
    root = tmp_path_factory.mktemp("stage2")
    data = pairs()
    ae = NeurEPDiffAutoencoder(2, 1, latent_channels=4, downsample=4, num_steps=4, metric=METRIC, fno_modes=4,
                               fno_width=8, fno_layers=2, channels=(8, 16))
    loader = DataLoader(data, batch_size=6, shuffle=True)
    build_stage1_trainer(ae, loader, autoencoder_epochs=1, propagator_epochs=1, joint_epochs=1,
                         progress=False).run()
    torch.save({"stable": torch.randn(6), "atrophy": torch.randn(2, 6)}, root / "emb.pt")
    te = PrecomputedTextEncoder(root / "emb.pt")
    ds = compute_latents(ae, data, te, covariates=DEFAULT_COVARIATES, batch_size=3, progress=False,
                         cache_file=root / "latents.pt")
    net = LatentGeodesicDiffusion(2, 4, 5, (8, 8), S, text_embed_dim=6, cross_attention_dim=16,
                                  covariates=DEFAULT_COVARIATES, channels=(16, 16), attention_levels=(False, True),
                                  num_head_channels=8, norm_num_groups=8, num_train_timesteps=50)
    trainer = build_stage2_trainer(net, ds, autoencoder=ae, val_loader=ds.subset([0, 1]), max_epochs=2, batch_size=3,
                                   lr=1e-3, checkpoint_dir=root / "ckpt", checkpoint_interval=1, n_saved=2,
                                   tensorboard_dir=root / "ckpt" / "tb", val_interval=2, val_num_inference_steps=3,
                                   progress=False)
    trainer.run()
    return {"root": root, "data": data, "ae": ae, "te": te, "ds": ds, "trainer": trainer}


def test_latents_are_computed_once_and_cached(trained):
    ds, ae, root = trained["ds"], trained["ae"], trained["root"]
    assert isinstance(ds, LatentDataset) and len(ds) == 6
    assert ds.latents.shape == (6, 5, 4, 8, 8)
    with torch.no_grad():
        ref = ae.propagate(ae.encode(torch.stack([d["source"] for d in trained["data"]]),
                                     torch.stack([d["target"] for d in trained["data"]])))
    assert torch.allclose(ds.latents, ref, atol=1e-5)
    assert ds.covariates.shape == (6, 4) and ds.covariates[1, 3] == 2.0  # diagnosis "AD" index
    assert ds.text.mask.sum(1).tolist() == [1, 2] * 3
    calls = []
    real = ae.encode
    ae.encode = lambda *a: calls.append(1) or real(*a)
    try:
        again = compute_latents(ae, trained["data"], trained["te"], covariates=DEFAULT_COVARIATES,
                                cache_file=root / "latents.pt", progress=False)
        assert calls == [] and torch.equal(again.latents, ds.latents)
        with torch.no_grad():  # other weights -> the cache is stale and recomputed
            next(ae.parameters()).add_(1e-3)
        compute_latents(ae, trained["data"], trained["te"], covariates=DEFAULT_COVARIATES,
                        cache_file=root / "tmp_latents.pt", progress=False)
        assert len(calls) > 0
    finally:
        ae.encode = real
        with torch.no_grad():
            next(ae.parameters()).sub_(1e-3)
    with pytest.raises(ValueError, match="target"):
        compute_latents(ae, [{"source": torch.rand(1, *S)}], progress=False)


def test_training_validation_and_checkpoints(trained):
    trainer, root = trained["trainer"], trained["root"]
    assert trainer.state.epoch == 2 and trainer.state.iteration == 4
    assert math.isfinite(float(trainer.state.output[0]["loss"]))  # decollated: the loss of every item
    metrics = trainer.evaluator.state.metrics
    assert set(metrics) == {"val_ssim", "val_folding"} and -1.0 <= metrics["val_ssim"] <= 1.0
    assert metrics["val_folding"] == 0.0
    assert int(trainer.ema.num_updates) == 4
    assert find_last_checkpoint(root / "ckpt").name == "checkpoint_epoch=2.pt"
    assert any((root / "ckpt" / "tb").iterdir())
    # the checkpoint rebuilds the EMA network used for sampling
    net = load_diffusion(root / "ckpt" / "checkpoint_final.pt")
    for (k, a), b in zip(net.state_dict().items(), trained["trainer"].ema.module.state_dict().values()):
        assert torch.equal(a, b), k


def test_resume_restores_state(trained):
    root = trained["root"]
    saved = torch.load(root / "ckpt" / "checkpoint_epoch=2.pt", weights_only=True)
    net = LatentGeodesicDiffusion.from_config(saved["config"])
    trainer = build_stage2_trainer(net, trained["ds"], max_epochs=3, batch_size=3, resume=root / "ckpt",
                                   progress=False)
    seen = {}

    @trainer.on(Events.STARTED)
    def _check(engine):
        seen["epoch"] = engine.state.epoch
        seen["same"] = all(torch.equal(v, saved["network"][k]) for k, v in net.state_dict().items())
        seen["ema"] = int(trainer.ema.num_updates)

    trainer.run()
    assert seen == {"epoch": 2, "same": True, "ema": 4}
    assert trainer.state.epoch == 3 and trainer.state.iteration == 6


def test_end_to_end_sampling_is_diffeomorphic(trained):
    trainer, ae = trained["trainer"], trained["ae"]
    sampler = IGGSampler(ae, trainer.ema, trained["te"], progress=False)
    tmpl = torch.stack([trained["data"][0]["source"], trained["data"][1]["source"]])
    res = sampler.sample(tmpl, ["stable", "atrophy"],
                         covariates=[{"diagnosis": "CN", "age": 70}, {"diagnosis": "AD", "age": 71}],
                         num_samples=2, image_scale=1.0, text_scale=2.0, num_inference_steps=4,
                         generator=torch.Generator().manual_seed(0))
    assert res.images.shape == (4, 5, 1, *S)
    assert torch.equal(res.images[:, 0], tmpl[res.template_index])
    assert res.detjac.min() > 0 and res.folding_fraction.max() == 0
    with pytest.raises(ValueError, match="trained for"):
        sampler.sample(torch.rand(1, 1, 64, 64), "stable", num_samples=1, num_inference_steps=2)


def test_v_prediction_training_and_scheduler_checks(trained):
    ds, ae = trained["ds"], trained["ae"]
    net = LatentGeodesicDiffusion(2, 4, 5, (8, 8), S, text_embed_dim=6, cross_attention_dim=16,
                                  covariates=DEFAULT_COVARIATES, channels=(16, 16), attention_levels=(False, True),
                                  num_head_channels=8, norm_num_groups=8, num_train_timesteps=50,
                                  prediction_type="v_prediction")
    net.fit_normalization(ds.latents, ds.templates)
    trainer = build_stage2_trainer(net, DataLoader(ds, batch_size=6, shuffle=False), max_epochs=1, progress=False)
    seen = {}
    add_noise = trainer.noise_scheduler.add_noise  # the inferer noises with the trainer's scheduler

    def _spy(**kwargs):
        seen["noisy"] = add_noise(**kwargs)
        return seen["noisy"]

    trainer.noise_scheduler.add_noise = _spy

    @trainer.on(Events.ITERATION_COMPLETED)
    def _grab(engine):
        out = engine.state.output  # decollated: one dict per item
        seen["label"], seen["clean"] = torch.stack([o["label"] for o in out]), torch.stack([o["image"] for o in out])

    trainer.run()
    # target v = sqrt(a) eps - sqrt(1-a) z0 and input x = sqrt(a) z0 + sqrt(1-a) eps give z0 = c x - s v with
    # c = sqrt(a), s = sqrt(1-a): per sample, least squares finds (c, s) with c^2 + s^2 = 1 and no residual
    z0 = net.normalize(ds.latents)
    torch.testing.assert_close(seen["clean"], z0)  # the inputs of MONAI's iteration are the normalised latents
    assert trainer.noise_scheduler.prediction_type == "v_prediction"
    for i in range(6):
        a = torch.stack([seen["noisy"][i].flatten(), -seen["label"][i].flatten()], 1)
        sol = torch.linalg.lstsq(a, z0[i].flatten()[:, None]).solution.flatten()
        assert torch.allclose(a @ sol, z0[i].flatten(), atol=1e-3)
        assert float(sol.square().sum()) == pytest.approx(1.0, abs=1e-3)
    sampler = IGGSampler(ae, trainer.ema, trained["te"], progress=False)
    assert sampler.scheduler.prediction_type == "v_prediction"
    res = sampler.sample(z0.new_zeros(1, 1, *S) + trained["data"][0]["source"], "stable", num_samples=1,
                         num_inference_steps=3)
    assert res.detjac.min() > 0
    from monai_igg.engines.stage2 import Stage2Trainer
    from monai_igg.networks.guidance import build_scheduler

    with pytest.warns(UserWarning, match="prediction_type"):
        eps_scheduler = build_scheduler("ddim", 50)
        assert IGGSampler(ae, net, trained["te"], scheduler=eps_scheduler).scheduler.prediction_type == "v_prediction"
    with pytest.raises(ValueError, match="prediction_type"):
        Stage2Trainer("cpu", 1, DataLoader(ds), net, torch.optim.Adam(net.parameters()),
                      noise_scheduler=build_scheduler("ddpm", 50))
    with pytest.raises(ValueError, match="prediction_type"):
        LatentGeodesicDiffusion(2, 4, 5, (8, 8), S, prediction_type="score")


def test_latent_refinement_fits_each_pair_better_and_keys_the_cache(trained):
    """Semi-amortised encoding: L-BFGS on z0 lowers every pair's registration loss, does not depend on the
    batch, leaves the autoencoder alone, and makes latents of their own (a cache key of their own)."""
    ae, data, root = trained["ae"], trained["data"], trained["root"]
    src = torch.stack([d["source"] for d in data])
    tgt = torch.stack([d["target"] for d in data])
    refine = LatentRefinement(iterations=8, sigma=0.05)
    before = {k: v.clone() for k, v in ae.state_dict().items()}
    with torch.no_grad():
        z_enc = ae.encode(src, tgt)
    z = refine(ae, src, tgt)
    assert z.shape == z_enc.shape and not z.requires_grad
    with torch.no_grad():
        loss_enc, loss_ref = refine.loss(ae, src, tgt, z_enc), refine.loss(ae, src, tgt, z)
    assert bool((loss_ref < loss_enc).all()), (loss_enc, loss_ref)
    assert all(torch.equal(before[k], v) for k, v in ae.state_dict().items())
    assert all(p.requires_grad for p in ae.parameters())
    # each pair's steps are its own: alone or in a batch, the same z0
    assert torch.allclose(refine(ae, src[:1], tgt[:1]), z[:1], rtol=1e-4, atol=1e-4)
    assert torch.equal(LatentRefinement(iterations=0)(ae, src, tgt), z_enc)

    ds = compute_latents(ae, data, trained["te"], covariates=DEFAULT_COVARIATES, batch_size=4, progress=False,
                         cache_file=root / "refined.pt", refinement=refine)
    with torch.no_grad():
        assert torch.allclose(ds.latents, ae.propagate(z), atol=1e-5)
    assert ds.fingerprint not in (trained["ds"].fingerprint, "")
    again = LatentDataset.load(root / "refined.pt")
    assert torch.equal(again.latents, ds.latents) and again.fingerprint == ds.fingerprint
    other = compute_latents(ae, data, trained["te"], covariates=DEFAULT_COVARIATES, progress=False,
                            cache_file=root / "refined.pt", refinement=LatentRefinement(iterations=2, sigma=0.05))
    assert other.fingerprint != ds.fingerprint  # other settings: the cache is stale, recomputed

    # a network of the change per unit time takes the encoder's latent of no change as its origin
    net = LatentGeodesicDiffusion(2, 4, 5, (8, 8), S, text_embed_dim=6, cross_attention_dim=16,
                                  covariates=DEFAULT_COVARIATES, channels=(16, 16), attention_levels=(False, True),
                                  num_head_channels=8, norm_num_groups=8, num_train_timesteps=50,
                                  latent_time_covariate="interval_years")
    build_stage2_trainer(net, ds, autoencoder=ae, max_epochs=1, batch_size=3, progress=False)
    assert torch.allclose(net.latent_origin, no_change_latent(ae, ds.templates), atol=1e-6)
    for bad in ({"iterations": -1}, {"iterations": 1.5}, {"history_size": 0}, {"sigma": 0.0},
                {"energy_weight": -1.0}):
        with pytest.raises(ValueError, match=next(iter(bad))):
            LatentRefinement(**bad)
