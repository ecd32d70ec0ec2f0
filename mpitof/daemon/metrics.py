"""The daemon's counters and their Prometheus text exposition (``GET /metrics``).

Counters only go up for the life of the process; gauges say how things are now.
The driver's counters (:class:`~mpitof.driver.models.Stats`) are summed over every
camera session the daemon opened, so that a reconnect does not reset them.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterable, Mapping

#: Media type of the Prometheus text format.
CONTENT_TYPE = "text/plain; version=0.0.4; charset=utf-8"

#: Help text of each driver counter exported as ``mpitof_driver_<name>_total``.
DRIVER_HELP = {
    "frames": "Frames the driver delivered intact.",
    "retries": "Requests the driver sent again (timeouts, CRC errors).",
    "crc_errors": "Packets or frames that failed a CRC, on either side.",
    "timeouts": "Replies that did not arrive in time.",
    "resyncs": "Times the decoder lost the packet boundary.",
    "skipped_bytes": "Bytes skipped while resyncing.",
    "stale_replies": "Late or duplicate replies dropped.",
    "reconnects": "Times the driver re-opened a failed link inside a sweep.",
    "board_resets": "Board resets noticed and recovered from.",
    "retriggers": "Exposures taken again after the board lost their frame.",
    "dropped_frames": "Frames lost and not recovered (0: the driver raises instead).",
    "corrupt_frames_passed": "Damaged frames passed on (0: every frame is CRC-checked).",
}


#: Upper bounds (seconds) of the solve-time histogram's buckets: a 1-frequency
#: frame solves in well under a second, a full-sensor 77-frequency K=3 sweep in minutes.
SOLVE_BUCKETS_S = (0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0, 60.0, 120.0, 300.0, 600.0, 1800.0)


@dataclasses.dataclass
class Counters:
    """Everything the daemon counts; mutated under the service's lock."""

    frames: int = 0
    """Frames captured and written to sweep files."""
    submitted: int = 0
    """Sweep plans accepted."""
    refused_queue_full: int = 0
    """Sweep plans refused because the queue was full."""
    refused_storage: int = 0
    """Sweep plans refused because the journal could not be written."""
    sweeps: dict[str, int] = dataclasses.field(default_factory=dict)
    """Sweeps finished, by result (complete, aborted, failed, incomplete)."""
    solves: dict[str, int] = dataclasses.field(default_factory=dict)
    """Decompositions finished, by result (done, failed, interrupted)."""
    solve_seconds_sum: float = 0.0
    """Wall time of the finished decompositions in the worker, seconds."""
    solve_seconds_count: int = 0
    """Decompositions timed in solve_seconds_sum."""
    solve_seconds_buckets: list[int] = dataclasses.field(default_factory=lambda: [0] * len(SOLVE_BUCKETS_S))
    """Decompositions that took at most ``SOLVE_BUCKETS_S[i]`` seconds (cumulative, as Prometheus wants)."""
    device_errors: int = 0
    """Device errors that ended a capture attempt."""
    device_reopens: int = 0
    """Times the daemon re-opened the device after it was lost."""
    storage_errors: int = 0
    """Write errors (full disk...) that paused the queue."""

    def observe_solve(self, seconds: float) -> None:
        """Count one finished decomposition that took ``seconds`` of wall time."""
        self.solve_seconds_sum += seconds
        self.solve_seconds_count += 1
        for i, bound in enumerate(SOLVE_BUCKETS_S):
            if seconds <= bound:
                self.solve_seconds_buckets[i] += 1

    def bump(self, table: str, key: str) -> None:
        """Add one to ``sweeps`` or ``solves`` under ``key``."""
        counts = getattr(self, table)
        counts[key] = counts.get(key, 0) + 1


def _lines(name: str, kind: str, help_text: str, samples: Iterable[tuple[str, float]]) -> list[str]:
    out = [f"# HELP {name} {help_text}", f"# TYPE {name} {kind}"]
    for labels, value in samples:
        out.append(f"{name}{labels} {_number(value)}")
    return out


def _number(value: float) -> str:
    if isinstance(value, bool):
        return "1" if value else "0"
    if isinstance(value, int):
        return str(value)
    if math.isnan(value):
        return "NaN"
    return repr(float(value))


def _labelled(label: str, counts: Mapping[str, int], known: Iterable[str]) -> list[tuple[str, float]]:
    keys = list(dict.fromkeys([*known, *sorted(counts)]))
    return [(f'{{{label}="{key}"}}', counts.get(key, 0)) for key in keys]


