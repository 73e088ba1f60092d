"""An image-space video diffusion model (VDM): the baseline that paints pixels instead of deforming a template.

:class:`VideoDiffusionBaseline` is IGG's stage-2 network (:class:`~monai_igg.networks.diffusion.
LatentGeodesicDiffusion`) with the image sequence itself as its data: the "latent" of a pair is the sequence of
frames ``(T+1, C, *S)`` at full resolution, and the template condition is the template image (normalised with the
frames' statistics), concatenated as input channels, instead of IGG's down-sampled template gradient. With
``patch_size`` p > 1 each frame is rearranged losslessly into ``p^D`` times more channels on a grid p times coarser
(MONAI's ``pixelunshuffle``, the patchify of patch-based video diffusion), so the UNet's first level runs on
``S / p`` while the model still predicts every pixel; ``patch_size=1`` is a pixel-level UNet. Everything else is
IGG's, by inheritance rather than by copy:

- the UNet is MONAI's ``DiffusionModelUNet``: for 2D sequences a 3D UNet over ``(frames, H/p, W/p)`` with
  ``P + P`` input channels (``P = C p^2``: noisy frames + the template broadcast over frames); for 3D sequences
  the frames fold into the channels of a 3D UNet over ``(D/p, H/p, W/p)`` (``(T+1) P + P`` in, ``(T+1) P`` out),
  as IGG's stage 2 does in 3D (MONAI has no 4D UNet);
- the same text and covariate tokens through cross-attention (:class:`~monai_igg.networks.text.TextEmbedding`,
  :class:`~monai_igg.networks.covariates.CovariateEmbedding`), learned null embeddings and conditioning dropout;
- dual classifier-free guidance (:func:`~monai_igg.networks.guidance.guided_noise`) and the same scheduler family
  (:func:`~monai_igg.networks.schedulers.build_scheduler`, DDPM training, strided DDIM sampling);
- training with the stage-2 trainer (:func:`~monai_igg.engines.stage2.build_stage2_trainer`) on a
  :class:`~monai_igg.engines.latents.LatentDataset` of frame sequences (:mod:`monai_igg.baselines.vdm_data`).

:class:`VDMSampler` is IGG's sampler (:class:`~monai_igg.engines.sampler.IGGSampler`: instruction parsing,
guidance, DDIM, clipping of the predicted clean sample) whose denoised "latents" are the frames themselves.
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from typing import Any

import torch
from monai.networks.utils import pixelshuffle, pixelunshuffle
from torch import nn

from monai_igg.engines.sampler import IGGSampler
from monai_igg.engines.stage2 import load_diffusion
from monai_igg.networks.covariates import CovariateSpec
from monai_igg.networks.diffusion import LatentGeodesicDiffusion, _spec_dict
from monai_igg.networks.text import TextEmbedding, TextEncoder

__all__ = ["VideoDiffusionBaseline", "ImageSpaceCodec", "VDMSampler", "load_vdm"]


class VideoDiffusionBaseline(LatentGeodesicDiffusion):
    """Image-space video diffusion over frame sequences ``(B, T+1, C, *S)``, conditioned like IGG.

    Args:
        spatial_dims: 2 (sequences of images; a 3D UNet over ``(frames, H, W)``) or 3 (sequences of volumes; frames
            folded into channels).
        num_frames: T+1, frames per sequence (frame 0 is the template's time).
        image_shape: ``S``, the frame size the model is trained for.
        image_channels: C of the frames and the template.
        patch_size: p, the side of the pixel patches folded into channels (every axis of ``image_shape`` must be
            divisible by it); 1 = pixel level.
        text_embed_dim, cross_attention_dim, max_text_tokens, covariates, covariate_frequencies, channels,
            attention_levels, num_res_blocks, num_head_channels, norm_num_groups, transformer_num_layers,
            resblock_updown, template_drop_prob, text_drop_prob, num_train_timesteps, schedule, prediction_type,
            context_to_timestep, covariate_drop_prob: as in :class:`LatentGeodesicDiffusion`.
        residual: model the change of each frame from the template, ``frame_k - template`` (the template is
            still given as the condition, normalised with its own statistics), instead of the frames. Still a
            generator of pixels, with no deformation behind them; it starts from the template where the plain
            model must first learn to copy it, so it is the stronger baseline at a small training budget.

    Raises:
        ValueError: ``image_shape`` not divisible by ``patch_size``, or the errors of
            :class:`LatentGeodesicDiffusion` (inconsistent sizes or probabilities).
    """

    def __init__(
        self,
        spatial_dims: int,
        num_frames: int,
        image_shape: Sequence[int],
        image_channels: int = 1,
        patch_size: int = 1,
        text_embed_dim: int = 384,
        cross_attention_dim: int = 64,
        max_text_tokens: int | None = None,
        covariates: Sequence[CovariateSpec | dict] | None = None,
        covariate_frequencies: int = 6,
        channels: Sequence[int] = (16, 32, 32),
        attention_levels: Sequence[bool] = (False, False, True),
        num_res_blocks: int | Sequence[int] = 1,
        num_head_channels: int | Sequence[int] = 16,
        norm_num_groups: int = 16,
        transformer_num_layers: int = 1,
        resblock_updown: bool = False,
        template_drop_prob: float = 0.1,
        text_drop_prob: float = 0.1,
        num_train_timesteps: int = 500,
        schedule: str = "cosine",
        prediction_type: str = "v_prediction",
        context_to_timestep: bool = False,
        covariate_drop_prob: float = 0.0,
        residual: bool = False,
    ) -> None:
        image_shape = tuple(int(s) for s in image_shape)
        if isinstance(patch_size, bool) or not isinstance(patch_size, int) or patch_size < 1:
            raise ValueError(f"patch_size must be an integer >= 1, got {patch_size!r}.")
        if any(s % patch_size for s in image_shape):
            raise ValueError(f"every axis of image_shape {image_shape} must be divisible by patch_size={patch_size}.")
        self.patch_size = int(patch_size)
        super().__init__(
            spatial_dims=spatial_dims, latent_channels=int(image_channels) * patch_size ** len(image_shape),
            num_frames=num_frames, latent_shape=[s // patch_size for s in image_shape], image_shape=image_shape,
            image_channels=image_channels,
            text_embed_dim=text_embed_dim, cross_attention_dim=cross_attention_dim, max_text_tokens=max_text_tokens,
            covariates=covariates, covariate_frequencies=covariate_frequencies, channels=channels,
            attention_levels=attention_levels, num_res_blocks=num_res_blocks, num_head_channels=num_head_channels,
            norm_num_groups=norm_num_groups, transformer_num_layers=transformer_num_layers,
            resblock_updown=resblock_updown, fold_frames=None, template_drop_prob=template_drop_prob,
            text_drop_prob=text_drop_prob, num_train_timesteps=num_train_timesteps, schedule=schedule,
            prediction_type=prediction_type, context_to_timestep=context_to_timestep,
            covariate_drop_prob=covariate_drop_prob,
        )
        base = self.config
        self.config = {
            "spatial_dims": base["spatial_dims"], "num_frames": base["num_frames"], "image_shape": base["image_shape"],
            "image_channels": base["image_channels"], "patch_size": self.patch_size,
            "text_embed_dim": base["text_embed_dim"],
            "cross_attention_dim": base["cross_attention_dim"], "max_text_tokens": base["max_text_tokens"],
            "covariates": None if covariates is None else [_spec_dict(c) for c in covariates],
            **{k: base[k] for k in (
                "covariate_frequencies", "channels", "attention_levels", "num_res_blocks", "num_head_channels",
                "norm_num_groups", "transformer_num_layers", "resblock_updown", "template_drop_prob",
                "text_drop_prob", "num_train_timesteps", "schedule", "prediction_type", "context_to_timestep",
                "covariate_drop_prob")},
        }
        self.residual = bool(residual)
        if self.residual:
            # only then: the config and state dict of a plain model stay as they were
            self.config["residual"] = True
            self.register_buffer("template_shift", torch.zeros(()))

    def condition_channels(self) -> int:
        """The (patchified) template image itself is the condition: as many channels as a frame."""
        return self.latent_channels

    def patchify(self, images: torch.Tensor) -> torch.Tensor:
        """``(B, C, *S)`` -> ``(B, C p^D, *S / p)`` (lossless; identity for ``patch_size=1``)."""
        return images if self.patch_size == 1 else pixelunshuffle(images, self.spatial_dims, self.patch_size)

    @torch.no_grad()
    def fit_normalization(self, latents: torch.Tensor, templates: torch.Tensor | None = None,
                          eps: float = 1e-6, covariates: torch.Tensor | None = None) -> None:
        """Fit the per-channel shift / scale of the frames (the template shares them).

        Args:
            latents: training frame sequences ``(N, T+1, C p^D, *S / p)`` (patchified, as
                :class:`ImageSpaceCodec` gives them).
            templates: ``(N, C, *S)``: only checked for a plain model, whose template is normalised with the
                frames' statistics, since it is frame 0 of its own sequence; required for a ``residual`` one, whose
                template condition takes the templates' mean and std.
            eps: floor of the scales.
            covariates: optional ``(N, K)`` training covariates (their ranges are stored).

        Raises:
            ValueError: shapes that do not match the model.
        """
        if templates is not None:
            self._check_template(templates)
        elif self.residual:
            raise ValueError("a residual VideoDiffusionBaseline normalises its template condition with the "
                             "templates' statistics: pass `templates`.")
        super().fit_normalization(latents, None, eps=eps, covariates=covariates)
        if self.residual:
            t = templates.to(self.template_shift)
            self.template_shift.copy_(t.mean())
            self.template_scale.copy_(t.std().clamp_min(eps))

    def template_condition(self, template: torch.Tensor) -> torch.Tensor:
        """``(B, C, *S)`` template -> ``(B, C p^D, *S / p)``, patchified and normalised like the frames (with its
        own statistics for a ``residual`` model)."""
        self._check_template(template)
        t = self.patchify(template.to(self.null_template))
        if self.residual:
            return (t - self.template_shift) / self.template_scale
        shape = (1, self.latent_channels) + (1,) * self.spatial_dims
        return (t - self.latent_shift.view(shape)) / self.latent_scale.view(shape)

    @torch.no_grad()
    def sample(
        self,
        template: torch.Tensor,
        texts: str | Sequence[str] | TextEmbedding | None = None,
        covariates: Any = None,
        num_samples: int = 1,
        num_inference_steps: int | None = 50,
        image_scale: float = 1.0,
        text_scale: float = 1.0,
        text_encoder: TextEncoder | None = None,
        generator: torch.Generator | None = None,
        batch_size: int | None = None,
    ) -> torch.Tensor:
        """Sample frame sequences with dual classifier-free guidance (strided DDIM), see :class:`VDMSampler`.

        Args:
            template: ``(C, *S)`` or ``(M, C, *S)``.
            texts: one instruction per template (a str applies to all; ``None`` = the null text) or a
                :class:`TextEmbedding` of M texts; free texts need ``text_encoder``.
            covariates: per template (any form of ``CovariateEmbedding.to_tensor``); missing ones are parsed
                from the texts.
            num_samples: K sequences per template.
            num_inference_steps: DDIM steps.
            image_scale, text_scale: guidance scales ``s_I, s_T >= 0``.
            text_encoder: encoder of free-text instructions.
            generator: RNG on the model's device.
            batch_size: sequences denoised together.

        Returns:
            ``(M, K, T+1, C, *S)`` frames; frame 0 is the template.

        Raises:
            ValueError: see :meth:`VDMSampler.sample`.
        """
        sampler = VDMSampler(self, text_encoder=text_encoder, progress=False)
        return sampler.sample(template, texts, covariates, num_samples=num_samples,
                              num_inference_steps=num_inference_steps, image_scale=image_scale,
                              text_scale=text_scale, generator=generator, batch_size=batch_size)


class ImageSpaceCodec(nn.Module):
    """The lossless "autoencoder" of image space: a VDM's latent geodesic is its (patchified) frame sequence.

    It lets the stage-2 pieces that expect a stage-1 model run on frames: :func:`~monai_igg.engines.latents.
    compute_latents` (``encode(source, frames)`` returns the frames, so the cached dataset holds them) and
    :class:`~monai_igg.engines.sampler.IGGSampler` (``latent_shape`` / ``num_steps`` checks, ``decode``).
    ``encode`` folds ``p``-pixel patches into channels (MONAI's ``pixelunshuffle``), ``decode`` unfolds them.

    Args:
        image_channels: C.
        num_steps: T (frames T+1).
        patch_size: p (1: the frames as they are).
        description: anything that identifies how the frames were made (metric, integrator, data); it is part of
            :attr:`config`, so a cache written by :func:`compute_latents` is only reused for the same frames.
        residual: ``encode`` gives ``frame_k - source`` (the data of a ``residual`` VDM); ``decode`` returns
            that change, to which the sampler adds the template.

    Raises:
        ValueError: ``num_steps``, ``image_channels`` or ``patch_size`` < 1.
    """

    def __init__(self, image_channels: int, num_steps: int, patch_size: int = 1, description: Any = None,
                 residual: bool = False) -> None:
        super().__init__()
        if int(num_steps) < 1 or int(image_channels) < 1 or int(patch_size) < 1:
            raise ValueError(f"num_steps, image_channels and patch_size must be >= 1, got {num_steps}, "
                             f"{image_channels}, {patch_size}.")
        self.image_channels = int(image_channels)
        self.num_steps = int(num_steps)
        self.patch_size = int(patch_size)
        self.residual = bool(residual)
        self.config = {"kind": "image_space", "image_channels": self.image_channels, "num_steps": self.num_steps,
                       "patch_size": self.patch_size, "description": description}
        if self.residual:
            self.config["residual"] = True

    def latent_shape(self, image_shape: Sequence[int]) -> tuple[int, ...]:
        """``(C p^D, *S / p)`` of frames of size ``image_shape``."""
        p = self.patch_size
        return (self.image_channels * p ** len(image_shape), *(int(s) // p for s in image_shape))

    def _fold(self, frames: torch.Tensor, fn: Any) -> torch.Tensor:
        if self.patch_size == 1:
            return frames
        b, f = frames.shape[:2]
        out = fn(frames.reshape(b * f, *frames.shape[2:]), frames.ndim - 3, self.patch_size)
        return out.reshape(b, f, *out.shape[1:])

    def encode(self, source: torch.Tensor, frames: torch.Tensor) -> torch.Tensor:
        """``frames`` ``(B, T+1, C, *S)`` of the pair whose template is ``source`` ``(B, C, *S)`` -> patchified
        ``(B, T+1, C p^D, *S / p)`` (of ``frames - source`` for a ``residual`` codec)."""
        want = (self.num_steps + 1, self.image_channels, *source.shape[2:])
        if frames.ndim != source.ndim + 1 or tuple(frames.shape[1:]) != want:
            raise ValueError(f"frames must be (B, {', '.join(map(str, want))}), got shape {tuple(frames.shape)}.")
        if any(s % self.patch_size for s in source.shape[2:]):
            raise ValueError(f"image size {tuple(source.shape[2:])} is not divisible by patch_size={self.patch_size}.")
        return self._fold(frames - source[:, None].to(frames) if self.residual else frames, pixelunshuffle)

    def propagate(self, z: torch.Tensor) -> torch.Tensor:
        return z

    def decode(self, z: torch.Tensor) -> torch.Tensor:
        """Patchified ``(B, T+1, C p^D, *s)`` -> frames ``(B, T+1, C, *s p)``."""
        return self._fold(z, pixelshuffle)


class VDMSampler(IGGSampler):
    """Sample frame sequences from a :class:`VideoDiffusionBaseline` with IGG's sampling machinery.

    The same instruction handling (covariates parsed from free text, canonical wording), dual guidance, strided
    DDIM and clipping of the predicted clean sample (``clip_latents``) as :class:`IGGSampler`; the denoised
    sequence is the output (no decoder, no flow). Frame 0 is replaced by the template itself
    (``keep_template_frame``): the template is given, as it is for IGG, whose frame 0 is the template by
    construction, so per-frame metrics compare what each model generates.

    Args:
        diffusion: the trained :class:`VideoDiffusionBaseline` (or its EMA).
        text_encoder, scheduler, device, progress, eta, clip_latents, clip_margin, parse_instructions,
            canonical_instructions: as in :class:`IGGSampler`.
        keep_template_frame: write the template into frame 0 of every sample.

    Raises:
        ValueError: ``diffusion`` is not a :class:`VideoDiffusionBaseline`, or the errors of :class:`IGGSampler`.
    """

    def __init__(self, diffusion: nn.Module, text_encoder: TextEncoder | None = None, scheduler: Any = None,
                 device: torch.device | str | None = None, progress: bool = False, eta: float = 0.0,
                 clip_latents: float | str | None = "auto", clip_margin: float = 1.25,
                 parse_instructions: bool = True, canonical_instructions: bool = True,
                 keep_template_frame: bool = True) -> None:
        core = getattr(diffusion, "module", diffusion)
        if not isinstance(core, VideoDiffusionBaseline):
            raise ValueError(f"diffusion must be a VideoDiffusionBaseline, got {type(core).__name__}.")
        codec = ImageSpaceCodec(core.image_channels, core.num_frames - 1, patch_size=core.patch_size,
                                residual=core.residual)
        super().__init__(codec, diffusion, text_encoder=text_encoder, scheduler=scheduler, device=device,
                         progress=progress, eta=eta, clip_latents=clip_latents, clip_margin=clip_margin,
                         parse_instructions=parse_instructions, canonical_instructions=canonical_instructions)
        self.keep_template_frame = bool(keep_template_frame)

    @torch.no_grad()
    def sample(  # type: ignore[override]
        self,
        template: torch.Tensor,
        texts: str | Sequence[str] | TextEmbedding | None = None,
        covariates: Any = None,
        num_samples: int = 1,
        image_scale: float = 1.0,
        text_scale: float = 1.0,
        num_inference_steps: int | None = 50,
        generator: torch.Generator | None = None,
        batch_size: int | None = None,
    ) -> torch.Tensor:
        """Draw ``num_samples`` sequences per template / text pair.

        Args:
            template: ``(C, *S)`` or ``(M, C, *S)`` (a ``MetaTensor`` is fine).
            texts, covariates, image_scale, text_scale, num_inference_steps, generator: as in
                :meth:`IGGSampler.sample`.
            num_samples: K samples per pair.
            batch_size: sequences denoised together (default ``min(M K, 32)``).

        Returns:
            ``(M, K, T+1, C, *S)`` frames.

        Raises:
            ValueError: a template size the model was not trained for, one text per template not given, negative
                guidance scales, ``num_samples < 1`` or ``batch_size < 1``.
        """
        templates, cond, context, _ = self._prepare(template, texts, covariates, image_scale, text_scale,
                                                    num_samples)
        m = templates.shape[0]
        total = m * num_samples
        bs = min(total, 32) if batch_size is None else int(batch_size)
        if bs < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}.")
        pair = torch.arange(m, device=self.device).repeat_interleave(num_samples)
        parts = []
        chunks = math.ceil(total / bs)
        for k, start in enumerate(range(0, total, bs)):
            idx = pair[start : start + bs]
            z = self._denoise(cond[idx], context[idx], image_scale, text_scale, num_inference_steps, generator,
                              f"VDM sampling {k + 1}/{chunks}", self.progress)
            frames = self.autoencoder.decode(z)
            if self.autoencoder.residual:
                frames = frames + templates[idx][:, None].to(frames)
            if self.keep_template_frame:
                frames[:, 0] = templates[idx].to(frames)
            parts.append(frames)
        out = torch.cat(parts)
        return out.reshape(m, num_samples, *out.shape[1:])


def load_vdm(checkpoint: str | os.PathLike, map_location: torch.device | str = "cpu",
             use_ema: bool = True) -> VideoDiffusionBaseline:
    """Rebuild a :class:`VideoDiffusionBaseline` from a stage-2-style checkpoint or an exported model.

    See :func:`monai_igg.engines.stage2.load_diffusion` (the same files, the same errors).
    """
    model = load_diffusion(checkpoint, map_location=map_location, use_ema=use_ema,
                           network_class=VideoDiffusionBaseline)
    return model  # type: ignore[return-value]
