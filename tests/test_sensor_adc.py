"""The real board's ADC: linear to a knee, then a smooth monotonic bend."""

from __future__ import annotations

import numpy as np
import pytest
from pydantic import ValidationError

from mpitof.constants import BASE_FREQUENCY_HZ
from mpitof.emulator import make_board
from mpitof.emulator.adc import FULL_SCALE_ERROR_RANGE, AdcCurve
from mpitof.emulator.scene import Scene
from mpitof.emulator.sensor import ADC_LINEAR_LIMIT_COUNTS, ADC_MAX_COUNTS, SensorModel

SERIALS = [f"EMU-{i:08d}" for i in range(20)]


@pytest.mark.parametrize("serial", SERIALS[:5])
def test_curve_is_monotonic_identity_below_the_knee_and_bounded_at_full_scale(serial):
    adc = AdcCurve.for_board(serial)
    x = np.linspace(-100.0, 90_000.0, 400_001)
    y = adc.apply(x)
    assert np.all(np.diff(y) > 0)
    below = x <= ADC_LINEAR_LIMIT_COUNTS
    np.testing.assert_array_equal(y[below], x[below])
    assert np.all(y[~below] < x[~below])
    error = (ADC_MAX_COUNTS - adc.apply(np.array([float(ADC_MAX_COUNTS)]))[0]) / ADC_MAX_COUNTS
    assert error == pytest.approx(adc.full_scale_error_fraction, rel=1e-9)
    assert FULL_SCALE_ERROR_RANGE[0] <= error <= FULL_SCALE_ERROR_RANGE[1]
    # Smooth at the knee: the slope just above it is 1.
    step = 1e-3
    slope = (adc.apply(np.array([ADC_LINEAR_LIMIT_COUNTS + step]))[0] - ADC_LINEAR_LIMIT_COUNTS) / step
    assert slope == pytest.approx(1.0, abs=1e-6)


def test_each_board_draws_its_own_error_and_linear_is_identity():
    errors = {AdcCurve.for_board(s).full_scale_error_fraction for s in SERIALS}
    assert len(errors) == len(SERIALS)
    assert AdcCurve.for_board(SERIALS[3]) == AdcCurve.for_board(SERIALS[3])
    linear = AdcCurve(full_scale_error_fraction=0.0)
    x = np.array([0.0, 60_000.0, 70_000.0])
    np.testing.assert_array_equal(linear.apply(x), x)
    with pytest.raises(ValidationError):
        AdcCurve(full_scale_error_fraction=0.5)
    with pytest.raises(ValidationError):
        AdcCurve(knee=3)


def test_sensor_bends_only_the_buckets_above_the_knee():
    scene = Scene.load("flat", {"width": "16", "height": "12", "reflectance": "1.0", "distance_m": "0.6"})
    adc = AdcCurve.for_board(SERIALS[1])
    linear = SensorModel(scene, seed=4)
    bent = SensorModel(scene, seed=4, adc=adc)
    f, t = 30 * BASE_FREQUENCY_HZ, 42_000.0  # buckets from about 47,000 to 61,000 counts
    expected = linear.expected_counts(f, t)
    assert (expected > ADC_LINEAR_LIMIT_COUNTS + 500).any() and (expected < ADC_LINEAR_LIMIT_COUNTS - 500).any()
    np.testing.assert_array_equal(bent.expected_counts(f, t), adc.apply(expected))
    a = linear.render(f, t, frequency_index=1).astype(np.int64)
    b = bent.render(f, t, frequency_index=1).astype(np.int64)
    low = a < ADC_LINEAR_LIMIT_COUNTS
    np.testing.assert_array_equal(b[low], a[low])
    high = (a > ADC_LINEAR_LIMIT_COUNTS + 500) & (a < ADC_MAX_COUNTS)
    assert high.any() and np.all(b[high] < a[high])
    # Far over range it still saturates at 65535.
    assert bent.render(f, 1_000_000.0, frequency_index=1).max() == ADC_MAX_COUNTS


def test_real_board_has_the_curve_and_ideal_has_none():
    assert make_board("flat", {"seed": "1", "model": "real"}).sensor.adc == AdcCurve.for_board("EMU-00000001")
    assert make_board("flat", {"seed": "1", "model": "real", "adc": "linear"}).sensor.adc is None
    assert make_board("flat", {"seed": "1", "adc": "real"}).sensor.adc is not None
    assert make_board("flat", {"seed": "1", "model": "ideal"}).sensor.adc is None
    assert make_board("flat", {"seed": "1"}).sensor.adc is not None  # the real board is the default
