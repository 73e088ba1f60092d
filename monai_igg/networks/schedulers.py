"""Noise schedulers of the latent geodesic diffusion: MONAI's DDPM, DDIM with consistent strides, DPM-Solver++.

:func:`build_scheduler` makes a MONAI ``DDPMScheduler`` (the paper: T = 500, here with a cosine schedule
by default), a :class:`StridedDDIMScheduler` or a :class:`DPMSolverMultistepScheduler` for few-step
sampling, all with ``clip_sample=False`` because the normalised latents are unit-variance and clipping the
predicted ``z_0`` to [-1, 1] would cut real latent values.

Why a DDIM subclass: MONAI 1.6's ``DDIMScheduler.set_timesteps`` spaces the timesteps by
``linspace(T - 1, 0, n).round()`` while its ``step`` assumes a stride of ``k = T // n`` between them, so
with most ``n`` a step does not land on the next timestep and the last one not on the clean sample.
:class:`StridedDDIMScheduler` sets ``n k - 1, (n - 1) k - 1, ..., k - 1`` instead.
"""

from __future__ import annotations

import math
from typing import Any

import torch
from monai.networks.schedulers import DDIMScheduler, DDPMScheduler, Scheduler
from monai.networks.schedulers.ddpm import DDPMPredictionType

__all__ = ["DPMSolverMultistepScheduler", "StridedDDIMScheduler", "build_scheduler", "set_inference_timesteps",
           "SCHEDULER_NAMES"]

SCHEDULER_NAMES = ("ddpm", "ddim", "dpmsolver")


def strided_timesteps(num_train_timesteps: int, num_inference_steps: int, steps_offset: int = 0,
                      device: torch.device | str | None = None) -> torch.Tensor:
    """DDIM timesteps ``t_k = (n - k) * (T // n) - 1 + offset``, ``k = 0..n-1`` (clamped to ``T - 1``)."""
    stride = int(num_train_timesteps) // int(num_inference_steps)
    ts = (int(num_inference_steps) - torch.arange(int(num_inference_steps), device=device)) * stride - 1
    return (ts + int(steps_offset)).clamp_max(int(num_train_timesteps) - 1).long()


def logsnr_timesteps(alphas_cumprod: torch.Tensor, num_inference_steps: int) -> torch.Tensor:
    """``n`` distinct timesteps, decreasing from ``T - 1`` to 0, spaced uniformly in the half log-SNR.

    ``lambda_t = log(sqrt(alpha_bar_t) / sqrt(1 - alpha_bar_t))`` is divided into ``n - 1`` equal intervals
    between ``lambda_{T-1}`` and ``lambda_0``; each point is rounded to the training timestep of the nearest
    ``lambda`` and then moved down where needed to keep the timesteps distinct (``n = T`` gives all of them).
    """
    ab = alphas_cumprod.detach().double().cpu()
    lam = 0.5 * (torch.log(ab) - torch.log1p(-ab))
    t_train, n = lam.numel(), int(num_inference_steps)
    targets = torch.linspace(float(lam[-1]), float(lam[0]), n, dtype=torch.float64)
    nearest = (lam[None, :] - targets[:, None]).abs().argmin(1).tolist()
    ts: list[int] = []
    for k, t in enumerate(nearest):
        t = min(max(int(t), n - 1 - k), t_train - 1 - k)  # room for the distinct timesteps before and after
        ts.append(t if not ts else min(t, ts[-1] - 1))
    return torch.tensor(ts, dtype=torch.long)


class StridedDDIMScheduler(DDIMScheduler):
    """MONAI's ``DDIMScheduler`` whose timesteps have the stride ``T // n`` that its ``step`` assumes.

    Consecutive timesteps differ by the stride ``step`` uses to find the previous ``alpha_bar``, and the last
    step (``t = stride - 1``) lands on ``t = -1``, the clean sample. Arguments are ``DDIMScheduler``'s.
    """

    def set_timesteps(self, num_inference_steps: int, device: str | torch.device | None = None) -> None:
        super().set_timesteps(num_inference_steps, device=device)  # its argument checks and state
        self.timesteps = strided_timesteps(self.num_train_timesteps, num_inference_steps, self.steps_offset, device)


