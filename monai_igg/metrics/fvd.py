"""Fréchet Video Distance (Unterthiner et al., 2018) with a user-supplied I3D TorchScript.

FVD is the Fréchet distance of I3D (Kinetics-400) embeddings of whole videos. The weights cannot be shipped
or downloaded here, so :class:`FVD` loads a TorchScript file that the user already has, for instance the
``i3d_torchscript.pt`` distributed with StyleGAN-V, and never downloads. Without it, use the offline
:func:`~monai_igg.metrics.generative.sequence_frechet_distance` (a different metric, named differently).

Preprocessing (the I3D convention): grey to 3 channels, frames resized to ``size`` (224) bilinearly,
optionally the time axis resampled to ``num_frames`` (linear), intensities ``[0, data_range]`` -> ``[-1, 1]``,
layout ``(N, 3, T, H, W)``. The network is called as ``model(videos, **detector_kwargs)``; StyleGAN-V's file
wants ``detector_kwargs={"rescale": False, "resize": False, "return_features": True}`` with this
preprocessing.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
import torch.nn as nn
import torch.nn.functional as F

from .generative import fid

__all__ = ["FVD"]


class FVD(nn.Module):
    """Fréchet Video Distance between two sets of 2D image sequences, on I3D features.

    Args:
        i3d_path: TorchScript of an I3D network mapping ``(N, 3, T, H, W)`` in ``[-1, 1]`` to ``(N, F)``
            features (outputs with more dims are averaged over the trailing ones).
        size: frame size fed to the network (224 for I3D).
        num_frames: resample each sequence to this many frames (linear in time), ``None`` to keep ``T+1``
            (I3D's temporal pooling needs at least 9 or so frames).
        detector_kwargs: keyword arguments of the network call.
        batch_size: videos per forward pass.

    Raises:
        FileNotFoundError: ``i3d_path`` names no file (the message names it).
    """

    def __init__(
        self,
        i3d_path: str | os.PathLike,
        size: int = 224,
        num_frames: int | None = None,
        detector_kwargs: Mapping[str, Any] | None = None,
        batch_size: int = 8,
    ) -> None:
        super().__init__()
        path = Path(i3d_path)
        if not path.is_file():
            raise FileNotFoundError(
                f"I3D TorchScript for FVD not found: {path} does not exist. FVD needs Kinetics-400 I3D weights "
                "as TorchScript (nothing is downloaded); without them use sequence_frechet_distance."
            )
        self.i3d_path = path
        self.network = torch.jit.load(str(path), map_location="cpu").eval()
        for p in self.network.parameters():
            p.requires_grad_(False)
        self.size = int(size)
        self.num_frames = num_frames
        self.detector_kwargs = dict(detector_kwargs or {})
        self.batch_size = int(batch_size)

    def train(self, mode: bool = True) -> FVD:
        # a fixed reference network: always in eval mode
        return super().train(False)

    def preprocess(self, sequences: torch.Tensor, data_range: float = 1.0) -> torch.Tensor:
        """``(N, T+1, C, H, W)`` in ``[0, data_range]`` -> ``(N, 3, T', size, size)`` in ``[-1, 1]``.

        Raises:
            ValueError: ``sequences`` not ``(N, T+1, C, H, W)`` with C in {1, 3}.
        """
        if not isinstance(sequences, torch.Tensor) or sequences.ndim != 5 or sequences.shape[2] not in (1, 3):
            shape = tuple(sequences.shape) if isinstance(sequences, torch.Tensor) else type(sequences).__name__
            raise ValueError(f"sequences must have shape (N, T+1, C, H, W) with C in (1, 3), got {shape}.")
        n, t = sequences.shape[:2]
        x = (sequences.float() / float(data_range)).clamp(0.0, 1.0).flatten(0, 1)
        x = F.interpolate(x, size=(self.size, self.size), mode="bilinear", align_corners=False, antialias=True)
        x = x.expand(-1, 3, -1, -1) if x.shape[1] == 1 else x
        x = x.reshape(n, t, 3, self.size, self.size).transpose(1, 2)  # (N, 3, T, H, W)
        if self.num_frames is not None and self.num_frames != t:
            x = F.interpolate(x, size=(self.num_frames, self.size, self.size), mode="trilinear", align_corners=True)
        return x * 2.0 - 1.0

    @torch.no_grad()
    def features(self, sequences: torch.Tensor, data_range: float = 1.0) -> torch.Tensor:
        """I3D features ``(N, F)`` of ``(N, T+1, C, H, W)`` sequences."""
        device = next(self.network.parameters()).device
        out = []
        for start in range(0, sequences.shape[0], self.batch_size):
            chunk = self.preprocess(sequences[start : start + self.batch_size], data_range).to(device)
            feats = self.network(chunk, **self.detector_kwargs)
            out.append(feats.flatten(2).mean(-1) if feats.ndim > 2 else feats)
        return torch.cat(out)

    def forward(self, real: torch.Tensor, fake: torch.Tensor, data_range: float = 1.0) -> torch.Tensor:
        """FVD of ``fake`` against ``real``.

        Args:
            real: ``(N_r, T+1, C, H, W)``, intensities in ``[0, data_range]``, ``N_r >= 2``.
            fake: ``(N_f, T+1, C, H, W)``.
            data_range: intensity of white.

        Returns:
            0-dim float64 tensor.

        Raises:
            ValueError: malformed inputs.
        """
        return fid(self.features(real, data_range), self.features(fake, data_range))
