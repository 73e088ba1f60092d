"""What the IGG sampler returns: the samples of a call and the streamed confidence band, and the streaming
moments behind it (Welford's algorithm, merged batch-wise by Chan's rule)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch

__all__ = ["IGGSample", "ConfidenceBand", "RunningMoments"]


@dataclass
class IGGSample:
    """Samples of :meth:`IGGSampler.sample` (N = number of templates x ``num_samples``, pair-major).

    Attributes:
        images: ``(N, T+1, C, *S)``, ``template o phi_t^-1``; frame 0 is the template itself.
        velocities: ``(N, T+1, D, *S)`` decoded velocities.
        phi, phi_inv: ``(N, T+1, D, *S)`` displacements of ``phi_t`` and ``phi_t^-1`` (index 0 zero).
        detjac: ``(N, T+1, 1, *S)`` Jacobian determinant of ``phi_t`` (volume change of template
            structures: > 1 expansion, < 1 shrinkage, <= 0 folding).
        folding_fraction: ``(N,)`` fraction of voxels over all frames with ``detjac <= 0``.
        latents: ``(N, T+1, C_latent, *s)`` the sampled (de-normalised) latent geodesics.
        template_index: ``(N,)`` index of the template / text pair each sample belongs to.
    """

    images: torch.Tensor
    velocities: torch.Tensor
    phi: torch.Tensor
    phi_inv: torch.Tensor
    detjac: torch.Tensor
    folding_fraction: torch.Tensor
    latents: torch.Tensor
    template_index: torch.Tensor

    def __len__(self) -> int:
        return int(self.images.shape[0])

    def __getitem__(self, index: Any) -> IGGSample:
        """Rows ``index`` (int, slice, index tensor) as a new :class:`IGGSample`."""
        if isinstance(index, int):
            index = slice(index, index + 1 if index != -1 else None)
        return IGGSample(**{f: getattr(self, f)[index] for f in self.__dataclass_fields__})


@dataclass
class ConfidenceBand:
    """Pixel-wise statistics over samples (paper: 1000 samples, band = mean -/+ 2 std).

    Attributes:
        mean, std, lower, upper: ``(T+1, C, *S)``; ``std`` is the unbiased sample std; the band is
            ``mean -/+ half_width std``.
        detjac_mean: ``(T+1, 1, *S)`` mean Jacobian determinant over samples.
        folding_fraction: mean over samples of the per-sample folded-voxel fraction.
        num_samples: number of samples used.
        half_width: the band's half-width: 2 sample stds, or with a calibration that many of its effective stds
            ``√((r·std)² + band_floor²)`` (:meth:`~monai_igg.metrics.BandCalibration.effective_std`).
        calibrated: whether the band comes from a :class:`~monai_igg.metrics.BandCalibration`.
        band_floor: the calibration's floor (intensity units; 0 without one).
    """

    mean: torch.Tensor
    std: torch.Tensor
    lower: torch.Tensor
    upper: torch.Tensor
    detjac_mean: torch.Tensor
    folding_fraction: float
    num_samples: int
    half_width: float = 2.0
    calibrated: bool = False
    band_floor: float = 0.0


class RunningMoments:
    """Streaming mean / variance over a batch axis (Welford, merged batch-wise by Chan's rule).

    Accumulates in float64 so that 1000+ samples do not lose precision; memory is constant in the
    number of samples.
    """

    def __init__(self) -> None:
        self.count = 0
        self.mean: torch.Tensor | None = None
        self.m2: torch.Tensor | None = None

    def update(self, batch: torch.Tensor) -> None:
        """Add samples ``(n, *shape)``."""
        x = batch.detach().to(torch.float64)
        n_b = x.shape[0]
        if n_b == 0:
            return
        mean_b = x.mean(0)
        m2_b = ((x - mean_b) ** 2).sum(0)
        if self.mean is None or self.m2 is None:
            self.count, self.mean, self.m2 = n_b, mean_b, m2_b
            return
        total = self.count + n_b
        delta = mean_b - self.mean
        self.mean = self.mean + delta * (n_b / total)
        self.m2 = self.m2 + m2_b + delta**2 * (self.count * n_b / total)
        self.count = total

    def variance(self, unbiased: bool = True) -> torch.Tensor:
        if self.mean is None or self.m2 is None:
            raise ValueError("no samples were added.")
        denom = self.count - 1 if unbiased and self.count > 1 else self.count
        return self.m2 / denom
