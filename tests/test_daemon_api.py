"""What the daemon refuses, over its socket: paths outside the data root, oversized
and malformed bodies, bad plans, and callers outside the allowed group."""

from __future__ import annotations

import json
import os
import shutil
import socket
import subprocess
import tempfile
from collections.abc import Iterator
from pathlib import Path

import pytest
from test_daemon import Daemon, running_daemon, wait_sweep


@pytest.fixture(scope="module")
def daemon() -> Iterator[Daemon]:
    directory = Path(tempfile.mkdtemp(prefix="mpd-", dir="/tmp"))
    outside = directory / "outside"
    outside.mkdir()
    try:
        with running_daemon(directory, frequencies="4", max_body_bytes=4096) as d:
            d.data.mkdir(exist_ok=True)
            (d.data / "escape").symlink_to(outside, target_is_directory=True)
            (d.data / "dangling.h5").symlink_to(outside / "target.h5")
            yield d
    finally:
        shutil.rmtree(directory, ignore_errors=True)


def error_of(response) -> tuple[int, str, str]:
    body = response.json()
    return response.status_code, body["error"]["code"], body["error"]["message"]


@pytest.mark.parametrize(
    "output",
    [
        "../up.h5",
        "a/../../up.h5",
        "/etc/mpitof-escape.h5",
        "escape/through-symlink.h5",
        "dangling.h5",
        "escape/",
        "notes.txt",
        "nul\u0000.h5",
    ],
)
def test_output_paths_outside_the_data_root_are_refused(daemon, output):
    with daemon.http() as http:
        response = http.post("/v1/sweeps", json={"output": output})
    status, code, message = error_of(response)
    assert (status, code) == (403, "path_refused"), message
    assert not any((daemon.directory / "outside").iterdir())
    assert not Path("/etc/mpitof-escape.h5").exists()


def test_resume_outside_the_data_root_is_refused(daemon):
    with daemon.http() as http:
        response = http.post("/v1/sweeps", json={"resume": "../daemon.toml"})
    assert error_of(response)[:2] == (403, "path_refused")


def test_paths_inside_the_data_root_are_accepted(daemon):
    with daemon.http() as http:
        first = http.post("/v1/sweeps", json={"output": "sub/dir/ok.h5"})
        absolute = http.post("/v1/sweeps", json={"output": str(daemon.data / "abs.h5")})
        clash = http.post("/v1/sweeps", json={"output": "sub/dir/ok.h5"})
    assert first.status_code == 202 and absolute.status_code == 202
    assert error_of(clash)[:2] == (409, "exists")  # claimed by the queued plan
    with daemon.client() as client:
        for job in (first.json(), absolute.json()):
            assert wait_sweep(client, job["id"])["state"] == "done"
    assert (daemon.data / "sub/dir/ok.h5").is_file() and (daemon.data / "abs.h5").is_file()
    with daemon.http() as http:
        again = http.post("/v1/sweeps", json={"output": "abs.h5"})
    assert error_of(again)[:2] == (409, "exists")  # never overwritten


def test_oversized_body_is_refused_before_parsing(daemon):
    big = json.dumps({"label": "x" * 10_000})
    with daemon.http() as http:
        response = http.post("/v1/sweeps", content=big, headers={"content-type": "application/json"})
        status, code, _ = error_of(response)
        assert (status, code) == (413, "body_too_large")

        def chunks() -> Iterator[bytes]:  # streamed, no Content-Length
            yield b'{"label": "'
            for _ in range(10):
                yield b"y" * 1000
            yield b'"}'

        response = http.post("/v1/sweeps", content=chunks(), headers={"content-type": "application/json"})
        assert "content-length" not in response.request.headers
        assert error_of(response)[:2] == (413, "body_too_large")
        assert http.get("/v1/ping").status_code == 200  # the daemon carries on


def test_malformed_json_and_invalid_bodies_are_refused(daemon):
    with daemon.http() as http:
        post = lambda body, ctype="application/json": http.post(  # noqa: E731
            "/v1/sweeps", content=body, headers={"content-type": ctype}
        )
        status, code, message = error_of(post(b'{"frequencies": "4",'))
        assert (status, code) == (400, "malformed_json") and "not valid JSON" in message
        status, code, message = error_of(post(b'{"frequencies": "4", "rm -rf": 1}'))
        assert (status, code) == (422, "invalid_request") and "rm -rf" in message
        status, code, message = error_of(post(b'{"integration_time_us": "soon"}'))
        assert (status, code) == (422, "invalid_request") and "integration_time_us" in message
        status, code, _ = error_of(post(b'[1, 2]'))
        assert (status, code) == (422, "invalid_request")
        status, code, _ = error_of(post(b'{"frequencies": "4"}', ctype="text/plain"))
        assert (status, code) == (415, "unsupported_media_type")
        status, code, _ = error_of(post(b'{"repeat": 2, "output": "one.h5"}'))
        assert (status, code) == (422, "invalid_request")


