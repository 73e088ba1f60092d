"""Procedural rosette plants whose leaves grow over hours, written in the Komatsuna layout.

A plant is a rosette of ``K`` leaves arranged by the golden angle (137.5 deg phyllotaxis). Leaf ``k``
initiates ``k * plastochron_hours`` after the first leaf; its length follows a logistic curve in time,

    L_k(t) = L_min + (L_max,k - L_min) / (1 + exp(-(t - t_k) / tau)),   t_k = k * plastochron - offset,

so **every leaf is present from the first frame** (young ones tiny, at least ``L_min``), because a
diffeomorphism can grow a leaf but cannot create one. A leaf is a petiole (a thin bar from the centre)
plus an elliptical blade; younger leaves (at the centre of a rosette) are drawn on top of older ones.
Label maps are written as RGB PNGs ``multi_label/label_AA_BB_CCC_DD.png`` with AA = view (always 00:
one top view), BB = plant, CCC = day, DD = capture within the day (``hours = 24 * CCC + hours_per_step *
DD``; see :mod:`monai_igg.data.komatsuna`).

Ground truth, ``ground_truth.json``: per plant the leaf parameters and colours, per frame the time,
the visible area of every leaf (pixels in the label map) and its unoccluded area (pixels of the leaf's
own silhouette), and the size of every file (``file_sizes``). A datalist (``datalist.json``, task
``"plant"``) pairs each plant's first frame with every later frame.

A folder is reused only when its ground truth has the same parameter hash and every file of its
manifest is intact; otherwise the set is drawn into a fresh folder beside ``out_dir`` and renamed onto
it when complete (see :func:`monai_igg.data.datalist.staged_folder`), so a failed run never leaves a
mixed set behind.
"""

from __future__ import annotations

import colorsys
import hashlib
import json
import math
import re
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from monai.config import PathLike

from .datalist import (
    check_int,
    check_real,
    check_replaceable_folder,
    check_split_fractions,
    file_sizes,
    manifest_matches,
    split_subjects,
    staged_folder,
    write_datalist,
    write_text_atomic,
)
from .komatsuna import encode_label_png, komatsuna_name

__all__ = ["leaf_colours", "render_rosette", "simulate_plant_growth"]

GOLDEN_ANGLE = math.pi * (3.0 - math.sqrt(5.0))


def leaf_colours(num_leaves: int) -> dict[int, tuple[int, int, int]]:
    """Distinct, saturated, never-black RGB colours for labels 1..num_leaves (golden-ratio hue steps)."""
    out = {}
    for k in range(num_leaves):
        h = (0.13 + k * 0.618033988749895) % 1.0
        v = 1.0 if k % 2 == 0 else 0.75
        r, g, b = colorsys.hsv_to_rgb(h, 0.85, v)
        out[k + 1] = (int(round(r * 255)), int(round(g * 255)), int(round(b * 255)))
    if len(set(out.values())) != num_leaves:  # only possible for hundreds of leaves
        raise ValueError(f"cannot make {num_leaves} distinct colours.")
    return out


def _leaf_mask(
    size: int,
    center: tuple[float, float],
    angle: float,
    length: float,
    width_ratio: float,
    petiole_fraction: float,
    supersample: int,
) -> np.ndarray:
    """Silhouette of one leaf (petiole + elliptical blade), area-sampled with ``supersample^2`` points."""
    s = supersample
    coords = (np.arange(size * s) + 0.5) / s - 0.5  # pixel centres at integers
    y, x = np.meshgrid(coords, coords, indexing="ij")
    dy, dx = y - center[0], x - center[1]
    # leaf frame: u along the leaf's axis, w across it
    u = dx * math.cos(angle) + dy * math.sin(angle)
    w = -dx * math.sin(angle) + dy * math.cos(angle)
    p = petiole_fraction * length
    blade_len = length - p
    a = 0.5 * blade_len
    b = max(width_ratio * a, 0.5)
    blade = ((u - p - a) / a) ** 2 + (w / b) ** 2 <= 1.0
    half_petiole = max(0.06 * length, 0.6)
    petiole = (u >= 0) & (u <= p + 0.5 * a) & (np.abs(w) <= half_petiole)
    m = (blade | petiole).astype(np.float32)
    m = m.reshape(size, s, size, s).mean(axis=(1, 3))
    return m >= 0.5


