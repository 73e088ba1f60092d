"""SSIM of generated sequences against the true follow-ups, per frame, beside the template-only baseline.

The baseline predicts "no change": every frame is the template. A generator is informative only where its
SSIM to the true follow-up exceeds the template's. SSIM is MONAI's ``SSIMMetric`` (Gaussian window), per image
and averaged over channels, in 2D or 3D.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from monai.metrics import SSIMMetric

__all__ = ["ssim_per_frame"]


def ssim_per_frame(
    fake: torch.Tensor,
    truth: torch.Tensor,
    template: torch.Tensor,
    data_range: float = 1.0,
    win_size: int | Sequence[int] = 7,
) -> dict[str, list[float] | float]:
    """SSIM per frame of generated sequences and of the template, both against the true sequence.

    Args:
        fake: ``(N, T+1, C, *S)`` generated sequences (one per pair; average or pick samples before).
        truth: ``(N, T+1, C, *S)`` true sequences (e.g. the template deformed along the true geodesic; its last
            frame is the follow-up scan).
        template: ``(N, C, *S)``.
        data_range: intensity range of the images.
        win_size: SSIM window (every spatial size must be at least this).

    Returns:
        ``ssim_mean`` / ``ssim_std`` and ``template_ssim_mean`` / ``template_ssim_std``: lists of ``T+1`` floats
        (mean and std over the ``N`` pairs); ``ssim`` / ``template_ssim``: means over pairs and frames.

    Raises:
        ValueError: mismatched shapes, no sequence, frame or channel, or spatial sizes smaller than ``win_size``.
    """
    for name, x in (("fake", fake), ("truth", truth)):
        if not isinstance(x, torch.Tensor) or x.ndim not in (5, 6):
            shape = tuple(x.shape) if isinstance(x, torch.Tensor) else type(x).__name__
            raise ValueError(f"{name} must have shape (N, T+1, C, *S) with 2 or 3 spatial dims, got {shape}.")
    if fake.shape != truth.shape:
        raise ValueError(f"fake and truth must have the same shape, got {tuple(fake.shape)} and {tuple(truth.shape)}.")
    n, t = fake.shape[:2]
    if n == 0 or t == 0 or fake.shape[2] == 0:  # MONAI's SSIM of no image fails later in a reshape
        raise ValueError(
            f"fake and truth need at least one sequence (N), frame (T+1) and channel (C), got {tuple(fake.shape)}."
        )
    if not isinstance(template, torch.Tensor) or template.shape != (n, *fake.shape[2:]):
        shape = tuple(template.shape) if isinstance(template, torch.Tensor) else type(template).__name__
        raise ValueError(f"template must have shape {(n, *fake.shape[2:])} (N, C, *S), got {shape}.")
    spatial = fake.shape[3:]
    wins = [win_size] * len(spatial) if isinstance(win_size, int) else list(win_size)
    if len(wins) != len(spatial) or any(s < w for s, w in zip(spatial, wins)):
        raise ValueError(f"every spatial size {tuple(spatial)} must be at least win_size={win_size}.")
    metric = SSIMMetric(spatial_dims=len(spatial), data_range=float(data_range), win_size=win_size, reduction="none")
    truth_flat = truth.float().flatten(0, 1)
    ours = metric(fake.float().flatten(0, 1), truth_flat).reshape(n, t)
    base_frames = template.float().unsqueeze(1).expand(-1, t, *([-1] * (template.ndim - 1))).flatten(0, 1)
    base = metric(base_frames, truth_flat).reshape(n, t)

    def _std(x: torch.Tensor) -> list[float]:
        return (x.std(0) if n > 1 else torch.zeros(t)).tolist()

    return {
        "ssim_mean": ours.mean(0).tolist(),
        "ssim_std": _std(ours),
        "template_ssim_mean": base.mean(0).tolist(),
        "template_ssim_std": _std(base),
        "ssim": float(ours.mean()),
        "template_ssim": float(base.mean()),
    }
