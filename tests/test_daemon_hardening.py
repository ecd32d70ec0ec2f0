"""The daemon against what hostile or unlucky clients send it, and what a full state
disk does to it: every answer a documented JSON error, accepted meaning journaled,
a pause that survives a restart, strict request types, and the API's own document."""

from __future__ import annotations

import json
import os
import resource
import shutil
import subprocess
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from clihelp import mpitof as run_cli
from test_daemon import (
    Daemon,
    running_daemon,
    start_daemon,
    wait_for,
    wait_sweep,
)

from mpitof.daemon.models import ErrorDetail

#: The error codes ``docs/daemon.md`` and the model document.
DOCUMENTED = {
    code.strip("`, ")
    for code in (ErrorDetail.model_fields["code"].description or "").replace("\n", " ").split("``")[1::2]
}


@pytest.fixture(scope="module")
def daemon() -> Iterator[Daemon]:
    directory = Path(tempfile.mkdtemp(prefix="mpd-", dir="/tmp"))
    try:
        with running_daemon(directory, frequencies="4") as d:
            d.data.mkdir(exist_ok=True)
            (d.data / "loop").symlink_to(d.data / "loop")
            (d.data / "a").symlink_to(d.data / "b")
            (d.data / "b").symlink_to(d.data / "a")
            yield d
    finally:
        shutil.rmtree(directory, ignore_errors=True)


def post(daemon: Daemon, body: bytes | dict, path: str = "/v1/sweeps"):
    content = body if isinstance(body, bytes) else json.dumps(body).encode()
    with daemon.http() as http:
        return http.post(path, content=content, headers={"content-type": "application/json"})


def error_of(response) -> tuple[int, str, str]:
    assert response.headers["content-type"] == "application/json", response.text
    body = response.json()
    assert body["error"]["code"] in DOCUMENTED, body
    return response.status_code, body["error"]["code"], body["error"]["message"]


def test_the_documented_codes_are_known():
    assert {"malformed_json", "invalid_plan", "internal", "storage", "request_timeout", "busy"} <= DOCUMENTED
    assert "error" not in DOCUMENTED


@pytest.mark.parametrize(
    ("body", "status", "code"),
    [
        ({"output": "loop/x.h5"}, 403, "path_refused"),  # a symlink loop in the data root
        ({"output": "loop/"}, 403, "path_refused"),
        ({"output": "a/deeper/x.h5"}, 403, "path_refused"),  # a two-link loop
        ({"resume": "loop/x.h5"}, 403, "path_refused"),
        ({"frequencies": "9" * 30}, 400, "invalid_plan"),  # an integer that overflows
        ({"frequencies": "1:" + "9" * 30}, 400, "invalid_plan"),
        ({"frequencies": "2,3:" + "9" * 25}, 400, "invalid_plan"),
        (b'{"repeat": ' + b"9" * 5000 + b"}", 400, "malformed_json"),  # past Python's int digits limit
        (b"[" * 20_000 + b"]" * 20_000, 400, "malformed_json"),  # nesting past the recursion limit
        (b'{"label": "\xff\xfe"}', 400, "malformed_json"),  # not UTF-8
        (b'{"label": "x"', 400, "malformed_json"),
        (b"\x00\x01\x02", 400, "malformed_json"),
    ],
)
def test_what_gave_plain_text_500s_is_a_documented_json_error(daemon, body, status, code):
    got = error_of(post(daemon, body))
    assert got[:2] == (status, code), got
    with daemon.http() as http:
        assert http.get("/v1/ping").status_code == 200  # it goes on serving


def test_a_memory_error_is_a_documented_json_error(daemon):
    """Under an address-space limit, a plan that expands past it: a JSON answer, and
    the daemon goes on serving (the limit set on the running daemon, after its worker
    started)."""
    d = daemon
    if True:
        size_kb = next(
            int(line.split()[1]) for line in Path(f"/proc/{d.proc.pid}/status").read_text().splitlines()
            if line.startswith("VmSize:")
        )
        limit = (size_kb + 400_000) * 1024
        resource.prlimit(d.proc.pid, resource.RLIMIT_AS, (limit, resource.RLIM_INFINITY))
        try:
            got = error_of(post(d, {"frequencies": "1:400000000"}))
            assert got[:2] == (400, "invalid_plan"), got
        finally:
            resource.prlimit(d.proc.pid, resource.RLIMIT_AS, (resource.RLIM_INFINITY,) * 2)
        with d.http() as http:
            assert http.get("/v1/ping").status_code == 200
        d.events()  # every line JSON


