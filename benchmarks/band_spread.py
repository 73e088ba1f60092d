"""Why IGG's band is narrow: its coverage, the samples' spread and their distance to the truth, per sampler
setting, on the validation split of a 2D bundle's simulated cohort (the shipped weights), beside the stage-1
reconstruction error of the same pairs.

Settings: DDIM (the default, eta 0), DDIM with eta 1 (stochastic), without text guidance, without any guidance,
and DDPM over all training steps. Per setting it prints the coverage of ``mean ± k·std`` (k = 1, 2, 3; frames
1..T, the template's foreground), the same with the Student-t half-widths of K samples, the samples' pairwise RMS
distance, their RMS distance to the true sequence, and the ratio of the error to the spread. Then the stage-1
autoencoder's own reconstruction of each pair against the true sequence: an error that no sampler setting can
turn into spread.

Example::

    python benchmarks/band_spread.py --out /tmp/band_spread --threads 2
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

import torch

from monai_igg.baselines import frame_dataset
from monai_igg.data import LongitudinalDataset
from monai_igg.engines.bundle import simulated_dataset_dir
from monai_igg.engines.sampler import IGGSampler
from monai_igg.evaluation.band import sample_diversity
from monai_igg.evaluation.table1 import TABLE1_DATASETS, _bundle_parser, _load_igg, _masks, _plain
from monai_igg.metrics import band_coverage, student_band_factor
from monai_igg.networks.covariates import covariate_keys
from monai_igg.networks.schedulers import build_scheduler

SETTINGS = {
    "ddim": {"eta": 0.0, "steps": 25, "image_scale": 1.0, "text_scale": 1.0},
    "ddim_eta1": {"eta": 1.0, "steps": 25, "image_scale": 1.0, "text_scale": 1.0},
    "ddim_no_text_guidance": {"eta": 0.0, "steps": 25, "image_scale": 1.0, "text_scale": 0.0},
    "ddim_no_guidance": {"eta": 0.0, "steps": 25, "image_scale": 0.0, "text_scale": 0.0},
    "ddpm": {"eta": None, "steps": None, "image_scale": 1.0, "text_scale": 1.0},
}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", required=True, help="folder for the simulated cohort and the cached true sequences")
    ap.add_argument("--dataset", default="brain", choices=sorted(TABLE1_DATASETS))
    ap.add_argument("--split", default="validation")
    ap.add_argument("--samples", type=int, default=8, help="samples per pair (K)")
    ap.add_argument("--settings", nargs="+", default=list(SETTINGS), choices=list(SETTINGS))
    ap.add_argument("--seed", type=int, default=123)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    spec = TABLE1_DATASETS[args.dataset]
    bundle = Path(__file__).resolve().parents[1] / "bundles" / spec["bundle"]
    out = Path(args.out)
    parser = _bundle_parser(bundle, out)
    print(f"loading the shipped models of {bundle.name} ...", flush=True)
    ae, net, te = _load_igg(parser, torch.device("cpu"))
    print("simulating (or reusing) the cohort ...", flush=True)
    data_dir = simulated_dataset_dir(out / "data" / args.dataset, task=spec["task"],
                                     **dict(parser.get_parsed_content("simulation")))
    datalist = Path(data_dir) / "datalist.json"
    ds = LongitudinalDataset(datalist, args.split, task=spec["task"], load_ground_truth=True)
    items = [ds[i] for i in range(len(ds))]
    metric = json.loads(datalist.read_text())["params"]["metric"]
    num_steps = int(parser.get_parsed_content("num_steps"))
    truth = frame_dataset(items, metric, num_steps, covariates=None, cache_file=out / f"frames_{args.split}.pt",
                          description={"split": args.split, "n": len(items)}).targets
    src = torch.stack([_plain(i["source"]) for i in items])
    texts = [str(i.get("text") or "") for i in items]
    keys = covariate_keys(spec["task"])
    covs = ([{k: i[k] for k in keys if i.get(k) is not None} for i in items]
            if net.covariate_embedding is not None else None)
    mask = _masks(src, spec["task"], spec["foreground_threshold"])[:, None]
    k = int(args.samples)
    print(f"{len(items)} {args.split} pairs, K = {k}", flush=True)
    for name in args.settings:
        st = SETTINGS[name]
        start = time.perf_counter()
        sched = (build_scheduler("ddpm", net.num_train_timesteps, net.schedule, prediction_type=net.prediction_type)
                 if st["eta"] is None else None)
        sampler = IGGSampler(ae, net, te, progress=True, eta=st["eta"] or 0.0, scheduler=sched)
        res = sampler.sample(src, texts, covs, num_samples=k, num_inference_steps=st["steps"],
                             image_scale=st["image_scale"], text_scale=st["text_scale"],
                             generator=torch.Generator().manual_seed(args.seed))
        frames = res.images.reshape(len(items), k, *res.images.shape[1:]).clamp(0, 1)
        raw = band_coverage(frames, truth, mask=mask)["coverage"]
        widths = {f"{kk:g}": student_band_factor(kk, k) for kk in (1.0, 2.0, 3.0)}
        mean, std = frames.mean(1), frames.std(1)
        sel = mask[:, None].expand_as(mean).bool().clone()
        sel[:, 0] = False
        z = ((truth - mean).abs() / std.clamp_min(1e-12))[sel]
        student = [float((z <= w).double().mean()) for w in widths.values()]
        div = sample_diversity(frames[:, :, 1:], truth[:, 1:], mask[:, None].bool())
        err_over_std = float(((truth - mean) ** 2)[sel].mean().sqrt() / (std[sel] ** 2).mean().sqrt())
        print(json.dumps({"setting": name, "coverage_k123": [round(c, 3) for c in raw],
                          "coverage_student_t": [round(c, 3) for c in student],
                          "pairwise_rms": round(div["pairwise_rms"], 5), "to_truth_rms": round(div["to_truth_rms"], 5),
                          "error_over_std": round(err_over_std, 3),
                          "calibrated_error_over_std": round(math.sqrt(1 + 1 / k), 3),
                          "seconds": round(time.perf_counter() - start, 1)}), flush=True)
    with torch.no_grad():
        tgt = torch.stack([_plain(i["target"]) for i in items])
        warped = ae(src, tgt)["warped"].clamp(0, 1)
    sel = mask[:, None].expand_as(truth).bool().clone()
    sel[:, 0] = False
    print(json.dumps({"stage1_reconstruction_rms_vs_truth": round(float(((warped - truth) ** 2)[sel].mean().sqrt()), 5),
                      "template_rms_vs_truth": round(float(((src[:, None] - truth) ** 2)[sel].mean().sqrt()), 5)}),
          flush=True)


if __name__ == "__main__":
    main()
