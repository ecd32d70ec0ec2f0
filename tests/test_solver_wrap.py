"""The range wrap: paths at the ends of the range, on the read-back (PLL)
frequencies and on exact ``n f0``, at the Cramer-Rao bound and without spurious
paths; the range itself fitted to the read-back frequencies."""

from __future__ import annotations

import numpy as np
import pytest
from test_solver_synthetic import (
    RAYLEIGH_M,
    TINY_SIGMA,
    nominal_frequencies,
    pll_frequencies,
    synth,
)

from mpitof.solver import FrequencyGrid, crb_depth_std, decompose

F_PLL = pll_frequencies()
F_NOM = nominal_frequencies()

#: name -> (depths m, amplitudes); negative depths sit just below the range's end.
CASES = {
    "0.3 m + 186 m": ([0.3, 186.0], [1.0, 0.8]),
    "at 0 m": ([0.0], [1.0]),
    "at the range end": ([-0.002], [1.0]),
    "straddling the wrap": ([0.5, -1.36], [1.0, 0.9]),
    "both near the wrap": ([-2.96, -0.26], [1.0, 0.9]),
    "both near 0": ([0.05, 2.7], [1.0, 0.9]),
    "five paths": ([0.3, 20.0, 50.0, 120.0, -2.86], [1.0, 0.9, 0.8, 0.7, 0.6]),
}


def wrapped_errors(
    depth: np.ndarray, truth: np.ndarray, range_m: float
) -> tuple[np.ndarray, np.ndarray]:
    """Errors modulo the range, reported paths matched to true ones up to a
    cyclic shift (a path just below 0 comes back just below the range, last).

    Returns the (P, k) errors and the order of the true paths they refer to."""
    k = truth.shape[1]
    order = np.argsort(truth % range_m, axis=1)
    t = np.take_along_axis(truth % range_m, order, axis=1)
    best = None
    for shift in range(k):
        e = np.roll(depth[:, :k], shift, axis=1) - t
        e = (e + range_m / 2) % range_m - range_m / 2
        if best is None:
            best = e
        else:
            better = np.sum(e**2, axis=1) < np.sum(best**2, axis=1)
            best = np.where(better[:, None], e, best)
    return best, order


def run_case(name: str, f: np.ndarray, snr_db: float, seed: int, pixels: int, **kwargs):
    depths, amps = CASES[name]
    k = len(depths)
    rng = np.random.default_rng(seed)
    range_m = FrequencyGrid.from_frequencies(f).depth_range_m
    depth = np.tile(np.array(depths) % range_m, (pixels, 1))
    amp = np.array(amps) * np.exp(1j * rng.uniform(0, 2 * np.pi, (pixels, k)))
    sigma = 10 ** (-snr_db / 20)
    z = synth(f, depth, amp, sigma, rng)
    if kwargs.pop("complex64", False):
        z = z.astype(np.complex64)
    given = kwargs.pop("given", True)
    res = decompose(z, f, max(k, 3), noise_sigma=sigma if given else None, **kwargs)
    ok = res.count == k
    err, order = wrapped_errors(res.depth[ok].astype(np.float64), depth[ok], res.depth_range_m)
    crb = crb_depth_std(
        f, np.take_along_axis(depth[ok], order, 1), np.take_along_axis(amp[ok], order, 1), sigma
    )
    ratio = np.sqrt(np.mean(err**2, axis=0)) / np.sqrt(np.mean(crb**2, axis=0))
    return res, ok, ratio


@pytest.mark.parametrize("name", list(CASES))
@pytest.mark.parametrize("freq", ["pll", "exact"])
@pytest.mark.parametrize("seed", [0, pytest.param(1, marks=pytest.mark.slow)])
def test_paths_at_the_wrap_are_at_the_bound_without_spurious_paths(
    name: str, freq: str, seed: int
) -> None:
    f = F_PLL if freq == "pll" else F_NOM
    res, ok, ratio = run_case(name, f, 60.0, seed, 400)
    # Spurious paths at the false-alarm rate (1e-3; 400 pixels: at most a few).
    assert np.mean(res.count > len(CASES[name][0])) <= 0.01
    assert np.mean(ok) >= 0.99
    # RMSE of 400 pixels is good to ~4 %: at the bound within that.
    assert np.all(ratio <= 1.15), ratio
    d = res.depth[res.count > 0]
    assert np.all((d[np.isfinite(d)] >= 0) & (d[np.isfinite(d)] < res.depth_range_m))


