"""``mpitof emulate`` in a real subprocess, and ``mpitof info`` against it."""

from __future__ import annotations

import json
import os
import re
import selectors
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import mpitof
from mpitof.cli.main import main

ROOT = Path(__file__).resolve().parents[1]
START_TIMEOUT_S = 30.0


def _start(*flags: str) -> tuple[subprocess.Popen, str]:
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    process = subprocess.Popen(
        [sys.executable, "-m", "mpitof", "emulate", "--seed", "1", *flags],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
        cwd=ROOT,
    )
    with selectors.DefaultSelector() as selector:
        selector.register(process.stdout, selectors.EVENT_READ)
        if not selector.select(START_TIMEOUT_S):
            process.kill()
            raise AssertionError(f"no address printed; stderr: {process.communicate()[1]}")
    line = process.stdout.readline().strip()
    if not line:
        process.wait(10)
        raise AssertionError(f"exited early: {process.returncode}; {process.stderr.read()}")
    return process, line


def _stop(process: subprocess.Popen, sig: int = signal.SIGTERM) -> int:
    process.send_signal(sig)
    try:
        return process.wait(timeout=20)
    finally:
        if process.poll() is None:
            process.kill()
        process.stdout.close()
        process.stderr.close()


def _capture_one(url: str):
    with mpitof.open_camera(url) as camera:
        frame = camera.capture_frame(5)
    assert frame.buckets.shape == (4, 120, 160)
    assert frame.buckets.dtype == np.uint16
    assert frame.frequency_index == 5
    return frame


def test_emulate_on_a_pty_serves_frames_until_sigterm():
    process, path = _start("--pty")
    try:
        assert path.startswith("/dev/")
        assert os.path.exists(path)
        _capture_one(path)
        _capture_one(f"serial://{path}")  # a second client after the first closed
    finally:
        code = _stop(process)
    assert code == 0


@pytest.mark.slow
def test_emulate_on_tcp_serves_frames_until_sigint():
    process, url = _start("--tcp", "0")
    try:
        assert re.fullmatch(r"socket://127\.0\.0\.1:\d+", url), url
        _capture_one(url)
    finally:
        code = _stop(process, signal.SIGINT)
    assert code == 0


@pytest.mark.slow
def test_same_seed_same_frame_as_in_process():
    process, url = _start("--tcp", "0")
    try:
        served = _capture_one(url)
    finally:
        _stop(process)
    local = _capture_one("emulator://paper?seed=1")
    np.testing.assert_array_equal(served.buckets, local.buckets)


def test_bad_tcp_port_is_a_usage_error(capsys):
    assert main(["emulate", "--tcp", "70000"]) == 2
    assert "0..65535" in capsys.readouterr().err


def test_bad_option_is_a_usage_error(capsys):
    assert main(["emulate", "--option", "novalue"]) == 2
    assert "KEY=VALUE" in capsys.readouterr().err


def test_info_defaults_to_the_emulator_and_says_so(capsys, monkeypatch, tmp_path):
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("XDG_CONFIG_HOME", str(tmp_path))
    for name in ("MPITOF_DEVICE", "MPITOF_CONFIG"):
        monkeypatch.delenv(name, raising=False)
    assert main(["info"]) == 0
    out, err = capsys.readouterr()
    assert "no device configured; using the built-in emulator" in err
    # No seed given: one is drawn and named, so that the run can be repeated.
    assert re.match(r"device: emulator://paper\?seed=\d+ \(the emulator, not a real board\)", out), out


def test_info_names_the_seed_given_or_drawn(capsys):
    assert main(["info", "--device", "emulator://paper?seed=7", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["device"] == "emulator://paper?seed=7"
    seeds = set()
    for _ in range(2):
        assert main(["info", "--device", "emulator://paper", "--json"]) == 0
        device = json.loads(capsys.readouterr().out)["device"]
        seeds.add(re.fullmatch(r"emulator://paper\?seed=(\d+)", device).group(1))
    assert len(seeds) == 2  # drawn afresh each time (a clash has probability 2**-31)


def test_info_json_on_an_emulator_url(capsys):
    assert main(["info", "--device", "emulator+pty://paper?seed=2", "--json"]) == 0
    identity = json.loads(capsys.readouterr().out)
    assert identity["device"] == "emulator+pty://paper?seed=2"
    assert identity["emulator"] is True


def test_info_on_a_missing_device_is_a_device_error(capsys):
    assert main(["info", "--device", "/dev/ttyMPITOF-no-such-port"]) == 3
    assert "ttyMPITOF-no-such-port" in capsys.readouterr().err
