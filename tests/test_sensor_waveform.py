"""The emulated correlation waveform: harmonics, N-bucket aliasing, the board option."""

from __future__ import annotations

import hashlib
import math

import numpy as np
import pytest

from mpitof.constants import BASE_FREQUENCY_HZ, SPEED_OF_LIGHT_M_S
from mpitof.driver.urls import open_transport
from mpitof.emulator import make_board
from mpitof.emulator.response import SystemResponse
from mpitof.emulator.scene import Scene
from mpitof.emulator.sensor import SensorModel
from mpitof.emulator.waveform import (
    BOARD_CORNER_RANGE_HZ,
    CorrelationWaveform,
    bucket_phasor,
    sample_buckets,
)
from mpitof.errors import ConfigError, SettingError

T_US = 47_000.0
SERIAL = "EMU-00000042"
SQUARE = CorrelationWaveform.for_board(SERIAL, "square")


def wall(distance_m: str = "2.0") -> Scene:
    return Scene.load("flat", {"width": "8", "height": "6", "distance_m": distance_m})


def analytic_phasor(model: SensorModel, frequency_hz: float, n_buckets: int) -> np.ndarray:
    """The aliasing rule: harmonics m = 1 (mod N) as exp(+j m psi), m = -1 (mod N) conjugated."""
    _, gamma = model.true_components()
    h = complex(model.response.h(frequency_hz))
    travel = 4.0 * math.pi * frequency_hz * model.depth_m[0] / SPEED_OF_LIGHT_M_S
    psi = travel + math.atan2(h.imag, h.real)
    c = model.waveform.coefficients(frequency_hz)
    total = 0j
    for m, cm in zip(model.waveform.harmonics(), c, strict=True):
        term = cm * np.exp(1j * m * psi)
        if m % n_buckets == 1:
            total += term
        elif m % n_buckets == n_buckets - 1:
            total += np.conj(term)
    return model.phasor_scale(T_US) * abs(h) * gamma[..., 0] * total


@pytest.mark.parametrize("n_buckets", [4, 8])
@pytest.mark.parametrize("n", [3, 40, 77])
def test_aliasing_rule_matches_rendered_buckets(n_buckets, n):
    model = SensorModel(wall(), seed=1, response=SystemResponse.for_board(SERIAL), waveform=SQUARE)
    f = n * BASE_FREQUENCY_HZ
    z = bucket_phasor(model.expected_counts(f, T_US, n_buckets=n_buckets))
    np.testing.assert_allclose(z, analytic_phasor(model, f, n_buckets), rtol=1e-9)


def test_aliasing_rule_by_hand_for_four_and_eight_buckets():
    psi = 0.7
    c = {1: 1.0, 3: 0.2 + 0.1j, 5: 0.05j, 7: 0.03, 9: 0.02 - 0.01j}
    terms = [(m, np.array([cm * np.exp(1j * m * psi)])) for m, cm in c.items()]
    dc = np.array([10.0])
    z4 = bucket_phasor(sample_buckets(dc, terms, 4))[0]
    z8 = bucket_phasor(sample_buckets(dc, terms, 8))[0]
    e = {m: c[m] * np.exp(1j * m * psi) for m in c}
    # Re a = (a + conj a) / 2: the bin keeps N/2 of each aliased term, times 4/N.
    assert z4 == pytest.approx(2 * (e[1] + np.conj(e[3]) + e[5] + np.conj(e[7]) + e[9]), abs=1e-12)
    assert z8 == pytest.approx(2 * (e[1] + np.conj(e[7]) + e[9]), abs=1e-12)


def test_rendered_frames_alias_the_harmonics():
    scene = Scene.load("flat", {"width": "40", "height": "30"})
    model = SensorModel(scene, seed=5, response=SystemResponse.for_board(SERIAL), waveform=SQUARE)
    f = 5 * BASE_FREQUENCY_HZ
    z = bucket_phasor(model.render(f, T_US, frequency_index=4))
    expected = analytic_phasor(model, f, 4)
    sigma = float(model.noise_sigma(f, T_US).mean())
    # The mean over 1200 pixels is within 5 sigma / sqrt(P) of the analytic phasor,
    # and the harmonics move it much further than that from the pure fundamental.
    tolerance = 5 * sigma / math.sqrt(z.size)
    assert abs(z.mean() - expected.mean()) < tolerance
    fundamental = model.ideal_phasors(np.array([f]), T_US)[..., 0]
    assert abs(expected.mean() - fundamental.mean()) > 20 * tolerance


