"""The real emulated board: its fixed-pattern errors, their thermal drift and the board options."""

from __future__ import annotations

import dataclasses
import hashlib
import math

import numpy as np
import pytest

import mpitof
from mpitof.constants import BASE_FREQUENCY_HZ, SPEED_OF_LIGHT_M_S
from mpitof.emulator import make_board
from mpitof.emulator.board_model import BoardPhysics
from mpitof.emulator.fixed_pattern import (
    DELAY_PEAK_TO_PEAK_RANGE_M,
    DELAY_TEMPERATURE_COEFFICIENT_RANGE_M_PER_C,
    FixedPattern,
)
from mpitof.emulator.response import SystemResponse
from mpitof.emulator.scene import Scene
from mpitof.emulator.sensor import SensorModel
from mpitof.emulator.waveform import CorrelationWaveform, bucket_phasor
from mpitof.errors import ConfigError, SettingError

SERIAL = "EMU-00000001"
T_US = 47_000.0
SERIALS = [f"EMU-{i:08d}" for i in range(1, 7)]


def flat(height: int = 12, width: int = 16) -> Scene:
    return Scene.load("flat", {"height": str(height), "width": str(width)})


def without_taps(pattern: FixedPattern) -> FixedPattern:
    """The same pattern with both taps alike (no DC leak)."""
    return dataclasses.replace(pattern, tap_gain=np.ones_like(pattern.tap_gain))


def maps(pattern: FixedPattern) -> list[np.ndarray]:
    return [pattern.delay_m, pattern.gain, pattern.offset_counts, pattern.tap_gain]


# -- the maps ------------------------------------------------------------------------


def test_fixed_pattern_is_seeded_by_the_serial():
    one, again = FixedPattern.for_board(SERIAL, 120, 160), FixedPattern.for_board(SERIAL, 120, 160)
    for a, b in zip(maps(one), maps(again), strict=True):
        np.testing.assert_array_equal(a, b)
    assert one.delay_temperature_coefficient_m_per_c == again.delay_temperature_coefficient_m_per_c
    other = FixedPattern.for_board("EMU-00000002", 120, 160)
    for a, b in zip(maps(one), maps(other), strict=True):
        assert not np.allclose(a, b)
    assert other.delay_temperature_coefficient_m_per_c != one.delay_temperature_coefficient_m_per_c


@pytest.mark.parametrize("serial", SERIALS)
def test_map_statistics_follow_the_design(serial):
    p = FixedPattern.for_board(serial, 120, 160)
    low, high = DELAY_PEAK_TO_PEAK_RANGE_M
    # The smooth part spans 1..3 cm; the 1 mm white part adds a few mm at the extremes.
    assert low <= np.ptp(p.delay_m) <= high + 0.01
    white = p.delay_m - _smooth(p.delay_m)
    assert 0.8e-3 < white.std() < 1.2e-3
    assert abs(p.gain.mean() - 1.0) < 1e-12 and 0.009 < p.gain.std() < 0.011  # PRNU
    assert abs(p.offset_counts.mean()) < 1e-9 and 2.7 < p.offset_counts.std() < 3.3  # DSNU
    assert abs(p.tap_gain.mean() - 1.0) < 1e-3 and 0.009 < p.tap_gain.std() < 0.011
    alpha_low, alpha_high = DELAY_TEMPERATURE_COEFFICIENT_RANGE_M_PER_C
    assert alpha_low <= p.delay_temperature_coefficient_m_per_c <= alpha_high


def _smooth(delay: np.ndarray) -> np.ndarray:
    """Least-squares quadratic surface through a map (the tilt and bowl)."""
    h, w = delay.shape
    y, x = np.meshgrid(np.linspace(-1, 1, h), np.linspace(-1, 1, w), indexing="ij")
    basis = np.stack([np.ones_like(x), y, x, y * y, x * x, x * y], axis=-1).reshape(-1, 6)
    coef, *_ = np.linalg.lstsq(basis, delay.reshape(-1), rcond=None)
    return (basis @ coef).reshape(h, w)


