"""Exact recovery of noiseless K-sparse signals by the default solver, and the
solver's array contract (dtypes, read-only input, determinism, calibration).

Also home of the synthetic-signal helpers the other ``test_solver_*`` files use.
"""

from __future__ import annotations

import numpy as np
import pytest

from mpitof.constants import BASE_FREQUENCY_HZ, SPEED_OF_LIGHT_M_S
from mpitof.emulator.pll import best_setting
from mpitof.solver import FrequencyGrid, crb_depth_std, decompose

#: Depth range and Rayleigh width of the paper's grid n = 1..77.
RANGE_M = SPEED_OF_LIGHT_M_S / (2 * BASE_FREQUENCY_HZ)
RAYLEIGH_M = RANGE_M / 77
#: Stand-in for "no noise": thresholds this small never stop a fit early.
TINY_SIGMA = 1e-9


def pll_frequencies(indices: np.ndarray | range = range(1, 78)) -> np.ndarray:
    """Frequencies the emulated board's PLL synthesizes for ``n * f0`` (errors ~60 ppm)."""
    return np.array(
        [best_setting(round(n * BASE_FREQUENCY_HZ), 50_000_000).frequency_hz for n in indices]
    )


def nominal_frequencies(indices: np.ndarray | range = range(1, 78)) -> np.ndarray:
    return np.asarray(indices, dtype=np.float64) * BASE_FREQUENCY_HZ


def synth(
    frequency_hz: np.ndarray,
    depth_m: np.ndarray,
    amplitude: np.ndarray,
    sigma: float | np.ndarray = 0.0,
    rng: np.random.Generator | None = None,
) -> np.ndarray:
    """``z = sum_k a_k exp(1j 4 pi f d_k / c) + n`` with ``E|n|^2 = sigma^2``.

    depth_m, amplitude : (P, K); NaN depth (or 0 amplitude) leaves a path out.
    Returns (P, F) complex128.
    """
    d = np.nan_to_num(np.asarray(depth_m, dtype=np.float64))
    a = np.where(np.isfinite(depth_m), amplitude, 0.0)
    phase = (4 * np.pi / SPEED_OF_LIGHT_M_S) * d[..., None] * np.asarray(frequency_hz)
    z = np.einsum("pk,pkf->pf", a, np.exp(1j * phase))
    if rng is not None:
        s = np.asarray(sigma, dtype=np.float64)
        if s.ndim:
            s = s[..., None]
        z = z + s / np.sqrt(2) * (rng.standard_normal(z.shape) + 1j * rng.standard_normal(z.shape))
    return z


def random_paths(
    rng: np.random.Generator,
    pixels: int,
    paths: int,
    *,
    min_separation_m: float = 1.5 * RAYLEIGH_M,
    max_depth_m: float = 40.0,
    amplitude_range: tuple[float, float] = (50.0, 200.0),
) -> tuple[np.ndarray, np.ndarray]:
    """(P, K) depths (off-grid, ascending, separated) and complex amplitudes."""
    depth = np.empty((pixels, paths))
    for p in range(pixels):
        while True:
            d = np.sort(rng.uniform(0.2, max_depth_m, paths))
            if paths == 1 or np.min(np.diff(d)) >= min_separation_m:
                break
        depth[p] = d
    mag = rng.uniform(*amplitude_range, (pixels, paths))
    amp = mag * np.exp(1j * rng.uniform(0, 2 * np.pi, (pixels, paths)))
    return depth, amp


@pytest.mark.parametrize("paths", [1, 2, 3])
@pytest.mark.parametrize("seed", [0, 1])
@pytest.mark.parametrize("freq", ["nominal", "pll"])
def test_noiseless_k_sparse_signals_are_recovered_exactly(paths: int, seed: int, freq: str) -> None:
    rng = np.random.default_rng(100 * seed + paths)
    f = nominal_frequencies() if freq == "nominal" else pll_frequencies()
    depth, amp = random_paths(rng, 64, paths)
    z = synth(f, depth, amp)
    res = decompose(z, f, paths, noise_sigma=TINY_SIGMA)
    assert np.all(res.count == paths)
    np.testing.assert_allclose(res.depth, depth, atol=1e-6)
    np.testing.assert_allclose(res.amplitude, np.abs(amp), rtol=1e-6)
    np.testing.assert_allclose(np.exp(1j * res.phase), amp / np.abs(amp), atol=1e-6)
    assert np.all(res.residual <= 1e-9 * np.sum(np.abs(z) ** 2, axis=1))
    assert res.converged.all()


