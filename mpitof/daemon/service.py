"""The capture service: the queue of sweep plans, the capture thread that owns the
camera, and the solver thread that feeds the worker process.

Threads
-------
* The **capture thread** is the only one that touches the camera.  It takes the
  next ready plan from the queue, captures one sweep of it with
  :func:`~mpitof.capture.sweep.run_sweep` (or finishes a file with
  :func:`~mpitof.capture.sweep.resume_sweep`), and hands the completed file to the
  solver queue.  On a device error it closes the camera, re-opens it with
  exponential backoff and resumes the file at the missing frequencies; on a storage
  error it pauses the queue.
* The **solver thread** sends each completed file to the
  :class:`~mpitof.daemon.worker.SolverWorker` process and records the result, so a
  sweep is decomposed while the next one is captured.  A failed decomposition fails
  only that sweep's ``solve``.
* The HTTP threads call the public methods below, which validate, take the lock
  briefly and return API models.

Every state change of a plan is appended to the :class:`~mpitof.daemon.state.Journal`
(never per frame), so a restart after ``kill -9`` finds what was running.
"""

from __future__ import annotations

import collections
import dataclasses
import os
import threading
import time
from collections.abc import Callable
from functools import partial
from pathlib import Path
from typing import Any

from mpitof import __version__
from mpitof.capture.sweep import open_sweep_writer, reopen_sweep_writer
from mpitof.config import Config
from mpitof.daemon import metrics
from mpitof.daemon.jobs import Job, Run
from mpitof.daemon.logs import log_event
from mpitof.daemon.models import (
    DaemonStatus,
    DeviceStatus,
    IncompleteFile,
    Ping,
    QueueStatus,
    SolverStatus,
    SweepInfo,
    SweepList,
    SweepRequest,
)
from mpitof.daemon.plans import explicit_output, file_status, refuse, resolve_plan
from mpitof.daemon.recovery import recover
from mpitof.daemon.security import resolve_output_path
from mpitof.daemon.state import QUEUE_RECORD, Journal, remove_stale_temporaries
from mpitof.daemon.worker import SolverWorker, WorkerInterrupted
from mpitof.daemon.writer import detach_file
from mpitof.errors import (
    CalibrationError,
    CaptureInterrupted,
    ConfigError,
    DaemonError,
    DeviceError,
    MpitofError,
    OtherBoardError,
    SettingError,
    StorageError,
    SweepLockedError,
)

#: Seconds the capture thread sleeps at most before it looks at the queue again.
_IDLE_WAIT_S = 0.5

CameraFactory = Callable[[], Any]


