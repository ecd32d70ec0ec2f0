"""``mpitof capture --adaptive``: its flags and their one-line refusals, the
``[adaptive]`` section of a config file, ``--resume`` of an adaptive file, an
interrupt by SIGINT, and the capture through a running daemon."""

from __future__ import annotations

import shutil
import signal
import tempfile
import threading
import time
from pathlib import Path

import pytest
from clihelp import mpitof, popen
from test_cli_usability import run_main

import mpitof as api
from mpitof.capture.adaptive import AdaptiveSettings, adaptive_sweep
from mpitof.capture.reader import load_sweep
from mpitof.errors import CaptureInterrupted, StorageError

URL = "emulator://flat?width=32&height=24&model=ideal&seed=7"
BASE = ("capture", "--no-daemon", "--device", URL, "-t", "2ms", "-q")


def test_adaptive_capture_with_a_frame_budget(capsys, monkeypatch, tmp_path):
    code, out, err = run_main(
        capsys, monkeypatch, tmp_path, *BASE, "--adaptive", "-f", "1:30", "--max-components", "1",
        "--target-depth-std", "0.001mm", "--max-frames", "7", "-o", "a.h5",
    )
    assert code == 0, err
    sweep = load_sweep(tmp_path / "a.h5")
    meta = sweep.metadata["adaptive"]
    assert sweep.complete and len(sweep) <= 7 and meta["budget_exhausted"]
    assert meta["settings"]["target_depth_std_m"] == pytest.approx(1e-6)
    assert meta["settings"]["max_frames"] == 7 and meta["settings"]["candidates"] == list(range(1, 31))
    assert f"adaptive: {len(sweep)} of 30 candidate frequencies" in out and "(a budget ended it)" in out
    assert sweep.decomposition is not None  # decomposed from every captured frame
    assert "decomposition: method=auto, K<=1" in out


def test_a_target_no_frequency_reaches_is_one_line_naming_the_best(capsys, monkeypatch, tmp_path):
    code, _, err = run_main(
        capsys, monkeypatch, tmp_path, *BASE, "--adaptive", "-f", "1:30", "--max-components", "1",
        "--target-depth-std", "0.001mm", "-o", "u.h5",
    )
    lines = [line for line in err.splitlines() if line.strip() and not line.startswith("mpitof: no device")]
    assert code == 2 and len(lines) == 1, err
    assert "below what 30 frequencies can reach" in lines[0] and "best " in lines[0] and "mm" in lines[0]
    assert "kept in" in lines[0] and "Traceback" not in err
    kept = load_sweep(tmp_path / "u.h5")
    assert kept.status == "aborted" and len(kept) >= 3  # the first stage's frames


@pytest.mark.parametrize(
    ("flags", "message"),
    [
        (("--adaptive", "--target-depth-std", "1"), "--target-depth-std: cannot read '1'; write a length with its unit"),
        (("--adaptive", "--target-depth-std", "1in"), "--target-depth-std: cannot read '1in'"),
        (("--adaptive", "--target-depth-std", "0cm"), "--target-depth-std must be more than 0"),
        (("--adaptive", "--target-depth-std=-1cm"), "--target-depth-std must be more than 0"),
        (("--adaptive", "--max-frames", "0"), "--max-frames must be at least 1, got 0"),
        (("--adaptive", "--max-frames", "x"), "--max-frames must be a whole number of frames"),
        (("--adaptive", "--max-time", "1h"), "--max-time: cannot read '1h'"),
        (("--adaptive", "--max-time", "0s"), "--max-time must be more than 0"),
        (("--max-frames", "5"), "--max-frames goes with --adaptive"),
        (("--adaptive", "--max-frames", "2"), "a frame budget of 2 is below the 3 frames one path needs"),
        (("--adaptive", "--max-frames", "4", "--max-components", "2"), "--max-components 2 needs at least 5"),
    ],
)
def test_bad_adaptive_flags_are_refused_in_one_line(capsys, monkeypatch, tmp_path, flags, message):
    code, _, err = run_main(capsys, monkeypatch, tmp_path, *BASE, *flags, "-o", "x.h5")
    assert code == 2 and message in err, err
    assert not (tmp_path / "x.h5").exists()


