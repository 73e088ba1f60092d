"""Latent geodesic diffusion network (IGG stage 2) around MONAI's ``DiffusionModelUNet``.

The data of stage 2 is a latent geodesic ``z = (z_0 ... z_T)`` of shape ``(B, T+1, C, *s)`` produced by
the frozen NeurEPDiff autoencoder. :class:`LatentGeodesicDiffusion` predicts the noise ``eps`` added to a
(normalised) latent geodesic, conditioned on

- the **template**: its spatial gradient ``grad s`` (``monai_igg.geodesic.spatial_gradient``, periodic
  central differences), area-downsampled to the latent size and concatenated as input channels;
- the **text** and the numeric **covariates**: tokens for the UNet's cross-attention (text tokens or
  the pooled text vector, projected to ``cross_attention_dim``, followed by one token per covariate).

Both conditions have learned null embeddings (a tensor the size of the template condition; a set of
text tokens plus one missing-value token per covariate). During training (``model.train()``) each
condition is replaced by its null embedding independently with probability ``template_drop_prob`` /
``text_drop_prob`` — the classifier-free-guidance training of the paper; the text condition covers
the covariate tokens too. An empty text is the null text.

Layout of the UNet input:

- ``spatial_dims=2`` (images ``(H, W)``, latents ``(h, w)``): a 3D UNet runs over ``(frames, h, w)``
  with ``C + G`` channels (``G = image_channels * 2`` template-gradient channels, broadcast over
  frames). Each UNet level halves every axis, so frames and the latent axes are zero-padded to a
  multiple of ``2 ** (len(channels) - 1)`` and the prediction is cropped back; the loss only sees real
  frames. ``fold_frames=True`` instead folds frames into channels and runs a 2D UNet.
- ``spatial_dims=3`` (volumes): frames fold into channels (``(T+1) * C + G`` in, ``(T+1) * C`` out) and
  a 3D UNet runs over ``(d, h, w)`` (MONAI has no 4D UNet).

Latents are normalised per channel by a shift and scale fitted on the training latents
(:meth:`LatentGeodesicDiffusion.fit_normalization`); they are buffers, saved in the state dict, with
``latent_bound`` = max |normalised training latent|, the range the sampler clips predicted ``z_0`` to.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch
import torch.nn.functional as F
from monai.networks.nets import DiffusionModelUNet
from torch import nn

from monai_igg.geodesic import spatial_gradient
from monai_igg.networks.covariates import CovariateEmbedding, CovariateSpec
from monai_igg.networks.text import TextEmbedding

__all__ = ["LatentGeodesicDiffusion", "template_gradient"]


def _spec_dict(spec: CovariateSpec | dict) -> dict[str, Any]:
    s = CovariateSpec.from_any(spec)
    return {"name": s.name, "kind": s.kind, "center": float(s.center), "scale": float(s.scale),
            "categories": list(s.categories), "aliases": list(s.aliases)}


def template_gradient(template: torch.Tensor, latent_shape: Sequence[int]) -> torch.Tensor:
    """Down-sampled template gradient, the image condition of IGG.

    Args:
        template: ``(B, C, *S)`` images.
        latent_shape: target spatial size ``s`` (len = len(S)).

    Returns:
        ``(B, C * D, *s)``: channel ``c * D + d`` is ``d/dx_d`` of channel ``c``, area-averaged onto ``s``.
    """
    b, c = template.shape[:2]
    d = template.ndim - 2
    g = spatial_gradient(template)  # (B, C, D, *S)
    g = g.reshape(b, c * d, *template.shape[2:])
    if tuple(g.shape[2:]) != tuple(latent_shape):
        # "area" = adaptive average pooling: the mean gradient over each latent cell
        g = F.interpolate(g, size=tuple(int(x) for x in latent_shape), mode="area")
    return g


class LatentGeodesicDiffusion(nn.Module):
    """Noise predictor over latent geodesics with template (concat) and text/covariate (cross-attention)
    conditions, learned null embeddings and stored latent normalisation.

    Args:
        spatial_dims: 2 or 3, the dimension of the images (and latents).
        latent_channels: C of the latent geodesic ``(B, T+1, C, *s)``.
        num_frames: T+1.
        latent_shape: ``s``, the latent spatial size the model is trained for.
        image_shape: ``S``, the template size the model is trained for (templates of another size are
            refused: the null template embedding and the learned velocity statistics are tied to it).
        image_channels: channels of the template image.
        text_embed_dim: E of the text encoder's embeddings.
        cross_attention_dim: token dimension seen by the UNet's cross-attention.
        max_text_tokens: ``None`` uses the pooled text vector as a single token; an int uses the text
            tokens, truncated / padded to that many (padded positions get a learned pad token, because
            MONAI's cross-attention has no key mask).
        covariates: ``None`` (no covariate tokens) or the covariate specs (see :class:`CovariateSpec`).
        covariate_frequencies: Fourier frequencies per continuous covariate.
        channels, attention_levels, num_res_blocks, num_head_channels, norm_num_groups,
            transformer_num_layers, resblock_updown: passed to ``DiffusionModelUNet``.
        fold_frames: fold frames into channels (forced for ``spatial_dims=3``; default False for 2D).
        template_drop_prob: probability of replacing the template condition by its null in training.
        text_drop_prob: probability of replacing the text (+ covariate) condition by its null.
        num_train_timesteps, schedule: the noise schedule the model is trained with (kept so that the
            sampler can build a matching scheduler).
        covariate_drop_prob: probability (training) of replacing the covariate tokens alone by their
            missing-value tokens while the text is kept, so that the text pathway learns what the covariates
            say (independent of ``text_drop_prob``, which drops text and covariates together).
        context_to_timestep: also add an MLP of the whole flattened context (text and covariate tokens, or
            their null tokens) to the UNet's timestep embedding, so that the instruction modulates every
            ResNet block (as Imagen adds its pooled text embedding), not only the cross-attention levels.
        latent_time_covariate: the name of a continuous covariate that measures the time a geodesic spans (e.g.
            ``"interval_years"``), or None. With it the network models the change per unit of that time,
            ``(z - origin) / tau``: ``origin`` (buffer ``latent_origin``) is the latent of no change, which the
            encoder does not map to zero, and ``tau`` the pair's value of the covariate (:meth:`time_factor`).
            :meth:`normalize` applies it and :meth:`denormalize` undoes it, so the sampler returns
            ``origin + tau * sample``: an exact change of variables given the covariate. Why: a geodesic reached
            in time ``tau`` is that of ``tau * v0`` reached in time 1, so the change grows about in proportion
            to the interval, and without the division the network has to learn that growth from one covariate
            token. In the 3D bundle it raised the rank correlation of the sampled change with the true one over
            intervals and diagnoses from 0.965 to 0.993.
        latent_time_floor: the smallest ``tau`` (so a pair of interval 0 is no division by zero).
        prediction_type: what the network predicts, as MONAI's schedulers name it: ``"v_prediction"``
            (default, ``v = sqrt(a) eps - sqrt(1 - a) z_0``), ``"epsilon"`` (the paper's choice) or
            ``"sample"`` (``z_0``). Why v by default: with the cosine schedule at T = 500 ``alpha_bar`` at
            the last step is ~1e-8, so an epsilon model's estimate of ``z_0`` divides its error by
            ``sqrt(alpha_bar) ~ 1e-4`` in the first sampling steps; samples then depend on the clipping
            range and come out over-dispersed (benchmarks/igg_figures.py: per-sample SSIM 0.962 vs 0.993,
            no dose-response vs Spearman 0.9+). v-prediction is well conditioned at every step.

    Raises:
        ValueError: inconsistent sizes or probabilities outside [0, 1].
    """

    def __init__(
        self,
        spatial_dims: int,
        latent_channels: int,
        num_frames: int,
        latent_shape: Sequence[int],
        image_shape: Sequence[int],
        image_channels: int = 1,
        text_embed_dim: int = 384,
        cross_attention_dim: int = 64,
        max_text_tokens: int | None = None,
        covariates: Sequence[CovariateSpec | dict] | None = None,
        covariate_frequencies: int = 6,
        channels: Sequence[int] = (32, 64, 64),
        attention_levels: Sequence[bool] = (False, True, True),
        num_res_blocks: int | Sequence[int] = 1,
        num_head_channels: int | Sequence[int] = 16,
        norm_num_groups: int = 16,
        transformer_num_layers: int = 1,
        resblock_updown: bool = False,
        fold_frames: bool | None = None,
        template_drop_prob: float = 0.1,
        text_drop_prob: float = 0.1,
        num_train_timesteps: int = 500,
        schedule: str = "cosine",
        prediction_type: str = "v_prediction",
        context_to_timestep: bool = False,
        covariate_drop_prob: float = 0.0,
        latent_time_covariate: str | None = None,
        latent_time_floor: float = 0.25,
    ) -> None:
        super().__init__()
        if spatial_dims not in (2, 3):
            raise ValueError(f"spatial_dims must be 2 or 3, got {spatial_dims}.")
        latent_shape = tuple(int(x) for x in latent_shape)
        image_shape = tuple(int(x) for x in image_shape)
        if len(latent_shape) != spatial_dims or len(image_shape) != spatial_dims:
            raise ValueError(
                f"latent_shape {latent_shape} and image_shape {image_shape} must have "
                f"spatial_dims={spatial_dims} entries."
            )
        if any(i < l for i, l in zip(image_shape, latent_shape)):
            raise ValueError(f"image_shape {image_shape} must not be smaller than latent_shape {latent_shape}.")
        if latent_channels < 1 or num_frames < 2 or image_channels < 1:
            raise ValueError(
                f"latent_channels >= 1, num_frames >= 2 and image_channels >= 1 required, got "
                f"{latent_channels}, {num_frames}, {image_channels}."
            )
        for name, p in (("template_drop_prob", template_drop_prob), ("text_drop_prob", text_drop_prob),
                        ("covariate_drop_prob", covariate_drop_prob)):
            if not 0.0 <= p <= 1.0:
                raise ValueError(f"{name} must be in [0, 1], got {p}.")
        if max_text_tokens is not None and max_text_tokens < 1:
            raise ValueError(f"max_text_tokens must be None or >= 1, got {max_text_tokens}.")
        if prediction_type not in ("epsilon", "v_prediction", "sample"):
            raise ValueError(
                f"prediction_type must be 'epsilon', 'v_prediction' or 'sample', got {prediction_type!r}."
            )
        time_index = None
        if latent_time_covariate is not None:
            specs = [CovariateSpec.from_any(c) for c in (covariates or [])]
            names, kinds = [c.name for c in specs], [c.kind for c in specs]
            if latent_time_covariate not in names:
                raise ValueError(f"latent_time_covariate {latent_time_covariate!r} is not one of the model's "
                                 f"covariates {names}.")
            time_index = names.index(latent_time_covariate)
            if kinds[time_index] != "continuous":
                raise ValueError(f"latent_time_covariate {latent_time_covariate!r} must be a continuous covariate, "
                                 f"got kind {kinds[time_index]!r}.")
        if not (isinstance(latent_time_floor, (int, float)) and latent_time_floor > 0
                and latent_time_floor < float("inf")):
            raise ValueError(f"latent_time_floor must be a positive finite number, got {latent_time_floor!r}.")
        if fold_frames is None:
            fold_frames = spatial_dims == 3
        if spatial_dims == 3 and not fold_frames:
            raise ValueError("spatial_dims=3 needs fold_frames=True (MONAI has no 4D UNet).")

        # constructor arguments in plain Python types, saved beside the weights (weights_only loading)
        self.config: dict[str, Any] = {
            "spatial_dims": spatial_dims, "latent_channels": int(latent_channels), "num_frames": int(num_frames),
            "latent_shape": list(latent_shape), "image_shape": list(image_shape),
            "image_channels": int(image_channels), "text_embed_dim": int(text_embed_dim),
            "cross_attention_dim": int(cross_attention_dim), "max_text_tokens": max_text_tokens,
            "covariates": None if covariates is None else [_spec_dict(c) for c in covariates],
            "covariate_frequencies": int(covariate_frequencies), "channels": [int(c) for c in channels],
            "attention_levels": [bool(a) for a in attention_levels],
            "num_res_blocks": num_res_blocks if isinstance(num_res_blocks, int) else list(num_res_blocks),
            "num_head_channels": num_head_channels if isinstance(num_head_channels, int) else list(num_head_channels),
            "norm_num_groups": int(norm_num_groups), "transformer_num_layers": int(transformer_num_layers),
            "resblock_updown": bool(resblock_updown), "fold_frames": bool(fold_frames),
            "template_drop_prob": float(template_drop_prob), "text_drop_prob": float(text_drop_prob),
            "num_train_timesteps": int(num_train_timesteps), "schedule": str(schedule),
            "prediction_type": str(prediction_type), "context_to_timestep": bool(context_to_timestep),
            "covariate_drop_prob": float(covariate_drop_prob),
            "latent_time_covariate": latent_time_covariate, "latent_time_floor": float(latent_time_floor),
        }
        self.latent_time_covariate = latent_time_covariate
        self.latent_time_floor = float(latent_time_floor)
        self._time_index = time_index
        self.spatial_dims = spatial_dims
        self.latent_channels = int(latent_channels)
        self.num_frames = int(num_frames)
        self.latent_shape = latent_shape
        self.image_shape = image_shape
        self.image_channels = int(image_channels)
        self.text_embed_dim = int(text_embed_dim)
        self.cross_attention_dim = int(cross_attention_dim)
        self.max_text_tokens = max_text_tokens
        self.fold_frames = bool(fold_frames)
        self.template_drop_prob = float(template_drop_prob)
        self.text_drop_prob = float(text_drop_prob)
        self.covariate_drop_prob = float(covariate_drop_prob)
        self.num_train_timesteps = int(num_train_timesteps)
        self.schedule = str(schedule)
        self.prediction_type = str(prediction_type)
        self.template_channels = self.condition_channels()
        self.pad_multiple = 2 ** (len(channels) - 1)

        c, g, f = self.latent_channels, self.template_channels, self.num_frames
        if self.fold_frames:
            unet_dims, in_ch, out_ch = spatial_dims, f * c + g, f * c
        else:
            unet_dims, in_ch, out_ch = 3, c + g, c
        num_text_tokens = 1 if max_text_tokens is None else int(max_text_tokens)
        num_ctx_tokens = num_text_tokens + (len(covariates) if covariates else 0)
        self.context_to_timestep = bool(context_to_timestep)
        self.unet = DiffusionModelUNet(
            # the "class" branch of MONAI's UNet adds a vector to the timestep embedding; it is re-purposed
            # below to carry the whole conditioning context
            num_class_embeds=1 if self.context_to_timestep else None,
            spatial_dims=unet_dims,
            in_channels=in_ch,
            out_channels=out_ch,
            num_res_blocks=num_res_blocks,
            channels=tuple(channels),
            attention_levels=tuple(attention_levels),
            norm_num_groups=norm_num_groups,
            num_head_channels=num_head_channels,
            with_conditioning=True,
            cross_attention_dim=self.cross_attention_dim,
            transformer_num_layers=transformer_num_layers,
            resblock_updown=resblock_updown,
        )

        if self.context_to_timestep:
            # Imagen-style global conditioning: the flattened context (text + covariate tokens, null tokens
            # when dropped) is mapped onto the timestep embedding, which every ResNet block of the UNet
            # receives. Cross-attention alone reaches only the attention levels (the lowest ones in small
            # configs), and there the instruction barely changed the samples. Zero-initialised output:
            # training starts from the plain UNet.
            time_dim = int(channels[0]) * 4
            head = nn.Linear(time_dim, time_dim)
            nn.init.zeros_(head.weight)
            nn.init.zeros_(head.bias)
            self.unet.class_embedding = nn.Sequential(
                nn.Linear(num_ctx_tokens * self.cross_attention_dim, time_dim), nn.SiLU(), head
            )
        # text: projection to the cross-attention width, learned pad and null tokens
        self.num_text_tokens = num_text_tokens
        self.text_proj = nn.Linear(self.text_embed_dim, self.cross_attention_dim)
        self.text_pad = nn.Parameter(torch.randn(self.cross_attention_dim) * 0.02)
        self.null_text = nn.Parameter(torch.randn(self.num_text_tokens, self.cross_attention_dim) * 0.02)
        self.covariate_embedding = (
            CovariateEmbedding(covariates, self.cross_attention_dim, num_frequencies=covariate_frequencies)
            if covariates is not None and len(covariates) > 0
            else None
        )
        # template: a learned "no template" condition of the template-gradient's shape
        self.null_template = nn.Parameter(torch.zeros(g, *latent_shape))

        # normalisation buffers (identity until fitted), saved with the weights
        self.register_buffer("latent_shift", torch.zeros(c))
        self.register_buffer("latent_scale", torch.ones(c))
        self.register_buffer("template_scale", torch.ones(()))
        self.register_buffer("normalization_fitted", torch.zeros((), dtype=torch.bool))
        # max |normalised training latent|: the sampler clips predicted z_0 to (a margin of) this range
        self.register_buffer("latent_bound", torch.zeros(()))
        if self.latent_time_covariate is not None:
            # the latent of "no change" (interval 0), subtracted before the division by the interval
            self.register_buffer("latent_origin", torch.zeros(f, c, *latent_shape))
        # (min, max) of each continuous covariate over the training pairs, so that a request outside the
        # range the model has seen can be flagged at sampling time; (inf, -inf) = unknown / categorical
        n_cov = len(covariates) if covariates else 0
        rng = torch.empty(n_cov, 2)
        rng[:, 0], rng[:, 1] = float("inf"), float("-inf")
        self.register_buffer("covariate_range", rng)

    # ------------------------------------------------------------------ configuration
    def condition_channels(self) -> int:
        """Channels ``G`` of the template condition: the template gradient's ``image_channels * spatial_dims``
        (a subclass with another template condition overrides this and :meth:`template_condition`)."""
        return self.image_channels * self.spatial_dims

    @classmethod
    def from_config(cls, config: dict[str, Any]) -> LatentGeodesicDiffusion:
        """Rebuild a model from :attr:`config` (stored beside the weights in a checkpoint)."""
        return cls(**dict(config))

    @property
    def num_context_tokens(self) -> int:
        k = self.covariate_embedding.num_tokens if self.covariate_embedding is not None else 0
        return self.num_text_tokens + k

    @property
    def latent_geodesic_shape(self) -> tuple[int, ...]:
        """``(T+1, C, *s)`` of one latent geodesic."""
        return (self.num_frames, self.latent_channels, *self.latent_shape)

    # ------------------------------------------------------------------ normalisation
    @torch.no_grad()
    def fit_normalization(self, latents: torch.Tensor, templates: torch.Tensor | None = None,
                          eps: float = 1e-6, covariates: torch.Tensor | None = None,
                          origin: torch.Tensor | None = None) -> None:
        """Fit the per-channel latent shift/scale (and the template-gradient scale).

        Args:
            latents: training latent geodesics ``(N, T+1, C, *s)`` (un-normalised; with ``latent_time_covariate``
                the statistics are those of :meth:`per_unit_time`, after the origin is fitted).
            templates: optional training templates ``(N, image_channels, *S)``; their gradient's std
                becomes the template-condition scale.
            eps: floor of the scales.
            covariates: optional training covariates ``(N, K)`` (as from ``CovariateEmbedding.to_tensor``);
                the range of each continuous one is stored in :attr:`covariate_range`.
            origin: with ``latent_time_covariate``, the latent geodesic of no change ``(T+1, C, *s)`` (e.g. the
                autoencoder's encoding of a template paired with itself); None: the intercept at interval 0 of a
                least-squares line through the training latents against their interval, voxel by voxel.

        Raises:
            ValueError: shapes that do not match the model.
        """
        self._check_latents(latents, "latents")
        if self.latent_time_covariate is not None:
            self.latent_origin.copy_(self._fit_origin(latents, covariates, origin))
        latents = self.per_unit_time(latents, covariates)
        dims = [0, 1] + list(range(3, latents.ndim))
        self.latent_shift.copy_(latents.mean(dim=dims).to(self.latent_shift))
        self.latent_scale.copy_(latents.std(dim=dims).clamp_min(eps).to(self.latent_scale))
        self.latent_bound.copy_(self._standardise(latents.to(self.latent_shift)).abs().max())
        if templates is not None:
            self._check_template(templates)
            g = template_gradient(templates.to(self.null_template), self.latent_shape)
            self.template_scale.copy_(g.std().clamp_min(eps))
        if covariates is not None and self.covariate_embedding is not None:
            self.fit_covariate_range(covariates)
        self.normalization_fitted.fill_(True)

    @torch.no_grad()
    def fit_covariate_range(self, covariates: torch.Tensor) -> None:
        """Store the (min, max) of each continuous covariate over ``covariates`` ``(N, K)`` (NaN = missing)."""
        specs = self.covariate_embedding.specs if self.covariate_embedding is not None else []
        if covariates.ndim != 2 or covariates.shape[1] != len(specs):
            raise ValueError(f"covariates must be (N, {len(specs)}), got shape {tuple(covariates.shape)}.")
        for j, spec in enumerate(specs):
            col = covariates[:, j].to(torch.float64)
            col = col[~torch.isnan(col)]
            if spec.kind == "continuous" and col.numel() > 0:
                self.covariate_range[j, 0] = float(col.min())
                self.covariate_range[j, 1] = float(col.max())

    def training_ranges(self) -> dict[str, tuple[float, float]]:
        """``{name: (min, max)}`` of the continuous covariates seen in training (empty when not stored)."""
        specs = self.covariate_embedding.specs if self.covariate_embedding is not None else []
        out = {}
        for j, spec in enumerate(specs):
            lo, hi = (float(x) for x in self.covariate_range[j])
            if spec.kind == "continuous" and lo <= hi:
                out[spec.name] = (lo, hi)
        return out

    def _stat_shape(self, x: torch.Tensor) -> tuple[int, ...]:
        return (1, 1, self.latent_channels) + (1,) * (x.ndim - 3)

    def time_factor(self, covariates: torch.Tensor | None) -> torch.Tensor | None:
        """The divisor of each latent, ``max(covariates[:, latent_time_covariate], latent_time_floor)`` ``(B,)``;
        None for a model without ``latent_time_covariate``.

        Raises:
            ValueError: the model divides by a covariate and ``covariates`` is None, not ``(B, K)``, or misses
                that covariate (NaN) in some row.
        """
        if self.latent_time_covariate is None:
            return None
        k = len(self.covariate_embedding.specs) if self.covariate_embedding is not None else 0
        if not isinstance(covariates, torch.Tensor) or covariates.ndim != 2 or covariates.shape[1] != k:
            got = tuple(covariates.shape) if isinstance(covariates, torch.Tensor) else type(covariates).__name__
            raise ValueError(f"this model divides its latents by the covariate {self.latent_time_covariate!r}: it "
                             f"needs the covariates as a (B, {k}) tensor, got {got}.")
        tau = covariates[:, self._time_index].to(torch.float32)
        if bool(torch.isnan(tau).any()):
            rows = torch.nonzero(torch.isnan(tau)).flatten().tolist()
            raise ValueError(f"this model generates the change per unit of {self.latent_time_covariate!r}, which "
                             f"rows {rows[:10]} do not give: say the interval (e.g. '4 years later').")
        return tau.clamp_min(self.latent_time_floor)

    def _fit_origin(self, latents: torch.Tensor, covariates: torch.Tensor | None,
                    origin: torch.Tensor | None) -> torch.Tensor:
        shape = tuple(self.latent_origin.shape)
        if origin is not None:
            if tuple(origin.shape) != shape:
                raise ValueError(f"origin must be one latent geodesic {shape}, got shape {tuple(origin.shape)}.")
            return origin.to(self.latent_origin)
        tau = self.time_factor(covariates).to(torch.float64)
        if tau.numel() < 2 or float(tau.std()) == 0.0:
            raise ValueError("fitting the latent origin needs training pairs of at least two intervals (or pass "
                             "origin=, e.g. the encoding of a template paired with itself).")
        flat = latents.reshape(latents.shape[0], -1).to(torch.float64)
        t0 = tau - tau.mean()
        slope = (t0[:, None] * (flat - flat.mean(0))).sum(0) / (t0 * t0).sum()
        return (flat.mean(0) - slope * tau.mean()).reshape(shape).to(self.latent_origin)

    def per_unit_time(self, z: torch.Tensor, covariates: torch.Tensor | None) -> torch.Tensor:
        """``(z - latent_origin) / time_factor(covariates)`` (``z`` unchanged without ``latent_time_covariate``)."""
        tau = self.time_factor(covariates)
        if tau is None:
            return z
        return (z - self.latent_origin.to(z)) / tau.to(z).view(-1, *([1] * (z.ndim - 1)))

    def _standardise(self, z: torch.Tensor) -> torch.Tensor:
        return (z - self.latent_shift.view(self._stat_shape(z))) / self.latent_scale.view(self._stat_shape(z))

    def normalize(self, z: torch.Tensor, covariates: torch.Tensor | None = None) -> torch.Tensor:
        """``((z - origin) / tau - shift) / scale`` per channel, ``tau`` = :meth:`time_factor` (without
        ``latent_time_covariate``: ``(z - shift) / scale``); ``z`` is ``(B, T+1, C, *s)``, ``covariates`` ``(B, K)``."""
        return self._standardise(self.per_unit_time(z, covariates))

    def denormalize(self, z: torch.Tensor, covariates: torch.Tensor | None = None) -> torch.Tensor:
        """Inverse of :meth:`normalize`."""
        z = z * self.latent_scale.view(self._stat_shape(z)) + self.latent_shift.view(self._stat_shape(z))
        tau = self.time_factor(covariates)
        return z if tau is None else self.latent_origin.to(z) + z * tau.to(z).view(-1, *([1] * (z.ndim - 1)))

    # ------------------------------------------------------------------ checks
    def _check_latents(self, x: torch.Tensor, name: str = "x") -> None:
        if x.ndim != 3 + self.spatial_dims or tuple(x.shape[1:]) != self.latent_geodesic_shape:
            raise ValueError(
                f"{name} must be (B, T+1, C, *s) = (B, {', '.join(map(str, self.latent_geodesic_shape))}), "
                f"got shape {tuple(x.shape)}."
            )

    def _check_template(self, template: torch.Tensor) -> None:
        expected = (self.image_channels, *self.image_shape)
        if template.ndim != 2 + self.spatial_dims or tuple(template.shape[1:]) != expected:
            raise ValueError(
                f"template must be (B, {', '.join(map(str, expected))}) — the size this model was trained for — "
                f"got shape {tuple(template.shape)}."
            )

    # ------------------------------------------------------------------ conditions
    def draw_dropout(self, batch_size: int, device: Any = None,
                     generator: torch.Generator | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """Independent Bernoulli masks ``(B,)``: (drop template, drop text) with the configured rates."""
        u = torch.rand(2, batch_size, generator=generator, device=device)
        return u[0] < self.template_drop_prob, u[1] < self.text_drop_prob

    def template_condition(self, template: torch.Tensor) -> torch.Tensor:
        """``(B, image_channels, *S)`` -> scaled down-sampled gradient ``(B, G, *s)``."""
        self._check_template(template)
        g = template_gradient(template.to(self.null_template), self.latent_shape)
        return g / self.template_scale

    def null_template_condition(self, batch_size: int) -> torch.Tensor:
        return self.null_template[None].expand(batch_size, *self.null_template.shape)

    def text_context(self, text: TextEmbedding | None, covariates: Any, batch_size: int) -> torch.Tensor:
        """Text (+ covariate) tokens ``(B, L_ctx, cross_attention_dim)``; null rows use the null tokens."""
        dtype = self.null_text.dtype
        if text is None:
            text_tokens = self.null_text[None].expand(batch_size, -1, -1)
        else:
            if text.batch_size != batch_size:
                raise ValueError(f"text has batch size {text.batch_size}, expected {batch_size}.")
            if text.embedding_dim != self.text_embed_dim:
                raise ValueError(
                    f"text embeddings have dimension {text.embedding_dim}, the model expects {self.text_embed_dim}."
                )
            text = text.to(self.null_text.device, dtype)
            if self.max_text_tokens is None:
                tok = self.text_proj(text.pooled)[:, None]
                valid = (~text.is_null)[:, None]
            else:
                fitted = text.fit_length(self.max_text_tokens)
                tok = self.text_proj(fitted.tokens)
                valid = fitted.mask
            tok = torch.where(valid[..., None], tok, self.text_pad.expand_as(tok))
            null = self.null_text[None].expand_as(tok)
            text_tokens = torch.where(text.is_null[:, None, None], null, tok)
        if self.covariate_embedding is None:
            if covariates is not None:
                raise ValueError("covariates given but the model was built with covariates=None.")
            return text_tokens
        cov = self.covariate_embedding(covariates, batch_size)
        return torch.cat([text_tokens, cov.to(dtype)], dim=1)

    def null_context(self, batch_size: int) -> torch.Tensor:
        """The null text condition (null text tokens + missing-value covariate tokens)."""
        ctx = self.null_text[None].expand(batch_size, -1, -1)
        if self.covariate_embedding is not None:
            ctx = torch.cat([ctx, self.covariate_embedding.null_tokens(batch_size).to(ctx)], dim=1)
        return ctx

    def encode_conditions(
        self,
        template: torch.Tensor | None = None,
        text: TextEmbedding | None = None,
        covariates: Any = None,
        drop_template: torch.Tensor | None = None,
        drop_text: torch.Tensor | None = None,
        batch_size: int | None = None,
        generator: torch.Generator | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Both conditions, with null embeddings where missing or dropped.

        In training mode, masks not given are drawn with :meth:`draw_dropout` (classifier-free
        guidance training); in eval mode nothing is dropped unless asked.

        Args:
            template: ``(B, image_channels, *S)`` or ``None`` (null template for all rows).
            text: :class:`TextEmbedding` of B texts or ``None`` (null text for all rows).
            covariates: see :meth:`CovariateEmbedding.to_tensor`; ``None`` means all missing.
            drop_template, drop_text: ``(B,)`` bool masks forcing the null embedding.
            batch_size: B when neither template nor text is given.
            generator: RNG for the training-mode dropout draw.

        Returns:
            ``(cond (B, G, *s), context (B, L_ctx, cross_attention_dim))``.
        """
        if batch_size is None:
            if template is not None:
                batch_size = template.shape[0]
            elif text is not None:
                batch_size = text.batch_size
            else:
                raise ValueError("batch_size is required when neither template nor text is given.")
        device = self.null_template.device
        if self.training and (drop_template is None or drop_text is None):
            dt, dx = self.draw_dropout(batch_size, device=device, generator=generator)
            drop_template = dt if drop_template is None else drop_template
            drop_text = dx if drop_text is None else drop_text
        null_cond = self.null_template_condition(batch_size)
        if template is None:
            cond = null_cond
        else:
            if template.shape[0] != batch_size:
                raise ValueError(f"template has batch size {template.shape[0]}, expected {batch_size}.")
            cond = self.template_condition(template)
            if drop_template is not None:
                m = drop_template.to(device).bool().view(-1, *([1] * (cond.ndim - 1)))
                cond = torch.where(m, null_cond, cond)
        context = self.text_context(text, covariates, batch_size)
        if self.training and self.covariate_drop_prob > 0 and self.covariate_embedding is not None:
            # covariate tokens dropped on their own (the text kept): the text pathway must then carry the
            # interval / diagnosis itself, as when a user types an instruction and gives no covariates
            drop_cov = torch.rand(batch_size, generator=generator, device=device) < self.covariate_drop_prob
            k = self.covariate_embedding.num_tokens
            null_cov = self.covariate_embedding.null_tokens(batch_size).to(context)
            cov_part = torch.where(drop_cov.view(-1, 1, 1), null_cov, context[:, -k:])
            context = torch.cat([context[:, :-k], cov_part], dim=1)
        if drop_text is not None:
            m = drop_text.to(device).bool().view(-1, 1, 1)
            context = torch.where(m, self.null_context(batch_size), context)
        return cond, context

    # ------------------------------------------------------------------ the UNet call
    def _pad(self, x: torch.Tensor, n_axes: int) -> tuple[torch.Tensor, tuple[int, ...]]:
        """Zero-pad the last ``n_axes`` axes up to a multiple of ``pad_multiple``."""
        sizes = x.shape[-n_axes:]
        extra = [(-s) % self.pad_multiple for s in sizes]
        if not any(extra):
            return x, tuple(sizes)
        pads: list[int] = []
        for e in reversed(extra):
            pads += [0, e]
        return F.pad(x, pads), tuple(sizes)

    def denoise(self, x: torch.Tensor, timesteps: torch.Tensor, cond: torch.Tensor,
                context: torch.Tensor) -> torch.Tensor:
        """One UNet evaluation on prepared conditions.

        Args:
            x: noisy normalised latents ``(B, T+1, C, *s)``.
            timesteps: ``(B,)`` diffusion steps (an int or 0-d tensor is broadcast).
            cond: ``(B, G, *s)`` template condition.
            context: ``(B, L_ctx, cross_attention_dim)``.

        Returns:
            predicted noise ``(B, T+1, C, *s)``.
        """
        self._check_latents(x)
        b, f, c = x.shape[:3]
        s = x.shape[3:]
        if tuple(cond.shape) != (b, self.template_channels, *s):
            raise ValueError(f"cond must be {(b, self.template_channels, *s)}, got shape {tuple(cond.shape)}.")
        if context.shape[0] != b or context.shape[-1] != self.cross_attention_dim:
            raise ValueError(
                f"context must be (B={b}, L, {self.cross_attention_dim}), got shape {tuple(context.shape)}."
            )
        timesteps = torch.as_tensor(timesteps, device=x.device)
        if timesteps.ndim == 0:
            timesteps = timesteps.expand(b)
        cond = cond.to(x.dtype)
        context = context.to(x.dtype)
        if self.context_to_timestep and context.shape[1] != self.num_context_tokens:
            raise ValueError(
                f"context must have {self.num_context_tokens} tokens (text + covariates), got shape "
                f"{tuple(context.shape)}."
            )
        global_ctx = context.flatten(1) if self.context_to_timestep else None
        if self.fold_frames:
            h = torch.cat([x.reshape(b, f * c, *s), cond], dim=1)
            h, sizes = self._pad(h, self.spatial_dims)
            out = self.unet(h, timesteps=timesteps, context=context, class_labels=global_ctx)
            out = out[(slice(None), slice(None)) + tuple(slice(0, n) for n in sizes)]
            return out.reshape(b, f, c, *s)
        # 2D latents: a 3D UNet over (frames, h, w); the template gradient is the same on every frame
        h = torch.cat([x.transpose(1, 2), cond[:, :, None].expand(-1, -1, f, *s)], dim=1)
        h, sizes = self._pad(h, 3)
        out = self.unet(h, timesteps=timesteps, context=context, class_labels=global_ctx)
        out = out[(slice(None), slice(None)) + tuple(slice(0, n) for n in sizes)]
        return out.transpose(1, 2).contiguous()

    def forward(
        self,
        x: torch.Tensor,
        timesteps: torch.Tensor,
        template: torch.Tensor | None = None,
        text: TextEmbedding | None = None,
        covariates: Any = None,
        drop_template: torch.Tensor | None = None,
        drop_text: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Predict the noise of ``x`` at ``timesteps`` given raw conditions.

        Args:
            x: noisy normalised latents ``(B, T+1, C, *s)``.
            timesteps: ``(B,)``.
            template, text, covariates, drop_template, drop_text: see :meth:`encode_conditions`.

        Returns:
            ``(B, T+1, C, *s)``.
        """
        cond, context = self.encode_conditions(
            template, text, covariates, drop_template, drop_text, batch_size=x.shape[0]
        )
        return self.denoise(x, timesteps, cond, context)
