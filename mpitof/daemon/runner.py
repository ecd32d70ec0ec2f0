"""The capture thread: take the next ready plan, capture one sweep of it, and say how
the attempt ended.

:class:`CaptureRunner` is the only code that uses the camera.  It opens the device
through the :class:`~mpitof.daemon.device.DeviceOwner` (waiting while it is away),
takes jobs from the :class:`~mpitof.daemon.jobqueue.JobQueue`, captures one sweep
with :func:`~mpitof.capture.sweep.run_sweep` (or finishes a file with
:func:`~mpitof.capture.sweep.reopen_sweep_writer`), and hands the attempt's outcome
back to the queue, which hands completed files to the
:class:`~mpitof.daemon.solving.SolveHandoff`.  On a device error the camera is
closed and opened again before the next attempt, which resumes the file at its
missing frequencies; a storage error pauses the queue.

It gets every part it uses passed in and never calls back into the service.  It
takes the service's lock only to update a run's progress; the camera and the disk
are used without it.
"""

from __future__ import annotations

import threading
import time
from pathlib import Path
from typing import Any

from mpitof.capture.sweep import open_sweep_writer, reopen_sweep_writer
from mpitof.config import Config
from mpitof.daemon import metrics
from mpitof.daemon.device import DeviceOwner
from mpitof.daemon.jobqueue import JobQueue
from mpitof.daemon.jobs import Job, Run
from mpitof.daemon.logs import log_event
from mpitof.daemon.plans import adaptive_settings, file_config, file_is_adaptive, file_status, next_run_path
from mpitof.daemon.solving import SolveHandoff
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


