"""Few-step sampling: DPM-Solver++(2M) against DDPM-500 and DDIM on Gaussian data with an exact denoiser.

For data ``x_0 ~ N(mu, s^2)`` per dimension and ``x_t = a x_0 + b eps`` (``a = sqrt(alpha_bar_t)``,
``b = sqrt(1 - alpha_bar_t)``) the posterior mean is ``E[x_0 | x_t] = mu + a s^2 / (a^2 s^2 + b^2) (x_t - a mu)``;
the exact ``epsilon`` / ``v`` predictions follow from it. A sampler that is run on this denoiser must give
back ``N(mu, s^2)`` up to its discretisation error, which is what these tests measure.

The probability-flow ODE keeps where the chain starts: from ``z ~ N(0, I)`` at ``t = T - 1`` it ends at
``mu + s (z - a_T mu) / sqrt(v_T)``, ``v_T = a_T^2 s^2 + b_T^2``. With the cosine schedule (``a_T ~ 1e-4``) that
is ``N(mu, s^2)``; with ``linear_beta`` at T = 500 (``a_T = 0.08``) it is not, so the deterministic samplers are
compared with that exact transport. DDPM's stochastic chain forgets most of the start and is compared with the
data distribution itself.
"""

from __future__ import annotations

import math

import pytest
import torch

from monai_igg.networks.schedulers import (
    SCHEDULER_NAMES,
    DPMSolverMultistepScheduler,
    StridedDDIMScheduler,
    build_scheduler,
    logsnr_timesteps,
    set_inference_timesteps,
)

T = 500
DIM, N = 64, 4000
PREDICTIONS = ("epsilon", "v_prediction", "sample")
SCHEDULES = ("cosine", "linear_beta")
# per-dimension tolerances in standard errors: 64 dimensions checked at 4.5 SE fail by chance with p < 5e-4
Z = 4.5
MEAN_SE = 1.0 / math.sqrt(N)  # of the mean, in units of s
LOGVAR_SE = math.sqrt(2.0 / (N - 1))  # of log(sample variance)
# allowance for a sampler's own bias, the same for DDPM-500 and the few-step samplers: DDPM's "fixed_small"
# posterior variance alone gives up to -0.035 in log-variance on these data
BIAS = 0.05
MEAN_TOL = Z * MEAN_SE + BIAS  # in units of s
LOGVAR_TOL = Z * LOGVAR_SE + BIAS


@pytest.fixture(scope="module")
def data():
    g = torch.Generator().manual_seed(0)
    mu = torch.randn(DIM, generator=g, dtype=torch.float64)
    s = 0.3 + 1.7 * torch.rand(DIM, generator=g, dtype=torch.float64)
    return mu, s


class GaussianDenoiser(torch.nn.Module):
    """The exact prediction (``epsilon``, ``v_prediction`` or ``sample``) of a model trained on ``N(mu, s^2)``."""

    def __init__(self, mu: torch.Tensor, s: torch.Tensor, alphas_cumprod: torch.Tensor, prediction_type: str):
        super().__init__()
        self.mu, self.s, self.prediction_type = mu, s, prediction_type
        self.alphas_cumprod = alphas_cumprod.double()

    def forward(self, x: torch.Tensor, t: int | torch.Tensor) -> torch.Tensor:
        ab = self.alphas_cumprod[int(t)]
        a, b = ab.sqrt(), (1 - ab).sqrt()
        xd = x.double()
        x0 = self.mu + a * self.s**2 / (a**2 * self.s**2 + b**2) * (xd - a * self.mu)
        eps = (xd - a * x0) / b
        out = {"epsilon": eps, "sample": x0, "v_prediction": a * eps - b * x0}[self.prediction_type]
        return out.to(x.dtype)


def sample(scheduler, mu, s, steps: int | None, prediction_type: str, seed: int = 1, n: int = N):
    """The sampler's loop: ``z ~ N(0, I)``, then one model call and one ``step`` per timestep."""
    model = GaussianDenoiser(mu, s, scheduler.alphas_cumprod, prediction_type)
    g = torch.Generator().manual_seed(seed)
    z = torch.randn(n, mu.numel(), generator=g)
    for t in set_inference_timesteps(scheduler, steps):
        z, _ = scheduler.step(model(z, t), int(t), z, generator=g)
    return z.double()


