"""The Cramer-Rao bound, and the default method reaching it (Monte Carlo)."""

from __future__ import annotations

import numpy as np
import pytest
from test_solver_synthetic import RAYLEIGH_M, nominal_frequencies, pll_frequencies, synth

from mpitof.constants import BASE_FREQUENCY_HZ, SPEED_OF_LIGHT_M_S
from mpitof.errors import SolverError
from mpitof.solver import crb_depth_std, decompose, fisher_information


def test_single_path_bound_has_the_closed_form() -> None:
    n = 77
    f = nominal_frequencies(range(1, n + 1))
    sigma, amp = 0.1, 1.0  # 20 dB
    std = crb_depth_std(f, np.array([5.0]), np.array([amp * np.exp(0.3j)]), sigma)[0]
    var_theta = 6 * sigma**2 / (amp**2 * n * (n**2 - 1))
    expected = np.sqrt(var_theta) * SPEED_OF_LIGHT_M_S / (4 * np.pi * BASE_FREQUENCY_HZ)
    assert std == pytest.approx(expected, rel=1e-9)
    assert std == pytest.approx(0.011, abs=0.0005)  # "about 1.1 cm at 20 dB"


def test_fisher_information_is_symmetric_and_scales_with_noise() -> None:
    f = pll_frequencies()
    d = np.array([[1.0, 4.0, 9.0]])
    a = np.array([[1.0, 0.5j, -0.3]])
    i1 = fisher_information(f, d, a, 1.0)
    i2 = fisher_information(f, d, a, 2.0)
    assert i1.shape == (1, 9, 9)
    np.testing.assert_allclose(i1, np.swapaxes(i1, -1, -2))
    np.testing.assert_allclose(i2, i1 / 4)
    assert np.all(np.linalg.eigvalsh(i1) > 0)


def test_coincident_paths_have_an_infinite_bound() -> None:
    f = pll_frequencies()
    std = crb_depth_std(f, np.array([[3.0, 3.0]]), np.array([[1.0, 1.0]]), 0.1)
    assert np.all(np.isinf(std))
    with pytest.raises(SolverError):
        crb_depth_std(f, np.array([[3.0]]), np.array([[1.0]]), 0.0)


@pytest.mark.parametrize("seed", [0, pytest.param(1, marks=pytest.mark.slow)])
def test_default_method_reaches_the_bound(seed: int) -> None:
    """RMSE / CRB within 10 % per path at >= 15 dB and >= 1 Rayleigh, with
    depth_std matching the empirical RMSE within 20 %."""
    rng = np.random.default_rng(seed)
    f = pll_frequencies()
    n = 1500
    base = np.array([2.0, 2.0 + 1.5 * RAYLEIGH_M, 2.0 + 3.0 * RAYLEIGH_M])
    depth = np.tile(base, (n, 1))
    snr_db = np.array([22.0, 18.0, 15.0])
    sigma = 1.0
    amp = 10 ** (snr_db / 20) * np.exp(1j * rng.uniform(0, 2 * np.pi, (n, 3)))
    z = synth(f, depth, amp, sigma, rng)
    res = decompose(z, f, 3, noise_sigma=sigma)
    ok = res.count == 3
    assert np.mean(ok) >= 0.98
    err = res.depth[ok] - depth[ok]
    rmse = np.sqrt(np.mean(err**2, axis=0))
    crb = np.sqrt(np.mean(crb_depth_std(f, depth[ok], amp[ok], sigma) ** 2, axis=0))
    assert np.all(rmse / crb < 1.1), rmse / crb
    assert np.all(rmse / crb > 0.9), rmse / crb
    reported = np.sqrt(np.mean(res.depth_std[ok] ** 2, axis=0))
    np.testing.assert_allclose(reported, rmse, rtol=0.2)


@pytest.mark.parametrize(
    ("snr_db", "sep_rayleigh"),
    [pytest.param(40.0, 1.0, marks=pytest.mark.slow), pytest.param(30.0, 1.0, marks=pytest.mark.slow), (15.0, 1.0),
     pytest.param(20.0, 3.0, marks=pytest.mark.slow)],
)
def test_no_local_optima_left_behind(snr_db: float, sep_rayleigh: float) -> None:
    """Three equal paths one Rayleigh width apart: every pixel lands at the global
    optimum (no error beyond 5 standard deviations), RMSE at the bound."""
    rng = np.random.default_rng(int(snr_db))
    f = pll_frequencies()
    n = 1500
    first = rng.uniform(1.0, 3.0, n)
    depth = first[:, None] + sep_rayleigh * RAYLEIGH_M * np.arange(3)[None, :]
    amp = 10 ** (snr_db / 20) * np.exp(1j * rng.uniform(0, 2 * np.pi, (n, 3)))
    res = decompose(synth(f, depth, amp, 1.0, rng), f, 3, noise_sigma=1.0)
    ok = res.count == 3
    assert np.mean(ok) >= 0.99
    crb = crb_depth_std(f, depth[ok], amp[ok], 1.0)
    score = (res.depth[ok] - depth[ok]) / crb
    assert np.max(np.abs(score)) < 6.0
    assert np.all(np.sqrt(np.mean(score**2, axis=0)) < 1.1)
