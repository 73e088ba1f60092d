"""Plot of per-time-step geodesic errors (the paper's Fig. 2, right) as a PNG file.

Uses matplotlib's object API with the Agg canvas directly, so importing or calling this never
changes the global matplotlib backend of the caller and works without a display.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
import torch

__all__ = ["plot_geodesic_errors"]

_LABELS = {
    "velocity_mae": "velocity MAE (voxels)",
    "velocity_relative_l2": "velocity relative L2",
    "deformation_error": "deformation error (voxels)",
    "image_error": "image MAE",
}


def _as_2d(values) -> np.ndarray:
    arr = values.detach().cpu().double().numpy() if isinstance(values, torch.Tensor) else np.asarray(values, float)
    if arr.ndim == 1:
        arr = arr[None]
    if arr.ndim != 2 or arr.shape[1] < 1:
        raise ValueError(f"each error must be (T+1,) or (B, T+1), got shape {arr.shape}.")
    return arr


def plot_geodesic_errors(
    errors: Mapping[str, torch.Tensor | np.ndarray | Sequence[float]],
    filename: str | os.PathLike,
    times: Sequence[float] | None = None,
    title: str | None = None,
    dpi: int = 120,
) -> Path:
    """Write one panel per error curve: the mean over pairs with a +-1 std band.

    Args:
        errors: ``name -> values`` with values ``(T+1,)`` or ``(B, T+1)`` (e.g. the output of
            :func:`monai_igg.metrics.geodesic_error.geodesic_errors`); all curves the same length.
        filename: output path (``.png``); parent folders are created.
        times: x coordinates (default ``t_k = k / T``).
        title: optional figure title.
        dpi: resolution.

    Returns:
        the written path.

    Raises:
        ValueError: empty ``errors``, malformed values, curves of different lengths or a
            ``times`` of the wrong length.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    if not errors:
        raise ValueError("errors must contain at least one curve.")
    curves = {k: _as_2d(v) for k, v in errors.items()}
    lengths = {v.shape[1] for v in curves.values()}
    if len(lengths) != 1:
        raise ValueError(f"all curves need the same number of time points, got lengths {sorted(lengths)}.")
    n = lengths.pop()
    x = np.asarray(times, float) if times is not None else np.linspace(0.0, 1.0, n)
    if x.shape != (n,):
        raise ValueError(f"times must have {n} entries, got shape {x.shape}.")
    fig = Figure(figsize=(3.6 * len(curves), 3.0), dpi=dpi)
    FigureCanvasAgg(fig)
    for i, (name, arr) in enumerate(curves.items()):
        ax = fig.add_subplot(1, len(curves), i + 1)
        mean, std = arr.mean(0), arr.std(0)
        ax.plot(x, mean, marker="o", lw=1.5)
        if arr.shape[0] > 1:
            ax.fill_between(x, mean - std, mean + std, alpha=0.25, lw=0)
        ax.set_xlabel("t")
        ax.set_title(_LABELS.get(name, name), fontsize=9)
        ax.grid(alpha=0.3)
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    path = Path(filename)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, format="png")
    return path
