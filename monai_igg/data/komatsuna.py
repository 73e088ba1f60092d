"""Reader for plant-growth label maps in the Komatsuna layout ``multi_label/label_AA_BB_CCC_DD.png``.

Every leaf of a plant is painted in one RGB colour, the background is black ``(0, 0, 0)``.

**Assumed meaning of the name fields** (the public Komatsuna multi-view release numbers its files
``AA`` in 00-02, ``BB`` in 00-04, ``CCC`` in 000-009, ``DD`` in 00-05, i.e. 3 x 5 x 10 x 6 = 900 label
maps; we read them as 3 camera views of 5 plants photographed 6 times a day, every 4 hours, for
10 days):

======  ========================================  ===========================
field   meaning (assumption)                      default time contribution
======  ========================================  ===========================
AA      camera / view id                          --
BB      plant id                                  --
CCC     day index (frame block)                   ``24 h * CCC``
DD      capture (time step) within the day        ``hours_per_step * DD`` (4 h)
======  ========================================  ===========================

So a frame's time is ``hours = hours_per_day * CCC + hours_per_step * DD`` and one *series* (one plant
seen by one camera, aligned over time) is the set of files sharing ``(AA, BB)``. If your copy of the
data uses another convention, pass ``hours_per_day`` / ``hours_per_step`` or a ``time_fn``.
The procedural plants of :mod:`monai_igg.data.plants` are written with the same convention.
"""

from __future__ import annotations

import re
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, Callable

import numpy as np
from monai.config import PathLike

from .datalist import check_real
from .io import DataLoadError

__all__ = [
    "KOMATSUNA_PATTERN",
    "komatsuna_name",
    "parse_komatsuna_name",
    "decode_label_png",
    "encode_label_png",
    "series_palette",
    "scan_komatsuna",
    "komatsuna_pairs",
]

KOMATSUNA_PATTERN = re.compile(r"^label_(\d{2})_(\d{2})_(\d{3})_(\d{2})\.png$")
RGB = tuple[int, int, int]


def komatsuna_name(view: int, plant: int, day: int, step: int) -> str:
    """File name ``label_AA_BB_CCC_DD.png`` for (view, plant, day, step)."""
    for name, v, hi in (("view", view, 99), ("plant", plant, 99), ("day", day, 999), ("step", step, 99)):
        if not (isinstance(v, (int, np.integer)) and 0 <= v <= hi):
            raise ValueError(f"`{name}` must be an integer in [0, {hi}], got {v!r}.")
    return f"label_{view:02d}_{plant:02d}_{day:03d}_{step:02d}.png"


def parse_komatsuna_name(
    path: PathLike,
    hours_per_day: float = 24.0,
    hours_per_step: float = 4.0,
    time_fn: Callable[[int, int, int, int], float] | None = None,
) -> dict[str, Any]:
    """Parse ``label_AA_BB_CCC_DD.png``.

    Args:
        path: file path or name.
        hours_per_day: hours per ``CCC`` unit.
        hours_per_step: hours per ``DD`` unit.
        time_fn: optional ``(AA, BB, CCC, DD) -> hours`` replacing the linear rule.

    Returns:
        ``{"view", "plant", "day", "step", "hours", "series"}`` with ``series = "AA_BB"``.

    Raises:
        ValueError: the name does not follow the pattern.
    """
    name = Path(path).name
    m = KOMATSUNA_PATTERN.match(name)
    if m is None:
        raise ValueError(f"'{path}' does not match the Komatsuna pattern label_AA_BB_CCC_DD.png.")
    aa, bb, ccc, dd = (int(g) for g in m.groups())
    hours = float(time_fn(aa, bb, ccc, dd)) if time_fn is not None else hours_per_day * ccc + hours_per_step * dd
    return {"view": aa, "plant": bb, "day": ccc, "step": dd, "hours": hours, "series": f"{aa:02d}_{bb:02d}"}


