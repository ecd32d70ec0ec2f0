"""Frequency grid inference and the batched model engine (fast path vs exact)."""

from __future__ import annotations

import numpy as np
import pytest
from test_solver_synthetic import RANGE_M, RAYLEIGH_M, nominal_frequencies, pll_frequencies, synth

from mpitof.constants import BASE_FREQUENCY_HZ
from mpitof.errors import SolverError
from mpitof.solver import FrequencyGrid
from mpitof.solver.model import Block, SweepModel
from mpitof.solver.smallsolve import cho_solve, cholesky, inverse_diagonal, solve_hermitian


def test_grid_of_the_paper() -> None:
    g = FrequencyGrid.from_frequencies(pll_frequencies())
    assert (g.step, g.first_index, g.span, g.size) == (1, 1, 77, 77)
    np.testing.assert_array_equal(g.index, np.arange(1, 78))
    assert g.depth_range_m == pytest.approx(188.86, abs=0.01)
    assert g.rayleigh_m == pytest.approx(2.45, abs=0.01)
    assert not g.is_nominal
    assert FrequencyGrid.from_frequencies(nominal_frequencies()).is_nominal


def test_grid_of_a_subset_in_sweep_order() -> None:
    idx = np.array([40, 10, 16, 4, 22])
    g = FrequencyGrid.from_frequencies(idx * BASE_FREQUENCY_HZ * (1 + 3e-5))
    assert (g.step, g.first_index, g.span) == (6, 4, 7)
    np.testing.assert_array_equal(g.positions, [6, 1, 2, 0, 3])
    # A common scale error is an exact alias: the range is c / (2 g f0 (1 + 3e-5)).
    assert g.depth_range_m == pytest.approx(RANGE_M / 6 / (1 + 3e-5), rel=1e-12)
    assert g.rayleigh_m == pytest.approx(g.depth_range_m / 7, rel=1e-12)
    assert g.exact_aliases


def test_period_of_read_back_frequencies_is_fitted() -> None:
    """The PLL's frequencies are not multiples of one frequency: the period is the
    least-squares shift that maps the model onto itself."""
    f = pll_frequencies()
    g = FrequencyGrid.from_frequencies(f)
    nominal = FrequencyGrid.from_frequencies(nominal_frequencies())
    assert nominal.theta_period == 2 * np.pi and nominal.exact_aliases
    assert nominal.depth_range_m == pytest.approx(RANGE_M, rel=1e-15)
    assert g.depth_range_m == pytest.approx(188.868, abs=1e-3)
    assert not g.exact_aliases and 0.01 < g.alias_mismatch < 0.05
    # No other shift maps the model closer onto itself.
    nu = g.nu
    def misfit(period: float) -> float:
        r = period * nu - 2 * np.pi * g.index
        return float(np.sum((r - r.mean()) ** 2))
    for eps in (1e-6, -1e-6):
        assert misfit(g.theta_period) < misfit(g.theta_period * (1 + eps))
    # Moving a path one period up keeps its model to the mismatch, with the
    # amplitude turned back by alias_phase.
    theta = 0.3
    e0 = np.exp(1j * theta * nu)
    e1 = np.exp(1j * (theta + g.theta_period) * nu) * np.exp(-1j * g.alias_phase)
    assert np.max(np.abs(np.angle(e1 / e0))) <= g.alias_mismatch + 1e-12


def test_depth_theta_round_trip_wraps() -> None:
    g = FrequencyGrid.from_frequencies(nominal_frequencies())
    d = np.array([0.0, 1.0, RANGE_M - 1e-9, RANGE_M + 2.0, -1.0])
    back = g.depth_from_theta(g.theta_from_depth(d))
    np.testing.assert_allclose(back, [0.0, 1.0, RANGE_M - 1e-9, 2.0, RANGE_M - 1.0], atol=1e-9)
    assert np.all(back < g.depth_range_m)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"frequency_hz": [1e6, 2e6], "base_frequency_hz": 0}, "base_frequency_hz"),
        ({"frequency_hz": [0.7937e6, 1.6e6], "frequency_rtol": 0.5}, "frequency_rtol"),
        ({"frequency_hz": [[1.0, 2.0]]}, "1-D"),
        ({"frequency_hz": ["a", "b"]}, "numbers"),
        ({"frequency_hz": [0.3e6, 0.7937e6]}, "off the n\\*f0 grid"),
    ],
)
def test_grid_errors(kwargs: dict, match: str) -> None:
    with pytest.raises(SolverError, match=match):
        FrequencyGrid.from_frequencies(**kwargs)


def test_far_off_frequencies_fall_back_to_exact_exponentials() -> None:
    # 9e-4 relative error: too far for the Taylor series, within the tolerance.
    f = nominal_frequencies() * (1 + 9e-4 * np.cos(np.arange(77)))
    model = SweepModel(FrequencyGrid.from_frequencies(f))
    assert model.exact
    rng = np.random.default_rng(0)
    depth = np.array([[2.0, 9.0, 30.0]] * 4)
    amp = 100 * np.exp(1j * rng.uniform(0, 6, (4, 3)))
    from mpitof.solver import decompose

    res = decompose(synth(f, depth, amp), f, 3, noise_sigma=1e-9)
    np.testing.assert_allclose(res.depth, depth, atol=1e-6)


