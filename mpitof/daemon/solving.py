"""The solver hand-off: completed sweep files waiting to be decomposed, the solver
thread that sends each one to the :class:`~mpitof.daemon.worker.SolverWorker`
process, and the recording of each result (the run's ``solve``, the counters, the
solve-time histogram, the journal).

The capture thread never waits for the solver: :meth:`SolveHandoff.hand_off`
queues a file and returns, so a sweep is decomposed while the next one is
captured.  A failed decomposition fails only that sweep's ``solve``.  The backlog
and the run being solved are guarded by the service's lock (every method takes
it; it is re-entrant); the worker is called without it.
"""

from __future__ import annotations

import collections
import threading
from collections.abc import Callable, Iterable
from functools import partial
from pathlib import Path
from typing import Any

from mpitof.config import SolverConfig
from mpitof.daemon import cluster_worker, metrics
from mpitof.daemon.cluster_worker import ClusterWorker
from mpitof.daemon.jobs import Job, Run
from mpitof.daemon.logs import log_event
from mpitof.daemon.models import SolverStatus
from mpitof.daemon.worker import SolverWorker, WorkerInterrupted

#: Seconds the solver thread waits at most before it looks at the backlog again.
IDLE_WAIT_S = 0.5


class SolveHandoff:
    """The queue of files to decompose and the thread that works it off.

    Parameters
    ----------
    lock : threading.RLock
        The service's lock; :attr:`wake` is a condition on it.
    solver : SolverConfig
        ``noise_sigma`` and ``calibration`` for every decomposition; with ``scheduler``,
        the Dask cluster that decomposes instead of the local worker process.
    journal_job : callable
        Queues a job's record for the journal (``JobQueue.journal_job``).
    counters : metrics.Counters
        Counts decompositions by result and their wall time.
    stopping : threading.Event
        The daemon's stop: it interrupts the decomposition in the worker.
    """

    def __init__(
        self,
        lock: threading.RLock,
        *,
        solver: SolverConfig,
        journal_job: Callable[[Job], int],
        counters: metrics.Counters,
        stopping: threading.Event,
    ):
        self._lock = lock
        self.wake = threading.Condition(lock)
        """Notified when a file is handed over (or the daemon stops)."""
        self._solver = solver
        self._journal_job = journal_job
        self.counters = counters
        self._stopping = stopping
        self._backlog: collections.deque[tuple[Job, Run]] = collections.deque()
        self._solving: Run | None = None
        self.events: Any = None
        """The :class:`~mpitof.daemon.events.EventHub` told of each decomposition (set by the service)."""
        self.worker: SolverWorker | ClusterWorker
        if solver.scheduler is not None and solver.enabled:
            cluster_worker.prepare()
            self.worker = ClusterWorker(solver.scheduler, timeout_s=solver.scheduler_timeout_s)
        else:
            self.worker = SolverWorker()

    # ------------------------------------------------------------------ handing over

    def hand_off(self, job: Job, run: Run) -> None:
        """Queue the completed file of ``run`` (its solve ``pending``) for decomposition."""
        with self._lock:
            self._backlog.append((job, run))
            self.wake.notify_all()

    def restore(self, solves: Iterable[tuple[Job, Run]]) -> None:
        """Queue the files recovery found still to decompose (their state is ``pending``)."""
        with self._lock:
            self._backlog.extend(solves)

    def backlog(self) -> int:
        """Files waiting or being decomposed."""
        with self._lock:
            return len(self._backlog) + (1 if self._solving is not None else 0)

    def status(self) -> SolverStatus:
        """The solver's part of the daemon status."""
        with self._lock:
            return SolverStatus(
                worker_pid=self.worker.pid,
                backlog=self.backlog(),
                running=str(self._solving.path) if self._solving is not None else None,
                done=self.counters.solves.get("done", 0),
                failed=self.counters.solves.get("failed", 0),
                seconds_total=round(self.counters.solve_seconds_sum, 6),
            )

    # ------------------------------------------------------------------ the solver thread

    def main(self) -> None:
        """The solver thread: decompose files until the daemon stops."""
        try:
            self.worker.start()
            while True:
                with self._lock:
                    while not self._backlog and not self._stopping.is_set():
                        self.wake.wait(IDLE_WAIT_S)
                    if self._stopping.is_set():
                        break
                    job, run = self._backlog.popleft()
                    run.solve.state = "running"
                    self._journal_job(job)
                request = {
                    "path": str(run.path),
                    "max_components": job.plan.max_components,
                    "method": job.plan.method,
                    "noise_sigma": self._solver.noise_sigma,
                    "calibration": (
                        str(Path(self._solver.calibration).expanduser().resolve()) if self._solver.calibration else None
                    ),
                    "harmonics": self._solver.harmonics,
                    "amplitudes": self._solver.amplitudes,
                }
                where: dict[str, Any] = {}
                if isinstance(self.worker, ClusterWorker):
                    where["scheduler"] = self._solver.scheduler
                log_event("solve_started", job=job.id, run=run.number, path=str(run.path), **where)
                try:
                    reply = self.worker.solve(request, self._stopping, on_sent=partial(self._now_solving, run))
                except WorkerInterrupted:
                    with self._lock:
                        run.solve.state = "interrupted"
                        self._solving = None
                        self.counters.bump("solves", "interrupted")
                        self._journal_job(job)
                    log_event("solve_interrupted", job=job.id, run=run.number, path=str(run.path))
                    break
                self.record(job, run, reply)
        except BaseException:  # noqa: BLE001 - log the bug; the watchdog sees the thread die
            log_event("solver_thread_crashed", level=50, exc_info=True)
            raise
        finally:
            self.worker.stop()

    def _now_solving(self, run: Run) -> None:
        """The worker has the run's file: the status names it (and the worker's pid)."""
        with self._lock:
            self._solving = run

    def record(self, job: Job, run: Run, reply: dict[str, Any]) -> None:
        """Record the worker's ``reply`` about ``run``'s file, count and journal it."""
        wall = float(reply.get("wall_time_s") or 0.0)
        if reply.get("dead_pid"):  # a worker killed while it rewrote the file leaves its copy
            Path(f"{run.path}.tmp-{int(reply['dead_pid'])}").unlink(missing_ok=True)
        with self._lock:
            self._solving = None
            run.solve.time_s = round(wall, 6)
            if reply.get("ok"):
                run.solve.state = "done"
                run.solve.summary = [str(line) for line in reply.get("summary", [])]
                run.solve.error = None
                self.counters.bump("solves", "done")
            else:
                run.solve.state = "failed"
                run.solve.error = str(reply.get("error", "unknown error"))
                self.counters.bump("solves", "failed")
            self.counters.observe_solve(wall)
            self._journal_job(job)
        fields: dict[str, Any] = {"job": job.id, "run": run.number, "path": str(run.path), "wall_time_s": round(wall, 3)}
        for key in ("scheduler", "worker"):  # where a cluster decomposed it
            if reply.get(key):
                fields[key] = reply[key]
        if reply.get("warnings"):
            fields["warnings"] = reply["warnings"]
        if reply.get("ok"):
            log_event("solve_done", solve_time_s=reply.get("solve_time_s"), **fields)
        else:
            log_event("solve_failed", level=30, error=run.solve.error, traceback=reply.get("traceback"), **fields)
        if self.events is not None:
            self.events.publish_decomposition(job.id, run.number, str(run.path), run.solve.state)
