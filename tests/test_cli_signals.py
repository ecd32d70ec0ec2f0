"""SIGINT and SIGTERM end ``mpitof`` with one line and exit code 130 in every phase.

Real subprocesses and real signals.  Each test waits for the phase it wants (an
output line, a file, a connection, or a line printed by a probe on the import or
the write it pauses at) before it sends the signal.

The probe is a ``sitecustomize`` module put on the child's ``PYTHONPATH``: it can
hold the child inside the import of a named module, or just before the real
``write_decomposition`` runs, printing a marker line first and carrying on once
the test creates a file.
"""

from __future__ import annotations

import signal
import socket
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import h5py
import pytest
from clihelp import cli_env
from test_cli_interrupt import wait_for_frames

from mpitof.capture.sweep import load_sweep

SEED_URL = "emulator://paper?seed=3"

# Real processes, each a full start-up and some of them a capture: seconds each.
pytestmark = pytest.mark.slow

PROBE = '''
import importlib.abc, importlib.util, os, sys, time

PAUSE_IMPORT = os.environ.get("PROBE_PAUSE_IMPORT")
PAUSE_WRITE = os.environ.get("PROBE_PAUSE_WRITE")
GO = os.environ.get("PROBE_GO", "")


def _hold(marker):
    sys.stderr.write(marker + "\\n")
    sys.stderr.flush()
    while not os.path.exists(GO):
        time.sleep(0.01)


class _Probe(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        global PAUSE_IMPORT
        if PAUSE_IMPORT and name == PAUSE_IMPORT:
            PAUSE_IMPORT = None
            _hold("PROBE: importing " + name)
        if PAUSE_WRITE and name == "mpitof.capture.decompose":
            sys.meta_path.remove(self)
            try:
                spec = importlib.util.find_spec(name)
            finally:
                sys.meta_path.insert(0, self)
            real_exec = spec.loader.exec_module

            def exec_module(module):
                real_exec(module)
                real = module.write_decomposition

                def write_decomposition(*args, **kwargs):
                    # Inside the caller's critical section: the signal must wait.
                    _hold("PROBE: writing the decomposition")
                    return real(*args, **kwargs)

                module.write_decomposition = write_decomposition

            spec.loader.exec_module = exec_module
            return spec
        return None


sys.meta_path.insert(0, _Probe())
'''


def start(tmp_path: Path, *args: str, **env: str) -> subprocess.Popen:
    """Start ``python -m mpitof ARGS`` with the probe on its path, unbuffered."""
    probe = tmp_path / "probe"
    probe.mkdir(exist_ok=True)
    (probe / "sitecustomize.py").write_text(textwrap.dedent(PROBE))
    environment = cli_env(PYTHONUNBUFFERED="1", PROBE_GO=str(tmp_path / "go"), **env)
    environment["PYTHONPATH"] = f"{probe}:{environment['PYTHONPATH']}"
    return subprocess.Popen(
        [sys.executable, "-m", "mpitof", *args],
        cwd=tmp_path,
        env=environment,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        stdin=subprocess.DEVNULL,
    )


def wait_line(stream, text: str, timeout: float = 120.0) -> list[str]:
    """Read lines from ``stream`` until one contains ``text``; return them."""
    seen: list[str] = []
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        line = stream.readline()
        if not line:
            raise AssertionError(f"the stream ended before {text!r}: {seen}")
        seen.append(line)
        if text in line:
            return seen
    raise AssertionError(f"no {text!r} within {timeout} s: {seen}")


def finish(proc: subprocess.Popen) -> tuple[str, str]:
    out, err = proc.communicate(timeout=120)
    assert "Traceback" not in err, err
    return out, err


def last_line(err: str) -> str:
    return [line for line in err.splitlines() if line.strip()][-1]


@pytest.mark.parametrize("module", ["pydantic", "h5py"], ids=["parser-start-up", "command-start-up"])
@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT], ids=["SIGTERM", "SIGINT"])
def test_a_signal_during_start_up_is_130(tmp_path, module, sig):
    proc = start(tmp_path, "capture", "--no-daemon", "--device", SEED_URL, "-f", "3", "-o", "x.h5", PROBE_PAUSE_IMPORT=module)
    wait_line(proc.stderr, f"PROBE: importing {module}")
    proc.send_signal(sig)
    _, err = finish(proc)
    assert proc.returncode == 130, err
    assert last_line(err).endswith(f"interrupted ({sig.name})")
    assert not (tmp_path / "x.h5").exists()


