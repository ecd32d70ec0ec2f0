"""The daemon's small parts on their own: output paths, tokens, peer policy, the
systemd notifier, the device lock, the journal, metrics, log lines, request models."""

from __future__ import annotations

import json
import logging
import os
import socket

import pytest
from pydantic import ValidationError

from mpitof.daemon import metrics
from mpitof.daemon.lock import DeviceLock, device_identity
from mpitof.daemon.logs import JsonLineFormatter
from mpitof.daemon.models import SweepRequest
from mpitof.daemon.notify import Notifier
from mpitof.daemon.security import Peer, PeerPolicy, read_token, resolve_output_path, token_matches
from mpitof.daemon.state import Journal
from mpitof.errors import ConfigError, DaemonError


@pytest.fixture
def root(tmp_path):
    data = tmp_path / "data"
    (data / "sub").mkdir(parents=True)
    (tmp_path / "outside").mkdir()
    (data / "out").symlink_to(tmp_path / "outside", target_is_directory=True)
    (data / "inner").symlink_to(data / "sub", target_is_directory=True)
    return data.resolve()


@pytest.mark.parametrize(
    ("requested", "expected"),
    [
        ("a.h5", "a.h5"),
        ("sub/b.hdf5", "sub/b.hdf5"),
        ("inner/c.nxs", "sub/c.nxs"),  # a symlink that stays inside is fine
        ("./d.h5", "d.h5"),
        ("new/dir/e.h5", "new/dir/e.h5"),
    ],
)
def test_paths_inside_the_data_root(root, requested, expected):
    assert resolve_output_path(root, requested) == root / expected


def test_absolute_path_inside_the_data_root(root):
    assert resolve_output_path(root, str(root / "sub" / "x.h5")) == root / "sub" / "x.h5"
    assert resolve_output_path(root, str(root) + "/", directory=True) == root


@pytest.mark.parametrize(
    ("requested", "why"),
    [
        ("../x.h5", "'..'"),
        ("sub/../../x.h5", "'..'"),
        ("sub/..", "'..'"),
        ("/etc/x.h5", "outside the data root"),
        ("out/x.h5", "outside the data root"),
        ("x.txt", "must end in"),
        ("x", "must end in"),
        ("", "empty"),
        ("a\0.h5", "NUL"),
        ("a" * 2000 + ".h5", "longer than"),
    ],
)
def test_paths_refused(root, requested, why):
    with pytest.raises(DaemonError, match=why) as err:
        resolve_output_path(root, requested)
    assert (err.value.status_code, err.value.code) == (403, "path_refused")


def test_directory_paths(root):
    assert resolve_output_path(root, "sub/", directory=True) == root / "sub"
    with pytest.raises(DaemonError, match="outside"):
        resolve_output_path(root, "out/", directory=True)
    with pytest.raises(DaemonError, match="names the data root"):
        resolve_output_path(root, ".")


def test_bearer_tokens(tmp_path):
    token = "0123456789abcdef-token"
    assert token_matches(f"Bearer {token}", token)
    assert token_matches(f"bearer   {token} ", token)
    for header in (None, "", token, f"Basic {token}", f"Bearer {token}x", "Bearer"):
        assert not token_matches(header, token)
    path = tmp_path / "token"
    path.write_text(token + "\n")
    os.chmod(path, 0o640)
    assert read_token(path) == token
    os.chmod(path, 0o644)
    with pytest.raises(ConfigError, match="accessible by others"):
        read_token(path)
    os.chmod(path, 0o600)
    path.write_text("short")
    with pytest.raises(ConfigError, match="at least 16"):
        read_token(path)
    with pytest.raises(ConfigError, match="cannot read"):
        read_token(tmp_path / "missing")


def test_peer_policy():
    policy = PeerPolicy(allowed_gid=1234, daemon_uid=1000)
    assert policy.allows(Peer(pid=1, uid=0, gid=0, groups=frozenset({0})))
    assert policy.allows(Peer(pid=1, uid=1000, gid=1000, groups=frozenset({1000})))
    assert policy.allows(Peer(pid=1, uid=2000, gid=2000, groups=frozenset({2000, 1234})))
    assert not policy.allows(Peer(pid=1, uid=2000, gid=2000, groups=frozenset({2000})))
    assert not policy.allows(Peer(pid=-1, uid=-1, gid=-1, groups=frozenset()))


def test_notifier_environment():
    assert not Notifier({}).enabled and Notifier({}).notify(READY=1) is False
    n = Notifier({"NOTIFY_SOCKET": "@mpitof-test", "WATCHDOG_USEC": "4000000"})
    assert n.enabled and n._address == "\0mpitof-test" and n.watchdog_interval_s == 2.0
    assert Notifier({"WATCHDOG_USEC": "4000000", "WATCHDOG_PID": "1"}).watchdog_interval_s is None
    assert Notifier({"WATCHDOG_USEC": "4000000", "WATCHDOG_PID": str(os.getpid())}).watchdog_interval_s == 2.0
    assert Notifier({"WATCHDOG_USEC": "zero"}).watchdog_interval_s is None


