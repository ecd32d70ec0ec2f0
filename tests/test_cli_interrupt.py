"""Interrupted captures in real subprocesses: SIGINT, SIGTERM, SIGKILL, then resume.

The emulator runs on its real-time clock so that a capture takes long enough to be
interrupted.  Every frame that reached the file before the interruption, and every
frame captured on resume, must equal the frame of an uninterrupted capture of the
same seeded emulator, bit for bit.
"""

from __future__ import annotations

import signal
import time

import h5py
import numpy as np
import pytest
from clihelp import mpitof as run_cli
from clihelp import popen

import mpitof
from mpitof.capture.sweep import load_sweep
from mpitof.errors import StorageError

# The ideal board: the real one's frames follow its temperature, hence its clock, and
# the reference is taken on a simulated clock.
URL = "emulator://paper?seed=5&realtime=1&model=ideal"
FREQS = "1:30"
T = "15ms"


@pytest.fixture(scope="module")
def reference():
    with mpitof.open_camera("emulator://paper?seed=5&model=ideal") as cam:
        return cam.sweep(frequencies=FREQS, integration_time_us=15_000).raw


def wait_for_frames(path, at_least: int, timeout: float = 60.0) -> int:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if path.exists():
            try:
                n = len(load_sweep(path))
            except (StorageError, OSError, KeyError):
                n = 0
            if n >= at_least:
                return n
        time.sleep(0.02)
    raise AssertionError(f"{path} never reached {at_least} frames")


def start_capture(tmp_path):
    return popen("capture", "--device", URL, "-f", FREQS, "-t", T, "--no-solve", "-o", "run.h5", cwd=tmp_path)


def check_against_reference(path, reference):
    sweep = load_sweep(path)
    for i, n in enumerate(sweep.frequency_index):
        np.testing.assert_array_equal(sweep.raw[i], reference[n - 1])
    return sweep


def resume(tmp_path, reference):
    proc = run_cli("capture", "--resume", "run.h5", "--device", URL, "--no-solve", "-q", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    sweep = check_against_reference(tmp_path / "run.h5", reference)
    assert sweep.complete and len(sweep) == 30
    with h5py.File(tmp_path / "run.h5", "r") as h5:
        assert h5["entry"].attrs["status"] == "complete"
    return proc


@pytest.mark.parametrize(
    "sig", [signal.SIGINT, pytest.param(signal.SIGTERM, marks=pytest.mark.slow)], ids=["SIGINT", "SIGTERM"]
)
def test_signal_finishes_frame_marks_aborted_and_resumes(tmp_path, reference, sig):
    with start_capture(tmp_path) as proc:
        wait_for_frames(tmp_path / "run.h5", 5)
        proc.send_signal(sig)
        out, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    assert "interrupted after" in err and "--resume" in err
    assert "Traceback" not in err
    with h5py.File(tmp_path / "run.h5", "r") as h5:  # closed cleanly: opens without swmr
        assert h5["entry"].attrs["status"] == "aborted"
    sweep = check_against_reference(tmp_path / "run.h5", reference)
    assert 5 <= len(sweep) < 30
    assert sweep.frequency_index.tolist() == list(range(1, len(sweep) + 1))
    resume(tmp_path, reference)


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.slow
def test_kill_9_at_random_point_then_resume(tmp_path, reference, seed):
    rng = np.random.default_rng(seed)
    with start_capture(tmp_path) as proc:
        wait_for_frames(tmp_path / "run.h5", 1)
        time.sleep(float(rng.uniform(0.0, 0.3)))
        proc.send_signal(signal.SIGKILL)
        proc.communicate(timeout=60)
    assert proc.returncode == -signal.SIGKILL
    sweep = check_against_reference(tmp_path / "run.h5", reference)
    assert sweep.status == "in_progress" and len(sweep) >= 1
    proc = run_cli("inspect", "run.h5", cwd=tmp_path)
    assert proc.returncode == 0 and "in_progress" in proc.stdout
    resume(tmp_path, reference)


@pytest.mark.slow
def test_resume_refuses_complete_file(tmp_path, reference):
    proc = run_cli("capture", "--device", "emulator://paper?seed=5&model=ideal", "-f", "3", "--no-solve", "-o", "done.h5", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    proc = run_cli("capture", "--resume", "done.h5", "--device", "emulator://paper?seed=5&model=ideal", cwd=tmp_path)
    assert proc.returncode == 4
    assert "already complete" in proc.stderr
