"""Numerical stability of the default solver at K up to 8: no floating-point
warning (pytest turns them into errors), every output finite where a pixel is
valid, on square-wave harmonic ghosts and adversarial inputs, with the plain
atoms and with harmonic atoms and physical amplitudes."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mpitof.constants import BASE_FREQUENCY_HZ, SPEED_OF_LIGHT_M_S
from mpitof.solver import Decomposition, FrequencyGrid, decompose
from mpitof.solver.harmonics import Harmonics
from mpitof.solver.model import SweepModel
from mpitof.solver.smallsolve import inverse_diagonal, solve_hermitian

F = np.arange(1, 78) * BASE_FREQUENCY_HZ
W = 4.0 * np.pi * F / SPEED_OF_LIGHT_M_S
RANGE_M = SPEED_OF_LIGHT_M_S / (2.0 * BASE_FREQUENCY_HZ)
#: Triangle correlation: harmonic m at 1/m^2; with 4 buckets m = 3, 7 alias as
#: exp(-j m phi) and m = 5 as exp(+j m phi).
HARMONICS = ((1, 1), (3, -1), (5, 1), (7, -1))
#: The same ghosts as the solver's atoms see them.
TRIANGLE = Harmonics(
    np.array([sign * m for m, sign in HARMONICS[1:]]),
    np.tile([1.0 / m**2 for m, _ in HARMONICS[1:]], (F.size, 1)),
)


def ghosts(depths, amps, n_pix, rng, sigma=0.1, band_hz=None):
    """Phasors of a square-wave camera: every path brings its aliased harmonics."""
    z = np.zeros((n_pix, F.size), dtype=np.complex128)
    for d, a in zip(depths, amps, strict=True):
        for m, sign in HARMONICS:
            c = np.full(F.size, 1.0 / m**2)
            if band_hz is not None:
                c *= np.sqrt((1 + (F / band_hz) ** 2) / (1 + (m * F / band_hz) ** 2))
            z += a * c * np.exp(1j * sign * m * W * d)
    return z + noise(z.shape, rng, sigma)


def noise(shape, rng, sigma):
    return sigma / np.sqrt(2) * (rng.standard_normal(shape) + 1j * rng.standard_normal(shape))


def paths(depths, amps, n_pix):
    z = np.zeros((n_pix, F.size), dtype=np.complex128)
    for d, a in zip(depths, amps, strict=True):
        z += np.asarray(a)[..., None] * np.exp(1j * W * np.asarray(d)[..., None])
    return z


def check(res: Decomposition, k: int, *, std_positive: bool = True) -> None:
    """The promises of a decomposition at K = k."""
    valid = ~res.invalid
    assert np.all(res.count <= k)
    present = np.arange(k) < res.count[..., None]
    assert np.array_equal(np.isfinite(res.depth), present)
    for name in ("depth", "amplitude", "phase", "depth_std"):
        arr = getattr(res, name)
        assert np.all(np.isfinite(arr[present])), name
    d = res.depth[present]
    assert np.all((d >= 0.0) & (d < res.depth_range_m))
    std = res.depth_std[present]
    assert np.all(std > 0.0) if std_positive else np.all(std >= 0.0)
    assert np.all(np.isfinite(res.residual[valid]))
    assert np.all(np.isfinite(res.noise_sigma[valid]))


@pytest.mark.parametrize("k", range(1, 9))
@pytest.mark.parametrize("sigma", [0.1, None])
def test_harmonic_ghosts_of_three_layers(k: int, sigma: float | None) -> None:
    """The paper's layers with their harmonic ghosts: at K = 5 and 7 the solve
    overflowed here before its factors were bounded (300 pixels hold a few
    such fits)."""
    rng = np.random.default_rng(k)
    z = ghosts([0.30, 3.68, 8.07], [1.0, 0.7, 0.5], 300, rng)
    check(decompose(z, F, k, noise_sigma=sigma), k)


@pytest.mark.parametrize("k", range(1, 9))
def test_harmonic_ghosts_of_a_flat_wall_band_limited(k: int) -> None:
    rng = np.random.default_rng(10 + k)
    z = ghosts([2.0], [1.0], 120, rng, band_hz=60e6)
    for sigma in (0.1, None):
        check(decompose(z, F, k, noise_sigma=sigma), k)


@pytest.mark.parametrize("k", [5, 8])
def test_harmonic_ghosts_complex64_and_masked(k: int) -> None:
    rng = np.random.default_rng(20 + k)
    z = ghosts([0.30, 3.68, 8.07], [1.0, 0.7, 0.5], 100, rng, band_hz=60e6)
    mask = rng.random(z.shape) < 0.2
    check(decompose(z.astype(np.complex64), F, k, noise_sigma=0.1), k)
    check(decompose(z, F, k, noise_sigma=None, mask=mask), k)


@pytest.mark.parametrize("k", range(1, 9))
@pytest.mark.parametrize("amplitudes", ["complex", "physical"])
def test_harmonic_atoms_and_physical_amplitudes_up_to_eight_paths(k: int, amplitudes: str) -> None:
    """The ghosts fitted by the atoms that hold them, complex or physical, with
    the noise given or not: every promise, and one path per layer."""
    rng = np.random.default_rng(40 + k)
    z = ghosts([0.30, 3.68, 8.07], [1.0, 0.7, 0.5], 200, rng)
    for sigma in (0.1, None):
        res = decompose(z, F, k, noise_sigma=sigma, harmonics=TRIANGLE, amplitudes=amplitudes)
        check(res, k)
        assert np.mean(res.count == min(k, 3)) >= 0.98
        if amplitudes == "physical":
            assert np.all(res.phase[np.isfinite(res.phase)] == 0.0)


@pytest.mark.parametrize("amplitudes", ["complex", "physical"])
def test_harmonic_atoms_masked_complex64_and_pll_frequencies(amplitudes: str) -> None:
    """Per-pixel masks (the explicit columns' weighted sums), complex64 input,
    and read-back frequencies with paths at both ends of the range (the alias
    check of the refinement)."""
    rng = np.random.default_rng(50)
    z = ghosts([0.30, 3.68, 8.07], [1.0, 0.7, 0.5], 100, rng, band_hz=60e6)
    mask = rng.random(z.shape) < 0.2
    model = {"harmonics": TRIANGLE, "amplitudes": amplitudes}
    for k in (3, 8):
        check(decompose(z, F, k, noise_sigma=0.1, mask=mask, **model), k)
        check(decompose(z.astype(np.complex64), F, k, noise_sigma=0.1, **model), k)
    pll = F * (1.0 + 6e-5 * np.sin(np.arange(F.size)))
    w = 4.0 * np.pi * pll / SPEED_OF_LIGHT_M_S
    edge = np.exp(1j * 0.01 * w) + 0.5 * np.exp(1j * (RANGE_M - 0.05) * w)
    z = edge[None, :] + noise((20, F.size), rng, 0.01)
    for k in (1, 2, 5):
        res = decompose(z, pll, k, noise_sigma=0.01, harmonics=TRIANGLE, amplitudes=amplitudes)
        check(res, k)


@pytest.mark.parametrize("case", ["near-duplicate paths", "paths at the range wrap", "pure noise"])
def test_adversarial_inputs_with_harmonics_and_physical(case: str) -> None:
    depths, amps, sigma = ADVERSARIAL[case]
    rng = np.random.default_rng(len(case) + 7)
    z = paths(depths, amps, 30) + noise((30, F.size), rng, sigma)
    z[:3] = 0.0
    for k in (1, 5, 8):
        for amplitudes in ("complex", "physical"):
            for s in (sigma, None):
                res = decompose(z, F, k, noise_sigma=s, harmonics=TRIANGLE, amplitudes=amplitudes)
                check(res, k)


ADVERSARIAL = {
    "near-duplicate paths": ([2.0, 2.0005, 2.01], [1.0, 1.0, -1.0], 0.1),
    "paths at the range wrap": ([0.0, RANGE_M - 1e-4, RANGE_M / 2], [1.0, 1.0, 0.5], 0.1),
    "80 dB dynamic range": ([1.0, 4.0, 9.0], [1.0, 1e-2, 1e-4], 1e-5),
    "huge amplitudes": ([2.0, 5.0], [1e150, 1e150], 1e149),
    "tiny amplitudes": ([2.0, 5.0], [1e-300, 1e-300], 1e-301),
    "pure noise": ([], [], 1.0),
}


@pytest.mark.parametrize("case", sorted(ADVERSARIAL))
def test_adversarial_inputs_up_to_eight_paths(case: str) -> None:
    depths, amps, sigma = ADVERSARIAL[case]
    rng = np.random.default_rng(len(case))
    z = paths(depths, amps, 40) + noise((40, F.size), rng, sigma)
    z[:3] = 0.0  # dark pixels
    for k in (1, 5, 8):
        for s in (sigma, None):
            check(decompose(z, F, k, noise_sigma=s), k)


def test_zero_and_masked_out_pixels() -> None:
    z = np.zeros((4, F.size), dtype=np.complex128)
    z[1] = np.exp(1j * W * 3.0)
    mask = np.zeros(z.shape, dtype=bool)
    mask[2, 2:] = True  # two samples left: too few, invalid
    for k in (1, 8):
        res = decompose(z, F, k, noise_sigma=0.0, mask=mask)
        check(res, k, std_positive=False)
        assert res.count[0] == 0 and res.invalid[2]


def test_inverse_diagonal_of_singular_matrices_is_finite() -> None:
    """Singular, zero and huge matrices: finite, non-negative, and exact on a
    well-conditioned one."""
    rng = np.random.default_rng(3)
    m = rng.standard_normal((8, 11, 5))
    good = np.einsum("ira,jra->ija", m, m)
    singular = np.ones((8, 8, 3)) * np.array([0.0, 1.0, 1e300])
    d = inverse_diagonal(np.concatenate([good, singular], axis=2))
    assert np.all(np.isfinite(d)) and np.all(d >= 0.0)
    ref = np.einsum("aii->ia", np.linalg.inv(np.moveaxis(good, 2, 0)))
    np.testing.assert_allclose(d[:, :5], ref, rtol=1e-10)


def test_held_solve_of_a_singular_system_is_finite() -> None:
    a = np.ones((8, 8, 2))
    a[:, :, 1] *= 1e-200
    x = solve_hermitian(a, np.full((8, 2), 1e200), limit=1e150)
    assert np.all(np.isfinite(x)) and np.all(np.abs(x) <= 1e150)


@settings(max_examples=25, deadline=None)
@given(
    k=st.integers(1, 8),
    n_paths=st.integers(0, 8),
    seed=st.integers(0, 2**32 - 1),
    log_sigma=st.floats(-4.0, 0.0),
    known=st.booleans(),
    harmonic=st.booleans(),
    atoms=st.sampled_from(["plain", "harmonics", "physical", "both"]),
)
def test_random_small_scenes_keep_every_promise(
    k: int, n_paths: int, seed: int, log_sigma: float, known: bool, harmonic: bool, atoms: str
) -> None:
    rng = np.random.default_rng(seed)
    depths = list(rng.uniform(0.0, 30.0, n_paths))
    amps = list(rng.uniform(0.05, 1.0, n_paths) * np.exp(2j * np.pi * rng.random(n_paths)))
    sigma = 10.0**log_sigma
    if harmonic:
        z = ghosts(depths, amps, 8, rng, sigma)
    else:
        z = paths(depths, amps, 8) + noise((8, F.size), rng, sigma)
    model = {
        "harmonics": TRIANGLE if atoms in ("harmonics", "both") else None,
        "amplitudes": "physical" if atoms in ("physical", "both") else "complex",
    }
    check(decompose(z, F, k, noise_sigma=sigma if known else None, **model), k)


@pytest.mark.parametrize("k", [1, 3, 8])
def test_noise_far_below_the_signal_is_estimated_not_rounded_away(k: int) -> None:
    """Noise 1e-9 of the signal: the residual ``||z||^2 - b^H a`` is all rounding
    there; the solver sums it directly, so the noise estimate and depth_std are
    the data's, not 0.  (With K > 1 some pixels take a spurious path at this
    SNR: the refinement's own steps work at the rounding of the energy.)"""
    rng = np.random.default_rng(k)
    z = paths([3.0], [1.0], 30) + noise((30, F.size), rng, 1e-9)
    res = decompose(z, F, k, noise_sigma=None)
    check(res, k)
    assert np.all(res.noise_sigma > 0.0)
    if k == 1:
        np.testing.assert_allclose(np.median(res.noise_sigma), 1e-9, rtol=0.2)


def test_gram_lookup_of_no_pixels_is_empty() -> None:
    """A stage at which every pixel stopped asks the Gram table about no pixel."""
    model = SweepModel(FrequencyGrid.from_frequencies(F))
    assert model.gram_pairs(np.zeros((3, 0))).shape == (3, 3, 0)


@pytest.mark.slow
@pytest.mark.parametrize("k", [2, 5, 8])
def test_omp_baseline_on_harmonic_ghosts(k: int) -> None:
    """``method="omp"`` with the noise unknown: a stage at which every pixel stops
    left a zero-pixel Gram lookup, which raised instead of returning nothing."""
    rng = np.random.default_rng(30 + k)
    z = ghosts([0.30, 3.68, 8.07], [1.0, 0.7, 0.5], 40, rng)
    for sigma in (0.1, None):
        check(decompose(z, F, k, method="omp", noise_sigma=sigma), k)
