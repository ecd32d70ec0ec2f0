"""The public entry point :func:`decompose`: checks, blocks of pixels, assembly."""

from __future__ import annotations

import functools
import math
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from mpitof.constants import BASE_FREQUENCY_HZ
from mpitof.errors import SolverError
from mpitof.solver import auto, omp
from mpitof.solver.atoms import AMPLITUDES, AtomModel
from mpitof.solver.batch import Block
from mpitof.solver.checks import (
    check_calibration,
    check_harmonics,
    check_int,
    check_mask,
    check_open_unit,
    check_sigma,
    check_z,
)
from mpitof.solver.grid import DEFAULT_FREQUENCY_RTOL, FrequencyGrid
from mpitof.solver.harmonics import Harmonics
from mpitof.solver.model import SweepModel
from mpitof.solver.order import DEFAULT_FALSE_ALARM
from mpitof.solver.output import Output
from mpitof.solver.result import Decomposition
from mpitof.solver.threads import blas_cap, blas_thread_count, worker_count

METHODS = ("auto", "omp")
#: Default pixels per block of the default method (a whole 160 x 120 frame).
DEFAULT_BLOCK_PIXELS = 32768
#: Default pixels per block of the OMP baseline.
DEFAULT_OMP_BLOCK_PIXELS = 256
#: Largest ``max_components`` (the count is stored as uint8).
MAX_COMPONENTS = 255


