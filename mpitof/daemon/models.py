"""Request and response bodies of the control API (pydantic, ``extra="forbid"``).

The OpenAPI document (``GET /openapi.json``) is generated from these models, so
their field docstrings are the API's reference.
"""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from mpitof.config import frequency_spec_text
from mpitof.constants import MAX_FREQUENCY_INDEX, MAX_INTEGRATION_TIME_US


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", use_attribute_docstrings=True)


# --------------------------------------------------------------------------- requests


class AdaptiveRequest(_Model):
    """Capture only the frequencies the scene needs (``docs/adaptive.md``): in stages,
    until every pixel's path count is settled and its depths meet the target, or a
    budget is spent.  Unset fields take the daemon's ``[adaptive]`` configuration.

    The plan's ``frequencies`` are the candidates it may capture, each at most once.
    A sweep whose budget runs out ends ``complete``, with the reason in its run's
    ``finished_reason``.
    """

    model_config = ConfigDict(extra="forbid", use_attribute_docstrings=True, strict=True)

    target_depth_std_m: float | None = Field(None, gt=0, le=10.0)
    """The one-sigma depth uncertainty every settled pixel must reach, metres."""
    max_frames: int | None = Field(None, ge=1, le=MAX_FREQUENCY_INDEX * 4)
    """The most frames one sweep may capture."""
    max_time_s: float | None = Field(None, gt=0, le=86_400.0)
    """The most capture time one sweep may spend, seconds."""



class SweepRequest(_Model):
    """A sweep plan to queue: one sweep, N repetitions, or continuous repetition.

    Unset fields take the daemon's configuration (``[sweep]``, ``[solver]``).  Types
    are strict: ``true`` is not a number, ``"yes"`` or ``1`` is not a boolean, ``2.0``
    is not a count.
    """

    model_config = ConfigDict(extra="forbid", use_attribute_docstrings=True, strict=True)

    frequencies: str | None = Field(None, max_length=2_000, examples=["77", "3:40", "1,2,5,9"])
    """Frequency indices n (f = n*f0): a count N (1..N), a range ``3:40`` or a list ``1,2,5,9``."""
    integration_time_us: float | None = Field(None, gt=0, le=MAX_INTEGRATION_TIME_US)
    """Integration time per frame, microseconds (checked against the board's limits)."""
    auto_exposure: bool | None = None
    """Choose the integration time from a short pre-exposure before each sweep (default:
    ``[sweep] integration_time_us = "auto"``, unless ``integration_time_us`` is given)."""
    roi: str | None = Field(None, max_length=100, examples=["40:120,30:90"])
    """Read out only this window of the sensor, ``x0:x1,y0:y1`` in sensor pixels,
    half-open (protocol 1.2 boards; default: ``[sweep] roi``, else the whole sensor)."""
    output: str | None = Field(None, max_length=1_024, examples=["run1.h5", "night/"])
    """Sweep file relative to the data root, or a directory ending in ``/`` for
    auto-numbered files; unset: auto-numbered in the data root."""
    repeat: int = Field(1, ge=1, le=1_000_000)
    """Number of sweeps of this plan (one file each)."""
    continuous: bool = False
    """Repeat until cancelled (``repeat`` must then be 1)."""
    interval_s: float = Field(0.0, ge=0.0, le=86_400.0)
    """Time between the starts of consecutive repetitions, seconds (0: back to back)."""
    solve: bool | None = None
    """Decompose each completed sweep (default: ``[solver] enabled``)."""
    max_components: int | None = Field(None, ge=1, le=8)
    """Most paths K per pixel (default: ``[solver] max_components``)."""
    method: Literal["auto", "omp"] | None = None
    """Decomposition method (default: ``[solver] method``)."""
    resume: str | None = Field(None, max_length=1_024)
    """Instead of a new sweep: finish this incomplete or aborted file (relative to the
    data root), capturing only its missing frequencies."""
    label: str | None = Field(None, max_length=200)
    """Free text shown in listings."""
    adaptive: AdaptiveRequest | None = None
    """Capture adaptively: ``frequencies`` are then the candidates (``{}``: the
    configured target and budgets)."""

    @field_validator("frequencies", mode="before")
    @classmethod
    def _accept_ints(cls, value: Any) -> Any:
        return frequency_spec_text(value, max_items=MAX_FREQUENCY_INDEX * 4)

    @model_validator(mode="after")
    def _consistent(self) -> SweepRequest:
        if self.continuous and self.repeat != 1:
            raise ValueError("give either continuous=true or repeat=N, not both")
        if self.resume is not None:
            clash = [
                name
                for name in ("frequencies", "integration_time_us", "auto_exposure", "roi", "output", "adaptive")
                if getattr(self, name) is not None
            ]
            if clash or self.repeat != 1 or self.continuous:
                raise ValueError(
                    "resume finishes an existing file with its own plan; do not combine it with "
                    + ", ".join(clash or ["repeat/continuous"])
                )
        if self.auto_exposure and self.integration_time_us is not None:
            raise ValueError("give either integration_time_us or auto_exposure=true, not both")
        many = self.continuous or self.repeat > 1
        if many and self.output is not None and not self.output.endswith("/"):
            raise ValueError(
                "a repeated plan writes one file per sweep: give output as a directory ending in '/', or leave it unset"
            )
        return self