def _read_rgb(path: PathLike) -> np.ndarray:
    from PIL import Image

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"label image '{path}' does not exist.")
    try:
        with Image.open(path) as im:
            im.load()
            arr = np.asarray(im.convert("RGB"), dtype=np.uint8)
    except Exception as e:  # noqa: BLE001
        raise DataLoadError(f"cannot read label image '{path}': {type(e).__name__}: {e}") from e
    return arr


def _codes(rgb: np.ndarray) -> np.ndarray:
    return (rgb[..., 0].astype(np.int64) << 16) | (rgb[..., 1].astype(np.int64) << 8) | rgb[..., 2].astype(np.int64)


def _rgb_of(code: int) -> RGB:
    return (int(code >> 16) & 255, int(code >> 8) & 255, int(code) & 255)


def decode_label_png(path: PathLike, palette: Mapping[RGB, int] | None = None) -> tuple[np.ndarray, dict[int, RGB]]:
    """Decode an RGB-coded label PNG into an integer label map.

    Args:
        path: PNG file (RGB, RGBA or palette mode; alpha is ignored).
        palette: optional ``(r, g, b) -> label id``; None numbers the distinct non-black colours of this
            file 1, 2, ... in increasing ``0xRRGGBB`` order (use :func:`series_palette` to keep leaf ids
            consistent over a time series).

    Returns:
        ``(labels, colours)``: ``labels`` int64 ``(H, W)`` with 0 = background (black); ``colours`` maps
        every label id present to its RGB code.

    Raises:
        FileNotFoundError: missing file.
        DataLoadError: unreadable image, or a colour that is not in ``palette``.
    """
    rgb = _read_rgb(path)
    codes = _codes(rgb)
    uniq, inverse = np.unique(codes, return_inverse=True)
    inverse = inverse.reshape(codes.shape)
    if palette is None:
        ids = np.zeros(len(uniq), dtype=np.int64)
        nonzero = [i for i, c in enumerate(uniq) if c != 0]
        for lab, i in enumerate(nonzero, start=1):
            ids[i] = lab
    else:
        table = {(int(r) << 16) | (int(g) << 8) | int(b): int(v) for (r, g, b), v in palette.items()}
        unknown = [_rgb_of(c) for c in uniq if c != 0 and c not in table]
        if unknown:
            raise DataLoadError(f"label image '{path}' has colours not in the palette: {unknown[:10]}.")
        ids = np.array([0 if c == 0 else table[int(c)] for c in uniq], dtype=np.int64)
    labels = ids[inverse]
    colours = {int(ids[i]): _rgb_of(int(c)) for i, c in enumerate(uniq) if c != 0}
    return labels, colours


def encode_label_png(labels: np.ndarray, colours: Mapping[int, RGB], path: PathLike) -> Path:
    """Write an integer label map ``(H, W)`` as an RGB PNG (0 -> black).

    Raises:
        ValueError: a label without a colour, a black colour for a leaf, or two labels sharing a colour.
    """
    from PIL import Image

    labels = np.asarray(labels)
    if labels.ndim != 2:
        raise ValueError(f"`labels` must be (H, W), got {labels.shape}.")
    present = [int(v) for v in np.unique(labels) if v != 0]
    missing = [v for v in present if v not in colours]
    if missing:
        raise ValueError(f"`colours` has no entry for labels {missing}.")
    used = [tuple(colours[v]) for v in colours if v != 0]
    if (0, 0, 0) in used or len(set(used)) != len(used):
        raise ValueError("`colours` must give every leaf a distinct, non-black colour.")
    lut = np.zeros((max([0, *colours.keys()]) + 1, 3), dtype=np.uint8)
    for v, c in colours.items():
        lut[int(v)] = c
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(lut[labels]).save(path, format="PNG")
    return path


def series_palette(paths: Sequence[PathLike]) -> dict[RGB, int]:
    """One palette for a time series: the union of all non-black colours, numbered 1.. in code order."""
    codes = set()
    for p in paths:
        c = np.unique(_codes(_read_rgb(p)))
        codes.update(int(x) for x in c if x != 0)
    return {_rgb_of(c): i for i, c in enumerate(sorted(codes), start=1)}


