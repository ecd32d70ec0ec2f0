"""The pixel maps of a phase-step calibration: the delay map to 2 mm rms, the gain, the
offset and the leak of the taps, on the emulator's sensor with an emulated fixed
pattern (whose truth is read here only); and a new sweep corrected with them fits
the solver's model with real amplitudes at the noise level."""

from __future__ import annotations

import numpy as np
import pytest
from calibration_emulation import SERIAL, apply_pattern, fixed_pattern, phase_step_frames, sensor

from mpitof.calibration import calibrate_phase_steps, estimate_phase_steps, prepare
from mpitof.constants import BASE_FREQUENCY_HZ, SPEED_OF_LIGHT_M_S

WIDTH, HEIGHT = 20, 16
INDICES = [1, 5, 20, 40, 60, 77]
FREQUENCY_HZ = np.array(INDICES) * BASE_FREQUENCY_HZ
US = 47_000.0


def weighted_zero_mean(delay: np.ndarray) -> np.ndarray:
    return delay - delay.mean()


@pytest.fixture(scope="module", params=[(0, False), (1, True)], ids=["tap-on-signal", "tap-on-offset-too"])
def case(request):
    seed, tap_on_offset = request.param
    pattern = fixed_pattern(WIDTH, HEIGHT, seed=seed)
    pattern.tap_on_offset = tap_on_offset
    model = sensor(WIDTH, HEIGHT, 2.0, pattern, seed=seed)
    frames = phase_step_frames(model, INDICES, US, pattern)
    calibration, est = calibrate_phase_steps(frames, 2.0)
    return calibration, est, pattern


def test_delay_map_within_2_mm_rms(case):
    _, est, pattern = case
    error = est.maps.delay_m - weighted_zero_mean(pattern.delay_m)
    rms = float(np.sqrt(np.mean(error**2)))
    assert rms < 2e-3
    assert rms < 5e-4  # on the emulator: about 0.25 mm for a 3 cm map
    assert float(np.std(pattern.delay_m)) > 0.01  # a map of a few cm was there to find
    assert abs(float(np.mean(est.maps.delay_m))) < 5e-4  # its (weighted) mean stays in h
    assert est.delay_std_m < rms  # and the stated uncertainty is not larger than the error


def test_gain_map_relative_to_the_median(case):
    _, est, pattern = case
    truth = pattern.gain * (1 + pattern.tap_eps / 2)  # the second tap's gain is half in the phasor
    truth = truth / np.median(truth)
    assert float(np.median(est.maps.gain)) == pytest.approx(1.0, abs=1e-3)
    assert float(np.sqrt(np.mean((est.maps.gain - truth) ** 2))) < 2e-3


def test_offset_and_leak_of_the_taps(case):
    _, est, pattern = case
    maps = est.maps
    eps = pattern.tap_eps
    # The dark level is the offset, raised by half the second tap's gain when that
    # gain applies to the offset too.
    dark = pattern.offset * (1 + eps / 2) if pattern.tap_on_offset else pattern.offset
    assert float(np.sqrt(np.mean((maps.offset_counts - dark) ** 2))) < 2.0
    if not pattern.tap_on_offset:  # 4 buckets: kappa = eps (-1 + j)
        assert float(np.sqrt(np.mean(np.abs(maps.leak_coefficient - eps * (-1 + 1j)) ** 2))) < 1e-3
    # Either way, the leak at a pixel's level is what its phasor carries.
    signal = pattern.gain * (US * 1e-6 * 5.6e6 * 0.65 / 6)  # the flat target's DC, counts
    level = dark + signal * (1 + eps / 2)
    truth = eps * (-1 + 1j) * (signal + (pattern.offset if pattern.tap_on_offset else 0.0))
    error = np.abs(maps.leak(level) - truth)
    assert float(np.sqrt(np.mean(error**2))) < 0.05 * float(np.sqrt(np.mean(np.abs(truth) ** 2)))
    assert maps.measured.all()


def test_clipped_pixels_are_not_measured():
    pattern = fixed_pattern(WIDTH, HEIGHT, seed=5)
    model = sensor(WIDTH, HEIGHT, 2.0, pattern)
    frames = phase_step_frames(model, INDICES[:3], US, pattern)
    raw = frames.raw.copy()
    raw[:, 0, 3, 4] = 65535
    from dataclasses import replace

    est = estimate_phase_steps(replace(frames, raw=raw), 2.0)
    assert not est.maps.measured[3, 4] and est.maps.measured.sum() == WIDTH * HEIGHT - 1
    assert est.maps.delay_m[3, 4] == 0.0 and est.maps.gain[3, 4] == 1.0 and est.maps.leak_coefficient[3, 4] == 0