def render(
    counters: Counters,
    *,
    driver: Mapping[str, int],
    queue_depth: int,
    queue_capacity: int,
    paused: bool,
    device_connected: bool,
    solve_backlog: int,
    start_time_s: float,
    connections: Mapping[str, Mapping[str, int]] | None = None,
) -> str:
    """The Prometheus text exposition of the daemon's metrics.

    Parameters
    ----------
    counters : Counters
        A consistent copy of the daemon's counters.
    driver : mapping
        Driver counters (``Stats`` field -> total over every camera session).
    queue_depth, queue_capacity : int
        Plans waiting, and the most that may wait.
    paused, device_connected : bool
        Whether the queue is paused, and whether the device is open.
    solve_backlog : int
        Completed sweeps waiting for (or in) the solver.
    start_time_s : float
        Unix time at which the daemon started.
    connections : mapping, optional
        ``{"open": {listener: n}, "refused": {listener: n}, "timed_out": {"all": n}}``
        from the connection limits (absent outside a served daemon).
    """
    out: list[str] = []
    out += _lines("mpitof_frames_total", "counter", "Frames captured and written to sweep files.", [("", counters.frames)])
    out += _lines(
        "mpitof_sweeps_total",
        "counter",
        "Sweeps finished, by result.",
        _labelled("result", counters.sweeps, ("complete", "aborted", "failed", "incomplete")),
    )
    out += _lines("mpitof_sweeps_submitted_total", "counter", "Sweep plans accepted.", [("", counters.submitted)])
    out += _lines(
        "mpitof_sweeps_refused_total",
        "counter",
        "Sweep plans refused, by reason.",
        [('{reason="queue_full"}', counters.refused_queue_full), ('{reason="storage"}', counters.refused_storage)],
    )
    for name, help_text in DRIVER_HELP.items():
        out += _lines(f"mpitof_driver_{name}_total", "counter", help_text, [("", int(driver.get(name, 0)))])
    out += _lines(
        "mpitof_device_errors_total", "counter", "Device errors that ended a capture attempt.", [("", counters.device_errors)]
    )
    out += _lines(
        "mpitof_device_reopens_total", "counter", "Times the daemon re-opened a lost device.", [("", counters.device_reopens)]
    )
    out += _lines("mpitof_device_connected", "gauge", "1 while the device is open.", [("", int(device_connected))])
    out += _lines(
        "mpitof_storage_errors_total", "counter", "Write errors that paused the queue.", [("", counters.storage_errors)]
    )
    out += _lines("mpitof_queue_depth", "gauge", "Sweep plans waiting in the queue.", [("", queue_depth)])
    out += _lines("mpitof_queue_capacity", "gauge", "Most sweep plans that may wait.", [("", queue_capacity)])
    out += _lines("mpitof_queue_paused", "gauge", "1 while the queue is paused.", [("", int(paused))])
    out += _lines(
        "mpitof_solves_total",
        "counter",
        "Decompositions finished, by result.",
        _labelled("result", counters.solves, ("done", "failed", "interrupted")),
    )
    out += [
        "# HELP mpitof_solve_seconds Wall time of a decomposition in the solver worker.",
        "# TYPE mpitof_solve_seconds summary",
        f"mpitof_solve_seconds_sum {_number(counters.solve_seconds_sum)}",
        f"mpitof_solve_seconds_count {counters.solve_seconds_count}",
    ]
    out += _lines("mpitof_solve_backlog", "gauge", "Completed sweeps waiting for or in the solver.", [("", solve_backlog)])
    out += _lines("mpitof_start_time_seconds", "gauge", "Unix time the daemon started.", [("", float(start_time_s))])
    if connections is not None:
        out += _lines(
            "mpitof_connections_open", "gauge", "HTTP connections open, by listener.",
            _labelled("listener", connections["open"], ("unix", "tcp")),
        )
        out += _lines(
            "mpitof_connections_refused_total", "counter", "Connections closed at once: the listener was at its cap.",
            _labelled("listener", connections["refused"], ("unix", "tcp")),
        )
        out += _lines(
            "mpitof_connections_timed_out_total", "counter",
            "Connections closed because no request head arrived within header_timeout_s.",
            [("", int(connections["timed_out"].get("all", 0)))],
        )
    return "\n".join(out) + "\n"
