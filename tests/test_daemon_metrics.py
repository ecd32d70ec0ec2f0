"""``GET /metrics`` on prometheus_client: every name the daemon exposed before, the
process metrics, the solve-time histogram, OpenMetrics on request, and label
values escaped by the library."""

from __future__ import annotations

import asyncio
import os
import shutil
import tempfile
from pathlib import Path
from typing import Any

import httpx
import pytest
from prometheus_client.openmetrics.parser import text_string_to_metric_families as openmetrics_families
from prometheus_client.parser import text_string_to_metric_families
from test_daemon import running_daemon, wait_sweep

from mpitof.config import Config
from mpitof.daemon import metrics
from mpitof.daemon.app import create_app
from mpitof.daemon.security import PeerPolicy
from mpitof.daemon.service import CaptureService
from mpitof.daemon.state import Journal

#: Every sample the hand-written exposition wrote (name, labels), which must stay.
OLD_SAMPLES = [
    ("mpitof_frames_total", {}),
    *(("mpitof_sweeps_total", {"result": r}) for r in ("complete", "aborted", "failed", "incomplete")),
    ("mpitof_sweeps_submitted_total", {}),
    ("mpitof_sweeps_refused_total", {"reason": "queue_full"}),
    ("mpitof_sweeps_refused_total", {"reason": "storage"}),
    *((f"mpitof_driver_{name}_total", {}) for name in metrics.DRIVER_HELP),
    ("mpitof_device_errors_total", {}),
    ("mpitof_device_reopens_total", {}),
    ("mpitof_device_connected", {}),
    ("mpitof_storage_errors_total", {}),
    ("mpitof_queue_depth", {}),
    ("mpitof_queue_capacity", {}),
    ("mpitof_queue_paused", {}),
    *(("mpitof_solves_total", {"result": r}) for r in ("done", "failed", "interrupted")),
    ("mpitof_solve_seconds_sum", {}),
    ("mpitof_solve_seconds_count", {}),
    ("mpitof_solve_backlog", {}),
    ("mpitof_start_time_seconds", {}),
]
#: Present only in a served daemon (the connection limits).
CONNECTION_SAMPLES = [
    *(("mpitof_connections_open", {"listener": k}) for k in ("unix", "tcp")),
    *(("mpitof_connections_refused_total", {"listener": k}) for k in ("unix", "tcp")),
    ("mpitof_connections_timed_out_total", {}),
]
PROCESS_SAMPLES = [
    "process_cpu_seconds_total",
    "process_resident_memory_bytes",
    "process_virtual_memory_bytes",
    "process_open_fds",
    "process_max_fds",
    "process_start_time_seconds",
]


def samples_of(text: str, *, openmetrics: bool = False) -> dict[tuple[str, tuple], float]:
    """``{(sample name, sorted labels): value}`` of an exposition, parsed by prometheus_client."""
    parse = openmetrics_families if openmetrics else text_string_to_metric_families
    return {
        (s.name, tuple(sorted(s.labels.items()))): s.value for family in parse(text) for s in family.samples
    }


def key(name: str, labels: dict[str, str]) -> tuple[str, tuple]:
    return name, tuple(sorted(labels.items()))


def render(counters: metrics.Counters | None = None, **options: Any) -> str:
    settings: dict[str, Any] = {
        "driver": {"retries": 4, "crc_errors": 1}, "queue_depth": 2, "queue_capacity": 16, "paused": True,
        "device_connected": False, "solve_backlog": 1, "start_time_s": 1.0e9,
        "connections": {"open": {"unix": 1}, "refused": {"tcp": 3}, "timed_out": {"all": 2}},
    }
    return metrics.render(counters or metrics.Counters(), **{**settings, **options})


def histogram(samples: dict[tuple[str, tuple], float]) -> list[tuple[float, float]]:
    """The ``(le, count)`` buckets of ``mpitof_solve_seconds``, in order of ``le``."""
    buckets = [(float(dict(labels)["le"]), v) for (name, labels), v in samples.items()
               if name == "mpitof_solve_seconds_bucket"]
    return sorted(buckets)


def test_text_parses_and_keeps_every_old_name_and_value():
    counters = metrics.Counters(frames=12, submitted=3, refused_storage=1, device_reopens=2)
    counters.bump("sweeps", "complete")
    counters.bump("solves", "done")
    text = render(counters)
    samples = samples_of(text)
    for name, labels in [*OLD_SAMPLES, *CONNECTION_SAMPLES]:
        assert key(name, labels) in samples, (name, labels)
    assert samples[key("mpitof_frames_total", {})] == 12
    assert samples[key("mpitof_sweeps_total", {"result": "complete"})] == 1
    assert samples[key("mpitof_sweeps_refused_total", {"reason": "storage"})] == 1
    assert samples[key("mpitof_driver_retries_total", {})] == 4
    assert samples[key("mpitof_queue_paused", {})] == 1 and samples[key("mpitof_start_time_seconds", {})] == 1.0e9
    assert samples[key("mpitof_connections_refused_total", {"listener": "tcp"})] == 3
    assert samples[key("mpitof_connections_timed_out_total", {})] == 2
    types = {family.name: family.type for family in text_string_to_metric_families(text)}
    assert types["mpitof_solve_seconds"] == "histogram" and types["mpitof_frames"] == "counter"
    assert types["mpitof_queue_depth"] == "gauge"
    # Without a served daemon there are no connection metrics.
    assert not any(name.startswith("mpitof_connections") for name, _ in samples_of(render(connections=None)))