def test_notifier_sends_and_never_blocks(tmp_path):
    address = str(tmp_path / "notify")
    receiver = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    receiver.bind(address)
    notifier = Notifier({"NOTIFY_SOCKET": address})
    try:
        assert notifier.notify(READY=1, STATUS="two\nlines")
        assert receiver.recv(100) == b"READY=1\nSTATUS=two lines"
        sent = [notifier.notify(WATCHDOG=1) for _ in range(500)]  # nobody reads: the queue fills
        assert not all(sent)  # dropped, not stuck (a blocking send would hang here)
    finally:
        notifier.close()
        receiver.close()
    gone = Notifier({"NOTIFY_SOCKET": str(tmp_path / "gone")})
    assert gone.notify(READY=1) is False
    gone.close()


def test_device_lock(tmp_path):
    first = DeviceLock(tmp_path, "usb://1209:0001?serial=A")
    assert first.path.name.startswith("device-usb-1209-0001-serial-A-") and first.path.suffix == ".lock"
    first.acquire()
    try:
        with pytest.raises(DaemonError, match=rf"another mpitof daemon \(pid {os.getpid()}, usb://1209:0001\?serial=A\) already owns"):
            DeviceLock(tmp_path, "usb://1209:0001?serial=A").acquire()
        with DeviceLock(tmp_path, "usb://1209:0001?serial=B"):  # another board of the same ID
            pass
        with pytest.raises(DaemonError, match="identity usb:1209:0001;"):
            DeviceLock(tmp_path, "usb://1209:1").acquire()  # any board of the ID: not while A is owned
    finally:
        first.release()
    with DeviceLock(tmp_path, "usb://1209:0001?serial=A"):
        pass
    with pytest.raises(DaemonError, match="cannot create lock file"):
        DeviceLock(tmp_path / "no" / "dir", "usb://").acquire()


@pytest.mark.parametrize(
    ("one", "other"),
    [
        ("usb://1209:0001", "usb://"),
        ("usb://1209:0001", "USB://1209:1"),
        ("usb://1209:0001?serial=X", "usb://1209:0001"),
        ("socket://localhost:7001", "socket://127.0.0.1:7001"),
        ("emulator://paper?seed=1&realtime=1", "emulator://PAPER?realtime=1&seed=1"),
        ("serial:///dev/null?baudrate=9600", "/dev/null"),
    ],
)
def test_one_device_under_two_spellings_is_one_lock(tmp_path, one, other):
    with DeviceLock(tmp_path, one):
        with pytest.raises(DaemonError, match="already owns device"):
            DeviceLock(tmp_path, other).acquire()
    with DeviceLock(tmp_path, other):  # released: the other spelling gets it
        pass


def test_a_serial_symlink_is_its_real_device(tmp_path):
    link = tmp_path / "by-id-board"
    link.symlink_to("/dev/null")
    assert device_identity(f"serial://{link}") == device_identity("/dev/null")
    assert device_identity("emulator://paper?seed=1") != device_identity("emulator://paper?seed=2")


def test_journal_survives_a_torn_line_and_compacts(tmp_path):
    journal = Journal(tmp_path / "state")
    journal.append({"id": 1, "state": "queued"})
    journal.append({"id": 2, "state": "queued"})
    journal.append({"id": 1, "state": "done"})
    journal.close()
    with journal.path.open("a") as fh:
        fh.write('{"id": 3, "sta')  # a crash in the middle of a line
    records = journal.load()
    assert records == {1: {"id": 1, "state": "done"}, 2: {"id": 2, "state": "queued"}}
    journal.compact(records.values())
    assert journal.path.read_text().count("\n") == 2 and journal.lines == 2
    journal.append({"id": 4, "state": "queued"})
    journal.close()
    assert set(Journal(tmp_path / "state").load()) == {1, 2, 4}


def test_metrics_text_is_well_formed():
    counters = metrics.Counters(frames=12, submitted=3, solve_seconds_sum=1.5, solve_seconds_count=2)
    counters.bump("sweeps", "complete")
    text = metrics.render(
        counters, driver={"retries": 4, "crc_errors": 1}, queue_depth=2, queue_capacity=16, paused=True,
        device_connected=False, solve_backlog=1, start_time_s=1.0e9,
    )
    declared = set()
    for line in text.splitlines():
        if line.startswith("# TYPE"):
            declared.add(line.split()[2])
        elif not line.startswith("#"):
            name, value = line.rsplit(" ", 1)
            float(value)
            base = name.split("{")[0]
            assert base in declared or base.rsplit("_", 1)[0] in declared, name
    assert "mpitof_driver_retries_total 4" in text and "mpitof_queue_paused 1" in text
    assert 'mpitof_sweeps_total{result="complete"} 1' in text and "mpitof_solve_seconds_count 2" in text


