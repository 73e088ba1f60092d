"""Noise schedulers of the latent geodesic diffusion: MONAI's DDPM, and DDIM with consistent strides.

:func:`build_scheduler` makes a MONAI ``DDPMScheduler`` (the paper: T = 500, here with a cosine schedule
by default) or a :class:`StridedDDIMScheduler` for few-step sampling, both with ``clip_sample=False``
because the normalised latents are unit-variance and clipping the predicted ``z_0`` to [-1, 1] would cut
real latent values.

Why a DDIM subclass: MONAI 1.6's ``DDIMScheduler.set_timesteps`` spaces the timesteps by
``linspace(T - 1, 0, n).round()`` while its ``step`` assumes a stride of ``k = T // n`` between them, so
with most ``n`` a step does not land on the next timestep and the last one not on the clean sample.
:class:`StridedDDIMScheduler` sets ``n k - 1, (n - 1) k - 1, ..., k - 1`` instead.
"""

from __future__ import annotations

from typing import Any

import torch
from monai.networks.schedulers import DDIMScheduler, DDPMScheduler

__all__ = ["StridedDDIMScheduler", "build_scheduler", "set_inference_timesteps"]


def strided_timesteps(num_train_timesteps: int, num_inference_steps: int, steps_offset: int = 0,
                      device: torch.device | str | None = None) -> torch.Tensor:
    """DDIM timesteps ``t_k = (n - k) * (T // n) - 1 + offset``, ``k = 0..n-1`` (clamped to ``T - 1``)."""
    stride = int(num_train_timesteps) // int(num_inference_steps)
    ts = (int(num_inference_steps) - torch.arange(int(num_inference_steps), device=device)) * stride - 1
    return (ts + int(steps_offset)).clamp_max(int(num_train_timesteps) - 1).long()


class StridedDDIMScheduler(DDIMScheduler):
    """MONAI's ``DDIMScheduler`` whose timesteps have the stride ``T // n`` that its ``step`` assumes.

    Consecutive timesteps differ by the stride ``step`` uses to find the previous ``alpha_bar``, and the last
    step (``t = stride - 1``) lands on ``t = -1``, the clean sample. Arguments are ``DDIMScheduler``'s.
    """

    def set_timesteps(self, num_inference_steps: int, device: str | torch.device | None = None) -> None:
        super().set_timesteps(num_inference_steps, device=device)  # its argument checks and state
        self.timesteps = strided_timesteps(self.num_train_timesteps, num_inference_steps, self.steps_offset, device)


def build_scheduler(name: str = "ddpm", num_train_timesteps: int = 500, schedule: str = "cosine",
                    clip_sample: bool = False, **kwargs: Any) -> DDPMScheduler | DDIMScheduler:
    """A noise scheduler: MONAI's ``DDPMScheduler`` or a :class:`StridedDDIMScheduler`.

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
        return StridedDDIMScheduler(num_train_timesteps=num_train_timesteps, schedule=schedule,
                             clip_sample=clip_sample, **kwargs)
    raise ValueError(f"name must be 'ddpm' or 'ddim', got {name!r}.")


def set_inference_timesteps(scheduler: Any, num_inference_steps: int | None,
                            device: torch.device | str | None = None) -> torch.Tensor:
    """Prepare ``scheduler`` for sampling with ``num_inference_steps`` steps; return its timesteps.

    DDPM: MONAI's ``DDPMScheduler.step`` always steps ``t -> t - 1``, so it is only correct with all
    ``num_train_timesteps`` steps; anything else raises. DDIM: a :class:`StridedDDIMScheduler` sets its own
    strided timesteps; a plain MONAI ``DDIMScheduler`` (given by a user) gets the same strided timesteps here,
    since its own spacing disagrees with its ``step`` (module docstring). Other schedulers use their own
    ``set_timesteps``.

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
    if isinstance(scheduler, DDIMScheduler) and not isinstance(scheduler, StridedDDIMScheduler):
        scheduler.timesteps = strided_timesteps(t_train, n, int(getattr(scheduler, "steps_offset", 0)), device)
    return scheduler.timesteps