def test_a_corrected_sweep_fits_real_amplitudes_at_the_noise_level(case):
    calibration, _, pattern = case
    other = sensor(WIDTH, HEIGHT, 3.1, pattern, seed=9)
    raw = np.stack([other.render(f, US, frequency_index=n) for f, n in zip(FREQUENCY_HZ, INDICES, strict=True)])
    sweep = {
        "raw": apply_pattern(raw, pattern),
        "frequency_index": np.array(INDICES),
        "frequency_hz": FREQUENCY_HZ,
        "temperature_c": np.full(len(INDICES), 30.0),
        "metadata": {"device": {"serial_number": SERIAL}},
    }
    prepared = prepare(sweep, calibration, harmonics=True)
    z = prepared.z_calibrated
    w = 4 * np.pi * FREQUENCY_HZ / SPEED_OF_LIGHT_M_S
    # The solver finds d' = d + delta_p (the pixel's delay, less the mean that h
    # holds); the caller subtracts the offset map and gets d back.
    d = (3.1 + weighted_zero_mean(pattern.delay_m))[..., None]
    b, s = prepared.harmonics.coefficients, prepared.harmonics.orders
    atom = np.exp(1j * w * d) + np.sum(b * np.exp(1j * s * w[:, None] * d[..., None]), axis=-1)
    amplitude = np.sum(np.conj(atom) * z, axis=-1) / np.sum(np.abs(atom) ** 2, axis=-1)
    residual = z - amplitude[..., None] * atom
    noise = np.sqrt(2) * other.noise_sigma(FREQUENCY_HZ[0], US)[..., None] / np.abs(prepared.response)
    ratio = float(np.sqrt(np.mean(np.abs(residual) ** 2) / np.mean(noise**2)))
    assert 0.7 < ratio < 1.2  # nothing but noise is left
    assert float(np.std(np.angle(amplitude))) < 0.005  # real amplitudes
    assert float(np.std(np.abs(amplitude)) / np.mean(np.abs(amplitude))) < 0.01  # gain map divided out
    plain = z - (np.sum(np.conj(np.exp(1j * w * d)) * z, axis=-1) / w.size)[..., None] * np.exp(1j * w * d)
    assert np.sqrt(np.mean(np.abs(plain) ** 2) / np.mean(noise**2)) > 5  # the ghosts were there
    depth = prepared.true_depth(d)
    assert float(np.sqrt(np.mean((depth - 3.1) ** 2))) < 2e-3


def test_a_target_near_full_scale_is_refused():
    # Above 80 % of the ADC's range a real ADC bends and makes harmonics of its own.
    model = sensor(WIDTH, HEIGHT, 2.0, None)
    frames = phase_step_frames(model, INDICES[:2], 60_000.0, None)
    assert frames.raw.max() > 52_428
    from mpitof.errors import CalibrationError

    with pytest.raises(CalibrationError, match="saturates.*above 52428 counts.*shorten the integration time"):
        estimate_phase_steps(frames, 2.0)


def _scene(layers):
    from mpitof.emulator.scene import Scene

    return Scene.model_validate({"name": "target", "width": WIDTH, "height": HEIGHT, "ambient": 0.05, "layers": layers})


def _model(scene):
    from mpitof.emulator.response import SystemResponse
    from mpitof.emulator.sensor import SensorModel
    from mpitof.emulator.waveform import CorrelationWaveform

    return SensorModel(
        scene, response=SystemResponse.for_board(SERIAL), waveform=CorrelationWaveform.for_board(SERIAL, "square")
    )


WALL = {"name": "wall", "depth_m": 2.0, "reflectance": 0.6, "transmittance": 0.0, "coverage": "full"}


def test_something_in_front_of_part_of_the_target_is_left_out_of_the_maps():
    box = {"name": "box", "depth_m": 1.2, "reflectance": 0.5, "transmittance": 0.0,
           "coverage": {"x_min": 0.0, "x_max": 0.25, "y_min": 0.0, "y_max": 1.0}}
    frames = phase_step_frames(_model(_scene([box, WALL])), INDICES, US, None)
    est = estimate_phase_steps(frames, 2.0)
    covered = np.zeros((HEIGHT, WIDTH), dtype=bool)
    covered[:, : WIDTH // 4] = True
    np.testing.assert_array_equal(est.maps.measured, ~covered)
    assert np.all(est.maps.delay_m[covered] == 0.0)
    assert float(np.sqrt(np.mean(est.maps.delay_m[~covered] ** 2))) < 2e-3  # the wall is flat
    from calibration_emulation import true_coefficients

    truth = true_coefficients(FREQUENCY_HZ, est.harmonics.orders, est.response)
    assert np.abs(est.harmonics.coefficients - truth).max() < 0.005


@pytest.mark.parametrize(
    ("layers", "match"),
    [
        # A translucent sheet over the whole view, as the paper's: every pixel the same
        # two paths, which one shared h would absorb but for its ripple.  (A sheet
        # much closer to the wall bends h too little over 56 MHz to be told from a
        # roll-off, by this test as by the flat-target fit's.)
        ([{"name": "sheet", "depth_m": 0.3, "reflectance": 0.25, "transmittance": 0.7, "coverage": "full"}, WALL],
         "not a single flat surface: the fitted response ripples"),
        # Two surfaces, each over half of the view.
        ([{"name": "board", "depth_m": 1.2, "reflectance": 0.5, "transmittance": 0.0, "coverage": "left_half"},
          {**WALL, "coverage": "right_half"}, {**WALL, "name": "back", "depth_m": 3.0}],
         "not a single flat surface: only"),
    ],
    ids=["translucent-sheet", "two-halves"],
)
def test_a_target_that_is_not_one_flat_surface_is_refused(layers, match):
    from mpitof.errors import CalibrationError

    frames = phase_step_frames(_model(_scene(layers)), list(range(1, 78, 7)), US, None, dark_frames=0)
    with pytest.raises(CalibrationError, match=match):
        estimate_phase_steps(frames, 2.0)