def transport_reference(scheduler, mu, s):
    """Mean and variance of the exact probability-flow transport of ``N(0, I)`` at ``t = T - 1``."""
    ab = scheduler.alphas_cumprod[-1].double()
    v = ab * s**2 + 1 - ab
    return mu * (1 - ab.sqrt() * s / v.sqrt()), s**2 / v


def errors(x, mean, var, s):
    """Largest ``|mean error| / s`` and ``|log variance ratio|`` over the dimensions."""
    return float(((x.mean(0) - mean) / s).abs().max()), float((x.var(0) / var).log().abs().max())


def make(name, schedule, prediction_type, **kw):
    return build_scheduler(name, T, schedule, prediction_type=prediction_type, **kw)


@pytest.mark.parametrize("schedule", SCHEDULES)
@pytest.mark.parametrize("prediction_type", PREDICTIONS)
def test_ddpm500_recovers_data(data, schedule, prediction_type):
    mu, s = data
    x = sample(make("ddpm", schedule, prediction_type), mu, s, None, prediction_type)
    mean_err, logvar_err = errors(x, mu, s**2, s)
    assert mean_err < MEAN_TOL and logvar_err < LOGVAR_TOL, (mean_err, logvar_err)


@pytest.mark.parametrize("schedule", SCHEDULES)
@pytest.mark.parametrize("prediction_type", PREDICTIONS)
def test_dpmsolver10_recovers_data_and_beats_ddim10(data, schedule, prediction_type):
    mu, s = data
    sched = make("dpmsolver", schedule, prediction_type)
    mean, var = transport_reference(sched, mu, s)
    x = sample(sched, mu, s, 10, prediction_type)
    assert len(sched.timesteps) == 10
    mean_err, logvar_err = errors(x, mean, var, s)
    assert mean_err < MEAN_TOL and logvar_err < LOGVAR_TOL, (mean_err, logvar_err)
    exact_mean_err, exact_logvar_err = exact_errors(sched, mu, s, 10, prediction_type)
    assert exact_mean_err < 0.02 and exact_logvar_err < 0.08, (exact_mean_err, exact_logvar_err)
    # DDIM with the same 10 evaluations is far outside the tolerance (it loses variance)
    ddim = sample(make("ddim", schedule, prediction_type), mu, s, 10, prediction_type)
    ddim_mean_err, ddim_logvar_err = errors(ddim, mean, var, s)
    assert ddim_logvar_err > 2 * LOGVAR_TOL and ddim_logvar_err > 3 * logvar_err, (ddim_logvar_err, logvar_err)
    # 2M on DDIM's own strided timesteps: better than DDIM there
    strided = sample(make("dpmsolver", schedule, prediction_type, timestep_spacing="strided"), mu, s, 10,
                     prediction_type)
    assert errors(strided, mean, var, s)[1] < 0.8 * ddim_logvar_err


def exact_errors(scheduler, mu, s, steps: int, prediction_type: str):
    """Noise-free errors of a deterministic sampler: on these data it is an affine map ``x = A z + c`` per
    dimension, read off from the chains of ``z = 0`` and ``z = 1``; returns the largest ``|c - mean| / s`` and
    ``|log(A^2 / var)|`` against :func:`transport_reference`."""
    model = GaussianDenoiser(mu, s, scheduler.alphas_cumprod, prediction_type)
    z = torch.stack([torch.zeros_like(mu), torch.ones_like(mu)])
    for t in set_inference_timesteps(scheduler, steps):
        z, _ = scheduler.step(model(z, t), int(t), z)
    mean, var = transport_reference(scheduler, mu, s)
    return float(((z[0] - mean) / s).abs().max()), float(((z[1] - z[0]) ** 2 / var).log().abs().max())


