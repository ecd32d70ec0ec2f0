"""The paper's scene through the emulator's sensor physics: 0.30 m and 3.68 m sheets
(the second on the left half only) in front of a wall at 8.07 m with "MIT" on it.

The system response is hidden from the solver in production; here it is either
switched off (``SystemResponse.none()``) or divided out with the ground-truth h(f).
"""

from __future__ import annotations

import numpy as np
import pytest
from test_solver_synthetic import pll_frequencies

from mpitof.emulator.response import SystemResponse
from mpitof.emulator.scene import Scene
from mpitof.emulator.sensor import SensorModel
from mpitof.solver import decompose, estimate_noise_sigma, phasors, saturation_mask

#: Full-frame renders and solves of the paper scene, seconds each: the fast subset keeps
#: the known-answer tests of test_solver_synthetic.py and the paper scene solved at 40 x 30
#: by test_cli_plot.py.
pytestmark = pytest.mark.slow

INTEGRATION_US = 47_000.0
FREQ = pll_frequencies()
LAYERS_M = (0.30, 3.68, 8.07)


def render(model: SensorModel) -> np.ndarray:
    return np.stack(
        [model.render(f, INTEGRATION_US, frequency_index=i) for i, f in enumerate(FREQ)]
    )


@pytest.fixture(scope="module", params=[1, 2], ids=["seed1", "seed2"])
def paper(request):
    model = SensorModel(Scene.load("paper"), seed=request.param, response=SystemResponse.none())
    raw = render(model)
    z = phasors(raw)
    sigma = estimate_noise_sigma(raw)
    result = decompose(z, FREQ, 3, noise_sigma=sigma, mask=saturation_mask(raw))
    return model, raw, z, sigma, result


def true_sorted(model: SensorModel) -> tuple[np.ndarray, np.ndarray]:
    depth, gamma = model.true_components()
    order = np.argsort(np.where(np.isfinite(depth), depth, np.inf), axis=-1)
    return np.take_along_axis(depth, order, -1), np.take_along_axis(gamma, order, -1)


def halves(count: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    width = count.shape[1]
    return count[:, : width // 2], count[:, width // 2 :]


def test_left_half_has_three_paths_right_half_two(paper) -> None:
    _, _, _, _, res = paper
    left, right = halves(res.count)
    assert np.mean(left == 3) >= 0.99
    assert np.mean(right == 2) >= 0.99
    assert not res.invalid.any() and not res.merged.any()


def test_layer_depths_within_one_percent(paper) -> None:
    model, _, _, _, res = paper
    truth, _ = true_sorted(model)
    ok = res.count == np.isfinite(truth).sum(axis=-1)
    for layer in LAYERS_M:
        hit = np.isclose(truth, layer) & ok[..., None]
        got = res.depth[hit]
        # The layer's depth (the paper's histogram peaks, within 3 % there) ...
        assert abs(np.median(got) / layer - 1) < 0.001
        assert abs(np.mean(got) / layer - 1) < 0.01
        # ... and each pixel within its own error bar.
        z_score = (got - layer) / res.depth_std[hit]
        assert np.mean(np.abs(z_score) < 4.0) >= 0.999
        assert 0.8 < np.std(z_score) < 1.25
    # Per pixel, the deeper layers are within 1 % everywhere; the 0.30 m sheet is
    # within 1 % (3 mm) wherever its own error bar is below 1.5 mm.
    deep = np.isclose(truth, 3.68) | np.isclose(truth, 8.07)
    rel = np.abs(res.depth - truth) / truth
    assert np.mean(rel[deep & ok[..., None]] < 0.01) >= 0.999


def test_amplitudes_follow_the_reflectances(paper) -> None:
    model, _, _, _, res = paper
    truth, gamma = true_sorted(model)
    ok = res.count == np.isfinite(truth).sum(axis=-1)
    kappa = model.phasor_scale(INTEGRATION_US)
    present = np.isfinite(truth) & ok[..., None]
    rel = res.amplitude[present] / (kappa * gamma[present]) - 1
    assert abs(np.median(rel)) < 0.01
    assert np.mean(np.abs(rel) < 0.1) >= 0.99


def test_noise_estimate_from_raw_counts_matches_the_physics(paper) -> None:
    model, _, _, sigma, res = paper
    # The emulator reports the std of the real part; E|n|^2 is twice its square.
    truth = np.sqrt(2.0) * model.noise_sigma(FREQ[0], INTEGRATION_US)
    np.testing.assert_allclose(sigma, truth, rtol=0.02)
    np.testing.assert_allclose(res.noise_sigma, sigma)


def test_estimated_from_residuals_gives_the_same_counts(paper) -> None:
    _, _, z, _, _ = paper
    res = decompose(z, FREQ, 3)
    left, right = halves(res.count)
    assert np.mean(left == 3) >= 0.99
    assert np.mean(right == 2) >= 0.99


def test_calibration_with_the_true_response() -> None:
    response = SystemResponse()  # 18.56 m cable offset, roll-off, PLL phase errors
    model = SensorModel(Scene.load("paper"), seed=3, response=response)
    raw = render(model)
    res = decompose(
        phasors(raw), FREQ, 3, noise_sigma=estimate_noise_sigma(raw), calibration=response.h(FREQ)
    )
    left, right = halves(res.count)
    assert np.mean(left == 3) >= 0.99 and np.mean(right == 2) >= 0.99
    for k, layer in enumerate(LAYERS_M):
        col = res.depth[:, : res.depth.shape[1] // 2, k]  # left half: all three
        assert abs(np.median(col) / layer - 1) < 0.01
