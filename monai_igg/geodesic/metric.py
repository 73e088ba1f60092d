"""The right-invariant fluid metric ``L = (-alpha * Lap + gamma * I)^power`` on the periodic torus.

The operator is diagonal in the Fourier basis, so ``L`` and ``K = L^-1`` are multiplications of
the real FFT of each vector component by a cached symbol. The Laplacian symbol is the one of the
periodic 3-point (5/7-point) finite-difference stencil, ``sum_d 2 - 2 cos(2 pi k_d / N_d)``,
which is what the rest of the core uses for derivatives: the same torus, the same grid.

float16 / bfloat16 fields are transformed in float32 (there are no half-precision FFTs on CPU) and
returned in their own dtype; energies and inner products of them are float32, which they overflow
in float16. An empty batch gives an empty result.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch

from ._checks import _check_nonempty_spatial, check_positive, check_vector_field, compute_dtype

__all__ = ["FluidMetric"]


class FluidMetric:
    """Sobolev metric ``L = (-alpha * Lap + gamma * I)^power`` acting on periodic vector fields.

    Args:
        alpha: weight of the Laplacian (smoothness), > 0. The paper uses 3.
        gamma: weight of the identity, > 0. The paper uses 1.
        power: exponent of the operator, > 0 (need not be an integer). The paper uses 3.

    Raises:
        ValueError: if ``alpha``, ``gamma`` or ``power`` is not a finite number > 0.

    Example::

        metric = FluidMetric(alpha=3.0, gamma=1.0, power=3)
        m = metric.momentum(v)          # (B, D, *S)
        e = metric.energy(v)            # (B,)
    """

    def __init__(self, alpha: float = 3.0, gamma: float = 1.0, power: float = 3.0) -> None:
        check_positive(alpha, "alpha")
        check_positive(gamma, "gamma")
        check_positive(power, "power")
        self.alpha = float(alpha)
        self.gamma = float(gamma)
        self.power = float(power)
        # Symbols depend only on (shape, device, dtype); computing them per call would put
        # trig and pow work on the hot path of every EPDiff step.
        self._cache: dict[tuple, torch.Tensor] = {}

    def __repr__(self) -> str:
        return f"FluidMetric(alpha={self.alpha}, gamma={self.gamma}, power={self.power})"

    def config(self) -> dict:
        """Constructor arguments, e.g. for saving with a checkpoint."""
        return {"alpha": self.alpha, "gamma": self.gamma, "power": self.power}

    def base_symbol(self, spatial_shape: Sequence[int], device=None, dtype=torch.float32) -> torch.Tensor:
        """Symbol of ``-alpha * Lap + gamma * I`` on the rfft grid of ``spatial_shape``.

        Returns:
            real tensor of shape ``(*S[:-1], S[-1] // 2 + 1)``.
        """
        spatial_shape = tuple(int(s) for s in spatial_shape)
        key = ("base", spatial_shape, torch.device(device) if device is not None else None, dtype)
        sym = self._cache.get(key)
        if sym is None:
            lap = torch.zeros((), dtype=torch.float64)
            dims = len(spatial_shape)
            for d, n in enumerate(spatial_shape):
                k = torch.arange(n // 2 + 1 if d == dims - 1 else n, dtype=torch.float64)
                term = 2.0 - 2.0 * torch.cos(2.0 * math.pi * k / n)
                shape = [1] * dims
                shape[d] = -1
                lap = lap + term.reshape(shape)
            sym = (self.alpha * lap + self.gamma).to(device=device, dtype=dtype)
            self._cache[key] = sym
        return sym

    def symbol(self, spatial_shape: Sequence[int], exponent: float = 1.0, device=None, dtype=torch.float32):
        """Symbol of ``L^exponent`` on the rfft grid, cached per (shape, exponent, device, dtype)."""
        spatial_shape = tuple(int(s) for s in spatial_shape)
        key = ("pow", spatial_shape, float(exponent), torch.device(device) if device is not None else None, dtype)
        sym = self._cache.get(key)
        if sym is None:
            base = self.base_symbol(spatial_shape, device=device, dtype=torch.float64)
            sym = base.pow(self.power * float(exponent)).to(device=device, dtype=dtype)
            self._cache[key] = sym
        return sym

    def apply(self, x: torch.Tensor, exponent: float = 1.0) -> torch.Tensor:
        """Apply ``L^exponent`` to every channel of a periodic field.

        Args:
            x: real tensor ``(B, C, *S)`` with 2 or 3 spatial dims (any channel count).
            exponent: 1 gives ``L``, -1 gives ``K``, -0.5 gives ``K^(1/2)``.

        Returns:
            tensor of the shape and dtype of ``x`` (float16 / bfloat16 are computed in float32).

        Raises:
            ValueError: if ``x`` is not a floating ``(B, C, H, W)`` or ``(B, C, D, H, W)`` tensor or has
                an empty spatial axis.
        """
        if not isinstance(x, torch.Tensor) or x.ndim not in (4, 5):
            shape = tuple(x.shape) if isinstance(x, torch.Tensor) else type(x).__name__
            raise ValueError(f"`x` must have shape (B, C, *S) with 2 or 3 spatial dims, got {shape}.")
        if not x.is_floating_point():
            raise ValueError(f"`x` must be a floating point tensor, got dtype {x.dtype}.")
        _check_nonempty_spatial(x, "x", 2)
        if x.numel() == 0:  # B == 0 or C == 0: the FFT backends reject empty batches
            return x.clone()
        spatial = tuple(x.shape[2:])
        dims = tuple(range(2, x.ndim))
        work = compute_dtype(x.dtype)
        sym = self.symbol(spatial, exponent, device=x.device, dtype=work)
        out = torch.fft.irfftn(torch.fft.rfftn(x.to(work), dim=dims) * sym, s=spatial, dim=dims)
        return out.to(x.dtype)

    def momentum(self, v: torch.Tensor) -> torch.Tensor:
        """``m = L v``.

        Args:
            v: velocity field ``(B, D, *S)``.

        Returns:
            momentum ``(B, D, *S)``.

        Raises:
            ValueError: if ``v`` is not a finite ``(B, D, *S)`` field with ``D == len(S)``.
        """
        check_vector_field(v, "v")
        return self.apply(v, 1.0)

    def velocity(self, m: torch.Tensor) -> torch.Tensor:
        """``v = K m = L^-1 m``.

        Args:
            m: momentum field ``(B, D, *S)``.

        Returns:
            velocity ``(B, D, *S)``.
        """
        check_vector_field(m, "m")
        return self.apply(m, -1.0)

    def inner(self, u: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
        """Metric inner product ``(L u, w)`` summed over voxels and components.

        Args:
            u: field ``(B, D, *S)``.
            w: field of the same shape.

        Returns:
            tensor ``(B,)`` (float32 for float16 / bfloat16 fields).
        """
        check_vector_field(u, "u")
        check_vector_field(w, "w")
        if u.shape != w.shape:
            raise ValueError(f"`u` and `w` must have the same shape, got {tuple(u.shape)} and {tuple(w.shape)}.")
        work = compute_dtype(u.dtype)
        return (self.apply(u.to(work), 1.0) * w.to(work)).flatten(1).sum(1)

    def energy(self, v: torch.Tensor) -> torch.Tensor:
        """Kinetic energy ``(L v, v)`` summed over voxels and components.

        Computed in the Fourier domain (Parseval), which is exact and needs one FFT.

        Args:
            v: velocity ``(B, D, *S)``.

        Returns:
            tensor ``(B,)``, >= 0 (float32 for float16 / bfloat16 fields).
        """
        check_vector_field(v, "v")
        work = compute_dtype(v.dtype)
        if v.shape[0] == 0:
            return v.new_zeros(0, dtype=work)
        v = v.to(work)
        spatial = tuple(v.shape[2:])
        vh = torch.fft.rfftn(v, dim=tuple(range(2, v.ndim)))
        return self.energy_of_rfft(vh, spatial)

    def energy_of_rfft(self, vh: torch.Tensor, spatial_shape: Sequence[int]) -> torch.Tensor:
        """:meth:`energy` of a field given by its real FFT ``vh = rfftn(v)`` (Parseval, no transform).

        Args:
            vh: complex ``(B, D, *S[:-1], S[-1] // 2 + 1)``.
            spatial_shape: ``S``.

        Returns:
            tensor ``(B,)`` in ``vh``'s real dtype.
        """
        spatial = tuple(int(n) for n in spatial_shape)
        work = vh.real.dtype
        sym = self.symbol(spatial, 1.0, device=vh.device, dtype=work)
        # rfft keeps half of the last axis: interior frequencies stand for two conjugate terms.
        n_last = spatial[-1]
        weight = torch.full((n_last // 2 + 1,), 2.0, dtype=work, device=vh.device)
        weight[0] = 1.0
        if n_last % 2 == 0:
            weight[-1] = 1.0
        dens = (vh.real.square() + vh.imag.square()) * sym * weight
        return dens.flatten(1).sum(1) / math.prod(spatial)

    def random_velocity(
        self,
        batch_size: int,
        spatial_shape: Sequence[int],
        max_displacement: float = 3.0,
        smoothness: float = 2.0,
        generator: torch.Generator | None = None,
        dtype: torch.dtype = torch.float32,
        device=None,
    ) -> torch.Tensor:
        """A smooth random velocity: ``K^smoothness`` applied to white noise, rescaled.

        Args:
            batch_size: number of fields B.
            spatial_shape: ``S``, 2 or 3 entries.
            max_displacement: after scaling, ``max_x |v(x)|`` (voxels) of each field.
            smoothness: exponent of ``K`` applied to the noise (> 0).
            generator: optional ``torch.Generator`` for reproducibility (CPU).
            dtype: floating dtype of the result.
            device: device of the result.

        Returns:
            tensor ``(B, D, *S)``.
        """
        spatial_shape = tuple(int(s) for s in spatial_shape)
        if len(spatial_shape) not in (2, 3):
            raise ValueError(f"`spatial_shape` must have 2 or 3 entries, got {spatial_shape}.")
        check_positive(max_displacement, "max_displacement")
        check_positive(smoothness, "smoothness")
        noise = torch.randn((batch_size, len(spatial_shape), *spatial_shape), generator=generator, dtype=torch.float64)
        v = self.apply(noise, -float(smoothness))
        norm = v.square().sum(1, keepdim=True).sqrt().flatten(1).amax(1)
        v = v * (max_displacement / norm).reshape(-1, *([1] * (v.ndim - 1)))
        return v.to(dtype=dtype, device=device)
