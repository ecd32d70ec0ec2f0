"""The solver hand-off's cluster: decompositions sent to a Dask scheduler.

With ``[solver] scheduler`` set, :class:`~mpitof.daemon.solving.SolveHandoff` uses
a :class:`ClusterWorker` instead of the local
:class:`~mpitof.daemon.worker.SolverWorker` process: each completed sweep's
decomposition is submitted to the cluster as
:func:`mpitof.cluster.task.solve_one` (the files must be on a file system the
cluster's workers share, at the same path), so the capture machine only captures.

It answers like the local worker (the same reply dict), so the run's solve state,
summary lines, counters, metrics and journal are recorded the same way.  It never
waits and retries: a scheduler that does not answer within
``[solver] scheduler_timeout_s``, or a connection lost while the cluster works on
a file, fails that sweep's decomposition with one line saying so; the next sweep
tries the scheduler again, and captures go on.  A failed file stays complete, and
``mpitof solve`` decomposes it later.  The daemon's stop is checked every tenth of
a second while it connects or waits, so a SIGTERM still stops it promptly.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from typing import Any

from mpitof.daemon.worker import WorkerInterrupted

#: Seconds between two looks at the stop event and the task while one waits.
_POLL_S = 0.1

#: Seconds the client gets to close its connection at shutdown.
_CLOSE_TIMEOUT_S = 2.0


#: Loggers Dask gives plain-text handlers of their own when it is imported.
_DASK_LOGGERS = ("distributed", "distributed.client", "bokeh", "tornado", "tornado.application")


def prepare() -> None:
    """Import Dask distributed at daemon start, its log records as the daemon's JSON lines.

    Raises
    ------
    MissingExtra
        Dask distributed is not installed (one line: how to install it; the CLI exits 7).
    """
    from mpitof.extras import MissingExtra

    try:
        import distributed  # noqa: F401
    except ImportError:
        missing = MissingExtra("[solver] scheduler", "distributed", "cluster")
        missing.requirement = f"needs distributed for [solver] scheduler, {missing.requirement.partition(', ')[2]}"
        raise missing from None
    for name in _DASK_LOGGERS:  # the root logger's handler writes JSON (mpitof.daemon.logs)
        logger = logging.getLogger(name)
        logger.handlers[:] = []
        logger.propagate = True
        logger.setLevel(logging.WARNING)


class ClusterWorker:
    """Decompositions on a Dask cluster, one at a time, with :class:`SolverWorker`'s interface.

    Parameters
    ----------
    address : str
        The scheduler: ``tcp://HOST:PORT`` or ``tls://HOST:PORT``.
    timeout_s : float
        Seconds the scheduler gets to answer a connection.

    Not thread-safe: one thread (the daemon's solver thread) uses it.
    """

    def __init__(self, address: str, *, timeout_s: float = 10.0):
        self.address = address
        self.timeout_s = float(timeout_s)
        self._client: Any = None

    @property
    def pid(self) -> None:
        """No local worker process: the cluster's workers decompose."""
        return None

    def start(self) -> None:
        """Nothing to start: the client connects when the first sweep is handed over."""

    def solve(
        self, job: dict[str, Any], stop: threading.Event, on_sent: Callable[[], None] | None = None
    ) -> dict[str, Any]:
        """Decompose one file on the cluster and return a reply like :meth:`SolverWorker.solve`'s.

        Parameters
        ----------
        job : dict
            ``path``, ``max_components``, ``method``, ``noise_sigma``, ``calibration``,
            ``harmonics``, ``amplitudes``.
        stop : threading.Event
            When set, the task is cancelled and :class:`WorkerInterrupted` raised.
        on_sent : callable, optional
            Called once the task is submitted.

        Returns
        -------
        dict
            ``ok``; with ``summary`` and ``solve_time_s``, or ``error`` (one line);
            ``wall_time_s``; and ``worker`` (``host:pid`` of the process that ran it)
            and ``scheduler``.
        """
        from mpitof.cluster.task import SolveParams, solve_one

        start = time.perf_counter()
        client = self._connect(stop)
        if isinstance(client, str):
            return {"ok": False, "error": client, "wall_time_s": time.perf_counter() - start,
                    "scheduler": self.address}
        params = SolveParams(
            max_components=int(job["max_components"]),
            method=str(job["method"]),
            noise_sigma=job.get("noise_sigma"),
            calibration=job.get("calibration"),
            harmonics=str(job.get("harmonics", "auto")),
            amplitudes=str(job.get("amplitudes", "auto")),
        )
        try:
            future = client.submit(solve_one, str(job["path"]), params, force=False, pure=False)
        except Exception as exc:  # noqa: BLE001 - a closed client or lost scheduler fails this sweep
            self._drop()
            return {"ok": False, "error": f"the cluster at {self.address} refused the task: {_one_line(exc)}",
                    "wall_time_s": time.perf_counter() - start, "scheduler": self.address}
        if on_sent is not None:
            on_sent()
        while not future.done():
            if stop.is_set():
                future.cancel()
                raise WorkerInterrupted(job["path"])
            time.sleep(_POLL_S)
        wall = time.perf_counter() - start
        reply: dict[str, Any] = {"wall_time_s": wall, "scheduler": self.address}
        if future.status == "cancelled":
            self._drop()
            return {**reply, "ok": False,
                    "error": f"the connection to the cluster at {self.address} was lost while it decomposed the file"}
        try:
            result = future.result(timeout=self.timeout_s)
        except Exception as exc:  # noqa: BLE001 - a task that raised (a worker bug or lost worker) fails this sweep
            return {**reply, "ok": False, "error": f"the cluster at {self.address} failed the task: {_one_line(exc)}"}
        reply["worker"] = f"{result.host}:{result.pid}"
        if result.status == "failed":
            return {**reply, "ok": False, "error": result.reason}
        summary = list(result.summary) or [f"decomposition: {result.reason}"]
        return {**reply, "ok": True, "summary": summary, "solve_time_s": result.solve_time_s}

    def stop(self) -> None:
        """Close the connection to the scheduler (the cluster keeps running).  Idempotent."""
        self._drop()

    # ------------------------------------------------------------------ connection

    def _connect(self, stop: threading.Event) -> Any:
        """The client, connected now if it is not; or a one-line reason why it cannot be.

        The connection is made in a helper thread so that the daemon's stop is seen
        while the scheduler is being waited for.
        """
        client = self._client
        if client is not None and client.status == "running":
            return client
        self._drop()
        try:
            import distributed
        except ImportError:
            return ("decomposing on a cluster needs Dask distributed, which is not installed: "
                    "pip install 'mpitof[cluster]'")
        box: dict[str, Any] = {}

        def connect() -> None:
            try:
                box["client"] = distributed.Client(  # type: ignore[no-untyped-call, unused-ignore]
                    self.address, timeout=self.timeout_s, set_as_default=False, name="mpitof-daemon"
                )
            except BaseException as exc:  # noqa: BLE001 - reported as the sweep's reason
                box["error"] = exc

        thread = threading.Thread(target=connect, name="mpitof-cluster-connect", daemon=True)
        thread.start()
        while thread.is_alive():
            if stop.is_set():
                raise WorkerInterrupted(self.address)
            thread.join(_POLL_S)
        if "client" not in box:
            return (
                f"the cluster's scheduler at {self.address} did not answer within {self.timeout_s:g} s "
                f"({_one_line(box.get('error'))}): start it, or fix [solver] scheduler"
            )
        self._client = box["client"]
        return self._client

    def _drop(self) -> None:
        client, self._client = self._client, None
        if client is None:
            return
        try:
            client.close(timeout=_CLOSE_TIMEOUT_S)
        except Exception:  # noqa: BLE001 - the scheduler may be gone already
            pass


def _one_line(exc: BaseException | None) -> str:
    if exc is None:
        return "no reason given"
    text = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {text[0]}" if text else type(exc).__name__
