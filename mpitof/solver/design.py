"""Experiment design: which frequencies tell most about the depths of given paths.

The Fisher information of the multi-path model (:mod:`mpitof.solver.crb`) is a
sum over frequencies: each frequency ``f`` adds ``2/sigma^2 Re(J_f^H J_f)`` with
``J_f`` the Jacobian's row at ``f``.  :func:`frequency_information` gives that
term for every candidate frequency separately, at the current estimate of each
pixel's paths, so the information of any set of frequencies is a sum of its
members' terms, and the depth uncertainty of a set costs one small matrix
inverse per pixel (:func:`depth_std_from_information`).  :func:`greedy_design`
adds, one at a time, the candidate that lowers the pixels' depth uncertainty
most: the expected Fisher information for depth, maximised greedily.

A response ``h(f)`` (a calibration's) scales each frequency's term by
``|h(f)|^2``: the contrast roll-off makes a high frequency worth less than its
``f^2`` alone says.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from mpitof.errors import SolverError
from mpitof.solver.crb import fisher_information
from mpitof.solver.harmonics import Harmonics

__all__ = ["depth_std_from_information", "design_depth_std", "frequency_information", "greedy_design"]


def frequency_information(
    frequency_hz: np.ndarray,
    depth_m: np.ndarray,
    amplitude: np.ndarray,
    noise_sigma: float | np.ndarray,
    *,
    harmonics: Harmonics | None = None,
    amplitudes: str = "complex",
    response: np.ndarray | None = None,
) -> NDArray[np.float64]:
    """Fisher information that each frequency alone adds, per pixel.

    Parameters
    ----------
    frequency_hz : (C,) array_like of float
        The candidate frequencies, Hz.
    depth_m, amplitude, noise_sigma, amplitudes
        As for :func:`mpitof.solver.crb.fisher_information`: (..., K) depths and
        amplitudes of each pixel's paths (a path of zero amplitude adds nothing),
        the noise per sample.
    harmonics : Harmonics, optional
        Harmonic orders and coefficients at the C candidates (C rows).
    response : (C,) array_like of complex, optional
        ``h(f)`` at the candidates: each term is scaled by ``|h(f)|^2``.
        None: 1 (raw phasors, no calibration).

    Returns
    -------
    info : (..., C, P, P) float64 ndarray
        The term of each candidate, in the parameter order of
        :func:`~mpitof.solver.crb.fisher_information` (P = 3K, or 2K for
        ``"physical"``).  Summing over any subset of the C axis gives that
        subset's Fisher information.

    Raises
    ------
    SolverError
        As :func:`~mpitof.solver.crb.fisher_information`, or if ``harmonics``
        or ``response`` does not have C rows.
    """
    f = np.asarray(frequency_hz, dtype=np.float64)
    if f.ndim != 1 or f.size == 0:
        raise SolverError(f"frequency_hz must be a non-empty 1-D array, got shape {f.shape}")
    scale = np.ones(f.size)
    if response is not None:
        h = np.asarray(response, dtype=np.complex128)
        if h.shape != f.shape:
            raise SolverError(f"response must have one value per frequency ({f.size}), got shape {h.shape}")
        scale = np.abs(h) ** 2
    if harmonics is not None and harmonics.frequency_count != f.size:
        raise SolverError(
            f"harmonics must have one row per frequency ({f.size}), got {harmonics.frequency_count}"
        )
    terms = []
    for i in range(f.size):
        one = None if harmonics is None else Harmonics(harmonics.orders, harmonics.coefficients[i : i + 1])
        fim = fisher_information(
            f[i : i + 1], depth_m, amplitude, noise_sigma, harmonics=one, amplitudes=amplitudes
        )
        terms.append(fim * scale[i])
    out: NDArray[np.float64] = np.stack(terms, axis=-3)
    return out


def depth_std_from_information(information: np.ndarray, present: np.ndarray) -> NDArray[np.float64]:
    """One-sigma depth bound of each path from a Fisher information matrix.

    Parameters
    ----------
    information : (..., P, P) array_like of float
        Fisher information in the parameter order of
        :func:`~mpitof.solver.crb.fisher_information` (depths first, then
        P / K - 1 amplitude parameters per path).
    present : (..., K) array_like of bool
        Which paths exist; the others' parameters are left out.

    Returns
    -------
    std : (..., K) float64 ndarray
        ``sqrt(diag(I^-1))`` of the depths, metres; inf for an absent path and
        for every path of a pixel whose information is singular (too few
        frequencies for its paths).
    """
    fim = np.asarray(information, dtype=np.float64)
    have = np.asarray(present, dtype=bool)
    k = have.shape[-1]
    n_par = fim.shape[-1]
    if fim.shape[-2:] != (n_par, n_par) or n_par % k or fim.shape[:-2] != have.shape[:-1]:
        raise SolverError(
            f"information must be (..., P, P) with P a multiple of K and present (..., K); "
            f"got {fim.shape} and {have.shape}"
        )
    gone = np.concatenate([~have] * (n_par // k), axis=-1)
    eye = np.eye(n_par)
    fim = np.where(~gone[..., :, None] & ~gone[..., None, :], fim, np.where(gone[..., :, None], eye, 0.0))
    diag = np.sqrt(np.abs(np.einsum("...ii->...i", fim)))
    ok = np.all(diag > 0.0, axis=-1)
    scale = np.where(diag > 0.0, diag, 1.0)
    norm = fim / (scale[..., :, None] * scale[..., None, :])
    safe = np.where(ok[..., None, None], norm, eye)
    # A unit-diagonal information matrix is singular (to working precision) where
    # its inverse's diagonal is huge: one inverse, with a tiny ridge so that an
    # exactly singular one stays finite, instead of a condition number (an SVD).
    try:
        inv = np.linalg.inv(safe + 1e-13 * eye)
    except np.linalg.LinAlgError:  # pragma: no cover - the ridge keeps every matrix invertible
        cond = np.linalg.cond(safe)
        ok &= np.isfinite(cond) & (cond < 1e12)
        inv = np.linalg.inv(np.where(ok[..., None, None], safe, eye))
    diag_inv = np.einsum("...ii->...i", inv)
    ok &= np.all(np.isfinite(diag_inv) & (diag_inv < 1e11), axis=-1)
    var = diag_inv[..., :k] / scale[..., :k] ** 2
    std = np.where(ok[..., None], np.sqrt(np.maximum(var, 0.0)), np.inf)
    out: NDArray[np.float64] = np.where(have, std, np.inf)
    return out


def design_depth_std(
    frequency_hz: np.ndarray,
    depth_m: np.ndarray,
    amplitude: np.ndarray,
    noise_sigma: float | np.ndarray,
    *,
    harmonics: Harmonics | None = None,
    amplitudes: str = "complex",
    response: np.ndarray | None = None,
) -> NDArray[np.float64]:
    """The depth bound of each path if every one of the frequencies were captured.

    Parameters
    ----------
    frequency_hz, depth_m, amplitude, noise_sigma, harmonics, amplitudes, response
        As for :func:`frequency_information`; a path is present where its
        amplitude is finite and non-zero (NaN amplitudes, as a decomposition
        reports absent paths, count as absent).

    Returns
    -------
    std : (..., K) float64 ndarray
        Metres; inf for absent paths and singular pixels.
    """
    f = np.asarray(frequency_hz, dtype=np.float64)
    amp = np.asarray(amplitude, dtype=np.complex128)
    present = np.isfinite(amp) & (amp != 0.0) & np.isfinite(np.asarray(depth_m, dtype=np.float64))
    if amplitudes == "physical":
        present &= amp.real != 0.0
    amp = np.where(present, amp, 0.0)
    depth = np.where(present, np.asarray(depth_m, dtype=np.float64), 0.0)
    weights = None if response is None else np.abs(np.asarray(response, dtype=np.complex128)) ** 2
    fim = fisher_information(
        f, depth, amp, noise_sigma, harmonics=harmonics, amplitudes=amplitudes, weights=weights
    )
    return depth_std_from_information(fim, present)


def _cost(std: np.ndarray, present: np.ndarray, target: float) -> NDArray[np.float64]:
    """Per pixel: how far its paths are from the target, ``sum_k max(var_k / t^2, 1) - 1``
    (0 once every path meets it; a singular pixel counts as far off)."""
    ratio = np.where(present, np.minimum(std / target, 1e6) ** 2, 1.0)
    out: NDArray[np.float64] = np.sum(np.maximum(ratio, 1.0) - 1.0, axis=-1)
    return out


def greedy_design(
    information: np.ndarray,
    base: np.ndarray,
    present: np.ndarray,
    target_depth_std_m: float,
    *,
    max_size: int,
    min_size: int = 1,
    margin: float = 1.0,
) -> tuple[list[int], NDArray[np.float64]]:
    """Choose candidates one at a time, each the one that most lowers the pixels' depth uncertainty.

    The cost of a set is, summed over the pixels, ``sum_k max(var_k / t^2, 1) - 1``
    with ``var_k`` the bound of path k from the base information plus the set's
    (``t = margin x target``): zero once every path meets ``t``, and dominated by
    the paths furthest from it.  Each step adds the candidate of lowest cost;
    the design stops once the cost is zero (every pixel predicted to meet the
    target) and at least ``min_size`` are chosen, or at ``max_size``.  Between
    candidates of equal cost (all pixels already predicted to meet the target)
    the one of most information wins.

    Parameters
    ----------
    information : (N, C, P, P) array_like of float
        Each candidate's term per pixel (:func:`frequency_information`).
    base : (N, P, P) array_like of float
        The information the pixels already have (the frequencies captured).
    present : (N, K) array_like of bool
        Which paths each pixel has.
    target_depth_std_m : float
        The target, metres (> 0).
    max_size, min_size : int
        Most and fewest candidates to choose.
    margin : float, optional
        Aim at ``margin x target`` (below 1: a safety margin for estimates
        that are themselves uncertain).

    Returns
    -------
    chosen : list of int
        Positions on the C axis, in the order chosen.
    std : (N, K) float64 ndarray
        The predicted depth bound of every path with the chosen set.
    """
    info = np.asarray(information, dtype=np.float64)
    total = np.array(base, dtype=np.float64)
    have = np.asarray(present, dtype=bool)
    if not target_depth_std_m > 0:
        raise SolverError(f"the target depth std must be > 0, got {target_depth_std_m!r}")
    t = float(target_depth_std_m) * float(margin)
    n_cand = info.shape[1]
    chosen: list[int] = []
    std = depth_std_from_information(total, have)
    while len(chosen) < min(int(max_size), n_cand):
        if len(chosen) >= int(min_size) and not np.any(_cost(std, have, t) > 0):
            break
        left = [c for c in range(n_cand) if c not in chosen]
        trial = total[:, None] + info[:, left]  # (N, L, P, P)
        trial_std = depth_std_from_information(trial, np.broadcast_to(have[:, None], trial.shape[:2] + have.shape[-1:]))
        cost = _cost(trial_std, have[:, None], t).sum(axis=0)  # (L,)
        # Ties (every pixel predicted to meet the target already): the most information.
        spare = np.where(have[:, None], np.minimum(trial_std / t, 1e6) ** 2, 0.0).sum(axis=(0, 2))
        cost = cost + 1e-9 * spare
        best = int(np.argmin(cost))
        chosen.append(left[best])
        total = total + info[:, left[best]]
        std = trial_std[:, best]
    return chosen, std
