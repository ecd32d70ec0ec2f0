"""Sensor physics: phasor convention, noise statistics, saturation, determinism."""

from __future__ import annotations

import math

import numpy as np
import pytest

from mpitof.constants import BASE_FREQUENCY_HZ, DEFAULT_INTEGRATION_TIME_US, SPEED_OF_LIGHT_M_S
from mpitof.emulator.response import SystemResponse
from mpitof.emulator.scene import Scene
from mpitof.emulator.sensor import ADC_MAX_COUNTS, SensorModel, SensorSettings
from mpitof.emulator.textmap import text_mask
from mpitof.errors import ConfigError, SettingError

T_US = DEFAULT_INTEGRATION_TIME_US
SWEEP_HZ = np.arange(1, 78) * BASE_FREQUENCY_HZ


@pytest.fixture(scope="module")
def paper() -> SensorModel:
    return SensorModel(Scene.load("paper"), seed=3)


def small(name: str = "paper", **overrides: str) -> Scene:
    """A 16 x 12 version of a shipped scene, for statistics over many frames."""
    return Scene.load(name, {"width": "16", "height": "12", **overrides})


def phasor(buckets: np.ndarray) -> np.ndarray:
    m = buckets.astype(np.float64)
    return (m[0] - m[2]) + 1j * (m[3] - m[1])


# -- phasor convention ------------------------------------------------------------------


@pytest.mark.parametrize("n", [1, 3, 40, 77])
def test_phasor_sign_convention(paper, n):
    f = n * BASE_FREQUENCY_HZ
    z = phasor(paper.expected_counts(f, T_US))
    depth, amplitude = paper.true_components()
    # Written out from the project's convention, independently of the sensor code.
    delays = np.exp(1j * 4 * np.pi * f * np.nan_to_num(depth) / SPEED_OF_LIGHT_M_S)
    paths = np.sum(amplitude * delays, axis=-1)
    expected = paper.phasor_scale(T_US) * paper.response.h(f) * paths
    assert paper.phasor_scale(T_US) > 0
    np.testing.assert_allclose(z, expected, rtol=1e-9, atol=1e-6)
    ideal = paper.ideal_phasors(np.array([f]), T_US)[..., 0]
    np.testing.assert_allclose(z, ideal, rtol=1e-9, atol=1e-6)


def test_single_path_phase_advances_with_distance():
    d = 2.5
    model = SensorModel(small("flat", distance_m=str(d)), response=SystemResponse.none())
    for f in (1e6, 10e6, 33.3e6):
        z = phasor(model.expected_counts(f, T_US))
        expected_phase = (4 * np.pi * f * d / SPEED_OF_LIGHT_M_S + np.pi) % (2 * np.pi) - np.pi
        np.testing.assert_allclose(np.angle(z), expected_phase, atol=1e-9)


def test_ideal_phasors_with_and_without_response(paper):
    f = SWEEP_HZ[::7]
    raw = paper.ideal_phasors(f, T_US)
    calibrated = paper.ideal_phasors(f, T_US, with_response=False)
    assert raw.shape == (120, 160, f.size) and raw.dtype == np.complex128
    np.testing.assert_allclose(raw, calibrated * paper.response.h(f), rtol=1e-12)


# -- statistics over many frames -----------------------------------------------------


def test_mean_of_renders_matches_expected_counts():
    model = SensorModel(small(), seed=1)
    f, n_frames = 17 * BASE_FREQUENCY_HZ, 300
    frames = np.stack(
        [model.render(f, T_US, frequency_index=17, exposure_number=i) for i in range(n_frames)]
    ).astype(np.float64)
    expected = model.expected_counts(f, T_US)
    sigma_mean = frames.std(axis=0, ddof=1) / math.sqrt(n_frames)
    z_scores = (frames.mean(axis=0) - expected) / sigma_mean
    assert np.abs(z_scores).max() < 5.5
    assert abs(z_scores.mean()) < 4.0 / math.sqrt(z_scores.size) * 1.5


