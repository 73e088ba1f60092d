"""Command line of ``monai_igg.data``.

    python -m monai_igg.data simulate-brain --out DIR --spatial-dims 2 --size 64 --num-subjects 8 --seed 0
    python -m monai_igg.data simulate-plants --out DIR --num-plants 3 --size 128 --seed 0
    python -m monai_igg.data oasis-datalist --csv sessions.csv --root DIR --out datalist.json
    python -m monai_igg.data komatsuna-datalist --root DIR --out datalist.json
    python -m monai_igg.data export-template --spatial-dims 2 --size 128 --out DIR

Bad options (``--noise-std nan``, a fraction outside [0, 1), ...) are refused before any work with
argparse's usage message naming the option; errors in the inputs (missing columns or files, unknown
labels, corrupt files) print one line ``error: ...`` naming the problem. Both exit with status 2.
"""

from __future__ import annotations

import argparse
import codecs
import json
import math
import sys
from collections.abc import Sequence
from pathlib import Path

from .io import DataLoadError

__all__ = ["main", "build_parser"]


def _int_at_least(minimum: int):
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be an integer >= {minimum}, got {text!r}") from None
        if value < minimum:
            raise argparse.ArgumentTypeError(f"must be an integer >= {minimum}, got {text!r}")
        return value

    parse.__name__ = f"integer >= {minimum}"
    return parse


def _number(minimum: float | None = None, strict: bool = False, below: float | None = None):
    """A finite float in a range; ``nan`` and ``inf`` (which ``float`` accepts) are refused."""
    bound = [f"{'>' if strict else '>='} {minimum:g}"] if minimum is not None else []
    bound += [f"< {below:g}"] if below is not None else []
    what = "a finite number" + (" " + " and ".join(bound) if bound else "")

    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be {what}, got {text!r}") from None
        ok = math.isfinite(value)
        ok = ok and (minimum is None or (value > minimum if strict else value >= minimum))
        ok = ok and (below is None or value < below)
        if not ok:
            raise argparse.ArgumentTypeError(f"must be {what}, got {text!r}")
        return value

    parse.__name__ = what
    return parse


def _fractions(args) -> tuple:
    val, test = float(args.val_fraction), float(args.test_fraction)
    return (1.0 - val - test, val, test)


