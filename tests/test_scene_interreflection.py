"""Continuous multi-path: a layer's interreflections arrive as a spread of longer
paths (exponential density), rendered in closed form, and the ``corner`` scene."""

from __future__ import annotations

import math

import numpy as np
import pytest

from mpitof.constants import BASE_FREQUENCY_HZ, SPEED_OF_LIGHT_M_S
from mpitof.emulator.scene import Scene
from mpitof.emulator.sensor import SensorModel
from mpitof.errors import ConfigError

WALL = """
name = "w"
ambient = 0.0
[[layers]]
depth_m = 2.0
reflectance = 0.5
interreflection = {beta}
interreflection_length_m = {length}
"""


def scene(tmp_path, beta: float, length: float) -> Scene:
    path = tmp_path / "w.toml"
    path.write_text(WALL.format(beta=beta, length=length), encoding="utf-8")
    return Scene.load(path)


def test_the_closed_form_is_the_integral_over_the_spread(tmp_path):
    f = np.array([1, 10, 40, 77]) * BASE_FREQUENCY_HZ
    beta, length = 0.3, 0.4
    factor = scene(tmp_path, beta, length).layer_spread(f)[0]
    # Brute force: the direct path plus beta times many paths s with density exp(-s/L)/L.
    ds = 1e-4
    s = np.arange(0.0, 30 * length, ds) + ds / 2
    weights = np.exp(-s / length) / length * ds
    w = 4 * math.pi * f / SPEED_OF_LIGHT_M_S
    brute = 1.0 + beta * (weights[None, :] * np.exp(1j * np.outer(w, s))).sum(axis=1)
    np.testing.assert_allclose(factor, brute, rtol=1e-6)
    # The spread lags and fades with frequency: the low frequencies see 1 + beta.
    assert abs(factor[0] - (1 + beta)) < 0.01
    assert abs(factor[-1] - 1) < abs(factor[0] - 1)


def test_phasors_carry_the_spread_and_the_level_its_light(tmp_path):
    f = np.array([3, 30, 60]) * BASE_FREQUENCY_HZ
    plain = SensorModel(scene(tmp_path, 0.0, 0.0), seed=1)
    spread = SensorModel(scene(tmp_path, 0.25, 0.5), seed=1)
    ratio = spread.ideal_phasors(f, 1000.0) / plain.ideal_phasors(f, 1000.0)
    np.testing.assert_allclose(ratio[0, 0], spread.scene.layer_spread(f)[0], rtol=1e-12)
    # The rendered level includes the interreflected light: 1.25 x the direct return.
    dc = spread.expected_counts(f[0], 1000.0).mean(axis=0) - spread.settings.offset_counts
    dc0 = plain.expected_counts(f[0], 1000.0).mean(axis=0) - plain.settings.offset_counts
    np.testing.assert_allclose(dc, 1.25 * dc0, rtol=1e-9)


def test_without_interreflection_nothing_changes(tmp_path):
    assert scene(tmp_path, 0.0, 0.7).layer_spread(np.array([1e6])) is None
    assert Scene.load("paper").layer_spread(np.array([1e6])) is None


def test_bad_interreflection_is_refused(tmp_path):
    with pytest.raises(ConfigError, match="interreflection"):
        scene(tmp_path, 1.5, 0.4)


def test_the_corner_scene_is_deepest_and_most_interreflecting_at_its_edge():
    corner = Scene.load("corner")
    depth, gamma, _ = corner.layer_returns()
    assert depth.min() == 2.0 and depth.max() == 2.45
    factor = corner.layer_spread(np.array([0.0]))[:, 0].real - 1.0  # beta per layer
    assert factor.max() == pytest.approx(0.36) and factor.min() == pytest.approx(0.10)
    sensor = SensorModel(corner, seed=1)
    f = np.array([1, 40]) * BASE_FREQUENCY_HZ
    z = sensor.ideal_phasors(f, 1000.0, with_response=False)
    # Every pixel sees exactly one direct return, and a spread that is strongest
    # at the corner (the middle columns).
    assert ((gamma > 0).sum(axis=0) == 1).all()
    excess = np.abs(z[60, :, 0]) / np.abs(z[60, :, 0]).min()
    assert excess[78:82].min() > excess[:10].max()
