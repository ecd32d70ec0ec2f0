"""The daemon under what a lab throws at it, with real processes and real signals:
SIGTERM and ``kill -9`` in the middle of a sweep (then a restart that resumes or
reports it), a board reset and a USB unplug during a sweep, a write error (a file
size limit standing in for a full disk), and a solver worker that dies."""

from __future__ import annotations

import os
import resource
import shutil
import signal
import socket
import subprocess
import threading
import time
from pathlib import Path

import h5py
import numpy as np
import pytest
from clihelp import mpitof as run_cli
from clihelp import popen
from test_daemon import (
    reference_raw,
    running_daemon,
    start_daemon,
    wait_for,
    wait_sweep,
    write_config,
)

from mpitof.capture.sweep import load_sweep

#: Every test here runs real-time daemons through crashes and restarts (seconds each);
#: test_daemon.py keeps a live daemon in the fast subset.
pytestmark = pytest.mark.slow

# The ideal board: the references are taken on a simulated clock, and the real
# board's frames follow its temperature, hence its clock.
REALTIME = "emulator://paper?seed=3&realtime=1&model=ideal"
PLAN = list(range(1, 31))


@pytest.fixture(scope="module")
def reference():
    return reference_raw("emulator://paper?seed=3&model=ideal", PLAN, 20_000.0)


def frames_done(client, job_id: int) -> int:
    runs = client.sweep(job_id)["runs"]
    return runs[-1]["frames_done"] if runs else 0


def check_frames(path: Path, reference: np.ndarray) -> int:
    sweep = load_sweep(path)
    for raw, n in zip(sweep.raw, sweep.frequency_index, strict=True):
        np.testing.assert_array_equal(raw, reference[n - 1])
    return len(sweep)


class Notifications:
    """A stand-in for systemd's notification socket: collects datagrams in a thread."""

    def __init__(self, path: Path):
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(str(path))
        self.sock.settimeout(0.1)
        self.messages: list[str] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._collect, daemon=True)
        self._thread.start()

    def _collect(self) -> None:
        while not self._stop.is_set():
            try:
                self.messages.extend(self.sock.recv(4096).decode().split("\n"))
            except TimeoutError:
                continue

    def close(self) -> list[str]:
        self._stop.set()
        self._thread.join()
        self.sock.close()
        return self.messages


def test_sigterm_mid_sweep_then_restart_resumes(short_dir, reference):
    notify = Notifications(short_dir / "notify")
    env = {"NOTIFY_SOCKET": str(short_dir / "notify"), "WATCHDOG_USEC": "200000"}
    config = write_config(
        short_dir, device=REALTIME, frequencies="1:30", integration_time_us=20_000, solve=True, max_components=1
    )
    daemon = start_daemon(short_dir, config, env=env)
    with daemon.client() as client:
        job = client.submit({"output": "term.h5", "solve": True})
        queued = client.submit({"output": "after.h5", "solve": False})
        wait_for(lambda: frames_done(client, job["id"]) >= 5, "5 frames")
        wait_for(
            lambda: any(m.startswith("STATUS=capturing sweep") for m in notify.messages)
            and "WATCHDOG=1" in notify.messages,
            "STATUS and WATCHDOG notifications",
        )
    code, seconds = daemon.stop(signal.SIGTERM)
    print(f"SIGTERM to exit: {seconds:.2f} s")
    assert code == 0, daemon.log()
    messages = notify.close()
    assert "READY=1" in messages and "WATCHDOG=1" in messages and "STOPPING=1" in messages
    assert any(m.startswith("STATUS=capturing sweep") for m in messages)
    assert messages.index("READY=1") < messages.index("STOPPING=1")
    path = daemon.data / "term.h5"
    with h5py.File(path, "r") as h5:  # closed consistently: opens without swmr
        assert h5["entry"].attrs["status"] == "aborted"
    captured = check_frames(path, reference)
    assert 5 <= captured < 30
    assert not daemon.socket.exists()  # removed on the way out
    assert [e["event"] for e in daemon.events()][-1] == "stopped"
    assert daemon.events("stopped")[0]["clean"] is True

    # The next start resumes the interrupted sweep first, then runs the queued plan.
    daemon = start_daemon(short_dir, config, env=env, log_name="second.log")
    try:
        with daemon.client() as client:
            status = client.status()
            assert [(i["path"], i["action"]) for i in status["incomplete"]] == [(str(path), "resumed")]
            done = wait_sweep(client, job["id"])
            assert done["state"] == "done" and done["runs"][0]["attempts"] == 2
            assert done["runs"][0]["solve"]["state"] == "done"
            assert wait_sweep(client, queued["id"])["state"] == "done"
    finally:
        assert daemon.stop()[0] == 0
    assert check_frames(path, reference) == 30 and load_sweep(path).complete
    with h5py.File(path, "r") as h5:
        assert "decomposition" in h5["entry"] and len(h5["entry"].attrs["resumed"]) == 1


