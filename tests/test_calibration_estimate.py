"""Estimating h(f) from a flat target: recovery of the emulator's hidden response,
rejection of pixels that are not single-path, and refusal of unusable targets.

Ground truth (``SystemResponse.h``) is read here only, to judge the estimate.
"""

from __future__ import annotations

import numpy as np
import pytest

from mpitof.calibration import EstimationSettings, estimate_response
from mpitof.constants import BASE_FREQUENCY_HZ, DEFAULT_INTEGRATION_TIME_US
from mpitof.emulator.scene import Layer, Region, Scene, TextPattern
from mpitof.emulator.sensor import SensorModel
from mpitof.errors import CalibrationError

INDICES = np.arange(1, 78)
FREQUENCY_HZ = INDICES * BASE_FREQUENCY_HZ


def render(model: SensorModel, integration_time_us: float = DEFAULT_INTEGRATION_TIME_US) -> np.ndarray:
    """(F, 4, H, W) raw sweep of a sensor model over the paper's 77 frequencies."""
    return np.stack(
        [
            model.render(float(f), integration_time_us, frequency_index=int(n))
            for f, n in zip(FREQUENCY_HZ, INDICES, strict=True)
        ]
    )


#: A 40 x 30 sensor: enough pixels for the refusal tests, 16 times quicker.
SMALL = {"width": "40", "height": "30"}


def flat(distance_m: float, seed: int = 0, **overrides: str) -> SensorModel:
    return SensorModel(Scene.load("flat", {"distance_m": str(distance_m), **overrides}), seed=seed)


@pytest.fixture(scope="module")
def paper_small() -> np.ndarray:
    return render(SensorModel(Scene.load("paper", SMALL), seed=0))


def phase_rms(estimate: np.ndarray, truth: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.angle(estimate / truth) ** 2)))


def amplitude_error(estimate: np.ndarray, truth: np.ndarray) -> float:
    return float(np.max(np.abs(np.abs(estimate) / np.abs(truth) - 1.0)))


@pytest.fixture(scope="module")
def flat_2m() -> tuple[np.ndarray, SensorModel]:
    model = flat(2.0)
    return render(model), model


@pytest.mark.parametrize("seed", [0, pytest.param(1, marks=pytest.mark.slow), pytest.param(2, marks=pytest.mark.slow)])
def test_recovers_hidden_response_within_1_mrad_and_1_percent(seed):
    model = flat(2.0, seed=seed)
    est = estimate_response(render(model), FREQUENCY_HZ, 2.0)
    truth = model.response.h(FREQUENCY_HZ)
    assert phase_rms(est.response, truth) < 1e-3
    assert amplitude_error(est.response, truth) < 0.01
    # The reported uncertainty is honest: the error is a few sigma at most.
    assert phase_rms(est.response, truth) < 5 * float(np.sqrt(np.mean(est.phase_std_rad**2)))


def test_splits_constant_delay_from_per_frequency_terms(flat_2m):
    raw, model = flat_2m
    est = estimate_response(raw, FREQUENCY_HZ, 2.0)
    response = model.response
    assert est.delay_m == pytest.approx(response.cable_offset_m, abs=0.01)
    terms = float(np.sqrt(np.mean(est.phase_departure_rad**2)))
    # The PLL errors are 10 mrad rms; a line absorbs a little of them.
    assert 0.5 * response.pll_phase_error_rad_rms < terms < 1.5 * response.pll_phase_error_rad_rms
    assert est.amplitude_ripple < 0.005


def test_reports_per_frequency_residual_phase_error(flat_2m):
    raw, model = flat_2m
    est = estimate_response(raw, FREQUENCY_HZ, 2.0)
    assert est.residual_phase_rad.shape == (77,)
    assert est.phase_std_rad.shape == (77,)
    # One pixel's phase noise: sigma / (sqrt(2) |a h|), from the sensor's own figures.
    sigma = float(np.median(model.noise_sigma(FREQUENCY_HZ[0], DEFAULT_INTEGRATION_TIME_US)))
    a = model.phasor_scale(DEFAULT_INTEGRATION_TIME_US) * 0.6 * np.abs(model.response.h(FREQUENCY_HZ))
    np.testing.assert_allclose(est.residual_phase_rad, sigma / a, rtol=0.1)
    # Pooling 19200 pixels: the response is known ~sqrt(19200) times better.
    assert np.all(est.phase_std_rad < est.residual_phase_rad / 100)


@pytest.fixture(scope="module")
def flat_3_5m() -> np.ndarray:
    return render(flat(3.5, seed=7))


@pytest.mark.slow
def test_two_distances_agree_and_pool(flat_2m, flat_3_5m):
    raw, model = flat_2m
    est = estimate_response([raw, flat_3_5m], FREQUENCY_HZ, [2.0, 3.5])
    assert est.distance_mismatch_m is not None and abs(est.distance_mismatch_m) < 1e-3
    assert len(est.captures) == 2
    truth = model.response.h(FREQUENCY_HZ)
    assert phase_rms(est.response, truth) < 1e-3
    assert amplitude_error(est.response, truth) < 0.01


@pytest.mark.slow
def test_wrong_second_distance_is_refused(flat_2m, flat_3_5m):
    raw, _ = flat_2m
    with pytest.raises(CalibrationError, match="disagree.*delay of .*cm.*check the stated distances"):
        estimate_response([raw, flat_3_5m], FREQUENCY_HZ, [2.0, 3.55])