def test_any_unexpected_exception_is_the_json_500(tmp_path):
    """The catch-all around the application, on the real app and service: whatever a
    route raises becomes 500 ``internal`` and one ``request_failed`` line."""
    import asyncio
    import io

    import httpx

    from mpitof.config import Config
    from mpitof.daemon.app import create_app
    from mpitof.daemon.logs import setup_logging
    from mpitof.daemon.security import PeerPolicy
    from mpitof.daemon.service import CaptureService
    from mpitof.daemon.state import Journal

    stream = io.StringIO()
    setup_logging(stream=stream)
    service = CaptureService(
        Config(), data_root=tmp_path, journal=Journal(tmp_path / ".mpitof"), socket_path=tmp_path / "s"
    )
    app = create_app(service, policy=PeerPolicy(os.getgid()), max_body_bytes=4096)
    inner = app.app.app  # CatchAllMiddleware -> GuardMiddleware -> FastAPI
    failures = {
        "memory": MemoryError(),
        "overflow": OverflowError("int too large to convert to float"),
        "recursion": RecursionError("maximum recursion depth exceeded"),
        "loop": RuntimeError("Symlink loop from '/data/loop'"),
        "key": KeyError("entry"),
    }
    def failing(exc: BaseException):
        def route() -> None:
            raise exc

        return route

    for name, exc in failures.items():
        inner.add_api_route(f"/v1/fail-{name}", failing(exc), methods=["GET"])

    async def calls() -> list[httpx.Response]:
        transport = httpx.ASGITransport(app=app, raise_app_exceptions=True)
        async with httpx.AsyncClient(transport=transport, base_url="http://daemon") as client:
            return [await client.get(f"/v1/fail-{name}") for name in failures]

    responses = asyncio.run(calls())
    for response in responses:
        assert response.status_code == 500 and response.json()["error"]["code"] == "internal", response.text
    lines = [json.loads(line) for line in stream.getvalue().splitlines()]
    failed = [line for line in lines if line["event"] == "request_failed"]
    assert [line["path"] for line in failed] == [f"/v1/fail-{name}" for name in failures]
    assert all("Traceback" in line["traceback"] for line in failed)
    service.close(1.0)


# --------------------------------------------------------------------------- refusals


@pytest.mark.parametrize(
    ("body", "field"),
    [
        ({"integration_time_us": True}, "integration_time_us"),
        ({"integration_time_us": "1000"}, "integration_time_us"),
        ({"solve": "yes"}, "solve"),
        ({"solve": 1}, "solve"),
        ({"continuous": "true"}, "continuous"),
        ({"repeat": 2.0}, "repeat"),
        ({"repeat": True}, "repeat"),
        ({"max_components": "3"}, "max_components"),
        ({"interval_s": False}, "interval_s"),
        ({"label": 7}, "label"),
        ({"output": ["x.h5"]}, "output"),
    ],
)
def test_lax_coercions_are_refused(daemon, body, field):
    status, code, message = error_of(post(daemon, body))
    assert (status, code) == (422, "invalid_request") and field in message


def test_strict_types_still_take_plain_json(daemon):
    response = post(daemon, {"integration_time_us": 1000, "solve": False, "repeat": 1, "frequencies": [1, 2]})
    assert response.status_code == 202, response.text
    with daemon.client() as client:
        assert wait_sweep(client, response.json()["id"])["state"] == "done"