class DPMSolverMultistepScheduler(Scheduler):
    r"""Multistep DPM-Solver++ in data (``x_0``) prediction form.

    Based on: Lu et al. "DPM-Solver++: Fast Solver for Guided Sampling of Diffusion Probabilistic Models"
    https://arxiv.org/abs/2211.01095. With ``alpha_t = sqrt(alpha_bar_t)``, ``sigma_t = sqrt(1 - alpha_bar_t)``,
    the half log-SNR ``lambda_t = log(alpha_t / sigma_t)`` and the model's clean-sample prediction
    ``x0_i = x_0(x_{t_i}, t_i)`` (converted from the ``epsilon`` / ``v`` / ``sample`` output), one step from
    ``s = t_{i-1}`` to ``t = t_i`` with ``h_i = lambda_t - lambda_s`` is

    .. math::

        x_t = \frac{\sigma_t}{\sigma_s} x_s - \alpha_t (e^{-h_i} - 1) D_i, \qquad
        D_i = \Big(1 + \frac{1}{2 r_i}\Big) x0_{i-1} - \frac{1}{2 r_i} x0_{i-2}, \quad r_i = \frac{h_{i-1}}{h_i}

    (DPM-Solver++(2M), the paper's Alg. 2); ``D_i = x0_{i-1}`` is the first-order solver, which is DDIM with
    ``eta = 0``. The first step (no history yet) and the last step are first order: the last one goes to the
    clean sample (``alpha_bar = 1``, ``lambda = inf``), where the update reduces to ``x_0 = D_i`` and
    ``r_i = 0`` would make the second-order correction unbounded.

    With ``algorithm="sde-dpmsolver++"`` the step follows the reverse diffusion SDE instead (SDE-DPM-Solver++:
    the same expansion of ``x_0`` in ``lambda`` and the same ``D_i``, integrated against the SDE's kernel
    ``2 e^{-2 (lambda_t - lambda)}``):

    .. math::

        x_t = \frac{\sigma_t}{\sigma_s} e^{-h_i} x_s + \alpha_t (1 - e^{-2 h_i}) D_i
        + \sigma_t \sqrt{1 - e^{-2 h_i}} \, n, \qquad n \sim N(0, I),

    whose first-order form is the DDPM posterior step (DDIM with ``eta = 1``).

    Timesteps (``timestep_spacing``), always followed by the clean sample:

        - ``"logsnr"`` (default): ``T - 1, ..., 0`` uniform in ``lambda`` (:func:`logsnr_timesteps`). The
          solver's error is a function of the steps ``h_i`` in ``lambda``, and the last network evaluation is
          at ``t = 0``, so the final jump to the clean sample (a posterior mean, which removes the variance of
          the noise left at that step) is negligible. With few steps this matters most for narrow
          distributions: for Gaussian data of standard deviation 0.3 and 10 steps of the cosine schedule
          (T = 500), the strided spacing loses 25 % of the variance, the log-SNR spacing 3 %.
        - ``"strided"``: those of :class:`StridedDDIMScheduler`, ``n k - 1, ..., k - 1`` with ``k = T // n``
          (plus ``steps_offset``), for a comparison with DDIM on the same timesteps.

    ``set_timesteps`` clears the multistep history; a step at the first timestep clears it too, so a new
    chain never reuses the last one's predictions.

    Args:
        num_train_timesteps: number of diffusion steps used to train the model.
        schedule: member of MONAI's ``NoiseSchedules`` (``"cosine"``, ``"linear_beta"``, ...).
        clip_sample: clip the predicted clean sample to ``[clip_sample_min, clip_sample_max]`` before it
            enters the update and the history.
        steps_offset: an offset added to the ``"strided"`` timesteps.
        prediction_type: member of MONAI's ``DDPMPredictionType``: ``"epsilon"``, ``"v_prediction"`` or
            ``"sample"``.
        clip_sample_min: minimum clipping value when ``clip_sample`` is ``True``.
        clip_sample_max: maximum clipping value when ``clip_sample`` is ``True``.
        solver_order: 2 (DPM-Solver++(2M)) or 1 (DPM-Solver++1, i.e. DDIM).
        algorithm: ``"dpmsolver++"`` (deterministic, probability-flow ODE) or ``"sde-dpmsolver++"``
            (stochastic, draws from the ``generator`` of :meth:`step`).
        timestep_spacing: ``"logsnr"`` or ``"strided"``.
        schedule_args: arguments to pass to the schedule function.

    Raises:
        ValueError: an unknown ``prediction_type``, ``algorithm`` or ``timestep_spacing``, ``solver_order``
            not 1 or 2.
    """

    ALGORITHMS = ("dpmsolver++", "sde-dpmsolver++")
    SPACINGS = ("logsnr", "strided")

    def __init__(
        self,
        num_train_timesteps: int = 1000,
        schedule: str = "linear_beta",
        clip_sample: bool = True,
        steps_offset: int = 0,
        prediction_type: str = DDPMPredictionType.EPSILON,
        clip_sample_min: float = -1.0,
        clip_sample_max: float = 1.0,
        solver_order: int = 2,
        algorithm: str = "dpmsolver++",
        timestep_spacing: str = "logsnr",
        **schedule_args: Any,
    ) -> None:
        super().__init__(num_train_timesteps, schedule, **schedule_args)
        if prediction_type not in DDPMPredictionType.__members__.values():
            raise ValueError(
                f"prediction_type must be one of {list(DDPMPredictionType.__members__.values())}, got "
                f"{prediction_type!r}."
            )
        if solver_order not in (1, 2):
            raise ValueError(f"solver_order must be 1 or 2, got {solver_order!r}.")
        if algorithm not in self.ALGORITHMS:
            raise ValueError(f"algorithm must be one of {self.ALGORITHMS}, got {algorithm!r}.")
        if timestep_spacing not in self.SPACINGS:
            raise ValueError(f"timestep_spacing must be one of {self.SPACINGS}, got {timestep_spacing!r}.")
        self.prediction_type = prediction_type
        self.clip_sample = clip_sample
        self.clip_sample_values = [clip_sample_min, clip_sample_max]
        self.steps_offset = steps_offset
        self.solver_order = int(solver_order)
        self.algorithm = algorithm
        self.timestep_spacing = timestep_spacing
        self.init_noise_sigma = 1.0
        self._history: tuple[int, torch.Tensor] | None = None  # (timestep, its clipped x_0 prediction)
        self._timestep_list: list[int] = []
        self.num_inference_steps: int
        self.set_timesteps(self.num_train_timesteps)

    def set_timesteps(self, num_inference_steps: int, device: str | torch.device | None = None) -> None:
        """Set ``num_inference_steps`` timesteps (see ``timestep_spacing``) and clear the multistep history.

        Args:
            num_inference_steps: number of denoising steps (network evaluations).
            device: target device of the timesteps.

        Raises:
            ValueError: ``num_inference_steps`` outside ``[1, num_train_timesteps]`` or ``steps_offset``
                outside ``[0, num_train_timesteps)``.
        """
        if not 1 <= int(num_inference_steps) <= self.num_train_timesteps:
            raise ValueError(
                f"num_inference_steps must be in [1, {self.num_train_timesteps}], got {num_inference_steps}."
            )
        if not 0 <= self.steps_offset < self.num_train_timesteps:
            raise ValueError(f"steps_offset must be in [0, {self.num_train_timesteps}), got {self.steps_offset}.")
        self.num_inference_steps = int(num_inference_steps)
        if self.timestep_spacing == "strided":
            ts = strided_timesteps(self.num_train_timesteps, self.num_inference_steps, self.steps_offset)
        else:
            ts = logsnr_timesteps(self.alphas_cumprod, self.num_inference_steps)
        self.timesteps = ts.to(device)
        self._timestep_list = [int(t) for t in ts.tolist()]
        self._history = None

    def _alpha_sigma(self, timestep: int) -> tuple[float, float]:
        """``(alpha_t, sigma_t)``; ``timestep < 0`` is the clean sample ``(1, 0)``."""
        if timestep < 0:
            return 1.0, 0.0
        alpha_bar = float(self.alphas_cumprod[timestep])
        return math.sqrt(alpha_bar), math.sqrt(max(1.0 - alpha_bar, 0.0))

    def _data_prediction(self, model_output: torch.Tensor, sample: torch.Tensor, alpha: float,
                         sigma: float) -> torch.Tensor:
        """The clean-sample prediction ``x_0`` from the model output, clipped when ``clip_sample``."""
        kind = str(self.prediction_type)
        if kind == DDPMPredictionType.EPSILON:
            x0 = (sample - sigma * model_output) / alpha
        elif kind == DDPMPredictionType.V_PREDICTION:
            x0 = alpha * sample - sigma * model_output
        elif kind == DDPMPredictionType.SAMPLE:
            x0 = model_output
        else:
            raise ValueError(f"unknown prediction_type {kind!r}.")
        if self.clip_sample:
            x0 = torch.clamp(x0, self.clip_sample_values[0], self.clip_sample_values[1])
        return x0

    def step(
        self,
        model_output: torch.Tensor,
        timestep: int | torch.Tensor,
        sample: torch.Tensor,
        generator: torch.Generator | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """One DPM-Solver++ step from ``timestep`` to the next of ``self.timesteps`` (or to the clean sample).

        Args:
            model_output: direct output of the diffusion model at ``(sample, timestep)``.
            timestep: current timestep, one of ``self.timesteps``.
            sample: current noisy sample ``x_t``.
            generator: random number generator of the noise of ``"sde-dpmsolver++"`` (unused by the ODE solver).

        Returns:
            pred_prev_sample: the sample at the next (less noisy) timestep.
            pred_original_sample: the (clipped) clean-sample prediction at ``timestep``.

        Raises:
            ValueError: ``timestep`` is not one of ``self.timesteps``.
        """
        t = int(timestep)
        try:
            i = self._timestep_list.index(t)
        except ValueError:
            raise ValueError(f"timestep {t} is not one of the scheduler's timesteps {self._timestep_list}.") from None
        if i == 0:
            self._history = None  # a new chain
        t_next = self._timestep_list[i + 1] if i + 1 < len(self._timestep_list) else -1
        alpha_s, sigma_s = self._alpha_sigma(t)
        alpha_t, sigma_t = self._alpha_sigma(t_next)
        x0 = self._data_prediction(model_output, sample, alpha_s, sigma_s)

        d = x0
        h = None
        if t_next >= 0:
            lam_s, lam_t = math.log(alpha_s / sigma_s), math.log(alpha_t / sigma_t)
            h = lam_t - lam_s
            prev = self._history
            if (self.solver_order == 2 and i > 0 and prev is not None and prev[0] == self._timestep_list[i - 1]
                    and prev[1].shape == x0.shape):
                alpha_p, sigma_p = self._alpha_sigma(prev[0])
                r = (lam_s - math.log(alpha_p / sigma_p)) / h
                if r > 0:  # distinct, decreasing timesteps; otherwise stay first order
                    d = x0 + (x0 - prev[1].to(x0)) / (2.0 * r)
        self._history = (t, x0)

        if h is None:  # to the clean sample: sigma_t = 0, e^{-h} = 0
            prev_sample = d
        elif self.algorithm == "dpmsolver++":
            prev_sample = (sigma_t / sigma_s) * sample - alpha_t * math.expm1(-h) * d
        else:
            decay = -math.expm1(-2.0 * h)  # 1 - e^{-2h}
            noise = torch.randn(sample.shape, generator=generator, device=sample.device, dtype=sample.dtype)
            prev_sample = ((sigma_t / sigma_s) * math.exp(-h) * sample + alpha_t * decay * d
                           + sigma_t * math.sqrt(decay) * noise)
        return prev_sample, x0


def build_scheduler(name: str = "ddpm", num_train_timesteps: int = 500, schedule: str = "cosine",
                    clip_sample: bool = False, **kwargs: Any) -> DDPMScheduler | DDIMScheduler | Scheduler:
    """A noise scheduler: MONAI's ``DDPMScheduler``, a :class:`StridedDDIMScheduler` or a
    :class:`DPMSolverMultistepScheduler`.

    Args:
        name: one of :data:`SCHEDULER_NAMES`: ``"ddpm"``, ``"ddim"`` or ``"dpmsolver"`` (DPM-Solver++(2M)).
        num_train_timesteps: T of the diffusion (paper: 500).
        schedule: MONAI noise-schedule name (``"cosine"``, ``"linear_beta"``, ``"scaled_linear_beta"``, ...).
        clip_sample: clip the predicted clean sample (off: latents are not bounded by 1).
        kwargs: further scheduler arguments (``prediction_type``, ``variance_type``, for ``"dpmsolver"``
            ``solver_order`` and ``algorithm``, ...).

    Returns:
        the scheduler, with its timesteps set for all ``num_train_timesteps`` steps.

    Raises:
        ValueError: unknown ``name``.
    """
    key = str(name).lower()
    classes = {"ddpm": DDPMScheduler, "ddim": StridedDDIMScheduler, "dpmsolver": DPMSolverMultistepScheduler}
    if key not in classes:
        raise ValueError(f"name must be one of {', '.join(repr(n) for n in SCHEDULER_NAMES)}, got {name!r}.")
    return classes[key](num_train_timesteps=num_train_timesteps, schedule=schedule, clip_sample=clip_sample,
                        **kwargs)


def set_inference_timesteps(scheduler: Any, num_inference_steps: int | None,
                            device: torch.device | str | None = None) -> torch.Tensor:
    """Prepare ``scheduler`` for sampling with ``num_inference_steps`` steps; return its timesteps.

    DDPM: MONAI's ``DDPMScheduler.step`` always steps ``t -> t - 1``, so it is only correct with all
    ``num_train_timesteps`` steps; anything else raises. DDIM: a :class:`StridedDDIMScheduler` sets its own
    strided timesteps; a plain MONAI ``DDIMScheduler`` (given by a user) gets the same strided timesteps here,
    since its own spacing disagrees with its ``step`` (module docstring). A :class:`DPMSolverMultistepScheduler`
    sets the same strided timesteps and clears its multistep history. Other schedulers use their own
    ``set_timesteps``.

    Args:
        scheduler: a MONAI scheduler.
        num_inference_steps: number of denoising steps (``None``: all training steps).
        device: device of the timesteps.

    Returns:
        the scheduler's timesteps, in the order they are stepped.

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
                f"({t_train}), got {n}; use a DDIMScheduler or DPMSolverMultistepScheduler for fewer steps."
            )
        scheduler.set_timesteps(n, device=device)
        return scheduler.timesteps
    scheduler.set_timesteps(n, device=device)
    if isinstance(scheduler, DDIMScheduler) and not isinstance(scheduler, StridedDDIMScheduler):
        scheduler.timesteps = strided_timesteps(t_train, n, int(getattr(scheduler, "steps_offset", 0)), device)
    return scheduler.timesteps
