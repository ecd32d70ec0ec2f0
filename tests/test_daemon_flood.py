"""Slow, idle and too many connections: a small flood against a real daemon with the
descriptor limit systemd gives a service (``RLIMIT_NOFILE`` 1024).  The timeouts and
caps are configured small here; ``benchmarks/daemon_flood.py`` times the full one."""

from __future__ import annotations

import asyncio
import errno
import io
import json
import os
import resource
import shutil
import socket
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest
from clihelp import cli_env
from test_daemon import WAIT_S, reap_daemons, start_daemon, wait_for

#: A daemon under a descriptor limit and a flood of sockets: the fast subset keeps
#: test_daemon.py's live daemon; benchmarks/daemon_flood.py times the full flood.
pytestmark = pytest.mark.slow

PARTIAL = b"GET /v1/status HTTP/1.1\r\nHost: localhost\r\nX-Slow: "


def _limit_fds() -> None:
    resource.setrlimit(resource.RLIMIT_NOFILE, (1024, 1024))


def _read_all(sock: socket.socket) -> bytes:
    """Everything until the daemon closes the connection."""
    sock.settimeout(WAIT_S)
    data = b""
    while True:
        try:
            chunk = sock.recv(65536)
        except ConnectionResetError:
            break
        if not chunk:
            break
        data += chunk
    sock.close()
    return data


def _json_error(reply: bytes) -> tuple[int, str]:
    head, _, body = reply.partition(b"\r\n\r\n")
    assert b"content-type: application/json" in head.lower(), reply
    return int(head.split(b" ", 2)[1]), json.loads(body)["error"]["code"]


@pytest.fixture(scope="module")
def flooded():
    """One daemon for the module: each test leaves it as it found it (the timeouts
    close what a test opened)."""
    short_dir = Path(tempfile.mkdtemp(prefix="mpd-", dir="/tmp"))
    token = short_dir / "token"
    token.write_text("a-token-for-the-flood-tests\n")
    os.chmod(token, 0o600)
    daemon = start_daemon(
        short_dir, preexec_fn=_limit_fds, tcp_enabled=True, tcp_port=0, tcp_token_file=str(token),
        header_timeout_s=1.0, body_timeout_s=1.0, max_connections_tcp=8, max_connections_unix=16,
    )
    try:
        yield daemon, daemon.events("tcp_listening")[0]["port"]
        assert daemon.stop()[0] == 0, daemon.log()
        daemon.events()  # every stderr line is JSON
    finally:
        reap_daemons(short_dir)
        shutil.rmtree(short_dir, ignore_errors=True)


def test_a_tcp_flood_neither_starves_the_socket_nor_lingers(flooded):
    daemon, port = flooded
    tcp = []
    for _ in range(40):  # five times the TCP cap, partial request heads
        s = socket.create_connection(("127.0.0.1", port), timeout=WAIT_S)
        s.sendall(PARTIAL)
        tcp.append(s)
    idle = []
    for _ in range(10):  # idle Unix connections, under the Unix cap
        s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        s.connect(str(daemon.socket))
        idle.append(s)
    with daemon.client() as client:  # authorised, during the flood
        assert client.status()["state"] == "running"
        job = client.submit({"frequencies": "2"})
    replies = [_read_all(s) for s in tcp]
    kinds = sorted(_json_error(r) for r in replies)
    busy = [k for k in kinds if k == (503, "busy")]
    timed_out = [k for k in kinds if k == (408, "request_timeout")]
    # Over the cap: busy at once; the admitted ones (8 at a time) at the timeout.
    assert len(busy) + len(timed_out) == 40 and len(timed_out) >= 8 and len(busy) >= 1, kinds
    assert all(_read_all(s) == b"" for s in idle)  # idle ones closed, silently, after the timeout
    with daemon.client() as client:
        assert wait_for(lambda: client.sweep(job["id"])["state"] == "done", "the sweep")
        metrics = client.metrics()
    assert daemon.events("connections_refused")[0]["listener"] == "tcp"
    samples = dict(line.rsplit(" ", 1) for line in metrics.splitlines() if line and not line.startswith("#"))
    assert float(samples['mpitof_connections_refused_total{listener="tcp"}']) == len(busy)
    assert float(samples["mpitof_connections_timed_out_total"]) >= len(timed_out) + 10  # + the idle Unix ones
    assert float(samples['mpitof_connections_open{listener="unix"}']) >= 1  # this very request


