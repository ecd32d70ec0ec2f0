"""How many threads the solver uses: its own workers, and the BLAS threads under them.

:func:`~mpitof.solver.decompose` runs chunks of pixels on a pool of ``workers``
threads, and every chunk calls BLAS (the matrix products of
:mod:`mpitof.solver.model`).  OpenBLAS runs each call on one thread per core, so
two workers on two cores kept four threads busy: a frame took 2-3x the time and
2.5x the CPU of one BLAS thread per worker on a loaded two-core machine
(``python benchmarks/solver.py --blas``).  While
the workers run, :func:`blas_cap` limits BLAS with ``threadpoolctl``:

* ``blas_threads=None`` (the default): one BLAS thread per worker, so
  workers x BLAS threads <= cores.  This holds for a single worker too: the
  products are small (tens of rows), a multi-threaded BLAS only adds its
  hand-offs, and one BLAS thread measured faster (``benchmarks/solver.py``);
* ``blas_threads=n``: n BLAS threads while the solve runs (the CPU count gives
  the library's own setting back).

The limit is process-wide (OpenBLAS has one thread count, not one per thread), so
it is applied once around the whole parallel section, never inside a worker, to
the BLAS libraries loaded at the first solve (numpy's and scipy's).
Solves that overlap in several threads of one process share the cap of the first
one, and the library's own setting comes back when the last one ends.  Other
threads of the process that call BLAS meanwhile run under the cap too.

The OpenBLAS of the numpy and scipy wheels (0.3.30, 0.3.31) follows one more
rule, found by experiment: once the process's main thread has set the thread
count, a count set from any other thread is ignored.  A solve called from the
main thread (the command line, a script, the daemon's solver process) is capped;
so is one from another thread of a process whose main thread never set a count;
a solve from another thread after the main thread set one runs under that count.
"""

from __future__ import annotations

import contextlib
import os
import threading
from collections.abc import Iterator
from typing import Any

from threadpoolctl import ThreadpoolController

from mpitof.solver.checks import check_int

#: Most workers (and most BLAS threads) a solve accepts.
MAX_THREADS = 1024
#: Default worker count: the CPU count, at most this.
DEFAULT_MAX_WORKERS = 2
#: Default BLAS threads under each worker (also under a single worker).
DEFAULT_BLAS_THREADS = 1


def worker_count(workers: int | None) -> int:
    """The solver's worker threads: ``workers``, checked, or the default.

    Raises
    ------
    SolverError
        If ``workers`` is not an integer in [1, 1024].
    """
    if workers is None:
        return min(os.cpu_count() or 1, DEFAULT_MAX_WORKERS)
    return check_int("workers", workers, 1, MAX_THREADS)


def blas_thread_count(blas_threads: int | None) -> int:
    """BLAS threads while the solver's workers run: ``blas_threads``, checked, or 1.

    Raises
    ------
    SolverError
        If ``blas_threads`` is not None or an integer in [1, 1024].
    """
    if blas_threads is None:
        return DEFAULT_BLAS_THREADS
    return check_int("blas_threads", blas_threads, 1, MAX_THREADS)


class _BlasCap:
    """The process-wide BLAS limit, held while at least one solve runs."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._holders = 0
        # Finding the loaded libraries costs about a millisecond: done once, at
        # the first solve (numpy's and scipy's BLAS are loaded by then).
        self._controller: ThreadpoolController | None = None
        self._limiter: Any = None  # threadpoolctl's limiter object (the package is untyped)

    @contextlib.contextmanager
    def hold(self, threads: int) -> Iterator[None]:
        with self._lock:
            if self._holders == 0:
                if self._controller is None:
                    self._controller = ThreadpoolController()
                self._limiter = self._controller.limit(limits=threads, user_api="blas")
            self._holders += 1
        try:
            yield
        finally:
            with self._lock:
                self._holders -= 1
                if self._holders == 0 and self._limiter is not None:
                    self._limiter.restore_original_limits()
                    self._limiter = None


_CAP = _BlasCap()


@contextlib.contextmanager
def blas_cap(threads: int) -> Iterator[None]:
    """Limit every loaded BLAS library to ``threads`` threads inside the block.

    Parameters
    ----------
    threads : int
        From :func:`blas_thread_count`.
    """
    with _CAP.hold(threads):
        yield
