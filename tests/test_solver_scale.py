"""Scale equivariance: the answer does not depend on the units of ``z``.

Scaling ``z`` (and ``noise_sigma``) by ``s`` scales amplitudes, noise levels and
the residual by ``s`` and ``s^2`` and leaves counts, depths, phases, error bars and
flags alone, for float64 from 1e-300 to 1e300 and across the complex64 range.
"""

from __future__ import annotations

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from test_solver_synthetic import RAYLEIGH_M, pll_frequencies, synth

from mpitof.solver import decompose

F = pll_frequencies()


def scene(seed: int, paths: int, pixels: int = 6) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    depth = rng.uniform(1.0, 3.0, pixels)[:, None] + 1.5 * RAYLEIGH_M * np.arange(paths)[None, :]
    amp = rng.uniform(20.0, 60.0, (pixels, paths)) * np.exp(1j * rng.uniform(0, 2 * np.pi, (pixels, paths)))
    z = synth(F, depth, amp, 1.0, rng)
    z[0] = 0.0  # an all-zero pixel
    return z, depth


def check_equivariant(ref, res, scale: float, rtol: float, finite_squares: bool) -> None:
    np.testing.assert_array_equal(res.count, ref.count)
    for flag in ("merged", "unresolved", "invalid", "converged"):
        np.testing.assert_array_equal(getattr(res, flag), getattr(ref, flag))
    np.testing.assert_allclose(res.depth, ref.depth, rtol=rtol, atol=rtol)
    np.testing.assert_allclose(res.depth_std, ref.depth_std, rtol=rtol * 100)
    np.testing.assert_allclose(res.phase, ref.phase, rtol=rtol, atol=rtol)
    np.testing.assert_allclose(res.amplitude / scale, ref.amplitude, rtol=rtol)
    np.testing.assert_allclose(res.noise_sigma / scale, ref.noise_sigma, rtol=rtol * 100)
    if finite_squares:
        np.testing.assert_allclose(res.residual / scale**2, ref.residual, rtol=rtol * 100)


@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    seed=st.integers(0, 2**16),
    paths=st.integers(1, 3),
    exponent=st.floats(-300.0, 300.0),
    given_sigma=st.booleans(),
)
def test_float64_answers_are_scale_equivariant(
    seed: int, paths: int, exponent: float, given_sigma: bool
) -> None:
    z, _ = scene(seed, paths)
    ref = decompose(z, F, 3, noise_sigma=1.0 if given_sigma else None)
    # Scale in two halves so that the product itself neither overflows nor
    # underflows on the way to 1e+-300.
    half = 10.0 ** (exponent / 2)
    scale = half * half
    with np.errstate(over="ignore", under="ignore"):
        res = decompose(z * half * half, F, 3, noise_sigma=scale if given_sigma else None)
    # |scale| <= 1e150: the residual (squared units) is representable too.
    check_equivariant(ref, res, scale, 1e-9, abs(exponent) <= 150)
    assert not res.invalid.any()


@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 2**16), paths=st.integers(1, 3), exponent=st.integers(-100, 100))
def test_complex64_answers_are_scale_equivariant(seed: int, paths: int, exponent: int) -> None:
    """Powers of two are exact in float32: the answers are the same to the bit."""
    z, _ = scene(seed, paths)
    z = z.astype(np.complex64)
    scale = 2.0**exponent
    ref = decompose(z, F, 3, noise_sigma=1.0)
    res = decompose(z * np.float32(scale), F, 3, noise_sigma=scale)
    for name in ("count", "depth", "phase", "depth_std", "merged", "converged"):
        np.testing.assert_array_equal(getattr(res, name), getattr(ref, name))
    np.testing.assert_array_equal(res.amplitude, ref.amplitude * np.float32(scale))
    # The residual is squared: float32 holds it up to 3.4e38.
    if abs(exponent) <= 40:
        np.testing.assert_allclose(res.residual, ref.residual * np.float32(scale) ** 2, rtol=1e-6)


def test_extreme_scales_of_the_report() -> None:
    """The reported cases: 1e160 gave a wrong count and a NaN residual, 1e-160 a
    10x worse RMSE."""
    z, depth = scene(5, 3, pixels=40)
    ref = decompose(z, F, 3, noise_sigma=1.0)
    for scale in (1e-160, 1e160):
        with np.errstate(over="ignore"):
            res = decompose(z * scale, F, 3, noise_sigma=scale)
        check_equivariant(ref, res, scale, 1e-9, False)
        assert not np.isnan(res.residual).any()
        # 1e160^2 is past float64: the residual saturates, it is never NaN.
        assert np.all(res.residual[1:] == (np.inf if scale > 1 else res.residual[1:]))
    rmse = np.sqrt(np.nanmean((ref.depth[1:] - depth[1:]) ** 2))
    assert rmse < 0.01