@pytest.mark.parametrize(
    ("name", "kwargs"),
    [
        ("0.3 m + 186 m", {"given": False}),
        ("straddling the wrap", {"complex64": True}),
        ("five paths", {"given": False, "complex64": True}),
    ],
)
def test_the_wrap_with_unknown_noise_and_complex64(name: str, kwargs: dict) -> None:
    res, ok, ratio = run_case(name, F_PLL, 60.0, 3, 400, **kwargs)
    assert np.mean(ok) >= 0.99
    assert np.all(ratio <= 1.15), ratio


@pytest.mark.slow
def test_wrap_cases_at_20_db_stay_at_the_bound() -> None:
    for seed, name in enumerate(["0.3 m + 186 m", "at the range end", "five paths"]):
        res, ok, ratio = run_case(name, F_PLL, 20.0, 10 + seed, 400)
        assert np.mean(ok) >= 0.99
        assert np.all(ratio <= 1.15), (name, ratio)


def test_range_follows_the_read_back_frequencies() -> None:
    grid = FrequencyGrid.from_frequencies(F_PLL)
    # Inside the fitted range of the PLL frequencies (188.868 m), past the
    # nominal one (188.858 m): reported where it is.
    z = synth(F_PLL, np.array([[188.862]]), np.array([[1.0]]))
    res = decompose(z, F_PLL, 1, noise_sigma=TINY_SIGMA)
    assert res.depth_range_m == pytest.approx(grid.depth_range_m)
    assert res.depth[0, 0] == pytest.approx(188.862, abs=1e-6)
    # On exact n f0 the same depth is past the range and wraps.
    z = synth(F_NOM, np.array([[188.862]]), np.array([[1.0]]))
    res = decompose(z, F_NOM, 1, noise_sigma=TINY_SIGMA)
    assert res.depth[0, 0] == pytest.approx(188.862 - res.depth_range_m, abs=1e-6)
    # Noiseless paths next to both ends come back exactly, amplitude and phase too.
    for d in (0.0, 1e-4, 0.01, grid.depth_range_m - 1e-4):
        amp = np.array([[0.7 * np.exp(0.4j)]])
        res = decompose(synth(F_PLL, np.array([[d]]), amp), F_PLL, 2, noise_sigma=TINY_SIGMA)
        assert res.count[0] == 1
        err = (res.depth[0, 0] - d + 1) % grid.depth_range_m - 1
        assert abs(err) < 1e-6
        assert res.complex_amplitude[0, 0] == pytest.approx(amp[0, 0], abs=1e-5)


def test_omp_reports_depths_in_the_fitted_range() -> None:
    rng = np.random.default_rng(4)
    depth = np.tile([0.3, 186.0], (16, 1))
    amp = np.array([1.0, 0.8]) * np.exp(1j * rng.uniform(0, 2 * np.pi, (16, 2)))
    sigma = 1e-3
    z = synth(F_PLL, depth, amp, sigma, rng)
    res = decompose(z, F_PLL, 2, method="omp", noise_sigma=sigma, omp_columns=8192)
    assert res.depth_range_m == pytest.approx(FrequencyGrid.from_frequencies(F_PLL).depth_range_m)
    assert np.all(res.count == 2)
    assert np.all((res.depth >= 0) & (res.depth < res.depth_range_m))
    err, _ = wrapped_errors(res.depth, depth, res.depth_range_m)
    # OMP's leakage floor for paths 1.2 Rayleigh apart is tens of centimetres
    # (the paper's 0.19 m for 0.30 m); the wrap adds nothing to it.
    assert np.max(np.abs(err)) < 0.5 * RAYLEIGH_M
