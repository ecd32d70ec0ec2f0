"""HDF5 sweep files: layout, SWMR crash safety, rewrite-by-copy, decomposition."""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import h5py
import numpy as np
import pytest

from mpitof.capture.store import SweepWriter, open_sweep_file, read_status, write_decomposition
from mpitof.capture.sweep import load_sweep
from mpitof.errors import StorageError

H, W = 12, 16


@dataclasses.dataclass
class FrameData:
    buckets: np.ndarray
    frequency_index: int
    frequency_hz: float
    integration_time_us: float
    frame_counter: int
    timestamp_s: float
    temperature_c: float


def frame(n: int, shape=(4, H, W)) -> FrameData:
    rng = np.random.default_rng(n)
    return FrameData(rng.integers(0, 65535, shape, dtype=np.uint16), n, n * 0.7937e6 + 1.5, 1000.0, 100 + n, 0.01 * n, 35.0 + n / 100)


def create(path: Path, indices=range(1, 6), shape=(H, W)) -> SweepWriter:
    return SweepWriter.create(
        path,
        frequency_indices=list(indices),
        integration_time_us=1000.0,
        height=shape[0],
        width=shape[1],
        source="emulator",
        device={"url": "emulator://paper", "serial_number": "EMU-1"},
        config={"sweep": {"frequencies": "5"}},
    )


def test_layout_and_round_trip(tmp_path):
    path = tmp_path / "s.h5"
    w = create(path)
    for n in range(1, 6):
        w.write_frame(frame(n))
    w.finish("complete")
    with h5py.File(path, "r") as h5:
        entry = h5["entry"]
        assert h5.attrs["default"] == "entry"
        assert entry.attrs["NX_class"] == "NXentry"
        assert entry.attrs["status"] == "complete"
        assert entry.attrs["source"] == "emulator"
        assert json.loads(entry.attrs["device"])["serial_number"] == "EMU-1"
        assert json.loads(entry.attrs["config"])["sweep"]["frequencies"] == "5"
        assert entry.attrs["start_time"] and entry.attrs["end_time"]
        raw = entry["sweep/raw"]
        assert raw.shape == (5, 4, H, W) and raw.dtype == np.uint16
        assert raw.chunks == (1, 4, H, W)
        assert raw.compression == "gzip" and raw.shuffle
        assert entry["sweep/frequency_index"][...].tolist() == [1, 2, 3, 4, 5]
        assert entry["sweep/frequency_hz"].dtype == np.float64
        nxdata = entry[entry.attrs["default"]]
        assert nxdata.attrs["NX_class"] == "NXdata"
        assert nxdata[nxdata.attrs["signal"]].shape == raw.shape
    sweep = load_sweep(path)
    assert sweep.complete and len(sweep) == 5
    for i, n in enumerate(range(1, 6)):
        np.testing.assert_array_equal(sweep.raw[i], frame(n).buckets)
    assert sweep.frequency_hz[2] == frame(3).frequency_hz
    assert sweep.frame_counter.tolist() == [101, 102, 103, 104, 105]
    assert sweep.metadata["source"] == "emulator"


def test_never_overwrites(tmp_path):
    path = tmp_path / "s.h5"
    path.write_bytes(b"precious")
    with pytest.raises(StorageError, match="never overwritten"):
        create(path)
    assert path.read_bytes() == b"precious"


def test_unwritable_directory(tmp_path):
    if os.geteuid() == 0:
        target = Path("/proc/mpitof-test/s.h5")
    else:
        d = tmp_path / "ro"
        d.mkdir()
        d.chmod(0o500)
        target = d / "s.h5"
    with pytest.raises(StorageError, match="cannot create"):
        create(target)


def test_complete_refused_with_missing_frames(tmp_path):
    w = create(tmp_path / "s.h5")
    w.write_frame(frame(1))
    with pytest.raises(StorageError, match="missing"):
        w.finish("complete")
    w.close()


def test_aborted_then_resume(tmp_path):
    path = tmp_path / "s.h5"
    w = create(path)
    w.write_frame(frame(1))
    w.write_frame(frame(3))
    w.finish("aborted")
    assert read_status(path) == "aborted"
    part = load_sweep(path)
    assert part.frequency_index.tolist() == [1, 3]
    assert part.metadata["missing_indices"] == [2, 4, 5]
    w = SweepWriter.resume(path)
    assert w.missing_indices == [2, 4, 5]
    for n in w.missing_indices:
        w.write_frame(frame(n))
    w.finish("complete")
    full = load_sweep(path)
    assert full.complete and full.frequency_index.tolist() == [1, 2, 3, 4, 5]
    for i in range(5):
        np.testing.assert_array_equal(full.raw[i], frame(i + 1).buckets)
    assert len(full.metadata["resumed"]) == 1
    with pytest.raises(StorageError, match="already complete"):
        SweepWriter.resume(path)