def decompose(
    z: np.ndarray,
    frequency_hz: np.ndarray,
    max_components: int = 3,
    *,
    method: str = "auto",
    noise_sigma: float | np.ndarray | None = None,
    calibration: np.ndarray | None = None,
    mask: np.ndarray | None = None,
    base_frequency_hz: float = BASE_FREQUENCY_HZ,
    false_alarm: float = DEFAULT_FALSE_ALARM,
    block_pixels: int | None = None,
    workers: int | None = None,
    blas_threads: int | None = None,
    omp_columns: int = omp.PAPER_COLUMNS,
    max_iterations: int = 30,
    frequency_rtol: float = DEFAULT_FREQUENCY_RTOL,
    harmonics: Harmonics | None = None,
    amplitudes: str = "complex",
) -> Decomposition:
    """Split every pixel's sweep into its paths: depths, amplitudes, error bars.

    Parameters
    ----------
    z : (..., F) complex64 or complex128 ndarray
        Phasors, one sweep per pixel (e.g. (H, W, F) from :func:`phasors`).  Read
        only; may be a read-only array.
    frequency_hz : (F,) array_like of float
        The frequencies actually synthesized (read back from the board), Hz, close
        to integer multiples ``n * f0``; any subset of indices n, in any order.
    max_components : int, optional
        K, the most paths per pixel, 1 .. 255, with ``F >= 2K + 1`` (default 3).
    method : {"auto", "omp"}, optional
        ``"auto"`` (default): FFT detection and joint off-grid refinement, at the
        Cramer-Rao bound (:mod:`mpitof.solver.auto`).  ``"omp"``: the paper's OMP
        over an L-column DFT dictionary (:mod:`mpitof.solver.omp`).
    noise_sigma : float or (...) array_like, optional
        ``sqrt(E|n|^2)``, the RMS of the complex noise per sample, in the units of
        ``z`` (sqrt(2) times the standard deviation of its real part), >= 0;
        scalar or per pixel.  From raw counts use :func:`estimate_noise_sigma`.
        None (default): a pixel stops once the residual of its fit is white
        noise (Fisher's g-test at ``false_alarm``), and the noise level is
        estimated from that residual; no pixel fits more paths than it reports.
        0 means "no noise": paths are added up to K.
    calibration : (F,) array_like of complex, optional
        System response ``h(f)``; ``z`` is divided by it.  Finite and nonzero.
        ``noise_sigma`` stays the noise of ``z`` before the division: the fit
        weights each frequency by ``|h|^2`` so that the noise stays white.
    mask : (..., F) array_like of bool, optional
        True for samples to EXCLUDE (e.g. :func:`saturation_mask`); broadcast
        against ``z``.  A pixel keeps its other samples.
    base_frequency_hz : float, optional
        f0 of the grid (default 0.7937 MHz).
    false_alarm : float, optional
        Per-pixel probability of adding a spurious path (default 1e-3), in (0, 1).
    block_pixels : int, optional
        Pixels held in memory at once, >= 1 (about 2 kB per pixel for ``"auto"``,
        default 32768; 1 MB per pixel for ``"omp"`` with L = 62832, default 256).
        ``"auto"`` works through a block in chunks of 1024 pixels and regroups the
        pixels left after each stage into full chunks.
    workers : int, optional
        Threads, >= 1 (default: the CPU count, at most 2): over the chunks of each
        stage for ``"auto"``, over blocks for ``"omp"``.
    blas_threads : int, optional
        BLAS threads under the workers while the solve runs, >= 1 (default 1:
        one BLAS thread per worker, so workers x BLAS threads <= cores; also for
        a single worker, which measured faster than a multi-threaded BLAS).  Pass
        the CPU count for the library's own setting.  The limit is process-wide
        while the solve runs (:mod:`mpitof.solver.threads`).
    omp_columns : int, optional
        L, dictionary columns of ``"omp"`` (default 62832), >= the grid span.
    max_iterations : int, optional
        Iteration cap of each refinement, >= 1 (default 30).
    frequency_rtol : float, optional
        Largest ``|f / (n f0) - 1|`` accepted (default 1e-3).
    harmonics : Harmonics, optional
        The correlation's folded harmonics (after ``calibration``): every atom
        is the fundamental plus ``b_i(f) exp(j s_i w d)`` (Notes), in detection
        (of the residual the found paths leave), refinement, the stopping rule,
        ``depth_std`` and the residual.  ``coefficients`` has F rows in the order
        of ``frequency_hz``.  Orders with every ``|b_i| < 1e-6`` are skipped;
        the ghosts are summed in single precision (~1e-8 of their path, far
        below any camera's noise).  ``"auto"`` only.
    amplitudes : {"complex", "physical"}, optional
        ``"complex"`` (default): a free complex amplitude per path.
        ``"physical"``: real amplitudes >= 0, for calibrated data (the phase at
        zero frequency is known, so depth is no longer tied to a free phase:
        half the single-path error at 77 frequencies); ``phase`` is 0.
        ``"auto"`` only.

    Returns
    -------
    Decomposition

    Raises
    ------
    SolverError
        If ``z`` is not a complex64/complex128 array, shapes disagree, F < 2K + 1,
        a frequency is off the ``n f0`` grid, or an argument is out of range
        (``workers`` and ``blas_threads`` in 1 .. 1024), ``harmonics`` does not
        have F rows, ``amplitudes`` is not ``"complex"`` or ``"physical"``, or
        ``method="omp"`` is asked for harmonics or physical amplitudes.

    Notes
    -----
    The model of every pixel is

    .. math::

        z(f_n) = \\sum_{k=1}^{K} a_k \\exp(+j 4 \\pi f_n d_k / c) + n_n,

    with complex white noise ``n`` of power ``sigma^2 = E|n_n|^2``.  With
    ``harmonics`` each path's atom is
    ``exp(+j w d_k) + sum_i b_i(f_n) exp(+j s_i w d_k)`` (``w = 4 pi f_n / c``);
    with ``amplitudes="physical"`` every ``a_k`` is real and >= 0 (a
    non-negative least-squares fit for given depths).  Depths live on
    ``[0, depth_range_m)``: ``c / (2 g f0)`` on an exact grid (g the gcd of the
    index differences), and on read-back frequencies the range of the period
    fitted to them (:class:`FrequencyGrid`); the model is always the exact one
    of the actual frequencies, and a path near either end of the range is fitted
    at both of its aliases and kept at the one with the lower residual.  A pixel
    stops at k paths when its residual energy is within ``eps0(k)``, the
    ``1 - false_alarm`` quantile of the noise-only residual
    (:mod:`mpitof.solver.order`); a pixel with ``||z||^2 <= eps0(0)`` is dark
    (count 0).  ``depth_std`` is
    ``sqrt(sigma^2 / 2 [Re D^H (I - P) D]^-1_kk)``, the Cramer-Rao standard deviation
    with the amplitudes as nuisance parameters, evaluated at the estimate (``D``
    the derivative of the atoms in use; real amplitudes project on the real span
    of the atoms).  A pixel whose final fit is above ``eps0(count)`` (with the
    noise unknown: whose residual is not white) is flagged ``misfit``; it keeps
    its best K-path fit, sorted by depth.

    dtype policy: complex128 is the default; complex64 input is solved in float64
    and returned as float32; real or integer input is an error (use
    :func:`phasors` on raw counts).  NaN or inf anywhere in a pixel, or fewer
    than 3 usable samples, marks the pixel ``invalid`` (count 0); the other
    pixels are solved.  Each pixel is solved at unit scale (divided by a power of
    two near its largest sample) and scaled back, so the answer does not depend
    on the units of ``z``: from 1e-300 to 1e300 in float64, over the whole
    complex64 range, counts, depths, phases and flags are the same and the
    amplitudes and noise levels scale with ``z``.  The residual, in squared
    units, saturates to inf (or 0) where its value leaves the float range
    (``|z|`` beyond about 1e154 in float64, 1e19 in float32).  Results are
    deterministic: bit-identical for any ``workers`` (at a given
    ``blas_threads``), and equal to rounding (~1e-12) for other
    ``block_pixels`` or ``blas_threads``.

    Cost follows the scene: dark pixels stop before any fit, and a pixel leaves the
    working set as soon as its residual is within the noise, so a frame of mostly
    single-path pixels costs a fraction of an all-three-path frame, with the
    noise level given or not.  A given noise level is still cheaper (a pixel
    far from its last path leaves a refinement early) and more sensitive to weak
    paths: pass ``estimate_noise_sigma(raw)`` when the raw counts are at hand.
    """
    z = check_z(z)
    grid = FrequencyGrid.from_frequencies(
        frequency_hz, base_frequency_hz=base_frequency_hz, frequency_rtol=frequency_rtol
    )
    n_freq = z.shape[-1]
    if grid.size != n_freq:
        raise SolverError(
            f"z has {n_freq} frequencies on its last axis but frequency_hz has {grid.size}"
        )
    kmax = check_int("max_components", max_components, 1, MAX_COMPONENTS)
    if n_freq < 2 * kmax + 1:
        raise SolverError(
            f"{kmax} components need at least {2 * kmax + 1} frequencies (2K+1), got {n_freq}"
        )
    if method not in METHODS:
        raise SolverError(f"method must be one of {', '.join(METHODS)}, got {method!r}")
    harm = check_harmonics(harmonics, n_freq)
    if amplitudes not in AMPLITUDES:
        raise SolverError(
            f"amplitudes must be one of {', '.join(map(repr, AMPLITUDES))}, got {amplitudes!r}"
        )
    physical = amplitudes == "physical"
    if method == "omp" and (harm is not None or physical):
        raise SolverError(
            'method="omp" fits complex fundamental atoms only: use method="auto" '
            "for harmonics or physical amplitudes"
        )
    fa = check_open_unit("false_alarm", false_alarm)
    iters = check_int("max_iterations", max_iterations, 1, 10_000)
    default_block = DEFAULT_OMP_BLOCK_PIXELS if method == "omp" else DEFAULT_BLOCK_PIXELS
    block = default_block if block_pixels is None else check_int(
        "block_pixels", block_pixels, 1, 1 << 30
    )
    n_workers = worker_count(workers)
    n_blas = blas_thread_count(blas_threads)
    columns = check_int("omp_columns", omp_columns, grid.span, 1 << 26)

    pix_shape = z.shape[:-1]
    n_pix = math.prod(pix_shape)
    flat = z.reshape(n_pix, n_freq)
    sigma = check_sigma(noise_sigma, pix_shape)
    h = check_calibration(calibration, n_freq)
    excl = check_mask(mask, z.shape)

    model = _model(grid, None if h is None else np.abs(h) ** 2, frequency_rtol, harm, physical)
    out = Output(n_pix, kmax, np.float32 if z.dtype == np.complex64 else np.float64, physical)

    pool = ThreadPoolExecutor(max_workers=n_workers) if n_workers > 1 else None

    def run(start: int) -> None:
        stop = min(start + block, n_pix)
        zb = flat[start:stop]  # a view: never written to
        if zb.dtype != np.complex128:
            zb = zb.astype(np.complex128)
        valid = np.isfinite(zb).all(axis=1)
        keep = None
        if excl is not None:
            ex = excl[start:stop]
            if ex.any():
                keep = ~ex
        # Each pixel is solved at unit scale (a power of two, so exactly), and
        # its amplitudes, residual and noise are scaled back: the answer does not
        # depend on the units of z, from 1e-300 to 1e300.
        scale = _unit_scale(zb, keep, valid, None if sigma is None else sigma[start:stop])
        with np.errstate(invalid="ignore"):  # inf in invalid pixels
            zb = zb / scale[:, None]
            if h is not None:
                zb = zb / h
                second = _unit_scale(zb, keep, valid)
                zb = zb / second[:, None]
                scale = scale * second
        if keep is not None:
            valid &= keep.any(axis=1)
        # Fewer than 3 samples (2K + 1 for one path) cannot be judged at all.
        used = np.full(valid.shape, n_freq) if keep is None else keep.sum(axis=1)
        valid &= used >= 3
        rows = np.flatnonzero(valid)
        if keep is not None:
            keep = keep[rows]
        out.invalid[start:stop] = ~valid
        if rows.size == 0:
            return
        blk = Block.build(model, zb if rows.size == zb.shape[0] else zb[rows], keep)
        s2 = None if sigma is None else (sigma[start:stop][rows] / scale[rows]) ** 2
        if method == "auto":
            res = auto.solve_block(
                model, blk, kmax, sigma2=s2, false_alarm=fa, max_iter=iters, pool=pool
            )
        else:
            res = omp.solve_block(
                model, blk, kmax, sigma2=s2, false_alarm=fa, columns=columns, workers=1
            )
        out.put(start + rows, res, grid, scale[rows])

    starts = range(0, n_pix, block)
    try:
        with blas_cap(n_blas):
            if method == "omp" and pool is not None and len(starts) > 1:
                list(pool.map(run, starts))
            else:
                for s in starts:
                    run(s)
    finally:
        if pool is not None:
            pool.shutdown()
    return out.finish(pix_shape, method, kmax, grid)


