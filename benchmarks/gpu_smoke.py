"""GPU smoke test of the 3D bundle's whole-brain grids: a few training steps of each stage and one sampled sequence.

For every grid (``64``: ``train.json``, 64^3 at 3.25 mm; ``2mm``: ``+ grid_2mm.json``, 96 x 128 x 96;
``1p5mm``: ``+ grid_1p5mm.json``, 128 x 160 x 128; see ``benchmarks/whole_brain_grids.py``, whose steps this runs),
batch 1, on one CUDA device:

- ``--train-steps`` stage-1 training iterations (``"joint"`` stage, the configuration's inferer and loss, AdamW);
- ``--train-steps`` stage-2 training iterations of the configuration's latent diffusion UNet (Adam);
- one sampled sequence with ``--steps`` DDIM steps, decoded, integrated and warped.

It prints, per grid and stage, the mean time per step (the first one, with its CUDA start-up, is left out) and
``torch.cuda.max_memory_allocated`` over the stage (reset before it; models, optimiser state and inputs count), and
whether the 2 mm training steps stay within ``--budget-gb``. Exit status: 0 when every stage ran, 1 when one failed
(out of memory or an error: the others still run), 2 without a CUDA device (unless ``--allow-cpu``), 3 with
``--fail-over-budget`` when a 2 mm training step needs more than ``--budget-gb``. Example::

    python benchmarks/gpu_smoke.py
    python benchmarks/gpu_smoke.py --grids 2mm --train-steps 10 --steps 25
"""

from __future__ import annotations

import argparse
import gc
import sys
import time
import traceback

import torch
from whole_brain_grids import GRIDS, PARTS, build_step, grid_parser, grid_summary  # benchmarks/ is on sys.path

STAGE_NAMES = {"stage1": "stage-1 step", "stage2": "stage-2 step", "sampling": "sampled sequence"}


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _free(device: torch.device) -> None:
    gc.collect()
    if device.type == "cuda":
        torch.cuda.empty_cache()
        torch.cuda.reset_peak_memory_stats(device)


def _gb(value: float | None) -> str:
    return "n/a" if value is None else f"{value:.2f} GB"


def run_stage(grid: str, part: str, device: torch.device, train_steps: int, ddim_steps: int, batch: int = 1) -> dict:
    """Build and run ``part`` of ``grid``: ``train_steps`` iterations for training, one sequence for sampling."""
    _free(device)
    step, facts = build_step(part, grid_parser(grid), device, ddim_steps, batch)
    times = []
    for _ in range(1 if part == "sampling" else max(2, train_steps)):
        start = time.perf_counter()
        out = step()
        _sync(device)
        times.append(time.perf_counter() - start)
    timed = times if part == "sampling" else times[1:]
    peak = torch.cuda.max_memory_allocated(device) / 1024**3 if device.type == "cuda" else None
    return {"time_s": sum(timed) / len(timed), "first_s": times[0], "peak_gb": peak, "steps": len(times),
            **facts, **(out or {})}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--device", default="cuda", help="a CUDA device (cuda, cuda:1); cpu needs --allow-cpu")
    p.add_argument("--allow-cpu", action="store_true", help="run on the CPU when no CUDA device is present")
    p.add_argument("--grids", nargs="+", default=list(GRIDS), help=f"{list(GRIDS)} or AxBxC@MM")
    p.add_argument("--parts", nargs="+", default=list(PARTS), choices=PARTS)
    p.add_argument("--train-steps", type=int, default=5, help="training iterations per stage (>= 2)")
    p.add_argument("--batch", type=int, default=1, help="batch size of the training steps")
    p.add_argument("--steps", type=int, default=50, help="DDIM steps of the sampled sequence (inference.json: 50)")
    p.add_argument("--budget-gb", type=float, default=24.0, help="memory goal of a 2 mm training step")
    p.add_argument("--fail-over-budget", action="store_true", help="exit 3 when a 2 mm training step is over it")
    args = p.parse_args(argv)
    cuda = torch.cuda.is_available() and args.device.startswith("cuda")
    if not cuda:
        if not args.allow_cpu:
            reason = "torch sees no CUDA device" if not torch.cuda.is_available() else f"--device {args.device}"
            print(f"gpu_smoke: {reason}; this smoke test needs a GPU (pass --allow-cpu to run it on the CPU, "
                  f"slowly, or use benchmarks/whole_brain_grids.py there).", file=sys.stderr)
            return 2
        args.device = "cpu"
    device = torch.device(args.device)
    if cuda:
        torch.cuda.set_device(device)
        props = torch.cuda.get_device_properties(device)
        name = f"{props.name}, {props.total_memory / 1024**3:.0f} GiB"
    else:
        name = f"CPU, {torch.get_num_threads()} threads (memory not measured)"
    summaries = {g: grid_summary(grid_parser(g)) for g in args.grids}  # bad grid names fail before any run
    print(f"gpu_smoke on {name}; torch {torch.__version__}", flush=True)
    results, failed = {}, []
    for grid in args.grids:
        for part in args.parts:
            try:
                r = run_stage(grid, part, device, args.train_steps, args.steps, args.batch)
            except Exception as e:  # noqa: BLE001 (out of memory and any other error: report, go on)
                r = {"error": f"{type(e).__name__}: {str(e).splitlines()[0][:300] if str(e) else ''}"}
                failed.append((grid, part))
                if not isinstance(e, torch.cuda.OutOfMemoryError):
                    traceback.print_exc()
            results[grid, part] = r
            _free(device)
            if "error" in r:
                print(f"{grid:>6} {STAGE_NAMES[part]:<17} FAILED {r['error']}", flush=True)
            else:
                what = "per step" if part != "sampling" else f"({args.steps} DDIM steps)"
                print(f"{grid:>6} {STAGE_NAMES[part]:<17} {r['time_s']:8.3f} s {what}, first {r['first_s']:.2f} s, "
                      f"max_memory_allocated {_gb(r['peak_gb'])}", flush=True)
    print(f"\ntraining batch {args.batch}; sampling {args.steps} DDIM steps\n")
    print("| grid | voxels | " + " | ".join(STAGE_NAMES[q] for q in args.parts) + " |")
    print("|---" * (2 + len(args.parts)) + "|")
    for grid in args.grids:
        cells = []
        for q in args.parts:
            r = results[grid, q]
            cells.append("failed" if "error" in r else f"{r['time_s']:.3f} s, {_gb(r['peak_gb'])}")
        print(f"| {grid} | {'x'.join(map(str, summaries[grid]['shape']))} | " + " | ".join(cells) + " |")
    over = False
    if "2mm" in args.grids and cuda:
        train = [results["2mm", q] for q in ("stage1", "stage2") if ("2mm", q) in results]
        ok = [r for r in train if "error" not in r]
        if ok:
            worst = max(r["peak_gb"] for r in ok)
            over = worst > args.budget_gb
            print(f"\n2 mm training step, batch {args.batch}: at most {worst:.2f} GB allocated, "
                  f"{'OVER' if over else 'within'} the {args.budget_gb:g} GB goal")
    if failed:
        print(f"\nfailed: {', '.join(f'{g} {STAGE_NAMES[q]}' for g, q in failed)}", file=sys.stderr)
        return 1
    return 3 if over and args.fail_over_budget else 0


if __name__ == "__main__":
    sys.exit(main())
