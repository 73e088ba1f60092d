"""Dual classifier-free guidance (IGG eq. for the guided noise).

The guided noise of IGG combines three predictions of one network:

    eps = eps(0, 0) + s_I [eps(grad s, 0) - eps(0, 0)] + s_T [eps(grad s, text) - eps(grad s, 0)]

with the null template / null text embeddings standing in for "0". :func:`guided_noise` evaluates
the three conditions in **one** batched UNet call (concatenated along the batch) and skips the
conditions whose weight ``(1 - s_I, s_I - s_T, s_T)`` is exactly zero (e.g. ``s_I = s_T = 1`` needs
only the fully conditioned prediction).

The noise schedulers are in :mod:`monai_igg.networks.schedulers`.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch

# the scheduler helpers lived here before networks.schedulers; kept importable from this module
from monai_igg.networks.schedulers import build_scheduler, set_inference_timesteps  # noqa: F401

__all__ = [
    "dual_guidance",
    "check_guidance_scales",
    "guided_noise",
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