@pytest.mark.parametrize(
    ("output", "why"),
    [
        ("a" * 300 + ".h5", "NAME_MAX"),
        ("b" * 240 + ".h5", "temporary copy"),  # fits NAME_MAX, but not its rewrite's copy
        ("d" * 256 + "/x.h5", "directory name"),
        ("e" * 256 + "/", "directory name"),
        (".mpitof/x.h5", "state directory"),
        (".mpitof/", "state directory"),
        (".hidden/x.h5", "hidden directory"),
        ("sub/.hidden/", "hidden directory"),
    ],
)
def test_outputs_that_would_fail_later_are_refused_now(daemon, output, why):
    status, code, message = error_of(post(daemon, {"output": output}))
    assert (status, code) == (403, "path_refused") and why in message
    assert not (daemon.data / ".mpitof" / "x.h5").exists()


def test_a_long_name_that_fits_is_captured(daemon):
    name = "c" * 200 + ".h5"
    response = post(daemon, {"output": name})
    assert response.status_code == 202, response.text
    with daemon.client() as client:
        assert wait_sweep(client, response.json()["id"])["state"] == "done"
    assert (daemon.data / name).is_file()


def test_a_405_names_the_allowed_methods(daemon):
    with daemon.http() as http:
        response = http.delete("/v1/sweeps")
        assert error_of(response)[:2] == (405, "method_not_allowed")
        assert set(response.headers["allow"].replace(" ", "").split(",")) == {"GET", "POST"}
        response = http.get("/v1/queue/pause")
        assert error_of(response)[:2] == (405, "method_not_allowed") and response.headers["allow"] == "POST"
        assert "GET is not allowed" in error_of(response)[2]


def test_the_openapi_document_declares_the_real_errors(daemon):
    with daemon.http() as http:
        spec = http.get("/openapi.json").json()
    schemas = spec["components"]["schemas"]
    assert "HTTPValidationError" not in schemas and "ValidationError" not in schemas
    ref = {"$ref": "#/components/schemas/ErrorBody"}
    submit = spec["paths"]["/v1/sweeps"]["post"]["responses"]
    for status in ("400", "401", "403", "409", "413", "415", "422", "429", "500", "503", "507"):
        assert submit[status]["content"]["application/json"]["schema"] == ref, status
    for path, methods in spec["paths"].items():
        for method, operation in methods.items():
            assert {"401", "403", "500"} <= set(operation["responses"]), (path, method)
    assert spec["components"]["securitySchemes"]["bearer"] == {
        "type": "http", "scheme": "bearer", "description": spec["components"]["securitySchemes"]["bearer"]["description"],
    }
    assert {"bearer": []} in spec["security"] and {} in spec["security"]


def test_loopback_addresses():
    from mpitof.daemon.server import is_loopback

    for host in ("127.0.0.1", "127.1.2.3", "::1", "[::1]", "localhost"):
        assert is_loopback(host), host
    for host in ("0.0.0.0", "::", "192.0.2.7", "lab-pc.example"):
        assert not is_loopback(host), host


# --------------------------------------------------------------------------- the journal


def _mount_tmpfs(path: Path, size: str) -> bool:
    path.mkdir(parents=True, exist_ok=True)
    if os.geteuid() != 0 or shutil.which("mount") is None:
        return False
    return subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(path)], capture_output=True).returncode == 0


def _fill(directory: Path) -> Path:
    """Fill the file system of ``directory`` to the last byte; return the ballast file."""
    ballast = directory / "ballast.bin"
    with ballast.open("wb", buffering=0) as fh:
        for size in (1 << 20, 1 << 14, 1 << 10, 64, 1):
            while True:
                try:
                    fh.write(b"\0" * size)
                except OSError:
                    break
    return ballast


