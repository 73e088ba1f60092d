"""Command line of the evaluation: ``python -m monai_igg.evaluation table1 --output_dir DIR [--full] ...``."""

from __future__ import annotations

import argparse
import json
import logging
import sys
from collections.abc import Sequence


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m monai_igg.evaluation", description=__doc__)
    sub = p.add_subparsers(dest="command", required=True)
    t = sub.add_parser("table1", help="IGG against the image-space VDM on the embedded cohorts (the paper's Table 1)")
    t.add_argument("--output_dir", required=True, help="results folder (table1.md / .json, figures, VDM weights)")
    t.add_argument("--full", action="store_true", help="the GPU setting: pixel-level VDM, more samples and steps")
    t.add_argument("--seed", type=int, default=0)
    t.add_argument("--datasets", default="brain,plant", help="comma-separated: brain, plant")
    t.add_argument("--device", default=None, help="torch device (default: CUDA when available)")
    t.add_argument("--num_samples", type=int, default=None, help="samples per held-out pair")
    t.add_argument("--max_pairs", type=int, default=None, help="use the first N held-out pairs")
    t.add_argument("--max_epochs", type=int, default=None,
                   help="stage-2 epochs of IGG and the VDMs (default: the bundle's)")
    t.add_argument("--num_inference_steps", type=int, default=None)
    t.add_argument("--shipped_igg", action="store_true",
                   help="use the bundles' shipped stage-2 weights instead of training IGG's stage 2 here (untimed)")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command; returns the exit status (0 done, 2 bad arguments)."""
    args = _parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    from monai_igg.evaluation.table1 import run_table1

    try:
        table = run_table1(args.output_dir, full=args.full, seed=args.seed,
                           datasets=[d.strip() for d in args.datasets.split(",") if d.strip()], device=args.device,
                           num_samples=args.num_samples, max_pairs=args.max_pairs, max_epochs=args.max_epochs,
                           num_inference_steps=args.num_inference_steps, train_igg=not args.shipped_igg)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print((__import__("pathlib").Path(args.output_dir) / "table1.md").read_text())
    print(json.dumps(table["settings"]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
