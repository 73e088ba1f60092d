"""NeurEPDiff (IGG stage 1) benchmark: accuracy on held-out pairs and speed vs numerical shooting.

1. Simulates (or reuses) the embedded 2D brain cohort (``monai_igg.data.simulate_brain_cohort``:
   MNI-template subjects, follow-ups along known geodesics) and uses its subject-level splits.
2. Trains the autoencoder with the staged schedule (``--schedule``; encoder/decoder, propagator,
   joint, propagator by default) on the training split (CPU-feasible sizes by default),
   validating on the validation split. ``--data synthetic`` replaces the follow-ups by random
   geodesic deformations of the baseline scans (larger, more nonlinear paths).
3. On the *test* split prints per time step: the relative L2 error of the learned velocities vs
   the EPDiff geodesic shot from the decoded v0 (and, for scale, the error of the stationary
   path v_t = v0), the SSIM of the warped source vs the target along the learned path (and of
   the unregistered pair and of the numerical path), and the folding fraction.
4. Times the latent geodesic from ``z0`` (propagate + decode, on the decoder's band and at full resolution)
   against decode + numerical shooting of the same ``v0`` (full-resolution RK4 and Euler, FLASH on the band,
   same T) at 128^2 batch 32, 64^3 and 128^3 batch 1, in the same process on the same device, and prints the
   ratios; for the default decoder and two lighter ones (channels 8, 16, 32; and also without the extra stride-1
   blocks, ``blocks_per_level=0``). ``--channels`` / ``--blocks-per-level`` train such a decoder in step 2. For each
   decoder it also counts the multiply-accumulates of its convolutions over the T + 1 decodes and times them alone:
   their sum is a floor of the latent path's time, and RK4's time over it the most the latent path can gain.
5. With the shipped autoencoders of the 2D and 3D brain bundles (``--accuracy-bundles``), on their quick
   cohorts' held-out pairs: the per-step error of the latent path and of FLASH against full-resolution RK4.

Example::

    python benchmarks/neurepdiff.py --out /tmp/neurepdiff --threads 1   # full CPU run (~5-8 minutes)
    python benchmarks/neurepdiff.py --timing-only --device cuda       # speed table only
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

import torch
from monai.data import DataLoader
from monai.metrics import SSIMMetric

from monai_igg.data.datalist import load_longitudinal_datalist
from monai_igg.data.io import load_image
from monai_igg.data.simulate import simulate_brain_cohort
from monai_igg.engines.stage1 import train_autoencoder
from monai_igg.geodesic import FLASH_MODEL_DERIVATIVE, FluidMetric, integrate, shoot, warp
from monai_igg.metrics.geodesic_error import geodesic_errors
from monai_igg.metrics.plot import plot_geodesic_errors
from monai_igg.metrics.topology import folding_fraction
from monai_igg.networks.autoencoder import NeurEPDiffAutoencoder


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--out", default="/tmp/monai_igg_neurepdiff_bench", help="output / cache folder")
    p.add_argument("--size", type=int, default=64, help="2D training image size")
    p.add_argument("--subjects", type=int, default=60, help="simulated subjects (80/10/10 split)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--data", choices=("cohort", "synthetic"), default="cohort",
                   help="cohort: the simulated longitudinal pairs; synthetic: the cohort's baseline scans deformed "
                        "along random geodesics of --synthetic-displacement voxels (stronger EPDiff nonlinearity)")
    p.add_argument("--synthetic-displacement", type=float, default=4.0)
    p.add_argument("--downsample", type=int, default=4)
    p.add_argument("--latent-channels", type=int, default=20)
    p.add_argument("--fno-modes", type=int, default=8)
    p.add_argument("--fno-width", type=int, default=20)
    p.add_argument("--fno-layers", type=int, default=4)
    p.add_argument("--channels", type=int, nargs="+", default=None, help="encoder/decoder channels per level")
    p.add_argument("--blocks-per-level", type=int, default=1,
                   help="stride-1 convolution blocks per level of the encoder and decoder")
    p.add_argument("--num-steps", type=int, default=7)
    # The paper alternates encoder/decoder and propagator training and ends jointly; with a CPU budget of
    # a few hundred iterations a last short propagator stage re-fits G to the encoder/decoder moved by
    # the joint stage (otherwise the learned path lags behind them: measured 3.0 % vs 0.9 % error at t = 1).
    p.add_argument("--schedule", default="autoencoder:25,propagator:30,joint:10,propagator:10",
                   help="stage:epochs list, e.g. autoencoder:25,propagator:30,joint:20")
    p.add_argument("--batch-size", type=int, default=16)
    p.add_argument("--lr", type=float, default=2e-3)
    p.add_argument("--weight-decay", type=float, default=1e-4)
    p.add_argument("--sigma", type=float, default=0.03)
    p.add_argument("--eta", type=float, default=100.0)
    p.add_argument("--relative-weight", type=float, default=0.0)
    p.add_argument("--shooting-method", default="rk4")
    p.add_argument("--val-interval", type=int, default=10)
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--threads", type=int, default=0, help="torch.set_num_threads (0: leave)")
    p.add_argument("--timing-only", action="store_true", help="skip training and accuracy")
    p.add_argument("--timing-repeats", type=int, default=3)
    p.add_argument("--no-3d-timing", action="store_true")
    p.add_argument("--no-128-timing", action="store_true", help="skip the 128^3 case of the speed table")
    p.add_argument("--accuracy-bundles", nargs="*", default=["igg_brain_mri", "igg_brain_mri_3d"],
                   help="bundles whose shipped autoencoders give the per-step error on held-out pairs")
    return p.parse_args(argv)


def load_split(datalist: Path, key: str) -> dict:
    entries = load_longitudinal_datalist(datalist, data_list_key=key)
    src = torch.stack([load_image(e["source"]).as_tensor() for e in entries])
    tgt = torch.stack([load_image(e["target"]).as_tensor() for e in entries])
    return {"source": src, "target": tgt, "entries": entries}


def as_items(split: dict) -> list:
    return [{"source": s, "target": t} for s, t in zip(split["source"], split["target"])]


def _sync(device):
    if torch.device(device).type == "cuda":
        torch.cuda.synchronize()


def timeit(fn, device, repeats: int) -> float:
    with torch.no_grad():
        fn()  # warm-up (cuFFT plans, allocator, lazy init)
        _sync(device)
        best = math.inf
        for _ in range(repeats):
            t0 = time.perf_counter()
            fn()
            _sync(device)
            best = min(best, time.perf_counter() - t0)
    return best


def decoder_floor(ae: NeurEPDiffAutoencoder, z: torch.Tensor, device, repeats: int) -> dict:
    """What the decoder's convolutions alone cost on the latents ``z`` ``(N, C, *s)`` (every time point of a path).

    Counts their multiply-accumulates (a convolution: output elements x input channels per group x kernel size; a
    transposed one: input elements x output channels per group x kernel size) and times each one alone on its own
    input (its circular padding included). The sum is what decoding costs before any activation, band transform or
    propagator step: a floor of the latent path's time for this decoder, and ``rk4 / floor`` the most that the latent
    path can gain over shooting with it."""
    layers: list = []

    def hook(module, inputs, output):
        x = inputs[0]
        per_group = module.out_channels if module.transposed else module.in_channels
        elements = x.numel() if module.transposed else output.numel()
        layers.append((elements * per_group // module.groups * math.prod(module.kernel_size), module, x))

    handles = [m.register_forward_hook(hook) for m in ae.decoder.modules()
               if isinstance(m, torch.nn.modules.conv._ConvNd)]
    try:
        with torch.no_grad():
            ae.decoder.features(z)
    finally:
        for h in handles:
            h.remove()
    macs = sum(n for n, _, _ in layers)
    floor = sum(timeit(lambda module=module, x=x: module(x), device, repeats) for _, module, x in layers)
    return {"decoder_gmac": macs / 1e9, "conv_gmac_per_s": macs / floor / 1e9, "decode_floor_s": floor}


def speed_table(cfg: dict, device, repeats: int, with_3d: bool, with_128: bool = True) -> list:
    """The latent geodesic from ``z0`` (what sampling does: stage 2 gives ``z0``) against shooting the decoded
    ``v0``: ``propagate + decode`` on the decoder's band (:meth:`NeurEPDiffAutoencoder.decode` ``(band=True)``) and at
    full resolution, against ``decode + shoot`` by full-resolution RK4 and Euler and by FLASH on the same band
    (:func:`~monai_igg.geodesic.shoot_band`). Weights are a fresh model's (the cost does not depend on them)."""
    from monai_igg.geodesic import shoot_band

    rows = []
    cases = [(2, (128, 128), 32)] + ([(3, (64, 64, 64), 1)] if with_3d else [])
    cases += [(3, (128, 128, 128), 1)] if with_3d and with_128 else []
    for spatial_dims, shape, batch in cases:
        ae = NeurEPDiffAutoencoder.from_config({**cfg, "spatial_dims": spatial_dims}).to(device).eval()
        g = torch.Generator().manual_seed(0)
        z0 = torch.randn(batch, *ae.latent_shape(shape), generator=g).to(device) * 0.1
        t = ae.num_steps

        def latent_band(ae=ae, z0=z0):
            return ae.decode(ae.propagate(z0), band=True)

        def latent_full(ae=ae, z0=z0):
            return ae.decode(ae.propagate(z0))

        def rk4(ae=ae, z0=z0, t=t):
            return shoot(ae.decode(z0), ae.metric, num_steps=t, method="rk4")

        def euler(ae=ae, z0=z0, t=t):
            return shoot(ae.decode(z0), ae.metric, num_steps=t, method="euler")

        def flash(ae=ae, z0=z0, shape=shape, t=t):
            return shoot_band(ae.decode(z0, band=True), ae.metric, shape, num_steps=t,
                              derivative=FLASH_MODEL_DERIVATIVE)

        row = {"case": f"{spatial_dims}D {'x'.join(map(str, shape))} batch {batch}",
               "band_modes": list(ae.band_modes(shape))}
        for name, fn in (("latent_band", latent_band), ("latent_full", latent_full), ("rk4", rk4),
                         ("euler", euler), ("flash", flash)):
            row[f"{name}_s"] = timeit(fn, device, repeats)
        for name in ("rk4", "euler", "flash", "latent_full"):
            row[f"{name}_over_latent_band"] = row[f"{name}_s"] / row["latent_band_s"]
        with torch.no_grad():
            z = ae.propagate(z0).flatten(0, 1)
        row.update(decoder_floor(ae, z, device, repeats))
        row["rk4_over_floor"] = row["rk4_s"] / row["decode_floor_s"]
        rows.append(row)
    return rows


