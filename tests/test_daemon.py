"""The capture daemon end to end: a real ``mpitof daemon`` process on the emulator,
driven over its Unix socket by httpx, curl and the ``mpitof`` CLI.

This module also holds the harness the other ``test_daemon_*`` modules import:
:func:`start_daemon` writes a config, starts the daemon and waits for its socket;
:class:`Daemon` wraps the process, its client and its JSON-lines log.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import h5py
import httpx
import numpy as np
import pytest
from clihelp import cli_env
from clihelp import mpitof as run_cli

import mpitof
from mpitof.capture.sweep import load_sweep
from mpitof.constants import BASE_FREQUENCY_HZ
from mpitof.daemon.client import DaemonClient, probe_socket
from mpitof.errors import DaemonError

#: How long a test waits for anything the daemon should do (a functional bound, not a benchmark).
WAIT_S = 60.0


# --------------------------------------------------------------------------- harness


def toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (int, float)):
        return repr(value)
    return json.dumps(str(value))


def write_config(
    directory: Path,
    *,
    device: str = "emulator://paper?seed=1",
    frequencies: str = "8",
    integration_time_us: float = 1000.0,
    solve: bool = False,
    max_components: int = 1,
    name: str = "daemon.toml",
    **daemon: Any,
) -> Path:
    """A config for a daemon whose socket, data and state live in ``directory``."""
    settings = {
        "socket_directory": str(directory / "run"),
        "lock_directory": str(directory / "lock"),
        "data_root": str(directory / "data"),
        "reopen_backoff_s": 0.1,
        **daemon,
    }
    lines = [
        "[device]",
        f"url = {toml_value(device)}",
        "[sweep]",
        f"frequencies = {toml_value(frequencies)}",
        f"integration_time_us = {toml_value(float(integration_time_us))}",
        "[solver]",
        f"enabled = {toml_value(solve)}",
        f"max_components = {max_components}",
        "[daemon]",
        *(f"{key} = {toml_value(value)}" for key, value in settings.items()),
    ]
    path = directory / name
    path.write_text("\n".join(lines) + "\n")
    return path


@dataclasses.dataclass
class Daemon:
    """A running ``mpitof daemon`` process."""

    proc: subprocess.Popen
    directory: Path
    config: Path
    log_path: Path

    @property
    def socket(self) -> Path:
        return self.directory / "run" / "mpitof.sock"

    @property
    def data(self) -> Path:
        return self.directory / "data"

    def client(self, timeout_s: float = 10.0) -> DaemonClient:
        return DaemonClient(self.socket, timeout_s=timeout_s)

    def http(self) -> httpx.Client:
        """A bare HTTP client on the socket (to look at statuses and headers)."""
        return httpx.Client(transport=httpx.HTTPTransport(uds=str(self.socket)), base_url="http://localhost")

    def events(self, name: str | None = None) -> list[dict[str, Any]]:
        """The daemon's log lines (each one JSON object), optionally one event only."""
        out = []
        for line in self.log_path.read_text(errors="replace").splitlines():
            record = json.loads(line)  # every line must be JSON
            if name is None or record.get("event") == name:
                out.append(record)
        return out

    def log(self) -> str:
        return self.log_path.read_text(errors="replace")

    def stop(self, sig: int = signal.SIGTERM, timeout: float = WAIT_S) -> tuple[int, float]:
        """Send ``sig`` and wait; return (exit code, seconds until it exited)."""
        start = time.monotonic()
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
        try:
            code = self.proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            self.kill()
            raise AssertionError(f"the daemon did not stop within {timeout} s:\n{self.log()}") from None
        return code, time.monotonic() - start

    def kill(self) -> None:
        """``kill -9`` and reap (so that the pid is really gone)."""
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.wait(timeout=WAIT_S)


def launch(
    directory: Path, config: Path, *, env: dict[str, str] | None = None, preexec_fn: Callable[[], None] | None = None,
    log_name: str = "daemon.log",
) -> subprocess.Popen:
    log_path = directory / log_name
    with log_path.open("ab") as log:
        proc = subprocess.Popen(
            [sys.executable, "-m", "mpitof", "daemon", "--config", str(config)],
            cwd=directory,
            env=cli_env(**(env or {})),
            stdin=subprocess.DEVNULL,
            stdout=subprocess.DEVNULL,
            stderr=log,
            preexec_fn=preexec_fn,
        )
    _LAUNCHED.append((directory, proc))
    return proc


#: Every daemon process started, with its directory, so that a failed test leaves none running.
_LAUNCHED: list[tuple[Path, subprocess.Popen]] = []


