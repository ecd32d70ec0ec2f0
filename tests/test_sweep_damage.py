"""Truncated and damaged sweep files, read-only places, and the axis order of a loaded
decomposition.

Real capture files (a finished one, and one whose capture was killed with SIGKILL
part-way, which HDF5 marks as still open by its SWMR writer) are cut at 512 bytes,
100 KB and half their size.  ``inspect``, ``solve`` and ``plot`` run in real
processes with a timeout, so that a hang inside HDF5 (which no signal interrupts)
fails its test instead of the run.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import subprocess
import sys
import textwrap
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from clihelp import cli_env, one_line_error
from clihelp import mpitof as run_mpitof
from test_daemon import running_daemon, start_daemon, wait_for, wait_sweep, write_config

import mpitof
from mpitof.capture.decompose import decompose_file
from mpitof.capture.layout import open_sweep_file
from mpitof.cli.main import main
from mpitof.errors import StorageError
from mpitof.solver import decompose, phasors

#: Seconds a command may take on a damaged file before the test calls it a hang.
HANG_S = 60
#: Where the files are cut.
CUTS = {"512B": lambda size: 512, "100KB": lambda size: 100_000, "half": lambda size: size // 2}

KILLED_CAPTURE = """
import os, signal, sys
import mpitof

def progress(p):
    if p.done == 4:
        os.kill(os.getpid(), signal.SIGKILL)

with mpitof.open_camera("emulator://paper?seed=3") as cam:
    cam.sweep(frequencies=9, integration_time_us=1000.0, path=sys.argv[1], progress=progress)
"""


@pytest.fixture(scope="module")
def captures(tmp_path_factory) -> dict[str, Path]:
    """A finished 9-frequency capture and one killed after 4 frames (160 x 120)."""
    work = tmp_path_factory.mktemp("captures")
    with mpitof.open_camera("emulator://paper?seed=2") as cam:
        cam.sweep(frequencies=9, integration_time_us=1000.0, path=work / "complete.h5")
    killed = subprocess.run(
        [sys.executable, "-c", KILLED_CAPTURE, str(work / "killed.h5")],
        env=cli_env(), capture_output=True, text=True, timeout=HANG_S,
    )
    assert killed.returncode == -9, killed.stderr
    assert mpitof.load_sweep(work / "killed.h5").metadata["missing_indices"] == [5, 6, 7, 8, 9]
    return {"complete": work / "complete.h5", "killed": work / "killed.h5"}


def cut(source: Path, size: int, directory: Path) -> Path:
    target = directory / f"cut-{size}-{source.name}"
    target.write_bytes(source.read_bytes()[:size])
    return target


#: Runs ``mpitof COMMAND FILE`` for each command and file given, in one process (the
#: real entry point, ``mpitof.cli.main.main``), and prints one JSON line per run.
CLI_RUNNER = """
import contextlib, io, json, sys
from mpitof.cli.main import main
commands = json.loads(sys.argv[1])
for path in sys.argv[2:]:
    for command in commands:
        err = io.StringIO()
        with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
            code = main([*command, path])
        print(json.dumps({"path": path, "command": command[0], "code": code, "stderr": err.getvalue()}), flush=True)
