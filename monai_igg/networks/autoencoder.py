"""NeurEPDiff autoencoder: stage 1 of IGG (Wu et al., IPMI 2025, Sec. 3.1).

``encode(s, f) -> z0``  a low-resolution latent initial velocity (convolutional encoder);
``propagate(z0) -> z``  the latent geodesic ``z_0 ... z_T`` by a Fourier neural operator;
``decode(z) -> v``      full-resolution velocities ``v_0 ... v_T`` (decoder shared over t);
``forward(s, f)``       the above plus the flow ``phi_t``, ``phi_t^-1`` and ``s o phi_t^-1``.

Boundary model: the periodic torus of :mod:`monai_igg.geodesic`. Every convolution therefore uses
circular padding, learned upsampling is a kernel-2 / stride-2 transposed convolution (no border
effects) and the final upsampling is band-limited Fourier interpolation (exact on the torus), so
the network never sees an artificial border that the geodesic core does not have.

Smooth decoder output: the last convolution produces a field ``u`` and the velocity is
``v = L^-e u`` (``e = velocity_smoothing``, default 1, i.e. ``v = K u``: the decoder predicts a
momentum-like field and the metric's kernel maps it into V). ``K`` is a strong low-pass filter
(``(1 + alpha |k|^2)^-3`` for the paper's metric), so decoded velocities are smooth by
construction, the energy ``(L v, v) = (u, K u)`` is finite, and the Jacobian determinant of the
integrated flow stays positive for moderate velocities. ``e = 0.5`` gives ``v = K^(1/2) u``
(energy = ``||u||^2``) and ``e = 0`` switches the smoothing off. The decoder learns its output on
a grid coarser than the image (by default 1/4 of the image size for ``downsample = 8``) and
Fourier-interpolates it in the same FFT pass as ``K``: ``K`` leaves almost nothing above that
grid's Nyquist frequency, and full-resolution convolutions for each of the T + 1 time points
would cost more than shooting EPDiff itself.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import torch
import torch.nn as nn

from monai_igg.geodesic import (
    FLASH_MODEL_DERIVATIVE,
    FluidMetric,
    band_symbol,
    from_band,
    integrate,
    linearized_registration_step,
    pad_band,
    shoot,
    shoot_band,
    to_band,
    warp,
)
from monai_igg.geodesic.spectral import fourier_downsample, fourier_upsample, metric_symbol  # noqa: F401 (re-exported)
from monai_igg.networks.fno import LatentGeodesicPropagator
from monai_igg.networks.neurepdiff_blocks import (  # noqa: F401 (re-exported)
    ActType,
    NeurEPDiffDecoder,
    NeurEPDiffEncoder,
    PeriodicConvBlock,
    _check_downsample,
)

__all__ = [
    "PeriodicConvBlock",
    "NeurEPDiffEncoder",
    "NeurEPDiffDecoder",
    "NeurEPDiffAutoencoder",
    "fourier_upsample",
    "metric_symbol",
    "OUTPUT_KEYS",
]

#: shooting methods of the numerical path that run on the decoder's band
BAND_METHODS = ("flash",)

def _below_nyquist(grid) -> tuple[int, ...]:
    """Band modes of the frequencies strictly below a grid's Nyquist frequency (``n - 1`` for an even size)."""
    return tuple(int(n) - 1 if int(n) % 2 == 0 and int(n) > 1 else int(n) for n in grid)


#: keys of the dictionary returned by :meth:`NeurEPDiffAutoencoder.forward`
OUTPUT_KEYS = ("latents", "velocities", "phi", "phi_inv", "warped")


