"""monai_igg ``register`` against ANTs SyN and against the previous defaults, on pairs with a known map.

Pairs:

- ``demo_pair`` (the MNI template deformed along a known geodesic): 2D 64^2 and 128^2, 3D 64^3 and
  the MNI 2 mm grid (104^3, behind ``--mni3d``), each with geodesics of 3 and 6 voxels;
- ``bspline``: the 1 mm MNI slice resized to 257 x 221 and deformed by a SimpleITK cubic B-spline
  transform with random control-point displacements (a user's real pair; its displacement field is the
  ground truth of ``phi_1^-1``); ``bspline3d``: the MNI volume at 64^3 deformed the same way (4^3 control points).

Four registrations of each pair, in this process, one thread each (``torch.set_num_threads(1)``,
``ITK_GLOBAL_DEFAULT_NUMBER_OF_THREADS=1``): ``register`` with its defaults (``method="flash"``: trial geodesics on
the unknown's band where it pays), ``register`` with the previous defaults (Adam, 150 iterations, 10 RK4 steps, one
level, every mode: the baseline, printed as ratios), ``register(method="rk4")`` (every trial geodesic at full
resolution; the default's time and ``phi_1^-1`` against it are printed), and ANTs SyN with its defaults (timed:
``ants.registration`` alone).
Printed: wall time, residual ``||warped - target|| / ||source - target||``, min DetJac, folded fraction, and for
monai_igg the mean error of ``phi_1^-1`` against the ground truth (voxels).

    python benchmarks/registration.py                    # 2D demo pairs and the B-spline pair
    python benchmarks/registration.py --cases 3d64       # one case
    python benchmarks/registration.py --mni3d            # adds the 104^3 MNI grid (minutes)
    python benchmarks/registration.py --cases 3d64 --no-rk4 --no-baseline     # the default and ANTs only
    python benchmarks/registration.py --memory 64        # peak RSS of one energy + gradient at 64^3,
                                                         # plain vs checkpointed shooting

ANTs comes from the ``bench`` extra (``pip install monai-igg[bench]``); without it its rows are skipped.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import resource
import sys
import time

os.environ.setdefault("ITK_GLOBAL_DEFAULT_NUMBER_OF_THREADS", "1")

import numpy as np  # noqa: E402
import torch  # noqa: E402

SIGMA = 0.02  # the command line's default, intensities in [0, 1]
CASES = {
    "2d64": (2, 64),
    "2d128": (2, 128),
    "3d64": (3, 64),
    "mni3d": (3, 104),  # the shipped 2 mm grid, 104^3
    "bspline": (2, (257, 221)),
    "bspline3d": (3, (64, 64, 64)),
}


def bspline_pair(shape=(257, 221), mesh=None, displacement=3.0, seed=0):
    """The MNI template at ``shape`` (a slice for 2 axes, the volume for 3) and a random cubic B-spline deformation.

    Args:
        mesh: control-point mesh per axis; None: 8 in 2D, 4 in 3D.

    Returns:
        ``(source, target, phi_inv)``: images ``(1, 1, *S)`` in [0, 1] and the displacement ``(1, D, *S)``
        (voxels, array axis order) with ``target = source o (id + phi_inv)``.
    """
    import SimpleITK as sitk

    from monai_igg.data.template import load_template

    dims = len(shape)
    mesh = (8 if dims == 2 else 4) if mesh is None else mesh
    img = load_template(dims, size=shape, keys=("image",))["image"].as_tensor()[0].numpy().astype(np.float64)
    moving = sitk.GetImageFromArray(img.T.copy())  # SimpleITK indexes (x, y, z): the array axes reversed
    transform = sitk.BSplineTransformInitializer(moving, [mesh] * dims, 3)
    rng = np.random.default_rng(seed)
    transform.SetParameters(rng.normal(0.0, displacement / 2.0, len(transform.GetParameters())).tolist())
    warped = sitk.GetArrayFromImage(sitk.Resample(moving, moving, transform, sitk.sitkLinear, 0.0)).T
    field = sitk.TransformToDisplacementField(transform, sitk.sitkVectorFloat64, moving.GetSize())
    # (..., component) with the spatial axes reversed -> array axes, components already (x, y, z) = array axes
    disp = sitk.GetArrayFromImage(field).transpose(*reversed(range(dims)), dims)
    to_t = lambda a: torch.from_numpy(np.ascontiguousarray(a)).float()  # noqa: E731
    return to_t(img)[None, None], to_t(warped)[None, None], to_t(disp).permute(dims, *range(dims))[None]


def demo(dims, size, displacement):
    from monai_igg.data import demo_pair

    pair = demo_pair(spatial_dims=dims, size=size, max_displacement=displacement)
    src = pair["source"].as_tensor()[None].float()
    tgt = pair["target"].as_tensor()[None].float()
    return src, tgt, pair["phi_inv"][-1][None].float()


def run_monai(src, tgt, phi_inv_true, old: bool, method: str | None = None):
    from monai_igg.geodesic import FluidMetric, register

    if old:
        kwargs = {"metric": FluidMetric(), "num_steps": 10, "max_iter": 150, "optimizer": "adam", "lr": 0.05,
                  "levels": 1, "modes": max(src.shape[2:]), "tol": 1e-6, "fold_retries": 0, "checkpoint": False}
    else:
        kwargs = {} if method is None else {"method": method}
    t0 = time.perf_counter()
    res = register(src, tgt, sigma=SIGMA, **kwargs)
    wall = time.perf_counter() - t0
    err = (res.phi_inv[:, -1] - phi_inv_true).norm(dim=1)
    return {
        "phi_inv": res.phi_inv[:, -1],
        "time": wall,
        "residual": float((res.warped - tgt).norm() / (src - tgt).norm()),
        "detjac_min": float(res.detjac.min()),
        "folded": float((res.detjac <= 0).float().mean()),
        "phi_inv_error": float(err.mean()),
        "phi_inv_rel": float(err.mean() / phi_inv_true.norm(dim=1).mean()),
        "info": f"{res.method} T={res.num_steps} it={res.iterations} modes={list(res.modes)} alpha={res.metric.alpha:g}"
        + (f" retries={len(res.retries)}" if res.retries else ""),
    }


def warm_up(src, tgt):
    """One iteration of each path first: a checkout's first launch of the fused kernels compiles them (numba), which
    took 10-15 s that would otherwise be counted in the first row."""
    from monai_igg.geodesic import register

    for method in ("flash", "rk4"):
        register(src, tgt, sigma=SIGMA, max_iter=1, method=method)


def run_ants(src, tgt):
    try:
        import ants
    except ImportError:
        return None
    fixed = ants.from_numpy(tgt[0, 0].numpy().astype(np.float32))
    moving = ants.from_numpy(src[0, 0].numpy().astype(np.float32))
    t0 = time.perf_counter()
    reg = ants.registration(fixed=fixed, moving=moving, type_of_transform="SyN")
    wall = time.perf_counter() - t0
    warped = reg["warpedmovout"].numpy()
    jac = ants.create_jacobian_determinant_image(fixed, reg["fwdtransforms"][0]).numpy()
    target = tgt[0, 0].numpy()
    return {
        "time": wall,
        "residual": float(np.linalg.norm(warped - target) / np.linalg.norm(src[0, 0].numpy() - target)),
        "detjac_min": float(jac.min()),
        "folded": float((jac <= 0).mean()),
        "phi_inv_error": float("nan"),
        "phi_inv_rel": float("nan"),
        "info": "",
    }


def _row(case, tool, r, base=None):
    ratio = f"{r['time'] / base['time']:6.2f}x" if base else "       "
    print(
        f"{case:<14} {tool:<12} {r['time']:8.2f} s {ratio} {r['residual']:9.4f} {r['detjac_min']:9.3f} "
        f"{100 * r['folded']:8.3f} % {r['phi_inv_error']:8.3f} ({r['phi_inv_rel']:.3f})  {r['info']}",
        flush=True,
    )


def _memory_child(size, block, queue):
    torch.set_num_threads(1)
    from monai_igg.data import demo_pair
    from monai_igg.geodesic import FluidMetric, registration_energy

    pair = demo_pair(spatial_dims=3, size=size, max_displacement=3.0)
    src, tgt = pair["source"].as_tensor()[None].float(), pair["target"].as_tensor()[None].float()
    v0 = pair["v0"][None].float().clone().requires_grad_(True)
    base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    t0 = time.perf_counter()
    total, _, _ = registration_energy(v0, src, tgt, FluidMetric(), SIGMA, 6, "rk4", checkpoint=block)
    total.sum().backward()
    wall = time.perf_counter() - t0
    queue.put((resource.getrusage(resource.RUSAGE_SELF).ru_maxrss, base, wall, float(v0.grad.norm())))


def memory(size):
    ctx = mp.get_context("spawn")
    print(f"one energy + gradient, 3D {size}^3, 6 RK4 steps, 1 thread; peak RSS of a fresh process")
    for block in (0, 1, 2, 3):
        queue = ctx.Queue()
        proc = ctx.Process(target=_memory_child, args=(size, block, queue))
        proc.start()
        peak, base, wall, gnorm = queue.get()
        proc.join()
        name = "plain" if block == 0 else f"checkpoint {block}"
        print(f"  {name:<14} peak {peak / 1024:8.0f} MB (before the energy {base / 1024:6.0f} MB)  "
              f"{wall:6.2f} s  |grad| {gnorm:.6g}", flush=True)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--cases", default="2d64,2d128,bspline", help=f"comma-separated, from {list(CASES)}")
    parser.add_argument("--displacements", default="3,6", help="max speed of the demo geodesics (voxels)")
    parser.add_argument("--mni3d", action="store_true", help="add the MNI 2 mm 3D grid")
    parser.add_argument("--no-baseline", action="store_true", help="skip the previous defaults")
    parser.add_argument("--no-rk4", action="store_true",
                        help="skip register(method='rk4') (the default shoots on the band where it pays)")
    parser.add_argument("--memory", type=int, default=0, help="only the checkpointing memory probe at this 3D size")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    if args.memory:
        memory(args.memory)
        return 0
    cases = [c for c in args.cases.split(",") if c]
    if args.mni3d and "mni3d" not in cases:
        cases.append("mni3d")
    bad = [c for c in cases if c not in CASES]
    if bad:
        parser.error(f"unknown cases {bad}; choose from {list(CASES)}")
    print(f"torch {torch.__version__}, 1 thread, sigma {SIGMA}")
    print(f"{'case':<14} {'tool':<12} {'wall':>10} {'vs old':>7} {'residual':>9} {'DetJac min':>9} "
          f"{'folded':>10} {'phi^-1 err vox (rel)':>20}")
    for case in cases:
        dims, size = CASES[case]
        bspline = case.startswith("bspline")
        displacements = [None] if bspline else [float(d) for d in args.displacements.split(",")]
        for disp in displacements:
            if bspline:
                src, tgt, phi_inv = bspline_pair(size)
                label = f"bspline {'x'.join(map(str, size))}"
            else:
                src, tgt, phi_inv = demo(dims, size, disp)
                label = f"{case} d={disp:g}"
            warm_up(src, tgt)
            new = run_monai(src, tgt, phi_inv, old=False)
            old = None if args.no_baseline else run_monai(src, tgt, phi_inv, old=True)
            _row(label, "new", new, old)
            if old:
                _row(label, "old", old)
            if not args.no_rk4:
                rk4 = run_monai(src, tgt, phi_inv, old=False, method="rk4")
                _row(label, "new rk4", rk4)
                print(f"{'':<14} default / rk4: time x{new['time'] / rk4['time']:.2f}, phi^-1 difference "
                      f"{float((new['phi_inv'] - rk4['phi_inv']).norm() / rk4['phi_inv'].norm()):.2%} of rk4's "
                      "displacement", flush=True)
            ants_res = run_ants(src, tgt)
            if ants_res:
                _row(label, "ANTs SyN", ants_res)
                print(f"{'':<14} new / ANTs: time x{new['time'] / ants_res['time']:.1f}, "
                      f"residual x{new['residual'] / ants_res['residual']:.2f}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