"""
COMMANDS = [["inspect"], ["solve", "-k", "3"], ["plot", "--figures", "fig2"]]


@pytest.mark.timeout(2 * HANG_S)
@pytest.mark.slow
def test_truncated_files_are_one_line_exit_4_for_inspect_solve_plot(captures, tmp_path):
    paths = {}
    for kind, source in captures.items():
        for where, size in CUTS.items():
            paths[f"{kind}-{where}"] = cut(source, size(source.stat().st_size), tmp_path)
            assert paths[f"{kind}-{where}"].stat().st_size < source.stat().st_size
    proc = subprocess.run(
        [sys.executable, "-c", CLI_RUNNER, json.dumps(COMMANDS), *map(str, paths.values())],
        env=cli_env(), capture_output=True, text=True, timeout=HANG_S, cwd=tmp_path,
    )
    assert proc.returncode == 0, proc.stderr
    runs = [json.loads(line) for line in proc.stdout.splitlines()]
    assert len(runs) == len(paths) * len(COMMANDS)
    for run in runs:
        lines = run["stderr"].splitlines()
        assert run["code"] == 4 and len(lines) == 1, run
        assert lines[0].startswith(f"mpitof {run['command']}: error: truncated or damaged file: {run['path']}: "), run
    for name, path in paths.items():  # a reader never writes
        kind, where = name.split("-")
        assert path.stat().st_size == CUTS[where](captures[kind].stat().st_size)
    assert not list(tmp_path.glob("*.png")) and not list(tmp_path.glob("*.tmp-*"))


@pytest.mark.slow
@pytest.mark.timeout(4 * HANG_S)
@pytest.mark.parametrize("command", COMMANDS, ids=[c[0] for c in COMMANDS])
def test_truncated_file_through_the_installed_command(captures, command, tmp_path):
    path = cut(captures["killed"], captures["killed"].stat().st_size // 2, tmp_path)
    proc = run_mpitof(*command, str(path), cwd=tmp_path, timeout=HANG_S)
    assert proc.returncode == 4, proc.stderr
    assert one_line_error(proc).startswith(f"mpitof {command[0]}: error: truncated or damaged file: {path}: ")


@pytest.mark.timeout(HANG_S)
def test_load_sweep_of_a_truncated_file_raises_damaged_sweep_file(captures, tmp_path):
    code = textwrap.dedent(
        """
        import sys
        import mpitof
        from mpitof.errors import DamagedSweepFile
        for path in sys.argv[1:]:
            try:
                mpitof.load_sweep(path)
            except DamagedSweepFile as exc:
                print(type(exc).__name__, str(exc).splitlines()[0][:60])
            else:
                print("loaded", path)
        """
    )
    paths = [cut(captures[k], f(captures[k].stat().st_size), tmp_path) for k in captures for f in CUTS.values()]
    proc = subprocess.run(
        [sys.executable, "-c", code, *map(str, paths)], env=cli_env(), capture_output=True, text=True, timeout=HANG_S
    )
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.splitlines()
    assert len(lines) == len(paths) and all(line.startswith("DamagedSweepFile truncated or damaged") for line in lines)


RANDOM_CUTS = """
import hashlib, sys
import mpitof
from mpitof.errors import DamagedSweepFile
for path in sys.argv[1:]:
    try:
        sweep = mpitof.load_sweep(path)
    except DamagedSweepFile:
        print("refused", flush=True)
    else:
        print("loaded", len(sweep), hashlib.sha256(sweep.raw.tobytes()).hexdigest(), flush=True)
"""


@pytest.mark.timeout(2 * HANG_S)
@pytest.mark.parametrize("kind", ["complete", pytest.param("killed", marks=pytest.mark.slow)])
def test_a_file_cut_anywhere_is_refused_or_read_exactly(captures, kind, tmp_path):
    """30 random cut points: never a hang, never other frames than the intact file's."""
    import hashlib

    source = captures[kind]
    intact = mpitof.load_sweep(source)
    expected = f"loaded {len(intact)} {hashlib.sha256(intact.raw.tobytes()).hexdigest()}"
    sizes = np.random.default_rng(14).integers(1, source.stat().st_size, 30)
    paths = [cut(source, int(size), tmp_path) for size in sizes]
    proc = subprocess.run(
        [sys.executable, "-c", RANDOM_CUTS, *map(str, paths)], env=cli_env(), capture_output=True, text=True,
        timeout=HANG_S,
    )
    assert proc.returncode == 0, proc.stderr
    outcomes = proc.stdout.splitlines()
    assert len(outcomes) == len(paths)
    assert set(outcomes) <= {"refused", expected}, [(int(s), o) for s, o in zip(sizes, outcomes, strict=True) if o != "refused"]
    print(f"{kind}: {outcomes.count('refused')} of {len(paths)} cuts refused, the rest read exactly")