def test_sine_is_bit_identical_to_the_ideal_sinusoid():
    # Digest of these frames and means as rendered before the waveform existed.
    scene = Scene.load("paper", {"width": "40", "height": "30"})
    for waveform in (None, CorrelationWaveform(), CorrelationWaveform.for_board(SERIAL)):
        model = SensorModel(
            scene, seed=7, response=SystemResponse.for_board(SERIAL), waveform=waveform
        )
        digest = hashlib.sha256()
        for i, f in enumerate([BASE_FREQUENCY_HZ * 20, BASE_FREQUENCY_HZ * 77, 250e6]):
            digest.update(model.render(f, T_US, frequency_index=i).tobytes())
            digest.update(model.expected_counts(f, T_US).tobytes())
        assert digest.hexdigest() == (
            "0812f16ff185bfc5cdfcd8d4ba9f4647dd27e55284fb303a63a65179ffd30916"
        )


def test_sine_with_eight_buckets_keeps_the_phasor():
    model = SensorModel(wall(), seed=1)
    f = 30 * BASE_FREQUENCY_HZ
    z = bucket_phasor(model.expected_counts(f, T_US, n_buckets=8))
    np.testing.assert_allclose(z, model.ideal_phasors(np.array([f]), T_US)[..., 0], rtol=1e-12)


def test_low_frequency_coefficients_are_the_triangles():
    c = np.abs(SQUARE.coefficients(1.0e6))
    assert list(SQUARE.harmonics()[:3]) == [1, 3, 5]
    assert c[0] == 1.0
    assert 0.105 < c[1] <= 1 / 9 and 0.038 < c[2] <= 1 / 25


def test_harmonic_content_falls_with_frequency():
    f = np.arange(1, 78, 4) * BASE_FREQUENCY_HZ
    c = np.abs(SQUARE.coefficients(f))
    assert np.all(np.diff(c[:, 1:], axis=0) < 0)
    # Above the corner the harmonics are a small fraction of their low-frequency share.
    high = np.abs(SQUARE.coefficients(3 * SQUARE.band_limit_corner_hz))
    assert high[1] < 0.2 / 9 and high[2] < 0.2 / 25


def test_board_corner_is_seeded_by_the_serial():
    corners = {CorrelationWaveform.for_board(f"EMU-{i:08d}", "square").band_limit_corner_hz for i in range(20)}
    assert len(corners) == 20
    assert all(BOARD_CORNER_RANGE_HZ[0] <= c <= BOARD_CORNER_RANGE_HZ[1] for c in corners)
    assert CorrelationWaveform.for_board(SERIAL, "square") == SQUARE


def test_square_frames_are_deterministic_and_differ_from_sine():
    def frame(correlation: str) -> np.ndarray:
        board = make_board("flat", {"seed": "3", "correlation": correlation, "width": "8", "height": "6"})
        assert board.sensor.waveform == CorrelationWaveform.for_board("EMU-00000001", correlation)
        return board.sensor.render(40 * BASE_FREQUENCY_HZ, T_US, frequency_index=2)

    square = frame("square")
    np.testing.assert_array_equal(square, frame("square"))
    assert not np.array_equal(square, frame("sine"))


def test_bad_correlation_is_one_clear_line():
    with pytest.raises(ConfigError, match=r"correlation='triangle': expected one of sine, square") as info:
        make_board("flat", {"correlation": "triangle"})
    assert "\n" not in str(info.value)
    with pytest.raises(ConfigError, match="expected one of sine, square"):
        open_transport("emulator://flat?seed=1&correlation=triangle")
    with pytest.raises(SettingError, match="sine, square"):
        CorrelationWaveform.for_board(SERIAL, "triangle")
    with pytest.raises(SettingError, match="n_buckets"):
        sample_buckets(np.zeros(1), [], 2)


def test_url_option_reaches_the_sensor():
    with open_transport("emulator://flat?seed=1&correlation=square") as transport:
        assert transport is not None