def render_rosette(
    size: int,
    lengths: Sequence[float],
    angles: Sequence[float],
    center: tuple[float, float],
    width_ratio: float = 0.55,
    petiole_fraction: float = 0.3,
    supersample: int = 2,
) -> tuple[np.ndarray, np.ndarray]:
    """Label map of one rosette.

    Args:
        size: image side (pixels).
        lengths: leaf lengths in pixels, leaf 0 oldest.
        angles: leaf directions (radians).
        center: rosette centre (row, col).
        width_ratio: blade half-width / blade half-length.
        petiole_fraction: fraction of the leaf length taken by the petiole.
        supersample: sub-pixel samples per axis for the area test.

    Returns:
        ``(labels, silhouettes)``: ``labels`` int ``(size, size)`` with leaf ``k`` as ``k + 1`` (younger
        leaves drawn over older), ``silhouettes`` bool ``(K, size, size)`` unoccluded leaf masks.
    """
    labels = np.zeros((size, size), dtype=np.int64)
    sil = np.zeros((len(lengths), size, size), dtype=bool)
    for k, (length, angle) in enumerate(zip(lengths, angles)):
        sil[k] = _leaf_mask(size, center, angle, length, width_ratio, petiole_fraction, supersample)
        labels[sil[k]] = k + 1  # oldest first: younger (central) leaves lie on top
    return labels, sil


def _params_hash(params: dict[str, Any]) -> str:
    return hashlib.sha256(json.dumps(params, sort_keys=True).encode()).hexdigest()


def simulate_plant_growth(
    out_dir: PathLike,
    num_plants: int = 3,
    size: int = 128,
    num_days: int = 3,
    steps_per_day: int = 6,
    hours_per_step: float = 4.0,
    num_leaves: tuple[int, int] = (6, 9),
    plastochron_hours: float = 14.0,
    growth_tau_hours: float = 10.0,
    min_length: float | None = None,
    max_length: float | None = None,
    min_visible_pixels: int = 2,
    seed: int = 0,
    fractions: Sequence[float] = (1.0, 0.0, 0.0),
    overwrite: bool = False,
) -> dict[str, Any]:
    """Write a procedural plant-growth set in the Komatsuna layout, with ground truth and a datalist.

    Args:
        out_dir: output folder (``multi_label/``, ``ground_truth.json``, ``datalist.json``).
        num_plants: number of plants (BB = 00..).
        size: image side in pixels.
        num_days: days (CCC = 000..).
        steps_per_day: captures per day (DD = 00..); ``steps_per_day * hours_per_step`` must be <= 24.
        hours_per_step: hours between captures within a day.
        num_leaves: inclusive range of leaves per plant.
        plastochron_hours: time between the initiation of successive leaves.
        growth_tau_hours: time constant of the logistic leaf growth.
        min_length: length of the youngest leaves at time 0 (pixels); default ``0.06 * size``.
        max_length: mean final length of the oldest leaves (pixels); default ``0.36 * size``.
        min_visible_pixels: every leaf must show at least this many pixels in every frame.
        seed: random seed (same seed -> identical files).
        fractions: subject-level (training, validation, test) split of the datalist.
        overwrite: regenerate even if ``out_dir`` holds a complete set with the same parameters.

    Returns:
        the ground-truth dict (also in ``ground_truth.json``), with ``"datalist"`` = its path.

    Raises:
        ValueError: an invalid argument (checked before any work; the message names it), ``out_dir`` holds
            files the generator did not write, or a leaf hidden in some frame (raise ``min_length``); then
            ``out_dir`` is left as it was.
    """
    # every argument is checked before any frame is drawn or written
    check_int(num_plants, "num_plants", 1)
    check_int(size, "size", 16)
    check_int(num_days, "num_days", 1)
    check_int(steps_per_day, "steps_per_day", 1)
    check_real(hours_per_step, "hours_per_step", 0.0, strict=True)
    if steps_per_day * hours_per_step > 24.0 + 1e-9:
        raise ValueError(f"`steps_per_day * hours_per_step` must be <= 24 h, got {steps_per_day} * {hours_per_step}.")
    try:
        lo, hi = (check_int(n, f"num_leaves[{i}]", 1) for i, n in enumerate(num_leaves))
    except (TypeError, ValueError) as e:
        raise ValueError(f"`num_leaves` must be a range (lo, hi) of integers >= 1, got {num_leaves!r} ({e}).") from None
    if not 1 <= lo <= hi:
        raise ValueError(f"`num_leaves` must be a range (lo, hi) with 1 <= lo <= hi, got {num_leaves}.")
    check_real(plastochron_hours, "plastochron_hours", 0.0)
    check_real(growth_tau_hours, "growth_tau_hours", 0.0, strict=True)
    min_length = 0.06 * size if min_length is None else check_real(min_length, "min_length", 0.0, strict=True)
    max_length = 0.36 * size if max_length is None else check_real(max_length, "max_length", min_length)
    check_int(min_visible_pixels, "min_visible_pixels", 0)
    check_int(seed, "seed", 0)
    check_split_fractions(fractions)
    if not isinstance(overwrite, (bool, np.bool_)):
        raise ValueError(f"`overwrite` must be True or False, got {overwrite!r}.")
    params = {
        "generator": "monai_igg.data.plants/1",
        "num_plants": num_plants,
        "size": size,
        "num_days": num_days,
        "steps_per_day": steps_per_day,
        "hours_per_step": hours_per_step,
        "num_leaves": [lo, hi],
        "plastochron_hours": plastochron_hours,
        "growth_tau_hours": growth_tau_hours,
        "min_length": min_length,
        "max_length": max_length,
        "min_visible_pixels": min_visible_pixels,
        "seed": seed,
        "fractions": list(fractions),
    }
    phash = _params_hash(params)
    out = Path(out_dir)
    dl_path = out / "datalist.json"
    if not overwrite:
        gt = _existing_set(out, phash)
        if gt is not None:
            return gt
    check_replaceable_folder(out, _plants_owned)
    with staged_folder(out, _plants_owned, reuse=lambda: _existing_set(out, phash) is not None) as stage:
        gt = _write_plants(stage, params, phash)
    gt["datalist"] = str(dl_path)
    return gt


