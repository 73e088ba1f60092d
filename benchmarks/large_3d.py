"""3D at the size users have: time and peak memory of one stage-1 step, one stage-2 step and one sampled sequence.

The 3D bundle's full configuration (``bundles/igg_brain_mri_3d/configs/train.json``: autoencoder latent 20,
downsample 8, T = 7; its stage-2 UNet) on the embedded MNI template resized to ``N^3`` (the MNI 2 mm grid is 104^3;
``--sizes 120`` is it padded to a size whose FFT and downsampling suit), batch 1, ``--threads`` CPU threads.

- **stage 1**: one joint training iteration (the path the trainer runs, :class:`~monai_igg.engines.stage1.
  Stage1Inferer` + :class:`~monai_igg.losses.Stage1Loss`, backward, AdamW step) against a target made by a
  geodesic deformation of the template; once with ``shooting_method="rk4"`` (full-resolution numerical path, the
  baseline) and once with ``"flash"`` (the whole pass on the decoder's band; full resolution only inside the
  flow), and ``"flash-flow2"``: ``"flash"`` with the flow integrated on the grid ``N/2`` (``flow_downsample=2``;
  it holds the decoder's band) and Fourier-interpolated to ``N``. The relative difference of the losses against
  ``"rk4"`` is printed beside the times.
- **stage 2**: one training iteration of the bundle's latent diffusion UNet on a latent geodesic of that size.
- **sampling**: one sequence (25 DDIM steps, decode, flow, warp, DetJac) with :class:`~monai_igg.engines.sampler.
  IGGSampler`.

Each (size, part) runs in a fresh subprocess, so its peak resident memory (``ru_maxrss``) is its own; the parent
prints the table and the flash / rk4 ratios of the same run. Example::

    python benchmarks/large_3d.py --sizes 64 96 128 --threads 2
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time
from pathlib import Path

import torch

BUNDLE = Path(__file__).resolve().parents[1] / "bundles" / "igg_brain_mri_3d" / "configs" / "train.json"


def _configs() -> tuple[dict, dict, dict]:
    cfg = json.loads(BUNDLE.read_text())
    ae = {k: v for k, v in cfg["autoencoder_config"].items()}
    metric = {k: float(v) for k, v in cfg["metric"].items()} if isinstance(cfg.get("metric"), dict) else None
    return ae, cfg["diffusion_config"], {"metric": metric, "num_steps": cfg["num_steps"],
                                         "training": cfg["autoencoder_training"]}


def _pair(size: int):
    from monai_igg.data.template import load_template
    from monai_igg.geodesic import FluidMetric, integrate, shoot, warp

    src = load_template(spatial_dims=3, size=size, keys=("image",))["image"].as_tensor()[None].float()
    metric = FluidMetric(3.0, 1.0, 3.0)
    v0 = metric.random_velocity(1, (size,) * 3, max_displacement=size / 32, generator=torch.Generator().manual_seed(0))
    _, phi_inv = integrate(shoot(v0, metric, num_steps=8))
    return src, warp(src, phi_inv[:, -1]), v0


def flow_error(ae, src, v0, flow_downsample: int) -> dict:
    """The coarse flow against the full one on the pair's own geodesic, taken to the decoder's band: relative
    error of ``phi_1^-1``'s displacement and of the warped source (against its change ``|s o phi^-1 - s|``)."""
    from monai_igg.geodesic import shoot_band, to_band

    size = tuple(src.shape[2:])
    with torch.no_grad():
        cs = shoot_band(to_band(v0, ae.band_modes(size)), ae.metric, size, num_steps=ae.num_steps)
        full = ae.flow(src, cs, final_only=True)
        coarse = ae.flow(src, cs, final_only=True, flow_downsample=flow_downsample)
    rel = lambda a, b: float((a - b).norm() / b.norm())  # noqa: E731
    return {"phi_inv_error": rel(coarse["phi_inv"], full["phi_inv"]),
            "warped_error": float((coarse["warped"] - full["warped"]).norm() / (full["warped"][:, 0] - src).norm()),
            "max_displacement": float(full["phi_inv"].norm(dim=2).max())}