# --------------------------------------------------------------------------- responses


class ErrorDetail(_Model):
    """Why a request was refused."""

    code: str
    """Machine-readable reason: ``malformed_json``, ``bad_request``, ``invalid_request``,
    ``invalid_plan``, ``path_refused``, ``exists``, ``queue_full``, ``body_too_large``,
    ``unsupported_media_type``, ``forbidden``, ``unauthorized``, ``not_found``,
    ``method_not_allowed``, ``conflict``, ``request_timeout``, ``busy``, ``stopping``,
    ``storage``, ``internal`` (``docs/daemon.md`` says when each is sent)."""
    message: str
    """One line for a person."""
    details: list[dict[str, Any]] | None = None
    """Per-field problems of a request body that failed validation."""


class ErrorBody(_Model):
    """The body of every error response."""

    error: ErrorDetail


class AdaptivePlan(_Model):
    """An adaptive plan's settings, with the configuration's defaults filled in."""

    target_depth_std_m: float
    """The depth target, metres."""
    max_frames: int | None = None
    """Frame budget per sweep; null: none."""
    max_time_s: float | None = None
    """Time budget per sweep, seconds; null: none."""


class ResolvedPlan(_Model):
    """A sweep plan with every default filled in."""

    frequencies: str
    """The frequency specification, as given or from the configuration."""
    frequency_index: list[int]
    """Indices n to capture, in order."""
    integration_time_us: float
    """Planned integration time, microseconds (with ``auto_exposure``, each sweep's
    pre-exposure chooses its own; its file records it)."""
    auto_exposure: bool = False
    """The integration time is chosen by a short pre-exposure before each sweep."""
    roi: list[int] | None = None
    """The readout window ``[x0, x1, y0, y1]``; null: the whole sensor."""
    repeat: int | None
    """Number of sweeps; null when continuous."""
    interval_s: float
    """Time between starts of consecutive sweeps, seconds."""
    solve: bool
    """Whether each completed sweep is decomposed."""
    max_components: int
    """Most paths per pixel."""
    method: str
    """Decomposition method."""
    output: str | None
    """Requested file or directory (relative to the data root); null: auto-numbered."""
    resume: str | None = None
    """The file this plan finishes, for a resume plan."""
    adaptive: AdaptivePlan | None = None
    """For an adaptive plan: its target and budgets (``frequency_index`` are its candidates)."""


class SolveInfo(_Model):
    """The decomposition of one sweep."""

    state: Literal["off", "planned", "skipped", "pending", "running", "done", "failed", "interrupted"]
    """``off``: not requested; ``planned``: the sweep is decomposed once it is complete;
    ``skipped``: it was requested, but the sweep ended incomplete; ``pending``: waiting
    for the worker; ``interrupted``: the daemon stopped meanwhile (retried at the next
    start)."""
    time_s: float | None = None
    """Wall time in the worker, seconds."""
    summary: list[str] = Field(default_factory=list)
    """The summary lines ``mpitof capture`` prints (depth of each component)."""
    error: str | None = None
    """Why it failed."""


class RunInfo(_Model):
    """One sweep of a plan: one file."""

    number: int
    """1 for the first sweep of the plan."""
    path: str
    """Absolute path of the sweep file."""
    relative_path: str
    """Path relative to the data root."""
    state: Literal["pending", "capturing", "complete", "aborted", "failed", "incomplete"]
    """``incomplete``: stopped part-way and left for ``mpitof capture --resume`` (policy ``report``)."""
    frames_done: int
    """Frames of this sweep on disk."""
    frames_total: int
    """Frames the sweep plans (for an adaptive sweep: its candidates until it ends,
    then the frames it captured)."""
    frequency_index: int | None = None
    """Index n of the last frame captured."""
    frequency_hz: float | None = None
    """Read-back frequency of the last frame captured, Hz."""
    started_time: str | None = None
    """When the capture started (ISO 8601)."""
    finished_time: str | None = None
    """When the capture ended (ISO 8601)."""
    capture_time_s: float | None = None
    """Capture wall time of this sweep, seconds (summed over resumes)."""
    frames_captured: int = 0
    """Frames this daemon captured for this sweep during capture_time_s (a count; with
    capture_time_s, a frame rate)."""
    attempts: int = 0
    """Capture attempts (more than 1 after device errors, a full disk or a restart)."""
    error: str | None = None
    """The last error seen by this sweep."""
    finished_reason: str | None = None
    """For an adaptive sweep that ended: why (every pixel met the target, or which
    budget was spent)."""
    stages: int | None = None
    """For an adaptive sweep: stages captured so far."""
    solve: SolveInfo
    """Its decomposition."""