@pytest.mark.slow
def test_a_full_state_disk_refuses_plans_instead_of_accepting_them(short_dir):
    """A real full file system under the state directory: while the journal cannot be
    written, a plan is answered 507 ``storage`` and is not queued; every plan answered
    202 is in the journal on disk; once space is free, plans are accepted again."""
    state = short_dir / "state"
    if not _mount_tmpfs(state, "256k"):
        pytest.skip("cannot mount a small tmpfs here (needs root)")
    try:
        with running_daemon(short_dir, frequencies="2", state_directory=str(state)) as d:
            with d.client() as client:
                client.pause()  # nothing runs: the journal only grows by the plans
                ballast = _fill(state)
                accepted, refused = [], None
                for _ in range(50):  # the journal's last page may still take a few lines
                    response = post(d, {"frequencies": "2", "label": "x" * 150})
                    if response.status_code != 202:
                        refused = response
                        break
                    accepted.append(response.json()["id"])
                assert refused is not None, "the journal never filled"
                status, code, message = error_of(refused)
                assert (status, code) == (507, "storage") and "journal" in message
                listed = [job["id"] for job in client.sweeps()["sweeps"]]
                assert listed == accepted  # the refused plan is nowhere
                on_disk = {json.loads(line).get("id") for line in (state / "journal.jsonl").read_text().splitlines()}
                assert set(accepted) <= on_disk
                assert "mpitof_sweeps_refused_total{reason=\"storage\"} 1" in client.metrics()
                ballast.unlink()
                again = post(d, {"frequencies": "2"})
                assert again.status_code == 202, again.text
                client.resume()
                for job_id in [*accepted, again.json()["id"]]:
                    assert wait_sweep(client, job_id)["state"] == "done"
            assert d.events("journal_write_failed") and d.events("sweep_refused_storage")
    finally:
        subprocess.run(["umount", str(state)], check=False)


@pytest.mark.slow
def test_the_pause_survives_a_restart(short_dir):
    daemon = start_daemon(short_dir, frequencies="2")
    with daemon.client() as client:
        client.pause()
        job = client.submit({"frequencies": "2"})
    assert daemon.stop()[0] == 0, daemon.log()
    daemon = start_daemon(short_dir, daemon.config, log_name="second.log")
    try:
        with daemon.client() as client:
            queue = client.status()["queue"]
            assert queue["paused"] is True and queue["pause_reason"] == "paused by request"
            time.sleep(0.3)
            assert client.sweep(job["id"])["state"] == "queued"  # still held
            client.resume()
            assert wait_sweep(client, job["id"])["state"] == "done"
        assert daemon.events("queue_paused")[0]["restored"] is True
    finally:
        assert daemon.stop()[0] == 0
    # The resume is journaled too: the last queue record says "running".
    records = [json.loads(line) for line in (daemon.data / ".mpitof" / "journal.jsonl").read_text().splitlines()]
    assert [r for r in records if r.get("kind") == "queue"][-1]["paused"] is False


# --------------------------------------------------------------------------- small things


@pytest.mark.slow
def test_a_solving_plan_says_so_while_it_captures(short_dir):
    with running_daemon(
        short_dir, device="emulator://paper?seed=3&realtime=1", frequencies="1:6", integration_time_us=20_000,
        solve=True, max_components=1,
    ) as d:
        with d.client() as client:
            client.pause()
            job = client.submit({"output": "solved.h5"})
            plain = client.submit({"output": "plain.h5", "solve": False})
            listing = run_cli("queue", "--config", str(d.config), cwd=d.directory).stdout.splitlines()
            assert listing[1].split()[4] == "planned" and listing[2].split()[4] == "off", listing
            client.resume()
            run = wait_for(
                lambda: (r := client.sweep(job["id"])["runs"]) and r[0]["state"] == "capturing" and r[0], "capture",
                every=0.01,
            )
            assert run["solve"]["state"] == "planned"
            done = wait_sweep(client, job["id"])
            assert done["runs"][0]["solve"]["state"] == "done"
            run = done["runs"][0]
            assert run["frames_captured"] == run["frames_total"] == 6 and "frames_captured_s" not in run
            assert wait_sweep(client, plain["id"])["runs"][0]["solve"]["state"] == "off"
            cancelled = client.submit({"output": "cut.h5"})
            wait_for(lambda: client.sweep(cancelled["id"])["runs"], "the third capture")
            client.cancel(cancelled["id"])
            ended = wait_sweep(client, cancelled["id"])
            assert ended["runs"][0]["state"] in ("aborted", "failed", "complete")
            if ended["runs"][0]["state"] != "complete":
                assert ended["runs"][0]["solve"]["state"] == "skipped"


