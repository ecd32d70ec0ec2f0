"""``mpitof capture``, ``info`` and ``inspect`` end to end, in real subprocesses."""

from __future__ import annotations

import json

import h5py
import numpy as np
import pytest
from clihelp import mpitof, one_line_error

from mpitof.capture.sweep import load_sweep
from mpitof.constants import BASE_FREQUENCY_HZ
from mpitof.emulator.response import SystemResponse
from mpitof.emulator.scene import Scene
from mpitof.emulator.sensor import SensorModel

# The ideal board, whose frames the sensor model's noise-free phasors describe exactly.
TRANSPORTS = {
    "inprocess": "emulator://paper?seed=4&model=ideal",
    "pty": "emulator+pty://paper?seed=4&model=ideal",
    "tcp": "emulator+tcp://paper?seed=4&model=ideal",
    "usb": "emulator+usb://paper?seed=4&model=ideal",
}
INDICES = [1, 2, 5, 9, 40, 77]


@pytest.fixture(scope="module")
def captures(tmp_path_factory):
    """One capture per transport path of the same seeded emulator, each made when a
    test first asks for it (the fast subset asks for the in-process one only)."""

    class Captures(dict):
        def __missing__(self, name):
            d = tmp_path_factory.mktemp(name)
            args = ("-f", ",".join(map(str, INDICES)), "-t", "2ms", "--no-solve", "-o", "s.h5")
            proc = mpitof("capture", "--device", TRANSPORTS[name], *args, cwd=d)
            assert proc.returncode == 0, proc.stderr
            self[name] = (d / "s.h5", proc)
            return self[name]

    return Captures()


def test_capture_progress_off_a_terminal_is_plain_lines(captures):
    _, proc = captures["inprocess"]
    assert "\r" not in proc.stderr  # stderr is a pipe: no bar redrawn in place
    progress = [line for line in proc.stderr.splitlines() if " frames, n=" in line]
    assert len(progress) == len(INDICES)  # fewer than ten frames: a line each
    assert progress[0].startswith("  capture:  17% 1/6 frames, n=1 f=0.79")
    assert progress[-1].startswith("  capture: 100% 6/6 frames, n=77 f=61.1")
    assert "frames/s, ETA " in progress[-1]


@pytest.mark.parametrize("name", [pytest.param(n, marks=pytest.mark.slow) if n != "inprocess" else n for n in TRANSPORTS])
def test_capture_file_layout_and_values(captures, name):
    path, proc = captures[name]
    assert proc.stdout.splitlines()[0].endswith("s.h5")
    assert "status=complete" in proc.stdout and "source=emulator" in proc.stdout
    with h5py.File(path, "r") as h5:
        entry = h5["entry"]
        assert entry.attrs["status"] == "complete"
        assert entry.attrs["source"] == "emulator"
        assert json.loads(entry.attrs["device"])["url"] == TRANSPORTS[name]
        assert json.loads(entry.attrs["config"])["sweep"]["integration_time_us"] == 2000
        raw = entry["sweep/raw"]
        assert raw.shape == (len(INDICES), 4, 120, 160) and raw.dtype == np.uint16
        assert entry["sweep/frequency_index"][...].tolist() == INDICES
        f = entry["sweep/frequency_hz"][...]
        # read back: the PLL's value, close to but not exactly n*f0
        np.testing.assert_allclose(f, np.array(INDICES) * BASE_FREQUENCY_HZ, rtol=1e-3)
        assert np.all(entry["sweep/integration_time_us"][...] == pytest.approx(2000, rel=1e-3))
        counters = entry["sweep/frame_counter"][...]
        assert np.all(np.diff(counters) > 0)
    # The raw data is the scene: phasors match the sensor model's noise-free phasors.
    sweep = load_sweep(path)
    model = SensorModel(Scene.load("paper"), seed=4, response=SystemResponse.for_board("EMU-00000001"))
    ideal = model.ideal_phasors(sweep.frequency_hz, 2000.0)
    sigma = model.noise_sigma(float(sweep.frequency_hz[0]), 2000.0)
    err = sweep.phasors() - ideal
    rms = np.sqrt(np.mean(np.abs(err) ** 2, axis=-1))
    assert np.median(rms / (np.sqrt(2) * sigma)) == pytest.approx(1.0, rel=0.15)


@pytest.mark.slow
def test_frames_identical_across_transports(captures):
    ref = load_sweep(captures["inprocess"][0]).raw
    for name in TRANSPORTS:
        np.testing.assert_array_equal(load_sweep(captures[name][0]).raw, ref)


