"""The default decomposition: greedy FFT detection plus joint off-grid refinement,
stopping per pixel as soon as the residual is within the noise.

For each block of pixels, stage k (k = 1 .. K):

1. the strongest path left in the residual of the (k-1)-path fit is found by a
   zero-padded FFT on the nominal grid (:mod:`mpitof.solver.detect`);
2. all k paths are refined jointly, off the grid and with the actual
   frequencies, by variable projection (:mod:`mpitof.solver.refine`; a path near
   either end of the range is also fitted at its alias, and the lower residual
   wins).  A pixel
   whose residual the Gauss-Newton model predicts to stay well above the noise
   leaves the stage at once (it needs another path, not more steps);
3. a pixel whose residual is slightly above the noise may sit in a local optimum:
   each of its paths is re-detected against the others (cyclic re-detection) and
   the best fit kept;
4. a pixel whose residual is within the noise (:mod:`mpitof.solver.order`; with
   the noise level unknown, whose residual is white) stops with k paths and
   leaves the active set; the others go on to stage k + 1,
   regrouped into full chunks so that later stages work on dense batches.

This is Newtonized orthogonal matching pursuit (Mamandipoor, Ramasamy & Madhow,
IEEE Trans. Signal Process. 64(19), 2016: greedy detection on an oversampled FFT,
Newton refinement, cyclic re-detection, a noise-based stopping rule) with a full
joint variable-projection refinement (Golub & Pereyra, SIAM J. Numer. Anal. 10,
1973; Kaufman, BIT 15, 1975) in place of its per-path Newton steps.  At moderate
SNR it reaches the Cramer-Rao bound of the off-grid model (Stoica & Nehorai, IEEE
Trans. ASSP 37(5), 1989), which the on-grid OMP of the paper cannot.

Two paths that the fit drives onto each other (closer than
``MERGE_RAYLEIGH`` Rayleigh widths, or cancelling each other) are not resolvable
from the data: the weaker is dropped, the pixel is refitted with one path fewer and
flagged ``merged`` (the data asked for the path: it was not within the noise).
With physical amplitudes a path that the non-negative fit switches off (zero
amplitude) is dropped the same way, without the flag.
"""

from __future__ import annotations

from collections.abc import Callable
from concurrent.futures import Executor

import numpy as np
from numpy.typing import NDArray

from mpitof.solver.batch import Block
from mpitof.solver.detect import fft_length, peak_power, strongest_peak
from mpitof.solver.model import SweepModel
from mpitof.solver.order import sigma2_from_residual, threshold_factor, whiteness_threshold
from mpitof.solver.refine import Refined, concat_refined, refine
from mpitof.solver.result import BlockResult

#: Paths closer than this many Rayleigh widths are merged.
MERGE_RAYLEIGH = 0.1
#: Paths whose amplitudes cancel (N sum |a|^2 > this * ||E a||^2) are merged.
CANCELLATION = 10.0
#: A pixel whose residual is this many times its threshold leaves a stage early.
EXIT_FACTOR = 2.0
#: Iterations of a stage before a pixel may leave it early.
MIN_ITER_BEFORE_EXIT = 0
#: Pixels with a residual between eps0 and this many times eps0 get the cyclic
#: re-detection (far above it, a path is missing or the model does not fit, as
#: with an uncalibrated system response: re-detection would not help).
POLISH_BAND = 4.0


#: Pixels per work chunk: the unit of vectorised work (cache-sized) and of threads.
CHUNK_PIXELS = 1024


