"""The two optimisers of :func:`~monai_igg.geodesic.register` on the whitened unknown.

Both minimise a scalar ``energy(x)`` given as a callable that returns a tensor with autograd graph.

- :func:`minimize_lbfgs`: ``torch.optim.LBFGS`` with the strong Wolfe line search. The line search
  brackets a step by extrapolating up to 10x per trial from a first trial of ``1 / |g|_1``; on the
  LDDMM energy (a quadratic prior plus an image term weighted by ``1 / sigma^2``) this first trial is
  tiny, the extrapolation grows the trial velocity geometrically (measured: x5.5 per trial on the 128^2
  demo pair), and a trial whose ``max|v0|`` exceeds what the explicit EPDiff integrator resolves with
  its step count diverges to NaN, which the cubic interpolation of the line search then propagates
  into every later iterate. Two guards make every trial harmless: ``energy`` raises
  :class:`TrialRejected` for a trial beyond the integrator's range (checked before integrating), and a
  trial that still produces NaN / Inf is rejected the same way; a rejected trial is reported to the line
  search as a finite barrier value with zero slope, which makes it the upper end of the bracket, so the
  zoom phase backtracks into the stable range. Only a failure at the starting point is an error.
- :func:`minimize_adam`: Adam with bounded per-coordinate steps (the previous default), stopped when the
  best energy has not improved by ``tol`` (relative) for ``patience`` iterations.

The energy is divided by a reference (by default its value at the starting point), so that ``tol`` is
relative whatever the image size and ``sigma``.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch
from tqdm.auto import tqdm

from ._checks import all_finite

__all__ = ["TrialRejected", "Diverged", "OptimisationTrace", "minimize_lbfgs", "minimize_adam"]

# Energy reported for a rejected trial, in units of the starting energy: far above any accepted point,
# finite so that the cubic interpolation of the line search stays finite.
_BARRIER = 1e3


class TrialRejected(Exception):
    """Raised by an ``energy`` callable for a trial point it will not evaluate (outside the stable range)."""


class Diverged(Exception):
    """The energy or its gradient became non-finite where no backtracking is possible.

    Attributes:
        iteration: the iteration (0: the starting point).
        what: ``"energy"``, ``"gradient"`` or ``"geodesic"``.
    """

    def __init__(self, iteration: int, what: str) -> None:
        super().__init__(f"non-finite {what} at iteration {iteration}")
        self.iteration = iteration
        self.what = what


class OptimisationTrace:
    """What an optimiser did: energies, iterations, evaluations, rejected trials, convergence."""

    def __init__(self) -> None:
        self.history: list[float] = []
        self.iterations = 0
        self.evaluations = 0
        self.rejected = 0
        self.converged = False


def _evaluate(energy: Callable[[torch.Tensor], torch.Tensor], x: torch.Tensor, iteration: int):
    """``(loss, value)`` with ``x.grad`` filled; raises :class:`Diverged` on NaN / Inf."""
    loss = energy(x)
    value = float(loss.detach())
    if not math.isfinite(value):
        raise Diverged(iteration, "energy")
    loss.backward()
    if not all_finite(x.grad):
        raise Diverged(iteration, "gradient")
    return loss, value


def minimize_lbfgs(
    x: torch.Tensor,
    energy: Callable[[torch.Tensor], torch.Tensor],
    max_iter: int,
    tol: float,
    history_size: int = 10,
    chunk: int = 5,
    scale: float | None = None,
    geodesic_errors: tuple[type[BaseException], ...] = (),
    progress: bool = False,
    first_step: Callable[[torch.Tensor], float] | None = None,
) -> OptimisationTrace:
    """Minimise ``energy`` over the leaf tensor ``x`` (updated in place) with guarded L-BFGS.

    Args:
        x: leaf tensor with ``requires_grad``.
        energy: ``x -> scalar tensor``; may raise :class:`TrialRejected` or one of ``geodesic_errors``.
        max_iter: most L-BFGS iterations.
        tol: stop when ``chunk`` iterations lower the energy by less than ``chunk * tol`` times the starting
            energy.
        history_size: curvature pairs kept.
        chunk: iterations between convergence tests (each test costs one evaluation).
        scale: the energy unit of ``tol`` and of the barrier (> 0); None: the energy at the starting point.
        geodesic_errors: exceptions of ``energy`` that mean "this point does not integrate".
        progress: show a tqdm bar of the evaluations.
        first_step: ``grad -> t``, the length of the first iteration's first trial ``x - t grad`` (``grad`` the
            gradient of ``energy / scale`` at the start); None: torch's ``min(1, 1 / |grad|_1)``, which on a large
            unknown is tiny, so that the line search extrapolates through several trials first.

    Returns:
        :class:`OptimisationTrace` (``history`` holds the energy of every accepted-or-tried finite point).

    Raises:
        Diverged: the energy, its gradient or the geodesic is non-finite at the starting point.
    """
    trace = OptimisationTrace()
    # torch's own stopping tests compare |f_k - f_k-1|, |t d| and the slope g.d with one absolute
    # tolerance; the slope of a normalised energy on a large grid is far below any useful energy
    # tolerance (it ended the fine levels after one step), so they are kept for degenerate cases only
    # and convergence is tested here on the energy decrease over chunks of iterations.
    opt = torch.optim.LBFGS(
        [x],
        lr=1.0,
        max_iter=chunk,
        tolerance_grad=1e-12,
        tolerance_change=1e-12,
        history_size=history_size,
        line_search_fn="strong_wolfe",
    )
    fixed_scale = scale is not None and scale > 0
    scale = float(scale) if fixed_scale else 1.0
    bar = tqdm(disable=not progress, desc="LDDMM L-BFGS", leave=False)
    # torch's LBFGS.step starts by evaluating the current point, which the last line search evaluated already:
    # the last few evaluated points are kept (the accepted one is not always the last tried), so that a chunk
    # boundary costs no energy evaluation
    cache: list[tuple[torch.Tensor, torch.Tensor, torch.Tensor]] = []

    def closure() -> torch.Tensor:
        nonlocal scale
        opt.zero_grad()
        point = x.detach()
        for seen, loss, grad in cache:
            if torch.equal(seen, point):
                x.grad = grad.clone()
                return loss
        first = trace.evaluations == 0
        trace.evaluations += 1
        bar.update(1)
        try:
            loss, value = _evaluate(lambda y: energy(y) / scale, x, 0)
        except (TrialRejected, Diverged, *geodesic_errors) as err:
            if first:
                if isinstance(err, Diverged):
                    raise
                raise Diverged(0, "geodesic") from err
            trace.rejected += 1
            x.grad = torch.zeros_like(x)
            return torch.tensor(_BARRIER, dtype=x.dtype)
        if first and value > 0 and not fixed_scale:
            # Normalise to 1 at the start: tol is then relative and the barrier far above every iterate.
            scale = value
            x.grad.div_(value)
            value, loss = 1.0, loss / value
        trace.history.append(value * scale)
        bar.set_postfix(energy=f"{value * scale:.4g}")
        cache.append((point.clone(), loss.detach(), x.grad.clone()))
        del cache[:-3]
        return loss.detach()

    previous = None
    carried = 0  # iterations of the first chunk done by the first step
    if first_step is not None and x.numel() > 0 and max_iter > 0:
        with torch.enable_grad():  # as in opt.step
            closure()  # the starting point, kept: the step's own first evaluation of it is free
        t = float(first_step(x.grad))
        if math.isfinite(t) and t > 0:
            # torch's first trial is min(1, 1 / |g|_1) * lr along -g (|g|_1 over real and imaginary parts); every
            # later iteration's is lr (1)
            g = torch.view_as_real(x.grad) if x.grad.is_complex() else x.grad
            opt.param_groups[0].update(lr=t * max(1.0, float(g.abs().sum())), max_iter=1, max_eval=7)
            opt.step(closure)
            opt.param_groups[0]["lr"] = 1.0
            carried = int(opt.state[x].get("n_iter", 0))
            trace.iterations += carried
    while x.numel() > 0 and trace.iterations < max_iter:
        todo = min(max(1, chunk - carried), max_iter - trace.iterations)
        carried = 0
        opt.param_groups[0]["max_iter"] = todo
        opt.param_groups[0]["max_eval"] = 2 * todo + 5
        before = int(opt.state[x].get("n_iter", 0))
        # Each call first evaluates the current iterate: that value is the energy after the last chunk.
        current = float(opt.step(closure))
        done = int(opt.state[x].get("n_iter", 0)) - before
        if previous is not None and previous[0] - current <= tol * previous[1]:
            trace.converged = True
            break
        trace.iterations += done
        previous = (current, max(done, 1))
        if done < todo:  # torch's own tests fired: no further progress possible
            trace.converged = True
            break
    bar.close()
    return trace


def minimize_adam(
    x: torch.Tensor,
    energy: Callable[[torch.Tensor], torch.Tensor],
    max_iter: int,
    tol: float,
    lr: float,
    patience: int,
    geodesic_errors: tuple[type[BaseException], ...] = (),
    progress: bool = False,
) -> OptimisationTrace:
    """Minimise ``energy`` with Adam; stop after ``patience`` iterations without a ``tol`` improvement.

    Raises:
        Diverged: at the first non-finite energy, gradient or geodesic (with its iteration).
    """
    trace = OptimisationTrace()
    opt = torch.optim.Adam([x], lr=lr)
    best, since_best = float("inf"), 0
    bar = tqdm(range(max_iter if x.numel() > 0 else 0), desc="LDDMM Adam", disable=not progress, leave=False)
    try:
        for iteration in bar:
            opt.zero_grad()
            try:
                _, value = _evaluate(energy, x, iteration)
            except geodesic_errors as err:
                raise Diverged(iteration, "geodesic") from err
            opt.step()
            trace.evaluations += 1
            trace.iterations += 1
            trace.history.append(value)
            bar.set_postfix(energy=f"{value:.4g}")
            if len(trace.history) == 1 or value < best - tol * abs(best):
                best, since_best = value, 0
            else:
                since_best += 1
                if since_best >= patience:
                    trace.converged = True
                    break
    finally:
        bar.close()
    return trace