@pytest.mark.slow
def test_default_capture_solves_and_says_emulator(tmp_path):
    proc = mpitof("capture", "--frequencies", "77", "-q", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert "no device configured; using the built-in emulator" in proc.stderr
    files = list((tmp_path / "captures").glob("sweep-*-0001.h5"))
    assert len(files) == 1
    assert "component 1: median depth" in proc.stdout
    sweep = load_sweep(files[0])
    assert sweep.complete and len(sweep) == 77
    assert sweep.decomposition is not None
    assert sweep.decomposition["depth"].shape[:2] == (120, 160)
    # auto-increment: a second capture takes the next number
    proc = mpitof("capture", "-f", "7", "--no-solve", "-q", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert (tmp_path / "captures" / files[0].name.replace("0001", "0002")).exists()


def test_inspect(captures, tmp_path):
    path, _ = captures["inprocess"]
    proc = mpitof("inspect", str(path), cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    out = proc.stdout
    assert "status:      complete" in out
    assert "EMULATED DATA" in out
    assert "n = 1..2,5,9,40,77" in out
    proc = mpitof("inspect", "--json", str(path), cwd=tmp_path)
    info = json.loads(proc.stdout)
    assert info["frames_captured"] == len(INDICES) and info["missing_indices"] == []


@pytest.mark.slow
def test_info(tmp_path):
    proc = mpitof("info", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert "160" in proc.stdout and "120" in proc.stdout


@pytest.mark.slow
def test_version_and_help(tmp_path):
    proc = mpitof("--version", cwd=tmp_path)
    assert proc.returncode == 0 and proc.stdout.startswith("mpitof ")
    for command in ("capture", "info", "inspect", "solve", "emulate"):
        proc = mpitof(command, "--help", cwd=tmp_path)
        assert proc.returncode == 0, (command, proc.stderr)
        assert "usage: mpitof " + command in proc.stdout
    proc = mpitof(cwd=tmp_path)
    assert proc.returncode == 2


@pytest.mark.parametrize(
    ("args", "code", "words"),
    [
        pytest.param(["-f", "0"], 2, "at least 1", marks=pytest.mark.slow),
        (["-f", "78"], 2, "highest index 77"),
        pytest.param(["-f", "-3"], 2, "start at 1", marks=pytest.mark.slow),
        pytest.param(["-f", "5:1"], 2, "backwards", marks=pytest.mark.slow),
        pytest.param(["-f", "one,two"], 2, "cannot read", marks=pytest.mark.slow),
        pytest.param(["-t", "0ms"], 2, "integration", marks=pytest.mark.slow),
        pytest.param(["-t", "5s"], 2, "integration", marks=pytest.mark.slow),
        pytest.param(["-t", "soon"], 2, "integration time", marks=pytest.mark.slow),
        (["--device", "bogus://x"], 3, "scheme"),
        pytest.param(["--device", "serial:///dev/ttyMPITOF_NONE"], 3, "/dev/ttyMPITOF_NONE", marks=pytest.mark.slow),
        pytest.param(["--device", "emulator://nosuchscene"], 2, "nosuchscene", marks=pytest.mark.slow),
        pytest.param(["--config", "missing.toml"], 2, "config file not found", marks=pytest.mark.slow),
    ],
)
def test_bad_input_is_one_line(tmp_path, args, code, words):
    proc = mpitof("capture", *args, "--no-solve", cwd=tmp_path)
    assert proc.returncode == code, proc.stderr
    assert words in one_line_error(proc)
    assert not (tmp_path / "captures").exists() or not list((tmp_path / "captures").iterdir())


@pytest.mark.slow
def test_bad_config_file(tmp_path):
    (tmp_path / "bad.toml").write_text("[sweep]\nintegration_time_us = 'long'\nfoo = 1\n")
    proc = mpitof("capture", "--config", "bad.toml", cwd=tmp_path)
    assert proc.returncode == 2
    line = one_line_error(proc)
    assert "bad.toml" in line and "foo" in line
    (tmp_path / "syntax.toml").write_text("[sweep]\nfrequencies = \n")
    proc = mpitof("capture", "--config", "syntax.toml", cwd=tmp_path)
    assert proc.returncode == 2 and "line 2" in one_line_error(proc)


@pytest.mark.slow
def test_unwritable_output(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("not a directory")
    proc = mpitof("capture", "-f", "3", "--no-solve", "-o", str(blocker / "sub" / "x.h5"), cwd=tmp_path)
    assert proc.returncode == 4
    assert "cannot create output directory" in one_line_error(proc)
    proc = mpitof("capture", "-f", "3", "--no-solve", "-o", str(blocker), cwd=tmp_path)
    assert proc.returncode == 4
    assert "already exists" in one_line_error(proc)
    assert blocker.read_text() == "not a directory"


@pytest.mark.slow
def test_full_disk_is_one_line_and_resume_finishes(tmp_path):
    """A file-size limit (EFBIG, as a full disk gives ENOSPC) in a real subprocess."""
    import resource
    import signal
    import subprocess
    import sys

    from clihelp import cli_env

    def limit() -> None:
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (2_000_000, 2_000_000))

    proc = subprocess.run(
        [sys.executable, "-m", "mpitof", "capture", "--device", "emulator://paper?seed=2", "-f", "40", "--no-solve", "-q", "-o", "x.h5"],
        cwd=tmp_path, env=cli_env(), preexec_fn=limit, capture_output=True, text=True, timeout=120,
    )
    assert proc.returncode == 4, proc.stderr
    line = one_line_error(proc)
    assert "file size limit" in line and "safe in the file" in line and "--resume" in line
    partial = load_sweep(tmp_path / "x.h5")
    assert 0 < len(partial) < 40
    proc = mpitof("capture", "--resume", "x.h5", "--device", "emulator://paper?seed=2", "--no-solve", "-q", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    whole = load_sweep(tmp_path / "x.h5")
    assert whole.complete and len(whole) == 40
    np.testing.assert_array_equal(whole.raw[: len(partial)], partial.raw)


@pytest.mark.slow
def test_example_script_runs(tmp_path):
    import subprocess
    import sys

    from clihelp import REPO, cli_env

    proc = subprocess.run(
        [sys.executable, str(REPO / "examples" / "integration_series.py"), "--frequencies", "1:5", "--times-ms", "5,20", "--out", "series"],
        cwd=tmp_path, env=cli_env(), capture_output=True, text=True, timeout=120,
    )
    assert proc.returncode == 0, proc.stderr
    assert "SNR" in proc.stdout
    for t in ("5ms", "20ms"):
        sweep = load_sweep(tmp_path / "series" / f"series-{t}.h5")
        assert sweep.complete and sweep.integration_time_us[0] == pytest.approx(float(t[:-2]) * 1000, rel=1e-3)
