"""The capture service: the facade the HTTP application and the server call, over
the queue of sweep plans, the capture thread that owns the camera, and the solver
thread that feeds the worker process.

The parts, one module each, and what they own:

* :class:`~mpitof.daemon.jobqueue.JobQueue`: the plans, their order, the pause,
  the next job, and every journal write about them; the transitions of one job
  are in :mod:`~mpitof.daemon.jobstate`.
* :class:`~mpitof.daemon.device.DeviceOwner`: opening the camera (again, with
  :func:`~mpitof.daemon.device.reopen_policy`), closing it, its status and the
  driver counters over every session.
* :class:`~mpitof.daemon.runner.CaptureRunner`: the **capture thread**, the only
  one that touches the camera.  It takes the next ready plan, captures one sweep
  of it and reports how the attempt ended; on a device error the camera is closed,
  opened again and the file resumed at the missing frequencies; on a storage error
  the queue pauses.
* :class:`~mpitof.daemon.solving.SolveHandoff`: the **solver thread**, which sends
  each completed file to the :class:`~mpitof.daemon.worker.SolverWorker` process
  and records the result, so a sweep is decomposed while the next one is
  captured.  A failed decomposition fails only that sweep's ``solve``.

The HTTP threads call the public methods below, which validate, take the lock
briefly and return API models.  Every state change of a plan is appended to the
:class:`~mpitof.daemon.state.Journal` (never per frame), so a restart after
``kill -9`` finds what was running.
"""

from __future__ import annotations

import dataclasses
import os
import threading
import time
from pathlib import Path
from typing import Any

from mpitof import __version__
from mpitof.config import Config
from mpitof.daemon import metrics
from mpitof.daemon.device import CameraFactory, DeviceOwner, reopen_policy
from mpitof.daemon.events import EventHub
from mpitof.daemon.jobqueue import JobQueue
from mpitof.daemon.logs import log_event
from mpitof.daemon.models import (
    DaemonStatus,
    DeviceStatus,
    IncompleteFile,
    Ping,
    QueueStatus,
    SweepInfo,
    SweepList,
    SweepRequest,
)
from mpitof.daemon.plans import refuse, resolve_plan
from mpitof.daemon.recovery import recover
from mpitof.daemon.runner import CaptureRunner
from mpitof.daemon.solving import SolveHandoff
from mpitof.daemon.state import Journal, remove_stale_temporaries

__all__ = ["CameraFactory", "CaptureService"]


