"""Reaching a Dask cluster: an existing scheduler, or an embedded LocalCluster.

:func:`connect` gives a :class:`distributed.Client` and what to close after it,
either for a scheduler at an address (``tcp://HOST:8786``, which must answer
within a timeout, else :class:`SchedulerUnreachable` in one line) or for a
``LocalCluster`` of worker processes started on this machine, one thread each.
A worker process is watched by its nanny: one that dies (even by SIGKILL) is
replaced, and the scheduler gives its task to another worker, up to
``distributed.scheduler.allowed-failures`` times (3 by default).
"""

from __future__ import annotations

import contextlib
import logging
import os
from collections.abc import Iterator
from typing import Any

from mpitof.errors import DaemonError, SettingError

__all__ = ["SchedulerUnreachable", "connect", "default_workers"]

#: Environment of an embedded cluster's worker processes: BLAS and OpenMP at one
#: thread, so that each worker's solve is single-threaded (the solver also runs
#: one thread per task, see :func:`mpitof.cluster.batch.solve_task`).
WORKER_ENV = {
    "OMP_NUM_THREADS": "1",
    "OPENBLAS_NUM_THREADS": "1",
    "MKL_NUM_THREADS": "1",
}


class SchedulerUnreachable(DaemonError):
    """Raised when no Dask scheduler answers at the address within the timeout (exit 3)."""


def default_workers() -> int:
    """Worker processes of an embedded cluster by default: the cores this process may use."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not Linux
        return max(1, os.cpu_count() or 1)


def check_address(address: str) -> str:
    """The scheduler address, checked: ``tcp://HOST:PORT`` (or tls://, ucx://, inproc://).

    Raises
    ------
    SettingError
        If it is empty or has no port.
    """
    text = address.strip()
    if not text:
        raise SettingError("--scheduler is empty: give the scheduler's address, e.g. tcp://HOST:8786")
    if "://" not in text:
        text = "tcp://" + text
    scheme, _, rest = text.partition("://")
    if scheme not in ("tcp", "tls", "ucx", "inproc"):
        raise SettingError(
            f"--scheduler {address!r} is not a Dask scheduler address: use tcp://HOST:8786 (or tls://)"
        )
    if scheme in ("tcp", "tls") and not rest.rpartition(":")[2].isdigit():
        raise SettingError(f"--scheduler {address!r} has no port: use tcp://HOST:8786")
    return text


@contextlib.contextmanager
def connect(
    scheduler: str | None = None, *, workers: int | None = None, timeout_s: float = 10.0
) -> Iterator[tuple[Any, int]]:
    """A :class:`distributed.Client` and the number of workers it has, closed on exit.

    Parameters
    ----------
    scheduler : str, optional
        A running scheduler's address (``tcp://HOST:8786``).  None starts a
        ``LocalCluster`` of ``workers`` worker processes on this machine, each with
        one thread, watched by a nanny, without a dashboard, and without the
        ``MALLOC_TRIM_THRESHOLD_`` Dask sets by default
        (:data:`mpitof.cluster.split.WORKER_CONFIG`).
    workers : int, optional
        Worker processes of the embedded cluster (default: :func:`default_workers`).
        Ignored with ``scheduler``.
    timeout_s : float
        How long to wait for the scheduler to answer.

    Raises
    ------
    ConfigError
        If Dask distributed is not installed (:func:`mpitof.cluster.require_distributed`).
    SettingError
        If ``workers`` is below 1 or ``scheduler`` is not an address.
    SchedulerUnreachable
        If the scheduler did not answer within ``timeout_s``, or had no worker
        within it.
    """
    from mpitof.cluster import require_distributed

    distributed = require_distributed()
    if scheduler is not None:
        address = check_address(scheduler)
        try:
            client = distributed.Client(address, timeout=f"{float(timeout_s)}s", set_as_default=False)
        except (OSError, TimeoutError) as exc:
            raise SchedulerUnreachable(
                f"no Dask scheduler answers at {address} within {timeout_s:g} s: start one (dask scheduler) "
                "or check the address and port (--connect-timeout to wait longer)"
            ) from exc
        try:
            try:
                client.wait_for_workers(1, timeout=float(timeout_s))
            except (OSError, TimeoutError):
                raise SchedulerUnreachable(
                    f"the Dask scheduler at {address} has no workers after {timeout_s:g} s: start some "
                    f"(dask worker {address}) or wait longer (--connect-timeout)"
                ) from None
            info = client.scheduler_info()
            yield client, len(info.get("workers", {}))
        finally:
            client.close()
        return
    n = default_workers() if workers is None else int(workers)
    if n < 1:
        raise SettingError(f"--workers must be at least 1, got {n}")
    import dask

    from mpitof.cluster.split import WORKER_CONFIG

    with dask.config.set(WORKER_CONFIG):  # no MALLOC_TRIM_THRESHOLD_: it made the solver 4x slower
        cluster = distributed.LocalCluster(
            n_workers=n,
            threads_per_worker=1,
            processes=True,
            dashboard_address=None,
            silence_logs=logging.ERROR,
            env=dict(WORKER_ENV),
        )
    try:
        client = distributed.Client(cluster, set_as_default=False)
        try:
            yield client, n
        finally:
            client.close()
    finally:
        cluster.close()