def scan_komatsuna(
    root: PathLike,
    hours_per_day: float = 24.0,
    hours_per_step: float = 4.0,
    time_fn: Callable[[int, int, int, int], float] | None = None,
) -> dict[str, list[dict[str, Any]]]:
    """List the label maps under ``root/multi_label`` (or ``root`` itself), grouped by series ``"AA_BB"``.

    Returns:
        ``{series: [frame, ...]}``, frames sorted by time, each ``{path, view, plant, day, step, hours}``.

    Raises:
        FileNotFoundError: no folder, or no file matching the pattern.
        ValueError: two files of a series at the same time.
    """
    root = Path(root)
    folder = root / "multi_label" if (root / "multi_label").is_dir() else root
    if not folder.is_dir():
        raise FileNotFoundError(f"Komatsuna folder '{folder}' does not exist.")
    series: dict[str, list[dict[str, Any]]] = {}
    for p in sorted(folder.iterdir()):
        if not KOMATSUNA_PATTERN.match(p.name):
            continue
        info = parse_komatsuna_name(p, hours_per_day, hours_per_step, time_fn)
        info["path"] = str(p.resolve())
        series.setdefault(info["series"], []).append(info)
    if not series:
        raise FileNotFoundError(f"no label_AA_BB_CCC_DD.png files in '{folder}'.")
    for key, frames in series.items():
        frames.sort(key=lambda f: f["hours"])
        times = [f["hours"] for f in frames]
        if len(set(times)) != len(times):
            raise ValueError(f"series {key} in '{folder}' has two frames at the same time: {times}.")
    return series


def komatsuna_pairs(
    root: PathLike,
    pairing: str = "first",
    max_interval_hours: float | None = None,
    hours_per_day: float = 24.0,
    hours_per_step: float = 4.0,
    time_fn: Callable[[int, int, int, int], float] | None = None,
) -> list[dict[str, Any]]:
    """(frame, later frame, hours) pairs for a plant datalist.

    Args:
        root: dataset folder (containing ``multi_label/``) or the ``multi_label`` folder itself.
        pairing: ``"first"`` (first frame of a series -> every later frame), ``"consecutive"``, or ``"all"``
            (every ordered pair).
        max_interval_hours: drop pairs further apart than this.
        hours_per_day, hours_per_step, time_fn: see :func:`parse_komatsuna_name`.

    Returns:
        entries ``{source, target, subject, view, plant, source_hours, target_hours, interval_hours}``
        (``subject`` = series id ``"AA_BB"``), ordered by series then time.

    Raises:
        ValueError: unknown ``pairing``, or an hour count that is not a finite number > 0 (checked before the
            folder is read).
    """
    if pairing not in ("first", "consecutive", "all"):
        raise ValueError(f"`pairing` must be 'first', 'consecutive' or 'all', got {pairing!r}.")
    if time_fn is None:  # a time_fn replaces the linear rule, and with it these two
        check_real(hours_per_day, "hours_per_day", 0.0, strict=True)
        check_real(hours_per_step, "hours_per_step", 0.0, strict=True)
    if max_interval_hours is not None:
        check_real(max_interval_hours, "max_interval_hours", 0.0, strict=True)
    entries = []
    for key, frames in sorted(scan_komatsuna(root, hours_per_day, hours_per_step, time_fn).items()):
        n = len(frames)
        if pairing == "first":
            idx = [(0, j) for j in range(1, n)]
        elif pairing == "consecutive":
            idx = [(j - 1, j) for j in range(1, n)]
        else:
            idx = [(i, j) for i in range(n) for j in range(i + 1, n)]
        for i, j in idx:
            a, b = frames[i], frames[j]
            dt = b["hours"] - a["hours"]
            if max_interval_hours is not None and dt > max_interval_hours:
                continue
            entries.append(
                {
                    "source": a["path"],
                    "target": b["path"],
                    "subject": key,
                    "view": a["view"],
                    "plant": a["plant"],
                    "source_hours": a["hours"],
                    "target_hours": b["hours"],
                    "interval_hours": dt,
                }
            )
    return entries
