"""Whole-brain grids of the 3D bundle: peak memory and time of a stage-1 step, a stage-2 step and a sampled sequence.

The grids are the 3D bundle's (``bundles/igg_brain_mri_3d/configs``), each on the embedded MNI template in the
box its configuration simulates in:

- ``64``: ``train.json`` alone, the whole 208 mm template at 64^3 (3.25 mm voxels); the baseline of the ratios;
- ``2mm``: ``train.json`` + ``grid_2mm.json``, 96 x 128 x 96 at 2 mm, a brain-centred box zero-padded beyond the
  template (:func:`~monai_igg.data.template.brain_box`);
- ``1p5mm``: ``train.json`` + ``grid_1p5mm.json``, 128 x 160 x 128 at 1.5 mm.

Another grid can be given as ``AxBxC@MM`` (voxels and voxel size in mm, a brain-centred box, stage 1 with the
``2mm`` overlay's settings). Each part runs with the configuration's networks, batch 1:

- **stage 1**: one training iteration of the ``"joint"`` stage (the heaviest of the schedule) the way the bundle's
  trainer runs it: the config's ``train#inferer`` (:class:`~monai_igg.engines.stage1.Stage1Inferer` with its
  ``shooting_method`` and ``flow_downsample``) and ``train#loss_function``
  (:class:`~monai_igg.losses.Stage1Loss`), backward, AdamW step; the pair is the template and a geodesic
  deformation of it (``benchmarks/large_3d.py``'s pair);
- **stage 2**: one training iteration of the config's latent diffusion UNet on a latent geodesic of the grid's
  latent shape (:class:`~monai_igg.engines.stage2.IGGDiffusionInferer`, MSE on the ``v`` target, Adam step);
- **sampling**: one sequence, ``--steps`` DDIM steps then decode, flow, warp and DetJac
  (:class:`~monai_igg.engines.sampler.IGGSampler`).

Each (grid, part) runs in a fresh subprocess. Peak memory is the peak resident set of the timed iterations
(``VmHWM``, reset after the set-up and the warm-up where Linux allows it, else ``ru_maxrss`` of the whole process;
it includes the interpreter and its libraries, printed as the base) on CPU, and ``torch.cuda.max_memory_allocated``
(reset likewise; the models, optimiser state and inputs are counted) on CUDA. The time is the best of
``--repeats`` iterations after a warm-up one. The parent prints a table with the ratios against the first grid
(``64`` by default) measured in the same run. Examples::

    python benchmarks/whole_brain_grids.py --threads 1 --repeats 1
    python benchmarks/whole_brain_grids.py --device cuda --grids 64 2mm 1p5mm
"""

from __future__ import annotations

import argparse
import json
import re
import resource
import subprocess
import sys
import time
from pathlib import Path

import torch

CONFIGS = Path(__file__).resolve().parents[1] / "bundles" / "igg_brain_mri_3d" / "configs"
#: grid name -> overlay on train.json (None: train.json alone)
GRIDS = {"64": None, "2mm": "grid_2mm.json", "1p5mm": "grid_1p5mm.json"}
PARTS = ("stage1", "stage2", "sampling")
_CUSTOM = re.compile(r"^(\d+)x(\d+)x(\d+)@([0-9.]+)$")


def grid_parser(grid: str):
    """The 3D bundle's ``train.json`` with the overlay of ``grid`` (a name of :data:`GRIDS` or ``AxBxC@MM``)."""
    from monai.bundle import ConfigParser

    custom = _CUSTOM.match(grid)
    if grid not in GRIDS and not custom:
        raise ValueError(f"unknown grid {grid!r}: use one of {list(GRIDS)} or AxBxC@MM (e.g. 96x112x96@2).")
    files = [str(CONFIGS / "train.json")]
    overlay = GRIDS.get(grid, "grid_2mm.json")
    if overlay:
        files.append(str(CONFIGS / overlay))
    parser = ConfigParser()
    parser.read_config(files)
    parser.update({"bundle_root": str(CONFIGS.parent), "text_encoder_name": "none"})
    if custom:
        parser.update({"image_shape": [int(custom[i]) for i in (1, 2, 3)], "voxel_mm": float(custom[4])})
    return parser


