"""Experiment design: the information each frequency adds, and the greedy choice of frequencies."""

from __future__ import annotations

import numpy as np
import pytest

from mpitof.constants import BASE_FREQUENCY_HZ
from mpitof.errors import SolverError
from mpitof.solver.crb import crb_depth_std, fisher_information
from mpitof.solver.design import (
    depth_std_from_information,
    design_depth_std,
    frequency_information,
    greedy_design,
)
from mpitof.solver.harmonics import Harmonics

N = np.arange(1, 78)
HZ = N * BASE_FREQUENCY_HZ


def close(actual, desired, rtol=1e-10):
    """Equal to rounding: relative to the largest entry (cross terms near zero are rounding)."""
    desired = np.asarray(desired)
    np.testing.assert_allclose(actual, desired, rtol=rtol, atol=rtol * float(np.abs(desired).max()))


def test_summed_information_of_a_set_gives_its_crb():
    depth = np.array([[0.3, 4.1], [1.0, 8.0]])
    amp = np.array([[1.0 + 0.5j, 0.4 - 0.2j], [0.8, 0.3j]])
    info = frequency_information(HZ, depth, amp, 0.1)
    assert info.shape == (2, 77, 6, 6)
    chosen = np.array([0, 2, 6, 14, 30, 53, 76, 70, 71])
    std = depth_std_from_information(info[:, chosen].sum(axis=1), np.ones((2, 2), bool))
    np.testing.assert_allclose(std, crb_depth_std(HZ[chosen], depth, amp, 0.1), rtol=1e-7)
    close(info.sum(axis=1), fisher_information(HZ, depth, amp, 0.1))


def test_one_path_with_known_phase_has_the_bound_one_over_the_root_of_its_summed_information():
    depth, amp = np.array([2.0]), np.array([0.7])
    info = frequency_information(HZ, depth, amp, 0.05, amplitudes="physical")  # (77, 2, 2)
    chosen = [76, 75, 40, 3]
    depth_info = info[chosen, 0, 0].sum()
    expected = 1.0 / np.sqrt(depth_info)
    np.testing.assert_allclose(crb_depth_std(HZ[chosen], depth, amp, 0.05, amplitudes="physical"), [expected],
                               rtol=1e-9)
    np.testing.assert_allclose(info[:, 0, 1], 0.0, atol=1e-9 * info[:, 0, 0].max())  # depth and a decouple


def test_a_response_scales_each_term_by_its_squared_magnitude():
    depth, amp = np.array([[1.5]]), np.array([[1.0]])
    h = (1.0 - N / 200.0) * np.exp(0.3j * N)
    plain = frequency_information(HZ, depth, amp, 0.1)
    weighted = frequency_information(HZ, depth, amp, 0.1, response=h)
    close(weighted, plain * (np.abs(h) ** 2)[None, :, None, None])
    close(weighted.sum(axis=1), fisher_information(HZ, depth, amp, 0.1, weights=np.abs(h) ** 2))
    with pytest.raises(SolverError, match="one value per frequency"):
        frequency_information(HZ, depth, amp, 0.1, response=h[:5])
    with pytest.raises(SolverError, match="weights"):
        fisher_information(HZ, depth, amp, 0.1, weights=-np.ones(77))


def test_harmonic_terms_add_up_to_the_harmonic_information():
    orders = np.array([-3, 5])
    coef = np.stack([0.11 * np.exp(-N / 60.0), 0.04 * np.exp(-N / 40.0)], axis=1) * np.exp(0.2j * N)[:, None]
    harm = Harmonics(orders, coef)
    depth, amp = np.array([[0.5, 3.0]]), np.array([[1.0, 0.5]])
    info = frequency_information(HZ, depth, amp, 0.1, harmonics=harm, amplitudes="physical")
    full = fisher_information(HZ, depth, amp, 0.1, harmonics=harm, amplitudes="physical")
    close(info.sum(axis=1), full)
    with pytest.raises(SolverError, match="one row per frequency"):
        frequency_information(HZ[:10], depth, amp, 0.1, harmonics=harm)


def test_the_greedy_design_picks_the_highest_frequencies_for_one_path_of_known_phase():
    depth = np.array([[2.0], [5.5], [0.8]])
    amp = np.array([[1.0], [0.5], [0.8]])
    info = frequency_information(HZ, depth, amp, 0.1, amplitudes="physical")
    base = info[:, [0, 2, 6]].sum(axis=1)  # n = 1, 3, 7 captured
    left = [i for i in range(77) if i not in (0, 2, 6)]
    chosen, std = greedy_design(info[:, left], base, np.ones((3, 1), bool), 1e-6, max_size=4)
    assert sorted(N[left][chosen].tolist()) == [74, 75, 76, 77]
    expected = depth_std_from_information(base + info[:, [left[c] for c in chosen]].sum(axis=1), np.ones((3, 1), bool))
    np.testing.assert_allclose(std, expected)


def test_the_greedy_design_stops_once_the_target_is_predicted_met():
    depth, amp = np.array([[2.0]]), np.array([[1.0]])
    info = frequency_information(HZ, depth, amp, 0.1, amplitudes="physical")
    base = info[:, :8].sum(axis=1)
    have = np.ones((1, 1), bool)
    now = depth_std_from_information(base, have)[0, 0]
    chosen, _ = greedy_design(info[:, 8:], base, have, 2 * now, max_size=10)
    assert len(chosen) == 1  # already met: the least it may add, the most informative
    assert N[8:][chosen[0]] == 77
    chosen, std = greedy_design(info[:, 8:], base, have, now / 3, max_size=30)
    assert std[0, 0] <= now / 3 and len(chosen) < 30
    with pytest.raises(SolverError, match="target"):
        greedy_design(info[:, 8:], base, have, 0.0, max_size=3)


def test_absent_paths_and_singular_information():
    std = design_depth_std(HZ, np.array([[1.0, np.nan]]), np.array([[0.5, np.nan]]), 0.1)
    np.testing.assert_allclose(std[:, :1], crb_depth_std(HZ, np.array([[1.0]]), np.array([[0.5]]), 0.1))
    assert np.isinf(std[0, 1])
    # Two paths, one frequency: too few for them; zero information: nothing known.
    one = frequency_information(HZ[:1], np.array([1.0, 3.0]), np.array([1.0, 1.0]), 0.1)[0]
    assert np.all(np.isinf(depth_std_from_information(one, np.array([True, True]))))
    assert np.all(np.isinf(depth_std_from_information(np.zeros((3, 3)), np.array([True]))))
    with pytest.raises(SolverError, match="multiple of K"):
        depth_std_from_information(np.zeros((5, 5)), np.array([True, True]))
