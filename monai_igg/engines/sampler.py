"""The IGG sampler (paper Alg. 2): noise -> denoised latent geodesic -> velocities -> flow -> deformed template.

Every generated frame is ``template o phi_t^-1`` for a flow ``phi_t`` integrated from decoded velocities,
so topology is preserved wherever the Jacobian determinant stays positive; the DetJac maps and the
fraction of folded voxels are returned with every sample. :meth:`IGGSampler.confidence` streams many
samples through Welford's algorithm to give pixel-wise mean, std and the band ``mean -/+ 2 std``
without keeping the samples.
"""

from __future__ import annotations

import inspect
import math
import warnings
from collections.abc import Sequence
from typing import Any

import torch
from monai.utils import convert_to_tensor
from torch.optim.swa_utils import AveragedModel
from tqdm.auto import tqdm

from monai_igg.geodesic import integrate, jacobian_determinant, warp
from monai_igg.metrics import BandCalibration
from monai_igg.networks.guidance import check_guidance_scales, guided_noise
from monai_igg.networks.schedulers import build_scheduler, set_inference_timesteps
from monai_igg.networks.text import TextEmbedding, TextEncoder
from monai_igg.transforms.checks import source_name

from .sample_results import ConfidenceBand, IGGSample, RunningMoments

__all__ = ["IGGSampler", "IGGSample", "ConfidenceBand", "RunningMoments", "MAX_TEMPLATE_ABS"]

#: the largest template magnitude accepted: templates are intensity-normalised scans (the preprocessing maps
#: them to [0, 1]) and even raw 16-bit intensities stay below 7e4, so a larger value is a unit or scaling slip,
#: which would otherwise surface only as non-finite velocities deep in the sampler.
MAX_TEMPLATE_ABS = 1e6