@functools.lru_cache(maxsize=8)
def _cached_model(
    key: bytes,
    weights_key: bytes | None,
    f0: float,
    rtol: float,
    harmonics_key: tuple[bytes, bytes] | None,
    physical: bool,
) -> SweepModel:
    freq = np.frombuffer(key, dtype=np.float64)
    weights = None if weights_key is None else np.frombuffer(weights_key, dtype=np.float64)
    grid = FrequencyGrid.from_frequencies(freq, base_frequency_hz=f0, frequency_rtol=rtol)
    if harmonics_key is None and not physical:
        return SweepModel(grid, weights=weights)
    harm = None
    if harmonics_key is not None:
        orders = np.frombuffer(harmonics_key[0], dtype=np.int64)
        coef = np.frombuffer(harmonics_key[1], dtype=np.complex128).reshape(freq.size, orders.size)
        harm = Harmonics(orders, coef)
    return AtomModel(grid, weights=weights, harmonics=harm, physical=physical)


def _model(
    grid: FrequencyGrid,
    weights: np.ndarray | None,
    rtol: float,
    harmonics: Harmonics | None = None,
    physical: bool = False,
) -> SweepModel:
    """The sweep model for a grid, reused across calls (its tables cost ~20 ms)."""
    key = np.ascontiguousarray(grid.frequency_hz, dtype=np.float64).tobytes()
    wkey = None if weights is None else np.ascontiguousarray(weights, dtype=np.float64).tobytes()
    hkey = None
    if harmonics is not None and harmonics.orders.size:
        hkey = (
            np.ascontiguousarray(harmonics.orders, dtype=np.int64).tobytes(),
            np.ascontiguousarray(harmonics.coefficients, dtype=np.complex128).tobytes(),
        )
    return _cached_model(key, wkey, grid.base_frequency_hz, float(rtol), hkey, physical)


def _unit_scale(
    z: np.ndarray, keep: np.ndarray | None, valid: np.ndarray, sigma: np.ndarray | None = None
) -> np.ndarray:
    """Per pixel, the power of two ``s`` that brings the largest used ``|Re|, |Im|``
    of ``z`` (or the noise level, if larger) into [1, 2); 1 where both are 0."""
    with np.errstate(invalid="ignore"):
        mag = np.fmax(np.abs(z.real), np.abs(z.imag))
    use = valid[:, None] if keep is None else valid[:, None] & keep
    peak = np.where(use, mag, 0.0).max(axis=1, initial=0.0)
    if sigma is not None:
        peak = np.where(valid, np.maximum(peak, sigma), 0.0)
    exponent = np.frexp(peak)[1]  # peak in [2^(e-1), 2^e)
    return np.where(peak > 0.0, np.ldexp(1.0, exponent - 1), 1.0)
