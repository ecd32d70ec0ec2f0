"""The daemon's counters and their exposition on ``GET /metrics``, by prometheus_client.

Counters only go up for the life of the process; gauges say how things are now.
The driver's counters (:class:`~mpitof.driver.models.Stats`) are summed over every
camera session the daemon opened, so that a reconnect does not reset them.

:func:`render` puts a :class:`DaemonCollector` (the daemon's own metrics, from a
snapshot of its state) and prometheus_client's process, platform and garbage
collector collectors in a registry of its own, and lets the library write the
Prometheus text format or, for a scraper that asks for it in ``Accept``, OpenMetrics.
No metric is registered in prometheus_client's global default registry.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable, Iterator, Mapping

from mpitof.extras import needs

with needs("daemon", "mpitof.daemon.metrics"):
    from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily, HistogramMetricFamily, Metric
    from prometheus_client.exposition import choose_encoder
    from prometheus_client.gc_collector import GCCollector
    from prometheus_client.platform_collector import PlatformCollector
    from prometheus_client.process_collector import ProcessCollector
    from prometheus_client.registry import Collector, CollectorRegistry
    from prometheus_client.utils import floatToGoString

#: Media type of the Prometheus text format (the answer unless OpenMetrics is asked for).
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


#: Results always exported (as 0 until they happen), by labelled counter.
SWEEP_RESULTS = ("complete", "aborted", "failed", "incomplete")
SOLVE_RESULTS = ("done", "failed", "interrupted")
LISTENERS = ("unix", "tcp")


def _labelled(counts: Mapping[str, int], known: Iterable[str]) -> list[tuple[str, int]]:
    """``(key, count)`` for every known key (0 when absent), then any other key, sorted."""
    keys = list(dict.fromkeys([*known, *sorted(counts)]))
    return [(key, counts.get(key, 0)) for key in keys]


def _counter(name: str, help_text: str, value: float) -> CounterMetricFamily:
    # CounterMetricFamily drops a trailing ``_total`` from the family's name, and the
    # sample is written as ``<family>_total``: the exposed name is ``name``.
    return CounterMetricFamily(name, help_text, value=value)


def _counters(name: str, help_text: str, label: str, samples: Iterable[tuple[str, float]]) -> CounterMetricFamily:
    family = CounterMetricFamily(name, help_text, labels=[label])
    for key, value in samples:
        family.add_metric([key], value)
    return family


def _gauges(name: str, help_text: str, label: str, samples: Iterable[tuple[str, float]]) -> GaugeMetricFamily:
    family = GaugeMetricFamily(name, help_text, labels=[label])
    for key, value in samples:
        family.add_metric([key], value)
    return family


class DaemonCollector(Collector):
    """The daemon's own metrics (``mpitof_*``), from one consistent snapshot.

    The parameters are those of :func:`render`; the collector only reads them.
    """

    def __init__(
        self,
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
    ):
        self.counters = counters
        self.driver = driver
        self.queue_depth = queue_depth
        self.queue_capacity = queue_capacity
        self.paused = paused
        self.device_connected = device_connected
        self.solve_backlog = solve_backlog
        self.start_time_s = start_time_s
        self.connections = connections

    def collect(self) -> Iterator[Metric]:
        c = self.counters
        yield _counter("mpitof_frames_total", "Frames captured and written to sweep files.", c.frames)
        yield _counters(
            "mpitof_sweeps_total", "Sweeps finished, by result.", "result", _labelled(c.sweeps, SWEEP_RESULTS)
        )
        yield _counter("mpitof_sweeps_submitted_total", "Sweep plans accepted.", c.submitted)
        yield _counters(
            "mpitof_sweeps_refused_total", "Sweep plans refused, by reason.", "reason",
            [("queue_full", c.refused_queue_full), ("storage", c.refused_storage)],
        )
        for name, help_text in DRIVER_HELP.items():
            yield _counter(f"mpitof_driver_{name}_total", help_text, int(self.driver.get(name, 0)))
        yield _counter("mpitof_device_errors_total", "Device errors that ended a capture attempt.", c.device_errors)
        yield _counter("mpitof_device_reopens_total", "Times the daemon re-opened a lost device.", c.device_reopens)
        yield GaugeMetricFamily("mpitof_device_connected", "1 while the device is open.", int(self.device_connected))
        yield _counter("mpitof_storage_errors_total", "Write errors that paused the queue.", c.storage_errors)
        yield GaugeMetricFamily("mpitof_queue_depth", "Sweep plans waiting in the queue.", self.queue_depth)
        yield GaugeMetricFamily("mpitof_queue_capacity", "Most sweep plans that may wait.", self.queue_capacity)
        yield GaugeMetricFamily("mpitof_queue_paused", "1 while the queue is paused.", int(self.paused))
        yield _counters(
            "mpitof_solves_total", "Decompositions finished, by result.", "result", _labelled(c.solves, SOLVE_RESULTS)
        )
        buckets = [(floatToGoString(b), n) for b, n in zip(SOLVE_BUCKETS_S, c.solve_seconds_buckets, strict=True)]
        yield HistogramMetricFamily(
            "mpitof_solve_seconds", "Wall time of a decomposition in the solver worker.",
            buckets=[*buckets, ("+Inf", c.solve_seconds_count)], sum_value=c.solve_seconds_sum,
        )
        yield GaugeMetricFamily(
            "mpitof_solve_backlog", "Completed sweeps waiting for or in the solver.", self.solve_backlog
        )
        yield GaugeMetricFamily("mpitof_start_time_seconds", "Unix time the daemon started.", float(self.start_time_s))
        if self.connections is not None:
            yield _gauges(
                "mpitof_connections_open", "HTTP connections open, by listener.", "listener",
                _labelled(self.connections["open"], LISTENERS),
            )
            yield _counters(
                "mpitof_connections_refused_total", "Connections closed at once: the listener was at its cap.",
                "listener", _labelled(self.connections["refused"], LISTENERS),
            )
            yield _counter(
                "mpitof_connections_timed_out_total",
                "Connections closed because no request head arrived within header_timeout_s.",
                int(self.connections["timed_out"].get("all", 0)),
            )


def registry(collector: DaemonCollector) -> CollectorRegistry:
    """A registry of its own holding ``collector`` and the process's metrics:
    ``process_*`` (CPU time, memory, open descriptors, start time; from ``/proc``),
    ``python_info`` and ``python_gc_*``."""
    reg = CollectorRegistry(auto_describe=False)
    reg.register(collector)
    ProcessCollector(registry=reg)
    PlatformCollector(registry=reg)
    GCCollector(registry=reg)
    return reg


def content_type(accept: str | None) -> str:
    """The media type :func:`render` writes for an ``Accept`` header: OpenMetrics
    (``application/openmetrics-text``) when the header names it, else the Prometheus
    text format (prometheus_client's negotiation)."""
    return choose_encoder(accept or "")[1]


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
    accept: str | None = None,
) -> str:
    """The exposition of the daemon's metrics, with the process's.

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
    accept : str, optional
        The request's ``Accept`` header: the format is the one :func:`content_type`
        names for it (Prometheus text by default).
    """
    collector = DaemonCollector(
        counters, driver=driver, queue_depth=queue_depth, queue_capacity=queue_capacity, paused=paused,
        device_connected=device_connected, solve_backlog=solve_backlog, start_time_s=start_time_s,
        connections=connections,
    )
    encoder, _ = choose_encoder(accept or "")
    return encoder(registry(collector)).decode("utf-8")
