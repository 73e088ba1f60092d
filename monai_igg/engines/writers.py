"""Writers for IGG samples: NIfTI (with the template's affine), PNG montages with DetJac maps, animated
GIFs and confidence-map PNGs.

PNGs and GIFs use PIL only. Intensities are scaled with one ``(vmin, vmax)`` for the whole sequence
(default: its min / max) so that frames are comparable. DetJac maps use a diverging map on
``log(J)`` (blue: shrinkage, white: no change, red: expansion, clipped at ``detjac_range``) and paint
folded voxels (``J <= 0``) black. 3D volumes are shown through one slice (``slice_axis``,
``slice_index``; default the central slice of the last axis).
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from PIL import Image, ImageDraw

__all__ = [
    "save_sequence_nifti",
    "save_samples_nifti",
    "sequence_montage",
    "save_montage_png",
    "save_gif",
    "save_confidence_png",
    "detjac_colormap",
]


def _np(x: Any) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        x = x.as_tensor() if hasattr(x, "as_tensor") else x
        return x.detach().to("cpu", torch.float32).numpy()
    return np.asarray(x, dtype=np.float32)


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


# ------------------------------------------------------------------------------------------ PNG / GIF
def _slice(x: np.ndarray, spatial: int, slice_axis: int, slice_index: int | None) -> np.ndarray:
    """``(..., *S)`` -> ``(..., H, W)``: a 3D volume's slice; 2D unchanged."""
    if spatial == 2:
        return x
    axis = x.ndim - 3 + (slice_axis % 3)
    idx = x.shape[axis] // 2 if slice_index is None else int(slice_index)
    return np.take(x, idx, axis=axis)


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


def _seq_check(images: Any, name: str = "images") -> tuple[np.ndarray, int]:
    x = _np(images)
    if x.ndim not in (4, 5):
        raise ValueError(f"{name} must be (T+1, C, *S) with 2 or 3 spatial dims, got shape {x.shape}.")
    return x, x.ndim - 2


def sequence_montage(images: Any, detjac: Any = None, vmin: float | None = None, vmax: float | None = None,
                     detjac_range: tuple[float, float] = (0.5, 2.0), zoom: int = 2, slice_axis: int = -1,
                     slice_index: int | None = None, labels: bool = True) -> Image.Image:
    """A montage: frames in the first row, their DetJac maps (if given) in the second.

    Args:
        images: ``(T+1, C, *S)``; detjac: ``(T+1, 1, *S)`` or ``None``.
        vmin, vmax: intensity window (default: the sequence's min / max).
        detjac_range: DetJac values mapped to full blue / full red.
        zoom: integer up-scaling (nearest) of every tile.
        slice_axis, slice_index: slice of a 3D volume.
        labels: write ``t=k/T`` above the columns.

    Returns:
        a PIL RGB image.
    """
    x, sd = _seq_check(images)
    xs = _slice(x, sd, slice_axis, slice_index)
    lo = float(xs.min()) if vmin is None else vmin
    hi = float(xs.max()) if vmax is None else vmax
    rows = [[_gray(f, lo, hi) for f in xs]]
    if detjac is not None:
        j, _ = _seq_check(detjac, "detjac")
        if j.shape[0] != x.shape[0] or j.shape[2:] != x.shape[2:]:
            raise ValueError(f"detjac shape {j.shape} does not match images {x.shape}.")
        js = _slice(j, sd, slice_axis, slice_index)
        rows.append([detjac_colormap(f[0], detjac_range) for f in js])
    t = x.shape[0] - 1
    names = [f"t={k}/{t}" for k in range(t + 1)] if labels else None
    return _grid(rows, zoom, labels=names)


def save_montage_png(images: Any, path: str | os.PathLike, detjac: Any = None, **kwargs: Any) -> Path:
    """Write :func:`sequence_montage` to ``path`` (PNG); returns the path."""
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


def save_confidence_png(band: Any, path: str | os.PathLike, zoom: int = 2, slice_axis: int = -1,
                        slice_index: int | None = None, vmin: float | None = None,
                        vmax: float | None = None) -> Path:
    """Confidence maps of :class:`~monai_igg.engines.sampler.ConfidenceBand`: rows lower bound (LB),
    mean, upper bound (UB) in grey and the band width UB - LB (CI) as a heat map, one column per frame.
    """
    mean, _ = _seq_check(band.mean, "band.mean")
    sd = mean.ndim - 2
    lower, upper = _np(band.lower), _np(band.upper)
    ms, ls, us = (_slice(a, sd, slice_axis, slice_index) for a in (mean, lower, upper))
    lo = float(ms.min()) if vmin is None else vmin
    hi = float(ms.max()) if vmax is None else vmax
    width = us - ls
    wmax = float(width.max())
    rows = [[_gray(f, lo, hi) for f in ls], [_gray(f, lo, hi) for f in ms], [_gray(f, lo, hi) for f in us],
            [_heat(f[0], wmax) for f in width]]
    t = mean.shape[0] - 1
    img = _grid(rows, zoom, labels=[f"t={k}/{t}" for k in range(t + 1)])
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    img.save(p)
    return p
