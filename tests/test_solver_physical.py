"""The physical model: real, non-negative amplitudes on calibrated data, its
Cramer-Rao bound (half the complex model's for one path) and the solver at it."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.optimize
from test_solver_synthetic import nominal_frequencies, pll_frequencies

from mpitof.constants import SPEED_OF_LIGHT_M_S
from mpitof.emulator.waveform import CorrelationWaveform
from mpitof.errors import SolverError
from mpitof.solver import crb_depth_std, decompose, fisher_information
from mpitof.solver.harmonics import Harmonics
from mpitof.solver.nnls import nnls

F77 = nominal_frequencies(range(1, 78))
W77 = 4.0 * np.pi * F77 / SPEED_OF_LIGHT_M_S


def test_single_path_bounds_complex_and_physical() -> None:
    """77 frequencies, amplitude 1, sigma 0.1: 10.9 mm complex, 5.4 mm physical."""
    d, a, sigma = np.array([5.0]), np.array([1.0]), 0.1
    complex_std = crb_depth_std(F77, d, a, sigma)[0]
    physical_std = crb_depth_std(F77, d, a, sigma, amplitudes="physical")[0]
    assert complex_std == pytest.approx(0.0109, abs=0.0001)
    assert physical_std == pytest.approx(0.0054, abs=0.0001)
    # Closed form: the amplitude no longer absorbs a phase ramp.
    assert physical_std == pytest.approx(sigma / np.sqrt(2.0 * np.sum(W77**2)), rel=1e-9)
    assert fisher_information(F77, d, a, sigma, amplitudes="physical").shape == (2, 2)


def test_zero_amplitude_path_leaves_the_others_finite() -> None:
    f = pll_frequencies()
    for amplitudes in ("complex", "physical"):
        alone = crb_depth_std(f, np.array([[5.0]]), np.array([[1.0]]), 0.1, amplitudes=amplitudes)
        std = crb_depth_std(
            f, np.array([[5.0, 9.0, 5.0]]), np.array([[1.0, 0.0, 0.0]]), 0.1, amplitudes=amplitudes
        )
        assert np.isinf(std[0, 1]) and np.isinf(std[0, 2])
        assert std[0, 0] == pytest.approx(alone[0, 0], rel=1e-9)


def test_harmonics_add_information() -> None:
    f = pll_frequencies()
    wf = CorrelationWaveform.for_board("EMU-00000001", "square")
    harm = Harmonics.from_waveform_coefficients(wf.coefficients(f), wf.harmonics())
    d, a = np.array([[2.0, 6.0]]), np.array([[1.0, 0.5]])
    plain = crb_depth_std(f, d, a, 0.1)
    with_h = crb_depth_std(f, d, a, 0.1, harmonics=harm)
    assert np.all(np.isfinite(with_h)) and np.all(with_h < plain)
    with pytest.raises(SolverError, match="'complex', 'physical'"):
        crb_depth_std(f, d, a, 0.1, amplitudes="real")


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("k", [1, 2, 3, 5, 8])
def test_nnls_matches_the_reference(seed: int, k: int) -> None:
    rng = np.random.default_rng([seed, k])
    m = rng.standard_normal((200, 2 * k + 3, k))
    y = rng.standard_normal((200, 2 * k + 3))
    x = nnls(np.einsum("afi,afj->ija", m, m), np.einsum("afi,af->ia", m, y))
    ref = np.stack([scipy.optimize.nnls(m[i], y[i])[0] for i in range(200)], axis=1)
    np.testing.assert_allclose(x, ref, atol=1e-9)
    assert np.all(x >= 0.0)


@pytest.mark.parametrize("seed", [0, 1])
def test_physical_model_reaches_its_bound(seed: int) -> None:
    """One path, amplitude 1, sigma 0.1, PLL frequencies, 3000 pixels: the
    physical model's depth RMSE is within 1.2x of its bound and at most 0.6x
    the complex model's on the same data."""
    rng = np.random.default_rng(seed)
    f = pll_frequencies()
    n, sigma = 3000, 0.1
    depth = rng.uniform(1.0, 20.0, n)
    w = 4.0 * np.pi * f / SPEED_OF_LIGHT_M_S
    z = np.exp(1j * depth[:, None] * w)
    z += sigma / np.sqrt(2) * (rng.standard_normal(z.shape) + 1j * rng.standard_normal(z.shape))
    rmse = {}
    for amplitudes in ("complex", "physical"):
        res = decompose(z, f, 1, noise_sigma=sigma, amplitudes=amplitudes)
        assert np.all(res.count == 1)
        rmse[amplitudes] = np.sqrt(np.mean((res.depth[:, 0] - depth) ** 2))
        bound = crb_depth_std(f, depth[:, None], np.ones((n, 1)), sigma, amplitudes=amplitudes)
        bound_rms = np.sqrt(np.mean(bound**2))
        assert rmse[amplitudes] <= 1.2 * bound_rms
        # The reported error bar follows the model in use.
        assert np.sqrt(np.mean(res.depth_std[:, 0] ** 2)) == pytest.approx(bound_rms, rel=0.05)
        if amplitudes == "physical":
            assert np.all(res.phase[:, 0] == 0.0)
            assert np.mean(res.amplitude[:, 0]) == pytest.approx(1.0, abs=0.01)
    assert rmse["physical"] <= 0.6 * rmse["complex"]


def test_noise_free_paths_are_recovered() -> None:
    f = pll_frequencies()
    w = 4.0 * np.pi * f / SPEED_OF_LIGHT_M_S
    depth = np.array([[1.5, 7.25], [0.4, 30.0]])
    amp = np.array([[1.0, 0.4], [2.0, 0.05]])
    z = np.einsum("pk,pkf->pf", amp, np.exp(1j * depth[..., None] * w))
    res = decompose(z, f, 3, noise_sigma=0.0, amplitudes="physical")
    np.testing.assert_array_equal(res.count, [2, 2])
    np.testing.assert_allclose(res.depth[:, :2], depth, atol=1e-6)
    np.testing.assert_allclose(res.amplitude[:, :2], amp, rtol=1e-6)


def test_a_negative_return_is_not_a_path() -> None:
    """Data no non-negative amplitude explains: no path, and flagged."""
    w = 4.0 * np.pi * F77 / SPEED_OF_LIGHT_M_S
    z = -np.exp(1j * 3.0 * w)[None, :]
    res = decompose(z, F77, 1, noise_sigma=0.01, amplitudes="physical")
    assert res.count[0] == 0 and res.misfit[0]
    assert np.all(np.isnan(res.depth))
    # The complex model takes it as a path with phase pi.
    res = decompose(z, F77, 1, noise_sigma=0.01)
    assert res.count[0] == 1 and not res.misfit[0]
    assert abs(abs(res.phase[0, 0]) - np.pi) < 1e-3