@pytest.mark.parametrize("masked", [False, True])
@pytest.mark.parametrize("indices", [range(1, 78), [2, 3, 5, 8, 9, 10, 12, 13, 14, 20, 21, 25]])
def test_fast_model_agrees_with_direct_exponentials(masked: bool, indices) -> None:
    f = pll_frequencies(indices)
    grid = FrequencyGrid.from_frequencies(f)
    fast, exact = SweepModel(grid), SweepModel(grid, exact=True)
    assert not fast.exact and fast.max_order > 0
    rng = np.random.default_rng(1)
    n, k = 50, 3
    z = rng.standard_normal((n, f.size)) + 1j * rng.standard_normal((n, f.size))
    keep = rng.random((n, f.size)) > 0.1 if masked else None
    block = Block.build(fast, z, keep)
    theta = rng.uniform(-0.5, 2 * np.pi / grid.step + 0.5, (k, n))
    a, b = fast.evaluate(block, theta), exact.evaluate(block, theta)
    scale = np.max(np.abs(b.gram), axis=(0, 1, 2))
    np.testing.assert_allclose(a.gram / scale, b.gram / scale, atol=1e-10)
    np.testing.assert_allclose(a.b, b.b, atol=1e-9 * np.abs(b.b).max())
    np.testing.assert_allclose(a.t1, b.t1, atol=1e-9 * np.abs(b.t1).max())
    np.testing.assert_allclose(a.residual, b.residual, rtol=1e-8)
    ha, ga = fast.normal_equations(a)
    hb, gb = exact.normal_equations(b)
    np.testing.assert_allclose(ha, hb, rtol=1e-6, atol=1e-8 * np.abs(hb).max())
    np.testing.assert_allclose(ga, gb, rtol=1e-6, atol=1e-8 * np.abs(gb).max())


def test_gradient_is_the_derivative_of_the_residual() -> None:
    f = pll_frequencies()
    grid = FrequencyGrid.from_frequencies(f)
    model = SweepModel(grid)
    rng = np.random.default_rng(2)
    depth = np.array([[1.0, 5.0, 12.0]] * 8)
    z = synth(f, depth, 50 * np.exp(1j * rng.uniform(0, 6, (8, 3))), 2.0, rng)
    block = Block.build(model, z, None)
    theta = grid.theta_from_depth(depth.T) + 1e-3 * rng.standard_normal((3, 8))
    _, grad = model.normal_equations(model.evaluate(block, theta))
    h = 1e-7
    for k in range(3):
        up, down = theta.copy(), theta.copy()
        up[k] += h
        down[k] -= h
        num = (model.evaluate(block, up).residual - model.evaluate(block, down).residual) / (2 * h)
        np.testing.assert_allclose(-2 * grad[k], num, rtol=1e-4)


def test_residual_vectors_match_the_residual_energy() -> None:
    f = pll_frequencies()
    model = SweepModel(FrequencyGrid.from_frequencies(f))
    rng = np.random.default_rng(3)
    z = rng.standard_normal((10, 77)) + 1j * rng.standard_normal((10, 77))
    block = Block.build(model, z, None)
    theta = rng.uniform(0, 1, (2, 10))
    ev = model.evaluate(block, theta)
    r = model.residual_vectors(block, theta, ev.a)
    np.testing.assert_allclose(np.sum(np.abs(r) ** 2, axis=0), ev.residual, rtol=1e-10)


def test_weighted_model_is_weighted_least_squares() -> None:
    f = pll_frequencies()
    grid = FrequencyGrid.from_frequencies(f)
    w = np.linspace(1.0, 0.2, 77)
    model = SweepModel(grid, weights=w)
    rng = np.random.default_rng(4)
    z = rng.standard_normal((5, 77)) + 1j * rng.standard_normal((5, 77))
    theta = rng.uniform(0, 1, (2, 5))
    ev = model.evaluate(Block.build(model, z, None), theta)
    for p in range(5):
        e = np.exp(1j * np.outer(f / grid.base_frequency_hz, theta[:, p]))
        sw = np.sqrt(w)[:, None]
        coef = np.linalg.lstsq(e * sw, z[p] * sw[:, 0], rcond=None)[0]
        np.testing.assert_allclose(ev.a[:, p], coef, rtol=1e-8)
        np.testing.assert_allclose(ev.residual[p], np.sum(w * np.abs(z[p] - e @ coef) ** 2), rtol=1e-8)


def test_small_hermitian_solves() -> None:
    rng = np.random.default_rng(5)
    k, n = 4, 200
    m = rng.standard_normal((n, k, k)) + 1j * rng.standard_normal((n, k, k))
    a = m @ np.conj(np.swapaxes(m, 1, 2)) + 0.1 * np.eye(k)
    b = rng.standard_normal((n, k)) + 1j * rng.standard_normal((n, k))
    x = solve_hermitian(np.moveaxis(a, 0, -1), b.T)
    np.testing.assert_allclose(x.T, np.linalg.solve(a, b[..., None])[..., 0], rtol=1e-8, atol=1e-10)
    low = cholesky(np.moveaxis(a, 0, -1))
    rhs = rng.standard_normal((k, 3, n)) + 0j
    np.testing.assert_allclose(
        np.moveaxis(cho_solve(low, rhs), -1, 0), np.linalg.solve(a, np.moveaxis(rhs, -1, 0)), rtol=1e-7,
        atol=1e-9,
    )
    real = a.real + 0.0
    d = inverse_diagonal(np.moveaxis(real, 0, -1))
    np.testing.assert_allclose(d.T, np.diagonal(np.linalg.inv(real), axis1=1, axis2=2), rtol=1e-8)
    # Singular and indefinite matrices give finite answers.
    bad = np.zeros((2, 2, 3))
    bad[0, 0, 1] = -5.0
    bad[0, 1, 2] = bad[1, 0, 2] = 1.0
    assert np.all(np.isfinite(solve_hermitian(bad, np.ones((2, 3)))))


def test_rayleigh_constant_used_by_the_tests() -> None:
    assert RAYLEIGH_M == pytest.approx(FrequencyGrid.from_frequencies(nominal_frequencies()).rayleigh_m)
