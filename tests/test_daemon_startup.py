"""Starting the daemon: a stale socket is replaced, a second daemon is refused, leftovers
in the data root are found, TCP needs its token."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys

import httpx
import pytest
from clihelp import cli_env, one_line_error
from test_daemon import running_daemon, start_daemon, wait_sweep, write_config

ORPHAN = """
import sys
from mpitof.capture.store import SweepWriter
writer = SweepWriter.create(sys.argv[1], frequency_indices=[1, 2, 3], integration_time_us=1000.0,
                            height=120, width=160, source="emulator", device={}, config={})
writer.finish("aborted")
"""


def run_daemon_cli(directory, config) -> subprocess.CompletedProcess:
    """A daemon expected to refuse to start (it must exit by itself)."""
    return subprocess.run(
        [sys.executable, "-m", "mpitof", "daemon", "--config", str(config)],
        cwd=directory, env=cli_env(), capture_output=True, text=True, timeout=60, stdin=subprocess.DEVNULL,
    )


def startup_error(proc: subprocess.CompletedProcess) -> str:
    lines = [line for line in proc.stderr.splitlines() if not line.startswith("{")]  # JSON log lines aside
    assert "Traceback" not in proc.stderr, proc.stderr
    assert len(lines) == 1, proc.stderr
    return lines[0]


@pytest.mark.slow
def test_stale_socket_and_leftovers_are_found_at_start(short_dir):
    run = short_dir / "run"
    data = short_dir / "data"
    run.mkdir()
    data.mkdir()
    stale = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    stale.bind(str(run / "mpitof.sock"))  # bound, never accepting, closed: what a crash leaves
    stale.close()
    (data / "old.h5.tmp-999999").write_bytes(b"half a copy")  # from a rewrite killed long ago
    subprocess.run(  # an aborted sweep, written by a process now gone, that the journal does not know of
        [sys.executable, "-c", ORPHAN, str(data / "orphan.h5")], env=cli_env(), check=True, timeout=60
    )
    with running_daemon(short_dir) as daemon, daemon.client() as client:
        assert daemon.events("stale_socket_replaced")
        status = client.status()
        job = client.submit({"frequencies": "2"})
        assert wait_sweep(client, job["id"])["state"] == "done"
    assert not (data / "old.h5.tmp-999999").exists()
    [orphan] = status["incomplete"]
    assert orphan["path"] == str(data / "orphan.h5") and orphan["action"] == "reported"
    assert orphan["missing"] == 3 and "mpitof capture --resume" in orphan["hint"]


@pytest.mark.slow
def test_a_path_that_is_not_a_socket_is_refused(short_dir):
    (short_dir / "run").mkdir()
    (short_dir / "run" / "mpitof.sock").write_text("not a socket")
    proc = run_daemon_cli(short_dir, write_config(short_dir))
    assert proc.returncode == 3
    assert "exists and is not a socket" in startup_error(proc)
    assert (short_dir / "run" / "mpitof.sock").read_text() == "not a socket"  # left alone


@pytest.mark.slow
def test_a_second_daemon_is_refused(short_dir):
    with running_daemon(short_dir) as first:
        # Same device: the device lock refuses it.
        proc = run_daemon_cli(short_dir, first.config)
        assert proc.returncode == 3
        line = startup_error(proc)
        assert f"another mpitof daemon (pid {first.proc.pid}, emulator://paper?seed=1) already owns device" in line
        # Another device, same socket: the live socket refuses it.
        other = write_config(short_dir, device="emulator://paper?seed=2", name="other.toml")
        proc = run_daemon_cli(short_dir, other)
        assert proc.returncode == 3
        assert "another mpitof daemon is listening on" in startup_error(proc)
        with first.client() as client:  # the first one is unharmed
            assert client.ping()["pid"] == first.proc.pid
            assert wait_sweep(client, client.submit({"frequencies": "2"})["id"])["state"] == "done"


@pytest.mark.slow
def test_the_device_lock_ignores_the_socket_directory_and_the_urls_spelling(short_dir):
    """Two daemons with their own socket directories, and the device spelt two ways:
    the second is refused by the lock in the shared lock directory."""
    first_dir, second_dir = short_dir / "one", short_dir / "two"
    first_dir.mkdir()
    second_dir.mkdir()
    locks = str(short_dir / "locks")
    with running_daemon(first_dir, device="emulator://paper?seed=1&realtime=0", lock_directory=locks) as first:
        other = write_config(second_dir, device="emulator://Paper/?realtime=0&seed=1", lock_directory=locks)
        proc = run_daemon_cli(second_dir, other)
        assert proc.returncode == 3, proc.stderr
        line = startup_error(proc)
        assert f"(pid {first.proc.pid}, emulator://paper?seed=1&realtime=0) already owns device" in line
        assert not (second_dir / "run" / "mpitof.sock").exists()
        with first.client() as client:
            assert client.ping()["pid"] == first.proc.pid


@pytest.mark.slow
def test_tcp_needs_the_bearer_token(short_dir):
    token = "s3cret-token-for-the-tests"
    token_file = short_dir / "token"
    token_file.write_text(token + "\n")
    os.chmod(token_file, 0o600)
    daemon = start_daemon(short_dir, tcp_enabled=True, tcp_port=0, tcp_token_file=str(token_file))
    try:
        [listening] = daemon.events("tcp_listening")
        base = f"http://127.0.0.1:{listening['port']}"
        with httpx.Client(base_url=base) as http:
            denied = http.get("/v1/status")
            assert denied.status_code == 401 and denied.json()["error"]["code"] == "unauthorized"
            assert denied.headers["www-authenticate"].startswith("Bearer")
            wrong = http.get("/v1/status", headers={"Authorization": "Bearer not-the-token"})
            assert wrong.status_code == 401
            auth = {"Authorization": f"Bearer {token}"}
            assert http.get("/v1/status", headers=auth).status_code == 200
            assert http.get("/metrics", headers=auth).status_code == 200
            assert http.get("/metrics").status_code == 401
            job = http.post("/v1/sweeps", json={"frequencies": "2"}, headers=auth)
            assert job.status_code == 202
        with daemon.client() as client:  # the Unix socket needs no token
            assert wait_sweep(client, job.json()["id"])["state"] == "done"
    finally:
        code, _ = daemon.stop(signal.SIGINT)
    assert code == 0


@pytest.mark.parametrize(
    ("settings", "expected"),
    [
        ({"tcp_enabled": True}, "tcp_enabled needs tcp_token_file"),
        pytest.param({"tcp_enabled": True, "tcp_token_file": "TOKEN"}, "accessible by others", marks=pytest.mark.slow),
        pytest.param({"queue_size": 0}, "daemon.queue_size", marks=pytest.mark.slow),
        pytest.param({"resume_incomplete": "maybe"}, "daemon.resume_incomplete", marks=pytest.mark.slow),
        pytest.param({"allowed_group": "no-such-group-here"}, "no group named 'no-such-group-here'", marks=pytest.mark.slow),
    ],
)
def test_bad_daemon_settings_are_one_line_errors(short_dir, settings, expected):
    token = short_dir / "token"
    token.write_text("a-token-long-enough-for-the-check")
    os.chmod(token, 0o644)
    settings = {k: (str(token) if v == "TOKEN" else v) for k, v in settings.items()}
    proc = run_daemon_cli(short_dir, write_config(short_dir, **settings))
    assert proc.returncode == 2, proc.stderr
    assert expected in one_line_error(proc)