def test_depth_std_is_the_cramer_rao_bound_at_the_estimate() -> None:
    rng = np.random.default_rng(7)
    f = pll_frequencies()
    depth, amp = random_paths(rng, 32, 3)
    sigma = 5.0
    res = decompose(synth(f, depth, amp), f, 3, noise_sigma=sigma)
    # The fit stops within 5 % of a standard deviation of the optimum.
    np.testing.assert_allclose(res.depth_std, crb_depth_std(f, depth, amp, sigma), rtol=1e-3)


@pytest.mark.parametrize(
    "indices",
    [
        np.arange(2, 78),  # not starting at 1
        np.arange(1, 78, 2),  # every other index: half the range
        np.arange(10, 61),  # a band in the middle
        np.array([3, 5, 6, 9, 10, 11, 14, 17, 18, 20, 23, 24, 27, 29, 30, 31, 35, 38]),
    ],
    ids=["from-2", "odd", "band", "gaps"],
)
def test_any_subset_of_the_grid(indices: np.ndarray) -> None:
    rng = np.random.default_rng(int(indices.sum()))
    f = pll_frequencies(indices)
    grid = FrequencyGrid.from_frequencies(f)
    depth, amp = random_paths(
        rng, 16, 2, max_depth_m=0.9 * grid.depth_range_m, min_separation_m=2 * grid.rayleigh_m
    )
    res = decompose(synth(f, depth, amp), f, 2, noise_sigma=TINY_SIGMA)
    assert res.depth_range_m == pytest.approx(grid.depth_range_m)
    np.testing.assert_allclose(res.depth, depth, atol=1e-6)


def test_range_halves_when_the_index_step_doubles() -> None:
    f = nominal_frequencies(np.arange(2, 78, 2))
    depth = np.array([[5.0, 60.0]])
    amp = np.array([[100.0, 80.0j]])
    res = decompose(synth(f, depth, amp), f, 2, noise_sigma=TINY_SIGMA)
    assert res.depth_range_m == pytest.approx(RANGE_M / 2)
    np.testing.assert_allclose(res.depth[0], [5.0, 60.0], atol=1e-6)
    # A depth beyond the range comes back wrapped.
    res = decompose(synth(f, np.array([[RANGE_M / 2 + 3.0]]), np.array([[50.0]])), f, 1,
                    noise_sigma=TINY_SIGMA)
    np.testing.assert_allclose(res.depth[0], [3.0], atol=1e-6)


def test_frequency_order_does_not_matter() -> None:
    rng = np.random.default_rng(3)
    f = pll_frequencies()
    depth, amp = random_paths(rng, 8, 3)
    z = synth(f, depth, amp)
    perm = rng.permutation(f.size)
    a = decompose(z, f, 3, noise_sigma=TINY_SIGMA)
    b = decompose(z[:, perm], f[perm], 3, noise_sigma=TINY_SIGMA)
    np.testing.assert_allclose(a.depth, b.depth, atol=1e-7)


def test_complex64_gives_float32_and_matches_complex128() -> None:
    rng = np.random.default_rng(4)
    f = pll_frequencies()
    depth, amp = random_paths(rng, 16, 3)
    z = synth(f, depth, amp, 1.0, rng)
    r128 = decompose(z, f, 3, noise_sigma=1.0)
    r64 = decompose(z.astype(np.complex64), f, 3, noise_sigma=1.0)
    for name in ("depth", "amplitude", "phase", "residual", "depth_std", "noise_sigma"):
        assert getattr(r64, name).dtype == np.float32
        assert getattr(r128, name).dtype == np.float64
    np.testing.assert_allclose(r64.depth, depth, atol=0.05)
    np.testing.assert_array_equal(r64.count, r128.count)
    np.testing.assert_allclose(r64.depth, r128.depth, atol=1e-3)


