"""Layout of the self-explaining PNG figures of :mod:`monai_igg.engines.writers`: slices, grey and DetJac
colour maps, tile grids, and the annotated figure (column labels, row labels, colour bars with numbers, a
legend) drawn by PIL in matplotlib's bundled DejaVu Sans.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from monai.utils import convert_to_numpy
from PIL import Image, ImageDraw, ImageFont

__all__ = ["detjac_colormap"]

# MONAI's converter: MetaTensor or tensor on any device, array or nested sequence -> float32 array
_np = functools.partial(convert_to_numpy, dtype=np.float32, wrap_sequence=True)


# ------------------------------------------------------------------------------------------ PNG / GIF
def _slice(x: np.ndarray, spatial: int, slice_axis: int, slice_index: int | None) -> np.ndarray:
    """``(..., *S)`` -> ``(..., H, W)``: a 3D volume's slice; 2D unchanged."""
    if spatial == 2:
        return x
    axis = x.ndim - 3 + (slice_axis % 3)
    idx = x.shape[axis] // 2 if slice_index is None else int(slice_index)
    return np.take(x, idx, axis=axis)


def _slice_note(x: np.ndarray, spatial: int, slice_axis: int, slice_index: int | None) -> list[str]:
    """Legend line naming the slice :func:`_slice` takes (none for 2D)."""
    if spatial == 2:
        return []
    axis = slice_axis % 3
    size = x.shape[x.ndim - 3 + axis]
    idx = size // 2 if slice_index is None else int(slice_index) % size
    return [f"3D volume: slice {idx} of {size} along spatial axis {axis}."]


def _gray(img: np.ndarray, vmin: float, vmax: float) -> np.ndarray:
    """``(C, H, W)`` -> uint8 RGB ``(H, W, 3)`` (first channel; 3 channels shown as RGB)."""
    scale = vmax - vmin if vmax > vmin else 1.0
    u = np.clip((img - vmin) / scale, 0.0, 1.0)
    rgb = np.moveaxis(u[:3], 0, -1) if u.shape[0] == 3 else np.repeat(u[0][..., None], 3, axis=-1)
    return (rgb * 255 + 0.5).astype(np.uint8)


def detjac_colormap(j: np.ndarray, detjac_range: tuple[float, float] = (0.5, 2.0)) -> np.ndarray:
    """``(H, W)`` Jacobian determinants -> uint8 RGB: blue < 1 < red on a log scale, black where J <= 0."""
    lo, hi = detjac_range
    if not 0 < lo < 1 < hi:
        raise ValueError(f"detjac_range must satisfy 0 < low < 1 < high, got {detjac_range}.")
    logj = np.log(np.clip(j, 1e-12, None))
    v = np.where(logj < 0, -np.clip(logj / math.log(lo), 0, 1), np.clip(logj / math.log(hi), 0, 1))
    r = np.where(v < 0, 1 + v, 1.0)
    g = 1 - np.abs(v)
    b = np.where(v > 0, 1 - v, 1.0)
    rgb = np.stack([r, g, b], axis=-1)
    rgb[j <= 0] = 0.0
    return (rgb * 255 + 0.5).astype(np.uint8)


def _heat(x: np.ndarray, vmax: float) -> np.ndarray:
    u = np.clip(x / vmax, 0, 1) if vmax > 0 else np.zeros_like(x)
    rgb = np.stack([np.clip(3 * u, 0, 1), np.clip(3 * u - 1, 0, 1), np.clip(3 * u - 2, 0, 1)], axis=-1)
    return (rgb * 255 + 0.5).astype(np.uint8)


def _grid(tiles: Sequence[Sequence[np.ndarray]], zoom: int, gap: int = 2,
          labels: Sequence[str] | None = None) -> Image.Image:
    """The bare tile grid (``labels=False`` in the figure writers)."""
    rows, cols = len(tiles), max(len(r) for r in tiles)
    h, w = tiles[0][0].shape[:2]
    h, w = h * zoom, w * zoom
    top = 12 if labels else 0
    canvas = Image.new("RGB", (cols * (w + gap) + gap, top + rows * (h + gap) + gap), (255, 255, 255))
    for r, row in enumerate(tiles):
        for c, tile in enumerate(row):
            im = Image.fromarray(tile).resize((w, h), Image.NEAREST)
            canvas.paste(im, (gap + c * (w + gap), top + gap + r * (h + gap)))
    if labels:
        draw = ImageDraw.Draw(canvas)
        for c, text in enumerate(labels):
            draw.text((gap + c * (w + gap) + 2, 0), text, fill=(0, 0, 0))
    return canvas


# --------------------------------------------------------------------------- annotated figures (PIL)
_GAP, _PAD, _LINE_SPACING = 2, 4, 2
_INK, _OUTLINE, _FRAME, _PAPER = (0, 0, 0), (96, 96, 96), (200, 200, 200), (255, 255, 255)
_MIN_FOOTER_WIDTH = 260
_MEASURE = ImageDraw.Draw(Image.new("RGB", (1, 1)))


