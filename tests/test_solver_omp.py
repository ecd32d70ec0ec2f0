"""The paper's OMP baseline: the batched FFT version against a slow, obvious
per-pixel reference with a dense dictionary, and its known limits."""

from __future__ import annotations

import numpy as np
import pytest
from test_solver_synthetic import (
    RANGE_M,
    TINY_SIGMA,
    nominal_frequencies,
    pll_frequencies,
    random_paths,
    synth,
)

from mpitof.solver import decompose
from mpitof.solver.order import threshold_factor


def reference_omp(
    z: np.ndarray,
    positions: np.ndarray,
    columns: int,
    k_max: int,
    eps0: float,
) -> tuple[list[int], np.ndarray, float]:
    """Textbook OMP for one pixel (Pati et al. 1993): dense correlations, lstsq refit.

    z : (N,) samples at grid places ``positions``.  Returns the chosen atoms, their
    amplitudes and the final residual energy.
    """
    psi = np.exp(2j * np.pi * np.outer(positions, np.arange(columns)) / columns)  # (N, L)
    residual = z.copy()
    support: list[int] = []
    coef = np.zeros(0, dtype=complex)
    while len(support) < k_max and np.sum(np.abs(residual) ** 2) > eps0:
        corr = psi.conj().T @ residual
        support.append(int(np.argmax(np.abs(corr))))
        coef = np.linalg.lstsq(psi[:, support], z, rcond=None)[0]
        residual = z - psi[:, support] @ coef
    return support, coef, float(np.sum(np.abs(residual) ** 2))


@pytest.mark.parametrize("columns", [pytest.param(62832, marks=pytest.mark.slow), 4096])
@pytest.mark.parametrize("seed", [0, 1])
def test_batched_omp_matches_the_reference(columns: int, seed: int) -> None:
    rng = np.random.default_rng(seed)
    f = nominal_frequencies()
    depth, amp = random_paths(rng, 5, 3, max_depth_m=30.0)
    sigma = 4.0
    z = synth(f, depth, amp, sigma, rng)
    # One pixel with a few samples excluded, one with a single path.
    mask = np.zeros(z.shape, dtype=bool)
    mask[1, [3, 20, 50]] = True
    z[4] = synth(f, depth[4:5, :1], amp[4:5, :1], sigma, rng)[0]
    res = decompose(z, f, 3, method="omp", noise_sigma=sigma, omp_columns=columns, mask=mask)
    positions = np.arange(77)
    for p in range(z.shape[0]):
        use = ~mask[p]
        eps = [sigma**2 * threshold_factor(np.array([use.sum()]), k, 1e-3)[0] for k in range(4)]
        # The reference stops when the residual is within eps0 of the current order.
        support, coef, resid = _reference_with_order(z[p, use], positions[use], columns, eps)
        ref_depth = np.sort(np.array(support) / columns * RANGE_M)
        assert res.count[p] == len(support)
        np.testing.assert_allclose(res.depth[p, : len(support)], ref_depth, atol=1e-9)
        np.testing.assert_allclose(res.residual[p], resid, rtol=1e-8)
        got = np.sort(res.amplitude[p, : len(support)])
        np.testing.assert_allclose(got, np.sort(np.abs(coef)), rtol=1e-8)


def _reference_with_order(z, positions, columns, eps):
    psi = np.exp(2j * np.pi * np.outer(positions, np.arange(columns)) / columns)
    residual = z.copy()
    support: list[int] = []
    coef = np.zeros(0, dtype=complex)
    while len(support) < 3 and np.sum(np.abs(residual) ** 2) > eps[len(support)]:
        corr = psi.conj().T @ residual
        support.append(int(np.argmax(np.abs(corr))))
        coef = np.linalg.lstsq(psi[:, support], z, rcond=None)[0]
        residual = z - psi[:, support] @ coef
    return support, coef, float(np.sum(np.abs(residual) ** 2))


def test_reference_omp_runs_k_atoms_without_noise_threshold() -> None:
    rng = np.random.default_rng(2)
    f = nominal_frequencies()
    depth, amp = random_paths(rng, 2, 3, max_depth_m=30.0)
    z = synth(f, depth, amp)
    res = decompose(z, f, 3, method="omp", noise_sigma=TINY_SIGMA, omp_columns=8192)
    for p in range(2):
        support, _, _ = reference_omp(z[p], np.arange(77), 8192, 3, 0.0)
        np.testing.assert_allclose(res.depth[p], np.sort(np.array(support) / 8192 * RANGE_M))


def test_omp_is_exact_for_one_path_on_its_dictionary_grid() -> None:
    f = nominal_frequencies()
    columns = 62832
    atoms = np.array([[95], [1234], [40000], [62831]])
    depth = atoms / columns * RANGE_M
    amp = np.array([[100.0], [60j], [-40.0], [3.0 - 4j]])
    res = decompose(synth(f, depth, amp), f, 3, method="omp", noise_sigma=TINY_SIGMA)
    assert np.all(res.count == 1)
    np.testing.assert_allclose(res.depth[:, :1], depth, atol=1e-9)
    np.testing.assert_allclose(res.amplitude[:, :1], np.abs(amp), rtol=1e-9)
    np.testing.assert_allclose(res.phase[:, :1], np.angle(amp), atol=1e-9)


def test_omp_has_a_bias_floor_that_the_default_method_does_not() -> None:
    # The paper's geometry, noiseless: OMP's on-grid support leaks between paths.
    rng = np.random.default_rng(3)
    f = pll_frequencies()
    depth = np.tile([0.30, 3.68, 8.07], (16, 1))
    amp = np.array([0.25, 0.17, 0.16]) * 1000 * np.exp(1j * rng.uniform(0, 2 * np.pi, (16, 3)))
    z = synth(f, depth, amp)
    omp = decompose(z, f, 3, method="omp", noise_sigma=TINY_SIGMA)
    auto = decompose(z, f, 3, noise_sigma=TINY_SIGMA)
    omp_err = np.sqrt(np.mean((omp.depth - depth) ** 2))
    auto_err = np.sqrt(np.mean((auto.depth - depth) ** 2))
    assert omp_err > 0.02  # centimetres to decimetres
    assert auto_err < 1e-6
    assert omp.converged.all() and not omp.merged.any()


def test_omp_without_noise_level_picks_the_order_from_its_residual() -> None:
    rng = np.random.default_rng(4)
    f = nominal_frequencies()
    depth, amp = random_paths(rng, 6, 3, amplitude_range=(200.0, 300.0))
    depth[:3, 2] = np.nan  # three pixels with two paths
    z = synth(f, depth, amp, 2.0, rng)
    res = decompose(z, f, 3, method="omp", omp_columns=16384)
    # OMP's own residual keeps leakage, so only check it is sane and finite.
    assert np.all(res.count >= 2)
    assert np.all(np.isfinite(res.noise_sigma)) and np.all(res.noise_sigma > 0)


def test_omp_with_calibration_weights() -> None:
    f = nominal_frequencies()
    atoms = np.array([[95], [40000]])
    depth = atoms / 62832 * RANGE_M
    amp = np.array([[100.0], [-40.0j]])
    h = np.exp(1j * 0.3 * np.arange(77)) / np.sqrt(1 + (f / 80e6) ** 2)
    z = synth(f, depth, amp) * h
    res = decompose(z, f, 3, method="omp", noise_sigma=TINY_SIGMA, calibration=h)
    assert np.all(res.count == 1)
    np.testing.assert_allclose(res.depth[:, :1], depth, atol=1e-9)
    np.testing.assert_allclose(res.amplitude[:, :1], np.abs(amp), rtol=1e-9)