def test_process_and_python_metrics_are_exposed():
    samples = samples_of(render())
    names = {name for name, _ in samples}
    for name in PROCESS_SAMPLES:
        assert name in names, name
    assert samples[key("process_open_fds", {})] >= 3  # at least stdin, stdout, stderr
    info = [labels for name, labels in samples if name == "python_info"]
    assert len(info) == 1 and dict(info[0])["implementation"]


def test_solve_histogram_is_cumulative_with_inf_equal_to_count():
    counters = metrics.Counters()
    observed = [0.05, 0.3, 0.3, 4.0, 700.0, 5000.0]
    for seconds in observed:
        counters.observe_solve(seconds)
    samples = samples_of(render(counters))
    buckets = histogram(samples)
    assert [le for le, _ in buckets] == [*metrics.SOLVE_BUCKETS_S, float("inf")]
    assert [n for _, n in buckets] == [sum(s <= le for s in observed) for le, _ in buckets]
    assert buckets[-1][1] == samples[key("mpitof_solve_seconds_count", {})] == len(observed)
    assert samples[key("mpitof_solve_seconds_sum", {})] == sum(observed)


def test_label_values_are_escaped_by_the_library():
    counters = metrics.Counters()
    odd = 'say "hi"\\ back\nnext line'
    counters.bump("sweeps", odd)
    text = render(counters)
    assert 'mpitof_sweeps_total{result="say \\"hi\\"\\\\ back\\nnext line"} 1.0' in text
    assert "\nnext line" not in text  # no sample is broken over two lines
    assert samples_of(text)[key("mpitof_sweeps_total", {"result": odd})] == 1
    opened = samples_of(render(counters, accept="application/openmetrics-text"), openmetrics=True)
    assert opened[key("mpitof_sweeps_total", {"result": odd})] == 1


def test_openmetrics_is_negotiated_by_accept():
    assert metrics.content_type(None) == metrics.CONTENT_TYPE == "text/plain; version=0.0.4; charset=utf-8"
    assert metrics.content_type("text/plain") == metrics.CONTENT_TYPE
    prometheus = (
        "application/openmetrics-text;version=1.0.0,application/openmetrics-text;version=0.0.1;q=0.75,"
        "text/plain;version=0.0.4;q=0.5,*/*;q=0.1"
    )
    for accept in ("application/openmetrics-text", prometheus):
        assert metrics.content_type(accept).startswith("application/openmetrics-text; version=1.0.0")
        text = render(accept=accept)
        assert text.endswith("# EOF\n")
        samples = samples_of(text, openmetrics=True)
        for name, labels in [*OLD_SAMPLES, *CONNECTION_SAMPLES]:
            assert key(name, labels) in samples, (name, labels)


def test_metrics_route_negotiates_on_the_real_app(tmp_path):
    service = CaptureService(
        Config(), data_root=tmp_path, journal=Journal(tmp_path / ".mpitof"), socket_path=tmp_path / "s"
    )
    app = create_app(service, policy=PeerPolicy(os.getgid()), max_body_bytes=4096)

    async def calls() -> list[httpx.Response]:
        transport = httpx.ASGITransport(app=app)
        async with httpx.AsyncClient(transport=transport, base_url="http://daemon") as client:
            return [
                await client.get("/metrics"),
                await client.get("/metrics", headers={"Accept": "application/openmetrics-text; version=1.0.0"}),
                await client.get("/openapi.json"),
            ]

    plain, opened, spec = asyncio.run(calls())
    assert plain.status_code == 200 and plain.headers["content-type"] == metrics.CONTENT_TYPE
    assert plain.headers["vary"] == "Accept"
    assert key("mpitof_frames_total", {}) in samples_of(plain.text)
    assert opened.status_code == 200 and opened.headers["content-type"].startswith("application/openmetrics-text")
    assert key("mpitof_frames_total", {}) in samples_of(opened.text, openmetrics=True)
    content = spec.json()["paths"]["/metrics"]["get"]["responses"]["200"]["content"]
    assert "application/openmetrics-text" in content and "text/plain" in content


@pytest.mark.slow  # a live daemon and two solves; the service-level histogram test runs in the subset
def test_histogram_on_a_live_daemon_counts_every_solve():
    directory = Path(tempfile.mkdtemp(prefix="mpd-", dir="/tmp"))
    try:
        with running_daemon(directory, frequencies="1:4", solve=True, max_components=1) as daemon:
            with daemon.client() as client:
                jobs = [client.submit({"label": f"solve {i}"}) for i in range(2)]
                for job in jobs:
                    assert wait_sweep(client, job["id"])["runs"][0]["solve"]["state"] == "done"
                text = client.metrics()
            with daemon.http() as http:
                opened = http.get("/metrics", headers={"Accept": "application/openmetrics-text"})
    finally:
        shutil.rmtree(directory, ignore_errors=True)
    samples = samples_of(text)
    for name, labels in [*OLD_SAMPLES, *CONNECTION_SAMPLES]:
        assert key(name, labels) in samples, (name, labels)
    for name in PROCESS_SAMPLES:
        assert key(name, {}) in samples, name
    buckets = histogram(samples)
    counts = [n for _, n in buckets]
    assert counts == sorted(counts)  # cumulative
    count = samples[key("mpitof_solve_seconds_count", {})]
    assert count == 2 == samples[key("mpitof_solves_total", {"result": "done"})]
    assert buckets[-1] == (float("inf"), count) and samples[key("mpitof_solve_seconds_sum", {})] > 0
    assert opened.status_code == 200 and opened.headers["content-type"].startswith("application/openmetrics-text")
    assert samples_of(opened.text, openmetrics=True)[key("mpitof_solve_seconds_count", {})] == count