class IGGSampler:
    """Sample image sequences by deforming a template along sampled latent geodesics.

    Args:
        autoencoder: the trained NeurEPDiff autoencoder (``decode``, ``latent_shape``, ``num_steps``).
        diffusion: the trained :class:`~monai_igg.networks.diffusion.LatentGeodesicDiffusion`, or its
            :class:`~monai_igg.engines.common.EMAModel` (a ``torch.optim.swa_utils.AveragedModel``; the averaged
            weights are used).
        text_encoder: a :class:`~monai_igg.networks.text.TextEncoder`; ``None`` allows only the null text.
        scheduler: a MONAI scheduler; default a ``DDIMScheduler`` matching the diffusion's training
            schedule (``num_train_timesteps``, ``schedule``, ``prediction_type``). A given scheduler's
            ``prediction_type`` is set to the model's (with a warning when it differed).
        device: where sampling runs (default: the diffusion network's device).
        progress: show a tqdm progress bar.
        eta: DDIM stochasticity (0 = deterministic DDIM given the initial noise).
        clip_latents: range of the predicted clean latent ``z_0`` at every denoising step, in normalised
            units: ``"auto"`` (default) = ``clip_margin`` x the diffusion's fitted ``latent_bound``; a
            float = that bound; ``None`` = no clipping (the scheduler's own setting is kept). Why: with
            T = 500 the cosine schedule ends at ``alpha_bar ~ 1e-8``, so the first steps divide the noise
            prediction's error by ``sqrt(alpha_bar) ~ 1e-4`` and unclipped samples explode. The value is
            written into the scheduler's ``clip_sample`` / ``clip_sample_values``.
        clip_margin: margin of ``"auto"`` clipping.
        parse_instructions: fill the covariates that a call does not give from its instruction texts with
            :func:`monai_igg.transforms.parse_instruction` (explicit covariates win); with ``False`` only the
            text pathway carries what a typed instruction says.
        canonical_instructions: where the covariates of a call (given or parsed) are complete, encode the
            instruction in the wording the model was trained on (``BuildInstruction``) instead of the typed
            one, so that paraphrases of one request give the same sample.
        calibration: a :class:`~monai_igg.metrics.BandCalibration` fit on the validation split (the bundles'
            ``models/band_calibration.json``, written by their ``evaluate``): :meth:`confidence`'s band is then
            ``calibration.bounds(mean, std, 2, K)``, the band that covered the nominal 95.4 % there.
            ``None``: the raw ``mean -/+ 2 std``.

    Raises:
        ValueError: autoencoder and diffusion that do not fit together (latent size, channels, frames),
            or a scheduler with another number of training timesteps.
    """

    def __init__(self, autoencoder: torch.nn.Module, diffusion: torch.nn.Module,
                 text_encoder: TextEncoder | None = None, scheduler: Any = None,
                 device: torch.device | str | None = None, progress: bool = True, eta: float = 0.0,
                 clip_latents: float | str | None = "auto", clip_margin: float = 1.25,
                 parse_instructions: bool = True, canonical_instructions: bool = True,
                 calibration: BandCalibration | None = None) -> None:
        if calibration is not None and not isinstance(calibration, BandCalibration):
            raise TypeError(f"calibration must be a BandCalibration or None, got {type(calibration).__name__}.")
        self.calibration = calibration
        if isinstance(diffusion, AveragedModel):
            diffusion = diffusion.module
        self.diffusion = diffusion
        self.autoencoder = autoencoder
        self.text_encoder = text_encoder
        if device is None:
            device = next(diffusion.parameters()).device
        self.device = torch.device(device)
        self.progress = progress
        self.eta = float(eta)
        self.parse_instructions = bool(parse_instructions)
        self.canonical_instructions = bool(canonical_instructions)
        if scheduler is None:
            scheduler = build_scheduler("ddim", diffusion.num_train_timesteps, diffusion.schedule,
                                        prediction_type=diffusion.prediction_type)
        if int(scheduler.num_train_timesteps) != int(diffusion.num_train_timesteps):
            raise ValueError(
                f"scheduler has num_train_timesteps={scheduler.num_train_timesteps}, the diffusion model was "
                f"trained with {diffusion.num_train_timesteps}."
            )
        given = getattr(scheduler, "prediction_type", None)
        if given is not None and str(given) != diffusion.prediction_type:
            # what the network outputs is a property of the trained model, not a sampling choice: stepping a
            # v-prediction model as epsilon (or vice versa) would only produce garbage
            warnings.warn(
                f"scheduler prediction_type={str(given)!r} replaced by the diffusion model's "
                f"{diffusion.prediction_type!r}.", stacklevel=2,
            )
            scheduler.prediction_type = diffusion.prediction_type
        self.scheduler = scheduler
        self.clip_bound = self._clip_bound(clip_latents, clip_margin)
        if self.clip_bound is not None:
            scheduler.clip_sample = True
            scheduler.clip_sample_values = [-self.clip_bound, self.clip_bound]
        expected = (diffusion.latent_channels, *diffusion.latent_shape)
        got = tuple(autoencoder.latent_shape(diffusion.image_shape))
        if got != expected:
            raise ValueError(
                f"autoencoder gives latents {got} for images {diffusion.image_shape}, the diffusion model "
                f"expects {expected}."
            )
        if int(autoencoder.num_steps) + 1 != diffusion.num_frames:
            raise ValueError(
                f"autoencoder has num_steps={autoencoder.num_steps} (T+1={autoencoder.num_steps + 1} frames), "
                f"the diffusion model expects {diffusion.num_frames} frames."
            )
        if text_encoder is not None and text_encoder.embedding_dim != diffusion.text_embed_dim:
            raise ValueError(
                f"text_encoder has embedding_dim={text_encoder.embedding_dim}, the diffusion model expects "
                f"{diffusion.text_embed_dim}."
            )

    def _clip_bound(self, clip_latents: float | str | None, clip_margin: float) -> float | None:
        if clip_latents is None:
            return None
        if isinstance(clip_latents, str):
            if clip_latents != "auto":
                raise ValueError(f"clip_latents must be 'auto', a positive float or None, got {clip_latents!r}.")
            bound = float(getattr(self.diffusion, "latent_bound", torch.zeros(())))
            if bound <= 0:
                warnings.warn("the diffusion model's normalisation is not fitted: predicted latents are not clipped.",
                              stacklevel=3)
                return None
            return clip_margin * bound
        if not float(clip_latents) > 0:
            raise ValueError(f"clip_latents must be 'auto', a positive float or None, got {clip_latents!r}.")
        return float(clip_latents)

    # ------------------------------------------------------------------ inputs
    def _templates(self, template: torch.Tensor) -> torch.Tensor:
        if not isinstance(template, torch.Tensor):
            raise ValueError(f"template must be a tensor, got {type(template).__name__}.")
        t = convert_to_tensor(template, track_meta=False)  # a MetaTensor's metadata is not needed here
        m = self.diffusion
        if t.ndim == m.spatial_dims + 1:
            t = t[None]
        if t.ndim != m.spatial_dims + 2 or tuple(t.shape[1:]) != (m.image_channels, *m.image_shape):
            raise ValueError(
                f"template must be (C, *S) or (M, C, *S) with C={m.image_channels}, S={m.image_shape} — the size "
                f"the model was trained for — got shape {tuple(template.shape)}."
            )
        # before the float32 cast, which would turn a too large float64 value into inf
        bad = int((~torch.isfinite(t)).sum()) if t.is_floating_point() else 0
        if bad:
            raise ValueError(
                f"template {source_name(template)!r} has {bad} non-finite voxel(s) (NaN or Inf) out of {t.numel()}; "
                f"give a finite image (monai_igg.transforms.EnsureFinite(replace_with=...) repairs one)."
            )
        peak = float(t.abs().amax()) if t.numel() else 0.0
        if peak > MAX_TEMPLATE_ABS:
            raise ValueError(
                f"template {source_name(template)!r} reaches |value| = {peak:.3g}, beyond MAX_TEMPLATE_ABS = "
                f"{MAX_TEMPLATE_ABS:g}: a template is an intensity-normalised scan (the preprocessing maps it to "
                f"[0, 1]); rescale it (e.g. monai.transforms.ScaleIntensity)."
            )
        return t.to(self.device, torch.float32)

    @staticmethod
    def _text_list(texts: Any, num_templates: int) -> list[str] | TextEmbedding:
        """One instruction per template (a single str or None is repeated); a TextEmbedding passes through."""
        if isinstance(texts, TextEmbedding):
            return texts
        if texts is None or isinstance(texts, str):
            return [texts or ""] * num_templates
        texts = list(texts)
        if any(not isinstance(t, str) for t in texts):
            raise ValueError("texts must be a str, a sequence of str, a TextEmbedding or None.")
        if len(texts) != num_templates:
            raise ValueError(
                f"got {num_templates} template(s) but {len(texts)} text(s); pass one text per template "
                f"(or a single str for all)."
            )
        return texts

    def _texts(self, texts: Any, num_templates: int) -> TextEmbedding:
        m = self.diffusion
        if isinstance(texts, TextEmbedding):
            emb = texts
        else:
            if texts is None:
                texts = [""] * num_templates
            elif isinstance(texts, str):
                texts = [texts] * num_templates  # one instruction for every template
            texts = list(texts)
            if any(not isinstance(t, str) for t in texts):
                raise ValueError("texts must be a str, a sequence of str, a TextEmbedding or None.")
            if self.text_encoder is None:
                if any(t.strip() for t in texts):
                    raise ValueError("texts given but the sampler has no text_encoder; pass text_encoder=.")
                emb = TextEmbedding.null(len(texts), m.text_embed_dim)
            else:
                emb = self.text_encoder.encode(texts)
        if emb.batch_size != num_templates:
            raise ValueError(
                f"got {num_templates} template(s) but {emb.batch_size} text(s); pass one text per template "
                f"(or a single str for all)."
            )
        return emb.to(self.device)

    def _covariates(self, covariates: Any, num_templates: int, texts: Any = None) -> torch.Tensor | None:
        emb = self.diffusion.covariate_embedding
        if emb is None:
            if covariates is not None:
                raise ValueError("covariates given but the diffusion model has no covariate tokens.")
            return None
        cov = emb.to_tensor(covariates, num_templates, device=self.device)
        missing = torch.isnan(cov).any(1)
        if self.parse_instructions and texts is not None and not isinstance(texts, TextEmbedding) and missing.any():
            parsed = self._parsed_covariates(texts, num_templates, emb, missing)
            cov = torch.where(torch.isnan(cov), parsed, cov)  # explicit covariates win
        self._warn_out_of_range(cov)
        return cov

    def _canonical_texts(self, texts: Any, cov: torch.Tensor) -> Any:
        """Rewrite each free-text instruction whose covariates are complete in the training wording.

        The model only ever saw instructions in the project's own wording (``BuildInstruction``); a
        paraphrase is a different point for the text encoder, so two phrasings of one request would give
        different samples. Where the covariates (given or parsed) fill the wording's every field, the text
        is rebuilt from them; other texts are kept.
        """
        if texts is None or isinstance(texts, TextEmbedding):
            return texts
        from monai_igg.transforms.text import BuildInstruction

        specs = self.diffusion.covariate_embedding.specs
        names = [s.name for s in specs]
        task = "plant" if "interval_hours" in names and "interval_years" not in names else "brain"
        build = BuildInstruction(task)
        if all(not t for t in texts):
            return texts
        out = []
        for text, values in zip(texts, cov.tolist()):
            meta = {}
            for spec, v in zip(specs, values):
                if v != v:  # NaN: not given
                    continue
                meta[spec.name] = spec.categories[int(v)] if spec.kind == "categorical" else float(v)
            try:
                out.append(build(meta) if text else text)
            except (KeyError, ValueError):
                out.append(text)  # incomplete: the user's own words
        return out

    def _parsed_covariates(self, texts: Any, num_templates: int, emb: Any, rows_needed: torch.Tensor) -> torch.Tensor:
        """``(M, K)`` covariates read from the instruction texts of ``rows_needed`` (NaN where nothing is read)."""
        from monai_igg.transforms.instruction_parser import parse_instruction

        names = {s.name for s in emb.specs}
        task = "plant" if "interval_hours" in names and "interval_years" not in names else "brain"
        diagnosis = next((s for s in emb.specs if s.name == "diagnosis"), None)
        labels = tuple(diagnosis.categories) if diagnosis is not None else ("CN", "MCI", "AD")
        rows = []
        for t, needed in zip(texts, rows_needed.tolist()):
            found = parse_instruction(str(t), task=task, diagnosis_labels=labels) if t and needed else {}
            rows.append({k: v for k, v in found.items() if k in names})
        return emb.to_tensor(rows, num_templates, device=self.device)

    def _warn_out_of_range(self, cov: torch.Tensor) -> None:
        """Warn, naming the training range, when a continuous covariate lies outside it by more than 5 % of its
        width (extrapolation)."""
        ranges = self.diffusion.training_ranges() if hasattr(self.diffusion, "training_ranges") else {}
        specs = self.diffusion.covariate_embedding.specs
        for j, spec in enumerate(specs):
            if spec.name not in ranges:
                continue
            lo, hi = ranges[spec.name]
            col = cov[:, j]
            col = col[~torch.isnan(col)]
            # 5 % of the range as slack: the training values are a sample of the range that was intended
            tol = 0.05 * (hi - lo) + 1e-6
            outside = col[(col < lo - tol) | (col > hi + tol)]
            if outside.numel():
                values = sorted({round(float(v), 3) for v in outside.tolist()})
                warnings.warn(
                    f"covariate {spec.name!r} = {values} lies outside the range the model was trained on "
                    f"[{lo:g}, {hi:g}]: the sample extrapolates and may not follow the instruction.",
                    UserWarning,
                    stacklevel=4,
                )

    # ------------------------------------------------------------------ core
    @torch.no_grad()
    def _denoise(self, cond: torch.Tensor, context: torch.Tensor, image_scale: float, text_scale: float,
                 num_inference_steps: int | None, generator: torch.Generator | None, desc: str,
                 progress: bool, covariates: torch.Tensor | None = None) -> torch.Tensor:
        m = self.diffusion
        n = cond.shape[0]
        z = torch.randn((n, *m.latent_geodesic_shape), generator=generator, device=self.device)
        timesteps = set_inference_timesteps(self.scheduler, num_inference_steps, device=self.device)
        null_cond, null_ctx = m.null_template_condition(n), m.null_context(n)
        takes_eta = "eta" in inspect.signature(self.scheduler.step).parameters
        for t in tqdm(timesteps, desc=desc, disable=not progress, leave=False):
            eps = guided_noise(m, z, t, cond, context, image_scale, text_scale, null_cond, null_ctx)
            if takes_eta:
                z, _ = self.scheduler.step(eps, int(t), z, eta=self.eta, generator=generator)
            else:
                z, _ = self.scheduler.step(eps, int(t), z, generator=generator)
        return m.denormalize(z, covariates)

    @torch.no_grad()
    def _realise(self, templates: torch.Tensor, latents: torch.Tensor) -> dict[str, torch.Tensor]:
        """Decode latents, integrate the flow, deform the templates and measure the Jacobians."""
        v = self.autoencoder.decode(latents)
        phi, phi_inv = integrate(v)
        n, f = phi.shape[:2]
        flat = lambda x: x.reshape(n * f, *x.shape[2:])  # noqa: E731
        src = templates.to(v.dtype)[:, None].expand(n, f, *templates.shape[1:])
        images = warp(flat(src), flat(phi_inv)).reshape(n, f, *templates.shape[1:])
        # phi_0 = id: frame 0 is the template exactly, not an interpolated copy of it
        images[:, 0] = templates.to(images.dtype)
        detjac = jacobian_determinant(flat(phi)).reshape(n, f, 1, *phi.shape[3:])
        folding = (detjac <= 0).flatten(1).to(torch.float32).mean(1)
        return {"images": images, "velocities": v, "phi": phi, "phi_inv": phi_inv, "detjac": detjac,
                "folding_fraction": folding, "latents": latents}

    def _prepare(self, template: torch.Tensor, texts: Any, covariates: Any, image_scale: float,
                 text_scale: float, num_samples: int,
                 ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor | None]:
        """Templates, their conditions, the text context and the covariates ``(M, K)`` (None without
        covariate tokens) of a call, checked before any sampling."""
        check_guidance_scales(image_scale, text_scale)
        if isinstance(num_samples, bool) or not isinstance(num_samples, int) or num_samples < 1:
            raise ValueError(f"num_samples must be an integer >= 1, got {num_samples!r}.")
        templates = self._templates(template)
        m = templates.shape[0]
        texts = self._text_list(texts, m)  # one per template, checked before anything reads them
        cov = self._covariates(covariates, m, texts)
        if self.canonical_instructions and cov is not None:
            texts = self._canonical_texts(texts, cov)
        emb = self._texts(texts, m)
        self.diffusion.eval()
        self.autoencoder.eval()
        cond = self.diffusion.template_condition(templates)
        context = self.diffusion.text_context(emb, cov, m)
        if getattr(self.diffusion, "latent_time_covariate", None) is not None:
            self.diffusion.time_factor(cov)  # a request without the interval fails here, before any sampling
        return templates, cond, context, cov

    @torch.no_grad()
    def sample(
        self,
        template: torch.Tensor,
        texts: str | Sequence[str] | TextEmbedding | None = None,
        covariates: Any = None,
        num_samples: int = 8,
        image_scale: float = 1.0,
        text_scale: float = 1.0,
        num_inference_steps: int | None = 50,
        generator: torch.Generator | None = None,
        batch_size: int | None = None,
    ) -> IGGSample:
        """Draw ``num_samples`` sequences per template / text pair.

        Args:
            template: ``(C, *S)`` or ``(M, C, *S)`` (a MONAI ``MetaTensor`` is fine).
            texts: one instruction per template (a single str applies to all; ``None`` / ``""`` is the
                null text), or a precomputed :class:`TextEmbedding` of M texts.
            covariates: per template, any form accepted by ``CovariateEmbedding.to_tensor`` with B = M.
            num_samples: samples per pair.
            image_scale, text_scale: dual-guidance scales ``s_I, s_T >= 0`` (1, 1 = plain conditional).
            num_inference_steps: denoising steps (``None``: all training steps; DDPM needs all).
            generator: RNG on the sampling device for reproducible samples.
            batch_size: samples denoised together (default ``min(N, 32)``).

        Returns:
            :class:`IGGSample` with N = M * num_samples rows, pair-major.

        Raises:
            ValueError: a template size the model was not trained for, a template with NaN / Inf voxels or
                values beyond :data:`MAX_TEMPLATE_ABS`, a covariate outside its range (an age outside [0, 130],
                a negative or infinite interval, a bool; see
                :data:`~monai_igg.networks.covariates.COVARIATE_BOUNDS`), a number of texts that differs from the
                number of templates, negative guidance scales, ``num_samples < 1``.
        """
        templates, cond, context, cov = self._prepare(template, texts, covariates, image_scale, text_scale,
                                                      num_samples)
        m = templates.shape[0]
        total = m * num_samples
        bs = min(total, 32) if batch_size is None else int(batch_size)
        if bs < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}.")
        pair = torch.arange(m, device=self.device).repeat_interleave(num_samples)
        parts: list[dict[str, torch.Tensor]] = []
        chunks = math.ceil(total / bs)
        for k, start in enumerate(range(0, total, bs)):
            idx = pair[start : start + bs]
            z = self._denoise(cond[idx], context[idx], image_scale, text_scale, num_inference_steps, generator,
                              f"IGG sampling {k + 1}/{chunks}", self.progress, None if cov is None else cov[idx])
            parts.append(self._realise(templates[idx], z))
        out = {key: torch.cat([p[key] for p in parts]) for key in parts[0]}
        return IGGSample(template_index=pair, **out)

    @torch.no_grad()
    def confidence(
        self,
        template: torch.Tensor,
        texts: str | Sequence[str] | TextEmbedding | None = None,
        covariates: Any = None,
        num_samples: int = 1000,
        batch_size: int = 50,
        image_scale: float = 1.0,
        text_scale: float = 1.0,
        num_inference_steps: int | None = 50,
        generator: torch.Generator | None = None,
    ) -> ConfidenceBand:
        """Pixel-wise mean, std and 95 % band over ``num_samples`` sequences of one template / text pair, streamed
        (memory independent of ``num_samples``). The band is ``mean -/+ 2 std``, or the sampler's
        ``calibration.bounds(mean, std, 2, num_samples)``.

        Args:
            template: ``(C, *S)`` or ``(1, C, *S)``.
            texts: one instruction (str, a one-element list, a TextEmbedding of one text, or ``None``).
            covariates: of that one subject.
            num_samples: number of samples (paper: 1000).
            batch_size: samples generated at once.
            image_scale, text_scale, num_inference_steps, generator: as in :meth:`sample`.

        Returns:
            :class:`ConfidenceBand` with ``(T+1, C, *S)`` maps.

        Raises:
            ValueError: more than one template, or the errors of :meth:`sample`.
        """
        templates, cond, context, cov = self._prepare(template, texts, covariates, image_scale, text_scale,
                                                      num_samples)
        if templates.shape[0] != 1:
            raise ValueError(f"confidence takes one template, got shape {tuple(template.shape)}.")
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}.")
        images, detjac = RunningMoments(), RunningMoments()
        folded = 0.0
        starts = range(0, num_samples, batch_size)
        for start in tqdm(starts, desc="IGG confidence", disable=not self.progress):
            n = min(batch_size, num_samples - start)
            z = self._denoise(cond.expand(n, *cond.shape[1:]), context.expand(n, *context.shape[1:]),
                              image_scale, text_scale, num_inference_steps, generator, "", False,
                              None if cov is None else cov.expand(n, -1))
            res = self._realise(templates.expand(n, *templates.shape[1:]), z)
            images.update(res["images"])
            detjac.update(res["detjac"])
            folded += float(res["folding_fraction"].sum())
        assert images.mean is not None and detjac.mean is not None
        mean = images.mean.to(torch.float32)
        std = images.variance().sqrt().to(torch.float32)
        lower, upper = self.band_bounds(mean, std, num_samples)
        return ConfidenceBand(mean=mean, std=std, lower=lower, upper=upper,
                              detjac_mean=detjac.mean.to(torch.float32), folding_fraction=folded / num_samples,
                              num_samples=num_samples, half_width=self.band_half_width(),
                              calibrated=self.calibration is not None,
                              band_floor=self.calibration.floor if self.calibration is not None else 0.0)

    def band_half_width(self, k: float = 2.0) -> float:
        """The band's half-width at nominal level ``erf(k / √2)``: in sample stds without a calibration (``k``),
        in the calibration's effective stds ``√((r·std)² + floor²)`` with one."""
        return float(self.calibration.half_width(k)) if self.calibration is not None else float(k)

    def band_bounds(self, mean: torch.Tensor, std: torch.Tensor, num_samples: int,
                    k: float = 2.0) -> tuple[torch.Tensor, torch.Tensor]:
        """``(lower, upper)`` of the band at level ``erf(k / √2)`` from ``num_samples`` samples' mean and std:
        the calibration's :meth:`~monai_igg.metrics.BandCalibration.bounds`, or ``mean -/+ k std``."""
        if self.calibration is not None:
            return self.calibration.bounds(mean, std, k, num_samples)
        return mean - k * std, mean + k * std