def _add_split(p: argparse.ArgumentParser, val: float, test: float) -> None:
    fraction = _number(0.0, below=1.0)
    p.add_argument("--val-fraction", type=fraction, default=val, help="fraction of subjects for validation")
    p.add_argument("--test-fraction", type=fraction, default=test, help="fraction of subjects for test")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m monai_igg.data", description="monai-igg data tools")
    sub = parser.add_subparsers(dest="command", required=True)
    count = _int_at_least(1)
    seed = _int_at_least(0)
    hours = _number(0.0, strict=True)

    p = sub.add_parser("simulate-brain", help="simulate a longitudinal brain cohort with ground-truth geodesics")
    p.add_argument("--out", required=True, type=Path, help="folder of the cohort (images and datalist.json)")
    p.add_argument("--spatial-dims", type=int, default=2, choices=(2, 3),
                   help="2: axial slices, 3: volumes (default 2)")
    p.add_argument("--size", type=_int_at_least(8), default=64, help="voxels per side (default 64)")
    p.add_argument("--num-subjects", type=count, default=8, help="subjects to simulate (default 8)")
    p.add_argument("--seed", type=seed, default=0, help="random seed (default 0)")
    p.add_argument("--num-steps", type=count, default=10, help="geodesic time steps T")
    p.add_argument("--method", default="rk4", choices=("euler", "rk4", "lagrangian"), help="EPDiff integrator")
    p.add_argument("--num-followups", type=count, nargs=2, default=(1, 3), metavar=("MIN", "MAX"),
                   help="follow-up scans per subject, drawn between MIN and MAX (default 1 3)")
    p.add_argument("--noise-std", type=_number(0.0), default=0.01, help="Rician noise level (0: none)")
    p.add_argument("--no-velocities", action="store_true", help="do not write the full geodesics")
    p.add_argument(
        "--field-of-view-mm", type=float, default=None,
        help="simulate in a box of this extent (mm) centred on the ventricles instead of the whole head",
    )
    p.add_argument("--overwrite", action="store_true", help="regenerate even if a matching cohort exists")
    _add_split(p, 0.1, 0.1)

    p = sub.add_parser("simulate-plants", help="procedural rosette growth in the Komatsuna layout")
    p.add_argument("--out", required=True, type=Path, help="folder of the frames, datalist and ground truth")
    p.add_argument("--num-plants", type=count, default=3, help="plants to grow (default 3)")
    p.add_argument("--size", type=_int_at_least(16), default=128, help="pixels per side of a frame (default 128)")
    p.add_argument("--num-days", type=count, default=3, help="days of growth (default 3)")
    p.add_argument("--steps-per-day", type=count, default=6, help="frames per day (default 6)")
    p.add_argument("--hours-per-step", type=hours, default=4.0, help="hours between frames (default 4)")
    p.add_argument("--seed", type=seed, default=0, help="random seed (default 0)")
    p.add_argument("--overwrite", action="store_true", help="regenerate even if a matching set exists")
    _add_split(p, 0.0, 0.0)

    p = sub.add_parser("oasis-datalist", help="baseline -> follow-up datalist from an OASIS-3-like sessions CSV")
    p.add_argument("--csv", required=True, type=Path, help="the sessions CSV (one row per scan)")
    p.add_argument("--root", required=True, type=Path, help="folder that relative image paths are relative to")
    p.add_argument("--out", required=True, type=Path, help="the datalist JSON to write")
    p.add_argument("--seed", type=seed, default=0, help="seed of the subject split (default 0)")
    p.add_argument("--no-check-files", action="store_true", help="do not require the images to exist")
    p.add_argument("--diagnosis-labels", default="CN,MCI,AD", help="comma-separated vocabulary")
    p.add_argument("--encoding", default="utf-8-sig", help="text encoding of the CSV (e.g. latin-1)")
    _add_split(p, 0.1, 0.1)

    p = sub.add_parser("komatsuna-datalist", help="(frame, later frame, hours) datalist from a Komatsuna folder")
    p.add_argument("--root", required=True, type=Path, help="folder holding multi_label/")
    p.add_argument("--out", required=True, type=Path, help="the datalist JSON to write")
    p.add_argument("--pairing", default="first", choices=("first", "consecutive", "all"),
                   help="which later frames pair with a frame: the first frame with every later one, consecutive "
                        "frames, or all ordered pairs (default first)")
    p.add_argument("--hours-per-day", type=hours, default=24.0, help="hours per CCC unit")
    p.add_argument("--hours-per-step", type=hours, default=4.0, help="hours per DD unit")
    p.add_argument("--max-interval-hours", type=hours, default=None,
                   help="drop pairs further apart than this (default: keep all)")
    p.add_argument("--seed", type=seed, default=0, help="seed of the plant split (default 0)")
    _add_split(p, 0.0, 0.0)

    p = sub.add_parser(
        "export-template",
        help="write the embedded MNI template maps at a size as NIfTI",
        description="Write the embedded MNI ICBM152 2009a template and its maps (T1 image, brain mask, ventricles, "
                    "grey matter, white matter, CSF) as template_<map>.nii.gz, with their MNI affine, and the "
                    "template's licence as LICENSE_MNI.txt.",
    )
    p.add_argument("--out", required=True, type=Path, help="folder to write (created if missing)")
    p.add_argument("--spatial-dims", type=int, default=2, choices=(2, 3),
                   help="2: the axial slice through the lateral ventricles, 3: the volume (default 2)")
    p.add_argument("--size", type=_int_at_least(4), default=None,
                   help="voxels per side of the output grid (default: the shipped grid, 192 x 192 at 1 mm in 2D, "
                        "104^3 at 2 mm in 3D)")
    return parser


def _check_args(parser: argparse.ArgumentParser, args) -> None:
    """Checks that involve several options, done before any work (``parser.error``: usage line, exit 2)."""
    if hasattr(args, "val_fraction") and args.val_fraction + args.test_fraction >= 1.0:
        parser.error(
            f"--val-fraction + --test-fraction must be < 1 so that training keeps subjects, got "
            f"{args.val_fraction:g} + {args.test_fraction:g}"
        )
    if args.command == "simulate-brain" and args.num_followups[0] > args.num_followups[1]:
        parser.error(f"--num-followups MIN MAX needs MIN <= MAX, got {args.num_followups[0]} {args.num_followups[1]}")
    if args.command == "simulate-plants" and args.steps_per_day * args.hours_per_step > 24.0 + 1e-9:
        parser.error(
            f"--steps-per-day * --hours-per-step must be <= 24 h, got {args.steps_per_day} * {args.hours_per_step:g}"
        )
    if args.command == "oasis-datalist":
        labels = [s.strip() for s in args.diagnosis_labels.split(",") if s.strip()]
        if not labels or len(set(labels)) != len(labels):
            parser.error(f"--diagnosis-labels must be distinct comma-separated labels, got {args.diagnosis_labels!r}")
        try:
            codecs.lookup(args.encoding)
        except LookupError:
            parser.error(f"--encoding: unknown text encoding {args.encoding!r}")