class CaptureService:
    """The daemon's queue, capture thread and solver thread, behind one facade.

    Locking
    -------
    One re-entrant lock, ``_lock``, created here and shared by every part, guards
    all mutable state of the service: the jobs and runs, the queue order, the pause
    and the current job (:class:`JobQueue`), the camera handle, the device info and
    error and the driver counters (:class:`DeviceOwner`), the solve backlog and the
    run being solved (:class:`SolveHandoff`), and :attr:`counters`.  Each part's
    methods take it themselves, so the facade may hold it around several of them
    (as :meth:`status` does) for one consistent view.  Two conditions use it:
    ``JobQueue.wake`` (the capture thread waits for work) and ``SolveHandoff.wake``
    (the solver thread waits for files).  Nothing blocks while holding it: the
    camera, the disk, the worker process and the journal's fsync (``Journal.wait``)
    are always used after it is released.  The :class:`Journal` has its own lock,
    taken under this one and never the other way round.  :meth:`request_stop`
    takes no lock at all (it runs in a signal handler).

    Parameters
    ----------
    config : Config
        The effective configuration.
    data_root : Path
        Absolute, resolved directory for sweep files.
    journal : Journal
        Where plan records are kept.
    socket_path : Path
        Shown in the status.
    camera_factory : callable, optional
        Opens the camera (default: :func:`mpitof.open_camera` on the configured
        device with the configured timeouts).
    """

    def __init__(
        self,
        config: Config,
        *,
        data_root: Path,
        journal: Journal,
        socket_path: Path,
        camera_factory: CameraFactory | None = None,
    ):
        self.config = config
        self.settings = config.daemon
        self.data_root = Path(data_root)
        self.socket_path = Path(socket_path)
        self.device_url = config.device_url
        self._journal = journal
        self.reserved = (Path(journal.directory).resolve(),)
        """Directories requests may not write into (the state directory)."""
        self._lock = threading.RLock()
        self._stopping = threading.Event()
        self.counters = metrics.Counters()
        self.connections: Any = None
        """The server's connection limits (``open``, ``refused``, ``timed_out``), for the
        metrics; set by :func:`~mpitof.daemon.server.run_daemon`."""
        self.incomplete: list[IncompleteFile] = []
        self.start_time = time.time()
        self._calibration: Any = None
        counters, stopping = self.counters, self._stopping
        self._jobs = JobQueue(
            self._lock, journal=journal, settings=self.settings, data_root=self.data_root,
            reserved=self.reserved, counters=counters, stopping=stopping,
        )
        self._device = DeviceOwner(
            self._lock, open_camera=camera_factory or self._default_camera_factory, url=self.device_url,
            policy=reopen_policy(self.settings), counters=counters, stopping=stopping,
        )
        self._solving = SolveHandoff(
            self._lock, solver=config.solver, journal_job=self._jobs.journal_job, counters=counters, stopping=stopping
        )
        self._runner = CaptureRunner(
            self._lock, config=config, data_root=self.data_root, reserved=self.reserved,
            jobs=self._jobs, device=self._device, solving=self._solving, counters=counters, stopping=stopping,
        )
        self.events = EventHub()
        """The event stream's hub (``GET /v1/events``): state changes, frames, decompositions."""
        self._jobs.events = self._runner.events = self._solving.events = self.events
        self._capture_thread = threading.Thread(target=self._runner.main, name="mpitof-capture", daemon=True)
        self._solver_thread = threading.Thread(target=self._solving.main, name="mpitof-solver", daemon=True)

    # ------------------------------------------------------------------ life cycle

    def start(self) -> None:
        """Recover from the journal and the data root, then start both threads.

        Raises
        ------
        CalibrationError, StorageError
            If the configured calibration cannot be read, or the journal cannot be
            written.
        """
        if self.config.solver.calibration is not None:
            from mpitof.calibration import load_calibration

            self._calibration = load_calibration(self.config.solver.calibration)
            self._runner.calibration = self._calibration
        self._recover()
        self._journal.start()
        self._capture_thread.start()
        self._solver_thread.start()

    def request_stop(self) -> None:
        """Begin the shutdown: the frame in flight is finished, then everything stops.

        Safe in a signal handler: it takes no lock (:meth:`JobQueue.arm` checks the
        flag after publishing its stop event, so one of the two always sees the other).
        """
        if self._stopping.is_set():
            return
        self._stopping.set()
        current = self._jobs.current_stop
        if current is not None:
            current.set()
        log_event("stopping")

    @property
    def stopping(self) -> bool:
        """Whether a shutdown was requested."""
        return self._stopping.is_set()

    def close(self, timeout_s: float) -> bool:
        """Stop, wait for the threads (at most ``timeout_s``), close the camera and journal.

        Returns
        -------
        bool
            True if both threads ended in time (every file closed consistently).
        """
        self.request_stop()
        with self._lock:
            self._jobs.wake.notify_all()
            self._solving.wake.notify_all()
        deadline = time.monotonic() + timeout_s
        for thread in (self._capture_thread, self._solver_thread):
            if thread.is_alive():
                thread.join(max(0.0, deadline - time.monotonic()))
        clean = not (self._capture_thread.is_alive() or self._solver_thread.is_alive())
        if not clean:
            log_event("stop_timeout", level=30, timeout_s=timeout_s)
            self._solving.worker.stop()
        with self._lock:
            self._jobs.compact_journal()
            self._journal.close()
        return clean

    def healthy(self) -> bool:
        """Whether the capture and solver threads are alive (for the systemd watchdog)."""
        return self._capture_thread.is_alive() and self._solver_thread.is_alive()

    def _default_camera_factory(self) -> Any:
        import mpitof

        return mpitof.open_camera(
            self.device_url,
            timeout_s=self.config.device.timeout_s,
            retries=self.config.device.retries,
            reconnect_timeout_s=self.settings.link_reconnect_timeout_s,
        )

    def _recover(self) -> None:
        """Rebuild the queue from the journal; resume or report what a crash interrupted."""
        for path in remove_stale_temporaries(self.data_root, skip=self._journal.directory):
            log_event("stale_temporary_removed", path=str(path))
        found = recover(
            self._journal.load(),
            policy=self.settings.resume_incomplete,
            data_root=self.data_root,
            state_directory=self._journal.directory,
        )
        with self._lock:
            self._jobs.restore(found)
            self._solving.restore(found.solves)
            self.incomplete = found.incomplete
        for item in self.incomplete:
            log_event("incomplete_sweep", path=item.path, status=item.status, missing=item.missing, action=item.action)
        if self._jobs.depth:
            log_event("queue_restored", plans=self._jobs.depth)
        if self._jobs.paused:
            log_event("queue_paused", level=30, reason=self._jobs.pause_reason, restored=True)

    # ------------------------------------------------------------------ public API

    def submit(self, request: SweepRequest) -> SweepInfo:
        """Validate a plan and queue it.

        Raises
        ------
        DaemonError
            ``status_code`` 400 (``invalid_plan``: frequencies, integration time or
            components outside what the board or solver allows), 403
            (``path_refused``: output outside the data root), 409 (``exists``: the
            file exists or another queued plan claims it), 429 (``queue_full``),
            503 (``stopping``) or 507 (``storage``: the journal cannot be written).
        """
        if self.stopping:
            raise refuse(503, "stopping", "the daemon is stopping; submit again after it restarts")
        plan, resume_run = resolve_plan(
            request,
            config=self.config,
            data_root=self.data_root,
            device=self._device.snapshot(),
            calibration=self._calibration,
            claimed=self._jobs.claimed_paths(),
            reserved=self.reserved,
        )
        job, ticket = self._jobs.accept(plan, request.label, resume_run)
        info = self._jobs.wait_accepted(job, ticket)
        log_event(
            "sweep_queued",
            job=job.id,
            frequencies=len(plan.frequency_index),
            integration_time_us=plan.integration_time_us,
            repeat=plan.repeat,
            resume=plan.resume,
        )
        return info

    def list_sweeps(self, *, limit: int = 100, state: str | None = None) -> SweepList:
        """The most recent ``limit`` plans (optionally only those in ``state``), oldest first."""
        return self._jobs.listing(limit=limit, state=state)

    def get_sweep(self, job_id: int) -> SweepInfo:
        """One plan with the progress of its sweeps.

        Raises
        ------
        DaemonError
            404 (``not_found``) for an unknown or forgotten id.
        """
        return self._jobs.info(job_id)

    def cancel(self, job_id: int) -> SweepInfo:
        """Cancel a plan: drop it from the queue, or stop its sweep after the frame in
        flight (the file is kept, marked ``aborted``).

        Raises
        ------
        DaemonError
            404 for an unknown id, 409 (``conflict``) if it has already ended, 507
            (``storage``) if the journal cannot be written.
        """
        info, ticket = self._jobs.cancel(job_id)
        log_event("sweep_cancel", job=job_id)
        self._jobs.durable(ticket, f"sweep {job_id} is cancelled")
        return info

    def pause(self) -> QueueStatus:
        """Start no new sweep until :meth:`resume` (the running one finishes); the
        pause is journaled, so it holds across a restart.

        Raises
        ------
        DaemonError
            507 (``storage``) if the journal cannot be written: the queue is paused
            now, but a restart would not know it.
        """
        with self._lock:
            ticket = self._jobs.pause()
            status = self._jobs.status()
        self._jobs.durable(ticket, "the queue is paused")
        return status

    def resume(self) -> QueueStatus:
        """Start sweeps again (also after a storage error paused the queue).

        Raises
        ------
        DaemonError
            507 (``storage``) if the journal cannot be written (the queue runs now).
        """
        with self._lock:
            ticket = self._jobs.resume()
            status = self._jobs.status()
        self._jobs.durable(ticket, "the queue runs")
        return status

    def solved_path(self, job_id: int, run_number: int) -> Path:
        """The file of run ``run_number`` of plan ``job_id``, once decomposed.

        Raises
        ------
        DaemonError
            404 (``not_found``) for an unknown plan or run, 409 (``conflict``) while
            its decomposition is not done.
        """
        with self._lock:
            job = self._jobs.job(job_id)
            runs = [r for r in job.runs if r.number == int(run_number)]
            if not runs:
                raise refuse(404, "not_found", f"sweep {job_id} has no run {run_number}")
            run = runs[0]
            if run.solve.state != "done":
                raise refuse(
                    409, "conflict",
                    f"run {run_number} of sweep {job_id} is not decomposed (its solve is {run.solve.state}); "
                    "wait for its decomposition event",
                )
            return Path(run.path)

    def ping(self) -> Ping:
        """Who answers on this socket."""
        return Ping(
            ok=True, version=__version__, pid=os.getpid(), device_url=self.device_url, data_root=str(self.data_root)
        )

    def status(self) -> DaemonStatus:
        """Daemon, device, queue and solver status with the driver counters."""
        with self._lock:
            return DaemonStatus(
                version=__version__,
                pid=os.getpid(),
                uptime_s=round(time.time() - self.start_time, 3),
                state="stopping" if self.stopping else "running",
                socket=str(self.socket_path),
                data_root=str(self.data_root),
                device=self._device_status(),
                queue=self._jobs.status(),
                solver=self._solving.status(),
                driver=self._device.driver_totals(),
                frames_total=self.counters.frames,
                sweeps_total=dict(self.counters.sweeps),
                incomplete=list(self.incomplete),
            )

    def _device_status(self) -> DeviceStatus:
        """The device's status with the readout window plans get by default."""
        status = self._device.status()
        window = self.config.sweep.roi_window
        return status if window is None else status.model_copy(update={"roi": list(window)})

    def status_line(self) -> str:
        """One line for systemd's ``STATUS=``."""
        with self._lock:
            current = self._jobs.current
            if self._jobs.paused:
                state = f"paused ({self._jobs.pause_reason})"
            elif current is not None:
                run = current.current_run
                done = f" {run.frames_done}/{run.frames_total} frames" if run else ""
                state = f"capturing sweep {current.id}{done}"
            elif not self._device.connected:
                state = "waiting for the device"
            else:
                state = "idle"
            return (
                f"{state}; {self._jobs.depth} queued, {self._solving.backlog()} to solve, "
                f"{self.counters.frames} frames captured"
            )

    def metrics_text(self, *, accept: str | None = None) -> str:
        """The metrics' exposition, in the format an ``Accept`` header asks for.

        A consistent copy is taken under the lock; the (slower) rendering runs
        outside it, so a scrape never holds up the capture thread.
        """
        with self._lock:
            counters = dataclasses.replace(
                self.counters,
                sweeps=dict(self.counters.sweeps),
                solves=dict(self.counters.solves),
                solve_seconds_buckets=list(self.counters.solve_seconds_buckets),
            )
            inputs = dict(
                driver=dict(self._device.driver_totals()),
                queue_depth=self._jobs.depth,
                queue_capacity=self.settings.queue_size,
                paused=self._jobs.paused,
                device_connected=self._device.connected,
                solve_backlog=self._solving.backlog(),
                start_time_s=self.start_time,
                connections=None if self.connections is None else {
                    "open": dict(self.connections.open),
                    "refused": dict(self.connections.refused),
                    "timed_out": {"all": self.connections.timed_out},
                },
            )
        return metrics.render(counters, accept=accept, **inputs)