def test_a_killed_capture_still_opens_with_its_frames(captures):
    """The SWMR fallback is still taken where it belongs: a writer killed mid-sweep."""
    sweep = mpitof.load_sweep(captures["killed"])
    assert sweep.status == "in_progress" and len(sweep) == 4
    with open_sweep_file(captures["killed"]) as h5:
        assert h5.swmr_mode


HOLD_LOCK = """
import fcntl, os, sys
fd = os.open(sys.argv[1], os.O_RDWR)
fcntl.flock(fd, fcntl.LOCK_EX)  # what HDF5 takes for a writer
print("locked", flush=True)
sys.stdin.read()
"""


@contextlib.contextmanager
def locked_by_another_process(path: Path) -> Iterator[None]:
    holder = subprocess.Popen(
        [sys.executable, "-c", HOLD_LOCK, str(path)], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True
    )
    try:
        assert holder.stdout.readline().strip() == "locked"
        yield
    finally:
        holder.communicate(timeout=HANG_S)  # closes its stdin (it exits) and our pipes


@pytest.mark.timeout(HANG_S)
def test_a_locked_file_is_read_through_swmr_only_if_a_swmr_writer_has_it(captures, tmp_path):
    killed = tmp_path / "killed.h5"
    complete = tmp_path / "complete.h5"
    shutil.copyfile(captures["killed"], killed)
    shutil.copyfile(captures["complete"], complete)
    with locked_by_another_process(killed):
        assert len(mpitof.load_sweep(killed)) == 4
    with locked_by_another_process(complete):
        with pytest.raises(StorageError, match="another process is writing it"):
            mpitof.load_sweep(complete)
    assert len(mpitof.load_sweep(complete)) == 9


def test_a_cut_file_of_another_superblock_version_says_how_long_it_should_be(tmp_path):
    import h5py

    whole = tmp_path / "old.h5"
    with h5py.File(whole, "w", libver="earliest") as h5:  # superblock version 0
        h5["x"] = np.arange(100_000)
    path = cut(whole, 4096, tmp_path)
    with pytest.raises(StorageError) as info:
        mpitof.load_sweep(path)
    assert f"it has 4096 bytes of the {whole.stat().st_size} its superblock declares" in str(info.value)


def test_a_file_that_is_not_hdf5_is_not_given_to_swmr(tmp_path):
    path = tmp_path / "x.h5"
    path.write_bytes(b"\x89HDF\r\n\x1a\n" + b"\xff" * 600)  # a signature, then garbage
    with pytest.raises(StorageError, match="truncated or damaged file|not a valid sweep file"):
        mpitof.load_sweep(path)