class CaptureRunner:
    """The capture thread's loop and one capture attempt.

    Parameters
    ----------
    lock : threading.RLock
        The service's lock (held while a run's progress is updated).
    config : Config
        The output file name template and the configuration each file records.
    data_root : Path
        Where the sweep files go.
    reserved : tuple of Path
        Directories no output may be in.
    jobs, device, solving
        The queue, the device owner and the solver hand-off.
    counters : metrics.Counters
        Counts captured frames.
    stopping : threading.Event
        The daemon's stop.
    """

    def __init__(
        self,
        lock: threading.RLock,
        *,
        config: Config,
        data_root: Path,
        reserved: tuple[Path, ...],
        jobs: JobQueue,
        device: DeviceOwner,
        solving: SolveHandoff,
        counters: metrics.Counters,
        stopping: threading.Event,
    ):
        self._lock = lock
        self.config = config
        self.data_root = data_root
        self.reserved = reserved
        self.jobs = jobs
        self.device = device
        self.solving = solving
        self.counters = counters
        self._stopping = stopping
        #: The loaded ``[solver] calibration`` (set by the service once read): an
        #: adaptive sweep's planner decomposes with it between stages.
        self.calibration: Any = None
        #: The :class:`~mpitof.daemon.events.EventHub` each captured frame goes to
        #: (set by the service); publishing never blocks this thread.
        self.events: Any = None

    def main(self) -> None:
        """The capture thread: open the device, capture plans, until the daemon stops."""
        try:
            while not self._stopping.is_set():
                if not self.device.connected and not self.device.open():
                    continue
                job = self.jobs.next_job()
                if job is not None:
                    self.run_job(job)
        except BaseException:  # noqa: BLE001 - log the bug; the watchdog sees the thread die
            log_event("capture_thread_crashed", level=50, exc_info=True)
            raise
        finally:
            self.device.close()

    def run_job(self, job: Job) -> None:
        """One capture attempt of the current (or a new) sweep of ``job``."""
        from mpitof.capture.store import STATUS_COMPLETE
        from mpitof.capture.sweep import run_sweep

        stop = self.jobs.arm(job)
        run = job.current_run
        if run is None:
            try:
                path = next_run_path(self.data_root, job.plan, self.config.output.filename_template, self.reserved)
            except StorageError as exc:
                self._ended(job, None, "storage", exc, 0)
                return
            except DaemonError as exc:  # the path is refused now (a symlink appeared, the file exists)
                self._ended(job, None, "refused", exc, 0)
                return
            run = self.jobs.add_run(job, path)
        on_disk = self.jobs.begin_attempt(job, run)
        camera = self.device.camera
        if run.detach:
            try:
                detach_file(run.path)
            except OSError as exc:
                self._ended(job, run, "storage", StorageError(f"cannot copy {run.path}: {exc.strerror}"), on_disk)
                return
            except StorageError as exc:  # its lock: another process took the file over meanwhile
                self._ended(job, run, "refused" if isinstance(exc, SweepLockedError) else "storage", exc, on_disk)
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
            with self._lock:
                run.frames_done = on_disk + event.done
                run.frequency_index = int(event.frame.frequency_index)
                run.frequency_hz = float(event.frame.frequency_hz)
                run.frames_captured += 1
                run.stalled_attempts = 0
                self.counters.frames += 1
                self.device.note_stats(camera)
                sequence = run.frames_captured
            if self.events is not None:
                self.events.publish_frame(job.id, run.number, sequence, event.frame)

        start = time.perf_counter()
        outcome: str = "complete"
        error: Exception | None = None
        try:
            if not run.needs_resume:  # a resume takes the window its file records
                window = None if job.plan.roi is None else tuple(job.plan.roi)
                if window is not None or getattr(camera, "roi", None) is not None:
                    camera.set_roi(window)
            if job.plan.adaptive is not None or (run.needs_resume and file_is_adaptive(run.path)):
                self._adaptive(job, run, camera, progress, stop)
            else:
                if run.needs_resume:
                    writer, indices, t_us = reopen_sweep_writer(camera, run.path)
                    if not indices:
                        writer.finish(STATUS_COMPLETE)
                else:
                    indices, t_us = job.plan.frequency_index, job.plan.integration_time_us
                    choice = None
                    if job.plan.auto_exposure:
                        from mpitof.capture.exposure import auto_exposure

                        choice = auto_exposure(camera, indices)
                        t_us = choice.integration_time_us
                        log_event("auto_exposure", job=job.id, run=run.number, integration_time_us=t_us,
                                  reason=choice.reason)
                    writer = open_sweep_writer(
                        camera, indices, t_us, run.path, file_config(self.config, job.plan), auto_exposure=choice
                    )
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
                self.device.note_stats(camera)
        self._ended(job, run, outcome, error, on_disk)

    def _adaptive(self, job: Job, run: Run, camera: Any, progress: Any, stop: threading.Event) -> None:
        """Capture (or finish) one adaptive sweep of ``job`` into ``run.path``.

        A budget that runs out ends it ``complete``; the reason goes to the run.
        """
        from mpitof.capture.adaptive import adaptive_sweep, resume_adaptive_sweep

        solver = self.config.solver
        kwargs: dict[str, Any] = {
            "calibration": self.calibration,
            "harmonics": solver.harmonics,
            "amplitudes": solver.amplitudes,
            "progress": progress,
            "stop": stop,
        }
        if run.needs_resume:
            result = resume_adaptive_sweep(camera, run.path, **kwargs)
        else:
            result = adaptive_sweep(
                camera, adaptive_settings(job.plan), path=run.path, config=file_config(self.config, job.plan), **kwargs
            )
        with self._lock:
            run.finished_reason = result.reason
            run.stages = len(result.stages)
            run.frames_total = len(result.sweep)

    def _ended(self, job: Job, run: Run | None, outcome: str, error: Exception | None, on_disk: int) -> None:
        """Record how the attempt ended; close the camera after a device error."""
        message = None if error is None else str(error)
        if outcome == "device":
            self.device.failed(message)
        step = self.jobs.end_attempt(job, run, outcome, message, on_disk, hand_off=self.solving.hand_off)
        fields: dict[str, Any] = {"job": job.id, "outcome": outcome}
        if run is not None:
            fields.update(run=run.number, path=str(run.path), frames=run.frames_done, total=run.frames_total)
        if message:
            fields["error"] = message
        level = 20 if outcome in ("complete", "interrupted") else 30
        log_event("sweep_" + outcome, level=level, **fields)
        if step.pause_reason is not None:
            log_event("queue_paused", level=30, reason=step.pause_reason)
        if outcome == "device":
            self.device.close()
