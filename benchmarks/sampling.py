"""IGG sampling benchmark: few-step samplers (DDIM, DPM-Solver++, PNDM) vs DDPM (all 500 steps) on a small
trained model.

1. Simulates (or reuses) the embedded 2D brain cohort (``monai_igg.data.simulate_brain_cohort``) and
   uses its subject-level training / validation / test splits.
2. Trains (or reloads from ``--out``) a small NeurEPDiff autoencoder (stage 1) and a small latent
   geodesic diffusion model (stage 2, MiniLM text + covariate tokens, DDPM T = 500, cosine schedule),
   CPU-feasible sizes by default. With ``--bundle``, it loads a 2D brain bundle's shipped weights instead
   and simulates that bundle's own cohort (its ``configs/quick.json`` ``simulation`` section) at ``--seed``:
   the model a user gets, on a cohort it never saw when the seed is not 0.
3. On the held-out test pairs, draws the same number of samples per pair with every few-step sampler of
   ``--samplers`` at every step count of ``--steps`` (DDIM also at ``--ddim-steps``) and with the DDPM
   scheduler over all 500 steps, in the same process on the same device (interleaved timing repeats, best
   time kept), and prints per sampler and step count:

   - the network evaluations (NFE) per sample and the wall-time ratio DDPM-500 / sampler;
   - the SSIM of the last sampled frame against the real follow-up (per-sample mean and mean-of-samples);
   - the coverage of the band ``mean -/+ 2 std`` of the samples over the real follow-up, on the
     template's foreground (``source > 0.05``);
   - with ``--dose-samples > 0``, the dose response: Spearman rho of the ventricular expansion (mean
     DetJac in the template's ventricles) against the requested interval, per diagnosis (CN, AD), over the
     held-out templates x ``--intervals``;
   - the differences of all of these against DDPM-500, ``ok`` when each is within ``--tolerance``;
   - the folded-voxel fraction and the smallest DetJac.

   With ``--noise-floor``, DDPM-500 is run a second time with another seed: its differences to the first
   run are the Monte Carlo noise of the figures at this number of samples.

Samplers: ``ddim`` (:class:`~monai_igg.networks.schedulers.StridedDDIMScheduler`, eta = 0), ``dpmsolver``
(:class:`~monai_igg.networks.schedulers.DPMSolverMultistepScheduler`, DPM-Solver++(2M), log-SNR timesteps),
``dpmsolver-strided`` (the same on DDIM's timesteps), ``sde-dpmsolver`` (SDE-DPM-Solver++(2M)) and ``pndm``
(MONAI's ``PNDMScheduler``, F-PNDM: 12 Runge-Kutta evaluations before its linear multistep, so its NFE is
``steps + 9`` and never below 13; it does not clip the predicted ``z_0`` and takes ``epsilon`` and
``v_prediction`` models only).

The training pipeline (:func:`prepare`) is shared with ``benchmarks/igg_figures.py``; the report's
``time_ratio`` / ``ssim_difference`` keys are DDIM at ``--ddim-steps``, as that script reads them.

Examples::

    python benchmarks/sampling.py --out /tmp/igg_bench --size 32 --threads 2 --steps 5 8 10 20 --samples 8
    # the 2D brain bundle's shipped weights on a cohort simulated at a seed it was not trained on
    python benchmarks/sampling.py --bundle bundles/igg_brain_mri --seed 1 --out /tmp/igg_bench_bundle --steps 8 10
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

import torch
from monai.metrics import SSIMMetric
from monai.networks.schedulers import PNDMScheduler
from torch.utils.data import DataLoader

from monai_igg.data.datalist import load_longitudinal_datalist
from monai_igg.data.dataset import build_text
from monai_igg.data.io import load_image
from monai_igg.data.simulate import simulate_brain_cohort
from monai_igg.engines.sampler import IGGSampler
from monai_igg.engines.stage1 import load_autoencoder, train_autoencoder
from monai_igg.engines.stage2 import build_stage2_trainer, compute_latents, load_diffusion
from monai_igg.evaluation import spearman  # scipy.stats.spearmanr; NaN for a constant input
from monai_igg.evaluation.table1 import _bundle_parser, _load_igg
from monai_igg.geodesic import FluidMetric
from monai_igg.networks.autoencoder import NeurEPDiffAutoencoder
from monai_igg.networks.covariates import DEFAULT_COVARIATES
from monai_igg.networks.diffusion import LatentGeodesicDiffusion
from monai_igg.networks.schedulers import build_scheduler
from monai_igg.networks.text import MiniLMTextEncoder

COVARIATE_KEYS = ("interval_years", "age", "sex", "diagnosis")
FEW_STEP_SAMPLERS = ("ddim", "dpmsolver", "dpmsolver-strided", "sde-dpmsolver", "pndm")
FOREGROUND = 0.05  # template intensity above which a pixel is scored for the band coverage


def add_pipeline_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", default="/tmp/monai_igg_sampling_bench", help="output / cache folder")
    p.add_argument("--size", type=int, default=32, help="2D image size of the cohort")
    p.add_argument("--subjects", type=int, default=40, help="simulated subjects (80/10/10 subject split)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--downsample", type=int, default=4)
    p.add_argument("--latent-channels", type=int, default=8)
    p.add_argument("--num-steps", type=int, default=5, help="geodesic steps T (T+1 frames)")
    p.add_argument("--stage1-epochs", type=int, nargs=3, default=(40, 20, 20), metavar=("AE", "PROP", "JOINT"))
    p.add_argument("--stage1-lr", type=float, default=2e-3)
    p.add_argument("--sigma", type=float, default=0.03)
    p.add_argument("--stage2-epochs", type=int, default=300)
    p.add_argument("--stage2-lr", type=float, default=1e-3)
    p.add_argument("--unet-channels", type=int, nargs="+", default=(32, 64))
    p.add_argument("--batch-size", type=int, default=16)
    p.add_argument("--drop-prob", type=float, nargs=2, default=(0.1, 0.1), metavar=("TEMPLATE", "TEXT"))
    p.add_argument("--prediction-type", default="v_prediction", choices=("epsilon", "v_prediction", "sample"))
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--threads", type=int, default=0, help="torch.set_num_threads (0: leave)")
    p.add_argument("--retrain", action="store_true", help="ignore cached checkpoints")
    p.add_argument("--bundle", default=None,
                   help="benchmark a bundle's shipped weights (BUNDLE/models) on the cohort of its configs/quick.json "
                        "`simulation` section, simulated at --seed (its training seed is 0: another seed gives a "
                        "held-out cohort) instead of training the small models")


def load_split(datalist: Path, key: str) -> list[dict]:
    """Entries of one split with plain tensors (source, target, source ventricle map) and their text."""
    items = []
    for e in load_longitudinal_datalist(datalist, data_list_key=key):
        item = {k: e[k] for k in ("subject", "age", "sex", "diagnosis", "interval_years")}
        item["source"] = load_image(e["source"]).as_tensor()
        item["target"] = load_image(e["target"]).as_tensor()
        if e.get("source_ventricles"):
            item["ventricles"] = load_image(e["source_ventricles"]).as_tensor()
        item["text"] = build_text(e, task="brain")
        if e.get("detjac_mean_ventricles") is not None:  # the simulator's ground-truth expansion
            item["gt_expansion"] = float(e["detjac_mean_ventricles"])
        items.append(item)
    return items


def stage1(args, train: list[dict], val: list[dict], device) -> NeurEPDiffAutoencoder:
    ckpt = Path(args.out) / "stage1" / "checkpoint_final.pt"
    if ckpt.is_file() and not args.retrain:
        return load_autoencoder(ckpt, map_location=device).eval()
    metric = FluidMetric(alpha=3.0, gamma=1.0, power=3.0)  # the cohort's (and the paper's) operator
    ae = NeurEPDiffAutoencoder(2, 1, latent_channels=args.latent_channels, downsample=args.downsample,
                               num_steps=args.num_steps, metric=metric, fno_modes=4, fno_width=16, fno_layers=3)
    pairs = lambda items: [{"source": i["source"], "target": i["target"]} for i in items]  # noqa: E731
    t0 = time.perf_counter()
    e_ae, e_prop, e_joint = args.stage1_epochs
    trainer = train_autoencoder(
        ae, DataLoader(pairs(train), batch_size=args.batch_size, shuffle=True), device=device,
        autoencoder_epochs=e_ae, propagator_epochs=e_prop, joint_epochs=e_joint, lr=args.stage1_lr,
        sigma=args.sigma, eta=1.0, relative_weight=0.0,
        val_loader=DataLoader(pairs(val), batch_size=args.batch_size), val_interval=max(sum(args.stage1_epochs), 1),
        checkpoint_dir=ckpt.parent, checkpoint_interval=max(sum(args.stage1_epochs), 1), resume=False,
        progress=False,
    )
    print(f"stage 1: {sum(args.stage1_epochs)} epochs in {time.perf_counter() - t0:.0f} s; validation "
          + ", ".join(f"{k}={float(v):.4g}" for k, v in trainer.evaluator.state.metrics.items()), flush=True)
    return ae.eval()


def stage2(args, ae, text_encoder, train: list[dict], val: list[dict], device) -> LatentGeodesicDiffusion:
    out = Path(args.out) / "stage2"
    ckpt = out / "checkpoint_final.pt"
    if ckpt.is_file() and not args.retrain:
        return load_diffusion(ckpt, map_location=device, use_ema=True)
    drop = lambda items: [{k: v for k, v in i.items() if k not in ("ventricles", "gt_expansion")}  # noqa: E731
                          for i in items]
    t0 = time.perf_counter()
    ds = compute_latents(ae, drop(train), text_encoder, covariates=DEFAULT_COVARIATES, device=device,
                         batch_size=args.batch_size, progress=False)
    ds_val = compute_latents(ae, drop(val), text_encoder, covariates=DEFAULT_COVARIATES, device=device,
                             batch_size=args.batch_size, progress=False)
    s = ae.latent_shape((args.size, args.size))
    levels = len(args.unet_channels)
    net = LatentGeodesicDiffusion(
        2, s[0], args.num_steps + 1, s[1:], (args.size, args.size), text_embed_dim=text_encoder.embedding_dim,
        cross_attention_dim=64, covariates=DEFAULT_COVARIATES, channels=tuple(args.unet_channels),
        attention_levels=(False,) * (levels - 1) + (True,), num_head_channels=16, norm_num_groups=16,
        num_res_blocks=1, template_drop_prob=args.drop_prob[0], text_drop_prob=args.drop_prob[1],
        num_train_timesteps=500, schedule="cosine", prediction_type=args.prediction_type,
    )
    trainer = build_stage2_trainer(
        net, ds, autoencoder=ae, val_loader=ds_val, device=device, max_epochs=args.stage2_epochs,
        batch_size=args.batch_size, lr=args.stage2_lr, ema_decay=0.995, checkpoint_dir=out, tensorboard_dir=out / "tb",
        checkpoint_interval=max(args.stage2_epochs // 4, 1), n_saved=1, val_interval=max(args.stage2_epochs // 2, 1),
        resume=False, val_num_inference_steps=25, progress=False,
    )
    trainer.run()
    print(f"stage 2: {args.stage2_epochs} epochs in {time.perf_counter() - t0:.0f} s; last loss "
          f"{float(trainer.state.output[0]['loss']):.4f}; validation " + ", ".join(
              f"{k}={float(v):.4g}" for k, v in trainer.evaluator.state.metrics.items()), flush=True)
    return trainer.ema.module.eval()


def bundle_simulation(parser, seed: int) -> dict:
    """The simulator's keyword arguments of a 2D brain bundle's parsed quick configuration, at ``seed``.

    Raises:
        ValueError: the bundle's task is not the brain, or its ``spatial_dims`` is not 2.
    """
    if parser["task"] != "brain" or int(parser["spatial_dims"]) != 2:
        raise ValueError(f"--bundle {parser['bundle_root']}: this benchmark takes a 2D brain bundle, got "
                         f"task={parser['task']!r}, spatial_dims={parser['spatial_dims']}.")
    return {**parser.get_parsed_content("simulation"), "seed": int(seed), "save_velocities": False}


def prepare(args) -> dict:
    """Cohort, text encoder, trained stage-1 and stage-2 models (cached under ``args.out``)."""
    if args.threads > 0:
        torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    torch.manual_seed(args.seed)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    parser = _bundle_parser(Path(args.bundle), out) if args.bundle is not None else None
    if parser is not None:
        sim = bundle_simulation(parser, args.seed)
        args.size = int(sim["size"])
        print(f"simulating the {args.bundle} cohort at seed {args.seed} ({sim['num_subjects']} subjects) ...",
              flush=True)
        datalist = simulate_brain_cohort(out / f"cohort_{Path(args.bundle).name}_seed{args.seed}", **sim)
    else:
        datalist = simulate_brain_cohort(out / f"cohort_{args.size}", spatial_dims=2, size=args.size,
                                         num_subjects=args.subjects, seed=args.seed, save_velocities=False)
    train, val, test = (load_split(datalist, k) for k in ("training", "validation", "test"))
    print(f"cohort: {len(train)} train / {len(val)} val / {len(test)} test pairs at {args.size}^2 "
          f"({time.perf_counter() - t0:.0f} s)", flush=True)
    if parser is not None:
        # the bundle's own networks, weight loaders (with their config check) and text encoder
        ae, net, text_encoder = _load_igg(parser, device)
        print(f"loaded the shipped weights of {Path(args.bundle) / 'models'}", flush=True)
    else:
        text_encoder = MiniLMTextEncoder(device=device)
        ae = stage1(args, train, val, device)
        net = stage2(args, ae, text_encoder, train, val, device)
    return {"device": device, "train": train, "val": val, "test": test, "ae": ae, "net": net,
            "text_encoder": text_encoder}


def covariates_of(items: list[dict]) -> list[dict]:
    return [{k: i[k] for k in COVARIATE_KEYS} for i in items]


def ssim_fn(size: int) -> SSIMMetric:
    return SSIMMetric(spatial_dims=2, data_range=1.0, win_size=7 if size >= 32 else 5, reduction="none")


def _sync(device) -> None:
    if torch.device(device).type == "cuda":
        torch.cuda.synchronize()


def run_sampler(sampler: IGGSampler, test: list[dict], num_samples: int, steps, seed: int, image_scale: float,
                text_scale: float, device) -> tuple[float, object]:
    templates = torch.stack([i["source"] for i in test]).to(device)
    gen = torch.Generator(device=device).manual_seed(seed)
    _sync(device)
    t0 = time.perf_counter()
    res = sampler.sample(templates, [i["text"] for i in test], covariates_of(test), num_samples=num_samples,
                         image_scale=image_scale, text_scale=text_scale, num_inference_steps=steps, generator=gen,
                         batch_size=len(test) * num_samples)
    _sync(device)
    return time.perf_counter() - t0, res


class GeneratorPNDMScheduler(PNDMScheduler):
    """MONAI's ``PNDMScheduler`` with the ``generator`` argument that ``IGGSampler`` passes to ``step``
    (unused: PNDM is deterministic)."""

    def step(self, model_output: torch.Tensor, timestep: int, sample: torch.Tensor,
             generator: torch.Generator | None = None):
        return super().step(model_output, timestep, sample)


def make_scheduler(name: str, net: LatentGeodesicDiffusion):
    """The scheduler of one benchmark sampler name (``"ddpm"`` or one of :data:`FEW_STEP_SAMPLERS`)."""
    t_train, schedule, prediction = net.num_train_timesteps, net.schedule, net.prediction_type
    if name in ("ddpm", "ddim", "dpmsolver"):
        return build_scheduler(name, t_train, schedule, prediction_type=prediction)
    if name == "dpmsolver-strided":
        return build_scheduler("dpmsolver", t_train, schedule, prediction_type=prediction, timestep_spacing="strided")
    if name == "sde-dpmsolver":
        return build_scheduler("dpmsolver", t_train, schedule, prediction_type=prediction, algorithm="sde-dpmsolver++")
    if name == "pndm":
        return GeneratorPNDMScheduler(num_train_timesteps=t_train, schedule=schedule, prediction_type=prediction)
    raise ValueError(f"unknown sampler {name!r}; choose from ddpm, {', '.join(FEW_STEP_SAMPLERS)}.")


def score(res, test: list[dict], num_samples: int, ssim: SSIMMetric) -> dict:
    """SSIM of the last frame (per sample and of the mean of the samples), band coverage, folding."""
    targets = torch.stack([i["target"] for i in test]).to(res.images.device)
    last = res.images[:, -1]
    per_sample = ssim(last, targets[res.template_index]).reshape(-1)
    grouped = last.reshape(len(test), num_samples, *last.shape[1:])
    mean_img = grouped.mean(1)
    of_mean = ssim(mean_img, targets).reshape(-1)
    out = {"ssim_per_sample": float(per_sample.mean()), "ssim_of_mean": float(of_mean.mean()),
           "folding_fraction": float(res.folding_fraction.mean()),
           "detjac_min": float(res.detjac.min())}
    if num_samples >= 2:
        # band mean -/+ 2 std of the samples, scored on the template's foreground (the background is 0 in
        # every sample and in the truth, so it would be covered trivially)
        fg = (torch.stack([i["source"] for i in test]).to(last.device).amax(1, keepdim=True) > FOREGROUND)
        fg = fg.expand_as(targets)
        inside = (targets - mean_img).abs() <= 2 * grouped.std(1)
        out["coverage_2std"] = float(inside[fg].float().mean())
    return out


def dose_response(sampler: IGGSampler, test: list[dict], steps, num_samples: int, intervals, seed: int,
                  image_scale: float, text_scale: float, device) -> dict:
    """Spearman rho of the ventricular expansion against the requested interval, per diagnosis.

    Every held-out subject's baseline is a template; each is asked for CN and AD at every interval of
    ``intervals``, ``num_samples`` samples per cell; rho is pooled over templates, intervals and samples.
    """
    subjects: dict = {}
    for item in test:
        if "ventricles" in item:
            subjects.setdefault(item["subject"], item)
    items = list(subjects.values())
    if not items:
        return {}
    cells, texts, covs = [], [], []
    for ti, item in enumerate(items):
        for dx in ("CN", "AD"):
            for tau in intervals:
                meta = {"age": item["age"], "sex": item["sex"], "diagnosis": dx, "interval_years": float(tau)}
                cells.append((ti, dx, float(tau)))
                texts.append(build_text(meta, task="brain"))
                covs.append(meta)
    templates = torch.stack([items[c[0]]["source"] for c in cells]).to(device)
    res = sampler.sample(templates, texts, covs, num_samples=num_samples, image_scale=image_scale,
                         text_scale=text_scale, num_inference_steps=steps,
                         generator=torch.Generator(device=device).manual_seed(seed), batch_size=64)
    vent = torch.stack([items[c[0]]["ventricles"] for c in cells]).to(device)[res.template_index].clamp_min(0)
    expansion = ((res.detjac[:, -1] * vent).flatten(1).sum(1) / vent.flatten(1).sum(1).clamp_min(1e-8)).cpu()
    cell_of = res.template_index.cpu()
    out = {}
    for dx in ("CN", "AD"):
        rows = [i for i in range(len(expansion)) if cells[int(cell_of[i])][1] == dx]
        out[f"rho_{dx}"] = spearman([cells[int(cell_of[i])][2] for i in rows], expansion[rows].tolist())
    return out


def _fmt(x, spec: str = "+.4f") -> str:
    return "n/a" if x is None or not math.isfinite(x) else format(x, spec)


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    add_pipeline_args(p)
    p.add_argument("--samplers", nargs="+", default=("ddim", "dpmsolver", "pndm"), choices=FEW_STEP_SAMPLERS,
                   help="few-step samplers compared with DDPM-500")
    p.add_argument("--steps", type=int, nargs="+", default=(5, 8, 10, 20),
                   help="denoising steps of every few-step sampler (for pndm: + 9 evaluations)")
    p.add_argument("--ddim-steps", type=int, default=50, help="DDIM steps of the time_ratio / ssim_difference keys")
    p.add_argument("--samples", type=int, default=4, help="samples per test pair")
    p.add_argument("--image-scale", type=float, default=1.0)
    p.add_argument("--text-scale", type=float, default=1.0)
    p.add_argument("--repeats", type=int, default=2, help="interleaved timing repeats (best time kept)")
    p.add_argument("--dose-samples", type=int, default=2,
                   help="samples per (template, diagnosis, interval) of the dose response (0: skip it)")
    p.add_argument("--intervals", type=float, nargs="+", default=(0.5, 1.0, 1.5, 2.0, 2.5, 3.0),
                   help="requested intervals (years) of the dose response")
    p.add_argument("--tolerance", type=float, default=0.01, help="|difference to DDPM-500| marked ok")
    p.add_argument("--noise-floor", action="store_true", help="also run DDPM-500 with another seed")
    args = p.parse_args(argv)
    if not 1 <= args.ddim_steps <= 50:
        raise ValueError(f"--ddim-steps must be in [1, 50], got {args.ddim_steps}.")
    if any(not 1 <= n <= 500 for n in args.steps):
        raise ValueError(f"--steps must be in [1, 500], got {args.steps}.")
    ctx = prepare(args)
    device, test, ae, net, te = ctx["device"], ctx["test"], ctx["ae"], ctx["net"], ctx["text_encoder"]
    ssim = ssim_fn(args.size)
    targets = torch.stack([i["target"] for i in test])
    identity = float(ssim(torch.stack([i["source"] for i in test]), targets).mean())
    report: dict = {"args": vars(args), "device": str(device), "test_pairs": len(test),
                    "ssim_template_vs_target": identity}

    # (label, sampler name, steps, seed); DDPM-500 first: every other row is compared with it
    configs = [("ddpm-500", "ddpm", 500, args.seed)]
    if args.noise_floor:
        configs.append(("ddpm-500/seed+1", "ddpm", 500, args.seed + 1))
    skipped = []
    for name in dict.fromkeys(("ddim", *args.samplers)):
        steps = sorted(set(args.steps) | ({args.ddim_steps} if name == "ddim" else set()))
        for n in steps:
            if name == "pndm" and (net.prediction_type == "sample" or n < 4):
                skipped.append(f"pndm-{n}")  # F-PNDM: epsilon / v models, >= 4 steps for its Runge-Kutta start
                continue
            configs.append((f"{name}-{n}", name, n, args.seed))
    if skipped:
        print(f"skipped (not supported): {', '.join(skipped)}", flush=True)
    samplers = {label: IGGSampler(ae, net, te, scheduler=make_scheduler(name, net), device=device, progress=False)
                for label, name, _, _ in configs}
    for label, _, steps, _ in configs:  # warm-up (allocator, text cache, lazy init)
        run_sampler(samplers[label], test[:1], 1, steps, 123, args.image_scale, args.text_scale, device)
    rows: dict = {}
    # interleaved repeats, best time of each: the CPU here is shared, single timings are noisy;
    # the same seed gives the same samples in every repeat
    for rep in range(args.repeats):
        for label, name, steps, seed in configs:
            sampler = samplers[label]
            seconds, res = run_sampler(sampler, test, args.samples, steps, seed, args.image_scale,
                                       args.text_scale, device)
            print(f"timing repeat {rep + 1}/{args.repeats}: {label} {seconds:.1f} s", flush=True)
            if label not in rows or seconds < rows[label]["seconds"]:
                rows[label] = {"sampler": name, "steps": steps, "nfe": len(sampler.scheduler.timesteps),
                               "seconds": seconds, **score(res, test, args.samples, ssim)}
    if args.dose_samples > 0:
        for i, (label, _, steps, seed) in enumerate(configs):
            print(f"dose response {i + 1}/{len(configs)}: {label} ...", flush=True)
            rows[label].update(dose_response(samplers[label], test, steps, args.dose_samples, args.intervals,
                                             seed, args.image_scale, args.text_scale, device))
    ref = rows["ddpm-500"]
    keys = ("ssim_per_sample", "ssim_of_mean", "coverage_2std", "rho_CN", "rho_AD")
    for r in rows.values():
        r["time_ratio"] = ref["seconds"] / r["seconds"]
        r["difference"] = {k: r[k] - ref[k] for k in keys if k in r and k in ref}
        r["within_tolerance"] = all(math.isfinite(d) and abs(d) <= args.tolerance for d in r["difference"].values())
    ddim = rows[f"ddim-{args.ddim_steps}"]
    report.update(rows=rows, time_ratio=ddim["time_ratio"],
                  ssim_difference=ddim["ssim_per_sample"] - ref["ssim_per_sample"])

    n = len(test) * args.samples
    print(f"\nsampling {n} sequences ({len(test)} held-out pairs x {args.samples}) on {device}, "
          f"guidance s_I={args.image_scale}, s_T={args.text_scale}; differences (d) against DDPM-500, "
          f"ok: all within {args.tolerance:g}")
    head = (f"{'sampler':>22s} | {'NFE':>4s} | {'seconds':>8s} | {'x DDPM':>6s} | {'SSIM/sample':>11s} | "
            f"{'d':>7s} | {'SSIM(mean)':>10s} | {'d':>7s} | {'cover 2sd':>9s} | {'d':>7s} | {'rho CN':>6s} | "
            f"{'d':>7s} | {'rho AD':>6s} | {'d':>7s} | {'folding':>8s} | {'min DetJac':>10s} | ok")
    print(head)
    print("-" * len(head))
    for label, r in rows.items():
        d = r["difference"]
        print(f"{label:>22s} | {r['nfe']:4d} | {r['seconds']:8.2f} | {r['time_ratio']:6.1f} | "
              f"{r['ssim_per_sample']:11.4f} | {_fmt(d.get('ssim_per_sample')):>7s} | {r['ssim_of_mean']:10.4f} | "
              f"{_fmt(d.get('ssim_of_mean')):>7s} | {_fmt(r.get('coverage_2std'), '.4f'):>9s} | "
              f"{_fmt(d.get('coverage_2std')):>7s} | {_fmt(r.get('rho_CN'), '.3f'):>6s} | "
              f"{_fmt(d.get('rho_CN')):>7s} | {_fmt(r.get('rho_AD'), '.3f'):>6s} | {_fmt(d.get('rho_AD')):>7s} | "
              f"{r['folding_fraction']:8.5f} | {r['detjac_min']:10.4f} | "
              f"{'ok' if r['within_tolerance'] and label != 'ddpm-500' else ''}")
    print(f"DDPM-500 / DDIM-{args.ddim_steps} time ratio: {ddim['time_ratio']:.1f}x (UNet evaluations: "
          f"{500 / args.ddim_steps:.0f}x); SSIM difference (DDIM - DDPM, per sample): "
          f"{report['ssim_difference']:+.4f}; SSIM of the template itself vs the target: {identity:.4f}")
    if not all(math.isfinite(r["time_ratio"]) for r in rows.values()):
        raise RuntimeError("timing failed")
    (Path(args.out) / "sampling_report.json").write_text(json.dumps(report, indent=2, default=str))
    return report


if __name__ == "__main__":
    main()