def test_plans_outside_the_boards_limits_are_refused(daemon):
    with daemon.http() as http:
        status, code, message = error_of(http.post("/v1/sweeps", json={"frequencies": "1:90"}))
        assert (status, code) == (400, "invalid_plan") and "1..77" in message
        status, code, message = error_of(
            http.post("/v1/sweeps", json={"frequencies": "__import__('os').system('id')"})
        )
        assert (status, code) == (400, "invalid_plan") and "cannot read" in message
        status, code, message = error_of(
            http.post("/v1/sweeps", json={"frequencies": "4", "solve": True, "max_components": 3})
        )
        assert (status, code) == (400, "invalid_plan") and "2K+1" in message
        response = http.get("/v1/sweeps", params={"limit": -1})
        assert error_of(response)[:2] == (422, "invalid_request")
        response = http.get("/v1/nothing-here")
        assert error_of(response)[:2] == (404, "not_found")


def _client_as(uid: int, gid: int, sock: Path) -> subprocess.CompletedProcess:
    """``curl`` a request from a process with another uid and gid (no supplementary groups)."""

    def demote() -> None:
        os.setgroups([])
        os.setgid(gid)
        os.setuid(uid)

    return subprocess.run(
        ["curl", "-sS", "--unix-socket", str(sock), "-w", "\n%{http_code}", "http://localhost/v1/status"],
        capture_output=True, text=True, timeout=60, preexec_fn=demote, cwd="/",
    )


@pytest.mark.skipif(os.geteuid() != 0, reason="needs root to run a client under another uid")
@pytest.mark.skipif(shutil.which("curl") is None, reason="needs curl (apt-get install curl)")
def test_peer_credentials_outside_the_allowed_group_are_refused(daemon):
    nobody = 65534
    sock = daemon.socket
    os.chmod(daemon.directory, 0o755)  # mkdtemp made it 0700; let others reach the socket file
    os.chmod(sock.parent, 0o755)
    try:
        # The socket's mode (0660) keeps others out at connect()...
        out = _client_as(nobody, nobody, sock)
        assert out.returncode == 7 and out.stdout.endswith("000"), out.stderr  # could not connect
        # ...and with a looser mode, the SO_PEERCRED check still refuses them,
        os.chmod(sock, 0o666)
        out = _client_as(nobody, nobody, sock)
        body, _, status = out.stdout.rpartition("\n")
        assert status == "403", out.stdout + out.stderr
        assert json.loads(body)["error"]["code"] == "forbidden" and "uid 65534" in body
        # while a member of the allowed group (the daemon user's primary group) gets in.
        out = _client_as(nobody, os.getgid(), sock)
        assert out.stdout.rpartition("\n")[2] == "200", out.stdout + out.stderr
    finally:
        os.chmod(sock, 0o660)
        os.chmod(sock.parent, 0o750)
        os.chmod(daemon.directory, 0o700)


def test_socket_mode_and_group(daemon):
    info = os.stat(daemon.socket)
    assert oct(info.st_mode & 0o777) == "0o660"
    assert info.st_gid == os.getgid()
    probe = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    probe.connect(str(daemon.socket))
    probe.close()


@pytest.mark.parametrize(
    "body",
    [
        b'{"frequencies":"30000000"}',
        b'{"frequencies":"1:20000,1:20000"}',
        b'{"frequencies":"1:99999999999999999999999999"}',
        b'{"frequencies":"' + b"9" * 1990 + b'"}',
    ],
    ids=["count", "overlapping-ranges", "huge-integer", "long-number"],
)
def test_frequency_specs_that_would_expand_are_refused_as_bad_plans(daemon, body):
    with daemon.http() as http:
        response = http.post("/v1/sweeps", content=body, headers={"content-type": "application/json"})
        status, code, message = error_of(response)
        assert (status, code) == (400, "invalid_plan"), message
        assert "above the board's highest index 77" in message or "given twice" in message
        assert http.get("/v1/ping").status_code == 200  # and it carries on


@pytest.mark.parametrize("value", [10**30, 10**4000, 3.5, True])
def test_frequency_numbers_that_are_no_spec_are_refused(daemon, value):
    with daemon.http() as http:
        body = b'{"frequencies": ' + (json.dumps(value) if not isinstance(value, int) or isinstance(value, bool) else _digits(value)).encode() + b"}"
        response = http.post("/v1/sweeps", content=body, headers={"content-type": "application/json"})
        status, code, message = error_of(response)
        assert 400 <= status < 500 and code in ("invalid_plan", "invalid_request", "malformed_json"), (status, code)
        assert "frequencies" in message or code == "malformed_json"


def _digits(value: int) -> str:
    import sys

    old = sys.get_int_max_str_digits()
    sys.set_int_max_str_digits(0)
    try:
        return str(value)
    finally:
        sys.set_int_max_str_digits(old)
