"""The queue of sweep plans: the known jobs, their order, the pause, which job runs
next, and every journal write about them.

:class:`JobQueue` holds the plans by id (the finished ones up to ``[daemon]
history_size``), the ids waiting to be captured in order, the queue's pause and
the job being captured with its stop event.  It applies the transitions of
:mod:`~mpitof.daemon.jobstate` and appends each change of a plan to the
:class:`~mpitof.daemon.state.Journal` (never per frame), so a restart after
``kill -9`` finds what was running.

It shares the service's lock: every method takes it (it is re-entrant), and no
method blocks while holding it except :meth:`wait_accepted` and :meth:`durable`,
which wait for the journal *after* releasing it.
"""

from __future__ import annotations

import collections
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from mpitof.config import DaemonConfig
from mpitof.daemon import jobstate, metrics
from mpitof.daemon.jobs import Job, Plan, Run
from mpitof.daemon.logs import log_event
from mpitof.daemon.models import QueueStatus, SweepInfo, SweepList
from mpitof.daemon.plans import explicit_output, refuse
from mpitof.daemon.recovery import Recovered
from mpitof.daemon.state import QUEUE_RECORD, Journal
from mpitof.errors import DaemonError, StorageError

#: Seconds the capture thread waits at most before it looks at the queue again.
IDLE_WAIT_S = 0.5