@pytest.mark.parametrize("policy", ["resume", "report"])
def test_kill_9_mid_sweep_then_restart(short_dir, reference, policy):
    config = write_config(
        short_dir, device=REALTIME, frequencies="1:30", integration_time_us=20_000, resume_incomplete=policy
    )
    daemon = start_daemon(short_dir, config)
    with daemon.client() as client:
        job = client.submit({"output": "killed.h5"})
        queued = client.submit({"frequencies": "2"})
        wait_for(lambda: frames_done(client, job["id"]) >= 4, "4 frames")
    daemon.kill()
    path = daemon.data / "killed.h5"
    assert daemon.socket.is_socket()  # left behind: stale
    before = check_frames(path, reference)  # every frame written before the kill is readable
    assert 4 <= before < 30

    daemon = start_daemon(short_dir, config, log_name="second.log")
    try:
        assert daemon.events("stale_socket_replaced")
        with daemon.client() as client:
            incomplete = client.status()["incomplete"]
            assert len(incomplete) == 1 and incomplete[0]["path"] == str(path)
            assert incomplete[0]["action"] == ("resumed" if policy == "resume" else "reported")
            assert incomplete[0]["missing"] == 30 - before
            assert wait_sweep(client, queued["id"])["state"] == "done"  # nothing lost from the queue
            done = wait_sweep(client, job["id"])
            if policy == "resume":
                assert done["state"] == "done" and done["runs"][0]["state"] == "complete"
                assert check_frames(path, reference) == 30 and load_sweep(path).complete
            else:
                assert done["state"] == "interrupted" and done["runs"][0]["state"] == "incomplete"
                assert f"mpitof capture --resume {path}" in done["runs"][0]["error"]
                assert load_sweep(path).status == "in_progress" and len(load_sweep(path)) == before
        if policy == "report":  # finished by hand, through the daemon
            proc = run_cli("capture", "--config", str(config), "--resume", str(path), "-q", cwd=short_dir)
            assert proc.returncode == 0, proc.stderr
            assert "queued on the capture daemon" in proc.stderr and "status=complete" in proc.stdout
            assert check_frames(path, reference) == 30
    finally:
        assert daemon.stop()[0] == 0


def test_interrupting_a_capture_through_the_daemon(short_dir, reference):
    config = write_config(short_dir, device=REALTIME, frequencies="1:30", integration_time_us=20_000)
    with running_daemon(short_dir, config=config) as daemon:
        path = daemon.data / "int.h5"
        with popen("capture", "--config", str(config), "-o", str(path), "--no-solve", cwd=short_dir) as proc:
            wait_for(lambda: path.exists() and _frames_on_disk(path) >= 3, "3 frames")
            proc.send_signal(signal.SIGINT)
            _, err = proc.communicate(timeout=60)
        assert proc.returncode == 130, err
        assert "capture interrupted after" in err and f"--resume {path}" in err and "Traceback" not in err
        with daemon.client() as client:
            assert client.sweeps()["sweeps"][-1]["state"] == "cancelled"
    with h5py.File(path, "r") as h5:
        assert h5["entry"].attrs["status"] == "aborted"
    assert 3 <= check_frames(path, reference) < 30


def _frames_on_disk(path: Path) -> int:
    try:
        return len(load_sweep(path))
    except Exception:  # noqa: BLE001 - being created
        return 0


@pytest.mark.parametrize(
    ("faults", "link_window_s", "what"),
    [
        ("reset_at:4", 5.0, "board_resets"),
        ("disconnect_at:4,disconnect_s:0.3", 5.0, "reconnects"),
        ("disconnect_at:5,disconnect_s:3", 0.3, "reopen"),
    ],
    ids=["board-reset", "usb-unplug-short", "usb-unplug-long"],
)
def test_device_faults_during_a_sweep(short_dir, faults, link_window_s, what):
    url = f"emulator+usb://paper?seed=4&model=ideal&faults={faults}"
    with running_daemon(
        short_dir, device=url, frequencies="1:12", link_reconnect_timeout_s=link_window_s
    ) as daemon, daemon.client() as client:
        done = wait_sweep(client, client.submit({"output": "faulty.h5"})["id"])
        status = client.status()
    run = done["runs"][0]
    assert done["state"] == "done" and run["state"] == "complete", done
    path = daemon.data / "faulty.h5"
    sweep = load_sweep(path)
    assert sweep.complete and list(sweep.frequency_index) == list(range(1, 13))
    np.testing.assert_array_equal(sweep.raw, reference_raw("emulator://paper?seed=4&model=ideal", list(range(1, 13)), 1000.0))
    if what == "reopen":  # the driver gave up inside the sweep: the daemon re-opened and resumed
        assert status["device"]["reopens"] >= 1 and run["attempts"] >= 2
        assert daemon.events("sweep_device") and daemon.events("sweep_resumed")
    else:  # the driver recovered inside the sweep
        assert status["driver"][what] >= 1 and run["attempts"] == 1