def test_none_changes_nothing_and_bad_maps_are_refused():
    scene = flat()
    plain = SensorModel(scene, seed=2)
    none = SensorModel(scene, seed=2, fixed_pattern=FixedPattern.none())
    assert none.fixed_pattern.is_none and not FixedPattern.for_board(SERIAL, 2, 2).is_none
    np.testing.assert_array_equal(
        plain.render(3e7, T_US, frequency_index=1, temperature_c=45.0),
        none.render(3e7, T_US, frequency_index=1),
    )
    with pytest.raises(SettingError, match=r"fixed pattern maps are \(6, 8\), the frame is \(12, 16\)"):
        SensorModel(scene, fixed_pattern=FixedPattern.for_board(SERIAL, 6, 8))
    good = FixedPattern.for_board(SERIAL, 3, 4)
    with pytest.raises(SettingError, match="gain and tap_gain must be > 0"):
        dataclasses.replace(good, gain=-good.gain)
    with pytest.raises(SettingError, match="share one"):
        dataclasses.replace(good, offset_counts=np.zeros((4, 3)))
    with pytest.raises(SettingError, match="finite"):
        dataclasses.replace(good, delay_m=np.full((3, 4), np.nan))
    with pytest.raises(SettingError, match="height must be an integer >= 1"):
        FixedPattern.for_board(SERIAL, 0, 4)
    with pytest.raises(SettingError, match="temperature_c must be in"):
        plain.render(3e7, T_US, frequency_index=1, temperature_c=400.0)
    assert not good.delay_m.flags.writeable


# -- the delay map is depth ------------------------------------------------------------


@pytest.mark.parametrize("serial", SERIALS[:3])
def test_delay_map_shows_up_as_depth_in_the_phase(serial):
    pattern = without_taps(FixedPattern.for_board(serial, 12, 16))
    model = SensorModel(flat(), seed=1, response=SystemResponse.none(), fixed_pattern=pattern)
    f = np.arange(1, 78, 2) * BASE_FREQUENCY_HZ
    z = np.stack([bucket_phasor(model.expected_counts(fk, T_US)) for fk in f], axis=-1)
    phase = np.unwrap(np.angle(z), axis=-1)
    slope = np.polyfit(f, phase.reshape(-1, f.size).T, 1)[0].reshape(12, 16)
    depth = slope * SPEED_OF_LIGHT_M_S / (4 * math.pi)
    np.testing.assert_allclose(depth - 2.0, pattern.delay_m, atol=1e-4)
    # The sinusoidal model with the pattern's multiplicative part is the same phasor.
    np.testing.assert_allclose(z, model.ideal_phasors(f, T_US, fixed_pattern=True), rtol=1e-9)


