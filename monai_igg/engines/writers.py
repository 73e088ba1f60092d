"""Writers for IGG samples: NIfTI (with the template's affine), PNG montages with DetJac maps, animated
GIFs and confidence-map PNGs.

PNGs and GIFs use PIL only. Intensities are scaled with one ``(vmin, vmax)`` for the whole sequence
(default: its min / max) so that frames are comparable. DetJac maps use a diverging map on
``log(J)`` (blue: shrinkage, white: no change, red: expansion, clipped at ``detjac_range``) and paint
folded voxels (``J <= 0``) black. 3D volumes are shown through one slice (``slice_axis``,
``slice_index``; default the central slice of the last axis). PNG figures explain themselves: columns carry
the frame times, rows their content, heat-map rows a colour bar with numbers, and a legend below names the
colours, the intensity window and the slice (text in matplotlib's bundled DejaVu Sans, drawn by PIL).
"""

from __future__ import annotations

import functools
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from monai.utils import convert_to_numpy
from PIL import Image

from monai_igg.engines.figure_layout import (  # noqa: F401 (detjac_colormap is re-exported)
    _MEASURE,
    _MIN_FOOTER_WIDTH,
    _bbox,
    _ColorBar,
    _detjac_bar,
    _draw_text,
    _figure,
    _fmt_num,
    _font,
    _gray,
    _grid,
    _heat,
    _heat_bar,
    _Row,
    _slice,
    _slice_note,
    _text_wh,
    _time_labels,
    _wrap,
    detjac_colormap,
)

__all__ = [
    "save_sequence_nifti",
    "save_samples_nifti",
    "sequence_montage",
    "save_montage_png",
    "save_gif",
    "save_confidence_png",
    "detjac_colormap",
]


# MONAI's converter: MetaTensor or tensor on any device, array or nested sequence -> float32 array
_np = functools.partial(convert_to_numpy, dtype=np.float32, wrap_sequence=True)


def _affine_of(template: Any, affine: Any) -> torch.Tensor | None:
    if affine is not None:
        return torch.as_tensor(np.asarray(affine), dtype=torch.float64)
    if template is not None and hasattr(template, "affine"):
        return torch.as_tensor(template.affine, dtype=torch.float64)
    return None


def save_sequence_nifti(images: torch.Tensor, output_dir: str | os.PathLike, name: str = "sample",
                        template: Any = None, affine: Any = None, detjac: torch.Tensor | None = None,
                        output_ext: str = ".nii.gz") -> list[Path]:
    """Write one sequence to NIfTI with MONAI ``SaveImage``.

    Single-channel sequences become one 4D file whose 4th (time) axis holds the frames; multi-channel
    sequences one file per frame. ``detjac`` (if given) is written the same way.

    Args:
        images: ``(T+1, C, *S)``.
        output_dir: folder (created).
        name: file stem (``{name}_images``, ``{name}_detjac``).
        template: a MONAI ``MetaTensor`` whose affine is used (the generated frames live on its grid).
        affine: an explicit 4x4 affine (overrides the template's); identity when neither is given.
        detjac: ``(T+1, 1, *S)``.
        output_ext: file extension.

    Returns:
        the written paths.

    Raises:
        ValueError: wrong ranks.
    """
    from monai.data import MetaTensor
    from monai.transforms import SaveImage

    out = Path(output_dir)
    out.mkdir(parents=True, exist_ok=True)
    aff = _affine_of(template, affine)
    if aff is None:
        aff = torch.eye(4, dtype=torch.float64)
    saver = SaveImage(output_dir=str(out), output_postfix="", output_ext=output_ext, separate_folder=False,
                      print_log=False, resample=False)
    written: list[Path] = []

    def _write(arr: torch.Tensor, stem: str) -> None:
        data = MetaTensor(arr.detach().float().cpu(), affine=aff.clone(), meta={"filename_or_obj": stem})
        saver(data)
        # SaveImage adds "_<postfix>" only for a non-empty postfix
        written.append(out / f"{stem}{output_ext}")

    for key, seq in (("images", images), ("detjac", detjac)):
        if seq is None:
            continue
        if seq.ndim not in (4, 5):
            raise ValueError(f"{key} must be (T+1, C, *S) with 2 or 3 spatial dims, got shape {tuple(seq.shape)}.")
        if seq.shape[1] == 1:
            _write(seq[:, 0], f"{name}_{key}")  # frames on the NIfTI time axis
        else:
            for t in range(seq.shape[0]):
                _write(seq[t], f"{name}_{key}_t{t:02d}")
    return written


