"""The stress list: never crash, never NaN where a value is promised, clear errors.

Property tests (hypothesis) over random scenes, then targeted cases: paths closer
than Rayleigh, a 60 dB amplitude range, depths at both ends of the range, more
components allowed than present, all-zero and NaN/inf pixels, bad arguments, and
the residual never growing across iterations.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from test_solver_synthetic import (
    RANGE_M,
    RAYLEIGH_M,
    TINY_SIGMA,
    nominal_frequencies,
    pll_frequencies,
    synth,
)

from mpitof.errors import SolverError
from mpitof.solver import Decomposition, decompose
from mpitof.solver.grid import FrequencyGrid
from mpitof.solver.model import Block, SweepModel
from mpitof.solver.refine import refine

F_PLL = pll_frequencies()
F_NOM = nominal_frequencies()


def check_promises(res: Decomposition, k_max: int) -> None:
    """Values are finite where promised and NaN exactly where absent."""
    count = res.count.astype(int)
    slot = np.arange(k_max)
    present = slot < count[..., None]
    assert np.all(count <= k_max)
    for name in ("depth", "amplitude", "phase", "depth_std"):
        arr = getattr(res, name)
        assert np.all(np.isfinite(arr[present])), name
        assert np.all(np.isnan(arr[~present])), name
    d = res.depth[present]
    assert np.all((d >= 0) & (d < res.depth_range_m))
    assert np.all(res.depth_std[present] >= 0)
    assert np.all(res.amplitude[present] >= 0)
    ok = ~res.invalid
    assert np.all(np.isfinite(res.residual[ok])) and np.all(res.residual[ok] >= 0)
    assert np.all(np.isfinite(res.noise_sigma[ok]))
    # Depths ascending.
    both = present[..., 1:] & present[..., :-1]
    assert np.all(np.diff(res.depth, axis=-1)[both] >= 0)


scene = st.fixed_dictionaries(
    {
        "paths": st.integers(0, 4),
        "k_max": st.integers(1, 4),
        "depths": st.lists(st.floats(0.0, RANGE_M * (1 - 1e-9)), min_size=4, max_size=4),
        "levels_db": st.lists(st.floats(-60.0, 0.0), min_size=4, max_size=4),
        "phases": st.lists(st.floats(0.0, 2 * np.pi), min_size=4, max_size=4),
        "sigma": st.sampled_from([0.0, 1e-6, 1e-3, 0.05, 0.5]),
        "given_sigma": st.booleans(),
        "dtype": st.sampled_from([np.complex64, np.complex128]),
        "pll": st.booleans(),
        "seed": st.integers(0, 2**16),
    }
)


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(scene)
def test_random_scenes_keep_every_promise(s: dict) -> None:
    rng = np.random.default_rng(s["seed"])
    f = F_PLL if s["pll"] else F_NOM
    k = s["paths"]
    depth = np.full((3, 4), np.nan)
    amp = np.zeros((3, 4), dtype=complex)
    depth[:, :k] = np.array(s["depths"][:k])
    amp[:, :k] = 10 ** (np.array(s["levels_db"][:k]) / 20) * np.exp(1j * np.array(s["phases"][:k]))
    z = synth(f, depth, amp * 100.0, s["sigma"], rng if s["sigma"] > 0 else None)
    z[2] = 0.0  # an all-zero pixel
    z = z.astype(s["dtype"])
    sigma = s["sigma"] if s["given_sigma"] else None
    res = decompose(z, f, s["k_max"], noise_sigma=sigma)
    check_promises(res, s["k_max"])
    assert res.count[2] == 0


def test_residual_never_grows_across_iterations() -> None:
    rng = np.random.default_rng(0)
    grid = FrequencyGrid.from_frequencies(F_PLL)
    model = SweepModel(grid)
    n = 400
    depth = np.sort(rng.uniform(0, 30, (n, 3)), axis=1)  # includes unresolvable pairs
    amp = 10 ** rng.uniform(-3, 0, (n, 3)) * np.exp(1j * rng.uniform(0, 6.3, (n, 3)))
    z = synth(F_PLL, depth, amp, 0.01, rng)
    block = Block.build(model, z, None)
    # Poor starting points, up to a Rayleigh width off.
    theta0 = grid.theta_from_depth(depth.T + rng.uniform(-1, 1, (3, n)) * RAYLEIGH_M)
    out = refine(model, block, theta0, max_iter=25, record_history=True)
    hist = np.array(out.history)
    start = model.evaluate(block, theta0).residual
    full = np.vstack([start, hist])
    diffs = np.diff(full, axis=0)
    assert np.all(diffs[np.isfinite(diffs)] <= 0.0)
    assert np.all(np.isfinite(out.theta)) and np.all(np.isfinite(out.residual))


@pytest.mark.parametrize("separation", [0.02, 0.1, 0.3, 0.6, 0.9])
def test_paths_closer_than_rayleigh_are_merged_or_flagged(separation: float) -> None:
    rng = np.random.default_rng(int(separation * 100))
    n = 40
    d0 = rng.uniform(2, 30, n)
    depth = np.stack([d0, d0 + separation * RAYLEIGH_M], axis=1)
    amp = 100 * np.exp(1j * rng.uniform(0, 2 * np.pi, (n, 2)))
    z = synth(F_PLL, depth, amp, 1.0, rng)
    res = decompose(z, F_PLL, 3, noise_sigma=1.0)
    check_promises(res, 3)
    two = res.count >= 2
    # Reported pairs closer than Rayleigh carry the flag; single paths sit between.
    assert np.all(res.unresolved[two] | (np.diff(res.depth[two][:, :2], axis=1)[:, 0] >= RAYLEIGH_M))
    one = res.count == 1
    mid = depth.mean(axis=1)
    assert np.all(np.abs(res.depth[one, 0] - mid[one]) < RAYLEIGH_M)


def test_sixty_db_amplitude_range() -> None:
    rng = np.random.default_rng(1)
    n = 30
    depth = np.tile([4.0, 17.0], (n, 1))
    amp = np.array([1e4, 10.0]) * np.exp(1j * rng.uniform(0, 2 * np.pi, (n, 2)))  # 60 dB
    z = synth(F_PLL, depth, amp, 0.05, rng)
    res = decompose(z, F_PLL, 3, noise_sigma=0.05)
    check_promises(res, 3)
    assert np.all(res.count == 2)
    np.testing.assert_allclose(res.depth[:, :2], depth, atol=5e-3)
    np.testing.assert_allclose(res.amplitude[:, 1], 10.0, rtol=1e-2)


@pytest.mark.parametrize("where", ["zero", "near-zero", "near-top", "both-ends"])
def test_depths_at_the_ends_of_the_range_wrap(where: str) -> None:
    rng = np.random.default_rng(2)
    n = 20
    if where == "zero":
        depth = np.tile([0.0, 20.0], (n, 1))
    elif where == "near-zero":
        depth = np.tile([1e-4, 10.0], (n, 1))
    elif where == "near-top":
        depth = np.tile([100.0, RANGE_M - 1e-4], (n, 1))
    else:  # 0.5 m apart across the wrap: resolvable by the circular geometry
        depth = np.tile([RANGE_M - 2.0, 2.0], (n, 1))
    amp = 100 * np.exp(1j * rng.uniform(0, 2 * np.pi, (n, 2)))
    z = synth(F_NOM, depth, amp)
    res = decompose(z, F_NOM, 2, noise_sigma=TINY_SIGMA)
    check_promises(res, 2)
    # Circular distance to the truth.
    for k in range(2):
        err = np.abs(res.depth[:, None, k] - depth)
        err = np.minimum(err, RANGE_M - err).min(axis=1)
        assert np.all(err < 1e-6)


def test_more_components_allowed_than_present() -> None:
    rng = np.random.default_rng(3)
    n = 40
    depth = np.tile([2.0, 9.0], (n, 1))
    amp = 100 * np.exp(1j * rng.uniform(0, 2 * np.pi, (n, 2)))
    z = synth(F_PLL, depth, amp, 1.0, rng)
    for k_max in (3, 5, 8):
        res = decompose(z, F_PLL, k_max, noise_sigma=1.0)
        check_promises(res, k_max)
        assert np.mean(res.count == 2) >= 0.95
        res = decompose(z, F_PLL, k_max)  # estimated noise
        check_promises(res, k_max)
        assert np.mean(res.count == 2) >= 0.9


def test_nan_and_inf_pixels_are_masked_and_the_rest_solved() -> None:
    rng = np.random.default_rng(4)
    depth = np.tile([3.0, 11.0], (6, 1))
    amp = np.tile([100.0, 50.0j], (6, 1))
    z = synth(F_PLL, depth, amp, 0.5, rng)
    z[1, 5] = np.nan
    z[3, 0] = np.inf
    z[4, :] = np.nan + 1j * np.nan
    res = decompose(z, F_PLL, 3, noise_sigma=0.5)
    check_promises(res, 3)
    np.testing.assert_array_equal(res.invalid, [False, True, False, True, True, False])
    np.testing.assert_array_equal(res.count, [2, 0, 2, 0, 0, 2])
    assert np.all(np.isnan(res.residual[res.invalid]))
    np.testing.assert_allclose(res.depth[~res.invalid, :2], depth[~res.invalid], atol=0.01)
    # A mask that excludes every sample of a pixel makes it invalid too.
    mask = np.zeros(z.shape, dtype=bool)
    mask[0] = True
    res = decompose(z, F_PLL, 3, noise_sigma=0.5, mask=mask)
    assert res.invalid[0] and res.count[0] == 0


def test_too_few_frequencies_for_the_components() -> None:
    f = F_NOM[:6]
    z = np.ones((2, 6), dtype=complex)
    with pytest.raises(SolverError, match="2K\\+1"):
        decompose(z, f, 3)
    assert decompose(z, f, 2, noise_sigma=0.1).count.shape == (2,)
    # A pixel with too few usable samples gets fewer paths, not an error.
    mask = np.zeros((2, 6), dtype=bool)
    mask[0, :3] = True
    res = decompose(synth(f, np.array([[3.0, 40.0]] * 2), np.array([[10.0, 10.0]] * 2)), f, 2,
                    noise_sigma=1e-6, mask=mask)
    assert res.count[0] == 1 and res.count[1] == 2


@pytest.mark.parametrize(
    ("z", "kwargs", "match"),
    [
        (np.ones((2, 77)), {}, "complex64 or complex128"),
        (np.ones((2, 77), dtype=np.int16), {}, "complex64 or complex128"),
        ([1j] * 77, {}, "numpy array"),
        (np.ones((2, 76), dtype=complex), {}, "76 frequencies"),
        (np.ones((2, 77), dtype=complex), {"max_components": 0}, "max_components"),
        (np.ones((2, 77), dtype=complex), {"max_components": True}, "max_components"),
        (np.ones((2, 77), dtype=complex), {"method": "lasso"}, "method"),
        (np.ones((2, 77), dtype=complex), {"noise_sigma": -1.0}, "noise_sigma"),
        (np.ones((2, 77), dtype=complex), {"noise_sigma": np.ones(3)}, "noise_sigma"),
        (np.ones((2, 77), dtype=complex), {"calibration": np.zeros(77)}, "calibration"),
        (np.ones((2, 77), dtype=complex), {"calibration": np.ones(5)}, "calibration"),
        (np.ones((2, 77), dtype=complex), {"mask": np.zeros((2, 77))}, "bool"),
        (np.ones((2, 77), dtype=complex), {"false_alarm": 0.0}, "false_alarm"),
        (np.ones((2, 77), dtype=complex), {"block_pixels": 0}, "block_pixels"),
        (np.ones((2, 77), dtype=complex), {"omp_columns": 10, "method": "omp"}, "omp_columns"),
    ],
)
def test_bad_arguments_raise_solver_error(z, kwargs, match) -> None:
    with pytest.raises(SolverError, match=match):
        decompose(z, F_NOM, **kwargs)


@pytest.mark.parametrize(
    ("freq", "match"),
    [
        (np.r_[F_NOM[:10], 5.5 * 0.7937e6], "off the n\\*f0 grid"),
        (np.r_[F_NOM[:10], F_NOM[3] * (1 + 1e-6)], "share the grid index"),
        (np.r_[F_NOM[:10], -1.0], "finite and > 0"),
        (np.r_[F_NOM[:10], np.nan], "finite and > 0"),
        (F_NOM[:1], "at least 2"),
    ],
)
def test_bad_frequencies_raise_solver_error(freq: np.ndarray, match: str) -> None:
    z = np.ones((1, freq.size), dtype=complex)
    with pytest.raises(SolverError, match=match):
        decompose(z, freq, 1)