class SweepInfo(_Model):
    """A queued, running or finished sweep plan."""

    id: int
    """Identifier, counting up from 1 over the daemon's life (kept across restarts)."""
    state: Literal["queued", "waiting", "capturing", "done", "cancelled", "failed", "interrupted"]
    """``waiting``: between repetitions; ``done``: every sweep captured (decompositions
    may still run); ``interrupted``: the daemon stopped during it."""
    label: str | None
    """The request's label."""
    plan: ResolvedPlan
    """What is captured."""
    submitted_time: str
    """When the plan was accepted (ISO 8601)."""
    finished_time: str | None = None
    """When it ended (ISO 8601)."""
    next_start_time: str | None = None
    """When the next repetition may start (ISO 8601), while waiting."""
    runs_done: int
    """Sweeps of the plan finished so far."""
    runs: list[RunInfo]
    """Its sweeps, oldest first (the most recent ones for a long continuous plan)."""
    error: str | None = None
    """Why it failed, or how it was stopped."""
    failure: Literal["device", "plan", "error"] | None = None
    """For a failed plan: the device kept failing, the board refused the plan, or another error."""


class SweepList(_Model):
    """A page of sweep plans."""

    sweeps: list[SweepInfo]
    """Oldest first."""
    total: int
    """Plans the daemon knows of (finished ones beyond ``[daemon] history_size`` are forgotten)."""


class QueueStatus(_Model):
    """The queue."""

    paused: bool
    """True while no new sweep starts."""
    pause_reason: str | None = None
    """``paused by request``, or the storage error that paused it."""
    depth: int
    """Plans waiting (queued or between repetitions)."""
    capacity: int
    """Most plans that may be queued (``[daemon] queue_size``)."""
    current: int | None = None
    """The plan being captured."""


class DeviceStatus(_Model):
    """The device the daemon owns."""

    url: str
    """Its URL."""
    connected: bool
    """True while the device is open."""
    source: str | None = None
    """``emulator`` or ``hardware``."""
    serial_number: str | None = None
    """The board's serial number."""
    firmware_version: str | None = None
    """The board's firmware version."""
    max_frequency_index: int | None = None
    """The board's highest frequency index."""
    min_integration_time_us: float | None = None
    """The board's shortest integration time."""
    max_integration_time_us: float | None = None
    """The board's longest integration time."""
    width: int | None = None
    """The board's frame width, pixels."""
    height: int | None = None
    """The board's frame height, pixels."""
    roi: list[int] | None = None
    """The readout window ``[x0, x1, y0, y1]`` a plan without its own ``roi`` gets
    (``[sweep] roi``); null: the whole sensor."""
    error: str | None = None
    """The last device error."""
    reopens: int = 0
    """Times the daemon re-opened the device after losing it."""


class SolverStatus(_Model):
    """The solver worker process."""

    worker_pid: int | None
    """Pid of the worker process."""
    backlog: int
    """Completed sweeps waiting for or in the solver."""
    running: str | None = None
    """The file being decomposed."""
    done: int
    """Decompositions finished."""
    failed: int
    """Decompositions that failed."""
    seconds_total: float
    """Wall time spent decomposing, seconds."""


class IncompleteFile(_Model):
    """A sweep file left in progress or aborted, found at start-up."""

    path: str
    """Absolute path."""
    status: str
    """Its ``/entry@status``."""
    missing: int
    """Planned frequencies not on disk."""
    job: int | None = None
    """The plan it belongs to, when the journal knows it."""
    action: Literal["resumed", "reported"]
    """What the daemon does about it (``[daemon] resume_incomplete``)."""
    hint: str
    """How to finish it by hand."""


class DaemonStatus(_Model):
    """``GET /v1/status``."""

    version: str
    """mpitof version."""
    pid: int
    """The daemon's pid."""
    uptime_s: float
    """Seconds since start."""
    state: Literal["running", "stopping"]
    """``stopping`` after SIGTERM."""
    socket: str
    """Path of the control socket."""
    data_root: str
    """Where sweep files are written."""
    device: DeviceStatus
    queue: QueueStatus
    solver: SolverStatus
    driver: dict[str, int]
    """The driver's counters, summed over every camera session."""
    frames_total: int
    """Frames captured since start."""
    sweeps_total: dict[str, int]
    """Sweeps finished since start, by result."""
    incomplete: list[IncompleteFile]
    """Incomplete sweep files found at start-up."""


class Ping(_Model):
    """``GET /v1/ping``: who answers on this socket."""

    ok: bool
    version: str
    """mpitof version."""
    pid: int
    """The daemon's pid."""
    device_url: str
    """The device the daemon owns."""
    data_root: str
    """Where it writes sweep files."""
