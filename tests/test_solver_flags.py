"""The per-pixel flags describe the answer returned: ``merged`` only where a
collapsed path was dropped from it, ``invalid`` where nothing could be judged,
``unresolved`` from the reported depths, ``converged`` of the fit returned."""

from __future__ import annotations

import numpy as np
import pytest
from test_solver_synthetic import RAYLEIGH_M, pll_frequencies, synth

from mpitof.solver import decompose
from mpitof.solver.order import threshold_factor

F = pll_frequencies()


def two_paths(rng: np.random.Generator, pixels: int, ratio: float, strong_db: float = 70.0):
    depth = np.stack([rng.uniform(1.0, 3.0, pixels), rng.uniform(8.0, 12.0, pixels)], axis=1)
    strong = 10 ** (strong_db / 20)
    amp = np.stack([np.full(pixels, strong), np.full(pixels, strong / ratio)], axis=1)
    return depth, amp * np.exp(1j * rng.uniform(0, 2 * np.pi, (pixels, 2)))


@pytest.mark.parametrize("ratio", [100.0, 1000.0])
@pytest.mark.parametrize("sigma", [1.0, None])
@pytest.mark.parametrize("seed", [0, pytest.param(1, marks=pytest.mark.slow)])
def test_no_merged_flag_without_a_merge(ratio: float, sigma: float | None, seed: int) -> None:
    rng = np.random.default_rng(seed)
    depth, amp = two_paths(rng, 500, ratio)
    res = decompose(synth(F, depth, amp, 1.0, rng), F, 3, noise_sigma=sigma)
    assert np.mean(res.count == 2) >= 0.99
    assert np.mean(res.merged) <= 0.004


@pytest.mark.parametrize("sigma", [1.0, None])
def test_merged_means_a_path_the_data_asked_for_was_dropped(sigma: float | None) -> None:
    """Pairs far below the Rayleigh width at high SNR: where the fit collapses the
    pixel is flagged, and its answer is then short of the noise (it wanted the
    path); pixels whose answer is within the noise are never flagged."""
    rng = np.random.default_rng(2)
    n = 600
    first = rng.uniform(2.0, 20.0, n)
    sep = rng.uniform(0.01, 0.08, n) * RAYLEIGH_M
    depth = np.stack([first, first + sep], axis=1)
    amp = 300.0 * np.exp(1j * rng.uniform(0, 2 * np.pi, (n, 2)))
    res = decompose(synth(F, depth, amp, 1.0, rng), F, 3, noise_sigma=sigma)
    assert res.merged.any()
    flagged = res.merged
    count = res.count.astype(int)
    assert np.all(count[flagged] < 3)
    # The data asked for another path: the returned fit is not within the noise.
    eps0 = np.array([threshold_factor(np.array([F.size]), c, 1e-3)[0] for c in count])
    assert not np.any(flagged & (res.residual <= eps0))


def test_too_few_samples_is_invalid_not_dark() -> None:
    rng = np.random.default_rng(3)
    z = synth(F, np.full((6, 1), 5.0), np.full((6, 1), 50.0), 1.0, rng)
    mask = np.zeros(z.shape, dtype=bool)
    mask[0] = True  # nothing left
    mask[1, 2:] = True  # 2 samples: cannot hold a path and judge it
    mask[2, 3:] = True  # 3 samples: one path, judged
    res = decompose(z, F, 3, noise_sigma=1.0, mask=mask)
    np.testing.assert_array_equal(res.invalid, [True, True, False, False, False, False])
    assert np.all(res.count[:2] == 0) and np.all(np.isnan(res.residual[:2]))
    assert np.all(res.count[2:] == 1)


def test_unresolved_and_converged_describe_the_reported_paths() -> None:
    rng = np.random.default_rng(4)
    n = 200
    first = rng.uniform(2.0, 20.0, n)
    sep = np.where(np.arange(n) % 2 == 0, 0.7, 2.0) * RAYLEIGH_M
    depth = np.stack([first, first + sep], axis=1)
    amp = 1000.0 * np.exp(1j * rng.uniform(0, 2 * np.pi, (n, 2)))
    res = decompose(synth(F, depth, amp, 1.0, rng), F, 3, noise_sigma=1.0)
    two = res.count == 2
    gap = res.depth[:, 1] - res.depth[:, 0]
    np.testing.assert_array_equal(res.unresolved[two], gap[two] < res.rayleigh_m)
    assert not res.unresolved[res.count < 2].any()
    assert res.converged.all()