def reap_daemons(directory: Path) -> None:
    """Kill (and reap) every daemon started in ``directory`` that is still running."""
    for entry in [e for e in _LAUNCHED if e[0] == directory]:
        _LAUNCHED.remove(entry)
        if entry[1].poll() is None:
            entry[1].kill()
            entry[1].wait(timeout=WAIT_S)


def start_daemon(
    directory: Path,
    config: Path | None = None,
    *,
    env: dict[str, str] | None = None,
    preexec_fn: Callable[[], None] | None = None,
    log_name: str = "daemon.log",
    **options: Any,
) -> Daemon:
    """Start a daemon (writing a config from ``options`` unless one is given) and wait
    until it answers on its socket."""
    config = config or write_config(directory, **options)
    proc = launch(directory, config, env=env, preexec_fn=preexec_fn, log_name=log_name)
    daemon = Daemon(proc, directory, config, directory / log_name)
    deadline = time.monotonic() + WAIT_S
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise AssertionError(f"the daemon exited with {proc.returncode}:\n{daemon.log()}")
        if daemon.socket.is_socket() and probe_socket(daemon.socket) == "accepting":
            with daemon.client(timeout_s=2.0) as client, contextlib.suppress(DaemonError):
                client.ping()
                return daemon
        time.sleep(0.05)
    daemon.kill()
    raise AssertionError(f"the daemon did not come up:\n{daemon.log()}")


@contextlib.contextmanager
def running_daemon(directory: Path, **options: Any) -> Iterator[Daemon]:
    daemon = start_daemon(directory, **options)
    try:
        yield daemon
    finally:
        if daemon.proc.poll() is None:
            code, _ = daemon.stop()
            assert code == 0, daemon.log()


def wait_for(predicate: Callable[[], Any], what: str, timeout: float = WAIT_S, every: float = 0.05) -> Any:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(every)
    raise AssertionError(f"timed out waiting for {what}")


def wait_sweep(client: DaemonClient, sweep_id: int, *, solved: bool = True, timeout: float = WAIT_S) -> dict[str, Any]:
    """Wait until a plan has ended (and, with ``solved``, its decompositions too)."""

    def ended() -> dict[str, Any] | None:
        job = client.sweep(sweep_id)
        if job["state"] not in ("done", "cancelled", "failed", "interrupted"):
            return None
        if solved and any(r["solve"]["state"] in ("pending", "running") for r in job["runs"]):
            return None
        return job

    return wait_for(ended, f"sweep {sweep_id} to end", timeout)


def reference_raw(url: str, indices: list[int], integration_time_us: float) -> np.ndarray:
    """The frames a fresh emulator gives for ``indices`` (first exposure of each)."""
    with mpitof.open_camera(url) as cam:
        return cam.sweep(frequencies=indices, integration_time_us=integration_time_us).raw


# --------------------------------------------------------------------------- tests


@pytest.fixture(scope="module")
def daemon() -> Iterator[Daemon]:
    """One daemon shared by this module's tests (in-process emulator, solver on)."""
    directory = Path(tempfile.mkdtemp(prefix="mpd-", dir="/tmp"))
    try:
        with running_daemon(directory, frequencies="1:8", solve=True, max_components=2) as d:
            yield d
    finally:
        shutil.rmtree(directory, ignore_errors=True)


def test_submit_over_the_socket_gives_a_complete_decomposed_file(daemon):
    with daemon.client() as client:
        job = client.submit({"output": "first.h5", "label": "end to end"})
        assert job["state"] in ("queued", "capturing") and job["plan"]["frequency_index"] == list(range(1, 9))
        done = wait_sweep(client, job["id"])
    assert done["state"] == "done", done
    run = done["runs"][0]
    assert run["state"] == "complete" and run["frames_done"] == run["frames_total"] == 8
    assert run["solve"]["state"] == "done" and run["solve"]["summary"][0].startswith("decomposition:")
    path = daemon.data / "first.h5"
    assert Path(run["path"]) == path and run["relative_path"] == "first.h5"
    with h5py.File(path, "r") as h5:  # closed cleanly: opens without swmr
        entry = h5["entry"]
        assert entry.attrs["status"] == "complete" and entry.attrs["source"] == "emulator"
        assert entry["sweep/raw"].shape == (8, 4, 120, 160) and entry["sweep/raw"].dtype == np.uint16
        assert entry["decomposition/depth"].shape == (2, 120, 160)
        assert entry["decomposition/count"].dtype == np.uint8
        assert entry.attrs["default"] == "decomposition"
        config = json.loads(entry.attrs["config"])
        assert config["sweep"]["frequencies"] == "1:8" and config["solver"]["max_components"] == 2
    sweep = load_sweep(path)
    np.testing.assert_allclose(sweep.frequency_hz, np.arange(1, 9) * BASE_FREQUENCY_HZ, rtol=1e-3)
    # The first sweep of a fresh emulator: bit for bit what a direct capture gives.
    np.testing.assert_array_equal(sweep.raw, reference_raw("emulator://paper?seed=1", list(range(1, 9)), 1000.0))
    events = [e["event"] for e in daemon.events()]
    assert "ready" in events and "sweep_started" in events and "solve_done" in events


