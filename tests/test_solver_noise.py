"""An unknown noise level (``noise_sigma=None``): the count does not depend on
``max_components``, false alarms stay at their rate, and the cost follows the
scene as with the noise level given."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from test_solver_order import mixed_scene
from test_solver_synthetic import RAYLEIGH_M, pll_frequencies, random_paths, synth

from mpitof.solver import crb_depth_std, decompose
from mpitof.solver.model import SweepModel

F = pll_frequencies()


def three_paths(rng: np.random.Generator, pixels: int, snr_db: float = 20.0):
    """Three equal paths 1.5 Rayleigh apart, first at 1-3 m."""
    depth = rng.uniform(1.0, 3.0, pixels)[:, None] + 1.5 * RAYLEIGH_M * np.arange(3)[None, :]
    amp = 10 ** (snr_db / 20) * np.exp(1j * rng.uniform(0, 2 * np.pi, (pixels, 3)))
    return depth, amp


@pytest.mark.parametrize(
    "seed", [0, pytest.param(1, marks=pytest.mark.slow), pytest.param(2, marks=pytest.mark.slow)]
)
def test_count_does_not_grow_with_max_components(seed: int) -> None:
    rng = np.random.default_rng(seed)
    depth, amp = three_paths(rng, 300)
    z = synth(F, depth, amp, 1.0, rng)
    for k in (3, 8, 16, 25, 38):  # 38 = (F - 1) / 2, the most the frequencies allow
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            res = decompose(z, F, k)
        assert np.mean(res.count == 3) >= 0.98, k
        ok = res.count == 3
        np.testing.assert_allclose(np.median(res.noise_sigma[ok]), 1.0, rtol=0.05)
        rmse = np.sqrt(np.mean((res.depth[ok][:, :3] - depth[ok]) ** 2, axis=0))
        crb = np.sqrt(np.mean(crb_depth_std(F, depth[ok], amp[ok], 1.0) ** 2, axis=0))
        assert np.all(rmse <= 1.25 * crb), k


@pytest.mark.parametrize("seed", [3, pytest.param(4, marks=pytest.mark.slow)])
def test_unknown_noise_false_alarms_stay_at_the_rate(seed: int) -> None:
    rng = np.random.default_rng(seed)
    n = 3000
    counts = np.repeat([0, 1, 2], n // 3)
    depth, amp = mixed_scene(rng, counts, snr_db=20.0)
    z = synth(F, depth, amp, 1.0, rng)
    res = decompose(z, F, 8)
    for c in (0, 1, 2):
        sel = counts == c
        # Spurious paths at most at the false-alarm rate (1e-3; binomial margin).
        assert np.mean(res.count[sel] > c) <= 2.5e-3 + 3.0 / sel.sum()
        assert np.mean(res.count[sel] == c) >= 0.99


def test_weak_paths_are_found_with_the_noise_unknown() -> None:
    """A second path 3 dB below the noise per sample is still above the detector's
    floor (about -7.7 dB for N = 77)."""
    rng = np.random.default_rng(5)
    n = 600
    depth, _ = random_paths(rng, n, 2, min_separation_m=2 * RAYLEIGH_M)
    amp = np.stack([np.full(n, 10.0), np.full(n, 10 ** (-3 / 20))], axis=1)
    amp = amp * np.exp(1j * rng.uniform(0, 2 * np.pi, (n, 2)))
    res = decompose(synth(F, depth, amp, 1.0, rng), F, 3)
    assert np.mean(res.count == 2) >= 0.6


def test_no_pixel_fits_more_paths_than_it_reports_plus_one(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    rng = np.random.default_rng(6)
    depth, amp = three_paths(rng, 200)
    z = synth(F, depth, amp, 1.0, rng)
    largest: list[int] = []
    real_evaluate = SweepModel.evaluate

    def recording(self, block, theta):
        largest.append(theta.shape[0])
        return real_evaluate(self, block, theta)

    monkeypatch.setattr(SweepModel, "evaluate", recording)
    res = decompose(z, F, 25)
    assert np.mean(res.count == 3) >= 0.98
    assert max(largest) <= int(res.count.max()) + 1


def test_cost_follows_the_scene_with_the_noise_unknown(monkeypatch: pytest.MonkeyPatch) -> None:
    """A 90 % single-path frame needs well under the work of a three-path frame,
    with the noise level unknown as with it given."""
    rng = np.random.default_rng(7)
    n = 1000
    work: list[int] = []
    real_evaluate = SweepModel.evaluate

    def counting(self, block, theta):
        work.append(theta.shape[0] * theta.shape[1])
        return real_evaluate(self, block, theta)

    monkeypatch.setattr(SweepModel, "evaluate", counting)
    totals = {}
    for name, counts in {
        "three": np.full(n, 3),
        "mostly-one": np.where(np.arange(n) % 10 == 0, 3, 1),
    }.items():
        depth, amp = mixed_scene(rng, counts, snr_db=25.0)
        z = synth(F, depth, amp, 1.0, rng)
        for sigma in (1.0, None):
            work.clear()
            res = decompose(z, F, 3, noise_sigma=sigma)
            assert np.mean(res.count == counts) >= 0.99
            totals[name, sigma] = sum(work)
    for sigma in (1.0, None):
        assert totals["mostly-one", sigma] < 0.5 * totals["three", sigma]
    # Unknown noise costs about what a known one does.
    assert totals["mostly-one", None] < 1.5 * totals["mostly-one", 1.0]


@pytest.mark.slow
@pytest.mark.parametrize(("k", "pixels"), [(25, 16), (38, 6)])
def test_fits_up_to_every_path_the_frequencies_allow_stay_finite(k: int, pixels: int) -> None:
    """``noise_sigma=0`` fits up to K paths: even 38 paths on 77 samples (an
    interpolation) give finite answers and no floating-point warnings.  (A 38-path
    fit costs about a second a pixel: a few pixels make the point.)"""
    from test_solver_stress import check_promises

    rng = np.random.default_rng(8)
    depth, amp = three_paths(rng, pixels)
    z = synth(F, depth, amp, 1.0, rng)
    for sigma in (0.0, 1e-9):
        res = decompose(z, F, k, noise_sigma=sigma)  # warnings are errors here
        check_promises(res, k)
        assert np.all((res.count == k) | res.merged | (res.count >= (F.size - 1) // 2 - 1))
