"""The phase-step calibration recovers the board's hidden harmonic coefficients and
temperature coefficient, on frames the emulator's sensor renders (square correlation,
the board's system response, an emulated fixed pattern).

The truth (``CorrelationWaveform.for_board(...).coefficients``) is read here only.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from calibration_emulation import (
    PhaseShiftCamera,
    fixed_pattern,
    phase_step_frames,
    sensor,
    true_coefficients,
)

from mpitof.calibration import capture_phase_steps, estimate_phase_steps, supports_phase_steps
from mpitof.calibration.harmonics import orders_for
from mpitof.calibration.phasestep import phase_shift_plan
from mpitof.constants import BASE_FREQUENCY_HZ
from mpitof.errors import CalibrationError

WIDTH, HEIGHT = 20, 16
INDICES = [1, 5, 20, 40, 60, 77]
FREQUENCY_HZ = np.array(INDICES) * BASE_FREQUENCY_HZ
US = 47_000.0


def test_thirty_two_shifts_keep_every_order_to_15_apart():
    orders = orders_for(32)
    np.testing.assert_array_equal(orders, [0, 1, -3, 5, -7, 9, -11, 13, -15])
    assert len({int(s) % 32 for s in orders}) == orders.size
    # Too few shifts: the list stops before the first order that would alias.
    np.testing.assert_array_equal(orders_for(8), [0, 1, -3])  # 5 = -3 (mod 8)
    np.testing.assert_array_equal(orders_for(32, n_buckets=8), [0, 1, -7, 9, -15])


def test_shifts_are_rounded_to_the_pll_step_and_distinct():
    steps = phase_shift_plan(1000, 32)
    assert steps.size == 32 and steps[0] == 0 and np.all(np.diff(steps) > 0)
    assert set(np.diff(steps)) <= {31, 32}  # 1000 / 32 = 31.25, rounded
    assert phase_shift_plan(20, 32).size == 20  # a coarse PLL: every step once
    with pytest.raises(CalibrationError, match="integer >= 1"):
        phase_shift_plan(0, 32)


@pytest.fixture(scope="module", params=[0, 1])
def calibrated(request):
    pattern = fixed_pattern(WIDTH, HEIGHT, seed=request.param)
    model = sensor(WIDTH, HEIGHT, 2.0, pattern, seed=request.param)
    frames = phase_step_frames(model, INDICES, US, pattern)
    return estimate_phase_steps(frames, 2.0), pattern, model


def test_harmonic_coefficients_within_0_005_of_the_board_at_every_frequency(calibrated):
    est, _, _ = calibrated
    np.testing.assert_array_equal(est.harmonics.orders, [-3, 5, -7, 9, -11, 13, -15])
    truth = true_coefficients(FREQUENCY_HZ, est.harmonics.orders, est.response)
    error = np.abs(est.harmonics.coefficients - truth)
    assert error.max() < 0.005, error.max(axis=1)
    # Far better than required on the emulator: a few 1e-4.
    assert error.max() < 1e-3
    # They are the board's: b_-3 at 0.79 MHz is about 1/9 and falls with f.
    assert abs(est.harmonics.coefficients[0, 0]) == pytest.approx(1 / 9, rel=0.01)
    assert np.all(np.diff(np.abs(est.harmonics.coefficients[:, 0])) < 0)


def test_an_ideal_sinusoid_has_no_harmonics():
    model = sensor(WIDTH, HEIGHT, 2.0, None, correlation="sine")
    est = estimate_phase_steps(phase_step_frames(model, INDICES[:3], US, None), 2.0)
    assert np.abs(est.harmonics.coefficients).max() < 1e-3


def test_eight_buckets_fold_only_7_9_and_15():
    model = sensor(WIDTH, HEIGHT, 2.0, None)
    raws, hz, shifts = [], [], []
    for n in (1, 20):
        for step in phase_shift_plan(8000, 32):
            shift = 2 * math.pi * int(step) / 8000
            raws.append(model.render(n * BASE_FREQUENCY_HZ, US, frequency_index=n, phase_shift_rad=shift, n_buckets=8))
            hz.append(n * BASE_FREQUENCY_HZ)
            shifts.append(shift)
    from mpitof.calibration import PhaseStepFrames

    frames = PhaseStepFrames(
        raw=np.stack(raws),
        frequency_index=np.repeat([1, 20], 32),
        frequency_hz=np.array(hz),
        phase_shift_rad=np.array(shifts),
        temperature_c=np.full(64, 30.0),
        integration_time_us=US,
    )
    est = estimate_phase_steps(frames, 2.0)
    np.testing.assert_array_equal(est.harmonics.orders, [-7, 9, -15])
    truth = true_coefficients(np.array([1, 20]) * BASE_FREQUENCY_HZ, est.harmonics.orders, est.response)
    assert np.abs(est.harmonics.coefficients - truth).max() < 0.005


@pytest.mark.parametrize("alpha", [0.001, -0.002])
def test_temperature_coefficient_recovered_when_the_frames_span_a_few_degrees(alpha):
    pattern = fixed_pattern(WIDTH, HEIGHT, seed=2, alpha_m_per_c=alpha)
    model = sensor(WIDTH, HEIGHT, 2.0, pattern)
    frames_count = len(INDICES) * 33
    frames = phase_step_frames(model, INDICES, US, pattern, temperature=lambda k: 30.0 + 3.0 * k / frames_count)
    est = estimate_phase_steps(frames, 2.0)
    thermal = est.thermal
    assert thermal.measured and thermal.span_c == pytest.approx(2.5, abs=0.1)
    assert thermal.coefficient_m_per_c == pytest.approx(alpha, abs=max(4 * thermal.coefficient_std_m_per_c, 1e-4))
    assert thermal.coefficient_std_m_per_c < 1e-4
    assert thermal.reference_c == pytest.approx(float(np.median(frames.temperature_c)))
    # The drift is taken out of the shifts, so the rest is as good as without it.
    truth = true_coefficients(FREQUENCY_HZ, est.harmonics.orders, est.response)
    assert np.abs(est.harmonics.coefficients - truth).max() < 0.005


def test_temperature_coefficient_not_measured_under_half_a_degree():
    pattern = fixed_pattern(WIDTH, HEIGHT, seed=2, alpha_m_per_c=0.001)
    model = sensor(WIDTH, HEIGHT, 2.0, pattern)
    frames = phase_step_frames(model, INDICES[:3], US, pattern, temperature=lambda k: 30.0 + 0.004 * k)
    thermal = estimate_phase_steps(frames, 2.0).thermal
    assert not thermal.measured and thermal.coefficient_m_per_c == 0.0
    assert math.isnan(thermal.coefficient_std_m_per_c) and thermal.span_c < 0.5


def test_capture_procedure_takes_the_rounded_shifts_the_monitor_and_the_dark_frames():
    pattern = fixed_pattern(WIDTH, HEIGHT, seed=4, alpha_m_per_c=0.001)
    camera = PhaseShiftCamera(sensor(WIDTH, HEIGHT, 2.0, pattern), pattern, warming_c_per_frame=0.02)
    assert supports_phase_steps(camera)
    done = []
    frames = capture_phase_steps(camera, [1, 40, 77], US, progress=lambda i, n: done.append((i, n)))
    assert frames.raw.shape == (3 * 33, 4, HEIGHT, WIDTH) and frames.dark.shape == (8, 4, HEIGHT, WIDTH)
    assert done[-1] == (3 * 33 + 8, 3 * 33 + 8)
    # The monitor frame after each frequency: the top frequency, no shift.
    monitor = np.arange(32, 99, 33)
    np.testing.assert_array_equal(frames.frequency_index[monitor], [77, 77, 77])
    np.testing.assert_array_equal(frames.phase_shift_rad[monitor], 0.0)
    # At 61 MHz the VCO has 8 C = 128 steps a period: 32 shifts of exactly 4 steps.
    at_77 = frames.phase_shift_rad[66:98]
    np.testing.assert_allclose(np.diff(at_77), 2 * math.pi * 4 / 128)
    assert camera.steps == 0  # left unshifted
    est = estimate_phase_steps(frames, 2.0)
    truth = true_coefficients(np.array([1, 40, 77]) * BASE_FREQUENCY_HZ, est.harmonics.orders, est.response)
    assert np.abs(est.harmonics.coefficients - truth).max() < 0.005
    assert est.thermal.measured
    assert est.thermal.coefficient_m_per_c == pytest.approx(0.001, abs=4 * est.thermal.coefficient_std_m_per_c)


def test_a_board_without_phase_shift_is_refused_by_the_procedure():
    class OldBoard:  # protocol 1.0: frames, no phase shift
        def capture_frame(self, index, integration_time_us=None):
            raise AssertionError("no frame may be taken")

    assert not supports_phase_steps(OldBoard())
    with pytest.raises(CalibrationError, match="--phase-steps 0"):
        capture_phase_steps(OldBoard(), [1, 2], US)


def test_too_few_shifts_are_refused():
    model = sensor(WIDTH, HEIGHT, 2.0, None)
    frames = phase_step_frames(model, [1], US, None, phase_steps=3, monitor=False, dark_frames=0)
    with pytest.raises(CalibrationError, match="need at least 4"):
        estimate_phase_steps(frames, 2.0)


def test_capture_stops_when_asked_and_leaves_the_phase_unshifted():
    import threading

    from mpitof.errors import CaptureInterrupted

    camera = PhaseShiftCamera(sensor(WIDTH, HEIGHT, 2.0, None), None)
    stop = threading.Event()

    def progress(done, total):
        if done == 5:
            stop.set()

    with pytest.raises(CaptureInterrupted, match="after 5 of"):
        capture_phase_steps(camera, [1, 2], US, progress=progress, stop=stop)
    assert camera.steps == 0 and camera.counter == 5


def test_read_only_frames_are_not_written():
    model = sensor(WIDTH, HEIGHT, 2.0, None)
    frames = phase_step_frames(model, INDICES[:2], US, None)
    frames.raw.setflags(write=False)
    before = frames.raw.copy()
    estimate_phase_steps(frames, 2.0)
    np.testing.assert_array_equal(frames.raw, before)
