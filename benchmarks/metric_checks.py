"""Self-checks of the generative metrics on frames of the simulated 2D brain cohort.

Prints, on InceptionV3 features (``monai_igg.metrics.InceptionFeatureExtractor``):

1. FID of a frame set against itself (should be 0 up to round-off);
2. FID and KID of the set against copies with added Gaussian noise and with Gaussian blur, several levels
   each (should grow monotonically with the level);
3. FID and KID of two random halves of the set (KID is unbiased: ≈ 0 within its std; FID is biased upwards
   at finite sample size, so its value here is the floor that any comparison at this size sits on);
4. the wall time of ``fid`` (exact low-rank form) against MONAI's ``FIDMetric`` (dense matrix square root) on
   the same features, and their difference (``--time-monai``).

Frames are the baseline and follow-up scans of ``monai_igg.data.simulate_brain_cohort`` (intensities in
[0, 1]), simulated into ``--out`` (a temporary folder by default; reused when the parameters match).

Example::

    python benchmarks/metric_checks.py --subjects 64 --threads 2
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import torch
from monai.metrics import FIDMetric
from monai.networks.layers import GaussianFilter

from monai_igg.data.io import load_image
from monai_igg.data.simulate import simulate_brain_cohort
from monai_igg.metrics import InceptionFeatureExtractor, fid, kid


def cohort_frames(out: Path, subjects: int, size: int, seed: int) -> torch.Tensor:
    """All session images of a simulated cohort, ``(N, 1, size, size)`` in [0, 1]."""
    datalist = simulate_brain_cohort(out, spatial_dims=2, size=size, num_subjects=subjects, seed=seed)
    files = sorted(p for p in Path(datalist).parent.glob("sub-*/ses-*.nii.gz") if "_" not in p.name)
    frames = [load_image(p).as_tensor().reshape(1, size, size) for p in files]
    return torch.stack(frames).clamp(0.0, 1.0)


def blur(x: torch.Tensor, sigma: float) -> torch.Tensor:
    return GaussianFilter(spatial_dims=2, sigma=sigma)(x)


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", type=Path, default=None, help="cohort folder (default: a temporary folder)")
    p.add_argument("--subjects", type=int, default=64, help="simulated subjects (2-4 frames each)")
    p.add_argument("--size", type=int, default=64, help="frame size")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--max-frames", type=int, default=128, help="frames used (a random subset if more)")
    p.add_argument("--curve-frames", type=int, default=64, help="frames of the noise / blur curves")
    p.add_argument("--noise", type=str, default="0.02,0.05,0.1", help="noise std levels (intensity units)")
    p.add_argument("--blur", type=str, default="0.5,1,2", help="Gaussian blur sigmas (pixels)")
    p.add_argument("--kid-subsets", type=int, default=100)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--time-monai", action="store_true", help="also time MONAI's FIDMetric on the same features")
    p.add_argument("--json", type=Path, default=None, help="write the figures to this JSON file")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    g = torch.Generator().manual_seed(args.seed)

    with tempfile.TemporaryDirectory() as tmp:
        out = args.out or Path(tmp) / "cohort"
        frames = cohort_frames(out, args.subjects, args.size, args.seed)
    if frames.shape[0] > args.max_frames:
        frames = frames[torch.randperm(frames.shape[0], generator=g)[: args.max_frames]]
    n = frames.shape[0]
    curve = frames[: min(args.curve_frames, n)]
    print(f"frames: {n} of {args.size}x{args.size} (curves on {curve.shape[0]})", flush=True)

    extractor = InceptionFeatureExtractor(batch_size=32)
    t0 = time.perf_counter()
    feats = extractor(frames)["pool"]
    per_image = (time.perf_counter() - t0) / n
    print(f"Inception: {per_image * 1e3:.0f} ms per frame on {args.threads} thread(s)", flush=True)
    curve_feats = feats[: curve.shape[0]]
    result: dict = {"num_frames": n, "num_curve_frames": curve.shape[0], "size": args.size}

    result["fid_self"] = float(fid(feats, feats))
    print(f"FID(x, x) = {result['fid_self']:.3e}")

    half = n // 2
    perm = torch.randperm(n, generator=g)
    a, b = feats[perm[:half]], feats[perm[half : 2 * half]]
    # subsets of half the set size: subsets as large as the sets would all be the same (std 0)
    k_mean, k_std = kid(a, b, num_subsets=args.kid_subsets, subset_size=half // 2, seed=args.seed)
    result["halves"] = {"n": half, "fid": float(fid(a, b)), "kid_mean": float(k_mean), "kid_std": float(k_std)}
    print(f"two halves ({half} vs {half}): FID {result['halves']['fid']:.3f}, KID {k_mean:.5f} ± {k_std:.5f}")

    for name, levels, corrupt in (
        ("noise", [float(s) for s in args.noise.split(",")], lambda x, s: x + s * torch.randn(x.shape, generator=g)),
        ("blur", [float(s) for s in args.blur.split(",")], blur),
    ):
        rows = []
        for level in levels:
            f = extractor(corrupt(curve, level).clamp(0.0, 1.0))["pool"]
            km, ks = kid(curve_feats, f, num_subsets=args.kid_subsets, subset_size=curve.shape[0] // 2, seed=args.seed)
            rows.append(
                {"level": level, "fid": float(fid(curve_feats, f)), "kid_mean": float(km), "kid_std": float(ks)}
            )
            print(f"{name} {level:g}: FID {rows[-1]['fid']:.3f}, KID {km:.5f} ± {ks:.5f}", flush=True)
        fids = [r["fid"] for r in rows]
        monotonic = all(x < y for x, y in zip(fids, fids[1:]))
        result[name] = {"rows": rows, "fid_monotonic": monotonic}
        print(f"{name}: FID monotonic in the level: {monotonic}")

    if args.time_monai:
        t0 = time.perf_counter()
        ours = fid(a, b, method="low_rank")
        t_ours = time.perf_counter() - t0
        t0 = time.perf_counter()
        theirs = FIDMetric()(b.double(), a.double())
        t_monai = time.perf_counter() - t0
        result["timing"] = {"low_rank_s": t_ours, "monai_s": t_monai, "low_rank": float(ours), "monai": float(theirs)}
        print(
            f"fid low-rank {t_ours:.3f} s vs MONAI FIDMetric {t_monai:.2f} s (ratio {t_monai / t_ours:.0f}x); "
            f"values {float(ours):.4f} vs {float(theirs):.4f}"
        )
    if args.json:
        args.json.write_text(json.dumps(result, indent=2))
    return result


if __name__ == "__main__":
    main()