def grid_summary(parser) -> dict:
    sim = parser.get_parsed_content("simulation")
    tr = parser.get_parsed_content("autoencoder_training")
    shape = [int(n) for n in parser.get_parsed_content("image_shape")]
    fov = sim.get("field_of_view_mm")
    voxel = [round(f / n, 3) for f, n in zip(fov, shape)] if fov else [round(208.0 / n, 3) for n in shape]
    return {"shape": shape, "voxel_mm": voxel, "field_of_view_mm": fov, "box_centre": sim.get("box_centre"),
            "shooting_method": tr["shooting_method"], "flow_downsample": int(tr["flow_downsample"])}


def _template(parser, device) -> torch.Tensor:
    """The template ``(1, 1, *S)`` in the box the configuration simulates in."""
    from monai_igg.data.template import load_template

    sim = parser.get_parsed_content("simulation")
    shape = [int(n) for n in parser.get_parsed_content("image_shape")]
    img = load_template(3, shape, keys=("image",), field_of_view_mm=sim.get("field_of_view_mm"),
                        box_centre=sim.get("box_centre", "ventricles"))["image"]
    return img.as_tensor()[None].float().to(device)


def _pair(parser, device):
    """Source (the template) and a target deformed by a geodesic of at most ``max(S) / 32`` voxels."""
    from monai_igg.geodesic import FluidMetric, integrate, shoot, warp

    src = _template(parser, device)
    shape = tuple(src.shape[2:])
    metric = FluidMetric(3.0, 1.0, 3.0)
    v0 = metric.random_velocity(1, shape, max_displacement=max(shape) / 32,
                                generator=torch.Generator().manual_seed(0)).to(device)
    with torch.no_grad():
        _, phi_inv = integrate(shoot(v0, metric, num_steps=8))
        tgt = warp(src, phi_inv[:, -1])
    return src, tgt


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _reset_peak(device: torch.device) -> bool:
    """Start the peak-memory count of the measured iterations; False where only the process's peak is known."""
    if device.type == "cuda":
        torch.cuda.synchronize(device)
        torch.cuda.reset_peak_memory_stats(device)
        return True
    try:
        with open("/proc/self/clear_refs", "w") as f:  # "5" resets VmHWM, the peak resident set (Linux)
            f.write("5")
        return True
    except OSError:
        return False


