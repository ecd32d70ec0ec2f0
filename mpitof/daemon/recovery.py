"""Start-up after a stop or a crash: rebuild the plans from the journal, and resume or
report the sweeps that were interrupted, as ``[daemon] resume_incomplete`` says.

* A plan whose sweep had started: its file is looked at.  Complete (the crash came
  after the last frame): the sweep counts as done.  Incomplete: with ``resume`` the
  plan goes first in the queue and the file is finished at its missing
  frequencies; with ``report`` the sweep is marked ``incomplete`` and listed in the
  status with the command that finishes it, and the plan moves on.  No file (the
  crash came before it was created): the sweep starts afresh.
* Queued plans are queued again, in their order; nothing accepted is lost.
* Completed sweeps whose decomposition had not finished are decomposed again.
* Sweep files under the data root that are not complete and that the journal does
  not know of are reported too.
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path
from typing import Any

from mpitof.daemon.jobs import Job, Run, Solve
from mpitof.daemon.jobstate import finish as _finish
from mpitof.daemon.logs import log_event
from mpitof.daemon.models import IncompleteFile
from mpitof.daemon.plans import file_status
from mpitof.daemon.state import scan_incomplete


@dataclasses.dataclass
class Recovered:
    """What the service starts from."""

    jobs: dict[int, Job] = dataclasses.field(default_factory=dict)
    """Every plan of the journal, by id."""
    queue: list[int] = dataclasses.field(default_factory=list)
    """Plans to capture, in order (resumed sweeps first)."""
    solves: list[tuple[Job, Run]] = dataclasses.field(default_factory=list)
    """Completed sweeps still to decompose."""
    incomplete: list[IncompleteFile] = dataclasses.field(default_factory=list)
    """Incomplete files found, and what is done about each."""
    sweeps: dict[str, int] = dataclasses.field(default_factory=dict)
    """Sweeps that ended during recovery, by result (for the counters)."""
    next_id: int = 1
    """The id of the next plan."""
    changed: list[Job] = dataclasses.field(default_factory=list)
    """Plans whose record changed (to journal)."""

    def _count(self, result: str) -> None:
        self.sweeps[result] = self.sweeps.get(result, 0) + 1


def recover(
    records: dict[int, dict[str, Any]], *, policy: str, data_root: Path, state_directory: Path
) -> Recovered:
    """Rebuild the service's state from the journal's records and the data root.

    Parameters
    ----------
    records : dict
        The last record of each plan (:meth:`Journal.load <mpitof.daemon.state.Journal.load>`).
    policy : {"resume", "report"}
        ``[daemon] resume_incomplete``.
    data_root, state_directory : Path
        Scanned for incomplete files (the state directory is skipped).
    """
    out = Recovered()
    resumed: list[int] = []
    queued: list[int] = []
    known: set[Path] = set()
    for job_id in sorted(records):
        try:
            job = Job.from_record(records[job_id])
        except (KeyError, TypeError, ValueError) as exc:
            log_event("journal_record_skipped", level=30, job=job_id, error=str(exc))
            continue
        out.next_id = max(out.next_id, job.id + 1)
        out.jobs[job.id] = job
        known.update(r.path for r in job.runs)
        for run in job.runs:
            if run.state == "complete" and run.solve.state in ("pending", "running", "interrupted"):
                if run.path.exists():
                    run.solve.state = "pending"
                    out.solves.append((job, run))
                else:
                    run.solve = Solve(state="failed", error="the file vanished before it was decomposed")
        if job.final:
            continue
        out.changed.append(job)
        placed = _recover_job(job, policy, out)
        if placed == "resumed":
            resumed.append(job.id)
        elif placed == "queued":
            queued.append(job.id)
    out.queue = resumed + queued
    for path, status, missing in scan_incomplete(data_root, skip=state_directory):
        if path not in known:
            out.incomplete.append(
                IncompleteFile(
                    path=str(path), status=status, missing=missing, job=None, action="reported",
                    hint=f"mpitof capture --resume {path}",
                )
            )
    return out


def _recover_job(job: Job, policy: str, out: Recovered) -> str:
    """Decide about one unfinished plan; return ``resumed``, ``queued`` or ``ended``."""
    run = job.current_run
    if job.cancel_requested:
        if run is not None:
            run.state = "aborted"
        _finish(job, "cancelled", "cancelled by request")
        return "ended"
    if run is not None and (run.attempts > 0 or run.needs_resume):
        found = file_status(run.path)
        if found is None and run.path.is_file() and run.path.stat().st_size:
            # There but unreadable: left as it is (the data root's scan logs it).
            run.state, run.finished_time = "failed", time.time()
            run.error = f"{run.path} is truncated or damaged (mpitof inspect {run.path} says why)"
            job.runs_done += 1
            out._count("failed")
            if not job.more_runs:
                _finish(job, "failed", run.error)
                return "ended"
        elif found is None:  # the file was never created: start the sweep afresh
            run.needs_resume = False
            run.frames_done = 0
        elif found[0] == "complete":  # the crash came after the last frame
            run.state, run.frames_done, run.needs_resume = "complete", found[1], False
            run.finished_time = time.time()
            job.runs_done += 1
            out._count("complete")
            if job.plan.solve:
                run.solve.state = "pending"
                out.solves.append((job, run))
            if not job.more_runs:
                _finish(job, "done")
                return "ended"
        else:
            status, captured, planned = found
            run.frames_done = captured
            hint = f"mpitof capture --resume {run.path}"
            action = "resumed" if policy == "resume" else "reported"
            out.incomplete.append(
                IncompleteFile(
                    path=str(run.path), status=status, missing=planned - captured, job=job.id, action=action, hint=hint
                )
            )
            if policy == "resume":
                run.needs_resume, run.state, job.error, job.state = True, "pending", None, "queued"
                return "resumed"
            run.state = "incomplete"
            run.finished_time = time.time()
            run.error = f"interrupted; left as it is ([daemon] resume_incomplete = report): {hint}"
            job.runs_done += 1
            out._count("incomplete")
            if not job.more_runs:
                _finish(job, "interrupted", run.error)
                return "ended"
    job.state = "waiting" if job.not_before and job.not_before > time.time() else "queued"
    return "queued"