def test_curl_against_the_socket(daemon):
    curl = shutil.which("curl")
    if curl is None:
        pytest.skip("curl is not installed (apt-get install curl)")

    def call(*args: str) -> tuple[int, str]:
        out = subprocess.run(
            [curl, "-sS", "--unix-socket", str(daemon.socket), "-w", "\n%{http_code}", *args],
            capture_output=True, text=True, timeout=30, check=True,
        ).stdout
        body, _, code = out.rpartition("\n")
        return int(code), body

    code, body = call("http://localhost/v1/status")
    assert code == 200 and json.loads(body)["device"]["connected"] is True
    code, body = call(
        "-X", "POST", "-H", "Content-Type: application/json",
        "-d", '{"frequencies": "3:9", "solve": false, "label": "curl"}', "http://localhost/v1/sweeps",
    )
    assert code == 202, body
    job = json.loads(body)
    with daemon.client() as client:
        done = wait_sweep(client, job["id"])
    assert done["runs"][0]["state"] == "complete" and done["plan"]["frequency_index"] == list(range(3, 10))
    code, body = call(f"http://localhost/v1/sweeps/{job['id']}")
    assert code == 200 and json.loads(body)["state"] == "done"
    code, body = call("http://localhost/openapi.json")
    spec = json.loads(body)
    assert code == 200 and "/v1/sweeps" in spec["paths"] and "SweepRequest" in spec["components"]["schemas"]
    code, body = call("http://localhost/metrics")
    assert code == 200 and "mpitof_frames_total" in body


def test_metrics_in_prometheus_text(daemon):
    with daemon.client() as client:
        text = client.metrics()
        status = client.status()
    samples = {}
    for line in text.splitlines():
        if line and not line.startswith("#"):
            name, value = line.rsplit(" ", 1)
            samples[name] = float(value)
    for name in (
        "mpitof_frames_total",
        'mpitof_sweeps_total{result="complete"}',
        "mpitof_driver_retries_total",
        "mpitof_driver_crc_errors_total",
        "mpitof_driver_reconnects_total",
        "mpitof_queue_depth",
        "mpitof_solve_seconds_sum",
        "mpitof_solve_seconds_count",
    ):
        assert name in samples, name
    assert samples["mpitof_frames_total"] == status["frames_total"]
    assert samples["mpitof_driver_frames_total"] == status["driver"]["frames"]
    assert "# TYPE mpitof_solve_seconds histogram" in text
    assert samples['mpitof_solve_seconds_bucket{le="+Inf"}'] == samples["mpitof_solve_seconds_count"]


def test_repeat_with_interval_writes_one_file_per_sweep(daemon):
    with daemon.client() as client:
        job = client.submit({"frequencies": "4", "repeat": 3, "interval_s": 0.3, "solve": False, "output": "rep/"})
        done = wait_sweep(client, job["id"])
    assert done["state"] == "done" and done["runs_done"] == 3
    paths = [Path(r["path"]) for r in done["runs"]]
    assert len(set(paths)) == 3 and all(p.parent == daemon.data / "rep" for p in paths)
    starts = [r["started_time"] for r in done["runs"]]
    assert starts == sorted(starts)
    for p in paths:
        assert load_sweep(p).complete


def test_continuous_until_cancelled(daemon):
    with daemon.client() as client:
        job = client.submit({"frequencies": "3", "continuous": True, "solve": False})
        wait_for(lambda: client.sweep(job["id"])["runs_done"] >= 2, "two sweeps of a continuous plan")
        client.cancel(job["id"])
        done = wait_sweep(client, job["id"])
        assert done["state"] == "cancelled" and done["plan"]["repeat"] is None
        with pytest.raises(DaemonError) as err:
            client.cancel(job["id"])
        assert err.value.status_code == 409
    complete = [r for r in done["runs"] if r["state"] == "complete"]
    assert len(complete) >= 2
    assert all(r["state"] in ("complete", "aborted") for r in done["runs"])