@functools.lru_cache(maxsize=8)
def _font(size: int) -> Any:
    """A TrueType font of ``size`` pixels.

    matplotlib (a dependency) ships DejaVu Sans, so figures look the same on every machine; PIL's default
    font is the fallback (scalable from Pillow 10.1, a fixed small bitmap before).
    """
    try:
        import matplotlib

        return ImageFont.truetype(str(Path(matplotlib.get_data_path()) / "fonts" / "ttf" / "DejaVuSans.ttf"), size)
    except (ImportError, OSError):
        pass
    try:
        return ImageFont.load_default(size=size)
    except TypeError:
        return ImageFont.load_default()


def _bbox(text: str, font: Any) -> tuple[int, int, int, int]:
    return tuple(int(v) for v in _MEASURE.multiline_textbbox((0, 0), text, font=font, spacing=_LINE_SPACING))


def _text_wh(text: str, font: Any) -> tuple[int, int]:
    if not text:
        return 0, 0
    x0, y0, x1, y1 = _bbox(text, font)
    return x1 - min(x0, 0), y1 - min(y0, 0)


def _draw_text(draw: ImageDraw.ImageDraw, text: str, font: Any, x: float, y: float, align: str = "left",
               valign: str = "top") -> None:
    """Draw ``text`` with its ink box left/centre-aligned at ``x`` and top/centre-aligned at ``y``.

    Positions come from the ink box rather than PIL anchors, which bitmap fonts do not support.
    """
    x0, y0, x1, y1 = _bbox(text, font)
    dx = x - x0 if align == "left" else x - (x0 + x1) / 2
    dy = y - y0 if valign == "top" else y - (y0 + y1) / 2
    draw.multiline_text((round(dx), round(dy)), text, font=font, fill=_INK, spacing=_LINE_SPACING)


def _wrap(text: str, font: Any, width: int) -> list[str]:
    lines: list[str] = []
    for paragraph in text.split("\n"):
        line = ""
        for word in paragraph.split():
            cand = f"{line} {word}" if line else word
            if line and _text_wh(cand, font)[0] > width:
                lines.append(line)
                line = word
            else:
                line = cand
        lines.append(line)
    return lines


def _fmt_num(v: float) -> str:
    """Short tick / time label: 3 significant digits, no exponent for large values (hours)."""
    return f"{v:.0f}" if abs(v) >= 1000 else f"{v:.3g}"


@dataclass
class _ColorBar:
    """A vertical colour bar beside one row.

    Attributes:
        colors: maps positions ``u`` in ``[0, 1]`` (``(n,)``, 0 = bottom) to uint8 RGB ``(n, 3)``.
        ticks: ``(u, label)`` in priority order; lower-priority ticks that would overlap are dropped.
    """

    colors: Callable[[np.ndarray], np.ndarray]
    ticks: list[tuple[float, str]]


@dataclass
class _Row:
    tiles: list[np.ndarray]
    label: str
    bar: _ColorBar | None = None


def _detjac_bar(detjac_range: tuple[float, float]) -> _ColorBar:
    """The colour bar of :func:`detjac_colormap`: log-spaced from ``low`` (bottom) to ``high`` (top)."""
    lo, hi = float(detjac_range[0]), float(detjac_range[1])
    detjac_colormap(np.ones(1), (lo, hi))  # same range check as the tiles, before any drawing
    span = math.log(hi / lo)

    def pos(j: float) -> float:
        return math.log(j / lo) / span

    # powers of two between the ends: "nice" values on a log axis, nearest to 1 first
    k0, k1 = math.ceil(math.log2(lo)), math.floor(math.log2(hi))
    inner = sorted((2.0**k for k in range(k0, k1 + 1) if lo < 2.0**k < hi and k != 0), key=lambda j: abs(math.log(j)))
    ticks = [(pos(j), _fmt_num(j)) for j in (lo, hi, 1.0, *inner)]
    return _ColorBar(lambda u: detjac_colormap(lo * (hi / lo) ** u, (lo, hi)), ticks)


def _heat_bar(vmax: float) -> _ColorBar:
    """The colour bar of :func:`_heat` on ``[0, vmax]``."""
    if not vmax > 0:
        return _ColorBar(lambda u: _heat(np.zeros_like(u), 0.0), [(0.0, "0")])
    return _ColorBar(lambda u: _heat(u * vmax, vmax), [(0.0, "0"), (1.0, _fmt_num(vmax)), (0.5, _fmt_num(vmax / 2))])


def _time_labels(num_frames: int, times: Sequence[float] | None, time_unit: str) -> list[str]:
    """Column labels ``t=...`` for ``num_frames`` frames.

    Raises:
        ValueError: ``times`` without exactly one entry per frame.
    """
    if times is None:
        t = num_frames - 1
        return [f"t={k / t:.2f}" if t else "t=0.00" for k in range(num_frames)]
    ts = _np(times).reshape(-1)
    if ts.size != num_frames:
        raise ValueError(f"times has {ts.size} entries but the sequence has {num_frames} frames (T+1); "
                         "pass one time per frame.")
    unit = f" {time_unit}" if time_unit else ""
    return [f"t={_fmt_num(float(v))}{unit}" for v in ts]


