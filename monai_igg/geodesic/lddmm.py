"""LDDMM by geodesic shooting: find ``v0`` such that ``s o phi_1^-1`` matches ``f``.

Minimises, for each pair of a batch independently,

    E(v0) = (L v0, v0) + || s o phi_1^-1 - f ||^2 / sigma^2

with autograd through :func:`shoot`, :func:`integrate` and :func:`warp`. The unknown is
whitened, ``v0 = K^(1/2) w``, so the prior term is ``||w||^2``: every Fourier mode of the
unknown is equally scaled, which is what makes plain quasi-Newton (L-BFGS) or Adam converge
in about a hundred Adam iterations instead of thousands (the classical Sobolev-gradient trick).
Adam is used rather than L-BFGS because a line search that overshoots makes the explicit EPDiff
integrator diverge; Adam's bounded per-coordinate steps never do at these learning rates.

A too large ``lr`` or a too small ``sigma`` still can: the optimisation stops at the first non-finite
energy or gradient with a :class:`NonFiniteError` naming the argument to change (and the iteration),
instead of iterating on NaN. float16 / bfloat16 images are registered in float32 and the fields
returned in the images' dtype; an empty batch returns empty fields without iterating.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field

import torch
from tqdm.auto import tqdm

from ._checks import EnergyDriftWarning, NonFiniteError, check_finite, check_image, check_positive, compute_dtype
from .differential import jacobian_determinant
from .epdiff import SHOOTING_METHODS, _max_norm, shoot
from .flow import integrate
from .interpolation import warp
from .metric import FluidMetric

__all__ = ["register", "RegistrationResult", "registration_energy"]


@dataclass
class RegistrationResult:
    """Output of :func:`register`.

    Attributes:
        v0: initial velocity ``(B, D, *S)``.
        velocities: geodesic ``(B, T+1, D, *S)``.
        phi: displacements of ``phi_t`` ``(B, T+1, D, *S)``.
        phi_inv: displacements of ``phi_t^-1`` ``(B, T+1, D, *S)``.
        warped: ``source o phi_1^-1`` ``(B, C, *S)``.
        detjac: Jacobian determinant of ``phi_1`` ``(B, 1, *S)``.
        loss_history: total energy (summed over the batch) per iteration.
        energy: final ``(L v0, v0)`` per pair ``(B,)``.
        image_error: final ``||s o phi_1^-1 - f||^2`` per pair ``(B,)``.
    """

    v0: torch.Tensor
    velocities: torch.Tensor
    phi: torch.Tensor
    phi_inv: torch.Tensor
    warped: torch.Tensor
    detjac: torch.Tensor
    loss_history: list = field(default_factory=list)
    energy: torch.Tensor | None = None
    image_error: torch.Tensor | None = None


def registration_energy(
    v0: torch.Tensor,
    source: torch.Tensor,
    target: torch.Tensor,
    metric: FluidMetric,
    sigma: float,
    num_steps: int,
    method: str,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Per-pair terms of the LDDMM energy.

    Returns:
        ``(total, prior, image_error)``, each ``(B,)``: ``total = prior + image_error / sigma^2``.
    """
    vs = shoot(v0, metric, num_steps=num_steps, method=method)
    _, phi_inv = integrate(vs)
    warped = warp(source, phi_inv[:, -1])
    image_error = (warped - target).square().flatten(1).sum(1)
    prior = metric.energy(v0)
    return prior + image_error / sigma**2, prior, image_error


