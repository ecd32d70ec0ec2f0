"""One writer per sweep file, and what a writer leaves when things go wrong.

Real files, real processes: a second writer (another process, or this one) is
refused with the holder named; a writer whose path was replaced by another program
keeps its frames beside it; ``complete`` needs every slot; a resume on another
board is refused unless forced, and each slot records its board; stale temporary
copies are cleaned by the next writer, never a live one's.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import textwrap
import threading
from pathlib import Path

import h5py
import numpy as np
import pytest
from clihelp import cli_env, one_line_error
from clihelp import mpitof as run_cli
from test_daemon import running_daemon, start_daemon, wait_for, wait_sweep, write_config
from test_store import create, frame

import mpitof
from mpitof.capture.lock import SweepLock, lock_holder, lock_path_for
from mpitof.capture.store import SweepWriter, rewrite_sweep_file, write_decomposition
from mpitof.capture.sweep import load_sweep, reopen_sweep_writer, run_sweep
from mpitof.errors import CaptureInterrupted, OtherBoardError, StorageError, SweepLockedError

HERE = Path(__file__).resolve().parent


def dead_pid() -> int:
    """The pid of a process that has exited and been reaped."""
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    return proc.pid


def aborted_file(path: Path, written=(1, 2)) -> Path:
    w = create(path)
    for n in written:
        w.write_frame(frame(n))
    w.finish("aborted")
    return path


# ------------------------------------------------------------------ one writer


def test_a_second_writer_in_this_process_is_refused(tmp_path):
    path = tmp_path / "s.h5"
    w = create(path)
    w.write_frame(frame(1))
    assert lock_holder(path) is not None and f"pid {os.getpid()}" in lock_holder(path)
    with pytest.raises(SweepLockedError, match=rf"being written by pid {os.getpid()} on "):
        SweepWriter.resume(path)
    with pytest.raises(SweepLockedError):  # a rewrite (a decomposition) is a writer too
        write_decomposition(path, {"depth": np.zeros((1, 12, 16)), "amplitude": np.zeros((1, 12, 16)), "count": np.zeros((12, 16))}, {})
    w.finish("aborted")
    assert not lock_path_for(path).exists() and lock_holder(path) is None
    w = SweepWriter.resume(path)  # free again
    assert w.missing_indices == [2, 3, 4, 5]
    w.close()


HOLDER = textwrap.dedent(
    """
    import sys, time
    sys.path.insert(0, {here!r})
    from test_store import create, frame
    w = create({path!r})
    w.write_frame(frame(1))
    print("ready", flush=True)
    time.sleep(60)
    """
)


@pytest.mark.slow
def test_a_writer_in_another_process_is_named_and_its_death_frees_the_file(tmp_path):
    path = tmp_path / "s.h5"
    holder = subprocess.Popen(
        [sys.executable, "-c", HOLDER.format(here=str(HERE), path=str(path))],
        stdout=subprocess.PIPE, text=True, env=cli_env(),
    )
    try:
        assert holder.stdout.readline().strip() == "ready"
        proc = run_cli("capture", "--resume", "s.h5", "--no-daemon", "--no-solve", "--device", "emulator://paper", cwd=tmp_path)
        assert proc.returncode == 4
        line = one_line_error(proc)
        assert f"s.h5 is being written by pid {holder.pid} on " in line and "wait until it finishes" in line
        holder.kill()  # kill -9: the kernel drops the lock; the lock file stays behind, stale
        holder.wait(timeout=30)
        assert lock_path_for(path).exists() and lock_holder(path) is None
        w = SweepWriter.resume(path)
        assert w.missing_indices == [2, 3, 4, 5]
        w.finish("aborted")
        assert not lock_path_for(path).exists()
    finally:
        if holder.poll() is None:
            holder.kill()
            holder.wait(timeout=30)
        holder.stdout.close()


def test_a_lock_file_removed_while_we_waited_is_not_trusted(tmp_path):
    """The holder removes its lock file when done; a process that opened the old file
    and locked it after that must notice and lock the new one instead."""
    path = tmp_path / "s.h5"
    stale = os.open(lock_path_for(path), os.O_RDWR | os.O_CREAT)
    os.unlink(lock_path_for(path))  # as a releasing holder does
    other = SweepLock.acquire(path)  # a new lock file at the path
    try:
        import fcntl

        fcntl.flock(stale, fcntl.LOCK_EX | fcntl.LOCK_NB)  # the old inode locks fine...
        with pytest.raises(SweepLockedError):  # ...but the path's lock is still held
            SweepLock.acquire(path)
    finally:
        os.close(stale)
        other.release()


def test_a_path_replaced_under_a_writer_is_left_alone_and_its_frames_saved(tmp_path):
    """Another program (one that takes no lock) replaces the file mid-capture."""
    path = tmp_path / "s.h5"
    w = create(path)
    for n in (1, 2, 3):
        w.write_frame(frame(n))
    intruder = aborted_file(tmp_path / "other.h5", written=(5,))
    os.replace(intruder, path)
    before = path.read_bytes()
    with pytest.raises(StorageError, match="replaced by another program") as err:
        w.finish("aborted")
    orphan = Path(str(err.value).rsplit(" are in ", 1)[1])
    assert orphan.parent == tmp_path and orphan.name.startswith("s.orphan-")
    assert path.read_bytes() == before  # not clobbered
    saved = load_sweep(orphan)
    assert saved.status == "aborted" and saved.frequency_index.tolist() == [1, 2, 3]
    for i, n in enumerate((1, 2, 3)):
        np.testing.assert_array_equal(saved.raw[i], frame(n).buckets)
    assert not lock_path_for(path).exists()


def test_a_rewrite_never_renames_over_a_replaced_path(tmp_path):
    path = aborted_file(tmp_path / "s.h5")
    replacement = aborted_file(tmp_path / "r.h5", written=(4,))

    def change(h5):
        os.replace(replacement, path)  # another program, while the copy is being made
        h5["entry"].attrs["status"] = "complete"

    with pytest.raises(StorageError, match="updated copy is"):
        rewrite_sweep_file(path, change)
    assert load_sweep(path).frequency_index.tolist() == [4]
    assert not list(tmp_path.glob("s.h5.tmp-*"))


# ------------------------------------------------------------------ complete means complete


def test_complete_is_refused_for_a_slot_without_a_read_back_frequency(tmp_path):
    path = tmp_path / "s.h5"
    w = create(path)
    for n in range(1, 6):
        f = frame(n)
        if n == 3:
            f.frequency_hz = float("nan")
        w.write_frame(f)
    with pytest.raises(StorageError, match=r"frames n=3 are missing or have no read-back frequency; marked aborted"):
        w.finish("complete")
    sweep = load_sweep(path)
    assert sweep.status == "aborted" and sweep.metadata["missing_indices"] == [3]
    w = SweepWriter.resume(path)  # the slot is captured again
    assert w.missing_indices == [3]
    w.write_frame(frame(3))
    w.finish("complete")
    assert load_sweep(path).complete


def test_resume_recaptures_a_flagged_slot_without_its_header(tmp_path):
    """A file whose slot is flagged but has no frequency (written by an older version,
    or a reader's copy of a half-written frame) is finished by resume, never kept."""
    path = aborted_file(tmp_path / "s.h5", written=(1, 2, 3))

    def damage(h5):
        h5["entry/sweep/frequency_hz"][1] = np.nan

    rewrite_sweep_file(path, damage)
    w = SweepWriter.resume(path)
    assert w.missing_indices == [2, 4, 5]
    w.close()


# ------------------------------------------------------------------ boards and devices


def interrupted_capture(path: Path, url: str, *, frames: int = 2, plan=range(1, 6)) -> None:
    with mpitof.open_camera(url) as cam:
        stop = threading.Event()

        def progress(event):
            if event.done >= frames:
                stop.set()

        with pytest.raises(CaptureInterrupted):
            run_sweep(cam, list(plan), 1000.0, path=path, progress=progress, stop=stop)


@pytest.mark.slow
def test_resume_on_another_board_is_refused_unless_forced(tmp_path):
    path = tmp_path / "r.h5"
    interrupted_capture(path, "emulator://paper?seed=5&serial=EMU-AAAA")
    before = path.read_bytes()
    other = "emulator://paper?seed=5&serial=EMU-BBBB"
    proc = run_cli("capture", "--resume", "r.h5", "--no-daemon", "--no-solve", "-q", "--device", other, cwd=tmp_path)
    assert proc.returncode == 4
    line = one_line_error(proc)
    assert "captured on board EMU-AAAA" in line and "board EMU-BBBB" in line and "--force-other-board" in line
    assert path.read_bytes() == before  # untouched: no resume recorded
    proc = run_cli(
        "capture", "--resume", "r.h5", "--no-daemon", "--no-solve", "-q", "--force-other-board", "--device", other,
        cwd=tmp_path,
    )
    assert proc.returncode == 0, proc.stderr
    sweep = load_sweep(path)
    assert sweep.complete
    assert [d["serial_number"] for d in sweep.metadata["devices"]] == ["EMU-AAAA", "EMU-BBBB"]
    assert sweep.metadata["device"]["serial_number"] == "EMU-AAAA"  # the first, as before
    with h5py.File(path, "r") as h5:
        assert h5["entry/sweep/device_index"][...].tolist() == [0, 0, 1, 1, 1]
    proc = run_cli("inspect", "r.h5", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert "EMU-AAAA" in proc.stdout and "EMU-BBBB" in proc.stdout


def test_the_same_board_resumes_and_every_device_is_recorded(tmp_path):
    path = tmp_path / "r.h5"
    interrupted_capture(path, "emulator://paper?seed=5")
    with mpitof.open_camera("emulator+tcp://paper?seed=5") as cam:  # same board, another link
        writer, missing, t_us = reopen_sweep_writer(cam, path)
        assert missing == [3, 4, 5]
        run_sweep(cam, missing, t_us, writer=writer)
    sweep = load_sweep(path)
    assert sweep.complete
    assert [d["url"] for d in sweep.metadata["devices"]] == ["emulator://paper?seed=5", "emulator+tcp://paper?seed=5"]
    with h5py.File(path, "r") as h5:
        assert h5["entry/sweep/device_index"][...].tolist() == [0, 0, 1, 1, 1]


def test_a_file_from_before_per_slot_devices_gains_them_on_resume(tmp_path):
    path = aborted_file(tmp_path / "old.h5")

    def older(h5):
        del h5["entry"].attrs["devices"]
        del h5["entry/sweep/device_index"]

    rewrite_sweep_file(path, older)
    with pytest.raises(OtherBoardError):
        SweepWriter.resume(path, device={"url": "x", "serial_number": "EMU-2"})
    w = SweepWriter.resume(path, device={"url": "emulator://paper", "serial_number": "EMU-1", "boot_id": 7})
    w.write_frame(frame(3))
    w.finish("aborted")
    with h5py.File(path, "r") as h5:
        assert h5["entry/sweep/device_index"][...].tolist() == [0, 0, 1, -1, -1]
        assert [d.get("boot_id") for d in json.loads(h5["entry"].attrs["devices"])] == [None, 7]


# ------------------------------------------------------------------ leftovers


@pytest.mark.slow
def test_resume_cleans_stale_temporary_copies_but_never_a_live_writers(tmp_path):
    path = tmp_path / "s.h5"
    interrupted_capture(path, "emulator://paper?seed=5")
    dead = tmp_path / f"s.h5.tmp-{dead_pid()}"
    shutil.copyfile(path, dead)  # a rewrite killed before its rename leaves a full copy
    sleeper = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        live = tmp_path / f"s.h5.tmp-detach-{sleeper.pid}"
        shutil.copyfile(path, live)
        unrelated = tmp_path / f"t.h5.tmp-{dead_pid()}"
        unrelated.write_bytes(b"another file's copy")
        proc = run_cli(
            "capture", "--resume", "s.h5", "--no-daemon", "--no-solve", "-q", "--device", "emulator://paper?seed=5",
            cwd=tmp_path,
        )
        assert proc.returncode == 0, proc.stderr
        assert load_sweep(path).complete
        assert not dead.exists()
        assert live.exists() and unrelated.exists()
    finally:
        sleeper.kill()
        sleeper.wait(timeout=30)


@pytest.mark.slow
def test_an_empty_file_left_by_a_failed_create_is_replaced_and_nothing_else(tmp_path):
    empty = tmp_path / "e.h5"
    empty.touch()
    w = create(empty)
    w.finish("aborted")
    assert load_sweep(empty).status == "aborted"
    foreign = tmp_path / "f.h5"
    foreign.write_bytes(b"somebody's data")
    with pytest.raises(StorageError, match="already exists"):
        create(foreign)
    assert foreign.read_bytes() == b"somebody's data" and not lock_path_for(foreign).exists()
    proc = run_cli("capture", "-f", "2", "--no-daemon", "--no-solve", "-q", "-o", "e2.h5", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr  # the CLI does not refuse it up front either
    (tmp_path / "e3.h5").touch()
    proc = run_cli("capture", "-f", "2", "--no-daemon", "--no-solve", "-q", "-o", "e3.h5", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert load_sweep(tmp_path / "e3.h5").complete


# ------------------------------------------------------------------ the daemon


REALTIME = "emulator://paper?seed=3&realtime=1"


@pytest.mark.slow
def test_the_cli_cannot_resume_a_file_the_daemon_is_writing(short_dir):
    # 77 frames of 50 ms: the capture outlasts the start-up of the second process.
    with running_daemon(short_dir, device=REALTIME, frequencies="1:77", integration_time_us=50_000) as daemon:
        with daemon.client() as client:
            job = client.submit({"output": "live.h5"})
            wait_for(lambda: client.sweep(job["id"])["runs"] and client.sweep(job["id"])["runs"][-1]["frames_done"] >= 2, "2 frames")
            proc = run_cli("capture", "--resume", str(daemon.data / "live.h5"), "--no-daemon", "--device", REALTIME, cwd=short_dir)
            assert proc.returncode == 4
            line = one_line_error(proc)
            assert f"being written by pid {daemon.proc.pid} on " in line and "mpitof daemon" in line
            assert wait_sweep(client, job["id"])["state"] == "done"
    sweep = load_sweep(daemon.data / "live.h5")
    assert sweep.complete and len(sweep) == 77 and np.isfinite(sweep.frequency_hz).all()


RESUMER = textwrap.dedent(
    """
    import sys, time
    from mpitof.capture.store import SweepWriter
    w = SweepWriter.resume({path!r})
    print("ready", flush=True)
    time.sleep(120)
    """
)


@pytest.mark.slow
def test_the_daemon_refuses_to_resume_a_file_another_process_writes(short_dir):
    config = write_config(short_dir, device=REALTIME, frequencies="1:40", integration_time_us=20_000)
    daemon = start_daemon(short_dir, config)
    with daemon.client() as client:
        job = client.submit({"output": "k.h5"})
        wait_for(lambda: client.sweep(job["id"])["runs"] and client.sweep(job["id"])["runs"][-1]["frames_done"] >= 3, "3 frames")
    daemon.kill()
    path = daemon.data / "k.h5"
    before = len(load_sweep(path))
    holder = subprocess.Popen(
        [sys.executable, "-c", RESUMER.format(path=str(path))], stdout=subprocess.PIPE, text=True, env=cli_env()
    )
    try:
        assert holder.stdout.readline().strip() == "ready"
        daemon = start_daemon(short_dir, config, log_name="second.log")
        try:
            with daemon.client() as client:
                ended = wait_sweep(client, job["id"])
            assert ended["state"] == "failed", ended
            assert f"being written by pid {holder.pid}" in json.dumps(ended), ended
            assert not client_paused(daemon)  # another writer is not a disk error: the queue goes on
        finally:
            assert daemon.stop()[0] == 0, daemon.log()
    finally:
        holder.kill()
        holder.wait(timeout=30)
        holder.stdout.close()
    assert len(load_sweep(path)) == before


def client_paused(daemon) -> bool:
    with daemon.client() as client:
        return bool(client.status()["queue"]["paused"])


KILLED_IN_REWRITE = textwrap.dedent(
    """
    import time
    from mpitof.capture.store import rewrite_sweep_file

    def change(h5):
        print("copied", flush=True)
        time.sleep(60)

    rewrite_sweep_file({path!r}, change)
    """
)


@pytest.mark.slow
def test_a_rewrite_killed_before_its_rename_leaves_a_copy_the_next_resume_removes(tmp_path):
    path = tmp_path / "s.h5"
    interrupted_capture(path, "emulator://paper?seed=5")
    before = path.read_bytes()
    proc = subprocess.Popen(
        [sys.executable, "-c", KILLED_IN_REWRITE.format(path=str(path))], stdout=subprocess.PIPE, text=True, env=cli_env()
    )
    with proc:
        assert proc.stdout.readline().strip() == "copied"
        proc.kill()
        proc.wait(timeout=30)
    copy = tmp_path / f"s.h5.tmp-{proc.pid}"
    assert copy.stat().st_size > 0.9 * len(before)  # a full-size copy
    assert path.read_bytes() == before  # the original is intact
    done = run_cli(
        "capture", "--resume", "s.h5", "--no-daemon", "--no-solve", "-q", "--device", "emulator://paper?seed=5",
        cwd=tmp_path,
    )
    assert done.returncode == 0, done.stderr
    assert not copy.exists() and load_sweep(path).complete
    assert sorted(p.name for p in tmp_path.iterdir()) == ["s.h5"]


def test_force_other_board_goes_with_resume_only(tmp_path):
    proc = run_cli("capture", "--no-daemon", "-f", "2", "--force-other-board", "-o", "x.h5", cwd=tmp_path)
    assert proc.returncode == 2
    assert "--force-other-board goes with --resume" in one_line_error(proc)
    assert not (tmp_path / "x.h5").exists()
