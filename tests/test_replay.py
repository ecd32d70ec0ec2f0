"""``replay://``: a recorded sweep file played back as a board, through the real
driver, capture and CLI; a replayed sweep decomposes bit-identically to the original."""

from __future__ import annotations

import io
import re
from contextlib import redirect_stderr, redirect_stdout
from pathlib import Path

import h5py
import numpy as np
import pytest

import mpitof
from mpitof.cli.main import main
from mpitof.errors import BoardError, ConfigError, DeviceNotFound, SettingError

SMALL = "width=32&height=24"
IDEAL = "emulator://paper?seed=3&width=16&height=12&model=ideal&serial=EMU-REC00042"
REAL = f"emulator://paper?seed=4&{SMALL}"  # model=real: square correlation, fixed pattern, real ADC
WINDOW = "4:20,6:18"  # x0:x1,y0:y1
ARRAYS = ("depth", "amplitude", "depth_std", "count", "residual")


def run_cli(*argv: str) -> tuple[int, str, str]:
    out, err = io.StringIO(), io.StringIO()
    with redirect_stdout(out), redirect_stderr(err):
        code = main(list(argv))
    return code, out.getvalue(), err.getvalue()


def capture(*argv: str) -> None:
    code, _, err = run_cli("capture", "-q", *argv)
    assert code == 0, err


def assert_same_decomposition(a: Path, b: Path) -> None:
    one, two = mpitof.load_sweep(a), mpitof.load_sweep(b)
    assert np.array_equal(one.raw, two.raw)
    assert np.array_equal(one.frequency_hz, two.frequency_hz)
    assert one.decomposition is not None and two.decomposition is not None
    for name in ARRAYS:
        x, y = one.decomposition[name], two.decomposition[name]
        assert x.dtype == y.dtype and x.shape == y.shape, name
        assert np.array_equal(x, y, equal_nan=True), name
    assert np.count_nonzero(one.decomposition["count"]) > 0


@pytest.fixture(scope="module")
def recorded(tmp_path_factory) -> Path:
    """An 8-frequency sweep of the ideal board, captured and decomposed."""
    path = tmp_path_factory.mktemp("replay") / "original.h5"
    capture("--device", IDEAL, "-f", "1:8", "-o", str(path))
    return path


def test_replayed_sweep_decomposes_bit_identically(recorded, tmp_path):
    copy = tmp_path / "replayed.h5"
    capture("--device", f"replay://{recorded}", "-f", "1:8", "-o", str(copy))
    assert_same_decomposition(recorded, copy)
    replayed = mpitof.load_sweep(copy)
    assert replayed.metadata["device"]["url"] == f"replay://{recorded}"
    assert replayed.metadata["device"]["serial_number"] == "EMU-REC00042"
    assert replayed.metadata["source"] == "emulator"  # the recording's source, still marked


def test_capture_frame_is_the_recorded_frame_and_info_the_recorded_board(recorded):
    sweep = mpitof.load_sweep(recorded)
    with mpitof.open_camera(f"replay://{recorded}") as camera:
        info = camera.info
        frame = camera.capture_frame(5)
        again = camera.capture_frame(5)  # one frame of n=5 recorded: played again
    assert info.serial_number == "EMU-REC00042"
    assert info.firmware_version == sweep.metadata["device"]["firmware_version"]
    assert info.is_emulator
    assert (info.width, info.height) == (16, 12)
    slot = int(np.flatnonzero(sweep.frequency_index == 5)[0])
    assert np.array_equal(frame.buckets, sweep.raw[slot])
    assert np.array_equal(again.buckets, sweep.raw[slot])
    assert frame.frequency_hz == sweep.frequency_hz[slot]
    assert frame.integration_time_us == sweep.integration_time_us[slot]
    assert frame.temperature_c == sweep.temperature_c[slot]


def test_a_frequency_or_time_not_recorded_is_refused_naming_what_the_file_has(recorded):
    with mpitof.open_camera(f"replay://{recorded}") as camera:
        assert (camera.info.min_frequency_index, camera.info.max_frequency_index) == (1, 8)
        with pytest.raises(SettingError, match="9"):  # the host checks the recorded range itself
            camera.capture_frame(9)
        with pytest.raises(BoardError, match=r"integration time 1000 us is not the recording's \(47000 us\)"):
            camera.capture_frame(3, integration_time_us=1000)
        camera.set_roi((0, 8, 0, 6))
        with pytest.raises(BoardError, match="the recording covers the whole sensor only"):
            camera.capture_frame(3)



def test_eight_bucket_frames_replay_with_eight_buckets_only(tmp_path):
    path = tmp_path / "eight.h5"
    with mpitof.open_camera(IDEAL) as camera:
        camera.set_buckets(8)
        sweep = camera.sweep(frequencies=[2, 3], path=path)
    with mpitof.open_camera(f"replay://{path}") as camera:
        with pytest.raises(BoardError, match="the recording has 8-bucket frames; set that bucket count"):
            camera.capture_frame(2)
        camera.set_buckets(8)
        assert np.array_equal(camera.capture_frame(3).buckets, sweep.raw[1])