class NeurEPDiffAutoencoder(nn.Module):
    """NeurEPDiff autoencoder whose latent space carries EPDiff geodesics (IGG stage 1).

    Args:
        spatial_dims: 2 or 3.
        in_channels: channels of the source and target images.
        latent_channels: C of the latent velocity (paper: 20).
        downsample: factor between image and latent grids, a power of two (paper: 8, 128^2 -> 16^2).
        num_steps: T, the number of geodesic steps; latents/velocities have T + 1 time points.
        metric: the :class:`FluidMetric` of the geodesics (or its ``config()`` dict).
        fno_modes: Fourier modes per axis of the propagator.
        fno_width: channels inside the propagator.
        fno_layers: Fourier layers per propagation step.
        residual_propagation: ``z_{t+1} = z_t + G(z_t) / T`` (default) or ``z_{t+1} = G(z_t)``.
        channels: encoder/decoder feature channels per level (``log2(downsample)`` entries).
        velocity_smoothing: exponent ``e`` of the decoder output map ``v = L^-e u`` (default 1 = ``K``).
        decoder_levels: learned x2 upsampling stages of the decoder, the rest is Fourier
            interpolation (see :class:`NeurEPDiffDecoder`; None: its default).
        blocks_per_level: stride-1 convolution blocks per resolution level in encoder and decoder.
        act: activation of every block (smooth GELU by default).
        norm: optional normalisation of the encoder/decoder blocks (default none).
        registration_features: start from the closed-form first step of LDDMM for the pair,
            :func:`~monai_igg.geodesic.linearized_registration_step` (no shooting), and learn corrections
            to it. The encoder reads the step as ``spatial_dims`` more input channels, the first
            ``spatial_dims`` latent channels carry its band-limited copy on the latent grid
            (:func:`~monai_igg.geodesic.spectral.fourier_downsample`), and the decoder adds those channels back
            at full resolution (:func:`fourier_upsample`). So ``z0`` stays the whole latent velocity (stage 2
            samples it without any pair), and a freshly initialised network already returns the step, whose
            direction and length follow the pair's motion. Without it the 32^3 encoder stayed on the plateau
            where it returns about the same field for every pair.
        registration_iterations: ``num_iterations`` of that step (each two FFTs and a warp per pair).

    Raises:
        ValueError: for unsupported ``spatial_dims``, a ``downsample`` that is not a power of two,
            ``num_steps < 1`` or a ``metric`` that is neither a FluidMetric nor its config.

    Example::

        ae = NeurEPDiffAutoencoder(spatial_dims=2, in_channels=1, latent_channels=20, downsample=8,
                                   num_steps=7, metric=FluidMetric(3.0, 1.0, 3), fno_modes=8, fno_width=20)
        z0 = ae.encode(source, target)   # (B, 20, 16, 16) for 128^2 inputs
        z = ae.propagate(z0)             # (B, 8, 20, 16, 16), z[:, 0] is z0
        v = ae.decode(z)                 # (B, 8, 2, 128, 128)
        out = ae(source, target)         # dict, see forward()
    """

    def __init__(
        self,
        spatial_dims: int = 2,
        in_channels: int = 1,
        latent_channels: int = 20,
        downsample: int = 8,
        num_steps: int = 7,
        metric: FluidMetric | Mapping[str, Any] | None = None,
        fno_modes: int = 8,
        fno_width: int = 20,
        fno_layers: int = 4,
        residual_propagation: bool = True,
        channels: Sequence[int] | None = None,
        velocity_smoothing: float = 1.0,
        decoder_levels: int | None = None,
        blocks_per_level: int = 1,
        act: ActType = "GELU",
        norm: ActType = None,
        registration_features: bool = False,
        registration_iterations: int = 1,
    ) -> None:
        super().__init__()
        if spatial_dims not in (2, 3):
            raise ValueError(f"spatial_dims must be 2 or 3, got {spatial_dims}.")
        if in_channels < 1 or latent_channels < 1:
            raise ValueError(
                f"in_channels and latent_channels must be >= 1, got {in_channels}, {latent_channels}."
            )
        if isinstance(num_steps, bool) or not isinstance(num_steps, int) or num_steps < 1:
            raise ValueError(f"num_steps must be an integer >= 1, got {num_steps!r}.")
        _check_downsample(downsample)
        if metric is None:
            metric = FluidMetric()
        elif isinstance(metric, Mapping):
            metric = FluidMetric(**metric)
        elif not isinstance(metric, FluidMetric):
            raise ValueError(f"metric must be a FluidMetric or its config dict, got {type(metric).__name__}.")
        self.spatial_dims = spatial_dims
        self.in_channels = in_channels
        self.latent_channels = latent_channels
        self.downsample = downsample
        self.num_steps = num_steps
        self.metric = metric
        # Everything needed to rebuild the model from a checkpoint (plain Python types only so that
        # torch.load(weights_only=True) accepts it).
        self.config: dict[str, Any] = {
            "spatial_dims": spatial_dims,
            "in_channels": in_channels,
            "latent_channels": latent_channels,
            "downsample": downsample,
            "num_steps": num_steps,
            "metric": metric.config(),
            "fno_modes": fno_modes,
            "fno_width": fno_width,
            "fno_layers": fno_layers,
            "residual_propagation": residual_propagation,
            "channels": list(channels) if channels is not None else None,
            "velocity_smoothing": float(velocity_smoothing),
            "decoder_levels": decoder_levels,
            "blocks_per_level": blocks_per_level,
            "act": act,
            "norm": norm,
        }
        self.registration_features = bool(registration_features)
        if self.registration_features:
            if latent_channels < spatial_dims:
                raise ValueError(
                    f"registration_features needs latent_channels >= spatial_dims={spatial_dims}, "
                    f"got {latent_channels}."
                )
            if isinstance(registration_iterations, bool) or not isinstance(registration_iterations, int) \
                    or registration_iterations < 1:
                raise ValueError(f"registration_iterations must be an integer >= 1, got {registration_iterations!r}.")
            # only when set: the config of a default model, hence its checkpoints, stays as before the option
            self.config["registration_features"] = True
            self.config["registration_iterations"] = int(registration_iterations)
        self.registration_iterations = int(registration_iterations)
        self.encoder = NeurEPDiffEncoder(
            spatial_dims, in_channels, latent_channels, downsample, channels=channels,
            blocks_per_level=blocks_per_level, act=act, norm=norm,
            extra_channels=spatial_dims if self.registration_features else 0,
        )
        self.propagator = LatentGeodesicPropagator(
            spatial_dims, latent_channels, num_steps=num_steps, width=fno_width, modes=fno_modes,
            num_layers=fno_layers, act=act, residual=residual_propagation,
        )
        self.decoder = NeurEPDiffDecoder(
            spatial_dims, latent_channels, downsample, metric, channels=channels,
            velocity_smoothing=velocity_smoothing, learned_levels=decoder_levels,
            blocks_per_level=blocks_per_level, act=act, norm=norm,
        )

    @classmethod
    def from_config(cls, config: Mapping[str, Any]) -> NeurEPDiffAutoencoder:
        """Rebuild a model from :attr:`config` (e.g. stored beside the weights in a checkpoint)."""
        return cls(**dict(config))

    # ------------------------------------------------------------------ shapes and checks
    def latent_shape(self, spatial_shape: Sequence[int]) -> tuple[int, ...]:
        """Shape ``(C, *s)`` of ``z0`` for images of spatial shape ``S`` (``s = S / downsample``).

        Raises:
            ValueError: wrong number of axes or a size not divisible by ``downsample``.
        """
        spatial_shape = tuple(int(n) for n in spatial_shape)
        self._check_spatial(spatial_shape, "spatial_shape")
        return (self.latent_channels, *[n // self.downsample for n in spatial_shape])

    def band_modes(self, spatial_shape: Sequence[int]) -> tuple[int, ...]:
        """Fourier modes per axis of the band that decoded velocities live in, for images of shape ``S``.

        The decoder Fourier-interpolates its last field from the grid ``S / spectral_factor`` and keeps every
        frequency strictly below that grid's Nyquist frequency: ``n - 1`` modes for an even size ``n``. So
        :meth:`decode` ``(band=True)`` is exact, and the band geodesics of ``shooting_method="flash"`` cost
        the same whatever ``S`` (if the decoder learns at full resolution, ``spectral_factor`` 1, the band
        drops the Nyquist bin of its output).

        Raises:
            ValueError: wrong number of axes or a size not divisible by ``downsample``.
        """
        spatial_shape = tuple(int(n) for n in spatial_shape)
        self._check_spatial(spatial_shape, "spatial_shape")
        return _below_nyquist(n // self.decoder.spectral_factor for n in spatial_shape)

    def _check_spatial(self, spatial_shape: tuple[int, ...], name: str) -> None:
        if len(spatial_shape) != self.spatial_dims:
            raise ValueError(f"{name} must have {self.spatial_dims} spatial axes, got {spatial_shape}.")
        if any(n % self.downsample or n < self.downsample for n in spatial_shape):
            raise ValueError(
                f"every spatial size of {name} must be a positive multiple of downsample={self.downsample}, "
                f"got {spatial_shape}."
            )

    def _check_pair(self, source: torch.Tensor, target: torch.Tensor) -> None:
        for name, x in (("source", source), ("target", target)):
            if not isinstance(x, torch.Tensor) or x.ndim != self.spatial_dims + 2:
                shape = tuple(x.shape) if isinstance(x, torch.Tensor) else type(x).__name__
                raise ValueError(
                    f"{name} must have shape (B, {self.in_channels}, *S) with {self.spatial_dims} "
                    f"spatial dims, got {shape}."
                )
            if x.shape[1] != self.in_channels:
                raise ValueError(
                    f"{name} must have in_channels={self.in_channels} channels, got shape {tuple(x.shape)}."
                )
        if source.shape != target.shape:
            raise ValueError(
                f"source and target must have the same shape, got {tuple(source.shape)} and "
                f"{tuple(target.shape)}."
            )
        self._check_spatial(tuple(source.shape[2:]), f"source (shape {tuple(source.shape)})")

    def _check_latent(self, z: torch.Tensor, name: str, sequence: bool) -> None:
        rank = self.spatial_dims + (3 if sequence else 2)
        cdim = 2 if sequence else 1
        layout = "(B, T+1, C, *s)" if sequence else "(B, C, *s)"
        if not isinstance(z, torch.Tensor) or z.ndim != rank or z.shape[cdim] != self.latent_channels:
            shape = tuple(z.shape) if isinstance(z, torch.Tensor) else type(z).__name__
            raise ValueError(f"{name} must have shape {layout} with C={self.latent_channels}, got {shape}.")

    # ------------------------------------------------------------------ the three maps
    def encode(self, source: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        """Latent initial velocity of a pair.

        Args:
            source: template images ``(B, in_channels, *S)``.
            target: target images of the same shape.

        Returns:
            ``z0``: ``(B, latent_channels, *S / downsample)``; with ``registration_features`` its first
            ``spatial_dims`` channels include the band-limited linearised registration of the pair.

        Raises:
            ValueError: mismatched shapes, wrong channel count or rank, sizes not divisible by downsample.
        """
        self._check_pair(source, target)
        if not self.registration_features:
            return self.encoder(source, target)
        step = linearized_registration_step(source, target.to(source.dtype), self.metric, self.registration_iterations)
        z0 = self.encoder(source, target, step)
        d = self.spatial_dims
        carried = fourier_downsample(step.to(z0.dtype), z0.shape[2:])
        return torch.cat([z0[:, :d] + carried, z0[:, d:]], dim=1)

    def propagate(self, z0: torch.Tensor, num_steps: int | None = None) -> torch.Tensor:
        """Latent geodesic by the FNO propagator.

        Args:
            z0: ``(B, C, *s)``.
            num_steps: override T (default ``self.num_steps``).

        Returns:
            ``(B, T+1, C, *s)`` with ``[:, 0] == z0``.
        """
        self._check_latent(z0, "z0", sequence=False)
        return self.propagator(z0, num_steps=num_steps)

    def decode(self, z: torch.Tensor, band: bool = False, spatial_shape: Sequence[int] | None = None) -> torch.Tensor:
        """Velocities, one decoder shared over all time points.

        Args:
            z: latent geodesic ``(B, T+1, C, *s)`` or a single latent ``(B, C, *s)``.
            band: return the Fourier-series coefficients of the velocities on their band
                (:meth:`band_modes`, the layout of :func:`~monai_igg.geodesic.to_band`) instead of the
                full-resolution fields: no full-resolution FFT is taken, and ``from_band(.., S)`` of the
                result equals ``decode(z)``.
            spatial_shape: the image grid ``S`` of a band result (default ``s * downsample``).

        Returns:
            ``(B, T+1, spatial_dims, *s * downsample)`` (or ``(B, spatial_dims, *S)`` for a single latent);
            for ``band=True`` complex ``(B, T+1, spatial_dims, *modes)`` (or ``(B, spatial_dims, *modes)``).

        Raises:
            ValueError: wrong rank or channel count.
        """
        single = isinstance(z, torch.Tensor) and z.ndim == self.spatial_dims + 2
        self._check_latent(z, "z", sequence=not single)
        size = (tuple(spatial_shape) if spatial_shape is not None
                else tuple(n * self.downsample for n in z.shape[-self.spatial_dims:]))
        fn = (lambda x: self._decode_band(x, size)) if band else self._decode
        if single:
            return fn(z)
        b, t = z.shape[:2]
        v = fn(z.reshape(b * t, *z.shape[2:]))
        return v.reshape(b, t, *v.shape[1:])

    def _decode(self, z: torch.Tensor) -> torch.Tensor:
        v = self.decoder(z)
        if self.registration_features:
            # the latent's velocity channels, brought back to full resolution (see ``registration_features``)
            v = v + fourier_upsample(z[:, : self.spatial_dims], v.shape[2:])
        return v

    def _decode_band(self, z: torch.Tensor, size: tuple[int, ...]) -> torch.Tensor:
        """:meth:`_decode` on the band: the series coefficients of ``u`` do not depend on the grid they are
        sampled on, so ``K`` is applied as its symbol at the image grid's frequencies of the kept modes."""
        modes = self.band_modes(size)
        u = self.decoder.features(z)
        c = to_band(u, modes)
        if self.decoder.velocity_smoothing > 0:
            c = c * band_symbol(self.metric, modes, size, -self.decoder.velocity_smoothing, u.device, u.dtype)
        if self.registration_features:
            small = _below_nyquist(z.shape[2:])  # the frequencies fourier_upsample keeps
            c = c + pad_band(to_band(z[:, : self.spatial_dims], small), modes)
        return c

    def _shoot(self, v0: torch.Tensor, size: tuple[int, ...], method: str, band: bool) -> torch.Tensor:
        """The numerical EPDiff path from a decoded ``v0`` (full resolution, or band for ``band=True``)."""
        if method not in BAND_METHODS:
            return shoot(v0, self.metric, num_steps=self.num_steps, method=method)
        # decoded velocities are band-limited (band_modes), so FLASH on that band loses nothing of v0
        c0 = v0 if band else to_band(v0, self.band_modes(size))
        cs = shoot_band(c0, self.metric, size, num_steps=self.num_steps, derivative=FLASH_MODEL_DERIVATIVE)
        return cs if band else from_band(cs.flatten(0, 1), size).reshape(*cs.shape[:3], *size)

    def flow(
        self, source: torch.Tensor, velocities: torch.Tensor, final_only: bool = False, flow_downsample: int = 1
    ) -> dict[str, torch.Tensor]:
        """Integrate velocities and deform the source at every time point.

        Args:
            source: ``(B, in_channels, *S)``.
            velocities: ``(B, T+1, D, *S)``, or band velocities ``(B, T+1, D, *modes)`` (complex).
            final_only: only what an image term at ``t = 1`` needs: ``phi_1^-1`` (``phi_inv`` ``(B, 1, D, *S)``)
                and the last warped frame (``warped`` ``(B, 1, in_channels, *S)``), no forward map: about half the
                cost of the flow.
            flow_downsample: integrate the flow on the grid ``S / flow_downsample`` and Fourier-interpolate the
                displacements to ``S`` (:func:`~monai_igg.geodesic.integrate` ``grid_size``); the warp stays at
                full resolution. The decoded velocities live on :meth:`band_modes`, so a grid that holds them
                (``S / flow_downsample >= band_modes(S)`` per axis, e.g. 2 for the default decoder) loses little,
                and the flow, the largest cost of a stage-1 step at 128^3, shrinks by ``flow_downsample^D``.

        Returns:
            dict with ``phi``, ``phi_inv`` (displacements ``(B, T+1, D, *S)``) and ``warped``
            (``source o phi_t^-1``, ``(B, T+1, in_channels, *S)``); no ``phi`` for ``final_only``.
        """
        size = tuple(source.shape[2:])
        grid = self._flow_grid(size, flow_downsample)
        phi, phi_inv = integrate(velocities, spatial_size=size, forward=not final_only, grid_size=grid,
                                 last_only=final_only)
        if final_only:
            return {"phi_inv": phi_inv, "warped": warp(source.to(phi_inv.dtype), phi_inv[:, -1]).unsqueeze(1)}
        b, t = phi_inv.shape[:2]
        src = source.to(phi_inv.dtype).unsqueeze(1).expand(b, t, *source.shape[1:])
        warped = warp(src.reshape(b * t, *source.shape[1:]), phi_inv.reshape(b * t, *phi_inv.shape[2:]))
        return {"phi": phi, "phi_inv": phi_inv, "warped": warped.reshape(b, t, *source.shape[1:])}

    def _flow_grid(self, size: tuple[int, ...], flow_downsample: int) -> tuple[int, ...] | None:
        """The grid of the flow for ``flow_downsample`` (None: the image grid), checked against the band."""
        if isinstance(flow_downsample, bool) or not isinstance(flow_downsample, int) or flow_downsample < 1:
            raise ValueError(f"flow_downsample must be an integer >= 1, got {flow_downsample!r}.")
        if flow_downsample == 1:
            return None
        if any(n % flow_downsample for n in size):
            raise ValueError(f"flow_downsample={flow_downsample} must divide the image size {size}.")
        grid = tuple(n // flow_downsample for n in size)
        modes = self.band_modes(size)
        if any(m > g for m, g in zip(modes, grid)):
            raise ValueError(
                f"flow_downsample={flow_downsample} gives the flow grid {grid}, smaller than the band {modes} of the "
                f"decoded velocities for images {size}; use at most "
                f"{min(n // m for n, m in zip(size, modes))}."
            )
        return grid

    def forward(
        self,
        source: torch.Tensor,
        target: torch.Tensor,
        deform: bool | str = True,
        path: str = "latent",
        shooting_method: str = "rk4",
        band: bool = False,
        flow_downsample: int = 1,
    ) -> dict[str, torch.Tensor]:
        """Encode, propagate, decode and (optionally) integrate and warp.

        Args:
            source: ``(B, in_channels, *S)`` template images.
            target: ``(B, in_channels, *S)`` target images.
            deform: also integrate the flow and warp the source (False: skip, for latent-only use; ``"final"``:
                only ``phi_1^-1`` and the last warped frame, ``(B, 1, ...)`` each, :meth:`flow` ``(final_only=True)``,
                what the stage-1 image term needs).
            path: ``"latent"`` (default): the learned path ``D(G^t(z0))``; ``"numerical"``: the EPDiff
                geodesic shot from the decoded ``v0 = D(z0)`` with ``shooting_method`` and the same T,
                differentiable, so encoder and decoder can be trained as amortised LDDMM before the
                propagator is (the "autoencoder" stage); ``"both"``: the latent path plus the numerical
                one from the same ``v0`` (the training target of the propagator and, in the paper's
                loss, the deformation of the image term). A ``forward`` option rather than separate
                methods so that a ``DistributedDataParallel`` wrapper sees every training pass.
            shooting_method: ``"euler"`` | ``"rk4"`` | ``"lagrangian"`` | ``"flash"`` for the numerical path.
                ``"flash"`` shoots on the decoder's band (:meth:`band_modes`; band RK4 with the central-difference
                symbols of the full-resolution integrators), where decoded velocities live, so its cost does not
                grow with the image.
            band: keep every velocity on the band (:meth:`decode` ``(band=True)``): ``"velocities"`` and
                ``"numerical_velocities"`` are then complex ``(B, T+1, D, *modes)``, full resolution is reached
                only inside the flow, and the numerical path needs ``shooting_method="flash"``. The stage-1
                losses accept band paths (Parseval); this is the cheap training pass of large 3D grids.
            flow_downsample: integrate the flow on a grid this many times coarser, see :meth:`flow`.

        Returns:
            dict with keys

            - ``"latents"``: ``(B, T+1, C, *s)``, the latent geodesic, ``[:, 0]`` is ``z0``
              (``(B, 1, C, *s)``, just ``z0``, for ``path="numerical"``);
            - ``"velocities"``: ``(B, T+1, D, *S)``, decoded ``v_t`` (``[:, 0]`` is ``v0 = D(z0)``)
              -- the EPDiff solution for ``path="numerical"``;
            - ``"phi"``, ``"phi_inv"``: ``(B, T+1, D, *S)`` displacements of ``phi_t`` and ``phi_t^-1``,
              ``[:, 0]`` zero (only if ``deform``; for ``path="both"`` they are not computed);
            - ``"warped"``: ``(B, T+1, in_channels, *S)``, ``source o phi_t^-1``; ``[:, -1]`` should match
              the target (only if ``deform``; not for ``path="both"``);
            - ``path="both"`` only: ``"numerical_velocities"`` ``(B, T+1, D, *S)`` and, if ``deform``,
              ``"numerical_phi"``, ``"numerical_phi_inv"``, ``"numerical_warped"`` of that path.

        Raises:
            ValueError: see :meth:`encode`; unknown ``path``; ``band`` with a numerical path not shot by ``"flash"``;
                a ``flow_downsample`` that does not divide ``S`` or leaves a flow grid smaller than the band.
        """
        if path not in ("latent", "numerical", "both"):
            raise ValueError(f"path must be 'latent', 'numerical' or 'both', got {path!r}.")
        if deform not in (True, False, "final"):
            raise ValueError(f"deform must be True, False or 'final', got {deform!r}.")
        if band and path != "latent" and shooting_method not in BAND_METHODS:
            raise ValueError(
                f"band=True keeps velocities on the band, so the numerical path needs shooting_method in "
                f"{BAND_METHODS}, got {shooting_method!r}."
            )
        size = tuple(source.shape[2:])
        if deform:
            self._flow_grid(size, flow_downsample)  # a bad value fails before the encoder runs
        z0 = self.encode(source, target)
        if path == "numerical":
            velocities = self._shoot(self.decode(z0, band=band, spatial_shape=size), size, shooting_method, band)
            out = {"latents": z0.unsqueeze(1), "velocities": velocities}
        else:
            z = self.propagate(z0)
            out = {"latents": z, "velocities": self.decode(z, band=band, spatial_shape=size)}
        if path == "both":
            numerical = self._shoot(out["velocities"][:, 0], size, shooting_method, band)
            out["numerical_velocities"] = numerical
            if deform:
                flow = self.flow(source, numerical, final_only=deform == "final", flow_downsample=flow_downsample)
                out.update({f"numerical_{k}": v for k, v in flow.items()})
        elif deform:
            out.update(self.flow(source, out["velocities"], final_only=deform == "final",
                                 flow_downsample=flow_downsample))
        return out