class CaptureService:
    """The daemon's queue, capture thread and solver thread.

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
        self._open_camera = camera_factory or self._default_camera_factory
        self._lock = threading.RLock()
        self._wake = threading.Condition(self._lock)
        self._solve_wake = threading.Condition(self._lock)
        self._stopping = threading.Event()
        self._jobs: dict[int, Job] = {}
        self._queue: collections.deque[int] = collections.deque()
        self._solve_queue: collections.deque[tuple[Job, Run]] = collections.deque()
        self._next_id = 1
        self._paused = False
        self._pause_reason: str | None = None
        self._unjournaled: set[int] = set()
        self._current: Job | None = None
        self._current_stop: threading.Event | None = None
        self._solving: Run | None = None
        self._camera: Any = None
        self._device: dict[str, Any] = {}
        self._device_error: str | None = None
        self._opened_once = False
        self._driver_closed: dict[str, int] = {}
        self._driver_live: dict[str, int] = {}
        self.counters = metrics.Counters()
        self.connections: Any = None
        """The server's connection limits (``open``, ``refused``, ``timed_out``), for the
        metrics; set by :func:`~mpitof.daemon.server.run_daemon`."""
        self.incomplete: list[IncompleteFile] = []
        self.start_time = time.time()
        self._calibration: Any = None
        self._worker = SolverWorker()
        self._capture_thread = threading.Thread(target=self._capture_main, name="mpitof-capture", daemon=True)
        self._solver_thread = threading.Thread(target=self._solver_main, name="mpitof-solver", daemon=True)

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
        self._recover()
        self._journal.start()
        self._capture_thread.start()
        self._solver_thread.start()

    def request_stop(self) -> None:
        """Begin the shutdown: the frame in flight is finished, then everything stops.

        Safe in a signal handler: it takes no lock (``_run_job`` checks the flag after
        publishing its stop event, so one of the two always sees the other).
        """
        if self._stopping.is_set():
            return
        self._stopping.set()
        current = self._current_stop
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
            self._wake.notify_all()
            self._solve_wake.notify_all()
        deadline = time.monotonic() + timeout_s
        for thread in (self._capture_thread, self._solver_thread):
            if thread.is_alive():
                thread.join(max(0.0, deadline - time.monotonic()))
        clean = not (self._capture_thread.is_alive() or self._solver_thread.is_alive())
        if not clean:
            log_event("stop_timeout", level=30, timeout_s=timeout_s)
            self._worker.stop()
        with self._lock:
            self._compact_journal()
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

    # ------------------------------------------------------------------ public API

    def submit(self, request: SweepRequest) -> SweepInfo:
        """Validate a plan and queue it.

        Raises
        ------
        DaemonError
            ``status_code`` 400 (``invalid_plan``: frequencies, integration time or
            components outside what the board or solver allows), 403
            (``path_refused``: output outside the data root), 409 (``exists``: the
            file exists or another queued plan claims it), 429 (``queue_full``) or
            503 (``stopping``).
        """
        if self.stopping:
            raise refuse(503, "stopping", "the daemon is stopping; submit again after it restarts")
        with self._lock:
            device = dict(self._device)
            claimed = self._claimed_paths()
        plan, resume_run = resolve_plan(
            request,
            config=self.config,
            data_root=self.data_root,
            device=device,
            calibration=self._calibration,
            claimed=claimed,
            reserved=self.reserved,
        )
        with self._lock:
            if self._waiting_count() >= self.settings.queue_size:
                self.counters.refused_queue_full += 1
                raise refuse(
                    429,
                    "queue_full",
                    f"the queue is full ({self.settings.queue_size} plans waiting); retry after a sweep finishes",
                )
            claimed = self._claimed_paths()
            wanted = resume_run.path if resume_run else explicit_output(self.data_root, plan, self.reserved)
            if wanted is not None and wanted in claimed:
                raise refuse(409, "exists", f"{wanted} is already claimed by queued plan {claimed[wanted]}")
            job = Job(id=self._next_id, plan=plan, label=request.label, submitted_time=time.time())
            self._next_id += 1
            if resume_run is not None:
                job.add_run(resume_run)
            # Known (its output is claimed) but not queued before it is on disk.
            self._jobs[job.id] = job
            self._unjournaled.add(job.id)
            ticket = self._journal_job(job)
        try:
            self._journal.wait(ticket)  # accepted means on disk: a crash now does not lose it
        except StorageError as exc:
            with self._lock:
                self._unjournaled.discard(job.id)
                self._jobs.pop(job.id, None)
                self.counters.refused_storage += 1
            log_event("sweep_refused_storage", level=40, job=job.id, error=str(exc))
            raise refuse(
                507,
                "storage",
                f"the plan was not accepted: the daemon cannot write its journal ({exc}); "
                "free space in its state directory, then submit again",
            ) from None
        with self._lock:
            self._unjournaled.discard(job.id)
            if not job.final:  # a cancel may have come meanwhile
                self._queue.append(job.id)
                self.counters.submitted += 1
                self._wake.notify_all()
            info = job.info(self.data_root)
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
        with self._lock:
            jobs = [
                j for j in self._jobs.values()
                if (state is None or j.state == state) and j.id not in self._unjournaled
            ]
            chosen = jobs[-limit:] if limit else []
            return SweepList(sweeps=[j.info(self.data_root) for j in chosen], total=len(jobs))

    def get_sweep(self, job_id: int) -> SweepInfo:
        """One plan with the progress of its sweeps.

        Raises
        ------
        DaemonError
            404 (``not_found``) for an unknown or forgotten id.
        """
        with self._lock:
            return self._job(job_id).info(self.data_root)

    def cancel(self, job_id: int) -> SweepInfo:
        """Cancel a plan: drop it from the queue, or stop its sweep after the frame in
        flight (the file is kept, marked ``aborted``).

        Raises
        ------
        DaemonError
            404 for an unknown id, 409 (``conflict``) if it has already ended.
        """
        with self._lock:
            job = self._job(job_id)
            if job.final:
                raise refuse(409, "conflict", f"sweep {job_id} has already ended ({job.state})")
            job.cancel_requested = True
            if job is self._current:
                if self._current_stop is not None:
                    self._current_stop.set()
            else:
                if job.id in self._queue:
                    self._queue.remove(job.id)
                run = job.current_run
                if run is not None:
                    run.state = "aborted" if run.needs_resume else "failed"
                    run.error = "cancelled"
                    run.finished_time = time.time()
                self._finish_job(job, "cancelled", "cancelled by request")
            ticket = self._journal_job(job)
            info = job.info(self.data_root)
        log_event("sweep_cancel", job=job_id)
        self._durable(ticket, f"sweep {job_id} is cancelled")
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
            ticket = 0
            if not self._paused:
                self._paused = True
                self._pause_reason = "paused by request"
                ticket = self._journal_queue()
                log_event("queue_paused", reason=self._pause_reason)
            status = self._queue_status()
        self._durable(ticket, "the queue is paused")
        return status

    def resume(self) -> QueueStatus:
        """Start sweeps again (also after a storage error paused the queue).

        Raises
        ------
        DaemonError
            507 (``storage``) if the journal cannot be written (the queue runs now).
        """
        with self._lock:
            ticket = 0
            if self._paused:
                log_event("queue_resumed", after=self._pause_reason)
                self._paused = False
                self._pause_reason = None
                ticket = self._journal_queue()
            self._wake.notify_all()
            status = self._queue_status()
        self._durable(ticket, "the queue runs")
        return status

    def _durable(self, ticket: int, done: str) -> None:
        """Wait for ``ticket``; a change that did not reach the journal is a 507."""
        if not ticket:
            return
        try:
            self._journal.wait(ticket)
        except StorageError as exc:
            raise refuse(
                507,
                "storage",
                f"{done}, but the daemon cannot write its journal ({exc}), so a restart would not know it; "
                "free space in its state directory",
            ) from None

    def ping(self) -> Ping:
        """Who answers on this socket."""
        return Ping(
            ok=True, version=__version__, pid=os.getpid(), device_url=self.device_url, data_root=str(self.data_root)
        )

    def status(self) -> DaemonStatus:
        """Daemon, device, queue and solver status with the driver counters."""
        with self._lock:
            info = self._device
            return DaemonStatus(
                version=__version__,
                pid=os.getpid(),
                uptime_s=round(time.time() - self.start_time, 3),
                state="stopping" if self.stopping else "running",
                socket=str(self.socket_path),
                data_root=str(self.data_root),
                device=DeviceStatus(
                    url=self.device_url,
                    connected=self._camera is not None,
                    source=info.get("source"),
                    serial_number=info.get("serial_number"),
                    firmware_version=info.get("firmware_version"),
                    max_frequency_index=info.get("max_frequency_index"),
                    min_integration_time_us=info.get("min_integration_time_us"),
                    max_integration_time_us=info.get("max_integration_time_us"),
                    error=self._device_error,
                    reopens=self.counters.device_reopens,
                ),
                queue=self._queue_status(),
                solver=SolverStatus(
                    worker_pid=self._worker.pid,
                    backlog=self._solve_backlog(),
                    running=str(self._solving.path) if self._solving is not None else None,
                    done=self.counters.solves.get("done", 0),
                    failed=self.counters.solves.get("failed", 0),
                    seconds_total=round(self.counters.solve_seconds_sum, 6),
                ),
                driver=self._driver_totals(),
                frames_total=self.counters.frames,
                sweeps_total=dict(self.counters.sweeps),
                incomplete=list(self.incomplete),
            )

    def status_line(self) -> str:
        """One line for systemd's ``STATUS=``."""
        with self._lock:
            if self._paused:
                state = f"paused ({self._pause_reason})"
            elif self._current is not None:
                run = self._current.current_run
                done = f" {run.frames_done}/{run.frames_total} frames" if run else ""
                state = f"capturing sweep {self._current.id}{done}"
            elif self._camera is None:
                state = "waiting for the device"
            else:
                state = "idle"
            return (
                f"{state}; {len(self._queue)} queued, {self._solve_backlog()} to solve, "
                f"{self.counters.frames} frames captured"
            )

    def metrics_text(self, *, accept: str | None = None) -> str:
        """The metrics' exposition, in the format an ``Accept`` header asks for."""
        with self._lock:
            counters = dataclasses.replace(
                self.counters,
                sweeps=dict(self.counters.sweeps),
                solves=dict(self.counters.solves),
                solve_seconds_buckets=list(self.counters.solve_seconds_buckets),
            )
            return metrics.render(
                counters,
                driver=self._driver_totals(),
                queue_depth=len(self._queue),
                queue_capacity=self.settings.queue_size,
                paused=self._paused,
                device_connected=self._camera is not None,
                solve_backlog=self._solve_backlog(),
                start_time_s=self.start_time,
                connections=None if self.connections is None else {
                    "open": dict(self.connections.open),
                    "refused": dict(self.connections.refused),
                    "timed_out": {"all": self.connections.timed_out},
                },
                accept=accept,
            )

    # ------------------------------------------------------------------ lookups (lock held)

    def _claimed_paths(self) -> dict[Path, int]:
        claimed: dict[Path, int] = {}
        for job in self._jobs.values():
            if job.final:
                continue
            run = job.current_run
            if run is not None:
                claimed[run.path] = job.id
            elif not job.runs:
                try:
                    path = explicit_output(self.data_root, job.plan, self.reserved)
                except DaemonError:  # refused now; its run fails when it starts
                    continue
                if path is not None:
                    claimed[path] = job.id
        return claimed

    def _job(self, job_id: int) -> Job:
        job = self._jobs.get(int(job_id))
        if job is None or job.id in self._unjournaled:
            raise refuse(404, "not_found", f"no sweep {job_id} (unknown, or forgotten after [daemon] history_size)")
        return job

    # ------------------------------------------------------------------ bookkeeping (lock held)

    def _queue_status(self) -> QueueStatus:
        return QueueStatus(
            paused=self._paused,
            pause_reason=self._pause_reason,
            depth=len(self._queue),
            capacity=self.settings.queue_size,
            current=self._current.id if self._current is not None else None,
        )

    def _solve_backlog(self) -> int:
        return len(self._solve_queue) + (1 if self._solving is not None else 0)

    def _driver_totals(self) -> dict[str, int]:
        keys = dict.fromkeys([*metrics.DRIVER_HELP, *self._driver_closed, *self._driver_live])
        return {k: int(self._driver_closed.get(k, 0)) + int(self._driver_live.get(k, 0)) for k in keys}

    def _journal_job(self, job: Job) -> int:
        """Queue the job's record for the journal; return the ticket to wait on."""
        try:
            ticket = self._journal.append(job.record())
        except StorageError as exc:  # only before the journal's thread runs
            log_event("journal_write_failed", level=40, job=job.id, error=str(exc))
            return 0
        if self._journal.lines > 4 * len(self._jobs) + 1_000:
            self._compact_journal()
        return ticket

    def _journal_queue(self) -> int:
        """Queue the queue's pause state for the journal; return the ticket."""
        try:
            return self._journal.append(self._queue_record())
        except StorageError as exc:  # only before the journal's thread runs
            log_event("journal_write_failed", level=40, error=str(exc))
            return 0

    def _queue_record(self) -> dict[str, Any]:
        return {"kind": QUEUE_RECORD, "paused": self._paused, "reason": self._pause_reason}

    def _waiting_count(self) -> int:
        return len(self._queue) + len(self._unjournaled)

    def _compact_journal(self) -> None:
        try:
            records = [job.record() for job in self._jobs.values() if job.id not in self._unjournaled]
            self._journal.compact([*records, self._queue_record()])
        except StorageError as exc:
            log_event("journal_write_failed", level=40, error=str(exc))

    def _finish_job(self, job: Job, state: str, error: str | None = None) -> None:
        job.state = state
        job.finished_time = time.time()
        if error is not None:
            job.error = error
        self._prune()

    def _hold_for_restart(self, job: Job) -> None:
        """The daemon stops during ``job``: the journal keeps it queued, and the next
        start resumes or reports its sweep as ``[daemon] resume_incomplete`` says."""
        job.state = "queued"
        job.error = "interrupted by the daemon's stop; resumed or reported at the next start"

    def _prune(self) -> None:
        finished = [j.id for j in self._jobs.values() if j.final]
        extra = len(finished) - self.settings.history_size
        for job_id in finished[: max(0, extra)]:
            del self._jobs[job_id]

    # ------------------------------------------------------------------ recovery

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
            self._jobs = found.jobs
            self._queue.extend(found.queue)
            self._solve_queue.extend(found.solves)
            self._next_id = found.next_id
            self.incomplete = found.incomplete
            restored = self._journal.queue_record
            if restored is not None and restored["paused"]:
                self._paused = True
                self._pause_reason = restored.get("reason") or "paused by request"
            for result, count in found.sweeps.items():
                self.counters.sweeps[result] = self.counters.sweeps.get(result, 0) + count
            self._prune()
            self._compact_journal()
        for item in self.incomplete:
            log_event("incomplete_sweep", path=item.path, status=item.status, missing=item.missing, action=item.action)
        if self._queue:
            log_event("queue_restored", plans=len(self._queue))
        if self._paused:
            log_event("queue_paused", level=30, reason=self._pause_reason, restored=True)

    # ------------------------------------------------------------------ capture thread

    def _capture_main(self) -> None:
        try:
            while not self.stopping:
                if self._camera is None and not self._open_device():
                    continue
                job = self._next_job()
                if job is not None:
                    self._run_job(job)
        except BaseException:  # noqa: BLE001 - log the bug; the watchdog sees the thread die
            log_event("capture_thread_crashed", level=50, exc_info=True)
            raise
        finally:
            self._close_camera()

    def _open_device(self) -> bool:
        """Open the camera, retrying with exponential backoff; False if stopping first."""
        delay = self.settings.reopen_backoff_s
        while not self.stopping:
            try:
                camera = self._open_camera()
            except MpitofError as exc:
                with self._lock:
                    self._device_error = str(exc)
                log_event("device_unavailable", level=30, url=self.device_url, error=str(exc), retry_in_s=delay)
                self._stopping.wait(delay)
                delay = min(delay * 2, self.settings.reopen_max_backoff_s)
                continue
            info = camera.info
            meta = dict(camera.device_metadata()) if hasattr(camera, "device_metadata") else {}
            with self._lock:
                self._camera = camera
                self._device = {
                    **meta,
                    "max_frequency_index": int(info.max_frequency_index),
                    "min_integration_time_us": float(info.min_integration_time_us),
                    "max_integration_time_us": float(info.max_integration_time_us),
                    "serial_number": info.serial_number,
                    "firmware_version": info.firmware_version,
                }
                self._driver_live = {}
                if self._opened_once:
                    self.counters.device_reopens += 1
                self._opened_once = True
                reopen = self.counters.device_reopens
            log_event("device_opened", url=self.device_url, serial_number=info.serial_number, reopens=reopen)
            return True
        return False

    def _close_camera(self) -> None:
        with self._lock:
            camera, self._camera = self._camera, None
            for key, value in self._driver_live.items():
                self._driver_closed[key] = self._driver_closed.get(key, 0) + int(value)
            self._driver_live = {}
        if camera is not None:
            try:
                camera.close()
            except Exception as exc:  # noqa: BLE001 - a dead link may fail to close
                log_event("device_close_failed", level=30, error=str(exc))

    def _next_job(self) -> Job | None:
        """The next ready plan, or None after a short wait (paused, empty, not yet due)."""
        with self._lock:
            if self.stopping:
                return None
            wait_s = _IDLE_WAIT_S
            if not self._paused and self._queue:
                now = time.time()
                for job_id in self._queue:
                    job = self._jobs[job_id]
                    if job.not_before is None or job.not_before <= now:
                        self._queue.remove(job_id)
                        job.state = "capturing"
                        self._current = job
                        return job
                    wait_s = min(wait_s, job.not_before - now)
            self._wake.wait(max(0.01, wait_s))
            return None

    def _new_run_path(self, job: Job) -> Path:
        """Where the next sweep of ``job`` goes (checked inside the data root again)."""
        from mpitof.capture.output import next_sweep_path

        template = self.config.output.filename_template
        output = job.plan.output
        if output is None:
            return next_sweep_path(self.data_root, template)
        if output.endswith("/"):
            directory = resolve_output_path(self.data_root, output, directory=True, reserved=self.reserved)
            return next_sweep_path(directory, template)
        path = resolve_output_path(self.data_root, output, reserved=self.reserved)
        from mpitof.capture.output import prepare_directory

        prepare_directory(path.parent)
        if os.path.lexists(path):
            raise refuse(409, "exists", f"{output} already exists in the data root; sweeps are never overwritten")
        return path

    def _file_config(self, job: Job) -> dict[str, Any]:
        data = self.config.model_dump(mode="json")
        data["sweep"] = {"frequencies": job.plan.frequencies, "integration_time_us": job.plan.integration_time_us}
        data["solver"].update(
            enabled=job.plan.solve, max_components=job.plan.max_components, method=job.plan.method
        )
        return data

    def _run_job(self, job: Job) -> None:
        """One capture attempt of the current (or a new) sweep of ``job``."""
        from mpitof.capture.store import STATUS_COMPLETE
        from mpitof.capture.sweep import run_sweep

        with self._lock:
            run = job.current_run
            stop = threading.Event()
            self._current_stop = stop
            if job.cancel_requested or self.stopping:
                stop.set()
        if run is None:
            try:
                path = self._new_run_path(job)
            except StorageError as exc:
                self._after_attempt(job, None, "storage", exc, 0)
                return
            except DaemonError as exc:  # the path is refused now (a symlink appeared, the file exists)
                self._after_attempt(job, None, "refused", exc, 0)
                return
            with self._lock:
                run = Run(number=job.runs_done + 1, path=path, frames_total=len(job.plan.frequency_index))
                job.add_run(run)
        with self._lock:
            run.state = "capturing"
            run.attempts += 1
            if run.started_time is None:
                run.started_time = time.time()
            on_disk = run.frames_done if run.needs_resume else 0
            run.frames_done = on_disk
            self._journal_job(job)
            camera = self._camera
        if run.detach:
            try:
                detach_file(run.path)
            except OSError as exc:
                self._after_attempt(job, run, "storage", StorageError(f"cannot copy {run.path}: {exc.strerror}"), on_disk)
                return
            except StorageError as exc:  # its lock: another process took the file over meanwhile
                self._after_attempt(job, run, "refused" if isinstance(exc, SweepLockedError) else "storage", exc, on_disk)
                return
            run.detach = False
        log_event(
            "sweep_resumed" if run.needs_resume else "sweep_started",
            job=job.id, run=run.number, path=str(run.path), frames_on_disk=on_disk, attempt=run.attempts,
        )
        if run.needs_resume:
            found = file_status(run.path)
            if found is not None:
                on_disk = found[1]

        def progress(event: Any) -> None:
            stats = camera.stats.model_dump() if hasattr(camera, "stats") else {}
            with self._lock:
                run.frames_done = on_disk + event.done
                run.frequency_index = int(event.frame.frequency_index)
                run.frequency_hz = float(event.frame.frequency_hz)
                run.frames_captured += 1
                run.stalled_attempts = 0
                self.counters.frames += 1
                self._driver_live = stats

        start = time.perf_counter()
        outcome, error = "complete", None
        try:
            if run.needs_resume:
                writer, indices, t_us = reopen_sweep_writer(camera, run.path)
                if not indices:
                    writer.finish(STATUS_COMPLETE)
            else:
                indices, t_us = job.plan.frequency_index, job.plan.integration_time_us
                writer = open_sweep_writer(camera, indices, t_us, run.path, self._file_config(job))
            if indices:
                run_sweep(camera, indices, t_us, writer=writer, progress=progress, stop=stop)
        except CaptureInterrupted as exc:
            outcome, error = "interrupted", exc
        except DeviceError as exc:
            outcome, error = "device", exc
        except (SweepLockedError, OtherBoardError) as exc:  # another writer, another board: not the disk
            outcome, error = "refused", exc
        except StorageError as exc:
            outcome, error = "storage", exc
        except (SettingError, ConfigError, CalibrationError) as exc:
            outcome, error = "refused", exc
        except MpitofError as exc:
            outcome, error = "failed", exc
        except Exception as exc:  # noqa: BLE001 - a bug fails this plan, never the daemon
            log_event("sweep_bug", level=40, job=job.id, exc_info=True)
            outcome, error = "failed", exc
        finally:
            with self._lock:
                run.capture_time_s += time.perf_counter() - start
                if camera is not None and hasattr(camera, "stats"):
                    self._driver_live = camera.stats.model_dump()
        self._after_attempt(job, run, outcome, error, on_disk)

    def _after_attempt(self, job: Job, run: Run | None, outcome: str, error: Exception | None, on_disk: int) -> None:
        """Record how a capture attempt ended and decide what comes next."""
        close_camera = False
        message = None if error is None else str(error)
        with self._lock:
            self._current = None
            self._current_stop = None
            now = time.time()
            if run is not None and outcome != "complete":
                run.error = message
            if outcome == "complete":
                assert run is not None
                run.state, run.finished_time, run.needs_resume, run.error = "complete", now, False, None
                run.frames_done = run.frames_total
                job.runs_done += 1
                self.counters.bump("sweeps", "complete")
                if job.plan.solve:
                    run.solve.state = "pending"
                    self._solve_queue.append((job, run))
                    self._solve_wake.notify_all()
                if job.cancel_requested:
                    self._finish_job(job, "cancelled", "cancelled by request")
                elif job.more_runs:
                    start = run.started_time or now
                    job.not_before = start + job.plan.interval_s if job.plan.interval_s > 0 else None
                    job.state = "waiting" if job.not_before and job.not_before > now else "queued"
                    self._queue.append(job.id)
                else:
                    self._finish_job(job, "done")
            elif outcome == "interrupted":
                assert run is not None
                run.needs_resume = run.path.exists()
                if job.cancel_requested:
                    run.state, run.finished_time = "aborted", now
                    job.runs_done += 1
                    self.counters.bump("sweeps", "aborted")
                    self._finish_job(job, "cancelled", "cancelled by request")
                else:
                    run.state = "pending"
                    self.counters.bump("sweeps", "aborted")
                    self._hold_for_restart(job)
            elif outcome == "device":
                close_camera = True
                self.counters.device_errors += 1
                self._device_error = message
                if run is not None:
                    run.needs_resume = run.path.exists()
                    run.stalled_attempts = 0 if run.frames_done > on_disk else run.stalled_attempts + 1
                if self.stopping:
                    if run is not None:
                        run.state = "pending"
                    self._hold_for_restart(job)
                elif run is not None and run.stalled_attempts >= self.settings.resume_attempts:
                    run.state, run.finished_time = "failed", now
                    job.runs_done += 1
                    self.counters.bump("sweeps", "failed")
                    job.failure = "device"
                    self._finish_job(
                        job, "failed", f"{run.stalled_attempts} device errors in a row without a new frame: {message}"
                    )
                elif job.cancel_requested:
                    if run is not None:
                        run.state = "aborted"
                    self._finish_job(job, "cancelled", "cancelled by request")
                else:
                    if run is not None:
                        run.state = "pending"
                    job.state = "queued"
                    self._queue.appendleft(job.id)
            elif outcome == "storage":
                self.counters.storage_errors += 1
                if run is not None:
                    # Do not open the file here: this process still holds the writer's
                    # broken handle on it (see _detach_file).
                    run.needs_resume = run.detach = run.path.exists()
                    run.state = "pending"
                self._paused = True
                self._pause_reason = f"storage error: {message}"
                self._journal_queue()
                if self.stopping:
                    self._hold_for_restart(job)
                else:
                    job.state = "queued"
                    self._queue.appendleft(job.id)
            else:  # refused, failed
                job.failure = "plan" if outcome == "refused" else "error"
                if run is not None:
                    run.state, run.finished_time = "failed", now
                    job.runs_done += 1
                    self.counters.bump("sweeps", "failed")
                self._finish_job(job, "failed", message)
            self._journal_job(job)
            self._wake.notify_all()
        fields: dict[str, Any] = {"job": job.id, "outcome": outcome}
        if run is not None:
            fields.update(run=run.number, path=str(run.path), frames=run.frames_done, total=run.frames_total)
        if message:
            fields["error"] = message
        level = 20 if outcome in ("complete", "interrupted") else 30
        log_event("sweep_" + outcome, level=level, **fields)
        if outcome == "storage":
            log_event("queue_paused", level=30, reason=self._pause_reason)
        if close_camera:
            self._close_camera()

    # ------------------------------------------------------------------ solver thread

    def _solver_main(self) -> None:
        try:
            self._worker.start()
            while True:
                with self._lock:
                    while not self._solve_queue and not self.stopping:
                        self._solve_wake.wait(_IDLE_WAIT_S)
                    if self.stopping:
                        break
                    job, run = self._solve_queue.popleft()
                    run.solve.state = "running"
                    self._journal_job(job)
                request = {
                    "path": str(run.path),
                    "max_components": job.plan.max_components,
                    "method": job.plan.method,
                    "noise_sigma": self.config.solver.noise_sigma,
                    "calibration": str(self.config.solver.calibration) if self.config.solver.calibration else None,
                }
                log_event("solve_started", job=job.id, run=run.number, path=str(run.path))
                try:
                    reply = self._worker.solve(request, self._stopping, on_sent=partial(self._now_solving, run))
                except WorkerInterrupted:
                    with self._lock:
                        run.solve.state = "interrupted"
                        self._solving = None
                        self.counters.bump("solves", "interrupted")
                        self._journal_job(job)
                    log_event("solve_interrupted", job=job.id, run=run.number, path=str(run.path))
                    break
                self._record_solve(job, run, reply)
        except BaseException:  # noqa: BLE001 - log the bug; the watchdog sees the thread die
            log_event("solver_thread_crashed", level=50, exc_info=True)
            raise
        finally:
            self._worker.stop()

    def _now_solving(self, run: Run) -> None:
        """The worker has the run's file: the status names it (and the worker's pid)."""
        with self._lock:
            self._solving = run

    def _record_solve(self, job: Job, run: Run, reply: dict[str, Any]) -> None:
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
        if reply.get("warnings"):
            fields["warnings"] = reply["warnings"]
        if reply.get("ok"):
            log_event("solve_done", solve_time_s=reply.get("solve_time_s"), **fields)
        else:
            log_event("solve_failed", level=30, error=run.solve.error, traceback=reply.get("traceback"), **fields)