def solve_block(
    model: SweepModel,
    block: Block,
    max_components: int,
    *,
    sigma2: np.ndarray | None,
    false_alarm: float,
    max_iter: int,
    pool: Executor | None = None,
    chunk_pixels: int = CHUNK_PIXELS,
) -> BlockResult:
    """Decompose one block of pixels by the default method.

    Parameters
    ----------
    model : SweepModel
    block : Block
        A pixels.
    max_components : int
        K.
    sigma2 : (A,) float64 ndarray or None
        Noise power ``E|n|^2`` per sample; None stops a pixel at k paths once
        its k-path residual is white (:func:`mpitof.solver.order.whiteness_threshold`)
        and reports the noise that residual holds, so no pixel fits more paths
        than it reports.
    false_alarm : float
        False-alarm probability of the stopping rule.
    max_iter : int
        Iteration cap of each refinement.
    pool : concurrent.futures.Executor, optional
        Runs the chunks of each stage in parallel.
    chunk_pixels : int, optional
        Pixels per chunk.  The pixels left after each stage are regrouped into
        full chunks, so later stages work on dense batches.

    Returns
    -------
    BlockResult
        ``merged`` is set exactly where the returned fit is the refit after a
        collapsed path was dropped and the data asked for that path.
    """
    size = block.size
    kmax = max_components
    out = BlockResult.empty(kmax, size)
    out.residual[:] = block.energy
    # Most paths a pixel can hold with its samples (2k + 1 <= N).
    cap = np.minimum(kmax, (block.count - 1) // 2)
    # Residual energy within the noise, per stage k = 0 .. K (noise level known).
    thr: list[NDArray[np.float64]] = []
    if sigma2 is not None:
        out.sigma2[:] = sigma2
        thr = [sigma2 * threshold_factor(block.count, k, false_alarm) for k in range(kmax + 1)]
        active = (cap >= 1) & (block.energy > thr[0])
    else:
        out.sigma2[:] = sigma2_from_residual(block.energy, block.count, np.zeros(size))
        active = (cap >= 1) & (block.energy > 0.0)
        lit = np.flatnonzero(active)
        # Dark: the sweep itself is white.
        dark = _white(model, block.take(lit), None, None, block.energy[lit], false_alarm)
        active[lit[dark]] = False
    idx = np.flatnonzero(active)
    stopped_white = np.zeros(size, dtype=bool)
    theta_prev = np.zeros((0, idx.size))
    a_prev = np.zeros((0, idx.size), dtype=np.complex128)
    for k in range(1, kmax + 1):
        if idx.size == 0:
            break
        sub = block.take(idx)
        s2 = None if sigma2 is None else sigma2[idx]
        exit_above = None
        if sigma2 is not None and k < kmax:
            # A pixel at its cap cannot take another path: let it converge.
            exit_above = np.where(cap[idx] > k, EXIT_FACTOR * thr[k][idx], np.inf)

        def task(
            part: slice,
            sub: Block = sub,
            s2: NDArray[np.float64] | None = s2,
            exit_above: NDArray[np.float64] | None = exit_above,
            tp: NDArray[np.float64] = theta_prev,
            ap: NDArray[np.complex128] = a_prev,
        ) -> Refined:
            return _detect_and_refine(
                model,
                sub.take(part),
                tp[:, part],
                ap[:, part],
                sigma2=None if s2 is None else s2[part],
                exit_above=None if exit_above is None else exit_above[part],
                max_iter=max_iter,
            )

        ref = concat_refined(_map_chunks(task, idx.size, chunk_pixels, pool))
        if sigma2 is not None:
            # A residual a little above the noise may be a local optimum, not a
            # missing path: re-detect each path against the others (cyclic
            # re-detection) before concluding.
            suspect = (ref.residual > thr[k][idx]) & (ref.residual < POLISH_BAND * thr[k][idx])
            if suspect.any():
                sel = np.flatnonzero(suspect)
                p_block, p_ref, p_s2 = sub.take(sel), ref.take(sel), sigma2[idx[sel]]

                def polish(
                    part: slice, pb: Block = p_block, pr: Refined = p_ref, ps: NDArray[np.float64] = p_s2
                ) -> Refined:
                    return _polish(model, pb.take(part), pr.take(part), ps[part], max_iter)

                better = concat_refined(_map_chunks(polish, sel.size, chunk_pixels, pool))
                ref = ref.put(sel, better)
        done = np.zeros(idx.size, dtype=bool)
        degenerate = np.zeros(idx.size, dtype=bool)
        if k > 1:
            degenerate = _degenerate(model, ref.theta, ref.a, sub, ref.residual)
        if degenerate.any():
            sel = np.flatnonzero(degenerate)
            fix = _drop_weakest(model, ref.theta[:, sel], ref.a[:, sel])
            fix_block = sub.take(sel)
            fix_s2 = None if sigma2 is None else sigma2[idx[sel]]

            def refit(
                part: slice,
                fb: Block = fix_block,
                fx: NDArray[np.float64] = fix,
                fs: NDArray[np.float64] | None = fix_s2,
            ) -> Refined:
                return refine(
                    model, fb.take(part), fx[:, part],
                    sigma2=None if fs is None else fs[part], max_iter=max_iter,
                )

            ref2 = concat_refined(_map_chunks(refit, sel.size, chunk_pixels, pool))
            where = idx[sel]
            out.store(where, ref2.theta, ref2.a, ref2.residual, ref2.hessian, ref2.converged)
            # A path switched off (zero amplitude) was not asked for by the data.
            out.merged[where] = ~np.any(ref.a[:, sel] == 0.0, axis=0)
            if sigma2 is None:
                out.sigma2[where] = sigma2_from_residual(
                    ref2.residual, fix_block.count, np.full(sel.size, k - 1)
                )
            done |= degenerate
        fits = np.flatnonzero(~done)
        out.store(
            idx[fits], ref.theta[:, fits], ref.a[:, fits], ref.residual[fits],
            ref.hessian[:, :, fits], ref.converged[fits],
        )
        if sigma2 is None:
            out.sigma2[idx[fits]] = sigma2_from_residual(
                ref.residual[fits], sub.count[fits], np.full(fits.size, k)
            )
        done |= cap[idx] <= k
        if sigma2 is not None:
            done |= ref.residual <= thr[k][idx]
        else:
            open_ = np.flatnonzero(~done)
            white = _white(
                model, sub.take(open_), ref.theta[:, open_], ref.a[:, open_],
                ref.residual[open_], false_alarm,
            )
            done[open_[white]] = True
            stopped_white[idx[open_[white]]] = True
        keep = ~done
        idx = idx[keep]
        theta_prev = ref.theta[:, keep]
        a_prev = ref.a[:, keep]
    _flag_misfits(model, block, out, thr, stopped_white, false_alarm)
    return out


def _flag_misfits(
    model: SweepModel,
    block: Block,
    out: BlockResult,
    thr: list[NDArray[np.float64]],
    stopped_white: np.ndarray,
    false_alarm: float,
) -> None:
    """``out.misfit``: the reported fit is above the noise (its threshold, or,
    with the noise unknown, its residual is not white)."""
    for k in range(out.theta.shape[0] + 1):
        sel = np.flatnonzero(out.count == k)
        if sel.size == 0:
            continue
        if thr:
            out.misfit[sel] = out.residual[sel] > thr[k][sel]
        elif k > 0:
            sel = sel[~stopped_white[sel]]
            if sel.size:
                white = _white(
                    model, block.take(sel), out.theta[:k, sel], out.a[:k, sel],
                    out.residual[sel], false_alarm,
                )
                out.misfit[sel] = ~white


def _detect_and_refine(
    model: SweepModel,
    block: Block,
    theta_prev: np.ndarray,
    a_prev: np.ndarray,
    *,
    sigma2: np.ndarray | None,
    exit_above: np.ndarray | None,
    max_iter: int,
) -> Refined:
    """One stage for one chunk: add the strongest residual path, refine all."""
    resid = model.nominal_residual(block, theta_prev, a_prev)
    if model.weighted:
        resid = resid * model.w2[:, None]
    new = strongest_peak(model, resid)
    theta0 = np.vstack([theta_prev, new[None, :]])
    return refine(
        model,
        block,
        theta0,
        sigma2=sigma2,
        max_iter=max_iter,
        exit_above=exit_above,
        min_iter_before_exit=MIN_ITER_BEFORE_EXIT,
    )


def _white(
    model: SweepModel,
    block: Block,
    theta: np.ndarray | None,
    a: np.ndarray | None,
    residual: np.ndarray,
    false_alarm: float,
) -> np.ndarray:
    """Pixels whose residual (of the exact model with ``theta``, ``a``; energy
    ``residual``) is white noise."""
    if block.size == 0:
        return np.zeros(0, dtype=bool)
    if theta is None or a is None or theta.shape[0] == 0:
        paths = 0
        resid = block.z
    else:
        paths = theta.shape[0]
        resid = model.residual_vectors(block, theta, a)
    energy = np.maximum(residual, 0.0)
    if model.weighted:
        resid = resid * np.sqrt(model.w2)[:, None]
    peak = peak_power(model, resid) / np.maximum(block.count, 1)
    s2 = sigma2_from_residual(energy, block.count, np.full(block.size, paths))
    u = whiteness_threshold(block.count, paths, fft_length(model.grid.span), false_alarm)
    white: NDArray[np.bool_] = peak <= u * s2
    return white


def _polish(
    model: SweepModel, block: Block, ref: Refined, sigma2: np.ndarray, max_iter: int
) -> Refined:
    """Cyclic re-detection: move each path in turn to the strongest peak of the
    residual left by the others, refine all jointly, keep what lowers the residual."""
    best = ref
    k = ref.theta.shape[0]
    for i in range(k):
        others = [j for j in range(k) if j != i]
        resid = model.nominal_residual(block, best.theta[others], best.a[others])
        if model.weighted:
            resid = resid * model.w2[:, None]
        theta0 = best.theta.copy()
        theta0[i] = strongest_peak(model, resid)
        trial = refine(model, block, theta0, sigma2=sigma2, max_iter=max_iter)
        gain = trial.residual < best.residual
        if k > 1:
            gain &= ~_degenerate(model, trial.theta, trial.a, block, trial.residual)
        if gain.any():
            best = best.put(np.flatnonzero(gain), trial.take(np.flatnonzero(gain)))
    return best


def _map_chunks(
    fn: Callable[[slice], Refined], size: int, chunk: int, pool: Executor | None
) -> list[Refined]:
    """``fn`` over consecutive slices of ``range(size)``, in order."""
    parts = [slice(s, min(s + chunk, size)) for s in range(0, size, chunk)]
    if pool is None or len(parts) < 2:
        return [fn(p) for p in parts]
    return list(pool.map(fn, parts))


def _degenerate(
    model: SweepModel, theta: np.ndarray, a: np.ndarray, block: Block, residual: np.ndarray
) -> np.ndarray:
    """Pixels whose fitted paths collapse onto each other or cancel."""
    k = theta.shape[0]
    period = model.grid.theta_period
    rayleigh = period / model.grid.span
    ii, jj = np.triu_indices(k, 1)
    d = np.mod(theta[ii] - theta[jj], period)
    sep = np.min(np.minimum(d, period - d), axis=0)
    close = sep < MERGE_RAYLEIGH * rayleigh
    fitted = np.maximum(block.energy - residual, 0.0)
    power = block.diag[0] * np.sum(np.abs(a) ** 2, axis=0)
    cancel = power > CANCELLATION * fitted
    out: NDArray[np.bool_] = close | cancel
    if getattr(model, "physical", False):
        out |= np.any(a == 0.0, axis=0)  # a path the non-negative fit switched off
    return out


def _drop_weakest(model: SweepModel, theta: np.ndarray, a: np.ndarray) -> np.ndarray:
    """Remove, per pixel, the weaker path of the closest pair: (k, A) -> (k-1, A)."""
    k, size = theta.shape
    period = model.grid.theta_period
    ii, jj = np.triu_indices(k, 1)
    d = np.mod(theta[ii] - theta[jj], period)
    pair = np.argmin(np.minimum(d, period - d), axis=0)
    cols = np.arange(size)
    first, second = ii[pair], jj[pair]
    weaker = np.where(np.abs(a[first, cols]) < np.abs(a[second, cols]), first, second)
    zero = a == 0.0
    weaker = np.where(zero.any(axis=0), np.argmax(zero, axis=0), weaker)
    keep = np.ones((k, size), dtype=bool)
    keep[weaker, cols] = False
    kept: NDArray[np.float64] = theta.T[keep.T].reshape(size, k - 1).T
    return kept