def save_samples_nifti(result: Any, output_dir: str | os.PathLike, template: Any = None, affine: Any = None,
                       prefix: str = "sample") -> list[Path]:
    """Write every sample of an :class:`~monai_igg.engines.sampler.IGGSample` (images and DetJac)."""
    paths: list[Path] = []
    for i in range(len(result)):
        tmpl = template
        if template is not None and isinstance(template, torch.Tensor) and template.ndim == result.images.ndim - 1:
            tmpl = template[int(result.template_index[i])]
        paths += save_sequence_nifti(result.images[i], output_dir, f"{prefix}{i:03d}", template=tmpl,
                                     affine=affine, detjac=result.detjac[i])
    return paths


def _seq_check(images: Any, name: str = "images") -> tuple[np.ndarray, int]:
    x = _np(images)
    if x.ndim not in (4, 5):
        raise ValueError(f"{name} must be (T+1, C, *S) with 2 or 3 spatial dims, got shape {x.shape}.")
    return x, x.ndim - 2


def _window_note(lo: float, hi: float, channels: int) -> str:
    """Legend line for the intensity rows, naming what :func:`_gray` shows of ``channels``."""
    shown = "RGB (3 channels)" if channels == 3 else "grey" if channels == 1 else f"grey (channel 0 of {channels})"
    return f"{shown}: intensity window [{_fmt_num(lo)}, {_fmt_num(hi)}] shared by all frames."


def sequence_montage(images: Any, detjac: Any = None, vmin: float | None = None, vmax: float | None = None,
                     detjac_range: tuple[float, float] = (0.5, 2.0), zoom: int = 2, slice_axis: int = -1,
                     slice_index: int | None = None, labels: bool = True, times: Sequence[float] | None = None,
                     time_unit: str = "", font_size: int | None = None) -> Image.Image:
    """A montage: frames in the first row ("image"), their DetJac maps (if given) in the second ("DetJac").

    With ``labels`` every column is labelled with its frame time, every row with its content, the DetJac
    row gets a colour bar of :func:`detjac_colormap` on ``detjac_range`` (log scale, ticks at the ends,
    at 1 and at powers of two that fit) and a legend below explains the colours (black: folded, J <= 0),
    the intensity window and, for 3D, the slice shown.

    Args:
        images: ``(T+1, C, *S)`` with 2 or 3 spatial dims; 3 channels are shown as RGB, otherwise channel 0.
        detjac: ``(T+1, 1, *S)`` or ``None``.
        vmin, vmax: intensity window (default: the sequence's min / max).
        detjac_range: ``(low, high)`` DetJac values mapped to full blue / full red, ``0 < low < 1 < high``.
        zoom: integer up-scaling (nearest) of every tile.
        slice_axis, slice_index: slice of a 3D volume (default: the central slice of the last axis).
        labels: annotate (frame times, row names, colour bar, legend); ``False`` gives the bare tile grid.
        times: ``(T+1,)`` frame times (e.g. years); default ``t = k/T``, the fraction of the time span.
        time_unit: unit appended to ``times`` (e.g. ``"y"``, ``"h"``).
        font_size: text height in pixels (default: from the zoomed tile size, 11-16).

    Returns:
        a PIL RGB image.

    Raises:
        ValueError: wrong ranks, ``detjac`` not matching ``images``, ``times`` without ``T+1`` entries or an
            invalid ``detjac_range``.
    """
    x, sd = _seq_check(images)
    col_labels = _time_labels(x.shape[0], times, time_unit)
    xs = _slice(x, sd, slice_axis, slice_index)
    lo = float(xs.min()) if vmin is None else vmin
    hi = float(xs.max()) if vmax is None else vmax
    rows = [_Row([_gray(f, lo, hi) for f in xs], "image")]
    if detjac is not None:
        j, _ = _seq_check(detjac, "detjac")
        if j.shape[0] != x.shape[0] or j.shape[2:] != x.shape[2:]:
            raise ValueError(f"detjac shape {j.shape} does not match images {x.shape}.")
        js = _slice(j, sd, slice_axis, slice_index)
        rows.append(_Row([detjac_colormap(f[0], detjac_range) for f in js], "DetJac", _detjac_bar(detjac_range)))
    if not labels:
        return _grid([r.tiles for r in rows], zoom)
    footer = []
    if detjac is not None:
        dlo, dhi = (_fmt_num(float(v)) for v in detjac_range)
        footer.append(f"DetJac J (log scale, clipped to [{dlo}, {dhi}]): blue: shrinkage (J<1), white: no change "
                      "(J=1), red: expansion (J>1); black: folded (J<=0).")
    footer.append(_window_note(lo, hi, x.shape[1]))
    if times is None:
        footer.append("t = k/T: fraction of the sequence's time span.")
    footer += _slice_note(x, sd, slice_axis, slice_index)
    return _figure(rows, col_labels, zoom, footer, font_size)