def test_an_older_board_replays_as_that_board(tmp_path):
    path = tmp_path / "old.h5"
    with mpitof.open_camera(f"{IDEAL}&firmware=1.1.0") as camera:
        camera.sweep(frequencies=[4], path=path)
    with mpitof.open_camera(f"replay://{path}") as camera:
        assert (camera.info.firmware_version, camera.info.protocol_version) == ("1.1.0", "1.1")
        assert not camera.info.window
        with pytest.raises(SettingError, match="1.1"):  # the host refuses a window on a 1.1 board
            camera.set_roi((0, 8, 0, 8))

def test_cli_capture_beyond_the_recorded_range_is_refused_before_the_file(recorded, tmp_path):
    out = tmp_path / "part.h5"
    code, _, err = run_cli("capture", "-q", "--device", f"replay://{recorded}", "-f", "6:10", "-o", str(out))
    assert code == 2
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1 and "Traceback" not in err, err
    assert "index 10 is above the board's highest index 8; allowed 1..8" in lines[0]
    assert not out.exists()


def test_a_gap_in_the_recording_stops_the_sweep_in_one_line_keeping_earlier_frames(recorded, tmp_path):
    gappy = tmp_path / "gappy.h5"
    capture("--device", f"replay://{recorded}", "-f", "1,2,3,6,7,8", "--no-solve", "-o", str(gappy))
    out = tmp_path / "part.h5"
    code, _, err = run_cli("capture", "-q", "--no-solve", "--device", f"replay://{gappy}", "-f", "1:5", "-o", str(out))
    assert code == 3 and "Traceback" not in err, err
    assert "frequency index 4 is not in the recording; it has n = 1..3, 6..8" in err
    kept = [int(n) for n in mpitof.load_sweep(out).frequency_index]
    assert kept == [1, 2, 3]  # the frame complete when the next one was refused is kept too


def _not_hdf5(directory: Path) -> Path:
    path = directory / "notes.h5"
    path.write_text("not a sweep\n")
    return path


def _no_entry(directory: Path) -> Path:
    path = directory / "other.h5"
    with h5py.File(path, "w") as h5:
        h5["data"] = np.zeros(3)
    return path


@pytest.mark.parametrize(
    ("make", "code", "words"),
    [
        (lambda d: d / "missing.h5", 3, "no such file"),
        (_not_hdf5, 2, r"is not a sweep file \(not HDF5\)"),
        (_no_entry, 2, r"is not a sweep file \(HDF5 without /entry\)"),
        (lambda d: d, 2, "is a directory, not a sweep file"),
    ],
    ids=["missing", "not-hdf5", "no-entry", "directory"],
)
def test_a_file_that_is_not_a_sweep_is_one_line_from_the_cli(tmp_path, make, code, words):
    path = make(tmp_path)
    got, out, err = run_cli("capture", "-q", "--device", f"replay://{path}", "-f", "1:8", "-o", str(tmp_path / "o.h5"))
    assert got == code, err
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1 and "Traceback" not in err, err
    assert "replay://" in lines[0]
    assert re.search(words, lines[0]), lines[0]
    assert not (tmp_path / "o.h5").exists()


def test_open_camera_errors_and_options(tmp_path, recorded):
    with pytest.raises(DeviceNotFound, match="no such file"):
        mpitof.open_camera(f"replay://{tmp_path}/nothing.h5")
    with pytest.raises(ConfigError, match="no file given"):
        mpitof.open_camera("replay://")
    with pytest.raises(ConfigError, match=r"unknown replay option\(s\) \['speed'\]; valid: realtime"):
        mpitof.open_camera(f"replay://{recorded}?speed=2")
    with pytest.raises(ConfigError, match="realtime='2': expected 0 or 1"):
        mpitof.open_camera(f"replay://{recorded}?realtime=2")


@pytest.fixture(scope="module")
def calibrated(tmp_path_factory) -> tuple[Path, Path]:
    """The real board's calibration and a windowed sweep of it, solved with the calibration."""
    directory = tmp_path_factory.mktemp("replay-real")
    cal = directory / "cal.h5"
    code, _, err = run_cli(
        "calibrate", "-q", "--distance", "2.0", "-f", "1:12", "--device", f"emulator://flat?seed=1&{SMALL}",
        "-o", str(cal),
    )
    assert code == 0, err
    original = directory / "original.h5"
    capture("--device", REAL, "-f", "1:12", "--roi", WINDOW, "--calibration", str(cal), "-o", str(original))
    return cal, original


