"""The paper's solver: orthogonal matching pursuit over an oversampled DFT dictionary.

Bhandari et al. (Optics Letters 2014) solve their eq. 11,
``||z - Psi g'||^2 < eps0`` with ``||g'||_0 <= K``, by OMP (Pati, Rezaiifar &
Krishnaprasad, Asilomar 1993) over the N x L dictionary ``Psi_ml = exp(2j pi l m / L)``
with L = 62832.  This module is that method, batched over pixels:

* the correlations of the residual with all L atoms are one zero-padded length-L
  FFT per pixel (not a dense N x L product);
* the atom of largest ``|correlation|`` joins the support (all atoms have the same
  norm, so this is OMP's selection rule);
* the amplitudes on the support are refitted by least squares for all pixels at
  once, and a pixel stops when its residual is within the noise (eps0, see
  :mod:`mpitof.solver.order`) or after K atoms.

The depth of atom l is ``l / L`` times the unambiguous range.  The dictionary sits
on the nominal grid (the actual frequencies are not used), and once an atom is
chosen only the amplitudes are refitted, so leakage between nearby paths stays in
the estimate: the method's bias floor of several centimetres even without noise.
"""

from __future__ import annotations

import math

import numpy as np
import scipy.fft

from mpitof.solver.batch import Block
from mpitof.solver.model import SweepModel
from mpitof.solver.order import sigma2_from_residual, threshold_factor, within_noise_ahead
from mpitof.solver.result import BlockResult
from mpitof.solver.smallsolve import solve_hermitian

#: The paper's number of dictionary columns.
PAPER_COLUMNS = 62832
#: Pixels per FFT batch (an L = 62832 spectrum is 1 MB per pixel).
FFT_BATCH = 32


def solve_block(
    model: SweepModel,
    block: Block,
    max_components: int,
    *,
    sigma2: np.ndarray | None,
    false_alarm: float,
    columns: int = PAPER_COLUMNS,
    workers: int = 1,
) -> BlockResult:
    """Decompose one block of pixels by the paper's OMP.

    Parameters
    ----------
    model : SweepModel
    block : Block
        A pixels.
    max_components : int
        K, the largest support.
    sigma2 : (A,) float64 ndarray or None
        Noise power per sample; None judges each pixel's k atoms against the
        noise its (k+1)-atom fit leaves (see
        :func:`mpitof.solver.order.within_noise_ahead`).
    false_alarm : float
        False-alarm probability of the stopping rule.
    columns : int, optional
        L, the number of dictionary atoms (>= the grid span).
    workers : int, optional
        Threads of each FFT.

    Returns
    -------
    BlockResult
        ``theta`` on the dictionary grid, amplitudes of the model
        ``exp(1j theta nu)``, the Fisher-information Hessian at the estimate.
    """
    grid = model.grid
    size = block.size
    kmax = max_components
    span = grid.span
    root_w = np.sqrt(model.w2)[:, None]  # least-squares weights, whitened
    weight = (model.present[:, None] if block.weight is None else block.weight) * root_w
    zw = block.z * root_w
    m = np.arange(model.width)
    twiddle = np.exp((2j * math.pi / columns) * np.arange(columns))
    known = sigma2 is not None
    cap = np.minimum(kmax, (block.count - 1) // 2)

    out = BlockResult.empty(kmax, size)
    out.residual[:] = block.energy
    if known:
        out.sigma2[:] = sigma2
        thr = [sigma2 * threshold_factor(block.count, k, false_alarm) for k in range(kmax + 1)]
        active = (cap >= 1) & (block.energy > thr[0])
    else:
        active = (cap >= 1) & (block.energy > 0.0)
        out.sigma2[:] = sigma2_from_residual(block.energy, block.count, np.zeros(size))
    support = np.zeros((kmax, size), dtype=np.int64)
    resid = zw * root_w  # the FFT correlates sqrt(w2) * (whitened residual)
    idx = np.flatnonzero(active)
    for k in range(1, kmax + 1):
        if idx.size == 0:
            break
        support[k - 1, idx] = _best_atoms(resid[:span, idx], columns, workers)
        cols = support[:k, idx]  # (k, A)
        atoms = twiddle[(m[:, None, None] * cols[None, :, :]) % columns]  # (W, k, A)
        atoms *= weight[:, None, :] if block.weight is None else weight[:, None, idx]
        z = zw[:, idx]
        gram = np.einsum("wia,wja->ija", np.conj(atoms), atoms)
        rhs = np.einsum("wia,wa->ia", np.conj(atoms), z)
        coef = solve_hermitian(gram, rhs)
        fit = np.einsum("wka,ka->wa", atoms, coef)
        r = z - fit
        resid[:, idx] = r * root_w
        residual = np.einsum("wa,wa->a", r.real, r.real) + np.einsum("wa,wa->a", r.imag, r.imag)
        theta = (2.0 * math.pi / (columns * grid.step)) * cols.astype(np.float64)
        # exp(1j m phi) = exp(-1j n_min theta) exp(1j n theta): amplitude of the model.
        a = coef * np.exp(-1j * grid.first_index * theta)
        sub = block.take(idx)
        done = np.zeros(idx.size, dtype=bool)
        if not known:
            enough, s2_ahead = within_noise_ahead(
                out.residual[idx], residual, sub.count, k, false_alarm
            )
            # The on-grid fit leaks: its own residual holds more than the noise,
            # the next atom's takes most of that leakage out.
            out.sigma2[idx[enough]] = s2_ahead[enough]
            done |= enough
        fits = np.flatnonzero(~done)
        ev = model.evaluate(sub.take(fits), theta[:, fits])
        hess, _ = model.normal_equations(ev)
        out.store(
            idx[fits], theta[:, fits], a[:, fits], residual[fits], hess,
            np.ones(fits.size, dtype=bool),
        )
        if not known:
            out.sigma2[idx[fits]] = sigma2_from_residual(
                residual[fits], sub.count[fits], np.full(fits.size, k)
            )
        done |= cap[idx] <= k
        if known:
            done |= residual <= thr[k][idx]
        idx = idx[~done]
    if known:
        # The on-grid fit's own residual holds leakage: only a known noise level
        # judges it (with the noise unknown, misfit stays False for OMP).
        for k in range(kmax + 1):
            sel = out.count == k
            out.misfit[sel] = out.residual[sel] > thr[k][sel]
    return out


def _best_atoms(resid: np.ndarray, columns: int, workers: int) -> np.ndarray:
    """Index of the atom of largest |correlation| per pixel: (span, A) -> (A,)."""
    size = resid.shape[1]
    best = np.empty(size, dtype=np.int64)
    rows = np.ascontiguousarray(resid.T)
    for start in range(0, size, FFT_BATCH):
        part = rows[start : start + FFT_BATCH]
        spec = scipy.fft.fft(part, n=columns, axis=1, workers=workers)
        power = spec.real**2 + spec.imag**2
        best[start : start + part.shape[0]] = np.argmax(power, axis=1)
    return best