def register(
    source: torch.Tensor,
    target: torch.Tensor,
    metric: FluidMetric,
    num_steps: int = 10,
    sigma: float = 0.05,
    max_iter: int = 150,
    method: str = "rk4",
    lr: float = 0.05,
    v0_init: torch.Tensor | None = None,
    tol: float = 1e-6,
    patience: int = 20,
    progress: bool = False,
) -> RegistrationResult:
    """LDDMM registration by geodesic shooting for a batch of pairs.

    Args:
        source: template images ``s``, ``(B, C, *S)``.
        target: target images ``f``, ``(B, C, *S)``.
        metric: :class:`FluidMetric` of the prior.
        num_steps: time steps of the geodesic T.
        sigma: noise level of the image term (intensity units); smaller trusts the images more.
        max_iter: Adam iterations.
        method: shooting method, see :func:`shoot`.
        lr: Adam learning rate on the whitened unknown ``w = L^(1/2) v0``.
        v0_init: optional finite initial ``v0`` ``(B, D, *S)``.
        tol: stop early when the best energy has not improved by more than ``tol`` (relative) for
            ``patience`` iterations (Adam is not monotone, so a single-step test would stop on a wobble).
        patience: iterations without improvement before stopping.
        progress: show a tqdm progress bar with the current energy.

    Returns:
        :class:`RegistrationResult` (tensors detached; fields in the dtype of ``source``, float32 for
        integer images; ``energy`` and ``image_error`` float32 for float16 / bfloat16 images).

    Raises:
        ValueError: shapes of source and target differ, non-finite images, empty channel or spatial
            axis, ``sigma <= 0``, ``max_iter < 1``, ``lr <= 0``, unknown method, bad ``v0_init``.
        NonFiniteError: (a ``ValueError``) ``1 / sigma^2`` overflows the dtype (``parameter ==
            "sigma"``), or the energy or its gradient became NaN / Inf at some iteration: at the
            first one (nothing moved yet), ``sigma`` is too small or the images too large (or
            ``v0_init`` does not shoot, ``parameter == "v0_init"``); after Adam
            steps, ``lr`` is too large (``parameter == "lr"``, v0 grew beyond the image) or the
            time grid too coarse for the iterate (``parameter == "num_steps"``).

    Warns:
        EnergyDriftWarning: the final geodesic does not conserve its energy (see :func:`shoot`).
    """
    check_image(source, "source")
    check_image(target, "target", spatial_shape=tuple(source.shape[2:]))
    if source.shape != target.shape:
        raise ValueError(f"`source` {tuple(source.shape)} and `target` {tuple(target.shape)} must have the same shape.")
    check_finite(source, "source")
    check_finite(target, "target")
    check_positive(sigma, "sigma")
    if not isinstance(metric, FluidMetric):
        raise ValueError(f"`metric` must be a FluidMetric, got {type(metric).__name__}.")
    if not isinstance(max_iter, int) or max_iter < 1:
        raise ValueError(f"`max_iter` must be an integer >= 1, got {max_iter!r}.")
    check_positive(lr, "lr")
    if method not in SHOOTING_METHODS:
        raise ValueError(f"`method` must be one of {SHOOTING_METHODS}, got {method!r}.")
    out_dtype = source.dtype if source.is_floating_point() else torch.float32
    dtype = compute_dtype(out_dtype)
    source = source.to(dtype)
    target = target.to(dtype)
    sigma2 = float(sigma) ** 2
    finfo = torch.finfo(dtype)
    # Checked up front: the weight would be inf in `dtype` and every iteration NaN.
    if sigma2 == 0.0 or 1.0 / sigma2 > finfo.max:
        raise NonFiniteError(
            f"`sigma`={sigma!r} is too small for {dtype}: the image weight 1 / sigma^2 overflows "
            f"(largest {dtype} is {finfo.max:.3g}); use sigma >= {2.0 / math.sqrt(finfo.max):.3g}.",
            parameter="sigma",
        )
    dims = source.ndim - 2
    vshape = (source.shape[0], dims, *source.shape[2:])
    if v0_init is not None:
        if not isinstance(v0_init, torch.Tensor) or tuple(v0_init.shape) != vshape:
            got = tuple(v0_init.shape) if isinstance(v0_init, torch.Tensor) else type(v0_init).__name__
            raise ValueError(f"`v0_init` must have shape {vshape}, got {got}.")
        check_finite(v0_init, "v0_init")
        w0 = metric.apply(v0_init.to(dtype), 0.5)
    else:
        w0 = torch.zeros(vshape, dtype=dtype, device=source.device)
    w = w0.detach().clone().requires_grad_(True)

    def objective() -> torch.Tensor:
        total, _, _ = registration_energy(metric.apply(w, -0.5), source, target, metric, sigma, num_steps, method)
        return total.sum()

    def diverged(iteration: int, what: str) -> NonFiniteError:
        if iteration == 0 and what == "geodesic":
            # Before any Adam step the unknown is v0_init (a zero v0 always shoots finitely).
            return NonFiniteError(
                f"non-finite geodesic at iteration 0: `v0_init` is too large or too rough for "
                f"`num_steps`={num_steps}.",
                parameter="v0_init",
            )
        if iteration == 0:
            # With a finite geodesic before any step, only the image term / sigma^2 can overflow.
            return NonFiniteError(
                f"non-finite {what} at iteration 0: the image term ||s o phi^-1 - f||^2 / sigma^2 overflows "
                f"{dtype}; increase `sigma` (got {sigma!r}) or rescale the image intensities.",
                parameter="sigma",
            )
        v_max = _max_norm(metric.apply(w.detach(), -0.5))
        # Adam moves each whitened coordinate by about `lr` per step: a v0 larger than the image can
        # only come from too long steps; a modest one that still diverges is too rough for the time grid.
        if not v_max <= max(source.shape[2:]):
            return NonFiniteError(
                f"non-finite {what} at iteration {iteration}: the Adam steps (`lr`={lr!r}) moved v0 to "
                f"max |v0| = {v_max:.4g} voxels, larger than the image; lower `lr`.",
                parameter="lr",
            )
        return NonFiniteError(
            f"non-finite {what} at iteration {iteration}: the geodesic of v0 (max |v0| = {v_max:.4g} voxels) "
            f"diverged with `num_steps`={num_steps}; use more `num_steps`, a smoother metric (larger alpha / "
            f"power) or a larger `sigma` (got {sigma!r}).",
            parameter="num_steps",
        )

    opt = torch.optim.Adam([w], lr=lr)
    history: list[float] = []
    best, since_best = float("inf"), 0
    # Nothing to optimise in an empty batch (and Adam has no state for an empty tensor).
    bar = tqdm(range(max_iter if vshape[0] > 0 else 0), desc="LDDMM", disable=not progress, leave=False)
    for iteration in bar:
        opt.zero_grad()
        try:
            # Intermediate iterates may drift; only the returned geodesic is worth a warning.
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", EnergyDriftWarning)
                loss = objective()
        except NonFiniteError as err:
            bar.close()
            raise diverged(iteration, "geodesic") from err
        value = float(loss.detach())
        if not math.isfinite(value):
            bar.close()
            raise diverged(iteration, "energy")
        loss.backward()
        if not bool(torch.isfinite(w.grad).all()):
            bar.close()
            raise diverged(iteration, "gradient")
        opt.step()
        history.append(value)
        bar.set_postfix(energy=f"{history[-1]:.4g}")
        if len(history) == 1 or history[-1] < best - tol * abs(best):
            best, since_best = history[-1], 0
        else:
            since_best += 1
            if since_best >= patience:
                break
    bar.close()

    with torch.no_grad():
        v0 = metric.apply(w.detach(), -0.5)
        try:
            vs = shoot(v0, metric, num_steps=num_steps, method=method)
        except NonFiniteError as err:
            raise diverged(len(history), "geodesic") from err
        phi, phi_inv = integrate(vs)
        warped = warp(source, phi_inv[:, -1])
        image_error = (warped - target).square().flatten(1).sum(1)
        return RegistrationResult(
            v0=v0.to(out_dtype),
            velocities=vs.to(out_dtype),
            phi=phi.to(out_dtype),
            phi_inv=phi_inv.to(out_dtype),
            warped=warped.to(out_dtype),
            detjac=jacobian_determinant(phi[:, -1]).to(out_dtype),
            loss_history=history,
            energy=metric.energy(v0),
            image_error=image_error,
        )