@pytest.mark.parametrize("seed", [0, 7])
def test_noise_variance_matches_shot_plus_read_model(seed):
    # A uniform scene lets us pool every pixel of the frame.
    model = SensorModel(small("flat"), seed=seed)
    s = model.settings
    f, n_frames = 30 * BASE_FREQUENCY_HZ, 200
    frames = np.stack(
        [model.render(f, T_US, frequency_index=30, exposure_number=i) for i in range(n_frames)]
    ).astype(np.float64)
    residual = frames - model.expected_counts(f, T_US)
    expected_electrons = (model.expected_counts(f, T_US) - s.offset_counts) * s.gain_e_per_count
    bucket_variance = expected_electrons / s.gain_e_per_count**2 + s.read_noise_counts**2 + 1 / 12
    ratio = residual.var(axis=0, ddof=1) / bucket_variance  # (4, H, W)
    # 200 frames x 192 pixels per bucket: the pooled ratio has a std of about 0.7 %.
    np.testing.assert_allclose(ratio.reshape(4, -1).mean(axis=1), 1.0, atol=0.04)
    z_noise = phasor(np.moveaxis(residual, 1, 0))  # (N, H, W)
    sigma = model.noise_sigma(f, T_US)
    for part in (z_noise.real, z_noise.imag):
        assert (part.var(axis=0, ddof=1) / sigma**2).mean() == pytest.approx(1.0, abs=0.04)
    assert abs(np.mean(z_noise.real * z_noise.imag) / np.mean(sigma**2)) < 0.03


def test_noise_sigma_has_frame_shape_and_grows_with_light(paper):
    sigma = paper.noise_sigma(SWEEP_HZ[0], T_US)
    assert sigma.shape == (120, 160)
    np.testing.assert_array_equal(sigma, paper.noise_sigma(SWEEP_HZ[-1], T_US))
    assert (paper.noise_sigma(SWEEP_HZ[0], 2 * T_US) > sigma).all()


# -- the paper scene ------------------------------------------------------------------


def test_left_half_three_components_right_half_two(paper):
    depth, amplitude = paper.true_components()
    assert depth.shape == amplitude.shape == (120, 160, 3)
    present = np.isfinite(depth)
    np.testing.assert_array_equal(present, amplitude > 0)
    assert (present[:, :80].sum(-1) == 3).all()
    assert (present[:, 80:].sum(-1) == 2).all()
    np.testing.assert_allclose(depth[:, :80], np.broadcast_to([0.30, 3.68, 8.07], (120, 80, 3)))
    assert np.isnan(depth[:, 80:, 1]).all()


def test_paper_amplitudes_are_comparable(paper):
    _, amplitude = paper.true_components()
    for pixel in amplitude.reshape(-1, 3):
        returns = pixel[pixel > 0]
        assert returns.max() / returns.min() <= 4.0


def test_mit_text_appears_in_the_wall_amplitude(paper):
    _, amplitude = paper.true_components()
    wall = amplitude[..., 2]
    ink = text_mask("MIT", height=120, width=160, text_height=0.45)
    assert ink[:, :80].any() and ink[:, 80:].any()
    for half in (slice(0, 80), slice(80, 160)):
        inside, outside = wall[:, half][ink[:, half]], wall[:, half][~ink[:, half]]
        assert np.ptp(inside) == 0 and np.ptp(outside) == 0
        assert inside[0] == pytest.approx(0.5 * outside[0])
    # The sheets carry no text.
    assert np.ptp(amplitude[..., 0]) == 0