def save_montage_png(images: Any, path: str | os.PathLike, detjac: Any = None, **kwargs: Any) -> Path:
    """Write :func:`sequence_montage` to ``path`` (PNG).

    Args:
        images: ``(T+1, C, *S)``.
        path: the PNG file (its folder is created).
        detjac: ``(T+1, 1, *S)`` or ``None``.
        kwargs: :func:`sequence_montage`'s options (``zoom``, ``detjac_range``, ``times``, ``time_unit`` ...).

    Returns:
        the path.
    """
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    sequence_montage(images, detjac, **kwargs).save(p)
    return p


def save_gif(images: Any, path: str | os.PathLike, duration_ms: int = 250, loop: int = 0, zoom: int = 2,
             vmin: float | None = None, vmax: float | None = None, slice_axis: int = -1,
             slice_index: int | None = None) -> Path:
    """Animated GIF of a sequence ``(T+1, C, *S)`` (one frame per time point); returns the path."""
    x, sd = _seq_check(images)
    xs = _slice(x, sd, slice_axis, slice_index)
    lo = float(xs.min()) if vmin is None else vmin
    hi = float(xs.max()) if vmax is None else vmax
    frames = []
    for f in xs:
        im = Image.fromarray(_gray(f, lo, hi))
        frames.append(im.resize((im.width * zoom, im.height * zoom), Image.NEAREST))
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    frames[0].save(p, save_all=True, append_images=frames[1:], duration=int(duration_ms), loop=int(loop))
    return p


def _band_multiplier(mean: np.ndarray, std: Any, lower: np.ndarray, upper: np.ndarray) -> float | None:
    """``k`` with ``lower = mean - k std`` and ``upper = mean + k std``, or ``None`` if the band is not of that form.

    Read from the data rather than assumed, so that the labels stay true for bands built another way.
    """
    if std is None:
        return None
    s = _np(std)
    if s.shape != mean.shape or lower.shape != mean.shape or upper.shape != mean.shape:
        return None
    ss = float((s.astype(np.float64) ** 2).sum())
    if not ss > 0:
        return None
    below, above = (mean - lower).astype(np.float64), (upper - mean).astype(np.float64)
    k_lo, k_up = float((below * s).sum() / ss), float((above * s).sum() / ss)
    # float32 rounding of mean -/+ k std is relative to |mean|, hence the second tolerance term
    tol = 1e-3 * abs(k_lo) * float(np.abs(s).max()) + 1e-5 * float(np.abs(mean).max()) + 1e-12
    if not (k_lo > 0 and abs(k_lo - k_up) <= 1e-3 * k_lo):
        return None
    if float(np.abs(below - k_lo * s).max()) > tol or float(np.abs(above - k_lo * s).max()) > tol:
        return None
    return k_lo


