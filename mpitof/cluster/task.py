"""One file's decomposition as a batch task: skipped when already done alike.

:func:`solve_one` is what a batch runs for each file, in a worker process or in
this one.  It decomposes the file (:func:`mpitof.capture.decompose.decompose_file`,
written atomically: a file is either untouched or fully decomposed) unless the
file already holds a decomposition with the same :func:`fingerprint`, and it
never raises for a file that cannot be decomposed: the reason is in its result.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import socket
import time
from pathlib import Path
from typing import Any

__all__ = ["FileResult", "SolveParams", "fingerprint", "prepare_file", "solve_one", "stored_fingerprint"]

#: ``/entry/decomposition`` attribute holding the fingerprint of what made it.
FINGERPRINT_ATTR = "fingerprint"


@dataclasses.dataclass(frozen=True)
class SolveParams:
    """What a batch decomposes every file with (``mpitof solve``'s flags)."""

    max_components: int = 3
    method: str = "auto"
    noise_sigma: float | None = None
    calibration: str | None = None
    """A calibration file, or None."""
    harmonics: str = "auto"
    amplitudes: str = "auto"

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


@dataclasses.dataclass(frozen=True)
class FileResult:
    """How one file of a batch ended.

    Attributes
    ----------
    path : str
    status : {"done", "skipped", "failed"}
        ``skipped``: it already held a decomposition with the same fingerprint.
    reason : str
        One line: why it failed or was skipped ("" when done).
    seconds : float
        Wall time of the task.
    pixels : int
        Pixels decomposed (0 unless done).
    summary : tuple of str
        The summary lines ``mpitof capture`` prints (:meth:`SolveSummary.lines`; empty unless done).
    solve_time_s : float or None
        Time of the decomposition itself, without reading and writing the file (None unless done).
    host : str
        Host name of the process that ran the task.
    pid : int
        Pid of the process that ran the task (a cluster worker's, when it ran on one).
    """

    path: str
    status: str
    reason: str = ""
    seconds: float = 0.0
    pixels: int = 0
    summary: tuple[str, ...] = ()
    solve_time_s: float | None = None
    host: str = dataclasses.field(default_factory=socket.gethostname)
    pid: int = dataclasses.field(default_factory=os.getpid)


def fingerprint(params: SolveParams, calibration_id: str | None = None) -> str:
    """A 16-hex-digit digest of the parameters and the calibration (by its id, not its path)."""
    data = params.to_dict()
    data["calibration"] = calibration_id or ""
    text = json.dumps(data, sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def stored_fingerprint(path: str | Path) -> str | None:
    """The fingerprint of the decomposition ``path`` holds, or None (none, or unreadable)."""
    from mpitof.capture.layout import open_sweep_file
    from mpitof.errors import MpitofError

    try:
        with open_sweep_file(path) as h5:
            if "decomposition" not in h5["entry"]:
                return None
            value = h5["entry/decomposition"].attrs.get(FINGERPRINT_ATTR)
    except (MpitofError, OSError, KeyError):
        return None
    if value is None:
        return None
    return value.decode() if isinstance(value, bytes) else str(value)


def prepare_file(
    path: Path, params: SolveParams, calibration: Any, force: bool, start: float
) -> tuple[Any, str, FileResult | None]:
    """What every task does first: load the calibration (unless given), take the
    fingerprint, and the skipped result when the file already holds it (and not ``force``).

    Returns ``(calibration, fingerprint, skipped result or None)``; raises what
    loading the calibration raises.
    """
    cal = calibration
    if cal is None and params.calibration is not None:
        from mpitof.calibration import load_calibration

        cal = load_calibration(params.calibration)
    digest = fingerprint(params, None if cal is None else cal.calibration_id)
    if not force and stored_fingerprint(path) == digest:
        skipped = FileResult(str(path), "skipped", "already decomposed with the same parameters and calibration",
                             time.perf_counter() - start)
        return cal, digest, skipped
    return cal, digest, None


def solve_one(
    path: str | Path,
    params: SolveParams,
    *,
    force: bool = False,
    calibration: Any = None,
    solver_workers: int | None = None,
) -> FileResult:
    """Decompose one sweep file unless it already is, alike; never raises for a bad file.

    Parameters
    ----------
    path : path-like
    params : SolveParams
    force : bool
        Decompose even a file whose decomposition has the same fingerprint.
    calibration : Calibration, optional
        ``params.calibration`` already loaded (a batch loads it once per process).
    solver_workers : int, optional
        The solver's threads (default: the CPU count, at most 2); a batch gives 1,
        one solve per worker process.  Not part of the fingerprint: the counts and
        flags do not depend on it.
    """
    from mpitof.capture.decompose import decompose_file
    from mpitof.errors import MpitofError

    start = time.perf_counter()
    path = Path(path)
    try:
        cal, digest, skipped = prepare_file(path, params, calibration, force, start)
        if skipped is not None:
            return skipped
        summary = decompose_file(
            path,
            max_components=params.max_components,
            method=params.method,
            noise_sigma=params.noise_sigma,
            calibration=cal,
            harmonics=params.harmonics,
            amplitudes=params.amplitudes,
            attributes={FINGERPRINT_ATTR: digest},
            workers=solver_workers,
        )
    except MpitofError as exc:
        return FileResult(str(path), "failed", str(exc).splitlines()[0] if str(exc) else type(exc).__name__,
                          time.perf_counter() - start)
    pixels = int(sum(summary.count_histogram.values()))
    return FileResult(str(path), "done", "", time.perf_counter() - start, pixels,
                      summary=tuple(summary.lines()), solve_time_s=summary.solve_time_s)
