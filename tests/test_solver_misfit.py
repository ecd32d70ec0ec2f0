"""The misfit flag: pixels that no model of up to K paths fits within the noise
(continuous multi-path, motion, an uncalibrated board), and what they still report."""

from __future__ import annotations

import math

import numpy as np
import pytest
from test_solver_harmonics import board_harmonics, square_sensor

from mpitof.constants import BASE_FREQUENCY_HZ
from mpitof.emulator.response import SystemResponse
from mpitof.emulator.scene import Scene
from mpitof.emulator.sensor import SensorModel
from mpitof.solver import decompose, phasors

T_US = 47_000.0
F77 = np.arange(1, 78) * BASE_FREQUENCY_HZ
#: Board time per frame of the sweep (a little more than the exposure).
FRAME_S = 0.05


def sweep(sensor: SensorModel, frame_s: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    raw = np.stack(
        [sensor.render(f, T_US, frequency_index=i, time_s=i * frame_s) for i, f in enumerate(F77)]
    )
    return phasors(raw), math.sqrt(2.0) * sensor.noise_sigma(F77[0], T_US)


def ideal(scene: str, overrides: dict[str, str] | None = None) -> SensorModel:
    return SensorModel(Scene.load(scene, overrides), seed=1, response=SystemResponse.none())


@pytest.mark.parametrize("known", [True, False], ids=["sigma", "white"])
def test_flat_wall_is_not_flagged(known: bool) -> None:
    z, sigma = sweep(ideal("flat", {"width": "40", "height": "30"}))
    for k in (1, 3):
        res = decompose(z, F77, k, noise_sigma=sigma if known else None)
        assert np.mean(res.misfit) <= 0.01


@pytest.mark.parametrize("known", [True, False], ids=["sigma", "white"])
def test_uncalibrated_square_board_is_flagged(known: bool) -> None:
    """Without its harmonics the square board's wall does not fit 3 paths; with
    them it fits one."""
    z, sigma = sweep(square_sensor("flat", {"distance_m": "2", "width": "40", "height": "30"}))
    s = sigma if known else None
    assert np.mean(decompose(z, F77, 3, noise_sigma=s).misfit) >= 0.99
    fitted = decompose(z, F77, 3, noise_sigma=s, harmonics=board_harmonics(F77))
    assert np.mean(fitted.misfit) <= 0.01


def test_corner_is_flagged_and_reports_its_direct_return() -> None:
    """A concave corner's interreflections are a continuous spread behind each
    direct return: one path does not fit it, and the nearest reported path
    (component 0) is still the direct return, biased a few cm by the spread."""
    sensor = ideal("corner")
    z, sigma = sweep(sensor)
    res = decompose(z, F77, 1, noise_sigma=sigma)
    assert np.mean(res.misfit) >= 0.95
    depth, _ = sensor.true_components()
    direct = np.nanmin(depth, axis=-1)
    flagged = res.misfit & (res.count >= 1)
    assert np.mean(flagged) >= 0.95
    assert np.mean(np.abs(res.depth[flagged, 0] - direct[flagged]) < 0.1) >= 0.99
    # With more paths the first one stays the nearest.
    res3 = decompose(z, F77, 3, noise_sigma=sigma)
    d = res3.depth
    assert np.all((d[..., 0] <= np.nanmin(d, axis=-1)) | (res3.count == 0))


@pytest.mark.slow
def test_moving_board_is_flagged_and_the_still_wall_is_not() -> None:
    """The right half's board walks away at 0.25 m/s during the sweep (about
    1 m); the left half sees a still wall at 5 m."""
    z, sigma = sweep(ideal("moving"), FRAME_S)
    travel = 0.25 * FRAME_S * (F77.size - 1)
    for k in (1, 3):
        res = decompose(z, F77, k, noise_sigma=sigma)
        half = res.count.shape[1] // 2
        assert np.mean(res.misfit[:, half:]) >= 0.95
        assert np.mean(res.misfit[:, :half]) <= 0.01
        assert np.mean(np.abs(res.depth[:, :half, 0] - 5.0) < 0.01) >= 0.99
        # The strongest path is on the board, between its depth at the start
        # and an extrapolation past its end (the phase ramp of the motion
        # makes the sweep look farther than its middle).  With K > 1 the
        # misfit draws spurious paths, also in front of the board: component 0
        # is the nearest reported path, not necessarily the board.
        d, a = res.depth[:, half:], res.amplitude[:, half:]
        strongest = np.take_along_axis(d, np.nanargmax(a, axis=-1)[..., None], -1)[..., 0]
        assert np.mean((strongest > 1.9) & (strongest < 2.0 + 2 * travel)) >= 0.99
        assert np.all((d[..., 0] <= np.nanmin(d, axis=-1)))


def test_omp_flags_with_a_known_noise_level() -> None:
    z, sigma = sweep(ideal("moving"), FRAME_S)
    z, sigma = z[:4, 150:], sigma[:4, 150:]
    res = decompose(z, F77, 2, noise_sigma=sigma, method="omp", omp_columns=8192)
    assert np.all(res.misfit)
    assert not decompose(z, F77, 2, method="omp", omp_columns=8192).misfit.any()


def test_dark_and_invalid_pixels_are_not_flagged() -> None:
    z = np.zeros((3, F77.size), dtype=np.complex128)
    z[1, 5] = np.nan
    res = decompose(z, F77, 2, noise_sigma=0.1)
    assert not res.misfit.any()
    assert res.invalid[1]