def _figure(rows: Sequence[_Row], col_labels: Sequence[str], zoom: int, footer: Sequence[str],
            font_size: int | None = None) -> Image.Image:
    """Lay out tiles with column labels on top, row labels on the left, colour bars on the right, footer below.

    Tiles keep their zoomed pixels exactly (nearest up-scaling, no resampling by the layout).

    Args:
        rows: the rows; every tile is uint8 RGB ``(H, W, 3)`` of one common size.
        col_labels: one label per column.
        zoom: integer up-scaling of the tiles.
        footer: legend paragraphs, wrapped to the figure's width.
        font_size: text height in pixels (default: from the zoomed tile size).

    Returns:
        a PIL RGB image.
    """
    h, w = (s * zoom for s in rows[0].tiles[0].shape[:2])
    # text scales with the tiles so that zoomed figures stay balanced; 11 px is the smallest legible size
    fs = int(font_size) if font_size else int(np.clip(round(min(h, w) / 10), 11, 16))
    font = _font(fs)
    line_h = _text_wh("t=0.5Ag", font)[1]
    cols = max(len(r.tiles) for r in rows)

    col_w = max([w] + [_text_wh(s, font)[0] + 2 * _PAD for s in col_labels])  # labels never overlap
    header_h = line_h + 2 * _PAD
    left_w = max(_text_wh(r.label, font)[0] for r in rows) + 2 * _PAD
    bars = [r.bar for r in rows if r.bar is not None]
    bar_w = max(10, fs)
    tick_w = max((_text_wh(s, font)[0] for b in bars for _, s in b.ticks), default=0)
    legend_w = _PAD + bar_w + 5 + tick_w + _PAD if bars else 0
    # a colour bar needs room for at least its end and middle ticks
    row_h = [max(h, _text_wh(r.label, font)[1] + 2 * _PAD, 3 * (line_h + 2) if r.bar else 0) for r in rows]
    grid_w = cols * (col_w + _GAP) + _GAP
    content_w = left_w + grid_w + legend_w
    lines = [ln for text in footer for ln in _wrap(text, font, max(content_w, _MIN_FOOTER_WIDTH) - 2 * _PAD)]
    width = max([content_w] + [_text_wh(ln, font)[0] + 2 * _PAD for ln in lines])
    grid_h = sum(rh + _GAP for rh in row_h) + _GAP
    footer_h = len(lines) * (line_h + _LINE_SPACING) + 2 * _PAD if lines else 0
    canvas = Image.new("RGB", (width, header_h + grid_h + footer_h), _PAPER)
    draw = ImageDraw.Draw(canvas)

    for c, text in enumerate(col_labels):
        _draw_text(draw, text, font, left_w + _GAP + c * (col_w + _GAP) + col_w / 2, _PAD, align="centre")
    y = header_h + _GAP
    for r, rh in zip(rows, row_h):
        _draw_text(draw, r.label, font, _PAD, y + rh / 2, valign="centre")
        for c, tile in enumerate(r.tiles):
            im = Image.fromarray(tile).resize((w, h), Image.NEAREST)
            tx, ty = left_w + _GAP + c * (col_w + _GAP) + (col_w - w) // 2, y + (rh - h) // 2
            canvas.paste(im, (tx, ty))
            # a thin frame in the gap: white tiles (J = 1, t = 0) would otherwise merge with the paper
            draw.rectangle((tx - 1, ty - 1, tx + w, ty + h), outline=_FRAME)
        if r.bar is not None:
            x0 = left_w + grid_w + _PAD
            u = 1.0 - np.arange(rh) / max(rh - 1, 1)  # top row = high end
            strip = np.repeat(r.bar.colors(u)[:, None, :], bar_w, axis=1)
            canvas.paste(Image.fromarray(np.ascontiguousarray(strip, dtype=np.uint8)), (x0, y))
            draw.rectangle((x0 - 1, y - 1, x0 + bar_w, y + rh), outline=_OUTLINE)
            placed: list[float] = []
            for pos, text in r.bar.ticks:
                ty = y + (1.0 - pos) * (rh - 1)
                if any(abs(ty - p) < line_h + 1 for p in placed):
                    continue
                placed.append(ty)
                draw.line((x0 + bar_w, round(ty), x0 + bar_w + 3, round(ty)), fill=_INK)
                cy = min(max(ty, y + line_h / 2), y + rh - line_h / 2)  # keep end labels inside the row
                _draw_text(draw, text, font, x0 + bar_w + 5, cy, valign="centre")
        y += rh + _GAP
    for i, ln in enumerate(lines):
        _draw_text(draw, ln, font, _PAD, header_h + grid_h + _PAD + i * (line_h + _LINE_SPACING))
    return canvas