def test_decomposition_written_and_replaced(tmp_path):
    path = tmp_path / "s.h5"
    w = create(path)
    for n in range(1, 6):
        w.write_frame(frame(n))
    w.finish("complete")
    depth = np.full((3, H, W), np.nan, np.float32)
    depth[0] = 1.0
    arrays = {"depth": depth, "amplitude": np.ones((3, H, W)), "count": np.ones((H, W), np.uint8)}
    write_decomposition(path, arrays, {"method": "auto", "max_components": 3})
    write_decomposition(path, arrays, {"method": "omp", "max_components": 3})
    with h5py.File(path, "r") as h5:
        entry = h5["entry"]
        assert entry.attrs["default"] == "decomposition"
        dec = entry["decomposition"]
        assert dec.attrs["NX_class"] == "NXdata" and dec.attrs["signal"] == "depth"
        assert dec.attrs["method"] == "omp"
        assert dec["depth"].dtype == np.float32 and dec["depth"].shape == (3, H, W)
        assert dec["count"].dtype == np.uint8
    sweep = load_sweep(path)
    assert sweep.decomposition is not None
    assert sweep.decomposition["depth"].shape == (H, W, 3)  # the axis order of decompose()
    assert np.isnan(sweep.decomposition["depth"][..., 1]).all()
    # the raw data survived both rewrites
    np.testing.assert_array_equal(sweep.raw[4], frame(5).buckets)
    assert not list(tmp_path.glob("*.tmp-*"))


def test_not_a_sweep_file(tmp_path):
    bad = tmp_path / "x.h5"
    with h5py.File(bad, "w") as h5:
        h5["a"] = 1
    with pytest.raises(StorageError, match="not an mpitof sweep"):
        load_sweep(bad)
    junk = tmp_path / "y.h5"
    junk.write_bytes(b"\0" * 100)
    with pytest.raises(StorageError, match="not an HDF5 file"):
        load_sweep(junk)
    with pytest.raises(StorageError, match="no such file"):
        load_sweep(tmp_path / "none.h5")


WRITER = textwrap.dedent(
    """
    import sys, time
    import numpy as np
    sys.path.insert(0, {tests!r})
    from test_store import create, frame
    w = create({path!r}, indices=range(1, 41), shape=(60, 80))
    print("ready", flush=True)
    for n in range(1, 41):
        w.write_frame(frame(n, shape=(4, 60, 80)))
        print(n, flush=True)
    time.sleep(60)
    """
)


@pytest.mark.parametrize("seed", [0, pytest.param(1, marks=pytest.mark.slow), pytest.param(2, marks=pytest.mark.slow)])
def test_kill_9_leaves_readable_file_and_resume_completes(tmp_path, seed):
    """A writer killed at a random moment leaves every flagged frame readable."""
    path = tmp_path / "killed.h5"
    script = WRITER.format(tests=str(Path(__file__).parent), path=str(path))
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(Path(__file__).parents[1]), os.environ.get("PYTHONPATH", "")])}
    with subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True, env=env) as proc:
        assert proc.stdout.readline().strip() == "ready"
        rng = np.random.default_rng(seed)
        time.sleep(float(rng.uniform(0.0, 0.4)))
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        written = [int(line) for line in proc.stdout.read().split()]
    sweep = load_sweep(path)  # opens despite the dead writer
    assert sweep.status == "in_progress"
    got = sweep.frequency_index.tolist()
    # every frame reported written is there (the one in flight may or may not be)
    assert set(written) <= set(got)
    assert got == list(range(1, len(got) + 1))
    for i, n in enumerate(got):
        np.testing.assert_array_equal(sweep.raw[i], frame(n, shape=(4, 60, 80)).buckets)
    w = SweepWriter.resume(path)
    for n in w.missing_indices:
        w.write_frame(frame(n, shape=(4, 60, 80)))
    w.finish("complete")
    with h5py.File(path, "r") as h5:  # a clean file again: opens without swmr
        assert h5["entry"].attrs["status"] == "complete"
        assert h5["entry/sweep/captured"][...].all()


def test_reader_sees_frames_while_writing(tmp_path):
    path = tmp_path / "live.h5"
    w = create(path)
    w.write_frame(frame(1))
    w.write_frame(frame(2))
    with open_sweep_file(path) as h5:
        assert h5["entry/sweep/captured"][...].tolist() == [1, 1, 0, 0, 0]
    assert load_sweep(path).frequency_index.tolist() == [1, 2]
    w.finish("aborted")


def test_write_error_is_clear_and_keeps_frames(tmp_path):
    """A file-size limit (EFBIG) stands in for a full disk, in a real subprocess."""
    path = tmp_path / "full.h5"
    script = textwrap.dedent(
        f"""
        import os, resource, signal, sys
        sys.path.insert(0, {str(Path(__file__).parent)!r})
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        from test_store import create, frame
        from mpitof.errors import StorageError
        w = create({str(path)!r}, indices=range(1, 41), shape=(60, 80))
        resource.setrlimit(resource.RLIMIT_FSIZE, (600_000, 600_000))
        try:
            for n in range(1, 41):
                w.write_frame(frame(n, shape=(4, 60, 80)))
                print(n, flush=True)
        except StorageError as exc:
            print("ERROR", exc, flush=True)
        from mpitof.capture.store import damaged_handles
        print("DAMAGED", damaged_handles(), flush=True)
        os._exit(0)
        """
    )
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(Path(__file__).parents[1]), os.environ.get("PYTHONPATH", "")])}
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, env=env, timeout=120)
    assert out.returncode == 0, out.stderr
    lines = out.stdout.strip().splitlines()
    assert lines[-1] == "DAMAGED 1"
    assert lines[-2].startswith("ERROR"), out.stdout + out.stderr
    assert "file size limit" in lines[-2] and "--resume" in lines[-2]
    written = [int(x) for x in lines[:-2]]
    assert written, "some frames should fit under the limit"
    sweep = load_sweep(path)
    assert set(written) <= set(sweep.frequency_index.tolist())
    for i, n in enumerate(sweep.frequency_index.tolist()):
        np.testing.assert_array_equal(sweep.raw[i], frame(n, shape=(4, 60, 80)).buckets)