@torch.no_grad()
def bundle_accuracy(bundle: str, cache: Path, device) -> dict:
    """Per-step relative L2 error, on the held-out pairs of a bundle's quick cohort and with its shipped
    autoencoder, of the latent path against full-resolution RK4 shot from the same decoded ``v0``, and of FLASH
    on the decoder's band against the same RK4 (the accuracy side of :func:`speed_table`)."""
    from monai.bundle import ConfigParser

    from monai_igg.engines.bundle import simulated_dataset_dir
    from monai_igg.engines.stage1 import load_autoencoder
    from monai_igg.geodesic import shoot_band

    root = Path(__file__).resolve().parents[1] / "bundles" / bundle
    parser = ConfigParser()
    parser.read_config([str(root / "configs" / "inference.json"), str(root / "configs" / "quick.json")])
    parser["bundle_root"] = str(root)
    sim = dict(parser.get_parsed_content("simulation"))
    task = parser["task"]
    datalist = Path(simulated_dataset_dir(cache / bundle, task=task, **sim)) / "datalist.json"
    test = load_split(datalist, "test")
    ae = load_autoencoder(root / "models" / "model_autoencoder.pt", map_location=device).eval()
    lat, fl = [], []
    for i in range(0, len(test["source"]), 8):
        s, f = test["source"][i : i + 8].to(device), test["target"][i : i + 8].to(device)
        z0 = ae.encode(s, f)
        c = ae.decode(ae.propagate(z0), band=True)
        v0 = ae.decode(z0)
        ref = shoot(v0, ae.metric, num_steps=ae.num_steps, method="rk4")
        size = tuple(s.shape[2:])
        latent = from_band_path(c, size)
        flash = from_band_path(shoot_band(ae.decode(z0, band=True), ae.metric, size, num_steps=ae.num_steps,
                                          derivative=FLASH_MODEL_DERIVATIVE), size)
        norm = ref.flatten(2).norm(dim=2)
        lat.append((latent - ref).flatten(2).norm(dim=2) / norm)
        fl.append((flash - ref).flatten(2).norm(dim=2) / norm)
    lat_t, fl_t = torch.cat(lat), torch.cat(fl)
    return {"bundle": bundle, "pairs": int(lat_t.shape[0]), "grid": list(test["source"].shape[2:]),
            "band_modes": list(ae.band_modes(test["source"].shape[2:])),
            "latent_vs_rk4_per_step": lat_t.mean(0).tolist(), "latent_vs_rk4_max": float(lat_t[:, 1:].max()),
            "flash_vs_rk4_per_step": fl_t.mean(0).tolist(), "flash_vs_rk4_max": float(fl_t[:, 1:].max())}