def _mount_small_tmpfs(path: Path, size: str) -> bool:
    path.mkdir(parents=True, exist_ok=True)
    if os.geteuid() != 0 or shutil.which("mount") is None:
        return False
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(path)], capture_output=True)
    return done.returncode == 0


@pytest.mark.parametrize("how", ["full-disk", "file-size-limit"])
def test_write_error_pauses_the_queue_and_resume_finishes(short_dir, how):
    """A full disk (a small tmpfs, where we may mount one) or a file size limit (the
    same StorageError path, anywhere) in the middle of a sweep."""
    data = short_dir / "data"
    preexec = None
    if how == "full-disk":
        if not _mount_small_tmpfs(data, "3m"):
            pytest.skip("cannot mount a small tmpfs here (needs root)")
        ballast = data / "ballast.bin"
        ballast.write_bytes(b"\0" * 2_300_000)

        def free_space() -> None:
            ballast.unlink()
    else:
        def preexec() -> None:
            signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # EFBIG instead of death; kept across exec
            resource.setrlimit(resource.RLIMIT_FSIZE, (600_000, resource.RLIM_INFINITY))

        def free_space() -> None:
            resource.prlimit(daemon.proc.pid, resource.RLIMIT_FSIZE, (resource.RLIM_INFINITY,) * 2)

    try:
        daemon = start_daemon(short_dir, preexec_fn=preexec, frequencies="1:12")
        try:
            with daemon.client() as client:
                job = client.submit({"output": "big.h5"})
                status = wait_for(lambda: (s := client.status())["queue"]["paused"] and s, "the queue to pause")
                reason = status["queue"]["pause_reason"]
                assert reason.startswith("storage error") and "big.h5" in reason
                assert ("disk is full" if how == "full-disk" else "file size limit") in reason
                partial = load_sweep(data / "big.h5")  # the frames written before are readable
                assert 0 < len(partial) < 12
                assert client.sweep(job["id"])["state"] == "queued"
                later = client.submit({"frequencies": "2"})
                time.sleep(0.3)
                assert client.sweep(later["id"])["state"] == "queued"  # nothing starts while paused
                free_space()
                client.resume()
                done = wait_sweep(client, job["id"])
                assert done["state"] == "done" and done["runs"][0]["attempts"] == 2
                assert wait_sweep(client, later["id"])["state"] == "done"
                assert "mpitof_storage_errors_total 1" in client.metrics()
        finally:
            assert daemon.stop()[0] == 0, daemon.log()
        sweep = load_sweep(data / "big.h5")
        assert sweep.complete and len(sweep) == 12
    finally:
        if how == "full-disk":
            subprocess.run(["umount", str(data)], check=False)


def test_a_dead_solver_fails_that_decomposition_only(short_dir):
    with running_daemon(short_dir, frequencies="1:30", solve=True, max_components=3) as daemon:
        with daemon.client() as client:
            # The grid OMP takes minutes on this frame: the kill lands mid-solve.
            first = client.submit({"output": "one.h5", "method": "omp"})
            second = client.submit({"output": "two.h5", "max_components": 1})
            status = wait_for(
                lambda: (s := client.status())["solver"]["running"] == str(daemon.data / "one.h5") and s,
                "the first decomposition to start",
                every=0.01,
            )
            os.kill(status["solver"]["worker_pid"], signal.SIGKILL)
            one = wait_sweep(client, first["id"])
            two = wait_sweep(client, second["id"])
            status = client.status()
    assert one["runs"][0]["state"] == "complete"
    assert one["runs"][0]["solve"]["state"] == "failed" and "died" in one["runs"][0]["solve"]["error"]
    assert two["runs"][0]["state"] == "complete" and two["runs"][0]["solve"]["state"] == "done"
    assert status["solver"]["failed"] == 1 and status["solver"]["done"] == 1
    with h5py.File(daemon.data / "one.h5", "r") as h5:
        assert h5["entry"].attrs["status"] == "complete" and "decomposition" not in h5["entry"]
    assert not list(daemon.data.glob("*.tmp-*"))