class JobQueue:
    """The plans, their order and their journal.

    Parameters
    ----------
    lock : threading.RLock
        The service's lock; :attr:`wake` is a condition on it.
    journal : Journal
        Where plan records and the pause go.
    settings : DaemonConfig
        ``queue_size``, ``history_size``, ``resume_attempts``.
    data_root : Path
        For the answers' relative paths and explicit outputs.
    reserved : tuple of Path
        Directories no output may be in.
    counters : metrics.Counters
        Counts accepted plans, refusals, sweep results and storage errors.
    stopping : threading.Event
        The daemon's stop.
    """

    def __init__(
        self,
        lock: threading.RLock,
        *,
        journal: Journal,
        settings: DaemonConfig,
        data_root: Path,
        reserved: tuple[Path, ...],
        counters: metrics.Counters,
        stopping: threading.Event,
    ):
        self._lock = lock
        self.wake = threading.Condition(lock)
        """Notified when the capture thread may have something to do."""
        self._journal = journal
        self.settings = settings
        self.data_root = data_root
        self.reserved = reserved
        self.counters = counters
        self._stopping = stopping
        self.events: Any = None
        """The :class:`~mpitof.daemon.events.EventHub` told of each state change (set by the service)."""
        self._jobs: dict[int, Job] = {}
        self._order: collections.deque[int] = collections.deque()
        self._next_id = 1
        self.paused = False
        self.pause_reason: str | None = None
        self._unjournaled: set[int] = set()
        """Accepted plans whose record is not on disk yet (not shown, not queued)."""
        self.current: Job | None = None
        """The job being captured."""
        self.current_stop: threading.Event | None = None
        """Set to stop the current attempt after the frame in flight."""

    # ------------------------------------------------------------------ lookups

    @property
    def depth(self) -> int:
        """Plans waiting to be captured."""
        return len(self._order)

    def claimed_paths(self) -> dict[Path, int]:
        """The output files that unfinished plans will write, with their plan's id."""
        with self._lock:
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

    def job(self, job_id: int) -> Job:
        """The plan ``job_id``; a 404 :class:`DaemonError` if unknown or forgotten."""
        with self._lock:
            job = self._jobs.get(int(job_id))
            if job is None or job.id in self._unjournaled:
                raise refuse(404, "not_found", f"no sweep {job_id} (unknown, or forgotten after [daemon] history_size)")
            return job

    def info(self, job_id: int) -> SweepInfo:
        """The API's view of plan ``job_id``."""
        with self._lock:
            return self.job(job_id).info(self.data_root)

    def listing(self, *, limit: int, state: str | None) -> SweepList:
        """The most recent ``limit`` plans (optionally only those in ``state``), oldest first."""
        with self._lock:
            jobs = [
                j for j in self._jobs.values()
                if (state is None or j.state == state) and j.id not in self._unjournaled
            ]
            chosen = jobs[-limit:] if limit else []
            return SweepList(sweeps=[j.info(self.data_root) for j in chosen], total=len(jobs))

    def status(self) -> QueueStatus:
        """The queue's part of the daemon status."""
        with self._lock:
            return QueueStatus(
                paused=self.paused,
                pause_reason=self.pause_reason,
                depth=len(self._order),
                capacity=self.settings.queue_size,
                current=self.current.id if self.current is not None else None,
            )

    # ------------------------------------------------------------------ accepting, cancelling

    def accept(self, plan: Plan, label: str | None, resume_run: Run | None) -> tuple[Job, int]:
        """Register a checked plan (not yet queued); return it and its journal ticket.

        Raises
        ------
        DaemonError
            429 (``queue_full``), or 409 (``exists``) if another plan claims its file.
        """
        with self._lock:
            if len(self._order) + len(self._unjournaled) >= self.settings.queue_size:
                self.counters.refused_queue_full += 1
                raise refuse(
                    429,
                    "queue_full",
                    f"the queue is full ({self.settings.queue_size} plans waiting); retry after a sweep finishes",
                )
            claimed = self.claimed_paths()
            wanted = resume_run.path if resume_run else explicit_output(self.data_root, plan, self.reserved)
            if wanted is not None and wanted in claimed:
                raise refuse(409, "exists", f"{wanted} is already claimed by queued plan {claimed[wanted]}")
            job = Job(id=self._next_id, plan=plan, label=label, submitted_time=time.time())
            self._next_id += 1
            if resume_run is not None:
                job.add_run(resume_run)
            # Known (its output is claimed) but not queued before it is on disk.
            self._jobs[job.id] = job
            self._unjournaled.add(job.id)
            return job, self.journal_job(job)

    def wait_accepted(self, job: Job, ticket: int) -> SweepInfo:
        """Wait until ``job`` is on disk, then queue it: accepted means a crash does not lose it.

        Raises
        ------
        DaemonError
            507 (``storage``) if the journal cannot be written; the plan is forgotten.
        """
        try:
            self._journal.wait(ticket)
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
                self._order.append(job.id)
                self.counters.submitted += 1
                self.wake.notify_all()
            return job.info(self.data_root)

    def cancel(self, job_id: int) -> tuple[SweepInfo, int]:
        """Cancel a plan: drop it from the queue, or stop its sweep after the frame in
        flight; return its view and the journal ticket.

        Raises
        ------
        DaemonError
            404 for an unknown id, 409 (``conflict``) if it has already ended.
        """
        with self._lock:
            job = self.job(job_id)
            if job.final:
                raise refuse(409, "conflict", f"sweep {job_id} has already ended ({job.state})")
            job.cancel_requested = True
            if job is self.current:
                if self.current_stop is not None:
                    self.current_stop.set()
            else:
                if job.id in self._order:
                    self._order.remove(job.id)
                jobstate.cancel_waiting(job)
                self._prune()
            return job.info(self.data_root), self.journal_job(job)

    # ------------------------------------------------------------------ pause

    def pause(self, reason: str = "paused by request") -> int:
        """Start no new sweep until :meth:`resume`; return the journal ticket (0: no change)."""
        with self._lock:
            if self.paused:
                return 0
            self.paused = True
            self.pause_reason = reason
            log_event("queue_paused", reason=reason)
            return self.journal_queue()

    def resume(self) -> int:
        """Start sweeps again; return the journal ticket (0: it was not paused)."""
        with self._lock:
            ticket = 0
            if self.paused:
                log_event("queue_resumed", after=self.pause_reason)
                self.paused = False
                self.pause_reason = None
                ticket = self.journal_queue()
            self.wake.notify_all()
            return ticket

    # ------------------------------------------------------------------ the capture thread's side

    def next_job(self) -> Job | None:
        """The next ready plan, now :attr:`current`; None after a short wait (paused,
        empty, not yet due, stopping)."""
        with self._lock:
            if self._stopping.is_set():
                return None
            wait_s = IDLE_WAIT_S
            if not self.paused and self._order:
                now = time.time()
                for job_id in self._order:
                    job = self._jobs[job_id]
                    if job.not_before is None or job.not_before <= now:
                        self._order.remove(job_id)
                        job.state = "capturing"
                        self.current = job
                        return job
                    wait_s = min(wait_s, job.not_before - now)
            self.wake.wait(max(0.01, wait_s))
            return None

    def arm(self, job: Job) -> threading.Event:
        """The stop event of the attempt about to start on :attr:`current`, already set
        if it is cancelled or the daemon stops.  ``request_stop`` sets the flag, then
        reads :attr:`current_stop`; this publishes it, then reads the flag."""
        with self._lock:
            stop = threading.Event()
            self.current_stop = stop
            if job.cancel_requested or self._stopping.is_set():
                stop.set()
            return stop

    def add_run(self, job: Job, path: Path) -> Run:
        """Start the next sweep of ``job``, into ``path``."""
        with self._lock:
            run = Run(number=job.runs_done + 1, path=path, frames_total=len(job.plan.frequency_index))
            job.add_run(run)
            return run

    def begin_attempt(self, job: Job, run: Run) -> int:
        """Journal that ``run`` is being captured; return the frames it has on disk."""
        with self._lock:
            on_disk = jobstate.begin_attempt(job, run)
            self.journal_job(job)
            return on_disk

    def end_attempt(
        self,
        job: Job,
        run: Run | None,
        outcome: str,
        message: str | None,
        on_disk: int,
        *,
        hand_off: Callable[[Job, Run], None],
    ) -> jobstate.Step:
        """Apply :func:`jobstate.end_attempt` and journal the result; a completed file
        that is to be decomposed goes to ``hand_off`` (under the lock)."""
        with self._lock:
            self.current = None
            self.current_stop = None
            step = jobstate.end_attempt(
                job, run, outcome, message, on_disk,
                stopping=self._stopping.is_set(), resume_attempts=self.settings.resume_attempts,
            )
            if step.sweep_result is not None:
                self.counters.bump("sweeps", step.sweep_result)
            if step.solve:
                assert run is not None
                hand_off(job, run)
            if step.pause_reason is not None:
                self.counters.storage_errors += 1
                self.paused = True
                self.pause_reason = step.pause_reason
                self.journal_queue()
            if step.requeue == "back":
                self._order.append(job.id)
            elif step.requeue == "front":
                self._order.appendleft(job.id)
            if job.final:
                self._prune()
            self.journal_job(job)
            self.wake.notify_all()
            return step

    # ------------------------------------------------------------------ journal

    def journal_job(self, job: Job) -> int:
        """Queue the job's record for the journal; return the ticket to wait on."""
        with self._lock:
            if self.events is not None:  # every state change is journaled, so told from here
                self.events.publish("sweep", _job_event(job))
            try:
                ticket = self._journal.append(job.record())
            except StorageError as exc:  # only before the journal's thread runs
                log_event("journal_write_failed", level=40, job=job.id, error=str(exc))
                return 0
            if self._journal.lines > 4 * len(self._jobs) + 1_000:
                self.compact_journal()
            return ticket

    def journal_queue(self) -> int:
        """Queue the queue's pause state for the journal; return the ticket."""
        with self._lock:
            if self.events is not None:
                self.events.publish("queue", {"paused": self.paused, "pause_reason": self.pause_reason})
            try:
                return self._journal.append(self._queue_record())
            except StorageError as exc:  # only before the journal's thread runs
                log_event("journal_write_failed", level=40, error=str(exc))
                return 0

    def durable(self, ticket: int, done: str) -> None:
        """Wait (without the lock) for ``ticket``; a change that did not reach the
        journal is a 507 :class:`DaemonError` saying ``done`` nonetheless."""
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

    def compact_journal(self) -> None:
        """Rewrite the journal with one record per known plan and the pause."""
        with self._lock:
            try:
                records = [job.record() for job in self._jobs.values() if job.id not in self._unjournaled]
                self._journal.compact([*records, self._queue_record()])
            except StorageError as exc:
                log_event("journal_write_failed", level=40, error=str(exc))

    def restore(self, found: Recovered) -> None:
        """Take over the plans rebuilt from the journal at start-up."""
        with self._lock:
            self._jobs = found.jobs
            self._order.extend(found.queue)
            self._next_id = found.next_id
            restored = self._journal.queue_record
            if restored is not None and restored["paused"]:
                self.paused = True
                self.pause_reason = restored.get("reason") or "paused by request"
            for result, count in found.sweeps.items():
                self.counters.sweeps[result] = self.counters.sweeps.get(result, 0) + count
            self._prune()
            self.compact_journal()

    def _queue_record(self) -> dict[str, Any]:
        return {"kind": QUEUE_RECORD, "paused": self.paused, "reason": self.pause_reason}

    def _prune(self) -> None:
        """Forget the oldest finished plans beyond ``history_size``."""
        finished = [j.id for j in self._jobs.values() if j.final]
        extra = len(finished) - self.settings.history_size
        for job_id in finished[: max(0, extra)]:
            del self._jobs[job_id]


def _job_event(job: Job) -> dict[str, Any]:
    """The ``sweep`` event of the event stream: the plan's state and its latest run's."""
    data: dict[str, Any] = {"id": job.id, "state": job.state, "label": job.label}
    if job.runs:
        run = job.runs[-1]
        data.update(
            run=run.number, run_state=run.state, path=str(run.path), frames_done=run.frames_done,
            frames_total=run.frames_total, solve=run.solve_state(job.plan.solve),
        )
    return data
