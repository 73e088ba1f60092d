"""Soak test of IGG sampling: many samples from a trained model, in batches, watching for drift.

Draws ``--num-samples`` (default 10,000) sequences from a trained quick model (the README main job's
``outputs/igg_brain_quick/models``), cycling over the held-out templates of its datalist with their
own instructions and covariates, ``--batch-size`` samples per call of :meth:`IGGSampler.sample`.
For every batch it records:

- folded voxels (``detjac <= 0`` over all frames) and non-finite values in the images, velocities
  and Jacobians;
- the resident memory of the process (``/proc/self/statm``, Linux) and the peak (``ru_maxrss``);
- wall time.

It prints a line every 1,000 samples and ends with a summary: total folded and non-finite counts,
the wall time per 1,000 samples of the first and of the last thousand and their ratio (a slowdown
over the run shows as a ratio > 1), and the resident memory after the first thousand against the
end, with the slope of a least-squares line through the per-batch readings (MiB per 1,000 samples;
a leak shows as a steady positive slope). Samples are not kept: each batch is reduced to its counts
and dropped, as a service drawing samples for hours would do.

Example (after the README main job)::

    python benchmarks/soak.py --model-dir outputs/igg_brain_quick/models \\
        --datalist outputs/igg_brain_quick/data/simulated_brain_2d_64/datalist.json --threads 2
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import resource
import time
from pathlib import Path

import numpy as np
import torch
from monai.utils import convert_to_tensor

from monai_igg.engines.inference import InferenceDataset, build_text_encoder, inference_items
from monai_igg.engines.sampler import IGGSampler
from monai_igg.engines.stage1 import load_autoencoder
from monai_igg.engines.stage2 import load_diffusion

_PAGE = os.sysconf("SC_PAGE_SIZE") if hasattr(os, "sysconf") else 4096


def resident_mib() -> float:
    """Current resident set size of this process in MiB (the peak where /proc is not available)."""
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * _PAGE / 2**20
    except OSError:
        return peak_mib()


def peak_mib() -> float:
    """Peak resident set size of this process in MiB (``ru_maxrss`` is in KiB on Linux)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--model-dir", default="outputs/igg_brain_quick/models",
                   help="folder with model_autoencoder.pt and model.pt (the bundle's exports)")
    p.add_argument("--datalist", default="outputs/igg_brain_quick/data/simulated_brain_2d_64/datalist.json")
    p.add_argument("--data-list-key", default="test")
    p.add_argument("--num-samples", type=int, default=10_000)
    p.add_argument("--batch-size", type=int, default=50, help="samples per sampler call")
    p.add_argument("--num-inference-steps", type=int, default=50, help="DDIM steps")
    p.add_argument("--text-encoder", default="minilm")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--report-every", type=int, default=1000)
    p.add_argument("--json", default=None, help="write the per-batch records and the summary here")
    return p


def main(argv: list[str] | None = None) -> dict:
    args = build_parser().parse_args(argv)
    if args.num_samples < 1 or args.batch_size < 1:
        raise SystemExit("error: --num-samples and --batch-size must be >= 1")
    torch.set_num_threads(args.threads)
    model_dir = Path(args.model_dir)
    autoencoder = load_autoencoder(model_dir / "model_autoencoder.pt").eval()
    diffusion = load_diffusion(model_dir / "model.pt", use_ema=True).eval()
    text_encoder = build_text_encoder(args.text_encoder)
    sampler = IGGSampler(autoencoder, diffusion, text_encoder=text_encoder, progress=False)
    items = inference_items(args.datalist, args.data_list_key)
    loaded = InferenceDataset(items, task="brain")
    templates = torch.stack([convert_to_tensor(loaded[i]["source"], track_meta=False) for i in range(len(items))])
    texts = [i["text"] for i in items]
    covariates = [i["covariates"] for i in items]
    gen = torch.Generator().manual_seed(args.seed)
    print(f"soak: {args.num_samples} samples, batches of {args.batch_size}, {len(items)} templates "
          f"{tuple(templates.shape[1:])}, {args.num_inference_steps} DDIM steps, {args.threads} threads")

    records: list[dict] = []
    done, folded, nonfinite, cursor = 0, 0, 0, 0
    t_start = time.perf_counter()
    while done < args.num_samples:
        n = min(args.batch_size, args.num_samples - done)
        idx = [(cursor + k) % len(items) for k in range(n)]
        cursor = (cursor + n) % len(items)
        t0 = time.perf_counter()
        with torch.no_grad():
            s = sampler.sample(templates[idx], [texts[i] for i in idx], [covariates[i] for i in idx],
                               num_samples=1, num_inference_steps=args.num_inference_steps, generator=gen,
                               batch_size=n)
        dt = time.perf_counter() - t0
        b_folded = int((s.detjac <= 0).sum())
        b_nonfinite = int(sum((~torch.isfinite(t)).sum() for t in (s.images, s.velocities, s.detjac)))
        del s
        gc.collect()
        done += n
        folded += b_folded
        nonfinite += b_nonfinite
        records.append({"samples": done, "seconds": dt, "folded_voxels": b_folded, "nonfinite": b_nonfinite,
                        "rss_mib": resident_mib(), "peak_mib": peak_mib()})
        if done % args.report_every < n or done == args.num_samples:
            el = time.perf_counter() - t_start
            print(f"{done:6d} samples  {el:8.1f} s  folded voxels {folded}  non-finite {nonfinite}  "
                  f"rss {records[-1]['rss_mib']:.0f} MiB  peak {records[-1]['peak_mib']:.0f} MiB", flush=True)
    summary = summarise(records, args.report_every)
    print(json.dumps(summary, indent=2))
    if args.json:
        Path(args.json).write_text(json.dumps({"args": vars(args), "summary": summary, "records": records},
                                              indent=1))
    return summary


def summarise(records: list[dict], per: int = 1000) -> dict:
    """Totals, time per ``per`` samples at the start and end, and memory drift of the per-batch records."""
    samples = np.array([r["samples"] for r in records], dtype=float)
    seconds = np.array([r["seconds"] for r in records])
    rss = np.array([r["rss_mib"] for r in records])
    first = samples <= min(per, samples[-1])
    last = samples > samples[-1] - per
    counts = np.diff(np.concatenate([[0.0], samples]))
    rate_first = seconds[first].sum() / counts[first].sum() * per
    rate_last = seconds[last].sum() / counts[last].sum() * per
    # memory after the first thousand (model, caches and allocator warmed up) against the end
    warm = samples > min(per, samples[-1] / 2)
    slope = float(np.polyfit(samples[warm], rss[warm], 1)[0] * per) if warm.sum() >= 2 else 0.0
    return {
        "samples": int(samples[-1]),
        "folded_voxels": int(sum(r["folded_voxels"] for r in records)),
        "nonfinite_values": int(sum(r["nonfinite"] for r in records)),
        "seconds_total": float(seconds.sum()),
        f"seconds_per_{per}_first": float(rate_first),
        f"seconds_per_{per}_last": float(rate_last),
        "time_ratio_last_over_first": float(rate_last / rate_first),
        "rss_mib_after_first": float(rss[first][-1]),
        "rss_mib_end": float(rss[-1]),
        f"rss_slope_mib_per_{per}": slope,
        "peak_mib": float(records[-1]["peak_mib"]),
    }


if __name__ == "__main__":
    main()