def _autoencoder(size: int):
    from monai_igg.geodesic import FluidMetric
    from monai_igg.networks.autoencoder import NeurEPDiffAutoencoder

    ae_cfg, _, extra = _configs()
    metric = FluidMetric(**extra["metric"]) if extra["metric"] else FluidMetric(3.0, 1.0, 3.0)
    torch.manual_seed(0)
    return NeurEPDiffAutoencoder(spatial_dims=3, in_channels=1, num_steps=int(extra["num_steps"]), metric=metric,
                                 **ae_cfg), extra


#: stage-1 variants: name -> (shooting_method, flow_downsample)
STAGE1_VARIANTS = {"rk4": ("rk4", 1), "flash": ("flash", 1), "flash-flow2": ("flash", 2)}


def run_stage1(size: int, variant: str) -> dict:
    from monai_igg.engines.stage1 import Stage1Inferer
    from monai_igg.losses import Stage1Loss

    method, flow_downsample = STAGE1_VARIANTS[variant]

    ae, extra = _autoencoder(size)
    tr = extra["training"]
    src, tgt, v0 = _pair(size)
    loss_fn = Stage1Loss(ae.metric, sigma=float(tr.get("sigma", 0.05)), eta=float(tr.get("eta", 100.0)),
                         geodesic_method=method)
    inferer = Stage1Inferer(method, flow_downsample=flow_downsample)
    opt = torch.optim.AdamW(ae.parameters(), lr=1e-4)
    times = []
    for _ in range(3):  # the first iteration also builds FFT plans and symbols; the best of the other two
        start = time.perf_counter()
        out = inferer(src, ae, tgt, stage="joint")
        terms = loss_fn.terms(out, tgt, stage="joint")
        opt.zero_grad()
        terms["loss"].mean().backward()
        opt.step()
        times.append(time.perf_counter() - start)
        loss = float(terms["loss"].detach().mean())
    out = {"time_s": min(times[1:]), "loss": loss, "modes": list(ae.band_modes((size,) * 3))}
    if flow_downsample > 1:
        out.update(flow_error(ae, src, v0, flow_downsample))
    return out


def _diffusion(size: int):
    """The autoencoder, the bundle's stage-2 UNet for its latents of ``size^3`` images, and its config."""
    from monai_igg.networks.diffusion import LatentGeodesicDiffusion

    ae, _ = _autoencoder(size)
    _, dcfg, _ = _configs()
    latent = ae.latent_shape((size,) * 3)
    net = LatentGeodesicDiffusion(spatial_dims=3, latent_channels=latent[0], num_frames=ae.num_steps + 1,
                                  latent_shape=latent[1:], image_shape=(size,) * 3, image_channels=1,
                                  text_embed_dim=384, **dcfg)
    return ae, net, dcfg, latent


def run_stage2(size: int) -> dict:
    from monai_igg.networks.schedulers import build_scheduler
    from monai_igg.networks.text import TextEmbedding

    ae, net, dcfg, latent = _diffusion(size)
    sched = build_scheduler("ddpm", dcfg["num_train_timesteps"], dcfg["schedule"],
                            prediction_type=dcfg["prediction_type"])
    g = torch.Generator().manual_seed(0)
    z = torch.randn(1, ae.num_steps + 1, *latent, generator=g)
    template = torch.rand(1, 1, size, size, size, generator=g)
    text = TextEmbedding(torch.randn(1, 8, 384, generator=g), torch.ones(1, 8, dtype=torch.bool),
                         torch.randn(1, 384, generator=g))
    opt = torch.optim.Adam(net.parameters(), lr=1e-4)
    times = []
    for _ in range(2):
        start = time.perf_counter()
        noise = torch.randn(z.shape, generator=g)
        t = torch.randint(0, dcfg["num_train_timesteps"], (1,), generator=g)
        pred = net(sched.add_noise(z, noise, t), t, template=template, text=text)
        loss = (pred - sched.get_velocity(z, noise, t)).square().mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        times.append(time.perf_counter() - start)
    return {"time_s": times[-1], "parameters": sum(p.numel() for p in net.parameters())}


