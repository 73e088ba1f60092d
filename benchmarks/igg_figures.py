"""IGG closing figures on the embedded 2D brain cohort (held-out templates, CPU-feasible size).

Uses the models trained (or cached) by ``benchmarks/sampling.py``'s pipeline (same ``--out`` and model
arguments reuse them) and prints:

1. **Dose-response.** For every held-out test template and diagnosis in {CN, AD}, sequences are
   sampled for requested intervals (``--intervals``); the ventricular expansion of a sample is the mean
   DetJac of ``phi_1`` inside the template's ventricle map (probability-weighted). Printed: Spearman rho
   of expansion vs interval (pooled over templates, per diagnosis; and of the per-interval means), the
   fraction of (template, interval) cells where AD expands more than CN, and the same quantities for
   the simulator's ground truth on the test pairs.
2. **Fidelity.** For each test pair with its real instruction and covariates, SSIM of the mean of
   ``--mean-samples`` samples (last frame) against the real follow-up; printed beside the SSIM of
   the template itself and of the stage-1 reconstruction of the pair (what the latent space can reach).
3. **Folding.** Of ``--fold-samples`` samples, the fraction without any voxel with DetJac <= 0.
4. Figures: a montage with DetJac maps, a GIF, a confidence-map PNG (``--confidence-samples``) and
   NIfTI files of one sample, under ``--out/figures``.

Example::

    python benchmarks/igg_figures.py --out /tmp/igg_bench --size 32 --threads 2
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import torch
from sampling import add_pipeline_args, covariates_of, prepare, ssim_fn  # benchmarks/ is on sys.path

from monai_igg.data.dataset import build_text
from monai_igg.engines.sampler import IGGSampler
from monai_igg.engines.writers import save_confidence_png, save_gif, save_montage_png, save_samples_nifti
from monai_igg.evaluation import spearman  # scipy.stats.spearmanr; NaN for a constant input
from monai_igg.networks.schedulers import build_scheduler


def ventricular_expansion(detjac_last: torch.Tensor, ventricles: torch.Tensor) -> torch.Tensor:
    """Probability-weighted mean DetJac ``(N,)`` of ``(N, 1, *S)`` maps inside ``(N, 1, *S)`` ventricle maps."""
    w = ventricles.clamp_min(0)
    return (detjac_last * w).flatten(1).sum(1) / w.flatten(1).sum(1).clamp_min(1e-8)


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    add_pipeline_args(p)
    p.add_argument("--intervals", type=float, nargs="+", default=(0.5, 1.0, 1.5, 2.0, 2.5, 3.0),
                   help="requested intervals (years); keep inside the training range")
    p.add_argument("--dose-samples", type=int, default=4, help="samples per (template, diagnosis, interval)")
    p.add_argument("--mean-samples", type=int, default=16, help="samples averaged per test pair for SSIM")
    p.add_argument("--fold-samples", type=int, default=100)
    p.add_argument("--confidence-samples", type=int, default=100)
    p.add_argument("--ddim-steps", type=int, default=50)
    p.add_argument("--image-scale", type=float, default=1.0)
    p.add_argument("--text-scale", type=float, default=1.0)
    args = p.parse_args(argv)
    ctx = prepare(args)
    device, test, ae, net, te = ctx["device"], ctx["test"], ctx["ae"], ctx["net"], ctx["text_encoder"]
    sampler = IGGSampler(ae, net, te, scheduler=build_scheduler("ddim", 500, prediction_type=net.prediction_type),
                         device=device, progress=False)
    kw = dict(image_scale=args.image_scale, text_scale=args.text_scale, num_inference_steps=args.ddim_steps)
    report: dict = {"args": vars(args), "device": str(device)}
    t_start = time.perf_counter()

    # ------------------------------------------------------------------ 1. dose-response
    subjects: dict = {}
    for item in test:  # one template per held-out subject (its baseline)
        subjects.setdefault(item["subject"], item)
    tmpl_items = list(subjects.values())
    cells, templates, texts, covs = [], [], [], []
    for ti, item in enumerate(tmpl_items):
        for dx in ("CN", "AD"):
            for tau in args.intervals:
                meta = {"age": item["age"], "sex": item["sex"], "diagnosis": dx, "interval_years": float(tau)}
                cells.append((ti, dx, float(tau)))
                templates.append(item["source"])
                texts.append(build_text(meta, task="brain"))
                covs.append(meta)
    gen = torch.Generator(device=device).manual_seed(args.seed)
    res = sampler.sample(torch.stack(templates).to(device), texts, covs, num_samples=args.dose_samples,
                         generator=gen, batch_size=64, **kw)
    vent = torch.stack([tmpl_items[c[0]]["ventricles"] for c in cells]).to(device)
    expansion = ventricular_expansion(res.detjac[:, -1], vent[res.template_index])
    per_cell = expansion.reshape(len(cells), args.dose_samples).mean(1).cpu()
    dose: dict = {}
    for dx in ("CN", "AD"):
        idx = [i for i, c in enumerate(cells) if c[1] == dx]
        taus = torch.tensor([cells[i][2] for i in idx])
        vals = per_cell[idx]
        means = torch.stack([vals[taus == t].mean() for t in torch.tensor(args.intervals)])
        dose[dx] = {"spearman_pooled": spearman(taus, vals), "spearman_of_means": spearman(args.intervals, means),
                    "mean_expansion_per_interval": means.tolist()}
    cn = {(c[0], c[2]): float(per_cell[i]) for i, c in enumerate(cells) if c[1] == "CN"}
    ad = {(c[0], c[2]): float(per_cell[i]) for i, c in enumerate(cells) if c[1] == "AD"}
    ad_above = sum(ad[k] > cn[k] for k in cn) / len(cn)
    # the simulator's ground truth on the held-out pairs, for reference
    gt_tau = [i["interval_years"] for i in test]
    report["dose_response"] = {**dose, "ad_above_cn_fraction": ad_above, "templates": len(tmpl_items)}
    print(f"\n1. dose-response ({len(tmpl_items)} held-out templates x {len(args.intervals)} intervals x "
          f"{args.dose_samples} samples, DDIM-{args.ddim_steps}):")
    for dx in ("CN", "AD"):
        d = dose[dx]
        print(f"   {dx}: Spearman rho (pooled) {d['spearman_pooled']:.3f}, of the per-interval means "
              f"{d['spearman_of_means']:.3f}; mean ventricular DetJac per interval "
              + " ".join(f"{t:g}y:{m:.4f}" for t, m in zip(args.intervals, d["mean_expansion_per_interval"])))
    print(f"   AD above CN at equal interval: {100 * ad_above:.0f}% of (template, interval) cells")
    gt_file_vals = [i.get("gt_expansion") for i in test]
    if all(v is not None for v in gt_file_vals):
        print(f"   ground truth of the test pairs: Spearman rho {spearman(gt_tau, gt_file_vals):.3f}")

    # ------------------------------------------------------------------ 2. fidelity
    ssim = ssim_fn(args.size)
    src = torch.stack([i["source"] for i in test]).to(device)
    tgt = torch.stack([i["target"] for i in test]).to(device)
    res2 = sampler.sample(src, [i["text"] for i in test], covariates_of(test), num_samples=args.mean_samples,
                          generator=torch.Generator(device=device).manual_seed(args.seed + 1), batch_size=64, **kw)
    last = res2.images[:, -1].reshape(len(test), args.mean_samples, *src.shape[1:])
    ssim_mean = ssim(last.mean(1), tgt).reshape(-1)
    ssim_each = ssim(res2.images[:, -1], tgt[res2.template_index]).reshape(-1)
    with torch.no_grad():
        recon = ae(src, tgt)["warped"][:, -1]
    ssim_recon = ssim(recon, tgt).reshape(-1)
    ssim_identity = ssim(src, tgt).reshape(-1)
    report["fidelity"] = {"ssim_mean_sample": float(ssim_mean.mean()), "ssim_per_sample": float(ssim_each.mean()),
                          "ssim_stage1_reconstruction": float(ssim_recon.mean()),
                          "ssim_template": float(ssim_identity.mean()), "pairs": len(test)}
    print(f"\n2. SSIM vs the real follow-up ({len(test)} held-out pairs, {args.mean_samples} samples each): "
          f"mean sample {ssim_mean.mean():.4f} (min {ssim_mean.min():.4f}); per sample {ssim_each.mean():.4f}; "
          f"stage-1 reconstruction {ssim_recon.mean():.4f}; template itself {ssim_identity.mean():.4f}")
    # how much of the real change the mean sample explains: error relative to the template's error
    err_t = (src - tgt).flatten(1).norm(dim=1)
    err_s = (last.mean(1) - tgt).flatten(1).norm(dim=1)
    report["fidelity"]["relative_error_vs_template"] = float((err_s / err_t.clamp_min(1e-8)).mean())
    rel = report["fidelity"]["relative_error_vs_template"]
    print(f"   ||mean sample - target|| / ||template - target||: {rel:.3f}")

    # ------------------------------------------------------------------ 3. folding
    item = test[0]
    res3 = sampler.sample(item["source"].to(device), item["text"], covariates_of([item]),
                          num_samples=args.fold_samples, batch_size=50,
                          generator=torch.Generator(device=device).manual_seed(args.seed + 2), **kw)
    folded = (res3.folding_fraction > 0).float()
    report["folding"] = {"fraction_without_folding": float(1 - folded.mean()), "samples": args.fold_samples,
                         "min_detjac": float(res3.detjac.min()), "max_detjac": float(res3.detjac.max())}
    print(f"\n3. folding: {100 * (1 - folded.mean()):.1f}% of {args.fold_samples} samples have no voxel with "
          f"DetJac <= 0 (DetJac range {res3.detjac.min():.3f} .. {res3.detjac.max():.3f})")

    # ------------------------------------------------------------------ 4. figures
    fig = Path(args.out) / "figures"
    save_montage_png(res3.images[0], fig / "sample_montage.png", detjac=res3.detjac[0], zoom=4)
    save_gif(res3.images[0], fig / "sample.gif", zoom=4)
    save_samples_nifti(res3[0], fig / "nifti")
    band = sampler.confidence(item["source"].to(device), item["text"], covariates_of([item]),
                              num_samples=args.confidence_samples, batch_size=50,
                              generator=torch.Generator(device=device).manual_seed(args.seed + 3), **kw)
    save_confidence_png(band, fig / "confidence.png", zoom=4)
    print(f"\n4. figures in {fig} (confidence band over {band.num_samples} samples: max std "
          f"{band.std.max():.4f}); total {time.perf_counter() - t_start:.0f} s")
    sampling_report = Path(args.out) / "sampling_report.json"
    if sampling_report.is_file():
        s = json.loads(sampling_report.read_text())
        report["ddim_vs_ddpm"] = {"time_ratio": s["time_ratio"], "ssim_difference": s["ssim_difference"]}
        print(f"DDIM vs DDPM-500 (benchmarks/sampling.py): {s['time_ratio']:.1f}x faster, SSIM difference "
              f"{s['ssim_difference']:+.4f}")
    (Path(args.out) / "igg_figures_report.json").write_text(json.dumps(report, indent=2, default=str))
    return report


if __name__ == "__main__":
    main()
