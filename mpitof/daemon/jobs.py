"""The daemon's record of a sweep plan (a *job*) and of each of its sweeps (*runs*).

A job is what a client submits: one sweep, N repetitions, or continuous repetition.
Each repetition is a run that writes one file.  These objects are mutated only by
the service, under its lock; :meth:`Job.record` / :meth:`Job.from_record` turn them
into the JSON that the journal keeps, and :meth:`Job.info` into the API's model.
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
from pathlib import Path
from typing import Any

from mpitof.daemon.models import ResolvedPlan, RunInfo, SolveInfo, SweepInfo
from mpitof.daemon.security import relative_to_root

#: Job states in which the job is finished for good.
FINAL_STATES = ("done", "cancelled", "failed", "interrupted")
#: Runs kept per job (a continuous plan keeps only its most recent ones).
MAX_RUNS_KEPT = 50


def iso(t: float | None) -> str | None:
    """Unix time -> ISO 8601 with the local UTC offset (None stays None)."""
    if t is None:
        return None
    return _dt.datetime.fromtimestamp(t, _dt.timezone.utc).astimezone().isoformat(timespec="milliseconds")


#: A validated plan with every default filled in (the API's own model, so the
#: journal, the queue and the answers share one definition).
Plan = ResolvedPlan


@dataclasses.dataclass
class Solve:
    """The decomposition of one run."""

    state: str = "off"
    time_s: float | None = None
    summary: list[str] = dataclasses.field(default_factory=list)
    error: str | None = None


@dataclasses.dataclass
class Run:
    """One sweep of a job: one file."""

    number: int
    path: Path
    frames_total: int
    state: str = "pending"
    frames_done: int = 0
    frequency_index: int | None = None
    frequency_hz: float | None = None
    started_time: float | None = None
    finished_time: float | None = None
    capture_time_s: float = 0.0
    frames_captured: int = 0
    attempts: int = 0
    error: str | None = None
    solve: Solve = dataclasses.field(default_factory=Solve)
    finished_reason: str | None = None
    """Why an adaptive sweep ended."""
    stages: int | None = None
    """Stages an adaptive sweep has captured."""
    needs_resume: bool = False
    """The file exists with some frames: the next attempt resumes it."""
    stalled_attempts: int = dataclasses.field(default=0, compare=False)
    """Device errors in a row without a new frame (not journaled)."""
    detach: bool = dataclasses.field(default=False, compare=False)
    """A failed write left this process holding a broken HDF5 handle on the file:
    copy it to a new inode before resuming (not journaled)."""

    def record(self) -> dict[str, Any]:
        data = dataclasses.asdict(self)
        data["path"] = str(self.path)
        data.pop("stalled_attempts")
        data.pop("detach")
        return data

    @classmethod
    def from_record(cls, data: dict[str, Any]) -> Run:
        data = dict(data)
        data["path"] = Path(data["path"])
        data["solve"] = Solve(**data.get("solve", {}))
        return cls(**data)

    def solve_state(self, planned: bool) -> str:
        """The decomposition's state as the API shows it.

        A run of a plan that decomposes its sweeps is ``planned`` until it is
        complete (its own state then moves on to ``pending``), and ``skipped`` if
        it ended incomplete; ``off`` is left for plans that do not decompose.
        """
        if self.solve.state != "off" or not planned:
            return self.solve.state
        return "planned" if self.state in ("pending", "capturing") else "skipped"

    def info(self, data_root: Path, *, solve_planned: bool = False) -> RunInfo:
        fields = {**dataclasses.asdict(self.solve), "state": self.solve_state(solve_planned)}
        solve = SolveInfo(**fields)  # type: ignore[arg-type]
        return RunInfo(
            number=self.number,
            path=str(self.path),
            relative_path=relative_to_root(data_root, self.path),
            state=self.state,  # type: ignore[arg-type]
            frames_done=self.frames_done,
            frames_total=self.frames_total,
            frequency_index=self.frequency_index,
            frequency_hz=self.frequency_hz,
            started_time=iso(self.started_time),
            finished_time=iso(self.finished_time),
            capture_time_s=round(self.capture_time_s, 6) if self.attempts else None,
            frames_captured=self.frames_captured,
            attempts=self.attempts,
            error=self.error,
            finished_reason=self.finished_reason,
            stages=self.stages,
            solve=solve,
        )


@dataclasses.dataclass
class Job:
    """A submitted sweep plan."""

    id: int
    plan: Plan
    label: str | None
    submitted_time: float
    state: str = "queued"
    finished_time: float | None = None
    not_before: float | None = None
    """Unix time before which the next run must not start."""
    runs: list[Run] = dataclasses.field(default_factory=list)
    runs_done: int = 0
    error: str | None = None
    failure: str | None = None
    """Why it failed: ``device``, ``plan`` or ``error``."""
    cancel_requested: bool = False

    @property
    def final(self) -> bool:
        """Whether the job has ended for good."""
        return self.state in FINAL_STATES

    @property
    def current_run(self) -> Run | None:
        """The run being captured, or waiting to be resumed."""
        if self.runs and self.runs[-1].state in ("pending", "capturing"):
            return self.runs[-1]
        return None

    @property
    def more_runs(self) -> bool:
        """Whether another repetition is due after the current one."""
        return self.plan.repeat is None or self.runs_done < self.plan.repeat

    def add_run(self, run: Run) -> None:
        self.runs.append(run)
        if len(self.runs) > MAX_RUNS_KEPT:
            del self.runs[: len(self.runs) - MAX_RUNS_KEPT]

    def record(self) -> dict[str, Any]:
        """The JSON-able form the journal keeps."""
        return {
            "id": self.id,
            "plan": self.plan.model_dump(),
            "label": self.label,
            "submitted_time": self.submitted_time,
            "state": self.state,
            "finished_time": self.finished_time,
            "not_before": self.not_before,
            "runs": [r.record() for r in self.runs],
            "runs_done": self.runs_done,
            "error": self.error,
            "failure": self.failure,
            "cancel_requested": self.cancel_requested,
        }

    @classmethod
    def from_record(cls, data: dict[str, Any]) -> Job:
        return cls(
            id=int(data["id"]),
            plan=Plan.model_validate(data["plan"]),
            label=data.get("label"),
            submitted_time=float(data["submitted_time"]),
            state=str(data.get("state", "queued")),
            finished_time=data.get("finished_time"),
            not_before=data.get("not_before"),
            runs=[Run.from_record(r) for r in data.get("runs", [])],
            runs_done=int(data.get("runs_done", 0)),
            error=data.get("error"),
            failure=data.get("failure"),
            cancel_requested=bool(data.get("cancel_requested", False)),
        )

    def info(self, data_root: Path) -> SweepInfo:
        """The API's view of the job."""
        return SweepInfo(
            id=self.id,
            state=self.state,  # type: ignore[arg-type]
            label=self.label,
            plan=self.plan,
            submitted_time=iso(self.submitted_time) or "",
            finished_time=iso(self.finished_time),
            next_start_time=iso(self.not_before) if self.state == "waiting" else None,
            runs_done=self.runs_done,
            runs=[r.info(data_root, solve_planned=self.plan.solve) for r in self.runs],
            error=self.error,
            failure=self.failure,  # type: ignore[arg-type]
        )
