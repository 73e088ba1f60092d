"""Stage-1 evaluation: how well the NeurEPDiff autoencoder's latent path follows the EPDiff geodesic."""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from monai.utils import convert_to_tensor
from torch import nn

from monai_igg.metrics.geodesic_error import geodesic_errors
from monai_igg.metrics.topology import folding_fraction

__all__ = ["evaluate_geodesic"]


def evaluate_geodesic(
    autoencoder: nn.Module,
    source: torch.Tensor,
    target: torch.Tensor,
    items: Sequence[Mapping[str, Any]] = (),
    ssim: Callable[[torch.Tensor, torch.Tensor], torch.Tensor] | None = None,
    batch_size: int = 16,
    shooting_method: str = "rk4",
    plot_path: Path | str | None = None,
) -> dict[str, Any]:
    """Geodesic error of the latent path ``D(G^t(E(s, f)))`` against EPDiff shot from its own ``v0``.

    Per time step: velocity MAE / relative L2, deformation error and image error (paper Fig. 2 right).
    Also the relative L2 of the learned ``v0`` against the ground-truth ``v0`` where an item has one (the
    simulated cohorts), the SSIM of ``s o phi_1^-1`` against the real follow-up beside the template's own
    SSIM (the no-change baseline), and the folded-voxel fraction of the learned flows.

    Args:
        autoencoder: the trained :class:`~monai_igg.networks.NeurEPDiffAutoencoder` (in eval mode).
        source, target: ``(N, C, *S)`` held-out pairs on the autoencoder's device.
        items: the N dataset items (their ``v0`` ground truth ``(D, *S)`` is used when present).
        ssim: a MONAI ``SSIMMetric`` with ``reduction="none"``; None skips the SSIM figures.
        batch_size: pairs per forward pass.
        shooting_method: EPDiff integrator of the numerical reference.
        plot_path: also write the per-step error curves there.

    Returns:
        ``{"per_step", "mean", "v0_relative_l2_vs_ground_truth", "registration_ssim", "template_ssim",
        "folding_fraction", "pairs_with_folding"}``.
    """
    ae = autoencoder
    curves: dict[str, list[torch.Tensor]] = {}
    warped_last, v0_err, folds = [], [], []
    with torch.no_grad():
        for start in range(0, len(source), batch_size):
            s, f = source[start : start + batch_size], target[start : start + batch_size]
            out = ae(s, f)
            ref = ae(s, f, path="numerical", shooting_method=shooting_method)
            errs = geodesic_errors(
                out["velocities"], ref["velocities"], source=s, pred_phi=out["phi"], pred_phi_inv=out["phi_inv"]
            )
            for k, v in errs.items():
                curves.setdefault(k, []).append(v.cpu())
            warped_last.append(out["warped"][:, -1])
            folds.append(folding_fraction(out["phi"], sequence=True).reshape(-1).cpu())
            for j, item in enumerate(items[start : start + batch_size]):
                gt = item.get("v0")
                if isinstance(gt, torch.Tensor) and tuple(gt.shape) == tuple(out["velocities"].shape[2:]):
                    gt = convert_to_tensor(gt, device=s.device, dtype=torch.float32, track_meta=False)
                    pred = out["velocities"][j, 0]
                    v0_err.append(float((pred - gt).norm() / gt.norm().clamp_min(1e-8)))
    per_step = {k: torch.cat(v) for k, v in curves.items()}
    fold = torch.cat(folds)
    report: dict[str, Any] = {
        "per_step": {k: v.mean(0).tolist() for k, v in per_step.items()},
        "mean": {k: float(v[:, 1:].mean()) for k, v in per_step.items()},  # step 0 is the shared v0
        "v0_relative_l2_vs_ground_truth": float(np.mean(v0_err)) if v0_err else None,
        "folding_fraction": float(fold.mean()),
        "pairs_with_folding": int((fold > 0).sum()),
    }
    if ssim is not None:
        report["registration_ssim"] = float(ssim(torch.cat(warped_last), target).reshape(-1).mean())
        report["template_ssim"] = float(ssim(source, target).reshape(-1).mean())
    if plot_path is not None:
        from monai_igg.metrics.plot import plot_geodesic_errors

        plot_geodesic_errors(per_step, Path(plot_path), title="latent path vs EPDiff")
    return report