def test_log_lines_are_one_json_object_each():
    formatter = JsonLineFormatter()
    record = logging.LogRecord("mpitof.daemon", logging.WARNING, __file__, 1, "x", None, None)
    record.fields = {"event": "sweep_device", "error": "line one\nline two"}
    line = formatter.format(record)
    assert "\n" not in line
    data = json.loads(line)
    assert data["event"] == "sweep_device" and data["level"] == "warning" and data["error"].endswith("line two")
    other = logging.LogRecord("uvicorn.error", logging.INFO, __file__, 1, "Started %s", ("x",), None)
    assert json.loads(formatter.format(other))["message"] == "Started x"


def test_sweep_request_model():
    assert SweepRequest.model_validate({"frequencies": [1, 2, 5]}).frequencies == "1,2,5"
    assert SweepRequest.model_validate({"frequencies": 7}).frequencies == "7"
    for bad in (
        {"continuous": True, "repeat": 2},
        {"resume": "a.h5", "frequencies": "3"},
        {"repeat": 2, "output": "one.h5"},
        {"frequencies": True},
        {"frequencies": [1, "2"]},
        {"interval_s": -1},
        {"integration_time_us": 0},
        {"max_components": 9},
        {"method": "eval"},
        {"unknown": 1},
        {"label": "x" * 201},
    ):
        with pytest.raises(ValidationError):
            SweepRequest.model_validate(bad)
    assert SweepRequest.model_validate({"repeat": 2, "output": "dir/"}).repeat == 2


def test_reserved_hidden_and_long_paths(root):
    state = root / "state"
    with pytest.raises(DaemonError, match="state directory") as err:
        resolve_output_path(root, "state/x.h5", reserved=(state,))
    assert err.value.code == "path_refused"
    with pytest.raises(DaemonError, match="state directory"):
        resolve_output_path(root, "state/", directory=True, reserved=(state,))
    assert resolve_output_path(root, "stateless/x.h5", reserved=(state,)) == root / "stateless" / "x.h5"
    with pytest.raises(DaemonError, match="hidden directory '.cache'"):
        resolve_output_path(root, "sub/.cache/x.h5")
    assert resolve_output_path(root, ".x.h5") == root / ".x.h5"  # a hidden file is still scanned
    limit = os.pathconf(root, "PC_NAME_MAX")
    fits = "n" * (limit - 24 - 3) + ".h5"
    assert resolve_output_path(root, fits) == root / fits
    with pytest.raises(DaemonError, match="file name of"):
        resolve_output_path(root, "n" + fits)
    with pytest.raises(DaemonError, match="directory name of"):
        resolve_output_path(root, "d" * (limit + 1) + "/x.h5")
    assert resolve_output_path(root, "é" * 100 + ".h5").name.startswith("é")  # 200 bytes: fits
    with pytest.raises(DaemonError, match="file name of 2"):
        resolve_output_path(root, "é" * 120 + ".h5")  # 120 characters, 243 bytes


def test_symlink_loops_are_refused(root):
    (root / "loop").symlink_to(root / "loop")
    for path in ("loop/x.h5", "loop/deeper/x.h5"):
        with pytest.raises(DaemonError, match="symlink loop"):
            resolve_output_path(root, path)
    with pytest.raises(DaemonError, match="symlink loop"):
        resolve_output_path(root, "loop/", directory=True)


@pytest.mark.slow
@pytest.mark.parametrize("delay_s", [0.0, 0.3, 0.8])
def test_a_worker_stopped_mid_solve_leaves_at_once_without_a_plain_text_line(tmp_path, capfd, delay_s):
    """SIGTERM to the solver worker, at several points of a solve: status 143 (or the
    default action during its start-up), no
    "Exception ignored" or traceback on the daemon's JSON stderr, no temporary copy
    left, and the sweep file as it was."""
    import multiprocessing
    import signal
    import time

    import mpitof
    from mpitof.daemon.worker import _worker_main

    path = tmp_path / "s.h5"
    with mpitof.open_camera("emulator://paper?seed=3&width=80&height=60") as cam:
        cam.sweep(frequencies=77, integration_time_us=47_000.0, path=path)
    before = path.read_bytes()
    ctx = multiprocessing.get_context("spawn")
    parent, child = ctx.Pipe(duplex=True)
    proc = ctx.Process(target=_worker_main, args=(child,), daemon=True)
    proc.start()
    child.close()
    job = {"path": str(path), "max_components": 3, "method": "auto", "noise_sigma": None, "calibration": None}
    parent.send_bytes(json.dumps(job).encode())
    time.sleep(delay_s)  # where in the solve the signal lands; nothing is asserted on time
    os.kill(proc.pid, signal.SIGTERM)
    proc.join(30)
    assert proc.exitcode in (143, -signal.SIGTERM)  # -SIGTERM: stopped before its handler was installed
    err = capfd.readouterr().err
    assert "Exception ignored" not in err and "Traceback" not in err, err
    assert not list(tmp_path.glob("*.tmp-*"))
    if path.read_bytes() != before:  # the decomposition was written before the signal
        assert mpitof.load_sweep(path).decomposition is not None