@pytest.mark.slow
@pytest.mark.timeout(2 * HANG_S)
def test_daemon_with_a_truncated_file_in_its_data_root_becomes_ready(captures, short_dir):
    data = short_dir / "data"
    data.mkdir()
    bad = cut(captures["killed"], 512, data)
    half = cut(captures["complete"], captures["complete"].stat().st_size // 2, data)
    with running_daemon(short_dir) as daemon, daemon.client() as client:
        status = client.status()
        job = client.submit({"frequencies": "2"})
        assert wait_sweep(client, job["id"], solved=False)["state"] == "done"
        warned = {event["path"] for event in daemon.events("sweep_file_unreadable")}
    assert warned == {str(bad), str(half)}
    assert status["incomplete"] == []
    assert bad.stat().st_size == 512  # left as it is


@pytest.mark.slow
@pytest.mark.timeout(2 * HANG_S)
def test_daemon_restart_after_its_sweep_file_was_cut_fails_that_run_only(short_dir):
    config = write_config(short_dir, device="emulator://paper?seed=3&realtime=1", frequencies="1:30",
                          integration_time_us=20_000)
    daemon = start_daemon(short_dir, config)
    with daemon.client() as client:
        job = client.submit({"output": "cut.h5"})

        def frames() -> int:
            runs = client.sweep(job["id"])["runs"]
            return runs[-1]["frames_done"] if runs else 0

        wait_for(lambda: frames() >= 3, "3 frames")
    daemon.kill()
    path = short_dir / "data" / "cut.h5"
    path.write_bytes(path.read_bytes()[:512])
    with running_daemon(short_dir, config=config) as second, second.client() as client:
        swept = client.sweep(job["id"])
        later = client.submit({"frequencies": "2"})
        assert wait_sweep(client, later["id"], solved=False)["state"] == "done"
        events = second.events("sweep_file_unreadable")
    assert swept["state"] == "failed" and "truncated or damaged" in swept["runs"][-1]["error"]
    assert [e["path"] for e in events] == [str(path)]
    assert path.stat().st_size == 512  # left as it is


# ---------------------------------------------------------------------- read-only places


@contextlib.contextmanager
def read_only_directory(base: Path, files: dict[str, Path]) -> Iterator[Path]:
    """A directory on a real read-only file system (a small tmpfs remounted ``ro``)
    holding copies of ``files``."""
    target = base / "ro"
    target.mkdir()
    if subprocess.run(["mount", "-t", "tmpfs", "-o", "size=8m", "tmpfs", str(target)], capture_output=True).returncode:
        pytest.skip("mounting a tmpfs needs root (CAP_SYS_ADMIN)")
    try:
        for name, source in files.items():
            shutil.copyfile(source, target / name)
        subprocess.run(["mount", "-o", "remount,ro", str(target)], check=True, capture_output=True)
        yield target
    finally:
        subprocess.run(["umount", "-l", str(target)], capture_output=True)


@pytest.fixture(scope="module")
def read_only(captures, tmp_path_factory) -> Iterator[Path]:
    with read_only_directory(tmp_path_factory.mktemp("mounts"), {"s.h5": captures["complete"]}) as directory:
        yield directory


def test_solve_on_a_read_only_file_system_refuses_before_solving(read_only, capsys, monkeypatch):
    solved: list[int] = []
    real = mpitof.capture.decompose.decompose_sweep
    monkeypatch.setattr(mpitof.capture.decompose, "decompose_sweep", lambda *a, **k: solved.append(1) or real(*a, **k))
    before = (read_only / "s.h5").read_bytes()
    assert main(["solve", str(read_only / "s.h5"), "-k", "3"]) == 4
    err = capsys.readouterr().err.strip()
    assert err == (
        f"mpitof solve: error: cannot write {read_only / 's.h5'}: {read_only} is on a read-only file system; "
        "copy the file to a writable place first"
    )
    assert solved == []  # refused before any solving
    assert (read_only / "s.h5").read_bytes() == before


def test_solve_refuses_when_the_disk_cannot_hold_the_rewritten_file(captures, tmp_path, capsys):
    mount = tmp_path / "small"
    mount.mkdir()
    if subprocess.run(["mount", "-t", "tmpfs", "-o", "size=1m", "tmpfs", str(mount)], capture_output=True).returncode:
        pytest.skip("mounting a tmpfs needs root (CAP_SYS_ADMIN)")
    try:
        shutil.copyfile(captures["complete"], mount / "s.h5")  # 0.9 MB of a 1 MB disk
        assert main(["solve", str(mount / "s.h5"), "-k", "3"]) == 4
        err = capsys.readouterr().err.strip()
        assert err.startswith(f"mpitof solve: error: cannot write {mount / 's.h5'}: {mount} has ") and "free" in err
        assert not list(mount.glob("*.tmp-*"))
    finally:
        subprocess.run(["umount", "-l", str(mount)], capture_output=True)


def test_plot_into_or_beside_a_read_only_directory_is_one_line(read_only, captures, tmp_path, capsys):
    assert main(["plot", str(read_only / "s.h5"), "--figures", "fig2"]) == 4  # beside the file
    assert capsys.readouterr().err.strip() == f"mpitof plot: error: output directory {read_only} is on a read-only file system"
    assert main(["plot", str(captures["complete"]), "--figures", "fig2", "-o", str(read_only / "figures")]) == 4
    err = capsys.readouterr().err.strip()
    assert err == f"mpitof plot: error: cannot create output directory {read_only / 'figures'}: Read-only file system"


@pytest.mark.slow
def test_calibrate_into_a_read_only_directory_refuses_before_capturing(read_only, tmp_path):
    proc = run_mpitof("calibrate", "--distance", "2", "-o", str(read_only / "cal.h5"), cwd=tmp_path, timeout=HANG_S)
    assert proc.returncode == 4
    assert one_line_error(proc) == (
        f"mpitof calibrate: error: cannot write {read_only / 'cal.h5'}: {read_only} is on a read-only file "
        "system; copy the file to a writable place first"
    )
    assert "frames" not in proc.stdout + proc.stderr  # nothing was captured


# ---------------------------------------------------------------------- axis order


def test_loaded_decomposition_has_the_axis_order_of_decompose(captures, tmp_path):
    path = tmp_path / "s.h5"
    shutil.copyfile(captures["complete"], path)
    decompose_file(path, max_components=3, noise_sigma=30.0)
    sweep = mpitof.load_sweep(path)
    direct = decompose(phasors(sweep.raw), sweep.frequency_hz, 3, noise_sigma=30.0)
    loaded = sweep.decomposition
    for name in ("depth", "amplitude", "depth_std"):
        assert loaded[name].shape == np.asarray(getattr(direct, name)).shape == (120, 160, 3)
        np.testing.assert_allclose(loaded[name], np.asarray(getattr(direct, name), np.float32), rtol=1e-5)
    for name in ("count", "residual"):
        assert loaded[name].shape == np.asarray(getattr(direct, name)).shape == (120, 160)
    np.testing.assert_array_equal(loaded["count"], direct.count)
    with open_sweep_file(path) as h5:  # the file keeps (K, H, W): an image stack in silx / h5web
        group = h5["entry/decomposition"]
        assert group["depth"].shape == (3, 120, 160)
        assert list(group.attrs["axes"]) == ["component", "y", "x"]
        np.testing.assert_array_equal(np.moveaxis(group["depth"][...], 0, -1), loaded["depth"])


@pytest.mark.slow
def test_inspect_and_plot_read_the_loaded_axis_order(captures, tmp_path, capsys):
    path = tmp_path / "s.h5"
    shutil.copyfile(captures["complete"], path)
    decompose_file(path, max_components=3, noise_sigma=30.0)
    from mpitof.cli.inspect import summary

    info = summary(str(path))
    components = info["decomposition"]["components"]
    assert len(components) == 3  # one per path, not one per image row
    dec = mpitof.load_sweep(path).decomposition
    assert components[0]["pixels"] == int(np.isfinite(dec["depth"][..., 0]).sum())
    assert main(["plot", str(path), "-o", str(tmp_path), "--figures", "fig3,fig4"]) == 0
    assert len(capsys.readouterr().out.split()) >= 2


def test_a_directory_a_missing_path_or_a_fifo_is_one_line(tmp_path, captures):
    with pytest.raises(StorageError, match="not a regular file"):
        mpitof.load_sweep(tmp_path)
    with pytest.raises(StorageError, match="no such file"):
        mpitof.load_sweep(tmp_path / "none.h5")
    fifo = tmp_path / "fifo.h5"
    os.mkfifo(fifo)
    with pytest.raises(StorageError, match="not a regular file"):
        mpitof.load_sweep(fifo)
