"""The state machine of one job: how a plan and its current sweep (run) move on
when a capture attempt starts and when it ends.

A job is ``queued`` (or ``waiting`` for its interval) until the capture thread
takes it; it is then ``capturing``; an attempt ends in one of the outcomes below
and the job goes back to the queue (at its head after a device or storage error,
at its tail for its next repetition), is held for the next start (the daemon
stops), or ends for good (``done``, ``cancelled``, ``failed``).  Each run is
``pending`` -> ``capturing`` -> ``complete`` / ``aborted`` / ``failed``.

These functions only change the :class:`~mpitof.daemon.jobs.Job` and
:class:`~mpitof.daemon.jobs.Run` they are given and say what the queue has to do
(:class:`Step`); the caller holds the service's lock and applies the step
(:class:`~mpitof.daemon.jobqueue.JobQueue`).  They do no I/O except asking
whether the run's file exists.
"""

from __future__ import annotations

import dataclasses
import time

from mpitof.daemon.jobs import Job, Run

#: How a capture attempt can end.
OUTCOMES = ("complete", "interrupted", "device", "storage", "refused", "failed")
#: The job's error when it is cancelled.
CANCELLED = "cancelled by request"


@dataclasses.dataclass(frozen=True)
class Step:
    """What the queue does with a job after an attempt ended."""

    requeue: str | None = None
    """``"back"`` (its next repetition), ``"front"`` (try the same sweep again) or None."""
    solve: bool = False
    """Hand the run's completed file to the solver."""
    pause_reason: str | None = None
    """Pause the queue with this reason (a storage error)."""
    sweep_result: str | None = None
    """The ``sweeps`` counter to bump (``complete``, ``aborted``, ``failed``)."""


def finish(job: Job, state: str, error: str | None = None) -> None:
    """End ``job`` for good in ``state`` (one of the final states)."""
    job.state = state
    job.finished_time = time.time()
    if error is not None:
        job.error = error


def hold_for_restart(job: Job) -> None:
    """The daemon stops during ``job``: the journal keeps it queued, and the next
    start resumes or reports its sweep as ``[daemon] resume_incomplete`` says."""
    job.state = "queued"
    job.error = "interrupted by the daemon's stop; resumed or reported at the next start"


def cancel_waiting(job: Job) -> None:
    """Cancel a job that is not being captured: its pending sweep ends too."""
    job.cancel_requested = True
    run = job.current_run
    if run is not None:
        run.state = "aborted" if run.needs_resume else "failed"
        run.error = "cancelled"
        run.finished_time = time.time()
    finish(job, "cancelled", CANCELLED)


def begin_attempt(job: Job, run: Run) -> int:
    """Mark ``run`` as being captured; return the frames it already has on disk."""
    run.state = "capturing"
    run.attempts += 1
    if run.started_time is None:
        run.started_time = time.time()
    on_disk = run.frames_done if run.needs_resume else 0
    run.frames_done = on_disk
    return on_disk


def end_attempt(
    job: Job,
    run: Run | None,
    outcome: str,
    message: str | None,
    on_disk: int,
    *,
    stopping: bool,
    resume_attempts: int,
) -> Step:
    """Move ``job`` (and ``run``, None if no sweep was started) on after an attempt.

    Parameters
    ----------
    outcome : str
        One of :data:`OUTCOMES`: ``complete``; ``interrupted`` (a stop or a cancel
        after the frame in flight); ``device`` (the camera failed); ``storage``
        (the disk failed); ``refused`` (the plan cannot run: its path, its board,
        its settings); ``failed`` (any other error).
    message : str or None
        The error, for the run and the job.
    on_disk : int
        Frames the run had when the attempt began (a device error that added none
        counts towards ``resume_attempts``).
    stopping : bool
        Whether the daemon is stopping (the job is then held for the next start).
    resume_attempts : int
        ``[daemon] resume_attempts``.
    """
    if outcome not in OUTCOMES:
        raise ValueError(f"unknown outcome {outcome!r}")
    now = time.time()
    if run is not None and outcome != "complete":
        run.error = message
    if outcome == "complete":
        assert run is not None
        run.state, run.finished_time, run.needs_resume, run.error = "complete", now, False, None
        run.frames_done = run.frames_total
        job.runs_done += 1
        solve = job.plan.solve
        if solve:
            run.solve.state = "pending"
        if job.cancel_requested:
            finish(job, "cancelled", CANCELLED)
            return Step(solve=solve, sweep_result="complete")
        if job.more_runs:
            start = run.started_time or now
            job.not_before = start + job.plan.interval_s if job.plan.interval_s > 0 else None
            job.state = "waiting" if job.not_before and job.not_before > now else "queued"
            return Step(requeue="back", solve=solve, sweep_result="complete")
        finish(job, "done")
        return Step(solve=solve, sweep_result="complete")
    if outcome == "interrupted":
        assert run is not None
        run.needs_resume = run.path.exists()
        if job.cancel_requested:
            run.state, run.finished_time = "aborted", now
            job.runs_done += 1
            finish(job, "cancelled", CANCELLED)
        else:
            run.state = "pending"
            hold_for_restart(job)
        return Step(sweep_result="aborted")
    if outcome == "device":
        if run is not None:
            run.needs_resume = run.path.exists()
            run.stalled_attempts = 0 if run.frames_done > on_disk else run.stalled_attempts + 1
        if stopping:
            if run is not None:
                run.state = "pending"
            hold_for_restart(job)
            return Step()
        if run is not None and run.stalled_attempts >= resume_attempts:
            run.state, run.finished_time = "failed", now
            job.runs_done += 1
            job.failure = "device"
            finish(job, "failed", f"{run.stalled_attempts} device errors in a row without a new frame: {message}")
            return Step(sweep_result="failed")
        if job.cancel_requested:
            if run is not None:
                run.state = "aborted"
            finish(job, "cancelled", CANCELLED)
            return Step()
        if run is not None:
            run.state = "pending"
        job.state = "queued"
        return Step(requeue="front")
    if outcome == "storage":
        if run is not None:
            # Do not open the file here: this process still holds the writer's
            # broken handle on it (see mpitof.daemon.writer).
            run.needs_resume = run.detach = run.path.exists()
            run.state = "pending"
        reason = f"storage error: {message}"
        if stopping:
            hold_for_restart(job)
            return Step(pause_reason=reason)
        job.state = "queued"
        return Step(requeue="front", pause_reason=reason)
    # refused, failed
    job.failure = "plan" if outcome == "refused" else "error"
    result = None
    if run is not None:
        run.state, run.finished_time = "failed", now
        job.runs_done += 1
        result = "failed"
    finish(job, "failed", message)
    return Step(sweep_result=result)
