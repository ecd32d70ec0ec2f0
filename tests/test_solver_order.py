"""Per-pixel model order: dark pixels, stopping within the noise, false alarms,
the estimated-noise path, active-set compaction, saturation."""

from __future__ import annotations

import numpy as np
import pytest
from test_solver_synthetic import RAYLEIGH_M, pll_frequencies, random_paths, synth

from mpitof.solver import decompose, estimate_noise_sigma, phasors, saturation_mask
from mpitof.solver.model import SweepModel
from mpitof.solver.order import threshold_factor


def mixed_scene(rng: np.random.Generator, counts: np.ndarray, snr_db: float = 20.0):
    """Pixels with 0..3 paths; every path at ``snr_db`` per-sample SNR for sigma = 1."""
    pixels = counts.size
    depth, amp = random_paths(rng, pixels, 3, min_separation_m=1.5 * RAYLEIGH_M)
    amp = amp / np.abs(amp) * 10 ** (snr_db / 20)
    slot = np.arange(3)[None, :]
    depth = np.where(slot < counts[:, None], depth, np.nan)
    return depth, amp


def test_threshold_matches_the_papers_eps0() -> None:
    factor = [threshold_factor(np.array([77]), k, 1e-3)[0] / 77 for k in range(4)]
    assert factor == pytest.approx([1.389, 1.367, 1.344, 1.321], abs=2e-3)
    # No degrees of freedom left: no threshold.
    assert threshold_factor(np.array([2]), 2, 1e-3)[0] == 0.0


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_counts_follow_the_scene(seed: int) -> None:
    rng = np.random.default_rng(seed)
    f = pll_frequencies()
    counts = rng.integers(0, 4, 1200)
    depth, amp = mixed_scene(rng, counts)
    z = synth(f, depth, amp, 1.0, rng)
    res = decompose(z, f, 3, noise_sigma=1.0)
    assert np.mean(res.count == counts) >= 0.99
    # Dark pixels (pure noise) come out empty.
    dark = counts == 0
    assert np.all(np.isnan(res.depth[dark & (res.count == 0)]))
    assert np.mean(res.count[dark] == 0) >= 0.99


def test_false_alarm_rate_is_as_documented() -> None:
    rng = np.random.default_rng(11)
    f = pll_frequencies()
    n = 6000
    depth, amp = random_paths(rng, n, 1, amplitude_range=(20.0, 40.0))
    z = synth(f, depth, amp, 1.0, rng)
    for fa in (1e-3, 3e-2):
        res = decompose(z, f, 3, noise_sigma=1.0, false_alarm=fa)
        extra = np.mean(res.count > 1)
        # Binomial: mean fa, generous bounds (the chi-square law is asymptotic).
        assert extra <= 2.5 * fa + 3.0 / n
        assert np.all(res.count >= 1)
    assert extra >= 0.3 * fa


def test_dark_and_all_zero_pixels_are_skipped() -> None:
    rng = np.random.default_rng(12)
    f = pll_frequencies()
    z = np.zeros((50, f.size), dtype=complex)
    z[25:] = synth(f, np.full((25, 1), np.nan), np.zeros((25, 1)), 2.0, rng)  # noise only
    res = decompose(z, f, 3, noise_sigma=2.0)
    assert np.all(res.count[:25] == 0)
    assert np.mean(res.count[25:] == 0) >= 0.9
    assert np.all(res.residual[:25] == 0.0)
    assert np.all(np.isnan(res.depth[res.count == 0]))
    assert not res.invalid.any()


