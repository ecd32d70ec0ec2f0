"""Joint off-grid refinement of all components: variable projection with
Levenberg-Marquardt steps, batched over pixels, with active-set compaction.

For fixed phases ``theta`` the amplitudes are linear and solved exactly (variable
projection, Golub & Pereyra 1973); the phases take Gauss-Newton steps with
Kaufman's (1975) Jacobian, damped Levenberg-Marquardt style so that a step is only
taken when it lowers the residual energy.  A pixel leaves the active set as soon
as its step falls below a small fraction of its own Cramer-Rao standard deviation,
so later iterations only work on the pixels that still move.

The actual frequencies are not exact multiples of one frequency, so a phase and
its shift by the grid's period (:attr:`FrequencyGrid.theta_period`) are two
slightly different models, and a fit started from the FFT can settle on the
wrong one: a path at 0.3 m refined to the alias one period up fits 10 mm off
with a residual far above the noise.  After the iterations every path that lies
outside ``[0, P)`` or within ``ALIAS_MARGIN_RAYLEIGH`` of its ends is moved by one
period towards the other end and refined again; the fit with the lower residual
under the exact model is kept.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mpitof.solver.batch import Block, PixelIndex
from mpitof.solver.model import SweepModel
from mpitof.solver.smallsolve import solve_hermitian

#: Largest step per iteration, in Rayleigh widths of theta.
MAX_STEP_RAYLEIGH = 0.5
#: A pixel has converged when every step is below this fraction of its theta std...
STEP_STD_FRACTION = 0.05
#: ...or below this absolute value, radians (noise-free data).
STEP_ABS_TOL = 1e-10
#: A pixel leaves early only if the predicted reduction is below this fraction of
#: its residual (see ``exit_above``).
EXIT_PREDICTED_FRACTION = 0.25
#: A pixel stops refining once N sum |a|^2 exceeds this times its energy.
WILD_AMPLITUDE = 1e12
#: Paths this close to the ends of [0, P) (in Rayleigh widths) get their alias tried.
ALIAS_MARGIN_RAYLEIGH = 0.05
_LAMBDA_START = 1e-3
_LAMBDA_MIN = 1e-9
_LAMBDA_GIVE_UP = 1e8
#: Bound on the entries of a solve for a step (radians; any step is then
#: capped to MAX_STEP_RAYLEIGH): keeps a singular system's solve finite.
_STEP_LIMIT = 1e150
#: Below this fraction of the pixel's energy the residual ``||z||^2 - b^H a``
#: has lost most of its digits to cancellation: it is summed directly.
RESIDUAL_RECOMPUTE = 1e-6


@dataclass(frozen=True, eq=False)
class Refined:
    """Outcome of :func:`refine` for A pixels and K components.

    Attributes
    ----------
    theta : (K, A) float64 ndarray
        Refined phases per unit index (not wrapped).
    a : (K, A) complex128 ndarray
        Least-squares complex amplitudes at ``theta``.
    residual : (A,) float64 ndarray
        Residual energy at ``theta``.
    hessian : (K, K, A) float64 ndarray
        ``Re(D^H (I - P) D)`` at ``theta``: the Fisher information in theta times
        ``sigma^2 / 2``.
    gram : (K, K, A) complex128 ndarray
        ``E^H E`` at ``theta`` (over the samples used).
    iterations : (A,) int64 ndarray
        Iterations each pixel took.
    converged : (A,) bool ndarray
        False if the pixel hit ``max_iter`` or left early through ``exit_above``.
    history : list of (A,) float64 ndarray, or None
        Residual energy after each iteration (NaN once a pixel has left), if asked.
    """

    theta: np.ndarray
    a: np.ndarray
    residual: np.ndarray
    hessian: np.ndarray
    gram: np.ndarray
    iterations: np.ndarray
    converged: np.ndarray
    history: list[np.ndarray] | None

    def take(self, index: PixelIndex) -> Refined:
        """The result for pixels ``index`` (history dropped)."""
        return Refined(
            theta=self.theta[:, index],
            a=self.a[:, index],
            residual=self.residual[index],
            hessian=self.hessian[..., index],
            gram=self.gram[..., index],
            iterations=self.iterations[index],
            converged=self.converged[index],
            history=None,
        )

    def put(self, index: np.ndarray, other: Refined) -> Refined:
        """A copy with pixels ``index`` replaced by ``other`` (history dropped)."""
        out = {}
        for name in ("theta", "a", "residual", "hessian", "gram", "iterations", "converged"):
            arr = getattr(self, name).copy()
            arr[..., index] = getattr(other, name)
            out[name] = arr
        return Refined(history=None, **out)


def refine(
    model: SweepModel,
    block: Block,
    theta0: np.ndarray,
    *,
    sigma2: np.ndarray | None = None,
    max_iter: int = 30,
    exit_above: np.ndarray | None = None,
    min_iter_before_exit: int = 0,
    record_history: bool = False,
    aliases: bool = True,
) -> Refined:
    """Refine K components jointly for every pixel of a block.

    Parameters
    ----------
    model : SweepModel
    block : Block
        A pixels.
    theta0 : (K, A) float64 ndarray
        Starting phases.
    sigma2 : (A,) float64 ndarray, optional
        Noise power ``E|n|^2`` per sample, used for the convergence test: a pixel
        ends when its next step would be below 5 % of its theta standard deviation
        (that step is not taken).  Without it the residual per sample stands in.
    max_iter : int, optional
        Iteration cap.
    exit_above : (A,) float64 ndarray, optional
        After ``min_iter_before_exit`` iterations (default 0), a pixel leaves unconverged when
        its residual minus the reduction the Gauss-Newton model predicts for the
        next step is above this, and that reduction is under a quarter of the
        residual: it needs more components, not more steps.
    record_history : bool, optional
        Keep the residual energy of every pixel after every iteration.
    aliases : bool, optional
        Try the alias one period away of every path near the ends of ``[0, P)``
        and keep the better fit (default True; a no-op on an exact grid).

    Returns
    -------
    Refined

    Notes
    -----
    Each iteration solves ``(H + lambda diag(H)) step = g`` with ``H``, ``g`` from
    :meth:`SweepModel.normal_equations`, caps the step at half a Rayleigh width,
    and accepts it only if the residual energy does not grow; ``lambda`` shrinks
    five-fold after an accepted step and grows ten-fold after a rejected one.  The
    residual energy is therefore non-increasing from one iteration to the next,
    and the alias check only replaces a fit by one with a lower residual.
    """
    k, total = theta0.shape
    max_step = MAX_STEP_RAYLEIGH * model.grid.theta_period / model.grid.span
    out_theta = np.array(theta0, dtype=np.float64, copy=True)
    out_a = np.zeros((k, total), dtype=np.complex128)
    out_res = np.zeros(total)
    out_h = np.zeros((k, k, total))
    out_gram = np.zeros((k, k, total), dtype=np.complex128)
    out_iter = np.zeros(total, dtype=np.int64)
    out_conv = np.zeros(total, dtype=bool)
    # Pixels that left through ``exit_above``: their caller adds a path and refits.
    out_exit = np.zeros(total, dtype=bool)
    history: list[np.ndarray] | None = [] if record_history else None

    idx = np.arange(total)
    sub = block
    ev = model.evaluate(sub, out_theta)
    hess, grad = model.normal_equations(ev)
    lam = np.full(total, _LAMBDA_START)
    noise = None if sigma2 is None else np.asarray(sigma2, dtype=np.float64)
    exit_lim = None if exit_above is None else np.asarray(exit_above, dtype=np.float64)

    def finish(sel: np.ndarray, conv: np.ndarray, it: int) -> None:
        where = idx[sel]
        out_theta[:, where] = ev.theta[:, sel]
        out_a[:, where] = ev.a[:, sel]
        out_res[where] = ev.residual[sel]
        out_h[:, :, where] = hess[:, :, sel]
        out_gram[:, :, where] = ev.gram[0][:, :, sel]
        out_iter[where] = it
        out_conv[where] = conv[sel]

    def compact(keep: np.ndarray) -> None:
        nonlocal idx, sub, ev, hess, grad, lam
        idx, sub, ev = idx[keep], sub.take(keep), ev.take(keep)
        hess, grad, lam = hess[:, :, keep], grad[:, keep], lam[keep]

    for it in range(1, max_iter + 1):
        diag = np.stack([hess[i, i] for i in range(k)])  # (K, A)
        floor = 1e-12 * np.max(np.abs(diag), axis=0) + 1e-300
        damped = hess.copy()
        for i in range(k):
            damped[i, i] += lam * np.maximum(np.abs(diag[i]), floor)
        # With as many paths as the samples allow the system can be singular to
        # working precision: the solve is held finite (a step is capped below
        # and only taken if it lowers the residual), and a pixel whose step is
        # still not finite (non-finite normal equations) stops (see ``wild``).
        step = solve_hermitian(damped, grad, limit=_STEP_LIMIT)
        lost = ~np.all(np.isfinite(step), axis=0)
        step[:, lost] = 0.0
        big = np.max(np.abs(step), axis=0)
        scale = np.minimum(1.0, max_step / np.maximum(big, np.finfo(np.float64).tiny))
        step *= scale
        # Converged: the next step is small against the pixel's own theta std,
        # so it is not worth an evaluation.
        if noise is None:
            s2 = np.maximum(ev.residual, 0.0) / np.maximum(sub.count, 1)
        else:
            s2 = noise[idx]
        std = np.sqrt(0.5 * s2) / np.sqrt(np.maximum(np.abs(diag), np.finfo(np.float64).tiny))
        tol = np.maximum(STEP_STD_FRACTION * std, STEP_ABS_TOL)
        conv = np.all(np.abs(step) <= tol, axis=0) | (lam > _LAMBDA_GIVE_UP)
        leave = conv.copy()
        # Paths that cancel each other with amplitudes far beyond the data (an
        # over-fit with more paths than the pixel holds) only grow from here: stop
        # them before their normal equations leave the float range; the caller
        # sees the cancellation and drops a path.
        wild = lost | ~np.all(np.isfinite(diag), axis=0) | (
            np.sum(np.abs(ev.a) ** 2, axis=0) * np.maximum(sub.count, 1)
            > WILD_AMPLITUDE * np.maximum(sub.energy, np.finfo(np.float64).tiny)
        )
        leave |= wild
        if exit_lim is not None and it - 1 >= min_iter_before_exit:
            # Reduction the Gauss-Newton model predicts for this step; if even
            # that leaves the residual above the limit, more paths are needed.
            h_step = np.einsum("ija,ja->ia", hess, step)
            predicted = np.sum(step * (2.0 * grad - h_step), axis=0)
            # Far from a minimum the quadratic model under-predicts: only trust it
            # when it promises little.
            exits = (ev.residual - predicted > exit_lim[idx]) & (
                predicted < EXIT_PREDICTED_FRACTION * ev.residual
            )
            out_exit[idx[exits & ~leave]] = True
            leave |= exits
        if np.any(leave):
            finish(leave, conv, it - 1)
            keep = ~leave
            if not np.any(keep):
                break
            compact(keep)
            step = step[:, keep]
        trial = model.evaluate(sub, ev.theta + step)
        accept = np.isfinite(trial.residual) & (trial.residual <= ev.residual)
        if np.all(accept):
            ev = trial
            hess, grad = model.normal_equations(ev)
        elif np.any(accept):
            t_h, t_g = model.normal_equations(trial)
            ev = trial.where(accept, ev)
            hess = np.where(accept[None, None, :], t_h, hess)
            grad = np.where(accept[None, :], t_g, grad)
        lam = np.where(accept, np.maximum(lam / 5.0, _LAMBDA_MIN), lam * 10.0)
        if history is not None:
            row = np.full(total, np.nan)
            row[idx] = ev.residual
            history.append(row)
    else:
        # Iteration cap: the pixels still active end unconverged.
        finish(np.ones(idx.size, dtype=bool), np.zeros(idx.size, dtype=bool), max_iter)
    result = Refined(
        theta=out_theta,
        a=out_a,
        residual=_exact_residual(model, block, out_theta, out_a, out_res),
        hessian=out_h,
        gram=out_gram,
        iterations=out_iter,
        converged=out_conv,
        history=history,
    )
    if aliases and not model.grid.exact_aliases:
        # A fit that left for want of a path may leave its alias trial the same
        # way, rather than iterate a model known to be short of a path.
        early = None
        if exit_lim is not None and out_exit.any():
            early = (np.where(out_exit, exit_lim, np.inf), min_iter_before_exit)
        result = _settle_aliases(model, block, result, noise, max_iter, early=early)
    return result


def _exact_residual(
    model: SweepModel, block: Block, theta: np.ndarray, a: np.ndarray, residual: np.ndarray
) -> np.ndarray:
    """``residual`` with the pixels whose value is within ``RESIDUAL_RECOMPUTE`` of
    their energy summed directly as ``sum w2 |z - E a|^2``.

    The fit's residual is the difference ``||z||^2 - b^H a``, exact to about
    1e-16 of the energy: at a high SNR (noise 1e-9 of the signal) that is
    rounding, even negative, and a noise level estimated from it would be 0.
    """
    low = np.flatnonzero(residual < RESIDUAL_RECOMPUTE * block.energy)
    if low.size == 0:
        return residual
    r = model.residual_vectors(block.take(low), theta[:, low], a[:, low])
    out = residual.copy()
    out[low] = np.einsum("wa,wa,w->a", r.real, r.real, model.w2) + np.einsum(
        "wa,wa,w->a", r.imag, r.imag, model.w2
    )
    return out


def _settle_aliases(
    model: SweepModel,
    block: Block,
    ref: Refined,
    sigma2: np.ndarray | None,
    max_iter: int,
    *,
    early: tuple[np.ndarray, int] | None = None,
) -> Refined:
    """Per path near the ends of [0, P): refine its alias one period away, keep the
    lower residual.  ``early`` is ``(exit_above, min_iter_before_exit)`` for the
    trials (inf where a pixel must converge)."""
    grid = model.grid
    period = grid.theta_period
    margin = ALIAS_MARGIN_RAYLEIGH * period / grid.span
    best = ref
    for i in range(ref.theta.shape[0]):
        th = best.theta[i]
        up = th < margin
        down = th >= period - margin
        sel = np.flatnonzero(up | down)
        if sel.size == 0:
            continue
        theta0 = best.theta[:, sel].copy()
        theta0[i] += np.where(up[sel], period, -period)
        trial = refine(
            model,
            block.take(sel),
            theta0,
            sigma2=None if sigma2 is None else sigma2[sel],
            max_iter=max_iter,
            aliases=False,
            exit_above=None if early is None else early[0][sel],
            min_iter_before_exit=0 if early is None else early[1],
        )
        gain = np.flatnonzero(trial.residual < best.residual[sel])
        if gain.size:
            best = best.put(sel[gain], trial.take(gain))
    if best is ref:
        return ref
    return Refined(
        theta=best.theta,
        a=best.a,
        residual=best.residual,
        hessian=best.hessian,
        gram=best.gram,
        iterations=best.iterations,
        converged=best.converged,
        history=ref.history,
    )


def concat_refined(parts: list[Refined]) -> Refined:
    """Join the results of consecutive pixel chunks (histories are dropped)."""
    if len(parts) == 1:
        return parts[0]
    return Refined(
        theta=np.concatenate([p.theta for p in parts], axis=-1),
        a=np.concatenate([p.a for p in parts], axis=-1),
        residual=np.concatenate([p.residual for p in parts]),
        hessian=np.concatenate([p.hessian for p in parts], axis=-1),
        gram=np.concatenate([p.gram for p in parts], axis=-1),
        iterations=np.concatenate([p.iterations for p in parts]),
        converged=np.concatenate([p.converged for p in parts]),
        history=None,
    )
