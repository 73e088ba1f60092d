"""Dual classifier-free guidance (IGG eq. for the guided noise) and noise-scheduler helpers.

The guided noise of IGG combines three predictions of one network:

    eps = eps(0, 0) + s_I [eps(grad s, 0) - eps(0, 0)] + s_T [eps(grad s, text) - eps(grad s, 0)]

with the null template / null text embeddings standing in for "0". :func:`guided_noise` evaluates
the three conditions in **one** batched UNet call (concatenated along the batch) and skips the
conditions whose weight ``(1 - s_I, s_I - s_T, s_T)`` is exactly zero (e.g. ``s_I = s_T = 1`` needs
only the fully conditioned prediction).

Schedulers are MONAI's: :func:`build_scheduler` makes a ``DDPMScheduler`` (the paper: T = 500, here
with a cosine schedule by default) or a ``DDIMScheduler`` for few-step sampling, both with
``clip_sample=False`` because the normalised latents are unit-variance and clipping the predicted
``z_0`` to [-1, 1] would cut real latent values. :func:`set_inference_timesteps` sets evenly spaced
DDIM timesteps that agree with the step size ``T // n`` that MONAI's ``DDIMScheduler.step`` assumes.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch
from monai.networks.schedulers import DDIMScheduler, DDPMScheduler

__all__ = [
    "dual_guidance",
    "check_guidance_scales",
    "guided_noise",
    "build_scheduler",
    "set_inference_timesteps",
]


def check_guidance_scales(image_scale: float, text_scale: float) -> None:
    """Raise ``ValueError`` unless both guidance scales are finite and non-negative."""
    for name, s in (("image_scale", image_scale), ("text_scale", text_scale)):
        s = float(s)
        if not s >= 0.0 or s == float("inf"):
            raise ValueError(f"{name} must be a finite number >= 0, got {s}.")


def dual_guidance(eps_null: torch.Tensor, eps_image: torch.Tensor, eps_full: torch.Tensor,
                  image_scale: float, text_scale: float) -> torch.Tensor:
    """Combine the three noise predictions of IGG's dual classifier-free guidance.

    Args:
        eps_null: prediction with null template and null text, any shape.
        eps_image: prediction with the template and null text, same shape.
        eps_full: prediction with the template and the text, same shape.
        image_scale: ``s_I >= 0``.
        text_scale: ``s_T >= 0``.

    Returns:
        ``eps_null + s_I (eps_image - eps_null) + s_T (eps_full - eps_image)``.

    Raises:
        ValueError: negative / non-finite scales or mismatched shapes.
    """
    check_guidance_scales(image_scale, text_scale)
    if eps_null.shape != eps_image.shape or eps_null.shape != eps_full.shape:
        raise ValueError(
            f"eps_null, eps_image and eps_full must share a shape, got {tuple(eps_null.shape)}, "
            f"{tuple(eps_image.shape)} and {tuple(eps_full.shape)}."
        )
    # expanded form (1 - s_I) e_null + (s_I - s_T) e_image + s_T e_full: algebraically the same, and exact
    # at the corner cases ((1, 1) returns eps_full bit for bit) because zero-weight terms are skipped
    return _combine((eps_null, eps_image, eps_full), _weights(image_scale, text_scale))


def _weights(image_scale: float, text_scale: float) -> tuple[float, float, float]:
    return (1.0 - float(image_scale), float(image_scale) - float(text_scale), float(text_scale))


def _combine(preds: Sequence[torch.Tensor | None], weights: Sequence[float]) -> torch.Tensor:
    out: torch.Tensor | None = None
    for p, w in zip(preds, weights):
        if w == 0.0 or p is None:
            continue
        term = p if w == 1.0 else w * p
        out = term if out is None else out + term
    if out is None:  # unreachable: the weights sum to one
        raise ValueError("all guidance weights are zero.")
    return out


def guided_noise(
    model: Any,
    x: torch.Tensor,
    timesteps: torch.Tensor,
    cond: torch.Tensor,
    context: torch.Tensor,
    image_scale: float,
    text_scale: float,
    null_cond: torch.Tensor | None = None,
    null_context: torch.Tensor | None = None,
) -> torch.Tensor:
    """Dual-guided prediction with one batched call of ``model.denoise``.

    The output is what the model predicts (``eps``, ``v`` or ``z_0``, its ``prediction_type``): each is an
    affine function of the others at fixed ``(x, t)``, so the guidance combination means the same for all.

    Args:
        model: a :class:`~monai_igg.networks.diffusion.LatentGeodesicDiffusion` (anything with
            ``denoise(x, t, cond, context)``, ``null_template_condition(B)`` and ``null_context(B)``).
        x: noisy latents ``(B, T+1, C, *s)``.
        timesteps: ``(B,)`` or a scalar.
        cond: template condition ``(B, G, *s)``; context: text condition ``(B, L, E)``.
        image_scale, text_scale: guidance scales ``s_I, s_T >= 0``.
        null_cond, null_context: the null conditions (default: the model's).

    Returns:
        ``(B, T+1, C, *s)`` guided noise, equal to :func:`dual_guidance` of the three predictions.
    """
    check_guidance_scales(image_scale, text_scale)
    b = x.shape[0]
    if null_cond is None:
        null_cond = model.null_template_condition(b)
    if null_context is None:
        null_context = model.null_context(b)
    timesteps = torch.as_tensor(timesteps, device=x.device)
    if timesteps.ndim == 0:
        timesteps = timesteps.expand(b)
    weights = _weights(image_scale, text_scale)
    conds = ((null_cond, null_context), (cond, null_context), (cond, context))
    # the weights sum to 1, so at least one is non-zero
    active = [i for i, w in enumerate(weights) if w != 0.0]
    n = len(active)
    xb = torch.cat([x] * n, dim=0)
    tb = torch.cat([timesteps] * n, dim=0)
    cb = torch.cat([conds[i][0].to(x) for i in active], dim=0)
    kb = torch.cat([conds[i][1].to(x) for i in active], dim=0)
    eps = model.denoise(xb, tb, cb, kb).split(b, dim=0)
    preds: list[torch.Tensor | None] = [None, None, None]
    for e, i in zip(eps, active):
        preds[i] = e
    return _combine(preds, weights)


def build_scheduler(name: str = "ddpm", num_train_timesteps: int = 500, schedule: str = "cosine",
                    clip_sample: bool = False, **kwargs: Any) -> DDPMScheduler | DDIMScheduler:
    """A MONAI noise scheduler.

    Args:
        name: ``"ddpm"`` or ``"ddim"``.
        num_train_timesteps: T of the diffusion (paper: 500).
        schedule: MONAI noise-schedule name (``"cosine"``, ``"linear_beta"``, ``"scaled_linear_beta"``, ...).
        clip_sample: clip the predicted clean sample (off: latents are not bounded by 1).
        kwargs: further scheduler arguments (``prediction_type``, ``variance_type``, ...).

    Raises:
        ValueError: unknown ``name``.
    """
    key = name.lower()
    if key == "ddpm":
        return DDPMScheduler(num_train_timesteps=num_train_timesteps, schedule=schedule,
                             clip_sample=clip_sample, **kwargs)
    if key == "ddim":
        return DDIMScheduler(num_train_timesteps=num_train_timesteps, schedule=schedule,
                             clip_sample=clip_sample, **kwargs)
    raise ValueError(f"name must be 'ddpm' or 'ddim', got {name!r}.")


def set_inference_timesteps(scheduler: Any, num_inference_steps: int | None,
                            device: torch.device | str | None = None) -> torch.Tensor:
    """Prepare ``scheduler`` for sampling with ``num_inference_steps`` steps; return its timesteps.

    DDPM: MONAI's ``DDPMScheduler.step`` always steps ``t -> t - 1``, so it is only correct with all
    ``num_train_timesteps`` steps; anything else raises. DDIM: MONAI 1.6 spaces the timesteps by
    ``linspace(T-1, 0, n).round()`` while ``step`` assumes a stride of ``k = T // n``; the timesteps are set
    here to ``n k - 1, (n - 1) k - 1, ..., k - 1`` (``T - 1`` first when ``n`` divides ``T``) so that every
    step lands on the next timestep and the last one on the clean sample.
    Other schedulers use their own ``set_timesteps``.

    Args:
        scheduler: a MONAI scheduler.
        num_inference_steps: number of denoising steps (``None``: all training steps).
        device: device of the timesteps.

    Raises:
        ValueError: ``num_inference_steps`` < 1, > T, or != T for DDPM.
    """
    t_train = int(scheduler.num_train_timesteps)
    n = t_train if num_inference_steps is None else int(num_inference_steps)
    if not 1 <= n <= t_train:
        raise ValueError(f"num_inference_steps must be in [1, {t_train}], got {num_inference_steps}.")
    if isinstance(scheduler, DDPMScheduler):
        if n != t_train:
            raise ValueError(
                f"DDPMScheduler steps t -> t-1 and needs num_inference_steps == num_train_timesteps "
                f"({t_train}), got {n}; use a DDIMScheduler for fewer steps."
            )
        scheduler.set_timesteps(n, device=device)
        return scheduler.timesteps
    scheduler.set_timesteps(n, device=device)
    if isinstance(scheduler, DDIMScheduler):
        # t_k = (n - k) * stride - 1: consecutive steps differ by the stride that step() assumes and the
        # last step (t = stride - 1) lands on "t = -1", the clean sample
        stride = t_train // n
        offset = int(getattr(scheduler, "steps_offset", 0))
        ts = (n - torch.arange(n, device=device)) * stride - 1 + offset
        scheduler.timesteps = ts.clamp_max(t_train - 1).long()
    return scheduler.timesteps
