"""The BLAS cap around the solver's workers (:mod:`mpitof.solver.threads`).

Checked on the real BLAS libraries numpy and scipy load, through threadpoolctl's
own report: the cap holds while a solve runs, the library's setting comes back
after it, overlapping holders share one cap, and the answer agrees to rounding
whatever the number of BLAS threads.
"""

from __future__ import annotations

import contextlib
import threading

import numpy as np
import pytest
import threadpoolctl
from test_solver_synthetic import pll_frequencies, random_paths, synth

from mpitof.errors import SolverError
from mpitof.solver import decompose
from mpitof.solver.threads import blas_cap, blas_thread_count

FREQ = pll_frequencies()
SIGMA = 1.0


def blas_threads_now() -> set[int]:
    """Thread counts threadpoolctl reports for the loaded BLAS libraries."""
    return {lib["num_threads"] for lib in threadpoolctl.threadpool_info() if lib["user_api"] == "blas"}


@pytest.fixture
def two_blas_threads():
    """Run the test with every BLAS library at two threads (the setting to restore)."""
    with threadpoolctl.threadpool_limits(limits=2, user_api="blas"):
        if blas_threads_now() != {2}:
            pytest.skip(f"the BLAS libraries cannot run two threads here: {blas_threads_now()}")
        yield


@pytest.fixture(scope="module")
def frame() -> np.ndarray:
    rng = np.random.default_rng(3)
    depth, amp = random_paths(rng, 3000, 3)
    return synth(FREQ, depth, amp, SIGMA, rng).reshape(30, 100, -1)


def test_the_blas_libraries_are_seen():
    assert blas_threads_now(), "threadpoolctl finds no BLAS library under numpy"


def test_the_cap_holds_inside_and_the_setting_comes_back(two_blas_threads):
    with blas_cap(1):
        assert blas_threads_now() == {1}
    assert blas_threads_now() == {2}


def test_overlapping_holders_share_the_cap_until_the_last_leaves(two_blas_threads):
    first, second = contextlib.ExitStack(), contextlib.ExitStack()
    first.enter_context(blas_cap(1))
    second.enter_context(blas_cap(1))
    first.close()
    assert blas_threads_now() == {1}
    second.close()
    assert blas_threads_now() == {2}


def test_the_cap_is_released_when_the_block_raises(two_blas_threads):
    with pytest.raises(RuntimeError), blas_cap(1):
        raise RuntimeError("boom")
    assert blas_threads_now() == {2}


@pytest.mark.parametrize("workers", [1, 2])
def test_decompose_caps_blas_while_its_workers_run(two_blas_threads, frame, workers):
    # The solve runs in this (the main) thread, as from the command line; a
    # watcher reads threadpoolctl's report meanwhile.
    seen: set[int] = set()
    for _ in range(20):  # until a report lands inside a solve (almost always the first)
        stop = threading.Event()

        def watch(stop: threading.Event = stop) -> None:
            while not stop.is_set():
                seen.update(blas_threads_now())

        watcher = threading.Thread(target=watch)
        watcher.start()
        try:
            decompose(frame, FREQ, 3, workers=workers)
        finally:
            stop.set()
            watcher.join()
        if 1 in seen:
            break
    assert 1 in seen
    assert blas_threads_now() == {2}


def test_an_explicit_count_is_applied(two_blas_threads):
    z = np.zeros((1, FREQ.size), dtype=np.complex128)
    decompose(z, FREQ, 3, blas_threads=2)
    assert blas_threads_now() == {2}
    assert blas_thread_count(None) == 1
    assert blas_thread_count(3) == 3


@pytest.mark.parametrize("workers", [1, 2])
def test_the_answer_does_not_depend_on_the_blas_threads(two_blas_threads, frame, workers):
    capped = decompose(frame, FREQ, 3, noise_sigma=SIGMA, workers=workers)
    free = decompose(frame, FREQ, 3, noise_sigma=SIGMA, workers=workers, blas_threads=2)
    # Counts and flags are the same; numbers agree to rounding (OpenBLAS may sum a
    # product in another order with another thread count; on this frame they
    # come out bit-identical).
    for name in ("count", "merged", "unresolved", "invalid", "converged"):
        np.testing.assert_array_equal(getattr(capped, name), getattr(free, name), err_msg=name)
    for name in ("depth", "amplitude", "phase", "depth_std", "residual", "noise_sigma"):
        np.testing.assert_allclose(getattr(capped, name), getattr(free, name), rtol=1e-9, atol=1e-15,
                                   err_msg=name)
    # The same BLAS setting gives the same bits, run after run.
    again = decompose(frame, FREQ, 3, noise_sigma=SIGMA, workers=workers)
    for name in ("depth", "amplitude", "depth_std", "residual"):
        np.testing.assert_array_equal(getattr(capped, name), getattr(again, name), err_msg=name)


@pytest.mark.parametrize("bad", [0, -1, 1025, 1.5, True, "2", np.float64(2.0)])
def test_a_bad_blas_thread_count_is_refused(bad):
    z = np.zeros((1, FREQ.size), dtype=np.complex128)
    with pytest.raises(SolverError, match="blas_threads"):
        decompose(z, FREQ, 3, blas_threads=bad)