def _existing_set(out: Path, phash: str) -> dict[str, Any] | None:
    """The cached ground truth if it has the same parameter hash and every file of its manifest is intact."""
    gt_path, dl_path = out / "ground_truth.json", out / "datalist.json"
    if not (gt_path.is_file() and dl_path.is_file()):
        return None
    try:
        gt = json.loads(gt_path.read_text(encoding="utf-8"))
        referenced = [f["file"] for p in gt["plants"] for f in p["frames"]]
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, KeyError, TypeError):
        return None  # incomplete or foreign content: regenerate
    if gt.get("params_hash") != phash or not manifest_matches(out, gt.get("file_sizes"), referenced):
        return None
    gt["datalist"] = str(dl_path)
    return gt


# top-level names of a plant set: anything else in the folder belongs to someone else and is not replaced
_PLANTS_NAME = re.compile(r"^(multi_label|ground_truth\.json|datalist\.json)$")


def _plants_owned(name: str) -> bool:
    return _PLANTS_NAME.match(name) is not None


def _write_plants(out: Path, params: dict[str, Any], phash: str) -> dict[str, Any]:
    """Draw the plant set of the validated ``params`` into the (staging) folder ``out``."""
    num_plants, size, num_days = params["num_plants"], params["size"], params["num_days"]
    steps_per_day, hours_per_step = params["steps_per_day"], params["hours_per_step"]
    lo, hi = params["num_leaves"]
    plastochron_hours, growth_tau_hours = params["plastochron_hours"], params["growth_tau_hours"]
    min_length, max_length = params["min_length"], params["max_length"]
    min_visible_pixels, seed, fractions = params["min_visible_pixels"], params["seed"], params["fractions"]
    gt_path, dl_path = out / "ground_truth.json", out / "datalist.json"
    rng = np.random.default_rng(seed)
    times = [(d, s, 24.0 * d + hours_per_step * s) for d in range(num_days) for s in range(steps_per_day)]
    plants = []
    entries = []
    for plant in range(num_plants):
        k_leaves = int(rng.integers(lo, hi + 1))
        phase = float(rng.uniform(0, 2 * math.pi))
        angles = [phase + k * GOLDEN_ANGLE + float(rng.normal(0, 0.08)) for k in range(k_leaves)]
        # older leaves end longer; a per-leaf jitter keeps plants distinct
        final = [
            max_length * (1.0 - 0.45 * k / max(k_leaves - 1, 1)) * float(rng.uniform(0.85, 1.1))
            for k in range(k_leaves)
        ]
        offset = float(rng.uniform(0.3, 0.7)) * plastochron_hours * (k_leaves - 1) / 2
        t_mid = [k * plastochron_hours - offset for k in range(k_leaves)]
        center = (
            size / 2 - 0.5 + float(rng.normal(0, 0.02 * size)),
            size / 2 - 0.5 + float(rng.normal(0, 0.02 * size)),
        )
        colours = leaf_colours(k_leaves)
        frames = []
        first_file = None
        for day, step, hours in times:
            lengths = [
                min_length + (f - min_length) / (1.0 + math.exp(-(hours - tm) / growth_tau_hours))
                for f, tm in zip(final, t_mid)
            ]
            labels, sil = render_rosette(size, lengths, angles, center)
            visible = [int((labels == k + 1).sum()) for k in range(k_leaves)]
            hidden = [k + 1 for k, v in enumerate(visible) if v < min_visible_pixels]
            if hidden:
                raise ValueError(
                    f"plant {plant}, {hours} h: leaves {hidden} show fewer than {min_visible_pixels} pixels; "
                    f"raise `min_length` (now {min_length:.2f}) or `size`."
                )
            rel = f"multi_label/{komatsuna_name(0, plant, day, step)}"
            encode_label_png(labels, colours, out / rel)
            frames.append(
                {
                    "file": rel,
                    "day": day,
                    "step": step,
                    "hours": hours,
                    "leaf_lengths": [round(x, 4) for x in lengths],
                    "visible_area": visible,
                    "leaf_area": [int(s.sum()) for s in sil],
                    "plant_area": int((labels > 0).sum()),
                }
            )
            if first_file is None:
                first_file = rel
            else:
                entries.append(
                    {
                        "source": str(out / first_file),
                        "target": str(out / rel),
                        "subject": f"00_{plant:02d}",
                        "view": 0,
                        "plant": plant,
                        "source_hours": times[0][2],
                        "target_hours": hours,
                        "interval_hours": hours - times[0][2],
                    }
                )
        plants.append(
            {
                "plant": plant,
                "series": f"00_{plant:02d}",
                "num_leaves": k_leaves,
                "center": [round(c, 4) for c in center],
                "leaf_angles": [round(a, 6) for a in angles],
                "leaf_final_length": [round(f, 4) for f in final],
                "leaf_t_mid_hours": [round(t, 4) for t in t_mid],
                "colours": {str(k): list(c) for k, c in colours.items()},
                "frames": frames,
            }
        )
    splits = split_subjects(entries, fractions=fractions, seed=seed)
    write_datalist(
        dl_path,
        splits["training"],
        splits["validation"],
        splits["test"],
        metadata={
            "name": "monai-igg procedural plant growth",
            "description": "rosette leaf label maps (Komatsuna layout); first frame -> each later frame",
            "task": "plant",
            "params_hash": phash,
        },
    )
    # the manifest covers the frames and the datalist; the ground truth holding it is written last
    gt = {"params": params, "params_hash": phash, "file_sizes": file_sizes(out), "plants": plants}
    write_text_atomic(gt_path, json.dumps(gt, indent=1, allow_nan=False) + "\n")
    return gt


def _summary(gt: dict[str, Any]) -> list[str]:
    lines = []
    for p in gt["plants"]:
        a0, a1 = p["frames"][0]["plant_area"], p["frames"][-1]["plant_area"]
        lines.append(f"plant {p['series']}: {p['num_leaves']} leaves, area {a0} -> {a1} px")
    return lines