def test_pause_full_queue_cancel_and_resume(daemon):
    with daemon.client() as client:
        client.pause()
        capacity = client.status()["queue"]["capacity"]
        jobs = [client.submit({"frequencies": "2", "solve": False}) for _ in range(capacity)]
        with pytest.raises(DaemonError) as err:
            client.submit({"frequencies": "2", "solve": False})
        assert err.value.status_code == 429 and err.value.code == "queue_full"
        with daemon.http() as http:
            raw = http.post("/v1/sweeps", json={"frequencies": "2", "solve": False})
        assert raw.status_code == 429 and raw.headers["retry-after"] == "1"
        assert raw.json()["error"]["code"] == "queue_full"
        assert client.status()["queue"]["paused"] is True
        cancelled = client.cancel(jobs[0]["id"])
        assert cancelled["state"] == "cancelled"
        with pytest.raises(DaemonError) as err:
            client.sweep(10_000)
        assert err.value.status_code == 404
        client.resume()
        for job in jobs[1:]:
            assert wait_sweep(client, job["id"])["state"] == "done"
        assert "mpitof_sweeps_refused_total" in client.metrics()


@pytest.mark.slow
def test_cli_capture_goes_through_the_daemon(daemon):
    proc = run_cli("capture", "--config", str(daemon.config), "-o", str(daemon.data / "cli.h5"), "-q", "--max-components", "1", cwd=daemon.directory)
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.splitlines()
    assert lines[0] == "data/cli.h5"
    assert lines[1].startswith("captured 8 frame(s)") and "status=complete" in lines[1]
    assert lines[2].startswith("link: frames=8")
    assert lines[3].startswith("decomposition: method=auto, K<=1")
    assert "queued on the capture daemon" in proc.stderr
    with h5py.File(daemon.data / "cli.h5", "r") as h5:
        assert h5["entry"].attrs["status"] == "complete" and "decomposition" in h5["entry"]
    # Outside the data root: refused before anything is queued.
    proc = run_cli("capture", "--config", str(daemon.config), "-o", "/tmp/elsewhere.h5", "-q", cwd=daemon.directory)
    assert proc.returncode == 4 and "data root" in proc.stderr
    status = run_cli("status", "--config", str(daemon.config), cwd=daemon.directory)
    assert status.returncode == 0 and "device     emulator://paper?seed=1: connected" in status.stdout
    queue = run_cli("queue", "--config", str(daemon.config), cwd=daemon.directory)
    assert queue.returncode == 0 and "cli.h5" in queue.stdout and queue.stdout.startswith("ID")


def test_cli_capture_through_the_daemon_shows_the_progress_of_a_direct_one(daemon):
    out = daemon.data / "progress.h5"
    proc = run_cli("capture", "--config", str(daemon.config), "-o", str(out), "--no-solve", cwd=daemon.directory)
    assert proc.returncode == 0, proc.stderr
    assert "\r" not in proc.stderr  # stderr is a pipe: plain lines
    progress = [line for line in proc.stderr.splitlines() if " frames, n=" in line]
    assert progress and progress[-1].startswith("  capture: 100% 8/8 frames, n=")
    assert proc.stdout.splitlines()[1].startswith("captured 8 frame(s)")


@pytest.mark.slow
def test_status_and_queue_without_a_daemon(short_dir):
    config = write_config(short_dir)
    proc = run_cli("status", "--config", str(config), cwd=short_dir)
    assert proc.returncode == 3 and "no capture daemon at" in proc.stderr and "Traceback" not in proc.stderr
    # capture falls back to driving the board directly
    proc = run_cli("capture", "--config", str(config), "-o", "direct.h5", "-q", "--no-solve", cwd=short_dir)
    assert proc.returncode == 0, proc.stderr and "queued on the capture daemon" not in proc.stderr
    assert (short_dir / "direct.h5").exists()


@pytest.mark.slow
def test_queue_cli_pause_cancel_resume(daemon):
    def queue(*args: str):
        return run_cli("queue", "--config", str(daemon.config), *args, cwd=daemon.directory)

    paused = queue("--pause")
    assert paused.returncode == 0 and paused.stdout.startswith("queue paused")
    with daemon.client() as client:
        job = client.submit({"frequencies": "2", "solve": False, "label": "to cancel"})
        assert "to cancel" in queue().stdout
        cancelled = queue("--cancel", str(job["id"]))
        assert cancelled.returncode == 0 and f"sweep {job['id']}: cancelled" in cancelled.stdout
        resumed = queue("--resume")
        assert resumed.returncode == 0 and resumed.stdout.startswith("queue running")
        assert client.status()["queue"]["paused"] is False
    missing = queue("--cancel", "99999")  # a refusal has its own exit code, not "device error"
    assert missing.returncode == 6 and "404 not_found" in missing.stderr and "Traceback" not in missing.stderr
    assert len(missing.stderr.strip().splitlines()) == 1
    listing = json.loads(queue("--json", "-n", "5").stdout)
    assert len(listing["sweeps"]) <= 5 and listing["total"] >= 1
    status = json.loads(run_cli("status", "--config", str(daemon.config), "--json", cwd=daemon.directory).stdout)
    assert status["pid"] == daemon.proc.pid