def run_sampling(size: int) -> dict:
    from monai_igg.engines.sampler import IGGSampler

    ae, net, _, _ = _diffusion(size)
    src, _, _ = _pair(size)
    sampler = IGGSampler(ae.eval(), net.eval(), text_encoder=None, progress=False, clip_latents=None)
    start = time.perf_counter()
    res = sampler.sample(src, None, None, num_samples=1, num_inference_steps=25,
                         generator=torch.Generator().manual_seed(0))
    return {"time_s": time.perf_counter() - start, "frames": int(res.images.shape[1])}


def child(part: str, size: int, method: str, threads: int) -> None:
    torch.set_num_threads(threads)
    with torch.no_grad() if part == "sampling" else torch.enable_grad():
        out = {"stage1": lambda: run_stage1(size, method), "stage2": lambda: run_stage2(size),
               "sampling": lambda: run_sampling(size)}[part]()
    out["peak_rss_gb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024**2
    print("RESULT " + json.dumps(out))


def main(argv=None) -> list:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--sizes", type=int, nargs="+", default=[64, 96, 128])
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--parts", nargs="+", default=["stage1", "stage2", "sampling"])
    p.add_argument("--child", nargs=3, metavar=("PART", "SIZE", "METHOD"), help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.child:
        child(args.child[0], int(args.child[1]), args.child[2], args.threads)
        return []
    rows = []
    for size in args.sizes:
        for part in args.parts:
            for method in (tuple(STAGE1_VARIANTS) if part == "stage1" else ("-",)):
                cmd = [sys.executable, __file__, "--threads", str(args.threads), "--child", part, str(size), method]
                proc = subprocess.run(cmd, capture_output=True, text=True)
                line = [x for x in proc.stdout.splitlines() if x.startswith("RESULT ")]
                if proc.returncode or not line:
                    row = {"size": size, "part": part, "method": method, "error": proc.stderr.strip()[-400:]}
                else:
                    row = {"size": size, "part": part, "method": method, **json.loads(line[0][7:])}
                rows.append(row)
                print(json.dumps(row), flush=True)
    print("\n| grid | part | method | time (s) | peak RSS (GB) |\n|---|---|---|---|---|")
    for r in rows:
        if "error" in r:
            print(f"| {r['size']}^3 | {r['part']} | {r['method']} | failed: {r['error'][-120:]} | |")
        else:
            print(f"| {r['size']}^3 | {r['part']} | {r['method']} | {r['time_s']:.2f} | {r['peak_rss_gb']:.2f} |")
    for size in args.sizes:
        s1 = {r["method"]: r for r in rows if r["size"] == size and r["part"] == "stage1" and "error" not in r}
        for name in [m for m in STAGE1_VARIANTS if m != "rk4"]:
            if {"rk4", name} <= set(s1):
                a, b = s1["rk4"], s1[name]
                print(f"{size}^3 stage 1: {name} / rk4 time {b['time_s'] / a['time_s']:.2f}x, peak memory "
                      f"{b['peak_rss_gb'] / a['peak_rss_gb']:.2f}x, loss difference "
                      f"{abs(b['loss'] - a['loss']) / abs(a['loss']):.2e} (relative; at the initialisation, whose "
                      f"velocities are near zero), band modes {b['modes']}")
                if "phi_inv_error" in b:
                    print(f"  its coarse flow against the full one on the pair's geodesic (max |u| "
                          f"{b['max_displacement']:.2f} voxels): phi_1^-1 {b['phi_inv_error']:.2%}, warped source "
                          f"{b['warped_error']:.2%} of its change")
    return rows


if __name__ == "__main__":
    main()