def _rss_gb(field: str = "VmRSS") -> float | None:
    """The process's resident set (``VmRSS``) or its peak (``VmHWM``) in GB, None where ``/proc`` lacks it."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith(field + ":"):
                return int(line.split()[1]) / 1024**2
    except OSError:
        pass
    return None


def _peak_gb(device: torch.device) -> float:
    if device.type == "cuda":
        return torch.cuda.max_memory_allocated(device) / 1024**3
    peak = _rss_gb("VmHWM")
    return peak if peak is not None else resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024**2


def _timed(step, repeats: int, device: torch.device) -> dict:
    """One warm-up call of ``step`` (FFT plans, symbols, allocator), then the best of ``repeats`` timed calls."""
    step()
    _sync(device)
    own_peak = _reset_peak(device)
    times = []
    for _ in range(max(1, repeats)):
        start = time.perf_counter()
        out = step()
        _sync(device)
        times.append(time.perf_counter() - start)
    return {"time_s": min(times), "peak_gb": _peak_gb(device), "peak_of_step": own_peak, **(out or {})}


def stage1_step(parser, device: torch.device, batch: int = 1):
    """A stage-1 ``"joint"`` training iteration of the configuration on ``batch`` pairs, as a callable, and facts
    of it."""
    from monai_igg.engines.stage1_schedule import set_stage_grads

    torch.manual_seed(0)
    ae = parser.get_parsed_content("train#network_def").to(device)
    loss_fn = parser.get_parsed_content("train#loss_function")
    inferer = parser.get_parsed_content("train#inferer")
    tr = parser.get_parsed_content("autoencoder_training")
    opt = torch.optim.AdamW(ae.parameters(), lr=float(tr["lr"]), weight_decay=float(tr["weight_decay"]))
    set_stage_grads(ae, "joint")
    src, tgt = (x.expand(batch, *x.shape[1:]).contiguous() for x in _pair(parser, device))

    def step():
        out = inferer(src, ae, tgt, stage="joint")
        terms = loss_fn.terms(out, tgt, stage="joint")
        opt.zero_grad(set_to_none=True)
        terms["loss"].mean().backward()
        opt.step()
        return {"loss": float(terms["loss"].detach().mean())}

    return step, {"band_modes": list(ae.band_modes(tuple(src.shape[2:])))}


def _diffusion(parser, device: torch.device):
    """The configuration's autoencoder and its stage-2 UNet for the grid's latents (``diffusion#network_def``
    reads the trained autoencoder's file; this builds the same network from ``train#network_def``)."""
    from monai_igg.networks.diffusion import LatentGeodesicDiffusion

    torch.manual_seed(0)
    ae = parser.get_parsed_content("train#network_def").to(device)
    shape = [int(n) for n in parser.get_parsed_content("image_shape")]
    dcfg = parser.get_parsed_content("diffusion_config")
    latent = ae.latent_shape(shape)
    net = LatentGeodesicDiffusion(spatial_dims=3, latent_channels=latent[0], num_frames=ae.num_steps + 1,
                                  latent_shape=latent[1:], image_shape=shape, image_channels=1,
                                  text_embed_dim=384, **dcfg).to(device)
    return ae, net, dcfg, latent


def stage2_step(parser, device: torch.device, batch: int = 1):
    """A stage-2 training iteration of the configuration's UNet on ``batch`` latent geodesics, as a callable, and
    facts of it."""
    from monai_igg.engines.stage2 import IGGDiffusionInferer
    from monai_igg.networks.schedulers import build_scheduler
    from monai_igg.networks.text import TextEmbedding

    ae, net, dcfg, latent = _diffusion(parser, device)
    net.train()
    sched = build_scheduler("ddpm", dcfg["num_train_timesteps"], dcfg["schedule"],
                            prediction_type=dcfg["prediction_type"])
    sched.to(device)
    inferer = IGGDiffusionInferer(sched)
    g = torch.Generator().manual_seed(0)
    z = torch.randn(batch, ae.num_steps + 1, *latent, generator=g).to(device)
    template = _template(parser, device).expand(batch, -1, -1, -1, -1).contiguous()
    text = TextEmbedding(torch.randn(batch, 8, 384, generator=g).to(device), torch.ones(batch, 8, dtype=torch.bool,
                         device=device), torch.randn(batch, 384, generator=g).to(device))
    tr = parser.get_parsed_content("diffusion_training")
    opt = torch.optim.Adam(net.parameters(), lr=float(tr["lr"]), weight_decay=float(tr["weight_decay"]))
    loss_fn = torch.nn.MSELoss()

    def step():
        noise = torch.randn(z.shape, generator=g).to(device)
        t = torch.randint(0, dcfg["num_train_timesteps"], (batch,), generator=g).to(device)
        pred = inferer(z, net, noise, t, template=template, text=text)
        loss = loss_fn(pred, sched.get_velocity(z, noise, t))
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        return {"loss": float(loss.detach())}

    return step, {"latent_shape": list(latent), "parameters": sum(p.numel() for p in net.parameters())}


def sampling_step(parser, device: torch.device, steps: int):
    """One sampled sequence (``steps`` DDIM steps, decode, flow, warp, DetJac) as a callable, and facts of it."""
    from monai_igg.engines.sampler import IGGSampler

    ae, net, _, _ = _diffusion(parser, device)
    src = _template(parser, device)[0]
    sampler = IGGSampler(ae.eval(), net.eval(), text_encoder=None, progress=False, clip_latents=None)

    def step():
        with torch.no_grad():
            res = sampler.sample(src, None, None, num_samples=1, num_inference_steps=steps,
                                 generator=torch.Generator(device).manual_seed(0))
        return {"frames": int(res.images.shape[1]), "folding_fraction": float(res.folding_fraction.max())}

    return step, {"ddim_steps": steps}


def build_step(part: str, parser, device: torch.device, steps: int, batch: int = 1):
    """``(step, facts)`` of ``part`` (one of :data:`PARTS`) for the grid of ``parser``; ``batch`` for training."""
    if part == "stage1":
        return stage1_step(parser, device, batch)
    if part == "stage2":
        return stage2_step(parser, device, batch)
    return sampling_step(parser, device, steps)


def child(grid: str, part: str, device: str, threads: int, repeats: int, steps: int, batch: int) -> None:
    torch.set_num_threads(threads)
    dev = torch.device(device)
    parser = grid_parser(grid)
    import monai_igg.engines.sampler  # noqa: F401 (every part's modules are loaded before the base is read)
    import monai_igg.engines.stage1  # noqa: F401
    import monai_igg.engines.stage2  # noqa: F401

    base = _rss_gb() if dev.type == "cpu" else torch.cuda.memory_allocated(dev) / 1024**3
    step, facts = build_step(part, parser, dev, steps, batch)
    out = {**_timed(step, repeats, dev), **facts, "base_gb": base}
    if dev.type == "cpu":
        out["process_peak_gb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024**2
    print("RESULT " + json.dumps(out), flush=True)


def _cell(r: dict | None, base: dict | None) -> str:
    if r is None:
        return "–"
    if "error" in r:
        return "failed"
    text = f"{r['time_s']:.2f} s, {r['peak_gb']:.2f} GB"
    if base is not None and "error" not in base and r is not base:
        text += f" ({r['time_s'] / base['time_s']:.1f}x, {r['peak_gb'] / base['peak_gb']:.1f}x)"
    return text


def main(argv=None) -> list:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--device", default="cpu", help="cpu or cuda[:i]")
    p.add_argument("--threads", type=int, default=2, help="torch CPU threads")
    p.add_argument("--grids", nargs="+", default=list(GRIDS),
                   help=f"grid names {list(GRIDS)} or AxBxC@MM; the first is the baseline of the ratios")
    p.add_argument("--parts", nargs="+", default=list(PARTS), choices=PARTS)
    p.add_argument("--steps", type=int, default=50, help="DDIM steps of the sampled sequence (inference.json: 50)")
    p.add_argument("--batch", type=int, default=1, help="batch size of the training steps")
    p.add_argument("--repeats", type=int, default=2, help="timed iterations after the warm-up one (best is kept)")
    p.add_argument("--timeout", type=float, default=None, help="seconds per (grid, part) before it is stopped")
    p.add_argument("--child", nargs=2, metavar=("GRID", "PART"), help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.child:
        child(args.child[0], args.child[1], args.device, args.threads, args.repeats, args.steps, args.batch)
        return []
    if args.device.startswith("cuda") and not torch.cuda.is_available():
        p.error(f"--device {args.device}: torch sees no CUDA device.")
    summaries = {g: grid_summary(grid_parser(g)) for g in args.grids}  # bad names fail before any run
    rows = []
    for grid in args.grids:
        for part in args.parts:
            cmd = [sys.executable, __file__, "--device", args.device, "--threads", str(args.threads), "--steps",
                   str(args.steps), "--repeats", str(args.repeats), "--batch", str(args.batch), "--child", grid, part]
            try:
                proc = subprocess.run(cmd, capture_output=True, text=True, timeout=args.timeout)
                line = [x for x in proc.stdout.splitlines() if x.startswith("RESULT ")]
                error = None if (proc.returncode == 0 and line) else (proc.stderr.strip()[-400:] or
                                                                      f"exit status {proc.returncode}")
            except subprocess.TimeoutExpired:
                line, error = [], f"stopped after {args.timeout:.0f} s"
            row = {"grid": grid, "part": part, **({"error": error} if error else json.loads(line[0][7:]))}
            rows.append(row)
            print(json.dumps(row), flush=True)
    device = torch.cuda.get_device_name(torch.device(args.device)) if args.device.startswith("cuda") else (
        f"CPU, {args.threads} threads")
    memory = "torch.cuda.max_memory_allocated" if args.device.startswith("cuda") else "peak RSS"
    print(f"\n{device}; each cell: time, {memory} (ratio to {args.grids[0]} in this run); sampling: "
          f"{args.steps} DDIM steps; training batch {args.batch}\n")
    print("| grid | voxels | stage-1 settings | " + " | ".join(
        {"stage1": "stage-1 step", "stage2": "stage-2 step", "sampling": "sampled sequence"}[q]
        for q in args.parts) + " |")
    print("|---" * (3 + len(args.parts)) + "|")
    find = {(r["grid"], r["part"]): r for r in rows}
    for grid in args.grids:
        s = summaries[grid]
        stage1 = s["shooting_method"] + (f" + flow/{s['flow_downsample']}" if s["flow_downsample"] > 1 else "")
        cells = [_cell(find.get((grid, q)), find.get((args.grids[0], q))) for q in args.parts]
        shape = "x".join(map(str, s["shape"]))
        print(f"| {grid} | {shape} at {'x'.join(f'{v:g}' for v in sorted(set(s['voxel_mm'])))} mm | {stage1} | "
              + " | ".join(cells) + " |")
    bases = [r["base_gb"] for r in rows if r.get("base_gb") is not None]
    if bases:
        what = "resident set of the process with its libraries loaded" if args.device == "cpu" else (
            "memory allocated")
        print(f"\nbefore the models and inputs are built, the {what}: {min(bases):.2f}-{max(bases):.2f} GB")
    for r in rows:
        if "error" in r:
            print(f"{r['grid']} {r['part']} failed: {r['error'][-300:]}")
    return rows


if __name__ == "__main__":
    main()
