"""Harmonic atoms: the N-bucket fold of a square board's correlation against the
emulator, the atoms themselves, and the ghost-free decompositions they give
(the square board with ``SystemResponse.none()``: exact harmonics, no other error)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from test_solver_synthetic import pll_frequencies

from mpitof.constants import BASE_FREQUENCY_HZ, SPEED_OF_LIGHT_M_S
from mpitof.emulator.response import SystemResponse
from mpitof.emulator.scene import Scene
from mpitof.emulator.sensor import SensorModel
from mpitof.emulator.waveform import CorrelationWaveform, bucket_phasor
from mpitof.errors import SolverError
from mpitof.solver import FrequencyGrid, crb_depth_std, decompose, estimate_noise_sigma, phasors
from mpitof.solver.atoms import AtomModel
from mpitof.solver.harmonics import Harmonics, signed_orders

SERIAL = "EMU-00000001"
T_US = 47_000.0
F77 = np.arange(1, 78) * BASE_FREQUENCY_HZ
SQUARE = CorrelationWaveform.for_board(SERIAL, "square")


def board_harmonics(freq: np.ndarray, n_buckets: int = 4) -> Harmonics:
    return Harmonics.from_waveform_coefficients(
        SQUARE.coefficients(freq), SQUARE.harmonics(), n_buckets
    )


def square_sensor(scene: str, overrides: dict[str, str] | None = None, seed: int = 1) -> SensorModel:
    return SensorModel(
        Scene.load(scene, overrides), seed=seed, response=SystemResponse.none(), waveform=SQUARE
    )


@pytest.mark.parametrize("n_buckets", [4, 8])
def test_fold_rule_matches_the_emulator(n_buckets: int) -> None:
    """Noise-free N-bucket phasors of a flat wall are kappa Gamma times the folded atom."""
    sensor = square_sensor("flat", {"distance_m": "2.3", "width": "4", "height": "3"})
    harm = board_harmonics(F77, n_buckets)
    np.testing.assert_array_equal(harm.orders, signed_orders(15, n_buckets))
    w = 4.0 * math.pi * F77 / SPEED_OF_LIGHT_M_S
    atom = np.exp(1j * w * 2.3) + np.sum(
        harm.coefficients * np.exp(1j * harm.orders[None, :] * w[:, None] * 2.3), axis=1
    )
    _, gamma = sensor.true_components()
    expected = sensor.phasor_scale(T_US) * gamma[..., :1] * atom
    z = np.stack(
        [bucket_phasor(sensor.expected_counts(f, T_US, n_buckets=n_buckets)) for f in F77], axis=-1
    )
    assert np.max(np.abs(z - expected)) <= 1e-9 * np.max(np.abs(expected))


def test_fold_keeps_orders_that_reach_the_fundamental() -> None:
    c = np.array([[1.0, 0.1 + 0.02j, 0.04 - 0.01j, 0.02j]])
    h = Harmonics.from_waveform_coefficients(c, np.array([1, 3, 5, 7]), 4)
    np.testing.assert_array_equal(h.orders, [-3, 5, -7])
    np.testing.assert_allclose(h.coefficients, [[0.1 - 0.02j, 0.04 - 0.01j, -0.02j]])
    h8 = Harmonics.from_waveform_coefficients(c, np.array([1, 3, 5, 7]), 8)
    np.testing.assert_array_equal(h8.orders, [-7])
    np.testing.assert_allclose(h8.coefficients, [[-0.02j]])


@pytest.mark.parametrize(
    "args",
    [
        (np.ones((2, 2)), np.array([1, 3, 5])),  # shape
        (np.ones((2, 2)), np.array([0, 3])),  # order < 1
        (np.ones((2, 2)), np.array([1.0, 3.0])),  # not integers
    ],
)
def test_fold_rejects_bad_input(args) -> None:
    with pytest.raises(SolverError):
        Harmonics.from_waveform_coefficients(*args)
    with pytest.raises(SolverError, match="n_buckets"):
        Harmonics.from_waveform_coefficients(np.ones((2, 2)), np.array([1, 3]), 2)


@pytest.mark.parametrize(
    ("orders", "coefficients", "match"),
    [
        (np.array([-3, 1]), np.zeros((4, 2)), "fundamental"),
        (np.array([-3, -3]), np.zeros((4, 2)), "distinct"),
        (np.array([-3, 5]), np.zeros((4, 3)), "shape"),
        (np.array([-3.0]), np.zeros((4, 1)), "integer"),
        (np.array([-3]), np.full((4, 1), np.nan), "finite"),
    ],
)
def test_harmonics_reject_bad_values(orders, coefficients, match: str) -> None:
    with pytest.raises(SolverError, match=match):
        Harmonics(orders, coefficients)


def test_negligible_orders_are_skipped() -> None:
    h = Harmonics(np.array([-3, 5, -7]), np.array([[0.1, 1e-9, 0.02]] * 3))
    kept = h.significant()
    np.testing.assert_array_equal(kept.orders, [-3, -7])
    assert kept.frequency_count == 3


def test_atoms_match_the_direct_formula() -> None:
    """The fast columns (power tables, Horner, PLL series, single-precision
    ghosts) against exp() of every term, and their derivative against a
    central difference."""
    freq = pll_frequencies()
    harm = board_harmonics(freq)
    model = AtomModel(FrequencyGrid.from_frequencies(freq), harmonics=harm)
    rng = np.random.default_rng(4)
    theta = rng.uniform(-0.5, 2 * model.grid.theta_period, (3, 50))
    x = model.atoms(theta)  # (A, 2K, width)
    nu = model.grid.nu
    pos = model.grid.positions

    def direct(th: np.ndarray) -> np.ndarray:
        e = np.exp(1j * th[..., None] * nu)
        for s, b in zip(harm.orders, harm.coefficients.T, strict=True):
            e = e + b * np.exp(1j * s * th[..., None] * nu)
        return e  # (K, A, F)

    e = np.moveaxis(direct(theta), 0, 1)  # (A, K, F)
    np.testing.assert_allclose(x[:, :3, pos], e, atol=1e-7, rtol=0)
    h = 1e-6
    de = np.moveaxis((direct(theta + h) - direct(theta - h)) / (2 * h), 0, 1)
    np.testing.assert_allclose(x[:, 3:, pos], de, atol=1e-4 * np.max(np.abs(de)), rtol=0)
    absent = np.setdiff1d(np.arange(model.width), pos)
    assert absent.size and np.all(x[:, :, absent] == 0.0)


def test_gapped_sweep_with_harmonics() -> None:
    """Every third index from 2 (grid gaps, places without a frequency): one
    path with its ghosts is one path."""
    freq = pll_frequencies(range(2, 230, 3))
    harm = board_harmonics(freq)
    w = 4.0 * math.pi * freq / SPEED_OF_LIGHT_M_S
    rng = np.random.default_rng(9)
    depth = rng.uniform(0.5, 20.0, 200)
    phase = depth[:, None] * w
    z = 2.0 * np.exp(1j * phase)
    for s, b in zip(harm.orders, harm.coefficients.T, strict=True):
        z += 2.0 * b * np.exp(1j * s * phase)
    z += 0.05 * (rng.standard_normal(z.shape) + 1j * rng.standard_normal(z.shape))
    res = decompose(z, freq, 3, noise_sigma=0.05 * math.sqrt(2.0), harmonics=harm)
    assert np.mean(res.count == 1) >= 0.99
    period = res.depth_range_m
    err = np.abs(np.mod(res.depth[:, 0] - depth + period / 2, period) - period / 2)
    assert np.all(err[res.count == 1] < 0.01)


def test_harmonics_must_cover_the_sweep_and_auto_only() -> None:
    z = np.zeros((2, F77.size), dtype=np.complex128)
    short = board_harmonics(F77[:10])
    with pytest.raises(SolverError, match="10 frequencies"):
        decompose(z, F77, 1, harmonics=short)
    with pytest.raises(SolverError, match="Harmonics"):
        decompose(z, F77, 1, harmonics=np.ones((77, 2)))  # type: ignore[arg-type]
    with pytest.raises(SolverError, match="omp"):
        decompose(z, F77, 1, method="omp", harmonics=board_harmonics(F77))
    with pytest.raises(SolverError, match="omp"):
        decompose(z, F77, 1, method="omp", amplitudes="physical")
    with pytest.raises(SolverError, match="'complex', 'physical'"):
        decompose(z, F77, 1, amplitudes="real")


def flat_wall(seed: int) -> tuple[np.ndarray, np.ndarray]:
    sensor = square_sensor("flat", {"distance_m": "2", "width": "40", "height": "50"}, seed)
    raw = np.stack([sensor.render(f, T_US, frequency_index=i) for i, f in enumerate(F77)])
    return phasors(raw), math.sqrt(2.0) * sensor.noise_sigma(F77[0], T_US)


@pytest.mark.parametrize("seed", [1, pytest.param(2, marks=pytest.mark.slow)])
def test_ghost_rate_on_a_flat_wall(seed: int) -> None:
    """2000 pixels, one path at 2 m: with the board's harmonics at most 1 % get
    more than one path; without them nearly all do."""
    z, sigma = flat_wall(seed)
    harm = board_harmonics(F77)
    plain = decompose(z, F77, 5, noise_sigma=sigma)
    assert np.mean(plain.count > 1) >= 0.95
    for amplitudes in ("complex", "physical"):
        res = decompose(z, F77, 5, noise_sigma=sigma, harmonics=harm, amplitudes=amplitudes)
        assert np.mean(res.count > 1) <= 0.01
        one = res.count == 1
        assert np.all(np.abs(res.depth[one, 0] - 2.0) < 0.005)
        assert np.mean(res.misfit) <= 0.01


@pytest.mark.slow
def test_paper_scene_on_the_square_board() -> None:
    """The paper's three layers through the square board, full frame: counts 3
    left and 2 right in >= 99 % of pixels and every layer within 1 cm."""
    freq = pll_frequencies()
    sensor = square_sensor("paper")
    raw = np.stack([sensor.render(f, T_US, frequency_index=i) for i, f in enumerate(freq)])
    z = phasors(raw)
    sigma = estimate_noise_sigma(raw)
    res = decompose(z, freq, 3, noise_sigma=sigma, harmonics=board_harmonics(freq))
    half = res.count.shape[1] // 2
    assert np.mean(res.count[:, :half] == 3) >= 0.99
    assert np.mean(res.count[:, half:] == 2) >= 0.99
    depth, _ = sensor.true_components()
    truth = np.sort(depth, axis=-1)  # NaN last, as the solver's absent paths
    ok = res.count == np.isfinite(truth).sum(axis=-1)
    assert np.mean(ok) >= 0.99
    err = np.abs(res.depth - truth)[ok[..., None] & np.isfinite(truth)]
    assert np.mean(err < 0.01) >= 0.99


def test_harmonics_after_a_system_response() -> None:
    """The board's own response h(f) divided out (weights |h|^2 in the fit): the
    ghosts of harmonic m keep the response's phase (m - 1) arg h beyond the
    fundamental's, and with them folded into the coefficients the wall is
    ghost-free again."""
    response = SystemResponse.for_board(SERIAL)
    sensor = SensorModel(
        Scene.load("flat", {"distance_m": "2", "width": "20", "height": "25"}),
        seed=3,
        response=response,
        waveform=SQUARE,
    )
    raw = np.stack([sensor.render(f, T_US, frequency_index=i) for i, f in enumerate(F77)])
    z = phasors(raw)
    sigma = math.sqrt(2.0) * sensor.noise_sigma(F77[0], T_US)
    h = response.h(F77)
    rot = h / np.abs(h)
    c = SQUARE.coefficients(F77)
    orders, columns = [], []
    for i, m in enumerate(SQUARE.harmonics().tolist()):
        if m % 4 == 1 and m > 1:
            orders.append(m)
            columns.append(c[:, i] * rot ** (m - 1))
        elif m % 4 == 3:
            orders.append(-m)
            columns.append(np.conj(c[:, i] * rot**m) / rot)
    harm = Harmonics(np.array(orders), np.stack(columns, axis=1))
    assert np.abs(h).std() > 0.01  # the weights are not all 1
    for amplitudes in ("complex", "physical"):
        res = decompose(
            z, F77, 5, noise_sigma=sigma, calibration=h, harmonics=harm, amplitudes=amplitudes
        )
        assert np.mean(res.count == 1) >= 0.99
        assert np.mean(np.abs(res.depth[..., 0] - 2.0) < 0.005) >= 0.99
        assert np.mean(res.misfit) <= 0.01


@pytest.mark.parametrize("amplitudes", ["complex", "physical"])
def test_harmonic_model_reaches_its_bound(amplitudes: str) -> None:
    """One path with the board's ghosts, amplitude 1, sigma 0.1, 2000 pixels:
    depth RMSE within 1.2x of the bound with harmonics, and depth_std that bound."""
    rng = np.random.default_rng(8)
    freq = pll_frequencies()
    harm = board_harmonics(freq)
    n, sigma = 2000, 0.1
    depth = rng.uniform(0.5, 20.0, n)
    w = 4.0 * math.pi * freq / SPEED_OF_LIGHT_M_S
    phase = depth[:, None] * w
    z = np.exp(1j * phase)
    for s, b in zip(harm.orders, harm.coefficients.T, strict=True):
        z += b * np.exp(1j * s * phase)
    z += sigma / math.sqrt(2.0) * (rng.standard_normal(z.shape) + 1j * rng.standard_normal(z.shape))
    res = decompose(z, freq, 2, noise_sigma=sigma, harmonics=harm, amplitudes=amplitudes)
    assert np.mean(res.count == 1) >= 0.99
    one = res.count == 1
    bound = crb_depth_std(
        freq, depth[:, None], np.ones((n, 1)), sigma, harmonics=harm, amplitudes=amplitudes
    )[:, 0]
    rmse = np.sqrt(np.mean((res.depth[one, 0] - depth[one]) ** 2))
    assert rmse <= 1.2 * np.sqrt(np.mean(bound[one] ** 2))
    np.testing.assert_allclose(res.depth_std[one, 0], bound[one], rtol=0.05)