def _confidence_row_labels(k: float | None) -> list[str]:
    """Row labels (LB, mean, UB, band width) for a band ``mean -/+ k std`` (``k=None``: unknown form)."""
    if k is None:
        return ["lower bound (LB)", "mean", "upper bound (UB)", "band width\nUB - LB"]
    ks, k2 = _fmt_num(k), _fmt_num(2 * k)
    return [f"lower bound (LB)\nmean - {ks} std", "mean", f"upper bound (UB)\nmean + {ks} std",
            f"band width\nUB - LB = {k2} std"]


def save_confidence_png(band: Any, path: str | os.PathLike, zoom: int = 2, slice_axis: int = -1,
                        slice_index: int | None = None, vmin: float | None = None,
                        vmax: float | None = None, labels: bool = True, times: Sequence[float] | None = None,
                        time_unit: str = "", font_size: int | None = None) -> Path:
    """Confidence maps of a :class:`~monai_igg.engines.sampler.ConfidenceBand`, one column per frame.

    Rows: lower bound (LB), mean, upper bound (UB) in grey (one intensity window, default the mean's min /
    max) and the band width UB - LB as a heat map (black 0, red, yellow, white at its maximum). With
    ``labels`` the rows are named (``"mean - 2 std"`` etc. when ``lower`` / ``upper`` are ``mean -/+ k std``),
    the columns carry the frame times, the heat row gets a colour bar with its numeric range and a legend
    below gives the number of samples, the intensity window and, for 3D, the slice shown.

    Args:
        band: has ``mean``, ``lower``, ``upper`` ``(T+1, C, *S)``; ``std`` and ``num_samples`` are optional.
        path: the PNG file (its folder is created).
        zoom: integer up-scaling (nearest) of every tile.
        slice_axis, slice_index: slice of a 3D volume (default: the central slice of the last axis).
        vmin, vmax: intensity window of the grey rows (default: the mean's min / max).
        labels: annotate (frame times, row names, colour bar, legend); ``False`` gives the bare tile grid.
        times: ``(T+1,)`` frame times (e.g. years); default ``t = k/T``, the fraction of the time span.
        time_unit: unit appended to ``times`` (e.g. ``"y"``, ``"h"``).
        font_size: text height in pixels (default: from the zoomed tile size, 11-16).

    Returns:
        the path.

    Raises:
        ValueError: wrong ranks or ``times`` without ``T+1`` entries.
    """
    mean, _ = _seq_check(band.mean, "band.mean")
    sd = mean.ndim - 2
    col_labels = _time_labels(mean.shape[0], times, time_unit)
    lower, upper = _np(band.lower), _np(band.upper)
    ms, ls, us = (_slice(a, sd, slice_axis, slice_index) for a in (mean, lower, upper))
    lo = float(ms.min()) if vmin is None else vmin
    hi = float(ms.max()) if vmax is None else vmax
    width = us - ls
    wmax = float(width.max())
    tiles = [[_gray(f, lo, hi) for f in ls], [_gray(f, lo, hi) for f in ms], [_gray(f, lo, hi) for f in us],
             [_heat(f[0], wmax) for f in width]]
    if labels:
        names = _confidence_row_labels(_band_multiplier(mean, getattr(band, "std", None), lower, upper))
        rows = [_Row(t, n) for t, n in zip(tiles[:3], names[:3])] + [_Row(tiles[3], names[3], _heat_bar(wmax))]
        n = getattr(band, "num_samples", None)
        footer = [f"Pixel-wise confidence band over {n} samples." if n is not None else "Pixel-wise confidence band.",
                  _window_note(lo, hi, mean.shape[1]),
                  f"band width: heat map from 0 (black) to its maximum {_fmt_num(wmax)} (white)"
                  + (", channel 0." if mean.shape[1] > 1 else ".")]
        if times is None:
            footer.append("t = k/T: fraction of the sequence's time span.")
        footer += _slice_note(mean, sd, slice_axis, slice_index)
        img = _figure(rows, col_labels, zoom, footer, font_size)
    else:
        img = _grid(tiles, zoom)
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    img.save(p)
    return p
