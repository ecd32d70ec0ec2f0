"""Raw buckets to phasors (eq. 4), saturation flags, and the noise estimate."""

from __future__ import annotations

import numpy as np
import pytest

from mpitof.emulator.response import SystemResponse
from mpitof.emulator.scene import Scene
from mpitof.emulator.sensor import SensorModel, SensorSettings
from mpitof.errors import SolverError
from mpitof.solver import estimate_noise_sigma, phasors, saturation_mask


def test_eq4_and_layout() -> None:
    raw = np.zeros((2, 4, 3, 5), dtype=np.uint16)
    raw[:, 0] = 100
    raw[:, 2] = 40
    raw[:, 3] = 7
    raw[:, 1] = 9  # m3 - m1 = -2: unsigned counts must not wrap
    raw[1, 0, 2, 4] = 65535
    z = phasors(raw)
    assert z.shape == (3, 5, 2) and z.dtype == np.complex128
    assert z[0, 0, 0] == 60 - 2j
    assert z[2, 4, 1] == (65535 - 40) - 2j
    assert phasors(raw, dtype=np.complex64).dtype == np.complex64
    # Any pixel layout after (F, 4): (F, 4, P) -> (P, F).
    assert phasors(raw.reshape(2, 4, 15)).shape == (15, 2)


def test_phasor_sign_matches_the_emulated_sensor() -> None:
    model = SensorModel(Scene.load("paper"), seed=0, response=SystemResponse.none())
    f = np.array([5, 40]) * 0.7937e6
    raw = np.stack([model.expected_counts(fr, 47_000.0) for fr in f])
    z = phasors(raw)
    np.testing.assert_allclose(z, model.ideal_phasors(f, 47_000.0), rtol=1e-9, atol=1e-6)


def test_saturation_mask() -> None:
    raw = np.full((3, 4, 2, 2), 1000, dtype=np.uint16)
    raw[1, 2, 0, 1] = 65535
    raw[2, 0, 1, 1] = 65535
    mask = saturation_mask(raw)
    assert mask.shape == (2, 2, 3)
    expected = np.zeros((2, 2, 3), dtype=bool)
    expected[0, 1, 1] = expected[1, 1, 2] = True
    np.testing.assert_array_equal(mask, expected)
    with pytest.raises(SolverError, match="full_scale"):
        saturation_mask(raw.astype(np.float64))
    np.testing.assert_array_equal(saturation_mask(raw.astype(float), full_scale=65535), expected)


@pytest.mark.parametrize(
    ("raw", "match"),
    [
        (np.zeros((3, 2, 2)), "shape \\(F, N"),
        (np.zeros((3,)), "shape \\(F, N"),
        (np.zeros((3, 4, 2), dtype=complex), "integer or float"),
        ([[1, 2, 3, 4]], "numpy array"),
    ],
)
def test_raw_errors(raw, match: str) -> None:
    with pytest.raises(SolverError, match=match):
        phasors(raw)


@pytest.mark.parametrize("seed", [0, 1])
def test_noise_estimate_from_synthetic_counts(seed: int) -> None:
    """Shot plus read noise with unknown gain and offset, modulation present."""
    rng = np.random.default_rng(seed)
    n_freq, n_px = 40, 3000
    gain, offset, read = 4.0, 800.0, 5.0  # e-/count, counts, counts
    dc = rng.uniform(2000, 40000, n_px)  # electrons
    mod = 0.5 * dc * rng.uniform(0.2, 1.0, n_px)
    phase = rng.uniform(0, 2 * np.pi, (n_freq, n_px))
    q = np.arange(4)[None, :, None]
    lam = dc + mod * np.cos(q * np.pi / 2 + phase[:, None, :])
    counts = rng.poisson(lam) / gain + offset + rng.normal(0, read, lam.shape)
    raw = np.clip(np.rint(counts), 0, 65535).astype(np.uint16)
    truth = np.sqrt(4 * dc / gain**2 + 4 * read**2 + 4 / 12)
    est = estimate_noise_sigma(raw)
    assert est.shape == (n_px,)
    np.testing.assert_allclose(est, truth, rtol=0.03)


def test_noise_estimate_skips_saturated_samples_and_handles_flat_levels() -> None:
    rng = np.random.default_rng(2)
    raw = np.rint(1000 + rng.normal(0, 3.0, (30, 4, 500)))
    raw[5, 1, :50] = 65535
    est = estimate_noise_sigma(raw.astype(np.uint16))
    np.testing.assert_allclose(np.median(est), np.sqrt(4 * (9 + 1 / 12)), rtol=0.03)
    with pytest.raises(SolverError, match="at least 2 frequencies"):
        estimate_noise_sigma(raw[:1].astype(np.uint16))
    full = np.full((3, 4, 5), 65535, dtype=np.uint16)
    with pytest.raises(SolverError, match="two usable samples"):
        estimate_noise_sigma(full)


def test_noise_estimate_on_the_emulator_at_saturation() -> None:
    settings = SensorSettings(signal_rate_e_per_s=9e6)  # bright: some buckets clip
    model = SensorModel(Scene.load("paper"), seed=4, response=SystemResponse.none(), settings=settings)
    f = np.arange(1, 78, 4) * 0.7937e6
    raw = np.stack([model.render(fr, 47_000.0, frequency_index=i) for i, fr in enumerate(f)])
    mask = saturation_mask(raw)
    assert mask.any()
    est = estimate_noise_sigma(raw)
    truth = np.sqrt(2) * model.noise_sigma(f[0], 47_000.0)
    ok = ~mask.all(axis=-1)
    np.testing.assert_allclose(est[ok], truth[ok], rtol=0.03)