def from_band_path(c: torch.Tensor, size) -> torch.Tensor:
    """``(B, T+1, D, *modes)`` band path -> ``(B, T+1, D, *S)``."""
    from monai_igg.geodesic import from_band

    return from_band(c.flatten(0, 1), size).reshape(*c.shape[:3], *size)


@torch.no_grad()
def evaluate(ae: NeurEPDiffAutoencoder, split: dict, device, method: str, batch: int = 16) -> dict:
    ae.eval()
    ssim = SSIMMetric(spatial_dims=ae.spatial_dims, data_range=1.0, win_size=7, reduction="none")
    acc: dict = {k: [] for k in ("rel", "rel_stationary", "mae", "deform", "ssim", "ssim_num", "fold", "fold_num")}
    ssim0 = []
    for i in range(0, len(split["source"]), batch):
        s = split["source"][i : i + batch].to(device)
        f = split["target"][i : i + batch].to(device)
        out = ae(s, f)
        ref = shoot(out["velocities"][:, 0], ae.metric, num_steps=ae.num_steps, method=method)
        errs = geodesic_errors(out["velocities"], ref, pred_phi=out["phi"], pred_phi_inv=out["phi_inv"])
        stationary = out["velocities"][:, :1].expand_as(ref)
        acc["rel"].append(errs["velocity_relative_l2"])
        acc["rel_stationary"].append(geodesic_errors(stationary, ref)["velocity_relative_l2"])
        acc["mae"].append(errs["velocity_mae"])
        acc["deform"].append(errs["deformation_error"])
        phi_num, phi_inv_num = integrate(ref)
        t = out["warped"].shape[1]
        # SSIM of s o phi_t^-1 against the target at every t (the target is the t = 1 image)
        acc["ssim"].append(torch.stack([ssim(out["warped"][:, k], f).reshape(-1) for k in range(t)], 1))
        warped_num = torch.stack([warp(s, phi_inv_num[:, k]) for k in range(t)], 1)
        acc["ssim_num"].append(torch.stack([ssim(warped_num[:, k], f).reshape(-1) for k in range(t)], 1))
        acc["fold"].append(folding_fraction(out["phi"], sequence=True))
        acc["fold_num"].append(folding_fraction(phi_num, sequence=True))
        ssim0.append(ssim(s, f).reshape(-1))
    res = {k: torch.cat(v).cpu() for k, v in acc.items()}
    res["ssim_unregistered"] = torch.cat(ssim0).cpu()
    return res


