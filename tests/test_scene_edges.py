"""Depth edges: regions with partial pixels, and the shipped ``edges`` scene whose
outline pixels are mixed (two returns, split by the area each surface covers)."""

from __future__ import annotations

import numpy as np
import pytest

import mpitof
from mpitof.constants import BASE_FREQUENCY_HZ
from mpitof.emulator.scene import Region, Scene
from mpitof.emulator.sensor import SensorModel
from mpitof.solver import decompose

#: The box's edges in pixels on the 160 x 120 sensor (see configs/scenes/edges.toml).
LEFT, RIGHT, TOP, BOTTOM = 48.5, 111.25, 30.5, 89.75


def test_partial_pixels_cover_the_area_inside_the_rectangle():
    region = Region(x_min=LEFT / 160, x_max=RIGHT / 160, y_min=TOP / 120, y_max=BOTTOM / 120, partial_pixels=True)
    alpha = region.coverage(120, 160)
    assert alpha.min() == 0.0 and alpha.max() == 1.0
    assert alpha[60, 48] == pytest.approx(0.5) and alpha[60, 111] == pytest.approx(0.25)
    assert alpha[30, 80] == pytest.approx(0.5) and alpha[89, 80] == pytest.approx(0.75)
    assert alpha[30, 48] == pytest.approx(0.25)  # a corner: both fractions
    assert alpha[60, 47] == 0.0 and alpha[60, 49] == 1.0 and alpha[60, 112] == 0.0
    # The covered area is the rectangle's, to rounding.
    assert alpha.sum() == pytest.approx((RIGHT - LEFT) * (BOTTOM - TOP))


@pytest.mark.parametrize(
    "region",
    [Region(), Region(x_max=0.5), Region(x_min=0.3031, x_max=0.6953, y_min=0.2541, y_max=0.7479)],
    ids=["full", "left-half", "off-grid"],
)
def test_without_partial_pixels_coverage_is_the_centre_rule(region):
    assert np.array_equal(region.coverage(120, 160), region.mask(120, 160).astype(np.float64))
    assert np.array_equal(region.coverage(7, 13), region.mask(7, 13).astype(np.float64))


def test_the_edges_scene_splits_each_outline_pixel_between_box_and_wall():
    scene = Scene.load("edges")
    depth, gamma, covered = scene.layer_returns()
    assert depth.tolist() == [1.2, 3.0]
    box, wall = gamma
    # One opaque surface or the other: every pixel returns the same total light.
    np.testing.assert_allclose(box + wall, 0.6, rtol=1e-12)
    assert (box[60, 48], wall[60, 48]) == pytest.approx((0.3, 0.3))
    assert (box[60, 111], wall[60, 111]) == pytest.approx((0.15, 0.45))
    assert (box[30, 48], wall[30, 48]) == pytest.approx((0.15, 0.45))
    mixed = (box > 0) & (wall > 0)
    # The outline: two columns and two rows of the box's border, corners counted once.
    rows, cols = int(BOTTOM) - int(TOP) + 1, int(RIGHT) - int(LEFT) + 1
    assert mixed.sum() == 2 * rows + 2 * cols - 4
    assert wall[60, 80] == 0.0 and box[60, 80] == 0.6  # the box hides the wall
    assert box[5, 5] == 0.0 and not covered[0][5, 5] and covered[0][60, 48]


def test_a_mixed_pixel_decomposes_into_both_surfaces():
    sensor = SensorModel("edges", seed=1)
    f = np.arange(1, 78) * BASE_FREQUENCY_HZ
    # After a perfect calibration (no system response), noise-free.
    z = sensor.ideal_phasors(f, 47_000.0, with_response=False)
    pixels = z[[60, 60, 60, 5], [48, 111, 80, 5]]  # half, quarter, box only, wall only
    result = decompose(pixels, f, max_components=3, noise_sigma=1.0)
    assert result.count.tolist() == [2, 2, 1, 1]
    np.testing.assert_allclose(result.depth[0, :2], [1.2, 3.0], atol=1e-3)
    np.testing.assert_allclose(result.depth[1, :2], [1.2, 3.0], atol=1e-3)
    ratio = result.amplitude[:2, 1] / result.amplitude[:2, 0]  # wall / box
    np.testing.assert_allclose(ratio, [1.0, 3.0], rtol=1e-3)
    assert result.depth[2, 0] == pytest.approx(1.2, abs=1e-3)
    assert result.depth[3, 0] == pytest.approx(3.0, abs=1e-3)


def test_the_edges_scene_is_served_by_the_emulator():
    with mpitof.open_camera("emulator://edges?seed=2&box_distance_m=0.9") as cam:
        frame = cam.capture_frame(5, integration_time_us=1_000)
    assert frame.buckets.shape == (4, 120, 160)