@pytest.mark.parametrize("serial", SERIALS[:2])
@pytest.mark.parametrize("n_buckets", [4, 8])
@pytest.mark.parametrize("correlation", ["sine", "square"])
def test_tap_leak_formula(n_buckets, correlation, serial):
    pattern = FixedPattern.for_board(serial, 12, 16)
    waveform = CorrelationWaveform.for_board(serial, correlation)
    response = SystemResponse.for_board(serial)
    real = SensorModel(flat(), response=response, waveform=waveform, fixed_pattern=pattern)
    even = SensorModel(flat(), response=response, waveform=waveform, fixed_pattern=without_taps(pattern))
    f = 23 * BASE_FREQUENCY_HZ
    counts_even = even.expected_counts(f, T_US, n_buckets=n_buckets)
    # Odd harmonics average out over the buckets: what is left is G_p D_p / g.
    dc = counts_even.mean(axis=0) - real.settings.offset_counts - pattern.offset_counts
    tau = pattern.tap_gain
    s_n = sum(np.exp(-2j * math.pi * q / n_buckets) for q in range(n_buckets // 2))
    leak = (4 / n_buckets) * (1 - tau) * s_n * dc
    z_real = bucket_phasor(real.expected_counts(f, T_US, n_buckets=n_buckets))
    z_even = bucket_phasor(counts_even)
    np.testing.assert_allclose(z_real, (1 + tau) / 2 * z_even + leak, rtol=0, atol=1e-7 * np.abs(z_even).max())
    if n_buckets == 4:  # the Notes' closed form
        np.testing.assert_allclose(leak, (tau - 1) * dc * (-1 + 1j), rtol=1e-12)
    else:
        np.testing.assert_allclose(leak, (1 - tau) * dc / (1 - np.exp(-1j * math.pi / 4)), rtol=1e-12)


def test_gain_offset_and_taps_in_the_counts():
    pattern = FixedPattern.for_board(SERIAL, 12, 16)
    ideal = SensorModel(flat())
    real = SensorModel(flat(), fixed_pattern=dataclasses.replace(pattern, delay_m=np.zeros((12, 16))))
    f = 10 * BASE_FREQUENCY_HZ
    offset = ideal.settings.offset_counts
    tap = np.stack([np.ones((12, 16))] * 2 + [pattern.tap_gain] * 2)
    expected = (ideal.expected_counts(f, T_US) - offset) * pattern.gain * tap + offset + pattern.offset_counts
    np.testing.assert_allclose(real.expected_counts(f, T_US), expected, rtol=1e-12)
    # Shot noise follows the pixel's mean collection over its two taps.
    ratio = (real.noise_sigma(f, T_US) ** 2 - 2 * 4.0**2 - 2 / 12) / (ideal.noise_sigma(f, T_US) ** 2 - 2 * 4.0**2 - 2 / 12)
    np.testing.assert_allclose(ratio, pattern.gain * (1 + pattern.tap_gain) / 2, rtol=1e-9)


def test_mean_of_real_renders_is_expected_counts():
    board = BoardPhysics.of_model("real").parts(SERIAL, 3, 4)
    model = SensorModel(flat(3, 4), seed=5, **board)
    f, n = 50 * BASE_FREQUENCY_HZ, 300
    frames = np.stack([model.render(f, T_US, frequency_index=2, exposure_number=e, temperature_c=33.0)
                       for e in range(n)])
    expected = model.expected_counts(f, T_US, temperature_c=33.0)
    sigma = np.sqrt(expected / model.settings.gain_e_per_count + 4.0**2)
    assert np.all(np.abs(frames.mean(axis=0) - expected) < 5 * sigma / math.sqrt(n) + 0.5 / math.sqrt(n))


@pytest.mark.parametrize("seed", [1, 2])
def test_noise_of_real_renders_matches_noise_sigma(seed):
    board = BoardPhysics.of_model("real").parts(SERIAL, 3, 4)
    model = SensorModel(flat(3, 4), seed=seed, **board)
    f, n = 20 * BASE_FREQUENCY_HZ, 400
    z = np.stack([bucket_phasor(model.render(f, T_US, frequency_index=3, exposure_number=e).astype(float))
                  for e in range(n)])
    sigma = model.noise_sigma(f, T_US)
    for part in (z.real, z.imag):
        ratio = part.var(axis=0, ddof=1) / sigma**2
        assert abs(ratio.mean() - 1.0) < 0.08  # 4800 samples: about 2 % standard error


# -- thermal drift -----------------------------------------------------------------


@pytest.mark.parametrize("serial", SERIALS[:3])
def test_thermal_drift_turns_the_phase(serial):
    pattern = without_taps(FixedPattern.for_board(serial, 12, 16))
    alpha = pattern.delay_temperature_coefficient_m_per_c
    model = SensorModel(flat(), fixed_pattern=pattern)
    f = 77 * BASE_FREQUENCY_HZ
    cold = bucket_phasor(model.expected_counts(f, T_US, temperature_c=30.0))
    warm = bucket_phasor(model.expected_counts(f, T_US, temperature_c=36.5))
    np.testing.assert_allclose(np.angle(warm / cold), 4 * math.pi * f * alpha * 6.5 / SPEED_OF_LIGHT_M_S, atol=1e-9)
    np.testing.assert_array_equal(model.expected_counts(f, T_US), model.expected_counts(f, T_US, temperature_c=30.0))
    # Rendered frames show it too, within the noise of the mean over the pixels.
    z0 = bucket_phasor(model.render(f, T_US, frequency_index=77, temperature_c=30.0).astype(float))
    z1 = bucket_phasor(model.render(f, T_US, frequency_index=77, temperature_c=36.5).astype(float))
    noise = model.noise_sigma(f, T_US) / np.abs(cold)
    tolerance = 5 * math.sqrt(2) * noise.mean() / math.sqrt(z0.size)
    assert abs(np.angle(z1 / z0).mean() - np.angle(warm / cold).mean()) < tolerance


def test_board_warm_up_drifts_the_frames():
    serial, f_index = SERIAL, 77
    url = f"emulator://flat?model=real&warmup_s=1&seed=4&width=16&height=12&serial={serial}"
    with mpitof.open_camera(url) as cam:
        frames = [cam.capture_frame(f_index) for _ in range(30)]
    first, last = frames[0], frames[-1]
    assert last.temperature_c - first.temperature_c > 3.5  # 30 -> ~34.5 C in 1.4 s
    truth = SensorModel(flat(), **BoardPhysics.of_model("real").parts(serial, 12, 16))
    f = first.frequency_hz
    turn = [
        np.angle(bucket_phasor(truth.expected_counts(f, T_US, temperature_c=fr.temperature_c)))
        for fr in (first, last)
    ]
    measured = np.angle(bucket_phasor(last.buckets.astype(float)) / bucket_phasor(first.buckets.astype(float)))
    modelled = np.angle(np.exp(1j * (turn[1] - turn[0])))
    noise = truth.noise_sigma(f, T_US) / np.abs(bucket_phasor(truth.expected_counts(f, T_US)))
    assert abs(measured.mean() - modelled.mean()) < 5 * math.sqrt(2) * noise.mean() / math.sqrt(measured.size)
    alpha = FixedPattern.for_board(serial, 12, 16).delay_temperature_coefficient_m_per_c
    drift = 4 * math.pi * f * alpha * (last.temperature_c - first.temperature_c) / SPEED_OF_LIGHT_M_S
    # The aliased harmonics turn by -3x and +5x the drift, so the phasor turns a little
    # less or more than the fundamental's share (by 4 |c_3| at most).
    assert modelled.mean() == pytest.approx(drift, rel=0.15)


# -- the board options -------------------------------------------------------------


IDEAL_DIGEST = "92db269bdf482b8f5ef2bafc2ffbf059f2051b9747ca77f18bdbf0dbaa7ff22f"


@pytest.mark.parametrize("extra", ["&model=ideal", "&model=ideal&fixed_pattern=off&adc=linear"])
def test_ideal_model_is_bit_identical(extra):
    # Digest of these frames as captured before the board models existed.
    digest = hashlib.sha256()
    for url in ("emulator://paper?seed=3&width=40&height=30",
                "emulator://flat?seed=2&width=16&height=12&correlation=square"):
        with mpitof.open_camera(url + extra) as cam:
            for i in (1, 40, 77):
                digest.update(cam.capture_frame(i).buckets.tobytes())
    assert digest.hexdigest() == IDEAL_DIGEST


def test_real_model_and_its_overrides():
    size = {"seed": "3", "width": "8", "height": "6"}
    real = make_board("flat", {**size, "model": "real"})
    assert real.sensor.waveform.correlation == "square" and real.sensor.adc is not None
    np.testing.assert_array_equal(real.sensor.fixed_pattern.delay_m, FixedPattern.for_board(SERIAL, 6, 8).delay_m)
    pieces = make_board("flat", {**size, "model": "real", "fixed_pattern": "off", "adc": "linear"})
    square = make_board("flat", {**size, "model": "ideal", "correlation": "square"})
    assert pieces.sensor.fixed_pattern.is_none and pieces.sensor.adc is None
    f = 40 * BASE_FREQUENCY_HZ
    frame = pieces.sensor.render(f, T_US, frequency_index=2)
    np.testing.assert_array_equal(frame, square.sensor.render(f, T_US, frequency_index=2))
    assert not np.array_equal(frame, real.sensor.render(f, T_US, frequency_index=2))
    only_pattern = make_board("flat", {**size, "model": "ideal", "fixed_pattern": "on"})
    assert only_pattern.sensor.waveform.correlation == "sine" and not only_pattern.sensor.fixed_pattern.is_none


def test_the_default_board_is_the_real_one():
    size = {"seed": "3", "width": "8", "height": "6"}
    default = make_board("flat", size).sensor
    real = make_board("flat", {**size, "model": "real"}).sensor
    assert default.waveform == real.waveform and default.adc == real.adc
    np.testing.assert_array_equal(default.fixed_pattern.delay_m, real.fixed_pattern.delay_m)
    f = 40 * BASE_FREQUENCY_HZ
    np.testing.assert_array_equal(default.render(f, T_US, frequency_index=2), real.render(f, T_US, frequency_index=2))


@pytest.mark.parametrize(
    "query, match",
    [
        ("model=bogus", r"model='bogus': expected one of ideal, real"),
        ("fixed_pattern=yes", r"fixed_pattern='yes': expected one of on, off"),
        ("adc=cubic", r"adc='cubic': expected one of linear, real"),
        ("warmup_s=0", r"warmup_s='0': must be > 0"),
        ("warmup_s=soon", r"warmup_s='soon': expected a number"),
    ],
)
def test_bad_options_are_one_clear_line(query, match):
    with pytest.raises(ConfigError, match=match) as info:
        mpitof.open_camera(f"emulator://flat?{query}")
    assert "\n" not in str(info.value)
    with pytest.raises(SettingError, match="ideal, real"):
        BoardPhysics.of_model("bogus")