def test_the_unix_cap_answers_busy_and_frees_with_the_timeout(flooded):
    daemon, _ = flooded
    idle = []
    for _ in range(16):
        s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        s.connect(str(daemon.socket))
        idle.append(s)
    extra = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    extra.connect(str(daemon.socket))
    extra.sendall(b"GET /v1/ping HTTP/1.1\r\nHost: localhost\r\n\r\n")
    assert _json_error(_read_all(extra)) == (503, "busy")
    assert all(_read_all(s) == b"" for s in idle)
    with daemon.client() as client:  # the idle ones timed out: room again
        assert client.ping()["ok"] is True


def test_a_slow_body_gets_408(flooded):
    daemon, _ = flooded
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.connect(str(daemon.socket))
    s.sendall(
        b"POST /v1/sweeps HTTP/1.1\r\nHost: localhost\r\nContent-Type: application/json\r\n"
        b"Content-Length: 50\r\n\r\n{\"frequ"
    )
    assert _json_error(_read_all(s)) == (408, "request_timeout")
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.connect(str(daemon.socket))
    s.sendall(b"NOT HTTP AT ALL\r\n\r\n")
    assert _json_error(_read_all(s)) == (400, "bad_request")  # uvicorn's own 400 is JSON too


def test_caps_shrink_under_a_small_descriptor_limit():
    """With a hard limit of 300 descriptors the caps are fitted under it, and say so."""
    code = (
        "import resource; resource.setrlimit(resource.RLIMIT_NOFILE, (300, 300)); "
        "from mpitof.daemon.logs import setup_logging; setup_logging(); "
        "from mpitof.daemon.server import fit_connection_caps; print(fit_connection_caps(512, 128))"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=cli_env(), timeout=60)
    caps = eval(done.stdout)  # noqa: S307 - a dict printed by the child
    [line] = [json.loads(line) for line in done.stderr.splitlines()]
    assert line["event"] == "connection_caps_reduced" and line["nofile"] == 300
    assert caps["unix"] + caps["tcp"] <= 300 - 256 and caps["unix"] > caps["tcp"] > 0
    raised = (
        "import resource; resource.setrlimit(resource.RLIMIT_NOFILE, (200, 2000)); "
        "from mpitof.daemon.server import fit_connection_caps; print(fit_connection_caps(512, 128)); "
        "print(resource.getrlimit(resource.RLIMIT_NOFILE)[0])"
    )
    out = subprocess.run([sys.executable, "-c", raised], capture_output=True, text=True, env=cli_env(), timeout=60)
    caps_line, soft = out.stdout.splitlines()
    assert eval(caps_line) == {"unix": 512, "tcp": 128} and int(soft) == 512 + 128 + 256  # noqa: S307


def test_event_loop_errors_are_json_and_rate_limited():
    """What asyncio reports when accept() runs out of descriptors: one JSON line per
    period, with the count of those left out, never a traceback per attempt."""
    from mpitof.daemon.logs import setup_logging
    from mpitof.daemon.server import LoopErrors

    stream = io.StringIO()
    setup_logging(stream=stream)
    loop = asyncio.new_event_loop()
    try:
        loop.set_exception_handler(LoopErrors(period_s=3600))
        emfile = OSError(errno.EMFILE, "Too many open files")
        for _ in range(500):
            loop.call_exception_handler({"message": "socket.accept() out of system resource", "exception": emfile})
        loop.call_exception_handler({"message": "another kind", "exception": ValueError("x")})
        logging_asyncio = __import__("logging").getLogger("asyncio")
        logging_asyncio.error("asyncio's own logger, through the root handler")
    finally:
        loop.close()
    lines = [json.loads(line) for line in stream.getvalue().splitlines()]
    errors = [line for line in lines if line["event"] == "event_loop_error"]
    assert len(errors) == 2 and errors[0]["errno"] == "EMFILE" and errors[0]["suppressed"] == 0
    assert lines[-1]["logger"] == "asyncio" and lines[-1]["event"] == "log"