@pytest.mark.parametrize("schedule", SCHEDULES)
def test_dpmsolver_converges_at_second_order(data, schedule):
    mu, s = data
    err = [exact_errors(make("dpmsolver", schedule, "v_prediction"), mu, s, n, "v_prediction")[1]
           for n in (5, 10, 50, 100)]
    assert err[0] > err[1] > err[2] > err[3] and err[3] < 0.005, err
    # doubling the steps divides the error by ~4 (second order); DDIM only halves it
    assert err[2] / err[3] > 2.8, err
    ddim = [exact_errors(make("ddim", schedule, "v_prediction"), mu, s, n, "v_prediction")[1] for n in (50, 100)]
    assert ddim[0] / ddim[1] < 2.2 and ddim[1] > 5 * err[3], ddim


def test_first_order_is_ddim(data):
    """DPM-Solver++1 on the strided timesteps is DDIM with eta = 0, step by step."""
    mu, s = data
    for prediction_type in PREDICTIONS:
        dpm = make("dpmsolver", "cosine", prediction_type, solver_order=1, timestep_spacing="strided")
        ddim = make("ddim", "cosine", prediction_type)
        a = sample(dpm, mu, s, 10, prediction_type, n=200)
        b = sample(ddim, mu, s, 10, prediction_type, n=200)
        assert torch.equal(dpm.timesteps, ddim.timesteps)
        assert torch.allclose(a, b, atol=1e-4, rtol=1e-4)
        second = sample(make("dpmsolver", "cosine", prediction_type, timestep_spacing="strided"), mu, s, 10,
                        prediction_type, n=200)
        assert (second - a).abs().max() > 1e-2  # the second-order correction is used


def test_sde_variant(data):
    mu, s = data
    sched = make("dpmsolver", "cosine", "v_prediction", algorithm="sde-dpmsolver++")
    x = sample(sched, mu, s, 50, "v_prediction")
    mean_err, logvar_err = errors(x, mu, s**2, s)
    assert mean_err < MEAN_TOL and logvar_err < LOGVAR_TOL, (mean_err, logvar_err)
    # the noise comes from the generator: the same seed gives the same samples, another seed others
    again = sample(sched, mu, s, 50, "v_prediction")
    other = sample(sched, mu, s, 50, "v_prediction", seed=2)
    assert torch.equal(x, again) and not torch.allclose(x, other)


def test_history_is_reset(data):
    mu, s = data
    sched = make("dpmsolver", "cosine", "epsilon")
    a = sample(sched, mu, s, 10, "epsilon", n=100)
    b = sample(sched, mu, s, 10, "epsilon", n=100)  # set_timesteps again: the history is cleared
    assert torch.equal(a, b)
    # a chain that starts again without set_timesteps: the first timestep clears the history too
    model = GaussianDenoiser(mu, s, sched.alphas_cumprod, "epsilon")
    sched.set_timesteps(10)
    for _ in range(2):
        z = torch.randn(100, DIM, generator=torch.Generator().manual_seed(1))
        for t in sched.timesteps:
            z, _ = sched.step(model(z, t), int(t), z)
        assert torch.equal(z.double(), a)
    sched.step(torch.zeros(3), int(sched.timesteps[0]), torch.zeros(3))
    assert sched._history is not None
    sched.set_timesteps(5)
    assert sched._history is None and len(sched.timesteps) == 5


