"""Command line of monai-igg.

    python -m monai_igg register SOURCE.nii.gz TARGET.nii.gz --out DIR [--sigma 0.02 ...]
    python -m monai_igg register --demo --out DIR

``register`` runs LDDMM by geodesic shooting (:func:`monai_igg.geodesic.register`) on two images
defined on the same voxel grid (2D or 3D NIfTI) and writes, with the source's affine:
``v0.nii.gz`` (initial velocity, vector components last, voxel units), ``warped.nii.gz``
(source deformed to the target), ``detjac.nii.gz`` (Jacobian determinant of phi_1),
``overview.png`` and ``summary.json``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Sequence

import numpy as np
import torch

__all__ = ["main", "build_parser"]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m monai_igg", description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    reg = sub.add_parser("register", help="LDDMM registration of two NIfTI images by geodesic shooting")
    reg.add_argument("source", nargs="?", help="source / template image (NIfTI, 2D or 3D)")
    reg.add_argument("target", nargs="?", help="target image on the same voxel grid as the source")
    reg.add_argument("--out", required=True, help="output directory (created if missing)")
    reg.add_argument("--demo", action="store_true", help="register the built-in demo pair instead of files")
    reg.add_argument("--demo-size", type=int, default=64, help="size of the demo images (default 64)")
    reg.add_argument("--alpha", type=float, default=3.0, help="metric: weight of the Laplacian (default 3)")
    reg.add_argument("--gamma", type=float, default=1.0, help="metric: weight of the identity (default 1)")
    reg.add_argument("--power", type=float, default=3.0, help="metric: exponent of L (default 3)")
    reg.add_argument("--sigma", type=float, default=0.02, help="image noise level, intensities in [0, 1]")
    reg.add_argument("--num-steps", type=int, default=10, help="time steps of the geodesic")
    reg.add_argument("--method", default="rk4", choices=["euler", "rk4", "lagrangian"], help="shooting method")
    reg.add_argument("--max-iter", type=int, default=150, help="optimiser iterations")
    reg.add_argument("--lr", type=float, default=0.05, help="Adam learning rate on the whitened v0")
    reg.add_argument("--no-normalize", action="store_true", help="keep raw intensities (else joint [0, 1] scaling)")
    reg.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu", help="torch device")
    reg.add_argument("--quiet", action="store_true", help="no progress bar")
    return parser


def _load_nifti(path: str, name: str):
    import nibabel as nib

    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"{name} image not found: {p}")
    try:
        img = nib.load(str(p))
        data = np.asarray(img.get_fdata(dtype=np.float32))
    except Exception as err:  # nibabel raises several types for truncated / corrupt files
        raise ValueError(f"{name} image {p} could not be read as NIfTI: {err}") from err
    # 2D images are often stored as (X, Y, 1): drop trailing singleton axes, keep 2 or 3 dims.
    while data.ndim > 2 and data.shape[-1] == 1:
        data = data[..., 0]
    if data.ndim not in (2, 3):
        raise ValueError(f"{name} image {p} must be 2D or 3D, got shape {data.shape}.")
    if not np.isfinite(data).all():
        raise ValueError(f"{name} image {p} contains {int((~np.isfinite(data)).sum())} NaN/Inf voxels.")
    return data, img.affine


def _save_nifti(array: np.ndarray, affine: np.ndarray, path: Path) -> None:
    import nibabel as nib

    nib.save(nib.Nifti1Image(np.asarray(array, dtype=np.float32), affine), str(path))


def _overview_png(source, target, warped, detjac, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    def mid(x):
        return x if x.ndim == 2 else x[:, :, x.shape[2] // 2]

    panels = [
        ("source", mid(source), "gray"),
        ("target", mid(target), "gray"),
        ("warped source", mid(warped), "gray"),
        ("|target - source|", np.abs(mid(target) - mid(source)), "magma"),
        ("|target - warped|", np.abs(mid(target) - mid(warped)), "magma"),
        ("DetJac(phi_1)", mid(detjac), "coolwarm"),
    ]
    fig, axes = plt.subplots(1, len(panels), figsize=(3 * len(panels), 3.3))
    vmax = max(float(np.abs(mid(target) - mid(source)).max()), 1e-6)
    for ax, (title, img, cmap) in zip(axes, panels):
        kw = {}
        if cmap == "magma":
            kw = {"vmin": 0, "vmax": vmax}
        if cmap == "coolwarm":
            dev = max(float(np.abs(img - 1).max()), 1e-3)
            kw = {"vmin": 1 - dev, "vmax": 1 + dev}
        im = ax.imshow(np.rot90(img), cmap=cmap, **kw)
        ax.set_title(title, fontsize=9)
        ax.axis("off")
        if cmap == "coolwarm":
            fig.colorbar(im, ax=ax, fraction=0.046)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def _run_register(args) -> dict:
    from monai_igg.geodesic import FluidMetric, register

    if args.demo:
        from monai_igg.data import demo_pair

        pair = demo_pair(spatial_dims=2, size=args.demo_size)
        affine = np.asarray(pair["source"].affine, dtype=np.float64)
        source = pair["source"].as_tensor()[0].numpy().astype(np.float32)
        target = pair["target"].as_tensor()[0].numpy().astype(np.float32)
        true_v0 = pair["v0"].numpy()
    else:
        if not args.source or not args.target:
            raise ValueError("give SOURCE and TARGET NIfTI paths, or --demo")
        source, affine = _load_nifti(args.source, "source")
        target, _ = _load_nifti(args.target, "target")
        if source.shape != target.shape:
            raise ValueError(
                f"source {args.source} has shape {source.shape} but target {args.target} has shape {target.shape}; "
                "resample both onto one grid first (e.g. monai_igg.transforms affine alignment)."
            )
    out = Path(args.out)
    try:
        out.mkdir(parents=True, exist_ok=True)
        probe = out / ".write_test"
        probe.write_text("")
        probe.unlink()
    except OSError as err:
        raise PermissionError(f"cannot write to output directory {out}: {err}") from err

    scale_lo, scale_hi = 0.0, 1.0
    if not args.no_normalize:
        both = np.concatenate([source.ravel(), target.ravel()])
        scale_lo, scale_hi = float(both.min()), float(np.percentile(both, 99.5))
        if scale_hi <= scale_lo:
            scale_hi = scale_lo + 1.0
    device = torch.device(args.device)
    src = torch.from_numpy((source - scale_lo) / (scale_hi - scale_lo))[None, None].to(device)
    tgt = torch.from_numpy((target - scale_lo) / (scale_hi - scale_lo))[None, None].to(device)
    metric = FluidMetric(alpha=args.alpha, gamma=args.gamma, power=args.power)
    res = register(
        src,
        tgt,
        metric,
        num_steps=args.num_steps,
        sigma=args.sigma,
        max_iter=args.max_iter,
        method=args.method,
        lr=args.lr,
        progress=not args.quiet,
    )
    v0 = res.v0[0].movedim(0, -1).cpu().numpy()  # (*S, D): NIfTI vector convention, components last
    warped = res.warped[0, 0].cpu().numpy() * (scale_hi - scale_lo) + scale_lo
    detjac = res.detjac[0, 0].cpu().numpy()
    if v0.ndim == 3:  # 2D: NIfTI wants (X, Y, Z=1, D) for a vector image
        v0 = v0[:, :, None, :]
    _save_nifti(v0, affine, out / "v0.nii.gz")
    _save_nifti(warped, affine, out / "warped.nii.gz")
    _save_nifti(detjac, affine, out / "detjac.nii.gz")
    if args.demo:
        _save_nifti(source, affine, out / "source.nii.gz")
        _save_nifti(target, affine, out / "target.nii.gz")
    _overview_png(source, target, warped, detjac, out / "overview.png")
    before = float(((src - tgt) ** 2).sum())
    summary = {
        "source": "demo" if args.demo else str(args.source),
        "target": "demo" if args.demo else str(args.target),
        "shape": list(source.shape),
        "iterations": len(res.loss_history),
        "energy_v0": float(res.energy[0]),
        "image_error_before": before,
        "image_error_after": float(res.image_error[0]),
        "image_error_ratio": float(res.image_error[0]) / max(before, 1e-12),
        "detjac_min": float(detjac.min()),
        "detjac_max": float(detjac.max()),
        "folding_fraction": float((detjac <= 0).mean()),
        "metric": metric.config(),
        "sigma": args.sigma,
        "num_steps": args.num_steps,
        "method": args.method,
    }
    if args.demo:
        est = res.v0[0].cpu().numpy()
        summary["v0_relative_error_vs_ground_truth"] = float(np.linalg.norm(est - true_v0) / np.linalg.norm(true_v0))
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    return summary


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        if args.command == "register":
            summary = _run_register(args)
            print(
                f"registered {summary['source']} -> {summary['target']}: image error x"
                f"{summary['image_error_ratio']:.3f}, DetJac in [{summary['detjac_min']:.3f}, "
                f"{summary['detjac_max']:.3f}], outputs in {args.out}"
            )
    except (ValueError, FileNotFoundError, PermissionError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