@pytest.mark.slow
def test_real_board_windowed_and_calibrated_replay_is_bit_identical(calibrated, tmp_path):
    cal, original = calibrated
    copy = tmp_path / "replayed.h5"
    capture(
        "--device", f"replay://{original}", "-f", "1:12", "--roi", WINDOW, "--calibration", str(cal), "-o", str(copy)
    )
    assert_same_decomposition(original, copy)
    attrs = mpitof.load_sweep(copy).decomposition["attrs"]  # type: ignore[index]
    assert attrs["calibration_id"] == mpitof.load_sweep(original).decomposition["attrs"]["calibration_id"]  # type: ignore[index]
    # The recorded window is the only one accepted.
    code, _, err = run_cli("capture", "-q", "--device", f"replay://{original}", "-f", "1:12", "-o", str(tmp_path / "w.h5"))
    assert code == 3 and "the recording covers the window x0:x1,y0:y1 = 4:20,6:18 only" in err, err


@pytest.mark.slow
def test_a_calibration_file_is_not_a_sweep(calibrated, tmp_path):
    cal, _ = calibrated
    code, _, err = run_cli("capture", "-q", "--device", f"replay://{cal}", "-f", "1:8", "-o", str(tmp_path / "o.h5"))
    assert code == 2
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1 and "it is a calibration file; give it to --calibration instead" in lines[0], err


@pytest.mark.slow
def test_adaptive_file_replays_its_captured_frames_only(tmp_path):
    from mpitof.capture.adaptive import AdaptiveSettings

    path = tmp_path / "adaptive.h5"
    with mpitof.open_camera(IDEAL) as camera:
        camera.adaptive_sweep(AdaptiveSettings(target_depth_std_m=0.01, max_frames=9), path=path)
    sweep = mpitof.load_sweep(path)
    captured = [int(n) for n in sweep.frequency_index]
    skipped = sorted(set(range(1, 78)) - set(captured))
    assert skipped
    with mpitof.open_camera(f"replay://{path}") as camera:
        for slot, n in enumerate(captured):
            assert np.array_equal(camera.capture_frame(n).buckets, sweep.raw[slot])
        with pytest.raises(BoardError, match=f"frequency index {skipped[0]} is not in the recording"):
            camera.capture_frame(skipped[0])


@pytest.mark.slow
def test_the_daemon_captures_from_a_replay_url(recorded):
    import shutil
    import tempfile

    from test_daemon import running_daemon, wait_sweep

    directory = Path(tempfile.mkdtemp(prefix="mpd-", dir="/tmp"))
    try:
        with running_daemon(
            directory, device=f"replay://{recorded}", frequencies="1:8", integration_time_us=47000.0,
            solve=True, max_components=3,
        ) as daemon, daemon.client() as client:
            job = client.submit({"output": "replayed.h5"})
            done = wait_sweep(client, job["id"])
            assert done["state"] == "done", done
            assert_same_decomposition(recorded, daemon.data / "replayed.h5")
    finally:
        shutil.rmtree(directory, ignore_errors=True)


KILLED_WRITER = """
import os, signal, sys
import mpitof

def progress(p):
    if p.done == 4:
        os.kill(os.getpid(), signal.SIGKILL)

with mpitof.open_camera(sys.argv[2]) as cam:
    cam.sweep(frequencies=8, integration_time_us=1000.0, path=sys.argv[1], progress=progress)
"""


def test_a_sweep_whose_writer_was_killed_replays_its_captured_frames(tmp_path):
    """A capture killed mid-sweep leaves its file marked open by its SWMR writer; the
    readers take it, and so must replay:// (it is not 'not a sweep file')."""
    import subprocess
    import sys

    killed = tmp_path / "killed.h5"
    proc = subprocess.run([sys.executable, "-c", KILLED_WRITER, str(killed), IDEAL],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == -9, proc.stderr
    sweep = mpitof.load_sweep(killed)
    assert sweep.status == "in_progress" and len(sweep) == 4
    with mpitof.open_camera(f"replay://{killed}") as camera:
        assert camera.info.max_frequency_index == 4
        frame = camera.capture_frame(3)
    slot = int(np.flatnonzero(sweep.frequency_index == 3)[0])
    assert np.array_equal(frame.buckets, sweep.raw[slot])


def test_without_frequencies_or_time_a_replay_takes_the_recordings(tmp_path):
    original = tmp_path / "subset.h5"
    capture("--device", IDEAL, "-f", "2,5,9,30", "-t", "20ms", "--no-solve", "-o", str(original))
    copy = tmp_path / "copy.h5"
    capture("--device", f"replay://{original}", "--no-solve", "-o", str(copy))
    one, two = mpitof.load_sweep(original), mpitof.load_sweep(copy)
    assert list(two.frequency_index) == list(one.frequency_index) == [2, 5, 9, 30]
    assert set(two.integration_time_us) == {20_000.0}
    assert np.array_equal(one.raw, two.raw)
