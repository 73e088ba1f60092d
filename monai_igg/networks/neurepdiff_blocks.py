"""Convolutional blocks of the NeurEPDiff autoencoder: the periodic encoder and the band-limited decoder.

Boundary model: the periodic torus of :mod:`monai_igg.geodesic`. Every convolution uses circular padding, learned
upsampling is a kernel-2 / stride-2 transposed convolution (no border effects) and the final upsampling is
band-limited Fourier interpolation (exact on the torus), so the network never sees an artificial border that the
geodesic core does not have. :class:`~monai_igg.networks.autoencoder.NeurEPDiffAutoencoder` assembles them.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Union

import torch
import torch.nn as nn
from monai.networks.blocks import ADN
from monai.networks.layers import Conv

from monai_igg.geodesic import FluidMetric
from monai_igg.geodesic.spectral import fourier_upsample, metric_symbol

__all__ = ["PeriodicConvBlock", "NeurEPDiffEncoder", "NeurEPDiffDecoder"]

ActType = Union[tuple, str, None]


class PeriodicConvBlock(nn.Sequential):
    """Convolution with circular padding followed by MONAI's ``ADN`` (norm / dropout / activation).

    Args:
        spatial_dims: 2 or 3.
        in_channels: input channels.
        out_channels: output channels.
        kernel_size: odd kernel size.
        strides: stride (2 halves every axis).
        act: activation, ``None`` for a plain convolution.
        norm: normalisation (MONAI ``Norm`` name or (name, kwargs)), ``None`` by default because
            instance/batch statistics would erase the amplitude of a velocity, which is information.

    Raises:
        ValueError: for an even ``kernel_size``.
    """

    def __init__(
        self,
        spatial_dims: int,
        in_channels: int,
        out_channels: int,
        kernel_size: int = 3,
        strides: int = 1,
        act: ActType = "GELU",
        norm: ActType = None,
    ) -> None:
        if kernel_size % 2 != 1:
            raise ValueError(f"kernel_size must be odd, got {kernel_size}.")
        conv = Conv[Conv.CONV, spatial_dims](
            in_channels, out_channels, kernel_size=kernel_size, stride=strides,
            padding=kernel_size // 2, padding_mode="circular",
        )
        layers: list[nn.Module] = [conv]
        if act is not None or norm is not None:
            layers.append(
                ADN(ordering="NA", in_channels=out_channels, act=act, norm=norm, norm_dim=spatial_dims)
            )
        super().__init__(*layers)


def _check_downsample(downsample: int) -> int:
    if not isinstance(downsample, int) or downsample < 1 or downsample & (downsample - 1):
        raise ValueError(f"downsample must be a power of two >= 1, got {downsample!r}.")
    return int(math.log2(downsample))


def _default_channels(levels: int, base: int = 16, cap: int = 128) -> tuple[int, ...]:
    return tuple(min(base * 2**i, cap) for i in range(max(levels, 1)))


def _resolve_channels(downsample: int, channels: Sequence[int] | None) -> tuple[int, tuple[int, ...]]:
    """Levels of ``downsample`` and one channel count per level (defaults when ``channels`` is None)."""
    levels = _check_downsample(downsample)
    chans = tuple(channels) if channels is not None else _default_channels(levels)
    if len(chans) != max(levels, 1):
        raise ValueError(f"channels needs {max(levels, 1)} entries for downsample={downsample}, got {tuple(chans)}.")
    return levels, chans


class NeurEPDiffEncoder(nn.Module):
    """``E(s, f) -> z0``: convolutional encoder of an image pair into a latent velocity.

    ``log2(downsample)`` levels, each a stride-2 block (the first one reads the concatenated pair
    directly, so no convolution runs at full resolution) followed by ``blocks_per_level``
    stride-1 blocks; then a 1x1 head to ``latent_channels`` (no activation: the latent is signed).

    Args:
        spatial_dims: 2 or 3.
        in_channels: channels of each image (the pair is concatenated: 2 * in_channels inputs).
        latent_channels: C of ``z0``.
        downsample: total downsampling factor, a power of two.
        channels: feature channels per level (``log2(downsample)`` entries; one entry if 1).
        blocks_per_level: stride-1 blocks after each downsampling block.
        act, norm: see :class:`PeriodicConvBlock`.
        extra_channels: channels of the optional ``features`` input concatenated after the pair (e.g. the
            ``spatial_dims`` components of :func:`~monai_igg.geodesic.linearized_registration_step`).
    """

    def __init__(
        self,
        spatial_dims: int,
        in_channels: int,
        latent_channels: int,
        downsample: int = 8,
        channels: Sequence[int] | None = None,
        blocks_per_level: int = 1,
        act: ActType = "GELU",
        norm: ActType = None,
        extra_channels: int = 0,
    ) -> None:
        super().__init__()
        levels, chans = _resolve_channels(downsample, channels)
        if blocks_per_level < 0:
            raise ValueError(f"blocks_per_level must be >= 0, got {blocks_per_level}.")
        if extra_channels < 0:
            raise ValueError(f"extra_channels must be >= 0, got {extra_channels}.")
        self.extra_channels = int(extra_channels)
        blocks: list[nn.Module] = []
        prev = 2 * in_channels + self.extra_channels
        for i in range(max(levels, 1)):
            stride = 2 if levels > 0 else 1
            blocks.append(PeriodicConvBlock(spatial_dims, prev, chans[i], strides=stride, act=act, norm=norm))
            blocks.extend(
                PeriodicConvBlock(spatial_dims, chans[i], chans[i], act=act, norm=norm) for _ in range(blocks_per_level)
            )
            prev = chans[i]
        self.features = nn.Sequential(*blocks)
        self.head = Conv[Conv.CONV, spatial_dims](prev, latent_channels, kernel_size=1)

    def forward(self, source: torch.Tensor, target: torch.Tensor, features: torch.Tensor | None = None) -> torch.Tensor:
        """(B, C_in, *S) x 2 [+ (B, extra_channels, *S)] -> (B, latent_channels, *S / downsample).

        Raises:
            ValueError: ``features`` given without ``extra_channels``, or missing / of another channel count.
        """
        count = 0 if features is None else features.shape[1]
        if count != self.extra_channels:
            raise ValueError(f"features must have {self.extra_channels} channels, got {count}.")
        inputs = [source, target] if features is None else [source, target, features.to(source.dtype)]
        return self.head(self.features(torch.cat(inputs, dim=1)))


class NeurEPDiffDecoder(nn.Module):
    """``D(z_t) -> v_t``: latent velocity to a full-resolution velocity field.

    Convolutions at the latent grid, then ``learned_levels`` stages of learned upsampling by 2
    (transposed convolution, kernel 2, stride 2: periodic-exact) each followed by
    ``blocks_per_level`` circular convolutions, a final convolution to
    ``spatial_dims`` components, then :func:`fourier_upsample` for the remaining factor and the
    metric smoothing ``v = L^-velocity_smoothing u`` (see the module docstring).

    Why not learn every level: ``v = K u`` has almost no energy above a quarter of the image
    Nyquist frequency (``K`` attenuates it by ~20x for the paper's metric), so band-limited
    interpolation from a grid 2-4x coarser loses almost nothing, while full-resolution convolutions,
    run for every one of the T + 1 time points, would make decoding slower than shooting EPDiff.

    Args:
        spatial_dims: 2 or 3.
        latent_channels: C of ``z``.
        downsample: upsampling factor, a power of two.
        metric: :class:`FluidMetric` used for the output smoothing.
        channels: feature channels per level, as for the encoder (used in reverse order).
        velocity_smoothing: exponent ``e`` of ``v = L^-e u``; 0 disables the smoothing.
        learned_levels: number of learned x2 stages (0 .. log2(downsample)); None: all but the
            last two (at least 1 when ``downsample > 1``).
        blocks_per_level: stride-1 blocks at the latent grid and after each upsampling.
        act, norm: see :class:`PeriodicConvBlock`.

    Raises:
        ValueError: ``learned_levels`` out of range, negative ``velocity_smoothing``, wrong ``channels``.
    """

    def __init__(
        self,
        spatial_dims: int,
        latent_channels: int,
        downsample: int,
        metric: FluidMetric,
        channels: Sequence[int] | None = None,
        velocity_smoothing: float = 1.0,
        learned_levels: int | None = None,
        blocks_per_level: int = 1,
        act: ActType = "GELU",
        norm: ActType = None,
    ) -> None:
        super().__init__()
        levels, chans = _resolve_channels(downsample, channels)
        if velocity_smoothing < 0:
            raise ValueError(f"velocity_smoothing must be >= 0, got {velocity_smoothing}.")
        if learned_levels is None:
            learned_levels = max(levels - 2, min(levels, 1))
        if not 0 <= learned_levels <= levels:
            raise ValueError(
                f"learned_levels must be in [0, {levels}] for downsample={downsample}, got {learned_levels}."
            )
        self.metric = metric
        self.velocity_smoothing = float(velocity_smoothing)
        self.learned_levels = int(learned_levels)
        self.spectral_factor = 2 ** (levels - learned_levels)
        # symbols of L^-e per (grid, device, dtype): not parameters, never saved
        self._symbols: dict = {}
        if blocks_per_level < 0:
            raise ValueError(f"blocks_per_level must be >= 0, got {blocks_per_level}.")
        top = chans[max(levels, 1) - 1]
        blocks: list[nn.Module] = [PeriodicConvBlock(spatial_dims, latent_channels, top, act=act, norm=norm)]
        blocks.extend(PeriodicConvBlock(spatial_dims, top, top, act=act, norm=norm) for _ in range(blocks_per_level))
        prev = top
        for i in reversed(range(levels - learned_levels, levels)):
            out = chans[i - 1] if i > 0 else chans[0]
            # kernel 2 / stride 2: every input voxel paints its own 2^d block, so the upsampling has
            # no boundary (exact on the torus) and costs a 1x1-like convolution at the coarse grid
            blocks.append(Conv[Conv.CONVTRANS, spatial_dims](prev, out, kernel_size=2, stride=2))
            blocks.append(ADN(ordering="NA", in_channels=out, act=act, norm=norm, norm_dim=spatial_dims))
            blocks.extend(
                PeriodicConvBlock(spatial_dims, out, out, act=act, norm=norm) for _ in range(blocks_per_level)
            )
            prev = out
        blocks.append(PeriodicConvBlock(spatial_dims, prev, spatial_dims, act=None, norm=None))
        self.features = nn.Sequential(*blocks)

    def _symbol(self, spatial_shape: tuple, device, dtype) -> torch.Tensor:
        key = (spatial_shape, str(device), dtype)
        sym = self._symbols.get(key)
        if sym is None:
            sym = metric_symbol(self.metric, spatial_shape, -self.velocity_smoothing, device=device, dtype=dtype)
            self._symbols[key] = sym
        return sym

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        """(N, latent_channels, *s) -> (N, spatial_dims, *s * downsample)."""
        u = self.features(z)
        size = tuple(n * self.spectral_factor for n in u.shape[2:])
        sym = self._symbol(size, u.device, u.dtype) if self.velocity_smoothing > 0 else None
        return fourier_upsample(u, size, multiplier=sym)