def test_build_scheduler_round_trip():
    sched = build_scheduler("DPMSolver", T, "cosine", prediction_type="v_prediction")
    assert isinstance(sched, DPMSolverMultistepScheduler)
    ddpm = build_scheduler("ddpm", T, "cosine")
    assert sched.num_train_timesteps == T and torch.equal(sched.alphas_cumprod, ddpm.alphas_cumprod)
    assert sched.prediction_type == "v_prediction" and sched.clip_sample is False
    assert sched.algorithm == "dpmsolver++" and sched.solver_order == 2 and sched.timestep_spacing == "logsnr"
    ts = set_inference_timesteps(sched, 10)
    assert ts.tolist() == sched.timesteps.tolist() and ts.dtype == torch.long
    assert ts[0] == T - 1 and ts[-1] == 0 and bool((ts[1:] < ts[:-1]).all())
    assert torch.equal(ts, logsnr_timesteps(ddpm.alphas_cumprod, 10))
    assert len(set_inference_timesteps(sched, None)) == T
    strided = build_scheduler("dpmsolver", T, timestep_spacing="strided")
    assert torch.equal(set_inference_timesteps(strided, 7),
                       set_inference_timesteps(build_scheduler("ddim", T), 7))
    assert isinstance(build_scheduler("ddim", T), StridedDDIMScheduler)
    assert SCHEDULER_NAMES == ("ddpm", "ddim", "dpmsolver")
    with pytest.raises(ValueError, match="'ddpm', 'ddim', 'dpmsolver'"):
        build_scheduler("pndm", T)
    with pytest.raises(ValueError, match=r"num_inference_steps must be in \[1, 500\]"):
        set_inference_timesteps(sched, 0)
    with pytest.raises(ValueError, match="prediction_type"):
        build_scheduler("dpmsolver", T, prediction_type="score")
    with pytest.raises(ValueError, match="algorithm"):
        build_scheduler("dpmsolver", T, algorithm="dpmsolver")
    with pytest.raises(ValueError, match="solver_order"):
        build_scheduler("dpmsolver", T, solver_order=3)
    with pytest.raises(ValueError, match="timestep_spacing"):
        build_scheduler("dpmsolver", T, timestep_spacing="linspace")
    set_inference_timesteps(sched, 10)
    with pytest.raises(ValueError, match="not one of the scheduler's timesteps"):
        sched.step(torch.zeros(2), 3, torch.zeros(2))


@pytest.mark.parametrize("n", [1, 2, 3, 10, 250, 499, 500])
def test_logsnr_timesteps_distinct(n):
    for schedule in SCHEDULES:
        ts = logsnr_timesteps(build_scheduler("ddpm", T, schedule).alphas_cumprod, n).tolist()
        assert len(ts) == n and ts[0] == T - 1 and ts == sorted(set(ts), reverse=True)
        assert n == 1 or ts[-1] == 0


def test_clip_sample():
    sched = build_scheduler("dpmsolver", T, "cosine", clip_sample=True, prediction_type="sample")
    sched.clip_sample_values = [-0.5, 0.5]
    sched.set_timesteps(4)
    z = torch.randn(8, 5)
    for t in sched.timesteps:
        z, x0 = sched.step(3 * torch.randn(8, 5), int(t), z)
        assert x0.abs().max() <= 0.5
    assert z.abs().max() <= 0.5  # the last step returns the clipped x_0


def test_igg_sampler_with_dpmsolver():
    """The IGG sampler steps it (``step(..., generator=)``, its clipping of z_0) and is reproducible."""
    from monai_igg.engines.sampler import IGGSampler
    from monai_igg.geodesic import FluidMetric
    from monai_igg.networks.autoencoder import NeurEPDiffAutoencoder
    from monai_igg.networks.diffusion import LatentGeodesicDiffusion

    torch.manual_seed(0)
    ae = NeurEPDiffAutoencoder(2, 1, latent_channels=2, downsample=4, num_steps=3, metric=FluidMetric(2.0, 1.0, 3),
                               fno_modes=2, fno_width=4, fno_layers=1, channels=(8, 8)).eval()
    net = LatentGeodesicDiffusion(2, 2, 4, (4, 4), (16, 16), text_embed_dim=4, cross_attention_dim=8,
                                  channels=(8, 8), attention_levels=(False, True), num_head_channels=8,
                                  norm_num_groups=8, num_train_timesteps=20).eval()
    net.latent_bound.fill_(2.0)
    sched = build_scheduler("dpmsolver", 20, net.schedule, prediction_type=net.prediction_type)
    sampler = IGGSampler(ae, net, None, scheduler=sched, progress=False)
    tmpl = torch.rand(1, 16, 16)
    a = sampler.sample(tmpl, num_samples=3, num_inference_steps=4, generator=torch.Generator().manual_seed(1))
    b = sampler.sample(tmpl, num_samples=3, num_inference_steps=4, generator=torch.Generator().manual_seed(1))
    assert torch.isfinite(a.latents).all() and torch.equal(a.latents, b.latents)
    assert sched.clip_sample and net.normalize(a.latents).abs().max() <= sampler.clip_bound + 1e-4
    assert len(sched.timesteps) == 4
