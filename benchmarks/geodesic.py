"""Speed and memory of the geodesic core, as ratios against an FFT round trip of the same field.

For each case (2D 128^2 batch 32, 3D 64^3 batch 1, 3D 128^3 batch 1) and each shooting method
this prints: ms per ``shoot`` (10 steps), ms per step, the step time divided by the time of
one bare ``rfftn`` + ``irfftn`` round trip of the same field (measured in the same process),
ms per ``integrate``, ``sample_periodic`` (the interpolation of the flow and the warp) by the fused CPU loop against
the ``grid_sample`` path (forward, and forward + backward), and the peak resident memory of the case (each case
runs in its own subprocess, so ``ru_maxrss`` is that case's peak; on CUDA ``max_memory_allocated``).

Band-limited shooting (``method="flash"``) is timed for each ``--modes``: the whole ``shoot`` (band
RK4 plus the one upsampling of all T + 1 steps) and ``shoot_band`` alone (staying in the band), as
speed-ups over full-resolution RK4 of the same ``v0`` in the same process, with the relative error
``|v_1 - v_1^rk4| / |v_1^rk4|`` at t = 1 for ``v0`` itself and for its band-limited part.

    python benchmarks/geodesic.py                 # all cases, CPU, float32
    python benchmarks/geodesic.py --cases 2d      # one case
    python benchmarks/geodesic.py --device cuda
    python benchmarks/geodesic.py --threads 1     # stable figures on a shared / loaded machine
    python benchmarks/geodesic.py --modes 16 32   # FLASH band sizes (modes per axis)
    python benchmarks/geodesic.py --compile       # also euler / rk4 with the torch.compile'd coadjoint
                                                  # (use_compiled_kernels), in the same process
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import resource
import sys
import time

CASES = {
    "2d": ((128, 128), 32),
    "3d64": ((64, 64, 64), 1),
    "3d128": ((128, 128, 128), 1),
}
METHODS = ("euler", "rk4", "lagrangian")


def _timeit(fn, device, repeats):
    import torch

    fn()  # warm-up: plans, symbol caches, allocator
    if device.type == "cuda":
        torch.cuda.synchronize()
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        if device.type == "cuda":
            torch.cuda.synchronize()
        best = min(best, time.perf_counter() - t0)
    return best * 1e3


def _rel(a, b):
    return float((a - b).norm() / b.norm())


def _run_case(name, device_name, repeats, steps, threads, modes_list, queue, compiled=False):
    import torch

    if threads:
        torch.set_num_threads(threads)

    from monai_igg.geodesic import FluidMetric, from_band, integrate, shoot, shoot_band, to_band

    device = torch.device(device_name)
    shape, batch = CASES[name]
    metric = FluidMetric(alpha=3.0, gamma=1.0, power=3)
    g = torch.Generator().manual_seed(0)
    v0 = metric.random_velocity(batch, shape, 3.0, generator=g).to(device)
    dims = tuple(range(2, v0.ndim))
    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    out = {"case": name, "shape": list(shape), "batch": batch, "threads": torch.get_num_threads()}
    with torch.no_grad():
        out["fft_ms"] = _timeit(
            lambda: torch.fft.irfftn(torch.fft.rfftn(v0, dim=dims), s=shape, dim=dims), device, repeats
        )
        for method in METHODS:
            if device.type == "cuda":
                torch.cuda.reset_peak_memory_stats()
            ms = _timeit(lambda m=method: shoot(v0, metric, num_steps=steps, method=m), device, repeats)
            out[method] = {"shoot_ms": ms, "step_ms": ms / steps, "step_over_fft": ms / steps / out["fft_ms"]}
            if device.type == "cuda":
                out[method]["peak_mb"] = torch.cuda.max_memory_allocated() / 2**20
        if compiled:
            from monai_igg.geodesic import epdiff, use_compiled_kernels

            for method in ("euler", "rk4"):
                ref = shoot(v0, metric, num_steps=steps, method=method)  # eager
                use_compiled_kernels(True)  # _timeit's warm-up call compiles
                ms = _timeit(lambda m=method: shoot(v0, metric, num_steps=steps, method=m), device, repeats)
                err = _rel(shoot(v0, metric, num_steps=steps, method=method), ref)
                out[f"{method}_compiled"] = {"shoot_ms": ms, "step_ms": ms / steps, "step_over_fft": ms / steps /
                                             out["fft_ms"], "error": err, "failed": epdiff._COMPILE["failed"]}
                use_compiled_kernels(False)
        vs = shoot(v0, metric, num_steps=steps, method="rk4")
        out["flash"] = []
        for modes in modes_list:
            modes = min([modes, *shape])
            vh = to_band(v0, modes)
            ms = _timeit(lambda mo=modes: shoot(v0, metric, num_steps=steps, method="flash", modes=mo), device, repeats)
            band_ms = _timeit(lambda h=vh: shoot_band(h, metric, shape, num_steps=steps), device, repeats)
            v_band = from_band(vh, shape)
            ref_band = shoot(v_band, metric, num_steps=steps, method="rk4")[:, -1]
            out["flash"].append(
                {
                    "modes": modes,
                    "shoot_ms": ms,
                    "step_over_fft": ms / steps / out["fft_ms"],
                    "band_step_over_fft": band_ms / steps / out["fft_ms"],
                    "speedup": out["rk4"]["shoot_ms"] / ms,
                    "band_speedup": out["rk4"]["shoot_ms"] / band_ms,
                    "error": _rel(shoot(v0, metric, steps, "flash", modes=modes)[:, -1], vs[:, -1]),
                    "error_band_limited_v0": _rel(shoot(v_band, metric, steps, "flash", modes=modes)[:, -1], ref_band),
                }
            )
        out["integrate_ms"] = _timeit(lambda: integrate(vs), device, repeats)
        out["integrate_step_over_fft"] = out["integrate_ms"] / steps / out["fft_ms"]
        out["field_mb"] = v0.numel() * v0.element_size() / 2**20
    out["sampling"] = _sampling(v0, device, repeats)
    if device.type == "cuda":
        out["peak_mb"] = torch.cuda.max_memory_allocated() / 2**20
    else:
        out["peak_mb"] = (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - rss0) / 1024
    queue.put(out)


def _sampling(v0, device, repeats):
    """``sample_periodic`` of ``v0`` at ``id + v0``: the fused CPU loop against the grid_sample path, forward and
    forward + backward (both inputs), in ms; on CUDA only the grid_sample path exists."""
    import torch

    import monai_igg.geodesic.interpolation as interpolation
    from monai_igg.geodesic.interpolation import _identity_grid, sample_periodic

    coords = _identity_grid(tuple(v0.shape[2:]), v0.device, v0.dtype).unsqueeze(0) + v0

    def forward():
        with torch.no_grad():
            sample_periodic(v0, coords)

    def both():
        f, c = v0.clone().requires_grad_(True), coords.clone().requires_grad_(True)
        sample_periodic(f, c).sum().backward()

    fused = interpolation.fused_sample_periodic
    res = {}
    for name, fn in (("grid_sample", lambda f, c: None), ("fused", fused)):
        if name == "fused" and device.type != "cpu":
            continue
        interpolation.fused_sample_periodic = fn
        try:
            res[name] = {"forward_ms": _timeit(forward, device, repeats), "backward_ms": _timeit(both, device, repeats)}
        finally:
            interpolation.fused_sample_periodic = fused
    return res


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--cases", nargs="+", default=list(CASES), choices=list(CASES))
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--steps", type=int, default=10)
    parser.add_argument("--threads", type=int, default=0, help="torch intra-op threads (0: torch default)")
    parser.add_argument("--modes", nargs="+", type=int, default=[16, 32], help="FLASH modes per axis")
    parser.add_argument("--json", help="also write the results to this file")
    parser.add_argument("--compile", action="store_true", help="also time euler / rk4 with use_compiled_kernels()")
    args = parser.parse_args(argv)
    ctx = mp.get_context("spawn")
    results = []
    for name in args.cases:
        q = ctx.Queue()
        p = ctx.Process(
            target=_run_case,
            args=(name, args.device, args.repeats, args.steps, args.threads, args.modes, q, args.compile),
        )
        p.start()
        res = q.get()
        p.join()
        results.append(res)
        shape = "x".join(map(str, res["shape"]))
        print(
            f"\n{name}: {shape} batch {res['batch']} float32 on {args.device} ({res['threads']} threads); "
            f"field {res['field_mb']:.1f} MB; FFT round trip {res['fft_ms']:.2f} ms; "
            f"case peak memory +{res['peak_mb']:.0f} MB"
        )
        print(f"  {'method':<11}{'shoot ms':>10}{'step ms':>10}{'step/FFT':>10}")
        for m in METHODS:
            r = res[m]
            print(f"  {m:<11}{r['shoot_ms']:>10.1f}{r['step_ms']:>10.2f}{r['step_over_fft']:>10.2f}")
        for m in ("euler", "rk4"):
            r = res.get(f"{m}_compiled")
            if r is not None:
                note = "compile failed: eager" if r["failed"] else f"x eager {res[m]['shoot_ms'] / r['shoot_ms']:.2f}"
                print(f"  {m + ' (c)':<11}{r['shoot_ms']:>10.1f}{r['step_ms']:>10.2f}{r['step_over_fft']:>10.2f}"
                      f"   {note}, rel. difference {r['error']:.1e}")
        print(f"  integrate {res['integrate_ms']:>11.1f} ms   per step / FFT {res['integrate_step_over_fft']:.2f}")
        sp = res["sampling"]
        for name, r in sp.items():
            ratio = "" if name == "grid_sample" else (
                f"   x grid_sample {sp['grid_sample']['forward_ms'] / r['forward_ms']:.1f} / "
                f"{sp['grid_sample']['backward_ms'] / r['backward_ms']:.1f}")
            print(f"  sample_periodic ({name:<11}) {r['forward_ms']:7.2f} ms, with backward {r['backward_ms']:7.2f} ms"
                  + ratio)
        print(
            f"  {'flash':<7}{'modes':>6}{'shoot ms':>10}{'step/FFT':>10}{'band step/FFT':>15}"
            f"{'x RK4':>8}{'x RK4 band':>12}{'err t=1':>10}{'err band v0':>13}"
        )
        for r in res["flash"]:
            print(
                f"  {'':<7}{r['modes']:>6}{r['shoot_ms']:>10.1f}{r['step_over_fft']:>10.2f}"
                f"{r['band_step_over_fft']:>15.3f}{r['speedup']:>8.1f}{r['band_speedup']:>12.1f}"
                f"{r['error']:>10.2%}{r['error_band_limited_v0']:>13.2%}"
            )
    if args.json:
        with open(args.json, "w") as f:
            json.dump(results, f, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
