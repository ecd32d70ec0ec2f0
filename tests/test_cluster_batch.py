"""mpitof solve of many files on Dask distributed: a real LocalCluster of worker processes."""

from __future__ import annotations

import csv
import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import h5py
import pytest

import mpitof
from mpitof.cli.main import main
from mpitof.cluster.batch import collect_files, run_batch
from mpitof.cluster.task import SolveParams, fingerprint, stored_fingerprint
from mpitof.errors import SettingError

distributed = pytest.importorskip("distributed")

URL = "emulator://paper?seed=3&model=ideal&width=16&height=12"
FREQUENCIES = [1, 2, 5, 9, 13]
PARAMS = SolveParams(max_components=1)


@pytest.fixture(scope="module")
def template(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Six small complete sweeps, captured once; tests copy them."""
    root = tmp_path_factory.mktemp("sweeps")
    with mpitof.open_camera(URL) as cam:
        for i in range(6):
            cam.sweep(frequencies=FREQUENCIES, integration_time_us=20_000, path=str(root / f"s{i:02d}.h5"))
    return root


@pytest.fixture
def archive(template: Path, tmp_path: Path) -> Path:
    root = tmp_path / "archive"
    shutil.copytree(template, root)
    return root


def _rows(path: Path) -> dict[str, dict[str, str]]:
    with open(path, newline="", encoding="utf-8") as fh:
        return {Path(r["file"]).name: r for r in csv.DictReader(fh)}


def _summary(root: Path) -> Path:
    (found,) = sorted(root.glob("solve-summary-*.csv"))
    return found


def _has_decomposition(path: Path) -> bool:
    with h5py.File(path, "r") as h5:
        return "decomposition" in h5["entry"]


def test_collect_files_takes_files_directories_and_globs(archive: Path) -> None:
    sub = archive / "day2"
    sub.mkdir()
    shutil.copy(archive / "s00.h5", sub / "t00.h5")
    (sub / "notes.txt").write_text("not a sweep")
    files = collect_files([str(archive / "s01.h5"), str(archive), str(archive / "s0[01].h5")])
    names = [p.relative_to(archive.resolve()).as_posix() for p in files]
    # s01 first as named, then the directory's files sorted, recursively, each once.
    assert names == ["s01.h5", "day2/t00.h5", "s00.h5", "s02.h5", "s03.h5", "s04.h5", "s05.h5"]
    assert all(p.is_absolute() for p in files)


def test_a_spec_that_matches_nothing_is_one_line(archive: Path, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SettingError, match="matches no sweep file"):
        collect_files([str(archive / "*.nothing")])
    code = main(["solve", str(archive / "s00.h5"), str(archive / "missing-*.h5"), "-k", "1"])
    err = capsys.readouterr().err.strip()
    assert code == 2
    assert len(err.splitlines()) == 1 and "missing-*.h5" in err and "matches no sweep file" in err
    assert not _has_decomposition(archive / "s00.h5")
    code = main(["solve", str(archive / "s00.h5"), str(archive / "gone.h5")])
    assert code == 2 and "gone.h5: no such file or directory" in capsys.readouterr().err


@pytest.mark.slow
def test_one_file_without_flags_is_solved_in_process_as_before(
    archive: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = archive / "s00.h5"
    assert main(["solve", str(path), "-k", "1"]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[0] == str(path)
    assert out[1].startswith("decomposition: method=auto, K<=1")
    assert _has_decomposition(path)
    assert stored_fingerprint(path) is None  # the single-file path records no batch fingerprint
    assert not list(archive.glob("solve-summary-*.csv"))


def test_a_scheduler_that_does_not_answer_is_one_line(archive: Path, capsys: pytest.CaptureFixture[str]) -> None:
    with socket.socket() as s:  # a port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    code = main(
        ["solve", str(archive), "-k", "1", "--scheduler", f"tcp://127.0.0.1:{port}", "--connect-timeout", "0.5"]
    )
    err = capsys.readouterr().err.strip()
    assert code == 3
    assert len(err.splitlines()) == 1
    assert err.endswith(
        f"no Dask scheduler answers at tcp://127.0.0.1:{port} within 0.5 s: start one (dask scheduler) "
        "or check the address and port (--connect-timeout to wait longer)"
    )
    assert not any(_has_decomposition(p) for p in archive.glob("*.h5"))


@pytest.mark.slow
def test_a_scheduler_without_workers_is_one_line(archive: Path, capsys: pytest.CaptureFixture[str]) -> None:
    with distributed.LocalCluster(n_workers=0, processes=True, dashboard_address=None, silence_logs=50) as cluster:
        address = cluster.scheduler_address
        code = main(["solve", str(archive), "--scheduler", address, "--connect-timeout", "0.5"])
    err = capsys.readouterr().err.strip()
    assert code == 3 and len(err.splitlines()) == 1
    assert err.endswith(f"the Dask scheduler at {address} has no workers after 0.5 s: start some "
                        f"(dask worker {address}) or wait longer (--connect-timeout)")


def test_a_bad_scheduler_address_is_refused(archive: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["solve", str(archive), "--scheduler", "http://host:8786"]) == 2
    assert "is not a Dask scheduler address" in capsys.readouterr().err


def test_without_dask_a_batch_says_which_extra(
    archive: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.setitem(sys.modules, "distributed", None)
    assert main(["solve", str(archive), "-k", "1"]) == 7
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1
    assert err.endswith(
        "mpitof solve needs distributed, which is not installed: pip install 'mpitof[cluster]'"
    )


@pytest.mark.slow
def test_rerun_skips_what_is_done_and_force_redoes_it(archive: Path, capsys: pytest.CaptureFixture[str]) -> None:
    # What a killed worker leaves beside a file: its temporary copy and the lock file.
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    stale = archive / f"s00.h5.tmp-{dead.pid}"
    stale.write_bytes(b"half a copy")
    (archive / ".s00.h5.lock").write_text("{}")

    assert main(["solve", str(archive), "-k", "1", "--workers", "2"]) == 0
    out = capsys.readouterr().out
    assert "6 files: 6 done, 0 skipped, 0 failed" in out
    rows = _rows(_summary(archive))
    assert {r["status"] for r in rows.values()} == {"done"} and len(rows) == 6
    assert all(int(r["pixels"]) == 16 * 12 for r in rows.values())
    assert not stale.exists() and not list(archive.glob(".*.lock"))
    digest = fingerprint(PARAMS)
    assert {stored_fingerprint(p) for p in archive.glob("*.h5")} == {digest}
    before = {p.name: p.stat().st_ino for p in archive.glob("*.h5")}

    summary = archive / "again.csv"
    assert main(["solve", str(archive / "*.h5"), "-k", "1", "--workers", "1", "--summary", str(summary)]) == 0
    assert "6 files: 0 done, 6 skipped, 0 failed" in capsys.readouterr().out
    assert {r["status"] for r in _rows(summary).values()} == {"skipped"}
    assert {p.name: p.stat().st_ino for p in archive.glob("*.h5")} == before  # not rewritten

    # Another K is another fingerprint: decomposed again, as is everything with --force.
    report = run_batch(sorted(archive.glob("s0[01].h5")), SolveParams(max_components=2), workers=1, progress=False)
    assert [r.status for r in report.results] == ["done", "done"] and report.workers == 1
    assert main(["solve", str(archive), "-k", "1", "--workers", "2", "--force", "--summary", str(summary)]) == 0
    assert {r["status"] for r in _rows(summary).values()} == {"done"}
    assert all(p.stat().st_ino != before[p.name] for p in archive.glob("*.h5"))


@pytest.mark.slow
def test_a_corrupt_file_is_reported_and_the_others_are_done(
    archive: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    bad = archive / "s03.h5"
    bad.write_bytes(b"\x89HDF\r\n\x1a\n" + b"\0" * 500)  # an HDF5 signature and nothing after it
    code = main(["solve", str(archive), "-k", "1", "--workers", "2"])
    captured = capsys.readouterr()
    assert code == 8
    assert "1 of 6 files could not be decomposed" in captured.err
    rows = _rows(_summary(archive))
    assert rows["s03.h5"]["status"] == "failed" and "s03.h5" in rows["s03.h5"]["reason"]
    assert rows["s03.h5"]["reason"] in captured.out  # the printed table gives the reason too
    assert {n for n, r in rows.items() if r["status"] == "done"} == {"s00.h5", "s01.h5", "s02.h5", "s04.h5", "s05.h5"}
    assert bad.read_bytes().startswith(b"\x89HDF") and bad.stat().st_size == 508  # left as it was


def _kill_a_busy_worker(address: str, killed: list[int], ready: threading.Event, done: threading.Event) -> None:
    """SIGKILL the first worker process seen running a task."""
    with distributed.Client(address, set_as_default=False) as client:
        pids = client.run(os.getpid)
        ready.set()
        while not done.is_set():
            busy = [w for w, keys in client.processing().items() if any("mpitof-solve" in str(k) for k in keys)]
            if busy:
                os.kill(pids[busy[0]], signal.SIGKILL)
                killed.append(pids[busy[0]])
                return
            time.sleep(0.005)


@pytest.mark.slow
def test_a_worker_killed_mid_run_is_replaced_and_every_file_decomposed_once(
    archive: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    for i in range(6, 12):  # twelve files
        shutil.copy(archive / f"s{i - 6:02d}.h5", archive / f"s{i:02d}.h5")
    with distributed.LocalCluster(
        n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None, silence_logs=50
    ) as cluster:
        killed: list[int] = []
        ready, done = threading.Event(), threading.Event()
        killer = threading.Thread(
            target=_kill_a_busy_worker, args=(cluster.scheduler_address, killed, ready, done), daemon=True
        )
        killer.start()
        assert ready.wait(60)
        try:
            code = main(["solve", str(archive), "-k", "1", "--scheduler", cluster.scheduler_address])
        finally:
            done.set()
            killer.join()
        out = capsys.readouterr().out
        assert killed, "no worker was seen busy"
        with distributed.Client(cluster.scheduler_address, set_as_default=False) as client:
            client.wait_for_workers(2, timeout=60)  # the nanny started a new one
            assert killed[0] not in client.run(os.getpid).values()
    assert code == 0, out
    rows = _rows(_summary(archive))
    assert len(rows) == 12
    # Done once each; a file whose worker died after its rename is found decomposed by the retry.
    assert {r["status"] for r in rows.values()} <= {"done", "skipped"}
    assert sum(r["status"] == "skipped" for r in rows.values()) <= 1
    assert {stored_fingerprint(p) for p in archive.glob("s*.h5")} == {fingerprint(PARAMS)}
    assert not list(archive.glob("*.tmp-*")) and not list(archive.glob(".*.lock"))


@pytest.mark.slow
def test_a_stopped_batch_leaves_every_file_whole(archive: Path, capsys: pytest.CaptureFixture[str]) -> None:
    stop = threading.Event()
    originals = {p.name: p.read_bytes() for p in archive.glob("*.h5")}

    def stop_after_first() -> None:
        while not stop.is_set():
            if any(stored_fingerprint(p) is not None for p in archive.glob("*.h5")):
                stop.set()
            time.sleep(0.01)

    watcher = threading.Thread(target=stop_after_first)
    watcher.start()
    try:
        report = run_batch(sorted(archive.glob("*.h5")), PARAMS, workers=1, progress=False, stop=stop)
    finally:
        stop.set()
        watcher.join()
    assert len(report.results) == 6
    for r in report.results:
        path = Path(r.path)
        if r.status == "cancelled":  # untouched, or finished by a task that was already running
            assert path.read_bytes() == originals[path.name] or stored_fingerprint(path) == fingerprint(PARAMS)
        else:
            assert r.status == "done" and stored_fingerprint(path) == fingerprint(PARAMS)
    undone = [p for p in archive.glob("*.h5") if stored_fingerprint(p) is None]
    rest = run_batch(sorted(archive.glob("*.h5")), PARAMS, workers=1, progress=True)
    bar = capsys.readouterr().err
    assert "6/6" in bar and "px/s" in bar  # files, pixels per second
    assert len(rest.done) == len(undone) and len(rest.skipped) == 6 - len(undone)
    assert {stored_fingerprint(p) for p in archive.glob("*.h5")} == {fingerprint(PARAMS)}


@pytest.mark.slow
def test_split_files_in_a_batch_equal_the_single_process_result(tmp_path):
    """``--split 3``: each file in bands of rows across the workers, written as one process writes it."""
    import numpy as np

    paths = []
    for i in range(2):
        path = tmp_path / f"s{i}.h5"
        with mpitof.open_camera(f"emulator://paper?width=16&height=12&model=ideal&seed={i + 1}") as cam:
            cam.sweep(frequencies=9, integration_time_us=1000, path=path)
        paths.append(path)
    reference = tmp_path / "ref.h5"
    reference.write_bytes(paths[0].read_bytes())
    assert main(["solve", str(reference), "-k", "2"]) == 0
    code = main(["solve", *map(str, paths), "-k", "2", "--workers", "2", "--split", "3", "--no-progress",
                 "--summary", str(tmp_path / "s.csv")])
    assert code == 0
    with h5py.File(reference, "r") as a, h5py.File(paths[0], "r") as b:
        for name in ("depth", "amplitude", "count", "depth_std"):
            np.testing.assert_array_equal(a[f"entry/decomposition/{name}"][...], b[f"entry/decomposition/{name}"][...])
    assert main(["solve", "--split", "0", *map(str, paths)]) == 2


def test_a_file_whose_name_looks_like_a_glob_is_that_file(template, tmp_path):
    odd = tmp_path / "run[1]*.h5"
    shutil.copy(template / "s00.h5", odd)
    assert collect_files([str(odd)]) == [odd.resolve()]
    assert main(["solve", "-k", "1", str(odd)]) == 0  # one file: solved in process, as before
    assert _has_decomposition(odd)