@pytest.mark.parametrize("method", ["auto", "omp"])
def test_estimated_noise_level_gives_the_same_counts(method: str) -> None:
    rng = np.random.default_rng(13)
    f = pll_frequencies()
    counts = np.repeat([1, 2, 3], 40 if method == "omp" else 300)
    depth, amp = mixed_scene(rng, counts, snr_db=25.0)
    depth[:, :] = np.where(np.isfinite(depth), depth, np.nan)
    sigma = 1.5
    z = synth(f, depth, amp * sigma, sigma, rng)
    kwargs = {"omp_columns": 8192} if method == "omp" else {}
    res = decompose(z, f, 3, method=method, **kwargs)
    if method == "auto":
        assert np.mean(res.count == counts) >= 0.99
    else:  # OMP's own leakage adds residual: it may keep an extra atom.
        assert np.mean(res.count >= counts) >= 0.99
    ok = res.count == counts
    if method == "omp":
        # At K atoms OMP's leakage stays in the residual (2x sigma for three paths
        # at 25 dB); below K the estimate comes from the fit with one atom more.
        ok &= res.count < 3
    np.testing.assert_allclose(np.median(res.noise_sigma[ok]), sigma, rtol=0.05)


def test_zero_noise_means_fit_up_to_k_paths() -> None:
    rng = np.random.default_rng(14)
    f = pll_frequencies()
    depth, amp = random_paths(rng, 20, 2)
    z = synth(f, depth, amp, 0.5, rng)
    res = decompose(z, f, 3, noise_sigma=0.0)
    # Nothing is "within the noise": every pixel gets a third path unless the fit
    # degenerates and merges it away.
    assert np.all((res.count == 3) | res.merged)
    assert np.all(np.isfinite(res.depth[res.count == 3]))


def test_cost_follows_scene_complexity(monkeypatch: pytest.MonkeyPatch) -> None:
    """Active-set compaction: a 90 % single-path scene needs under half the work."""
    rng = np.random.default_rng(15)
    f = pll_frequencies()
    n = 1000
    work: list[int] = []
    real_evaluate = SweepModel.evaluate

    def counting(self, block, theta):
        work.append(theta.shape[0] * theta.shape[1])  # paths x pixels evaluated
        return real_evaluate(self, block, theta)

    monkeypatch.setattr(SweepModel, "evaluate", counting)
    totals = {}
    for name, counts in {
        "three": np.full(n, 3),
        "mostly-one": np.where(np.arange(n) % 10 == 0, 3, 1),
    }.items():
        work.clear()
        depth, amp = mixed_scene(rng, counts, snr_db=25.0)
        res = decompose(synth(f, depth, amp, 1.0, rng), f, 3, noise_sigma=1.0)
        assert np.mean(res.count == counts) >= 0.99
        totals[name] = sum(work)
    assert totals["mostly-one"] < 0.5 * totals["three"]


def test_saturated_samples_are_left_out_not_the_pixel() -> None:
    rng = np.random.default_rng(16)
    f = pll_frequencies()
    n_px = 40
    depth, amp = random_paths(rng, n_px, 2, amplitude_range=(3000.0, 5000.0))
    z = synth(f, depth, amp)
    # Build raw buckets around a DC level; push a few frequencies to full scale.
    dc = 20000.0
    m0 = dc + z.real / 2
    m2 = dc - z.real / 2
    m3 = dc + z.imag / 2
    m1 = dc - z.imag / 2
    raw = np.stack([m0, m1, m2, m3])  # (4, P, F)
    raw = np.round(raw + rng.normal(0, 3, raw.shape))
    bad = rng.random((n_px, f.size)) < 0.1
    raw[0][bad] = 65535  # the ADC clips bucket 0
    raw = np.clip(raw, 0, 65535).astype(np.uint16).transpose(2, 0, 1)  # (F, 4, P)
    mask = saturation_mask(raw)
    np.testing.assert_array_equal(mask, bad)
    zz = phasors(raw)
    sigma = estimate_noise_sigma(raw)
    res = decompose(zz, f, 3, noise_sigma=sigma, mask=mask)
    assert np.all(res.count == 2)
    np.testing.assert_allclose(res.depth[:, :2], depth, atol=0.01)
    # Without the mask the clipped samples wreck the fit.
    worse = decompose(zz, f, 3, noise_sigma=sigma)
    assert np.mean(np.abs(worse.depth[:, :2] - depth) > 0.01) > 0.2 or np.any(worse.count != 2)
