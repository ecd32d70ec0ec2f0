"""``mpitof calibrate`` and calibrated capture/solve, in real subprocesses on the emulator.

Refusals are one line on stderr, with no traceback, and exit code 2.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import h5py
import pytest

from mpitof.calibration import load_calibration

REPO = Path(__file__).resolve().parents[1]
#: A 40 x 30 emulated sensor keeps the captures and solves quick (same board serial).
# The ideal board: these tests are about the command and the plain flat-target
# procedure, which the real board's harmonics defeat (the phase steps handle it).
SMALL = "width=40&height=30&model=ideal"


def mpitof(*args: str, cwd: Path, env: dict[str, str] | None = None) -> subprocess.CompletedProcess:
    environ = {k: v for k, v in os.environ.items() if not k.startswith("MPITOF_")}
    environ["PYTHONPATH"] = str(REPO) + os.pathsep + environ.get("PYTHONPATH", "")
    environ["XDG_CONFIG_HOME"] = str(cwd / "xdg")  # no user config file
    environ.update(env or {})
    return subprocess.run(
        [sys.executable, "-m", "mpitof", *args],
        cwd=cwd,
        env=environ,
        capture_output=True,
        text=True,
        timeout=240,
    )


def assert_one_line_error(result: subprocess.CompletedProcess, pattern: str) -> None:
    assert result.returncode == 2, result.stderr
    lines = [line for line in result.stderr.splitlines() if "error:" in line]
    assert len(lines) == 1, result.stderr
    assert "Traceback" not in result.stderr
    assert re.search(pattern, lines[0]), lines[0]


@pytest.fixture(scope="module")
def workdir(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("calibrate")


@pytest.fixture(scope="module")
def calibration_file(workdir) -> Path:
    # The flat-target procedure, also on a board that could take phase steps.
    result = mpitof(
        "calibrate", "--distance", "2.0", "--phase-steps", "0", "--device", "emulator://flat?model=ideal",
        "-o", "cal.h5", cwd=workdir,
    )
    assert result.returncode == 0, result.stderr
    path = workdir / "cal.h5"
    assert path.is_file()
    return path


@pytest.mark.slow
def test_calibrate_without_a_device_takes_phase_steps_on_the_real_board(workdir):
    result = mpitof("calibrate", "--distance", "2.0", "-f", "1:20", "-o", "real-steps.h5", cwd=workdir)
    assert result.returncode == 0, result.stderr
    assert "no device configured; using the emulator's flat target" in result.stderr
    out = result.stdout.splitlines()
    assert out[0] == "real-steps.h5"
    assert "board EMU-00000001" in out[1] and "20 frequencies" in out[1] and "32 phase steps" in out[1]
    assert any(line.startswith("delay map:") for line in out)
    header = next(i for i, line in enumerate(out) if line.lstrip().startswith("n "))
    assert "|b-3|" in out[header] and len(out) > header + 3
    cal = load_calibration(workdir / "real-steps.h5")
    assert cal.harmonics is not None and cal.pixel_maps is not None


@pytest.mark.slow
def test_calibrate_reports_residual_phase_error_per_frequency(workdir, calibration_file):
    result = mpitof(
        "calibrate", "--distance", "2.0", "--phase-steps", "0", "--device", "emulator://flat?model=ideal",
        "-o", "again.h5", cwd=workdir,
    )
    assert result.returncode == 0, result.stderr
    out = result.stdout.splitlines()
    assert out[0] == "again.h5"
    assert "board EMU-00000001" in out[1] and "77 frequencies" in out[1]
    header = next(i for i, line in enumerate(out) if line.lstrip().startswith("n "))
    rows = out[header + 1 :]
    assert len(rows) == 77
    assert [int(r.split()[0]) for r in rows] == list(range(1, 78))
    assert any("residual phase error" in line for line in out)
    assert any("constant delay 18.5" in line for line in out)


@pytest.mark.slow
def test_existing_output_is_kept(workdir, calibration_file):
    result = mpitof("calibrate", "--distance", "2.0", "-o", "cal.h5", cwd=workdir)
    assert_one_line_error(result, r"cal\.h5: exists.*--force")


@pytest.mark.slow
def test_second_distance_and_saved_sweeps(workdir):
    result = mpitof(
        "calibrate", "-d", "2", "-d", "3.5", "-f", "1:16", "--device", f"emulator://flat?{SMALL}",
        "-o", "two.h5", "-q", "--save-sweeps", "sweeps", cwd=workdir,
    )
    assert result.returncode == 0, result.stderr
    assert "the distances agree" in result.stdout
    cal = load_calibration(workdir / "two.h5")
    assert cal.distances_m == (2.0, 3.5)
    assert list(cal.frequency_index) == list(range(1, 17))
    saved = sorted(p.name for p in (workdir / "sweeps").iterdir())
    assert saved == ["calibration-target-2m.h5", "calibration-target-3.5m.h5"]
    # The same calibration from the saved files, without a device.
    again = mpitof(
        "calibrate", "-d", "2", "-d", "3.5", "--sweep", "sweeps/calibration-target-2m.h5",
        "--sweep", "sweeps/calibration-target-3.5m.h5", "-o", "from-files.h5", "-q", cwd=workdir,
    )
    assert again.returncode == 0, again.stderr
    from_files = load_calibration(workdir / "from-files.h5")
    assert from_files.sweeps[0].endswith("calibration-target-2m.h5")


@pytest.mark.slow
def test_non_flat_target_is_refused(workdir):
    result = mpitof("calibrate", "-d", "2", "-f", "20", "--device", f"emulator://paper?{SMALL}", "-o", "paper.h5", cwd=workdir)
    assert_one_line_error(result, r"not a single flat surface.*calibration target is emulator://flat")
    assert not (workdir / "paper.h5").exists()


@pytest.mark.slow
def test_too_dark_target_is_refused(workdir):
    result = mpitof(
        "calibrate", "-d", "2", "-f", "20", "-t", "20us", "--device", f"emulator://flat?{SMALL}", "-o", "dark.h5",
        cwd=workdir,
    )
    assert_one_line_error(result, r"too dark to fit.*integration time")


@pytest.mark.slow
def test_capture_and_solve_apply_and_record_the_calibration(workdir, calibration_file):
    result = mpitof(
        "capture", "-f", "77", "--device", f"emulator://paper?{SMALL}", "-o", "paper.h5", "-q",
        "--calibration", "cal.h5", cwd=workdir,
    )
    assert result.returncode == 0, result.stderr
    assert "calibration: cal.h5" in result.stdout
    cal = load_calibration(calibration_file)
    with h5py.File(workdir / "paper.h5") as h5:
        attrs = h5["entry/decomposition"].attrs
        assert attrs["calibration"] == str(calibration_file.resolve())
        assert attrs["calibration_id"] == cal.calibration_id
        assert attrs["calibration_serial_number"] == "EMU-00000001"
        assert attrs["calibration_phase_rad"].shape == (77,)
    # solve picks it up from the environment too.
    solved = mpitof("solve", "paper.h5", cwd=workdir, env={"MPITOF_CALIBRATION": "cal.h5"})
    assert solved.returncode == 0, solved.stderr
    assert "calibration: cal.h5" in solved.stdout


def test_calibration_from_config_file_and_flag(tmp_path, monkeypatch):
    from mpitof.cli.common import config_from_args
    from mpitof.cli.main import build_parser

    monkeypatch.delenv("MPITOF_CALIBRATION", raising=False)

    config = tmp_path / "mpitof.toml"
    config.write_text('[solver]\ncalibration = "from-file.h5"\n')
    parser = build_parser()
    args = parser.parse_args(["solve", "x.h5", "--config", str(config)])
    assert str(config_from_args(args).solver.calibration) == "from-file.h5"
    args = parser.parse_args(["solve", "x.h5", "--config", str(config), "--calibration", "flag.h5"])
    assert str(config_from_args(args).solver.calibration) == "flag.h5"


@pytest.mark.slow
def test_calibration_from_another_board_is_refused_before_capturing(workdir, calibration_file):
    result = mpitof(
        "capture", "-f", "20", "--device", f"emulator://paper?serial=EMU-00000002&{SMALL}", "-o", "other.h5", "-q",
        "--calibration", "cal.h5", cwd=workdir,
    )
    assert_one_line_error(result, r"taken on board EMU-00000001, but the sweep comes from board EMU-00000002")
    assert not (workdir / "other.h5").exists()


@pytest.mark.slow
def test_calibration_over_other_frequencies_is_refused(workdir, calibration_file):
    result = mpitof(
        "calibrate", "-d", "2", "-f", "1:12", "--device", f"emulator://flat?{SMALL}", "-o", "short.h5", "-q",
        cwd=workdir,
    )
    assert result.returncode == 0, result.stderr
    capture = mpitof(
        "capture", "-f", "16", "--device", f"emulator://paper?{SMALL}", "-o", "p16.h5", "-q", "--no-solve",
        cwd=workdir,
    )
    assert capture.returncode == 0, capture.stderr
    refused = mpitof("solve", "p16.h5", "--calibration", "short.h5", cwd=workdir)
    assert refused.returncode == 2
    assert "does not cover the sweep's frequency set" in refused.stderr
    assert "Traceback" not in refused.stderr
    with h5py.File(workdir / "p16.h5") as h5:
        assert "decomposition" not in h5["entry"]


@pytest.mark.slow
def test_sweep_file_given_as_calibration_is_refused(workdir):
    capture = mpitof(
        "capture", "-f", "8", "--device", f"emulator://paper?{SMALL}", "-o", "small.h5", "-q", "--no-solve",
        cwd=workdir,
    )
    assert capture.returncode == 0, capture.stderr
    refused = mpitof("solve", "small.h5", "--calibration", "small.h5", cwd=workdir)
    assert refused.returncode == 2
    assert "sweep file, not a calibration" in refused.stderr


def test_calibrate_help_lists_the_options(workdir):
    result = mpitof("calibrate", "--help", cwd=workdir)
    assert result.returncode == 0
    for flag in ("--distance", "--frequencies", "--device", "--output", "--sweep", "--phase-steps"):
        assert flag in result.stdout


@pytest.mark.slow
def test_phase_steps_out_of_range_are_refused_before_capturing(workdir):
    result = mpitof("calibrate", "-d", "2", "--phase-steps", "5", "-o", "steps.h5", cwd=workdir)
    assert_one_line_error(result, r"--phase-steps 5: must be 0 or in 16\.\.1024")
    assert not (workdir / "steps.h5").exists()


def emulator_shifts_phase(url: str) -> bool:
    import mpitof as api
    from mpitof.calibration import supports_phase_steps

    with api.open_camera(url) as camera:
        return supports_phase_steps(camera)


@pytest.mark.slow
def test_phase_steps_where_the_board_has_them_else_the_flat_target_sweep(workdir):
    # A board that can shift its phase takes the phase-step sweep (harmonics, maps;
    # format 2); one that cannot (protocol 1.0 firmware) the plain sweep (format 1).
    url = f"emulator://flat?{SMALL}"
    result = mpitof(
        "calibrate", "-d", "2", "-f", "1:8", "--phase-steps", "32", "--device", url, "-o", "auto.h5", cwd=workdir,
    )
    assert result.returncode == 0, result.stderr
    cal = load_calibration(workdir / "auto.h5")
    with h5py.File(workdir / "auto.h5") as h5:
        version = h5["calibration"].attrs["format_version"]
    if emulator_shifts_phase(url):
        assert cal.phase_steps == 32 and cal.harmonics is not None and cal.pixel_maps is not None
        assert version == 2 and "|b-3|" in result.stdout and "delay map:" in result.stdout
    else:
        assert cal.harmonics is None and cal.pixel_maps is None and cal.phase_steps == 0
        assert version == 1 and "residual phase error" in result.stdout