def test_default_snr_meets_target(paper):
    """Weakest return, worst frequency: per-sample |a|^2 / E|n|^2 >= 25 dB."""
    _, amplitude = paper.true_components()
    sigma = paper.noise_sigma(SWEEP_HZ[-1], T_US)
    contrast = paper.response.contrast(SWEEP_HZ).min()
    signal = (paper.phasor_scale(T_US) * contrast * amplitude) ** 2
    snr = np.where(amplitude > 0, signal / (2 * sigma[..., None] ** 2), np.inf)
    assert 10 * np.log10(snr.min()) >= 25.0


def test_paper_sweep_does_not_saturate_at_47ms(paper):
    peak = max(paper.expected_counts(f, T_US).max() for f in SWEEP_HZ)
    assert 0.5 * ADC_MAX_COUNTS < peak < ADC_MAX_COUNTS - 10 * 40
    frame = paper.render(SWEEP_HZ[0], T_US, frequency_index=1)
    assert frame.max() < ADC_MAX_COUNTS
    assert frame.min() > paper.settings.offset_counts


# -- saturation, scaling, determinism -----------------------------------------------


def test_long_exposure_saturates(paper):
    frame = paper.render(SWEEP_HZ[0], 1_000_000.0, frequency_index=1)
    assert frame.dtype == np.uint16 and frame.shape == (4, 120, 160)
    assert frame.max() == ADC_MAX_COUNTS
    over = paper.expected_counts(SWEEP_HZ[0], 1_000_000.0) > ADC_MAX_COUNTS + 100
    assert over.any()
    assert (frame[over] == ADC_MAX_COUNTS).all()


def test_integration_time_scales_signal_and_ambient(paper):
    offset = paper.settings.offset_counts
    f = SWEEP_HZ[10]
    short = paper.expected_counts(f, 10_000.0) - offset
    long = paper.expected_counts(f, 30_000.0) - offset
    np.testing.assert_allclose(long, 3 * short, rtol=1e-12)
    assert paper.phasor_scale(30_000.0) == pytest.approx(3 * paper.phasor_scale(10_000.0))


def test_ambient_raises_the_dc_level_only():
    dark = SensorModel(small(ambient="0"), response=SystemResponse.none())
    bright = SensorModel(small(ambient="1"), response=SystemResponse.none())
    f = SWEEP_HZ[5]
    np.testing.assert_allclose(
        phasor(dark.expected_counts(f, T_US)), phasor(bright.expected_counts(f, T_US)), atol=1e-6
    )
    lift = bright.expected_counts(f, T_US) - dark.expected_counts(f, T_US)
    s = dark.settings
    np.testing.assert_allclose(lift, s.signal_rate_e_per_s * T_US * 1e-6 / s.gain_e_per_count)


def test_render_is_deterministic():
    scene = small()
    a = SensorModel(scene, seed=5).render(SWEEP_HZ[3], T_US, frequency_index=4, exposure_number=2)
    b = SensorModel(scene, seed=5).render(SWEEP_HZ[3], T_US, frequency_index=4, exposure_number=2)
    np.testing.assert_array_equal(a, b)
    model = SensorModel(scene, seed=5)
    for other in (
        model.render(SWEEP_HZ[3], T_US, frequency_index=4, exposure_number=3),
        model.render(SWEEP_HZ[3], T_US, frequency_index=5, exposure_number=2),
        model.render(SWEEP_HZ[3], T_US + 1, frequency_index=4, exposure_number=2),
        SensorModel(scene, seed=6).render(SWEEP_HZ[3], T_US, frequency_index=4, exposure_number=2),
    ):
        assert not np.array_equal(a, other)