def _run(args) -> str:
    if args.command == "simulate-brain":
        from .simulate import simulate_brain_cohort

        path = simulate_brain_cohort(
            args.out,
            spatial_dims=args.spatial_dims,
            size=args.size,
            num_subjects=args.num_subjects,
            seed=args.seed,
            num_steps=args.num_steps,
            method=args.method,
            num_followups=tuple(args.num_followups),
            noise_std=args.noise_std,
            save_velocities=not args.no_velocities,
            field_of_view_mm=args.field_of_view_mm,
            fractions=_fractions(args),
            overwrite=args.overwrite,
        )
        doc = json.loads(Path(path).read_text())
        n = sum(len(doc.get(s, [])) for s in ("training", "validation", "test"))
        return f"{path}: {n} pairs from {args.num_subjects} subjects"
    if args.command == "simulate-plants":
        from .plants import simulate_plant_growth

        gt = simulate_plant_growth(
            args.out,
            num_plants=args.num_plants,
            size=args.size,
            num_days=args.num_days,
            steps_per_day=args.steps_per_day,
            hours_per_step=args.hours_per_step,
            seed=args.seed,
            fractions=_fractions(args),
            overwrite=args.overwrite,
        )
        return f"{gt['datalist']}: {len(gt['plants'])} plants; ground truth in {Path(args.out) / 'ground_truth.json'}"
    if args.command == "oasis-datalist":
        from .oasis import oasis_datalist

        labels = tuple(s.strip() for s in args.diagnosis_labels.split(",") if s.strip())
        splits = oasis_datalist(
            args.csv,
            args.root,
            args.out,
            fractions=_fractions(args),
            seed=args.seed,
            check_files=not args.no_check_files,
            diagnosis_labels=labels,
            encoding=args.encoding,
        )
        counts = ", ".join(f"{k}: {len(v)}" for k, v in splits.items())
        return f"{args.out}: {counts}"
    if args.command == "komatsuna-datalist":
        from .datalist import split_subjects, write_datalist
        from .komatsuna import komatsuna_pairs

        entries = komatsuna_pairs(
            args.root,
            pairing=args.pairing,
            max_interval_hours=args.max_interval_hours,
            hours_per_day=args.hours_per_day,
            hours_per_step=args.hours_per_step,
        )
        splits = split_subjects(entries, fractions=_fractions(args), seed=args.seed)
        write_datalist(
            args.out,
            splits["training"],
            splits["validation"],
            splits["test"],
            metadata={"name": f"Komatsuna pairs from {args.root}", "task": "plant", "pairing": args.pairing},
        )
        return f"{args.out}: {len(entries)} pairs"
    if args.command == "export-template":
        from .io import save_image
        from .template import TEMPLATE_KEYS, load_template, template_license

        maps = load_template(args.spatial_dims, args.size, keys=TEMPLATE_KEYS)
        for k, v in maps.items():
            save_image(v, Path(args.out) / f"template_{k}.nii.gz")
        (Path(args.out) / "LICENSE_MNI.txt").write_text(template_license())
        return f"{args.out}: {', '.join(maps)} at {tuple(maps['image'].shape[1:])}"
    raise ValueError(f"unknown command {args.command!r}")  # argparse prevents this


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command line.

    Args:
        argv: the arguments (None: ``sys.argv[1:]``).

    Returns:
        the exit status: 0 on success (also for ``--help``); 2 for a bad option (argparse prints the usage
        and the option at fault) or bad input (one ``error: ...`` line on stderr).
    """
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
        _check_args(parser, args)
    except SystemExit as e:  # return the status like every other outcome, so callers need not catch it
        return e.code if isinstance(e.code, int) else 2
    try:
        print(_run(args))
    except (ValueError, OSError, DataLoadError) as e:  # OSError: unreadable / unwritable paths, full disk
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