def test_many_supplementary_groups_come_from_so_peergroups(tmp_path):
    """A peer with more groups than Python's getsockopt buffer holds (ERANGE, then the
    larger buffer); the groups are those of connect() time."""
    if os.geteuid() != 0:
        pytest.skip("needs root to give a process 300 groups")
    import socket as socketlib

    from mpitof.daemon.security import peer_credentials

    path = str(tmp_path / "s")
    server = socketlib.socket(socketlib.AF_UNIX, socketlib.SOCK_STREAM)
    server.bind(path)
    server.listen(1)
    groups = list(range(20_000, 20_300))
    code = (
        "import os, socket, sys; os.setgroups(%r); s = socket.socket(socket.AF_UNIX); s.connect(%r); "
        "os.setgroups([]); sys.stdin.read()" % (groups, path)
    )
    import sys

    child = subprocess.Popen([sys.executable, "-c", code], stdin=subprocess.PIPE)
    try:
        conn, _ = server.accept()
        time.sleep(0.2)  # the child has dropped its groups by now: the answer is connect()'s
        peer = peer_credentials(conn)
        assert peer is not None and peer.pid == child.pid
        assert set(groups) <= peer.groups and peer.gid in peer.groups
        conn.close()
    finally:
        child.communicate(b"", timeout=10)
        server.close()


@pytest.mark.slow
def test_a_tcp_listener_off_loopback_is_warned_about(short_dir):
    """Bound to 0.0.0.0 inside a network namespace of its own (only a loopback
    device, so nothing is reachable from outside): one warning line at start."""
    import signal
    import sys

    from clihelp import cli_env
    from test_daemon import write_config

    if shutil.which("unshare") is None or subprocess.run(["unshare", "-n", "true"]).returncode != 0:
        pytest.skip("cannot make a network namespace here (needs unshare and root)")
    token = short_dir / "token"
    token.write_text("a-token-for-the-namespace-test\n")
    os.chmod(token, 0o600)
    config = write_config(short_dir, tcp_enabled=True, tcp_host="0.0.0.0", tcp_port=0, tcp_token_file=str(token))
    log = short_dir / "daemon.log"
    with log.open("wb") as err:
        proc = subprocess.Popen(
            ["unshare", "-n", sys.executable, "-m", "mpitof", "daemon", "--config", str(config)],
            cwd=short_dir, env=cli_env(), stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=err,
        )
    try:
        events = lambda: [json.loads(line) for line in log.read_text().splitlines()]  # noqa: E731
        wait_for(lambda: any(e["event"] == "ready" for e in events()) or proc.poll() is not None, "ready")
        [warning] = [e for e in events() if e["event"] == "tcp_not_loopback"]
        assert warning["level"] == "warning" and warning["host"] == "0.0.0.0"
    finally:
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=60) == 0, log.read_text()


def test_the_shipped_unit_and_udev_rule():
    repo = Path(__file__).resolve().parents[1]
    for name in ("mpitof.service", "99-mpitof.rules"):
        assert (repo / "configs" / name).read_bytes() == (repo / "mpitof" / "data" / name).read_bytes(), name
    lines = [line for line in (repo / "configs" / "mpitof.service").read_text().splitlines() if "=" in line and not line.startswith("#")]
    unit: dict[str, list[str]] = {}
    for line in lines:
        key, _, value = line.partition("=")
        unit.setdefault(key, []).append(value)
    assert unit["ExecStart"][0].startswith("/opt/mpitof/bin/mpitof daemon")  # not under /home: ProtectHome
    assert unit["ProtectHome"] == ["yes"] and int(unit["LimitNOFILE"][0]) >= 1024 + 512
    assert "-/run/lock" in unit["ReadWritePaths"][0].split()  # the default [daemon] lock_directory
    assert "char-usb_device rw" in unit["DeviceAllow"] and unit["CapabilityBoundingSet"] == [""]
    analyze = shutil.which("systemd-analyze")
    if analyze is not None:
        out = subprocess.run(
            [analyze, "security", "--offline=yes", str(repo / "configs" / "mpitof.service")],
            capture_output=True, text=True, timeout=60,
        ).stdout
        score = float(out.rsplit("Overall exposure level for mpitof.service:", 1)[1].split()[0])
        assert score <= 2.0, out
