"""IGG sampling benchmark: DDIM (few steps) vs DDPM (all 500 steps) on a small trained model.

1. Simulates (or reuses) the embedded 2D brain cohort (``monai_igg.data.simulate_brain_cohort``) and
   uses its subject-level training / validation / test splits.
2. Trains (or reloads from ``--out``) a small NeurEPDiff autoencoder (stage 1) and a small latent
   geodesic diffusion model (stage 2, MiniLM text + covariate tokens, DDPM T = 500, cosine schedule),
   CPU-feasible sizes by default.
3. On the held-out test pairs, draws the same number of samples per pair with a DDIM scheduler
   (``--ddim-steps``, <= 50) and with the DDPM scheduler over all 500 steps, in the same process on
   the same device, and prints the wall-time ratio and the SSIM of the last sampled frame against
   the real follow-up for both (per-sample mean and mean-of-samples), their difference, and the
   folded-voxel fraction.

The training pipeline (:func:`prepare`) is shared with ``benchmarks/igg_figures.py``.

Example::

    python benchmarks/sampling.py --out /tmp/igg_bench --size 32 --threads 2
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

import torch
from monai.metrics import SSIMMetric
from torch.utils.data import DataLoader

from monai_igg.data.datalist import load_longitudinal_datalist
from monai_igg.data.dataset import build_text
from monai_igg.data.io import load_image
from monai_igg.data.simulate import simulate_brain_cohort
from monai_igg.engines.sampler import IGGSampler
from monai_igg.engines.stage1 import load_autoencoder, train_autoencoder
from monai_igg.engines.stage2 import build_stage2_trainer, compute_latents, load_diffusion
from monai_igg.geodesic import FluidMetric
from monai_igg.networks.autoencoder import NeurEPDiffAutoencoder
from monai_igg.networks.covariates import DEFAULT_COVARIATES
from monai_igg.networks.diffusion import LatentGeodesicDiffusion
from monai_igg.networks.schedulers import build_scheduler
from monai_igg.networks.text import MiniLMTextEncoder

COVARIATE_KEYS = ("interval_years", "age", "sex", "diagnosis")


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


def prepare(args) -> dict:
    """Cohort, text encoder, trained stage-1 and stage-2 models (cached under ``args.out``)."""
    if args.threads > 0:
        torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    torch.manual_seed(args.seed)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    datalist = simulate_brain_cohort(out / f"cohort_{args.size}", spatial_dims=2, size=args.size,
                                     num_subjects=args.subjects, seed=args.seed, save_velocities=False)
    train, val, test = (load_split(datalist, k) for k in ("training", "validation", "test"))
    print(f"cohort: {len(train)} train / {len(val)} val / {len(test)} test pairs at {args.size}^2 "
          f"({time.perf_counter() - t0:.0f} s)", flush=True)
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


def score(res, test: list[dict], num_samples: int, ssim: SSIMMetric) -> dict:
    targets = torch.stack([i["target"] for i in test]).to(res.images.device)
    last = res.images[:, -1]
    per_sample = ssim(last, targets[res.template_index]).reshape(-1)
    mean_img = last.reshape(len(test), num_samples, *last.shape[1:]).mean(1)
    of_mean = ssim(mean_img, targets).reshape(-1)
    return {"ssim_per_sample": float(per_sample.mean()), "ssim_of_mean": float(of_mean.mean()),
            "folding_fraction": float(res.folding_fraction.mean()),
            "detjac_min": float(res.detjac.min())}


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    add_pipeline_args(p)
    p.add_argument("--ddim-steps", type=int, default=50)
    p.add_argument("--samples", type=int, default=4, help="samples per test pair")
    p.add_argument("--image-scale", type=float, default=1.0)
    p.add_argument("--text-scale", type=float, default=1.0)
    p.add_argument("--repeats", type=int, default=2, help="interleaved timing repeats (best time kept)")
    args = p.parse_args(argv)
    if not 1 <= args.ddim_steps <= 50:
        raise ValueError(f"--ddim-steps must be in [1, 50], got {args.ddim_steps}.")
    ctx = prepare(args)
    device, test, ae, net, te = ctx["device"], ctx["test"], ctx["ae"], ctx["net"], ctx["text_encoder"]
    ssim = ssim_fn(args.size)
    targets = torch.stack([i["target"] for i in test])
    identity = float(ssim(torch.stack([i["source"] for i in test]), targets).mean())
    report: dict = {"args": vars(args), "device": str(device), "test_pairs": len(test),
                    "ssim_template_vs_target": identity}
    rows: dict = {}
    samplers = {
        name: (IGGSampler(ae, net, te, scheduler=build_scheduler(name, 500, prediction_type=net.prediction_type),
                          device=device, progress=False), steps)
        for name, steps in (("ddim", args.ddim_steps), ("ddpm", 500))
    }
    for sampler, steps in samplers.values():  # warm-up (allocator, text cache, lazy init)
        run_sampler(sampler, test[:1], 1, steps, 123, args.image_scale, args.text_scale, device)
    # interleaved repeats, best time of each: the CPU here is shared, single timings are noisy;
    # the same seed gives the same samples in every repeat
    for _ in range(args.repeats):
        for name, (sampler, steps) in samplers.items():
            seconds, res = run_sampler(sampler, test, args.samples, steps, args.seed, args.image_scale,
                                       args.text_scale, device)
            if name not in rows or seconds < rows[name]["seconds"]:
                rows[name] = {"steps": steps, "seconds": seconds, **score(res, test, args.samples, ssim)}
    ratio = rows["ddpm"]["seconds"] / rows["ddim"]["seconds"]
    report.update(rows=rows, time_ratio=ratio,
                  ssim_difference=rows["ddim"]["ssim_per_sample"] - rows["ddpm"]["ssim_per_sample"])
    n = len(test) * args.samples
    print(f"\nsampling {n} sequences ({len(test)} held-out pairs x {args.samples}) on {device}, "
          f"guidance s_I={args.image_scale}, s_T={args.text_scale}:")
    print(f"{'scheduler':>10s} | {'steps':>5s} | {'seconds':>8s} | {'SSIM/sample':>11s} | {'SSIM(mean)':>10s} | "
          f"{'folding':>8s} | {'min DetJac':>10s}")
    for name, r in rows.items():
        print(f"{name:>10s} | {r['steps']:5d} | {r['seconds']:8.2f} | {r['ssim_per_sample']:11.4f} | "
              f"{r['ssim_of_mean']:10.4f} | {r['folding_fraction']:8.5f} | {r['detjac_min']:10.4f}")
    print(f"DDPM-500 / DDIM-{args.ddim_steps} time ratio: {ratio:.1f}x (UNet evaluations: "
          f"{500 / args.ddim_steps:.0f}x); SSIM difference (DDIM - DDPM, per sample): "
          f"{report['ssim_difference']:+.4f}; SSIM of the template itself vs the target: {identity:.4f}")
    if not math.isfinite(ratio):
        raise RuntimeError("timing failed")
    (Path(args.out) / "sampling_report.json").write_text(json.dumps(report, indent=2, default=str))
    return report


if __name__ == "__main__":
    main()
