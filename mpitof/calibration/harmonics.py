"""Separating the correlation's folded orders by their rotation under a phase shift.

Shifting the illumination by ``phi`` turns harmonic ``m`` of the correlation by
``m phi``; after N-bucket sampling a folded order ``s`` (``+m`` or ``-m``,
:func:`mpitof.solver.harmonics.signed_orders`) turns as ``exp(j s phi)`` and the
leak of the taps (order 0) not at all.  At one frequency the phasor of a pixel
over the shifts ``phi_k`` is therefore

.. math::

    z_k = X_0 + X_1 e^{j \\phi_k} + \\sum_i X_{s_i} e^{j s_i \\phi_k} + n_k,

linear in the ``X``: :func:`separate_orders` solves it for every pixel at once by
least squares over the actual shifts.  The orders must stay apart on the shifts
(distinct modulo P for P even steps); :func:`orders_for` keeps those that do.
:func:`harmonic_coefficients` turns the separated orders of a flat target into the
coefficients ``b_i(f)`` of the solver's :class:`~mpitof.solver.harmonics.Harmonics`.
"""

from __future__ import annotations

import math

import numpy as np

from mpitof.constants import SPEED_OF_LIGHT_M_S
from mpitof.solver.harmonics import signed_orders

#: Highest harmonic the calibration separates (|c_15| is about 0.0044).
MAX_HARMONIC = 15


def bucket_phasors(raw: np.ndarray) -> np.ndarray:
    """The fundamental's phasor of N-bucket frames.

    Parameters
    ----------
    raw : (K, N, ...) ndarray
        Counts, bucket ``q`` sampled at ``2 pi q / N``.

    Returns
    -------
    z : (K, ...) complex128 ndarray
        ``(4/N) sum_q m_q exp(-j 2 pi q / N)``: ``(m0 - m2) + j (m3 - m1)`` for N = 4,
        computed exactly there.
    """
    n = raw.shape[1]
    if n == 4:
        z = np.empty((raw.shape[0],) + raw.shape[2:], dtype=np.complex128)
        np.subtract(raw[:, 0], raw[:, 2], out=z.real, dtype=np.float64)
        np.subtract(raw[:, 3], raw[:, 1], out=z.imag, dtype=np.float64)
        return z
    weights = np.exp(-2j * math.pi * np.arange(n) / n) * (4.0 / n)
    return np.tensordot(raw.astype(np.float64), weights, axes=(1, 0))


def orders_for(shift_count: int, n_buckets: int = 4, max_harmonic: int = MAX_HARMONIC) -> np.ndarray:
    """The orders separable with ``shift_count`` even shifts: 0, 1, then folded ones.

    Parameters
    ----------
    shift_count : int
        Distinct shifts P at the frequency (>= 2).
    n_buckets : int, optional
        Buckets per frame (default 4).
    max_harmonic : int, optional
        Highest harmonic considered (default 15).

    Returns
    -------
    orders : (S,) int64 ndarray
        ``[0, 1, s_1, s_2, ...]`` in order of rising ``|s|``, stopping before the
        first order that would share its residue modulo P with one already kept (or
        when S would reach P, which leaves no residual to test).
    """
    kept = [0, 1]
    residues = {0, 1 % shift_count}
    for s in signed_orders(max_harmonic, n_buckets):
        r = int(s) % shift_count
        if r in residues or len(kept) + 1 >= shift_count:
            break
        kept.append(int(s))
        residues.add(r)
    return np.array(kept, dtype=np.int64)


def design(shift_rad: np.ndarray, orders: np.ndarray) -> np.ndarray:
    """(K, S) complex128 matrix ``exp(j s phi_k)``."""
    return np.exp(1j * np.outer(shift_rad, orders.astype(np.float64)))


def separate_orders(z: np.ndarray, shift_rad: np.ndarray, orders: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Least-squares split of the phasors over the shifts into their orders.

    Parameters
    ----------
    z : (K, P) complex ndarray
        Phasors of P pixels over the K frames of one frequency.
    shift_rad : (K,) float ndarray
        The effective shift of each frame, radians of the fundamental.
    orders : (S,) int ndarray
        Orders to fit (:func:`orders_for`), K > S.

    Returns
    -------
    x : (S, P) complex128 ndarray
        ``X_s`` of each pixel.
    noise_var : (P,) float64 ndarray
        ``E|n|^2`` of one frame's phasor, from the residual (K - S complex degrees
        of freedom).
    gain : (S,) float64 ndarray
        Variance of ``X_s`` per unit ``E|n|^2``: the diagonal of ``(A^H A)^-1``.
    """
    a = design(shift_rad, orders)
    pinv = np.linalg.pinv(a)
    x = pinv @ z
    residual = z - a @ x
    dof = max(1, a.shape[0] - a.shape[1])
    noise_var = np.sum(np.abs(residual) ** 2, axis=0) / dof
    gain = np.sum(np.abs(pinv) ** 2, axis=1)
    return x, noise_var, gain


def harmonic_coefficients(
    x: np.ndarray,
    orders: np.ndarray,
    frequency_hz: float,
    depth_m: np.ndarray,
    weight: np.ndarray,
    signed: np.ndarray,
) -> np.ndarray:
    """The coefficients ``b_i(f)`` of one frequency from a flat target's orders.

    Parameters
    ----------
    x : (S, P) complex ndarray
        Separated orders of the used pixels (:func:`separate_orders`).
    orders : (S,) int ndarray
        Their orders, ``[0, 1, ...]``.
    frequency_hz : float
    depth_m : (P,) float ndarray
        Each pixel's path to the target plus its own delay, ``d + delta_p``.
    weight : (P,) float ndarray
        Weight of each pixel (its precision).
    signed : (M,) int ndarray
        The signed orders of the result, ``orders`` minus 0 and 1 or more.

    Returns
    -------
    b : (M,) complex128 ndarray
        ``sum_p w_p conj(X_1) X_s exp(-j (s - 1) w (d + delta_p)) / sum_p w_p |X_1|^2``
        with ``w = 4 pi f / c``; 0 for an order not fitted at this frequency.

    Notes
    -----
    A pixel sees ``X_s = A_p h b_s exp(j s w (d + delta_p))`` (the shift turns order
    s by s times the fundamental, a delay by s times as far), so ``X_s / X_1 = b_s
    exp(j (s - 1) w (d + delta_p))``.
    """
    w = 4.0 * math.pi * float(frequency_hz) / SPEED_OF_LIGHT_M_S
    position = {int(s): i for i, s in enumerate(orders)}
    x1 = x[position[1]]
    norm = float(np.sum(weight * np.abs(x1) ** 2))
    out = np.zeros(signed.size, dtype=np.complex128)
    for j, s in enumerate(signed):
        i = position.get(int(s))
        if i is None or norm <= 0.0:
            continue
        turn = np.exp(-1j * (int(s) - 1) * w * depth_m)
        out[j] = np.sum(weight * np.conj(x1) * x[i] * turn) / norm
    return out