def test_scene_sections_and_arguments_pick_settings_and_response():
    scene = small(**{"sensor.gain_e_per_count": "3"})
    model = SensorModel(scene)
    assert model.settings.gain_e_per_count == 3.0
    assert model.response == SystemResponse()  # the response is the camera's, not the scene's
    with pytest.raises(ConfigError):
        small(**{"response.cable_offset_m": "0"})
    chosen = SensorSettings(read_noise_counts=0.0)
    model = SensorModel(scene, settings=chosen, response=SystemResponse.none())
    assert model.settings is chosen and model.response == SystemResponse.none()
    assert SensorModel("flat").scene.name == "flat"


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"frequency_hz": 0.0}, r"frequency_hz must be in \(0, 1e\+09\]"),
        ({"frequency_hz": math.nan}, "frequency_hz"),
        ({"integration_time_us": 0.5}, r"integration_time_us must be in \[1, 1e\+06\]"),
        ({"integration_time_us": 2e6}, "integration_time_us"),
        ({"frequency_index": -1}, "frequency_index must be an integer >= 0"),
        ({"frequency_index": 1.5}, "frequency_index"),
        ({"exposure_number": -2}, "exposure_number"),
    ],
)
def test_render_rejects_out_of_range_arguments(paper, kwargs, match):
    args = {"frequency_hz": 1e6, "integration_time_us": T_US, "frequency_index": 1}
    args.update(kwargs)
    with pytest.raises(SettingError, match=match):
        paper.render(**args)


def test_other_methods_validate(paper):
    with pytest.raises(SettingError):
        paper.ideal_phasors(np.ones((2, 2)) * 1e6, T_US)
    with pytest.raises(SettingError):
        paper.ideal_phasors(np.array([1e6, -1.0]), T_US)
    with pytest.raises(SettingError):
        paper.noise_sigma(1e6, 0.0)
    with pytest.raises(SettingError):
        paper.expected_counts(2e9, T_US)
    with pytest.raises(SettingError):
        SensorModel(small(), seed=-1)


# -- system response ------------------------------------------------------------------


def test_each_emulated_board_has_its_own_pll_errors():
    a, b = SystemResponse.for_board("EMU-00000001"), SystemResponse.for_board("EMU-00000002")
    assert a.cable_offset_m == b.cable_offset_m == 18.56
    assert a.pll_phase_seed != b.pll_phase_seed
    assert not np.allclose(a.h(SWEEP_HZ), b.h(SWEEP_HZ))
    assert SystemResponse.for_board("EMU-00000001") == a


def test_response_none_is_identity():
    np.testing.assert_array_equal(SystemResponse.none().h(SWEEP_HZ), np.ones(SWEEP_HZ.size))


def test_response_model():
    response = SystemResponse(pll_phase_error_rad_rms=0.0)
    h = response.h(SWEEP_HZ)
    np.testing.assert_allclose(np.abs(h), 1 / np.sqrt(1 + (SWEEP_HZ / 80e6) ** 2))
    expected = np.exp(1j * 4 * np.pi * SWEEP_HZ * 18.56 / SPEED_OF_LIGHT_M_S)
    np.testing.assert_allclose(h / np.abs(h), expected, atol=1e-12)
    assert np.all(np.diff(np.abs(h)) < 0)


def test_pll_phase_errors_are_fixed_per_frequency_index():
    base = SystemResponse(pll_phase_error_rad_rms=0.0).h(SWEEP_HZ)
    noisy = SystemResponse(pll_phase_error_rad_rms=0.01)
    error = np.angle(noisy.h(SWEEP_HZ) / base)
    np.testing.assert_array_equal(error, np.angle(noisy.h(SWEEP_HZ) / base))
    # A frequency synthesized a few hertz off keeps the error of its index.
    shifted = SWEEP_HZ + 3.0
    base_shifted = SystemResponse(pll_phase_error_rad_rms=0.0).h(shifted)
    np.testing.assert_allclose(np.angle(noisy.h(shifted) / base_shifted), error, atol=1e-12)
    assert 0.005 < error.std() < 0.015
    other = SystemResponse(pll_phase_error_rad_rms=0.01, pll_phase_seed=1)
    assert not np.allclose(np.angle(other.h(SWEEP_HZ) / base), error)


def test_response_rejects_bad_frequencies():
    with pytest.raises(SettingError, match="frequency_hz"):
        SystemResponse().h(np.array([1e6, np.inf]))