def test_the_config_file_asks_for_an_adaptive_capture(capsys, monkeypatch, tmp_path):
    (tmp_path / "c.toml").write_text(
        '[adaptive]\nenabled = true\ntarget_depth_std = "0.001mm"\nmax_frames = 6\nmax_time = "10s"\n'
        '[solver]\nmax_components = 1\n'
    )
    code, out, err = run_main(capsys, monkeypatch, tmp_path, *BASE, "--config", "c.toml", "-f", "1:20", "-o", "c.h5")
    assert code == 0, err
    settings = load_sweep(tmp_path / "c.h5").metadata["adaptive"]["settings"]
    assert settings["max_frames"] == 6 and settings["max_time_s"] == 10.0
    (tmp_path / "bad.toml").write_text('[adaptive]\ntarget_depth_std = "a lot"\n')
    code, _, err = run_main(capsys, monkeypatch, tmp_path, *BASE, "--config", "bad.toml", "-o", "d.h5")
    assert code == 2 and "target_depth_std" in err and "write a length with its unit" in err, err


def test_resume_finishes_an_interrupted_adaptive_file(capsys, monkeypatch, tmp_path):
    path = tmp_path / "r.h5"
    stop = threading.Event()
    # A target the candidates reach (best 12 mm here) but the first stage does not.
    chosen = AdaptiveSettings(target_depth_std_m=0.016, max_frames=9, max_components=1,
                              candidates=tuple(range(1, 31)), integration_time_us=2000.0)
    with api.open_camera(URL) as cam, pytest.raises(CaptureInterrupted):
        adaptive_sweep(cam, chosen, path=path, stop=stop, progress=lambda e: e.done == 3 and stop.set())
    assert load_sweep(path).status == "aborted"
    code, out, err = run_main(capsys, monkeypatch, tmp_path, "capture", "--no-daemon", "--device", URL,
                              "--resume", "r.h5", "--max-components", "1", "-q")
    assert code == 0, err
    sweep = load_sweep(path)
    assert sweep.complete and len(set(sweep.frequency_index.tolist())) == len(sweep) <= 9
    assert "adaptive:" in out and "status=complete" in out
    code, _, err = run_main(capsys, monkeypatch, tmp_path, "capture", "--no-daemon", "--device", URL,
                            "--resume", "r.h5", "--max-frames", "3")
    assert code == 2 and "--max-frames cannot change an adaptive sweep being resumed" in err


@pytest.mark.slow
def test_sigint_leaves_an_aborted_file_that_resumes(tmp_path):
    url = "emulator://flat?width=32&height=24&model=ideal&seed=8&realtime=1"
    args = ("--no-daemon", "--device", url, "-f", "1:30", "-t", "50ms", "--max-components", "1",
            "--target-depth-std", "3mm", "--max-frames", "15", "--no-solve", "-q")  # best 2.3 mm
    proc = popen("capture", "--adaptive", *args, "-o", "s.h5", cwd=tmp_path)
    path = tmp_path / "s.h5"
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        try:
            if path.exists() and len(load_sweep(path)) >= 3:
                break
        except StorageError:
            pass
        time.sleep(0.02)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    assert "resume with: mpitof capture --resume" in err and "Traceback" not in err
    aborted = load_sweep(path)
    assert aborted.status == "aborted" and len(aborted) >= 3
    done = mpitof("capture", "--resume", "s.h5", *args[:3], "--no-solve", "-q", cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    sweep = load_sweep(path)
    assert sweep.complete and sweep.frequency_index.tolist()[: len(aborted)] == aborted.frequency_index.tolist()


@pytest.mark.slow
def test_adaptive_capture_goes_through_a_running_daemon():
    from test_daemon import running_daemon

    directory = Path(tempfile.mkdtemp(prefix="mpa-", dir="/tmp"))
    try:
        with running_daemon(directory, device=URL, frequencies="77") as daemon:
            proc = mpitof("capture", "--config", str(daemon.config), "--adaptive", "--max-frames", "5",
                          "--target-depth-std", "0.001mm", "-q", "-o", str(daemon.data / "through.h5"),
                          cwd=directory)
            assert proc.returncode == 0, proc.stderr
            assert "adaptive:" in proc.stdout and "budget" in proc.stdout
            sweep = load_sweep(daemon.data / "through.h5")
            assert sweep.complete and len(sweep) <= 5
            assert sweep.metadata["adaptive"]["budget_exhausted"]
    finally:
        shutil.rmtree(directory, ignore_errors=True)
