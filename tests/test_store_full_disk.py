"""A real full disk: a small tmpfs, mounted where we may (root), else skipped.

* A capture that fills the disk, with its stderr on that disk (or on /dev/full,
  where every write fails), exits 4, never by a signal, and the file keeps its frames.
* A create that fails on a full disk leaves no file behind, in the CLI and in the
  daemon, so that the retry after freeing space works.
"""

from __future__ import annotations

import errno
import os
import shutil
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from clihelp import cli_env, one_line_error
from clihelp import mpitof as run_cli
from test_daemon import running_daemon, wait_for, wait_sweep

from mpitof.capture.lock import lock_path_for
from mpitof.capture.store import SweepWriter
from mpitof.capture.sweep import load_sweep
from mpitof.errors import StorageError

#: Subprocesses on a size-limited or full disk; test_store.py keeps a write error
#: (frames kept, one clear error) in the fast subset.
pytestmark = pytest.mark.slow

URL = "emulator://paper?seed=2"


def fill(directory: Path) -> Path:
    """Fill the file system of ``directory`` to the last byte; return the ballast."""
    ballast = directory / "ballast.bin"
    with ballast.open("wb", buffering=0) as fh:
        block = b"\0" * 65536
        while True:
            try:
                fh.write(block)
            except OSError as exc:
                assert exc.errno == errno.ENOSPC
                break
        for size in (4096, 512, 1):
            try:
                while True:
                    fh.write(b"\0" * size)
            except OSError:
                continue
    return ballast


@pytest.fixture
def small_disk(tmp_path) -> Iterator[Path]:
    """A 3 MiB tmpfs, unmounted afterwards."""
    where = tmp_path / "disk"
    where.mkdir()
    if os.geteuid() != 0 or shutil.which("mount") is None:
        pytest.skip("mounting a small tmpfs needs root")
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=3m", "tmpfs", str(where)], capture_output=True)
    if done.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {done.stderr.decode().strip()}")
    try:
        yield where
    finally:
        subprocess.run(["umount", "-l", str(where)], check=False)


@pytest.mark.parametrize("stderr_on", ["same-disk", "dev-full"])
def test_a_capture_that_fills_the_disk_exits_4_even_when_stderr_cannot_be_written(small_disk, stderr_on):
    ballast = small_disk / "ballast.bin"
    ballast.write_bytes(b"\0" * 2_300_000)
    err_path = small_disk / "err.txt" if stderr_on == "same-disk" else Path("/dev/full")
    with err_path.open("ab") as err:
        proc = subprocess.run(
            [sys.executable, "-m", "mpitof", "capture", "--no-daemon", "--device", URL, "-f", "12", "--no-solve", "-q", "-o", "x.h5"],
            cwd=small_disk, env=cli_env(), stdin=subprocess.DEVNULL, stdout=err, stderr=err, timeout=120,
        )
    assert proc.returncode == 4  # not -11 / 139
    if stderr_on == "same-disk":  # the line made it, or it did not (no room left): no traceback either way
        text = err_path.read_text()
        assert "Traceback" not in text and len(text.splitlines()) <= 1
    partial = load_sweep(small_disk / "x.h5")
    assert 0 < len(partial) < 12
    ballast.unlink()
    proc = run_cli("capture", "--resume", "x.h5", "--no-daemon", "--device", URL, "--no-solve", "-q", cwd=small_disk)
    assert proc.returncode == 0, proc.stderr
    whole = load_sweep(small_disk / "x.h5")
    assert whole.complete and len(whole) == 12
    np.testing.assert_array_equal(whole.raw[: len(partial)], partial.raw)


def test_a_create_that_fails_on_a_full_disk_leaves_nothing_and_the_retry_works(small_disk):
    keep = small_disk / "keep.h5"
    keep.write_bytes(b"somebody's file")
    ballast = fill(small_disk)
    with pytest.raises(StorageError, match="disk is full"):
        SweepWriter.create(
            small_disk / "api.h5", frequency_indices=[1, 2], integration_time_us=1000.0, height=120, width=160,
            source="emulator", device={}, config={},
        )
    proc = run_cli("capture", "--no-daemon", "--device", URL, "-f", "3", "--no-solve", "-q", "-o", "y.h5", cwd=small_disk)
    assert proc.returncode == 4
    assert "cannot create y.h5: the disk is full" in one_line_error(proc)
    assert sorted(p.name for p in small_disk.iterdir()) == ["ballast.bin", "keep.h5"]  # no 0-byte file, no lock
    assert keep.read_bytes() == b"somebody's file"
    ballast.unlink()
    proc = run_cli("capture", "--no-daemon", "--device", URL, "-f", "3", "--no-solve", "-q", "-o", "y.h5", cwd=small_disk)
    assert proc.returncode == 0, proc.stderr
    assert load_sweep(small_disk / "y.h5").complete and not lock_path_for(small_disk / "y.h5").exists()


@pytest.mark.slow
def test_the_daemon_retries_a_create_that_failed_on_a_full_disk(short_dir):
    data = short_dir / "data"
    data.mkdir()
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=1m", "tmpfs", str(data)], capture_output=True)
    if os.geteuid() != 0 or done.returncode != 0:
        pytest.skip("mounting a small tmpfs needs root")
    try:
        with running_daemon(short_dir, frequencies="1:3", state_directory=str(short_dir / "state")) as daemon:
            ballast = fill(data)
            with daemon.client() as client:
                job = client.submit({"output": "y.h5"})
                status = wait_for(lambda: (s := client.status())["queue"]["paused"] and s, "the queue to pause")
                reason = status["queue"]["pause_reason"]
                assert "cannot create" in reason and "disk is full" in reason, reason
                assert not (data / "y.h5").exists()
                ballast.unlink()
                client.resume()
                finished = wait_sweep(client, job["id"])
                assert finished["state"] == "done", finished
        assert load_sweep(data / "y.h5").complete
    finally:
        subprocess.run(["umount", "-l", str(data)], check=False)


def test_output_on_a_full_disk_is_exit_4_with_one_line(tmp_path):
    """stdout redirected to a full disk (/dev/full: every write fails with ENOSPC)."""
    for args in (("capture", "--no-daemon", "--device", URL, "-f", "2", "--no-solve", "-q", "-o", "z.h5"), ("inspect", "z.h5")):
        with open("/dev/full", "w") as full:
            proc = subprocess.run(
                [sys.executable, "-m", "mpitof", *args], cwd=tmp_path, env=cli_env(), stdin=subprocess.DEVNULL,
                stdout=full, stderr=subprocess.PIPE, text=True, timeout=120,
            )
        assert proc.returncode == 4, proc.stderr
        assert "cannot write the output: No space left on device" in one_line_error(proc)
    assert load_sweep(tmp_path / "z.h5").complete  # the capture itself was done