def test_read_only_input_and_result() -> None:
    rng = np.random.default_rng(5)
    f = pll_frequencies()
    depth, amp = random_paths(rng, 8, 2)
    z = synth(f, depth, amp).reshape(2, 4, -1)
    z.setflags(write=False)
    f.setflags(write=False)
    before = z.copy()
    res = decompose(z, f, 2, noise_sigma=TINY_SIGMA)
    np.testing.assert_array_equal(z, before)
    assert res.depth.shape == (2, 4, 2) and res.count.shape == (2, 4)
    np.testing.assert_allclose(res.depth.reshape(8, 2), depth, atol=1e-6)
    with pytest.raises(ValueError):
        res.depth[0, 0, 0] = 1.0


def test_results_are_deterministic_and_independent_of_threads() -> None:
    rng = np.random.default_rng(6)
    f = pll_frequencies()
    depth, amp = random_paths(rng, 300, 3)
    z = synth(f, depth, amp, 3.0, rng)
    a = decompose(z, f, 3, noise_sigma=3.0, block_pixels=64, workers=1)
    b = decompose(z, f, 3, noise_sigma=3.0, block_pixels=64, workers=2)
    c = decompose(z, f, 3, noise_sigma=3.0, block_pixels=64, workers=1)
    for name in ("depth", "amplitude", "count", "residual", "depth_std"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
        np.testing.assert_array_equal(getattr(a, name), getattr(c, name))
    # Other block sizes agree to rounding.
    d = decompose(z, f, 3, noise_sigma=3.0, block_pixels=300)
    np.testing.assert_array_equal(a.count, d.count)
    np.testing.assert_allclose(a.depth, d.depth, atol=1e-9)


def test_calibration_divides_out_the_system_response() -> None:
    rng = np.random.default_rng(8)
    f = pll_frequencies()
    depth, amp = random_paths(rng, 16, 3)
    # Cable delay of 18.56 m, roll-off, small per-frequency phase errors.
    h = (
        np.exp(1j * 4 * np.pi * f * 18.56 / SPEED_OF_LIGHT_M_S)
        / np.sqrt(1 + (f / 80e6) ** 2)
        * np.exp(0.01j * rng.standard_normal(f.size))
    )
    z = synth(f, depth, amp) * h
    res = decompose(z, f, 3, noise_sigma=TINY_SIGMA, calibration=h)
    np.testing.assert_allclose(res.depth, depth, atol=1e-6)
    np.testing.assert_allclose(res.amplitude, np.abs(amp), rtol=1e-6)


def test_per_pixel_noise_sigma_is_used_and_reported() -> None:
    rng = np.random.default_rng(9)
    f = pll_frequencies()
    depth, amp = random_paths(rng, 10, 2)
    sigma = np.linspace(0.5, 5.0, 10)
    res = decompose(synth(f, depth, amp, sigma, rng), f, 3, noise_sigma=sigma)
    np.testing.assert_allclose(res.noise_sigma, sigma)
    assert np.all(res.count == 2)


def test_one_pixel_no_pixels_and_a_loose_grid() -> None:
    f = nominal_frequencies()
    depth, amp = np.array([[3.0, 9.0]]), np.array([[10.0, 5.0j]])
    one = decompose(synth(f, depth, amp)[0], f, 2, noise_sigma=TINY_SIGMA)
    assert one.depth.shape == (2,) and one.count.shape == () and one.count == 2
    np.testing.assert_allclose(one.depth, [3.0, 9.0], atol=1e-6)
    none = decompose(np.zeros((0, 4, f.size), dtype=complex), f, 2, noise_sigma=1.0)
    assert none.depth.shape == (0, 4, 2) and none.count.shape == (0, 4)
    # Frequencies 0.4 % off the grid: accepted with a looser tolerance, still exact.
    off = f * 1.004
    res = decompose(synth(off, depth, amp), off, 2, noise_sigma=TINY_SIGMA, frequency_rtol=0.01)
    np.testing.assert_allclose(res.depth, depth, atol=1e-6)