def test_sigterm_while_the_device_is_opened_is_130(tmp_path):
    with socket.create_server(("127.0.0.1", 0)) as server:  # a board that never answers
        server.settimeout(60)
        port = server.getsockname()[1]
        proc = start(tmp_path, "capture", "--no-daemon", "--device", f"socket://127.0.0.1:{port}", "-f", "3", "-o", "x.h5")
        connection, _ = server.accept()  # the CLI is now waiting for IDENTIFY
        with connection:
            assert connection.recv(64)  # its IDENTIFY request
            proc.send_signal(signal.SIGTERM)
            _, err = finish(proc)
    assert proc.returncode == 130, err
    assert last_line(err) == "mpitof capture: interrupted (SIGTERM)"
    assert not (tmp_path / "x.h5").exists()


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_a_signal_during_the_last_frame_keeps_the_sweep_complete_and_skips_the_solve(tmp_path, sig):
    # 7 frames of 300 ms on the emulator's real-time clock: once six are on disk,
    # the seventh is being exposed.
    url = "emulator://paper?seed=3&realtime=1"
    proc = start(tmp_path, "capture", "--no-daemon", "--device", url, "-f", "7", "-t", "300ms", "-q", "-o", "run.h5")
    wait_for_frames(tmp_path / "run.h5", 6)
    proc.send_signal(sig)
    out, err = finish(proc)
    assert proc.returncode == 130, err
    line = last_line(err)
    assert f"interrupted ({sig.name}) during the last frame" in line
    assert "is complete (every frame kept) but not decomposed" in line and "mpitof solve run.h5" in line
    assert "decomposition:" not in out
    sweep = load_sweep(tmp_path / "run.h5")
    assert sweep.complete and len(sweep) == 7 and sweep.decomposition is None


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT], ids=["SIGTERM", "SIGINT"])
def test_a_signal_during_the_solve_is_130_and_the_sweep_stays_complete(tmp_path, sig):
    # The grid OMP takes minutes here: the signal lands inside it.
    proc = start(tmp_path, "capture", "--no-daemon", "--device", SEED_URL, "-f", "7", "--method", "omp", "-q", "-o", "run.h5")
    wait_line(proc.stdout, "link: ")  # the last line before the solve starts
    proc.send_signal(sig)
    out, err = finish(proc)
    assert proc.returncode == 130, err
    line = last_line(err)
    assert line.startswith(f"mpitof capture: error: interrupted ({sig.name}) while decomposing")
    assert "run.h5 is complete (every frame kept) but not decomposed; decompose it with: mpitof solve run.h5" in line
    sweep = load_sweep(tmp_path / "run.h5")
    assert sweep.complete and sweep.decomposition is None
    with h5py.File(tmp_path / "run.h5", "r") as h5:
        assert h5["entry"].attrs["status"] == "complete"


def test_sigterm_during_mpitof_solve_leaves_the_file_as_it_was(tmp_path):
    from clihelp import mpitof

    proc = mpitof("capture", "--no-daemon", "--device", SEED_URL, "-f", "7", "-q", "--no-solve", "-o", "run.h5", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    before = (tmp_path / "run.h5").read_bytes()
    proc = start(tmp_path, "solve", "run.h5", PROBE_PAUSE_IMPORT="mpitof.solver")
    wait_line(proc.stderr, "PROBE: importing mpitof.solver")
    proc.send_signal(signal.SIGTERM)
    _, err = finish(proc)
    assert proc.returncode == 130, err
    assert last_line(err) == "mpitof solve: interrupted (SIGTERM)"
    assert (tmp_path / "run.h5").read_bytes() == before


def test_a_signal_while_the_decomposition_is_written_waits_for_the_write(tmp_path):
    proc = start(tmp_path, "capture", "--no-daemon", "--device", SEED_URL, "-f", "7", "-q", "-o", "run.h5", PROBE_PAUSE_WRITE="1")
    wait_line(proc.stderr, "PROBE: writing the decomposition")
    proc.send_signal(signal.SIGTERM)  # it lands in the critical section, before or during the write
    (tmp_path / "go").touch()
    out, err = finish(proc)
    assert proc.returncode == 130, err
    line = last_line(err)
    assert "interrupted (SIGTERM) while decomposing" in line
    assert "complete and decomposed (the decomposition was written in full)" in line
    sweep = load_sweep(tmp_path / "run.h5")
    assert sweep.complete and sweep.decomposition is not None
    assert sweep.decomposition["depth"].shape[:2] == (120, 160)
    assert not list(tmp_path.glob("*.tmp*"))


def test_an_interrupt_lost_in_a_weakref_callback_is_not_printed(capfd):
    """Python prints an exception raised in a weakref callback as "Exception ignored"
    with a traceback; the command's hook drops an interrupt there (it is delivered
    again) and lets every other such exception through."""
    import weakref

    from mpitof import interrupts

    class Thing:
        pass

    def lose(error: BaseException) -> None:
        thing = Thing()

        def callback(_ref: object) -> None:
            raise error

        ref = weakref.ref(thing, callback)  # noqa: F841 - the callback needs it alive
        del thing

    previous, sys.unraisablehook = sys.unraisablehook, interrupts.unraisable_hook
    try:
        interrupts._unacknowledged = signal.SIGTERM  # an interrupt not handled yet
        lose(KeyboardInterrupt("SIGTERM"))
        quiet = capfd.readouterr().err
        interrupts.acknowledge()
        lose(ValueError("a real bug"))
        loud = capfd.readouterr().err
    finally:
        sys.unraisablehook = previous
        interrupts.acknowledge()
    assert quiet == ""
    assert "Exception ignored" in loud and "ValueError: a real bug" in loud