def main(argv=None) -> dict:
    args = parse_args(argv)
    if args.threads > 0:
        torch.set_num_threads(args.threads)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    device = torch.device(args.device)
    torch.manual_seed(args.seed)
    metric = FluidMetric(alpha=3.0, gamma=1.0, power=3.0)  # the paper's operator, as in the cohort
    cfg = dict(
        spatial_dims=2, in_channels=1, latent_channels=args.latent_channels, downsample=args.downsample,
        num_steps=args.num_steps, metric=metric.config(), fno_modes=args.fno_modes, fno_width=args.fno_width,
        fno_layers=args.fno_layers, channels=args.channels, blocks_per_level=args.blocks_per_level,
    )
    report: dict = {"args": vars(args), "device": str(device)}
    if device.type == "cuda":
        report["device_name"] = torch.cuda.get_device_name(device)
    ae = None
    if not args.timing_only:
        t0 = time.perf_counter()
        datalist = simulate_brain_cohort(out / f"cohort_{args.size}", spatial_dims=2, size=args.size,
                                         num_subjects=args.subjects, seed=args.seed)
        train, val, test = (load_split(datalist, k) for k in ("training", "validation", "test"))
        if args.data == "synthetic":
            g = torch.Generator().manual_seed(args.seed + 1)
            for split in (train, val, test):
                v0 = metric.random_velocity(len(split["source"]), (args.size, args.size), generator=g,
                                            max_displacement=args.synthetic_displacement)
                _, phi_inv = integrate(shoot(v0, metric, num_steps=args.num_steps, method="rk4"))
                split["target"] = warp(split["source"], phi_inv[:, -1])
        sizes = " / ".join(f"{len(x['source'])} {n}" for x, n in ((train, "train"), (val, "val"), (test, "test")))
        print(f"{args.data} pairs: {sizes} at {args.size}^2 ({time.perf_counter() - t0:.0f} s)")
        ae = NeurEPDiffAutoencoder.from_config(cfg)
        n_params = sum(p.numel() for p in ae.parameters())
        print(f"model: {n_params / 1e6:.2f} M parameters, latent {ae.latent_shape((args.size, args.size))}")
        loader = DataLoader(as_items(train), batch_size=args.batch_size, shuffle=True, num_workers=0)
        val_loader = DataLoader(as_items(val), batch_size=args.batch_size, shuffle=False, num_workers=0)
        t0 = time.perf_counter()
        schedule = [(name, int(n)) for name, n in (item.split(":") for item in args.schedule.split(","))]
        n_epochs = sum(n for _, n in schedule)
        trainer = train_autoencoder(
            ae, loader, device=device, schedule=schedule, lr=args.lr, weight_decay=args.weight_decay, sigma=args.sigma,
            eta=args.eta, relative_weight=args.relative_weight, shooting_method=args.shooting_method,
            val_loader=val_loader, val_interval=args.val_interval, checkpoint_dir=out / "checkpoints",
            checkpoint_interval=max(n_epochs // 3, 1), resume=False, progress=False,
        )
        train_s = time.perf_counter() - t0
        print(f"training: {schedule} ({n_epochs} epochs) in {train_s:.0f} s; validation: "
              + ", ".join(f"{k}={v:.4g}" for k, v in trainer.evaluator.state.metrics.items()))
        res = evaluate(ae, test, device, args.shooting_method)
        steps = res["rel"].shape[1]
        print(f"\nheld-out test split ({res['rel'].shape[0]} pairs), mean over pairs, t_k = k/{steps - 1}:")
        header = ("t", "relL2 v", "relL2 v (stationary)", "MAE v", "phi err (vox)", "SSIM", "SSIM (EPDiff)", "fold",
                  "fold (EPDiff)")
        print(" | ".join(f"{h:>10s}" for h in header))
        for k in range(steps):
            keys = ("rel", "rel_stationary", "mae", "deform", "ssim", "ssim_num", "fold", "fold_num")
            vals = [k / (steps - 1)] + [res[name][:, k].mean() for name in keys]
            print(" | ".join(f"{float(v):10.4f}" for v in vals))
        print(f"SSIM of the unregistered pairs: {res['ssim_unregistered'].mean():.4f}; "
              f"max relL2 over steps 1..T: {res['rel'][:, 1:].mean(0).max():.4f}; "
              f"folded voxels (any step, any pair): {int((res['fold'] > 0).sum())}")
        plot = plot_geodesic_errors(
            {"velocity_relative_l2": res["rel"], "velocity_mae": res["mae"], "deformation_error": res["deform"]},
            out / "neurepdiff_errors.png", title="NeurEPDiff vs EPDiff (held-out pairs)",
        )
        print(f"curve: {plot}")
        report.update(
            train_seconds=train_s,
            validation=trainer.evaluator.state.metrics,
            per_step={k: v.mean(0).tolist() for k, v in res.items() if v.ndim == 2},
            ssim_unregistered=float(res["ssim_unregistered"].mean()),
        )
    # the paper's geometry for the timing: 128^2 -> 16^2 latents (downsample 8), 64^3 -> 8^3, 128^3 -> 16^3
    timing = {
        "default channels": {**cfg, "downsample": 8, "channels": None},
        "light channels (8, 16, 32)": {**cfg, "downsample": 8, "channels": [8, 16, 32]},
        "light channels (8, 16, 32), no extra blocks": {**cfg, "downsample": 8, "channels": [8, 16, 32],
                                                        "blocks_per_level": 0},
    }
    report["speed"] = {}
    for name, tcfg in timing.items():
        rows = speed_table(tcfg, device, args.timing_repeats, not args.no_3d_timing, not args.no_128_timing)
        print(f"\nspeed on {device}, {name}, downsample 8, T={args.num_steps} (best of {args.timing_repeats}), "
              "from z0: latent = propagate + decode (band / full resolution), shoot = decode v0 + EPDiff:")
        for r in rows:
            print(f"  {r['case']:>24s} (band {r['band_modes']}): latent band {r['latent_band_s'] * 1e3:8.1f} ms | "
                  f"latent full {r['latent_full_s'] * 1e3:8.1f} ms ({r['latent_full_over_latent_band']:5.1f}x) | "
                  f"rk4 {r['rk4_s'] * 1e3:8.1f} ms ({r['rk4_over_latent_band']:5.1f}x) | "
                  f"euler {r['euler_s'] * 1e3:8.1f} ms ({r['euler_over_latent_band']:5.1f}x) | "
                  f"flash {r['flash_s'] * 1e3:8.1f} ms ({r['flash_over_latent_band']:5.1f}x)\n"
                  f"  {'':>24s} decoder convolutions alone: {r['decoder_gmac']:.2f} GMAC in "
                  f"{r['decode_floor_s'] * 1e3:.1f} ms ({r['conv_gmac_per_s']:.1f} GMAC/s): with this decoder the "
                  f"latent path is at most {r['rk4_over_floor']:.1f}x faster than rk4")
        report["speed"][name] = rows
    if args.accuracy_bundles:
        report["accuracy"] = []
        for bundle in args.accuracy_bundles:
            acc = bundle_accuracy(bundle, out / "bundle_cohorts", device)
            report["accuracy"].append(acc)
            fmt = lambda xs: " ".join(f"{x:.3f}" for x in xs)  # noqa: E731
            print(f"\n{bundle} ({acc['pairs']} held-out pairs at {acc['grid']}, band {acc['band_modes']}), "
                  f"relative L2 against full-resolution RK4 per step t = 0..T:\n  latent path: "
                  f"{fmt(acc['latent_vs_rk4_per_step'])} (max over pairs and steps {acc['latent_vs_rk4_max']:.3f})\n"
                  f"  FLASH:       {fmt(acc['flash_vs_rk4_per_step'])} (max {acc['flash_vs_rk4_max']:.4f})")
    (out / "neurepdiff_report.json").write_text(json.dumps(report, indent=2, default=str))
    return report


if __name__ == "__main__":
    main()
