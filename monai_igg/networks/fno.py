"""Fourier neural operator (FNO) layers, generic over 2D and 3D.

The latent geodesic propagator of NeurEPDiff (IGG, Wu et al. 2025, Eq. 3) is a stack of layers
``sigma(W z + H z)``: a local linear map ``W`` (a 1x1 convolution) plus a global convolution ``H``
whose kernel is parameterised directly in the Fourier domain on the lowest modes. Because the
spectral weights are tied to frequencies (not to grid positions), a layer runs unchanged on
any spatial size: that is the resolution agnosticism of neural operators.

The latent grid is periodic (the torus of the geodesic core), which is exactly the domain on
which the FFT-based global convolution is exact, so no padding is involved anywhere here.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Union

import torch
import torch.nn as nn
from monai.networks.layers import Conv
from monai.networks.layers.utils import get_act_layer

__all__ = ["SpectralConv", "FNOBlock", "FNO", "LatentGeodesicPropagator"]

ActType = Union[tuple, str, None]


def _check_field(x: torch.Tensor, spatial_dims: int, channels: int, name: str) -> None:
    if x.ndim != spatial_dims + 2:
        raise ValueError(
            f"{name} must have shape (B, C, *S) with {spatial_dims} spatial dims, got shape {tuple(x.shape)}."
        )
    if x.shape[1] != channels:
        raise ValueError(f"{name} must have {channels} channels, got shape {tuple(x.shape)}.")


_MATMUL_MIN_BATCH = 8


def _real_block_weight(weight: torch.Tensor) -> torch.Tensor:
    """``(I, O, *P)`` complex -> ``(P, 2I, 2O)`` real ``[[Re w, Im w], [-Im w, Re w]]`` per mode."""
    i, o = weight.shape[:2]
    p = weight.shape[2:].numel()
    w = torch.view_as_real(weight).reshape(i, o, p, 2).permute(2, 0, 1, 3)  # (P, I, O, re/im)
    wr, wi = w[..., 0], w[..., 1]
    w_real = torch.stack([torch.stack([wr, wi], dim=-1), torch.stack([-wi, wr], dim=-1)], dim=2)  # (P, I, 2, O, 2)
    return w_real.reshape(p, 2 * i, 2 * o)


def _mix_channels(x: torch.Tensor, weight: torch.Tensor, real_weight=None) -> torch.Tensor:
    """``y[b, o, k] = sum_i x[b, i, k] weight[i, o, k]`` for complex ``x`` (B, I, *P) and ``weight`` (I, O, *P).

    A complex matmul (what ``einsum`` gives) has a backward that loops over the batch of modes on CPU (measured 3x
    slower on a 16^3 latent grid). Small batches take a broadcast product instead; from 8 samples on, one real
    batched matmul over the modes, ``[Re x, Im x] @ [[Re w, Im w], [-Im w, Re w]]``, is faster (forward and
    backward on 2 CPU threads, 20 channels: 1.8 / 1.7 ms at 8 samples, 7.1 / 2.0 ms at 32 on 16 x 8 modes).
    ``real_weight`` is a callable giving :func:`_real_block_weight` of ``weight`` (so that a caller may cache it).
    """
    b, i = x.shape[:2]
    if b < _MATMUL_MIN_BATCH:
        return (x.unsqueeze(2) * weight.unsqueeze(0)).sum(1)
    o, modes = weight.shape[1], x.shape[2:]
    p = modes.numel()
    xr = torch.view_as_real(x).reshape(b, i, p, 2).permute(2, 0, 1, 3).reshape(p, b, 2 * i)
    w_real = real_weight() if real_weight is not None else _real_block_weight(weight)
    y = torch.bmm(xr, w_real).reshape(p, b, o, 2)
    return torch.view_as_complex(y.permute(1, 2, 0, 3).reshape(b, o, *modes, 2).contiguous())


class SpectralConv(nn.Module):
    """Global convolution parameterised by complex weights on the lowest Fourier modes.

    ``y = irfftn( R * rfftn(x) )`` where ``R`` is a learned complex matrix (in_channels x
    out_channels) per retained frequency. Retained frequencies are ``|k_d| < modes`` along every
    non-last spatial axis (both the positive and the negative "corner" blocks of the full FFT
    axes) and ``0 <= k < modes`` along the last axis (the half-spectrum of ``rfftn``). On a grid
    too small for ``modes`` the available frequencies are used (a sub-block of the same weights),
    so the layer is defined on any resolution.

    Args:
        spatial_dims: number of spatial dimensions, 2 or 3.
        in_channels: input channels.
        out_channels: output channels.
        modes: number of retained modes per axis (int or one per spatial axis).

    Raises:
        ValueError: if ``spatial_dims`` is not 2 or 3, channels are not positive or a mode count < 1.
    """

    def __init__(
        self, spatial_dims: int, in_channels: int, out_channels: int, modes: int | Sequence[int]
    ) -> None:
        super().__init__()
        if spatial_dims not in (2, 3):
            raise ValueError(f"spatial_dims must be 2 or 3, got {spatial_dims}.")
        if in_channels < 1 or out_channels < 1:
            raise ValueError(f"in_channels and out_channels must be >= 1, got {in_channels}, {out_channels}.")
        modes_t = (int(modes),) * spatial_dims if isinstance(modes, int) else tuple(int(m) for m in modes)
        if len(modes_t) != spatial_dims or min(modes_t) < 1:
            raise ValueError(f"modes must be >= 1 per axis ({spatial_dims} axes), got {modes}.")
        self.spatial_dims = spatial_dims
        self.in_channels = in_channels
        self.out_channels = out_channels
        self.modes = modes_t
        # Non-last axes store 2*m frequencies (first m: k = 0..m-1, last m: k = -m..-1);
        # the last axis stores k = 0..m-1. Real storage with a trailing (re, im) axis so that
        # module.to(dtype) / .double() convert the weights like every other parameter.
        shape = (in_channels, out_channels, *[2 * m for m in modes_t[:-1]], modes_t[-1], 2)
        scale = 1.0 / (in_channels * out_channels)
        self.weight = nn.Parameter(scale * torch.rand(shape))
        self._block_cache: tuple | None = None  # see _weight_block

    def _weight_block(self, spatial_shape: tuple[int, ...], dtype: torch.dtype):
        """The complex weights of the frequencies a grid keeps, compact, and a callable giving their real block form.

        Without autograd (inference: the latent geodesic's T steps reuse one grid) the block is cached until the
        weights change (``_version`` counts in-place updates: optimiser steps, ``load_state_dict``).
        """
        key = None
        if not (torch.is_grad_enabled() and self.weight.requires_grad):
            key = (spatial_shape, dtype, self.weight.device, self.weight.data_ptr(), self.weight._version)
            if self._block_cache is not None and self._block_cache[0] == key:
                return self._block_cache[1], self._block_cache[2]
        last = min(self.modes[-1], spatial_shape[-1] // 2 + 1)
        ws = torch.view_as_complex(self.weight.to(dtype).contiguous())[..., :last]
        for d, (_, pos, neg) in enumerate(self._axis_modes(spatial_shape)):
            m = self.modes[d]
            if pos < m or neg < m:
                ws = torch.cat([ws.narrow(2 + d, 0, pos), ws.narrow(2 + d, 2 * m - neg, neg)], dim=2 + d)
        if key is None:
            return ws, None
        real: list = []

        def real_weight():
            if not real:
                real.append(_real_block_weight(ws))
            return real[0]

        self._block_cache = (key, ws, real_weight)
        return ws, real_weight

    def _axis_modes(self, spatial_shape: Sequence[int]) -> list[tuple[int, int, int]]:
        """Per non-last axis ``(n, pos, neg)``: frequencies ``k = 0 .. pos-1`` and ``k = -neg .. -1`` are kept."""
        # the negative block never overlaps the positive one, also on grids smaller than 2 * modes
        return [(n, min(m, (n + 1) // 2), min(m, n // 2)) for n, m in zip(spatial_shape[:-1], self.modes[:-1])]

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """
        Args:
            x: (B, in_channels, *S) real tensor, any spatial size S.

        Returns:
            (B, out_channels, *S) tensor of the same dtype.

        Raises:
            ValueError: on a wrong number of dimensions or channels.
        """
        _check_field(x, self.spatial_dims, self.in_channels, "x")
        spatial_shape = tuple(x.shape[2:])
        dims = tuple(range(2, 2 + self.spatial_dims))
        x_ft = torch.fft.rfftn(x, dim=dims)
        last = min(self.modes[-1], spatial_shape[-1] // 2 + 1)
        # Gather the kept corner blocks into one compact block, laid out like the weights (k >= 0 first, then
        # k < 0), mix the channels there, and scatter back by concatenation with zeros: writing each corner into
        # a zero spectrum in place would cost a copy of the spectrum per corner under autograd. An axis whose
        # every frequency is kept is already in that layout.
        xs = x_ft[..., :last]
        axes = self._axis_modes(spatial_shape)
        for d, (n, pos, neg) in enumerate(axes):
            if pos + neg < n:
                xs = torch.cat([xs.narrow(2 + d, 0, pos), xs.narrow(2 + d, n - neg, neg)], dim=2 + d)
        ws, real_ws = self._weight_block(spatial_shape, x.dtype)
        out_ft = _mix_channels(xs, ws, real_ws)
        for d, (n, pos, neg) in enumerate(axes):
            if pos + neg < n:
                gap = list(out_ft.shape)
                gap[2 + d] = n - pos - neg
                parts = [out_ft.narrow(2 + d, 0, pos), out_ft.new_zeros(gap), out_ft.narrow(2 + d, pos, neg)]
                out_ft = torch.cat(parts, dim=2 + d)
        if last < x_ft.shape[-1]:
            pad = list(out_ft.shape)
            pad[-1] = x_ft.shape[-1] - last
            out_ft = torch.cat([out_ft, out_ft.new_zeros(pad)], dim=-1)
        return torch.fft.irfftn(out_ft, s=spatial_shape, dim=dims)

    def extra_repr(self) -> str:
        channels = f"{self.in_channels}->{self.out_channels}"
        return f"spatial_dims={self.spatial_dims}, channels={channels}, modes={self.modes}"


class FNOBlock(nn.Module):
    """One Fourier layer ``act(W x + H x)``: pointwise linear map plus spectral convolution.

    Args:
        spatial_dims: 2 or 3.
        channels: input and output channels (the operator width).
        modes: Fourier modes kept per axis by ``H``.
        act: activation (MONAI ``Act`` name or (name, kwargs)); a smooth one (GELU default)
            keeps the latent evolution smooth, as in the paper. ``None`` for a linear layer.

    Raises:
        ValueError: see :class:`SpectralConv`.
    """

    def __init__(
        self, spatial_dims: int, channels: int, modes: int | Sequence[int], act: ActType = "GELU"
    ) -> None:
        super().__init__()
        self.spatial_dims = spatial_dims
        self.channels = channels
        self.spectral = SpectralConv(spatial_dims, channels, channels, modes)
        self.pointwise = Conv[Conv.CONV, spatial_dims](channels, channels, kernel_size=1)
        self.act = get_act_layer(act) if act is not None else nn.Identity()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """
        Args:
            x: (B, channels, *S).

        Returns:
            (B, channels, *S).
        """
        _check_field(x, self.spatial_dims, self.channels, "x")
        return self.act(self.spectral(x) + self.pointwise(x))


class FNO(nn.Module):
    """Fourier neural operator: lift (1x1 conv) -> ``num_layers`` FNO blocks -> projection.

    Args:
        spatial_dims: 2 or 3.
        in_channels: input channels.
        out_channels: output channels.
        width: channels inside the operator.
        modes: Fourier modes per axis.
        num_layers: number of FNO blocks; the last one has no activation (as in Li et al. 2021).
        act: activation of the blocks and of the projection head.
        zero_init_output: zero-initialise the final projection so the operator starts as the zero map
            (used by the residual propagator so that training starts from a stationary path).

    Raises:
        ValueError: for ``num_layers < 1`` or ``width < 1``.
    """

    def __init__(
        self,
        spatial_dims: int,
        in_channels: int,
        out_channels: int,
        width: int = 20,
        modes: int | Sequence[int] = 8,
        num_layers: int = 4,
        act: ActType = "GELU",
        zero_init_output: bool = False,
    ) -> None:
        super().__init__()
        if num_layers < 1:
            raise ValueError(f"num_layers must be >= 1, got {num_layers}.")
        if width < 1:
            raise ValueError(f"width must be >= 1, got {width}.")
        conv = Conv[Conv.CONV, spatial_dims]
        self.spatial_dims = spatial_dims
        self.in_channels = in_channels
        self.out_channels = out_channels
        self.lift = conv(in_channels, width, kernel_size=1)
        self.blocks = nn.Sequential(
            *[
                FNOBlock(spatial_dims, width, modes, act=act if i < num_layers - 1 else None)
                for i in range(num_layers)
            ]
        )
        self.project = nn.Sequential(
            conv(width, 2 * width, kernel_size=1),
            get_act_layer(act) if act is not None else nn.Identity(),
            conv(2 * width, out_channels, kernel_size=1),
        )
        if zero_init_output:
            nn.init.zeros_(self.project[-1].weight)
            nn.init.zeros_(self.project[-1].bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """
        Args:
            x: (B, in_channels, *S), any S.

        Returns:
            (B, out_channels, *S).
        """
        _check_field(x, self.spatial_dims, self.in_channels, "x")
        return self.project(self.blocks(self.lift(x)))


class LatentGeodesicPropagator(nn.Module):
    """The NeurEPDiff propagator ``G``: ``z_{t+1} = z_t + dt G(z_t)`` (or ``G(z_t)``), applied T times.

    EPDiff is autonomous (its right-hand side does not depend on t), so one operator shared
    over all steps is the right inductive bias. With ``residual=True`` the FNO learns the latent
    time derivative and a step is an explicit Euler step with ``dt = 1 / T`` (a learned
    integrator: better conditioned, since a step moves the velocity little, and the same operator
    serves another T). The output head is zero-initialised, so an untrained propagator returns
    the stationary path ``z_t = z_0``, the first-order approximation of a geodesic.
    ``residual=False`` gives the paper's literal form ``z_{t+1} = G(z_t)``.

    Args:
        spatial_dims: 2 or 3.
        channels: latent channels C.
        num_steps: number of steps T; :meth:`forward` returns T + 1 latents.
        width, modes, num_layers, act: FNO hyper-parameters.
        residual: learn the time derivative (default) or the map itself.

    Raises:
        ValueError: for ``num_steps < 1``.
    """

    def __init__(
        self,
        spatial_dims: int,
        channels: int,
        num_steps: int = 7,
        width: int = 20,
        modes: int | Sequence[int] = 8,
        num_layers: int = 4,
        act: ActType = "GELU",
        residual: bool = True,
    ) -> None:
        super().__init__()
        if num_steps < 1:
            raise ValueError(f"num_steps must be >= 1, got {num_steps}.")
        self.spatial_dims = spatial_dims
        self.channels = channels
        self.num_steps = num_steps
        self.residual = residual
        self.operator = FNO(
            spatial_dims, channels, channels, width=width, modes=modes, num_layers=num_layers, act=act,
            zero_init_output=residual,
        )

    def step(self, z: torch.Tensor, dt: float | None = None) -> torch.Tensor:
        """One step ``z_t -> z_{t+1}``; z: (B, C, *s); ``dt`` defaults to ``1 / num_steps``."""
        if not self.residual:
            return self.operator(z)
        return z + (1.0 / self.num_steps if dt is None else dt) * self.operator(z)

    def forward(self, z0: torch.Tensor, num_steps: int | None = None) -> torch.Tensor:
        """
        Args:
            z0: (B, C, *s) initial latent velocity.
            num_steps: override of T (default: the constructor's).

        Returns:
            (B, T+1, C, *s); index 0 is ``z0`` itself.

        Raises:
            ValueError: on a wrong shape of ``z0`` or ``num_steps < 1``.
        """
        _check_field(z0, self.spatial_dims, self.channels, "z0")
        steps = self.num_steps if num_steps is None else int(num_steps)
        if steps < 1:
            raise ValueError(f"num_steps must be >= 1, got {num_steps}.")
        zs = [z0]
        for _ in range(steps):
            zs.append(self.step(zs[-1], 1.0 / steps))
        return torch.stack(zs, dim=1)