def test_rejects_mixed_pixels_and_keeps_accuracy():
    # A half-transparent sheet at 1 m in front of the left fifth of the wall: those
    # pixels see two paths and must not bias the response.
    scene = Scene(
        name="flat-with-occluder",
        width=40,
        height=30,
        layers=[
            Layer(name="sheet", depth_m=1.0, reflectance=0.2, transmittance=0.7, coverage=Region(x_max=0.2)),
            Layer(name="wall", depth_m=2.0, reflectance=0.6),
        ],
    )
    model = SensorModel(scene, seed=3)
    est = estimate_response(render(model), FREQUENCY_HZ, 2.0)
    used = est.captures[0].used
    assert not used[:, :8].any()  # x < 0.2 of 40 pixels
    assert used[:, 8:].mean() > 0.99
    truth = model.response.h(FREQUENCY_HZ)
    assert phase_rms(est.response, truth) < 1e-3
    assert amplitude_error(est.response, truth) < 0.01


def test_paper_scene_is_refused_as_not_flat(paper_small):
    with pytest.raises(CalibrationError, match="not a single flat surface"):
        estimate_response(paper_small, FREQUENCY_HZ, 2.0)


def test_paper_scene_is_refused_even_when_one_group_dominates(paper_small):
    # With the pixel-fraction limit relaxed, the response itself gives the paths away.
    loose = EstimationSettings(min_single_path_fraction=0.2)
    with pytest.raises(CalibrationError, match="ripples by .* in amplitude.*several paths"):
        estimate_response(paper_small, FREQUENCY_HZ, 8.07, settings=loose)


@pytest.mark.parametrize(
    ("overrides", "integration_time_us"),
    [({"reflectance": "0.001"}, DEFAULT_INTEGRATION_TIME_US), ({}, 20.0)],
    ids=["dark-target", "short-exposure"],
)
def test_too_dark_target_is_refused(overrides, integration_time_us):
    raw = render(flat(2.0, **overrides, **SMALL), integration_time_us)
    with pytest.raises(CalibrationError, match="too dark to fit.*dB"):
        estimate_response(raw, FREQUENCY_HZ, 2.0)


def test_dim_target_whose_response_would_be_too_uncertain_is_refused():
    raw = render(flat(2.0, reflectance="0.05", **SMALL), 1000.0)
    with pytest.raises(CalibrationError, match="too dark to calibrate to 1 mrad"):
        estimate_response(raw, FREQUENCY_HZ, 2.0, settings=EstimationSettings(min_pixel_snr_db=0.0))


def test_saturated_pixels_are_left_out():
    model = flat(2.0, reflectance="1.0", **SMALL)
    raw = render(model, 90_000.0)
    assert (raw == 65535).any()
    with pytest.raises(CalibrationError, match="saturates.*clipped.*shorten the integration time"):
        # Everything clipped: nothing usable is left, and the message says why.
        estimate_response(raw, FREQUENCY_HZ, 2.0)
    # Partly clipped (bright lettering on the wall): the clipped pixels are counted
    # and left out, the rest calibrate.
    lettered = Scene(
        name="lettered-wall",
        width=80,
        height=60,
        layers=[Layer(depth_m=2.0, reflectance=0.6, text=TextPattern(text="MIT", reflectance=1.0))],
    )
    model = SensorModel(lettered, seed=4)
    raw = render(model, 60_000.0)
    clipped = ((raw == 65535) | (raw == 0)).any(axis=(0, 1))
    assert 0.01 < clipped.mean() < 0.5
    est = estimate_response(raw, FREQUENCY_HZ, 2.0)
    assert est.captures[0].saturated_pixels == int(clipped.sum())
    assert not (est.captures[0].used & clipped).any()
    truth = model.response.h(FREQUENCY_HZ)
    assert phase_rms(est.response, truth) < 1e-3
    assert amplitude_error(est.response, truth) < 0.01


def test_subset_of_frequencies():
    indices = np.array([1, 2, 5, 9, 17, 33, 60, 77])
    model = flat(2.0)
    raw = np.stack([model.render(float(n * BASE_FREQUENCY_HZ), 47_000.0, frequency_index=int(n)) for n in indices])
    f = indices * BASE_FREQUENCY_HZ
    est = estimate_response(raw, f, 2.0)
    truth = model.response.h(f)
    assert phase_rms(est.response, truth) < 1e-3
    assert amplitude_error(est.response, truth) < 0.01


@pytest.mark.parametrize(
    ("raw", "f", "d", "message"),
    [
        (np.zeros((77, 4, 8, 8), np.uint16), FREQUENCY_HZ, 0.0, "distance"),
        (np.zeros((77, 4, 8, 8), np.uint16), FREQUENCY_HZ, float("nan"), "distance"),
        (np.zeros((77, 3, 8, 8), np.uint16), FREQUENCY_HZ, 2.0, "shape"),
        (np.zeros((76, 4, 8, 8), np.uint16), FREQUENCY_HZ, 2.0, "76 frames but 77 frequencies"),
        (np.zeros((77, 4, 8, 8), np.float64), FREQUENCY_HZ, 2.0, "integer ADC counts"),
        (np.zeros((3, 4, 8, 8), np.uint16), FREQUENCY_HZ[:3], 2.0, "at least 4 frequencies"),
        (np.zeros((77, 4, 8, 8), np.uint16), -FREQUENCY_HZ, 2.0, "> 0 Hz"),
        ([np.zeros((77, 4, 8, 8), np.uint16)] * 2, FREQUENCY_HZ, [2.0], "one distance per sweep"),
    ],
)
def test_malformed_input_is_a_clear_error(raw, f, d, message):
    with pytest.raises(CalibrationError, match=message):
        estimate_response(raw, f, d)
