"""A scene that moves during the sweep: layers with a velocity, rendered where the
board's clock says they are at each exposure."""

from __future__ import annotations

import math

import numpy as np
import pytest

import mpitof
from mpitof.constants import SPEED_OF_LIGHT_M_S
from mpitof.emulator.scene import Scene
from mpitof.emulator.sensor import SensorModel
from mpitof.errors import SettingError


def mean_phase(buckets: np.ndarray, columns: slice) -> float:
    m = buckets.astype(np.float64)
    z = (m[0] - m[2]) + 1j * (m[3] - m[1])
    return float(np.angle(z[:, columns].mean()))


def test_the_moving_scene_loads_with_its_velocity():
    scene = Scene.load("moving")
    assert scene.layer_velocities().tolist() == [0.25, 0.0]
    sensor = SensorModel(scene, seed=1)
    np.testing.assert_allclose(sensor.depth_at(2.0), [2.5, 5.0])
    assert sensor.depth_at(0.0) is sensor.depth_m  # a still scene renders as before
    assert Scene.load("moving", overrides={"board_velocity_m_s": "-0.5"}).layer_velocities()[0] == -0.5


def test_a_still_scene_ignores_the_time():
    sensor = SensorModel("paper", seed=3)
    a = sensor.render(20e6, 1000.0, frequency_index=4)
    b = sensor.render(20e6, 1000.0, frequency_index=4, time_s=12.5)
    assert np.array_equal(a, b)


@pytest.mark.parametrize("bad", [-1.0, math.nan, math.inf])
def test_a_bad_time_is_refused(bad):
    with pytest.raises(SettingError, match="time_s"):
        SensorModel("moving").render(20e6, 1000.0, frequency_index=1, time_s=bad)


def test_frames_see_the_layer_where_the_board_clock_puts_it():
    """Two exposures at 61 MHz some exposures apart: the moving half's phase turns by
    4 pi f v dt / c, the still half's not at all."""
    with mpitof.open_camera("emulator://moving?seed=5&model=ideal") as cam:
        first = cam.capture_frame(77, integration_time_us=47_000)
        for _ in range(6):
            cam.capture_frame(77, integration_time_us=47_000)
        last = cam.capture_frame(77, integration_time_us=47_000)
    dt = last.timestamp_s - first.timestamp_s
    assert dt > 0.3
    f = first.frequency_hz
    expected = 4 * math.pi * f * 0.25 * dt / SPEED_OF_LIGHT_M_S
    turned = mean_phase(last.buckets, slice(80, 160)) - mean_phase(first.buckets, slice(80, 160))
    turned = (turned + math.pi) % (2 * math.pi) - math.pi
    still = mean_phase(last.buckets, slice(0, 80)) - mean_phase(first.buckets, slice(0, 80))
    assert turned == pytest.approx(expected, abs=0.01)
    assert abs(still) < 0.01
