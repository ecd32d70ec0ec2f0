"""Solving applies a whole calibration and picks the solver's model from it.

On the realistic board (the default), a phase-step calibration of the flat target
makes ``mpitof solve`` decompose with harmonic atoms and real, non-negative
amplitudes, take each pixel's delay out of its depths and store the misfit map;
``--harmonics`` and ``--amplitudes`` choose otherwise, and asking for what the
data cannot give is refused in one line.
"""

from __future__ import annotations

import h5py
import numpy as np
import pytest
from clihelp import mpitof as run_cli

import mpitof
from mpitof.calibration import calibrate_phase_steps, calibrate_sweeps, save_calibration
from mpitof.calibration.capture import capture_calibration, capture_target
from mpitof.capture.decompose import solver_inputs
from mpitof.capture.sweep import load_sweep, run_sweep
from mpitof.cli import exitcodes
from mpitof.emulator.scene import Scene
from mpitof.errors import CalibrationError, SolverError

SMALL = "width=40&height=30"
INDICES = list(range(1, 31))
T_US = 47_000.0


@pytest.fixture(scope="module")
def work(tmp_path_factory):
    return tmp_path_factory.mktemp("models")


@pytest.fixture(scope="module")
def calibration(work):
    frames = capture_calibration(f"emulator://flat?distance_m=2&seed=3&{SMALL}", INDICES, T_US, phase_steps=32)
    cal, _ = calibrate_phase_steps(frames, 2.0)
    save_calibration(cal, work / "steps.h5")
    return work / "steps.h5"


@pytest.fixture(scope="module")
def plain_calibration(work):
    """A calibration without phase steps (on the ideal board, which it suits)."""
    flat = capture_target(f"emulator://flat?distance_m=2&seed=3&{SMALL}&model=ideal", INDICES, T_US)
    cal, _ = calibrate_sweeps([flat], [2.0])
    save_calibration(cal, work / "plain.h5")
    return work / "plain.h5"


@pytest.fixture(scope="module")
def paper(work):
    path = work / "paper.h5"
    with mpitof.open_camera(f"emulator://paper?seed=4&{SMALL}") as camera:
        run_sweep(camera, INDICES, T_US, path=path)
    return path


def copy_of(paper, tmp_path, name="p.h5"):
    target = tmp_path / name
    target.write_bytes(paper.read_bytes())
    return target


def test_the_calibrated_real_board_gives_the_paper_scene(paper, calibration, tmp_path):
    path = copy_of(paper, tmp_path)
    proc = run_cli("solve", str(path), "--calibration", str(calibration), cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    with h5py.File(path) as h5:
        attrs = h5["entry/decomposition"].attrs
        assert bool(attrs["harmonics"]) and attrs["amplitude_model"] == "physical"
        assert bool(attrs["calibration_pixel_maps"]) and bool(attrs["calibration_harmonics"])
        misfit = h5["entry/decomposition/misfit"][...]
        assert misfit.shape == (30, 40) and misfit.dtype == np.uint8
    dec = load_sweep(path).decomposition
    depth, count = dec["depth"], dec["count"]
    assert np.mean(count[:, :20] == 3) >= 0.99 and np.mean(count[:, 20:] == 2) >= 0.99
    for layer in Scene.load("paper").layers:
        found = depth[np.abs(depth - layer.depth_m) < 0.5]
        assert abs(float(np.median(found)) - layer.depth_m) < 0.01, layer.name
    assert float(np.mean(dec["misfit"])) <= 0.01


def test_without_harmonic_correction_the_real_board_shows_ghosts(paper, calibration):
    sweep = load_sweep(paper)
    off = solver_inputs(sweep, mpitof.calibration.load_calibration(calibration), harmonics="off", amplitudes="complex")
    assert off.harmonics is None and off.amplitudes == "complex"
    r = mpitof.solver.decompose(
        off.z, sweep.frequency_hz, 3, noise_sigma=mpitof.solver.estimate_noise_sigma(sweep.raw) * off.noise_scale,
        calibration=off.response,
    )
    # The right half has two layers; the ghosts make a third path in most of its pixels.
    assert np.mean(np.asarray(r.count)[:, 20:] > 2) > 0.5


def test_uncalibrated_data_is_solved_with_complex_amplitudes(paper):
    inputs = solver_inputs(load_sweep(paper))
    assert inputs.amplitudes == "complex" and inputs.harmonics is None and inputs.depth_offset_m is None


@pytest.mark.slow
@pytest.mark.parametrize(
    "flags, pattern",
    [
        (["--harmonics", "on"], r"harmonic correction needs a calibration with harmonic data"),
        pytest.param(
            ["--amplitudes", "physical"], r"physical amplitude model needs calibrated data", marks=pytest.mark.slow
        ),
    ],
)
def test_what_uncalibrated_data_cannot_give_is_refused(paper, tmp_path, flags, pattern):
    path = copy_of(paper, tmp_path)
    proc = run_cli("solve", str(path), *flags, cwd=tmp_path)
    assert proc.returncode == exitcodes.SOLVER
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in proc.stderr
    assert pattern.split(" ")[0] in lines[0]
    with h5py.File(path) as h5:
        assert "decomposition" not in h5["entry"]  # nothing was written


@pytest.mark.slow
def test_a_calibration_without_harmonics_is_refused_when_they_are_asked_for(paper, plain_calibration, tmp_path):
    path = copy_of(paper, tmp_path)
    proc = run_cli("solve", str(path), "--calibration", str(plain_calibration), "--harmonics", "on", cwd=tmp_path)
    assert proc.returncode == exitcodes.USAGE
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "no harmonic coefficients" in lines[0] and "phase" in lines[0]
    with pytest.raises(CalibrationError, match="no harmonic coefficients"):
        solver_inputs(load_sweep(paper), mpitof.calibration.load_calibration(plain_calibration), harmonics="on")


def test_bad_model_choices_are_refused(paper):
    sweep = load_sweep(paper)
    with pytest.raises(SolverError, match="harmonics must be one of auto, on, off"):
        solver_inputs(sweep, harmonics="sometimes")
    with pytest.raises(SolverError, match="amplitudes must be one of auto, complex, physical"):
        solver_inputs(sweep, amplitudes="real")
    with pytest.raises(SolverError, match="physical amplitude model needs calibrated data"):
        solver_inputs(sweep, amplitudes="physical")
    with pytest.raises(SolverError, match="harmonic correction needs a calibration"):
        solver_inputs(sweep, harmonics="on")


@pytest.mark.slow
def test_the_model_flags_are_in_the_help(tmp_path):
    for command in ("solve", "capture"):
        proc = run_cli(command, "--help", cwd=tmp_path)
        assert "--harmonics" in proc.stdout and "--amplitudes" in proc.stdout


@pytest.mark.parametrize("n_buckets", [4, 8])
def test_the_noise_estimate_holds_on_the_real_board(n_buckets):
    """A 1 % mismatch of each pixel's two taps leaks the signal into the null
    combinations; the estimate fits it out instead of reading it as noise."""
    sensor = mpitof.emulator.make_board("flat", {"seed": "2", "distance_m": "2.7", "width": "40", "height": "30"}).sensor
    assert not sensor.fixed_pattern.is_none  # the default board has the fixed pattern
    f = np.arange(1, 78) * mpitof.constants.BASE_FREQUENCY_HZ
    raw = np.stack([sensor.render(x, T_US, frequency_index=i, n_buckets=n_buckets) for i, x in enumerate(f)])
    mean = np.stack([sensor.expected_counts(x, T_US, n_buckets=n_buckets) for x in f])
    truth = np.sqrt(np.mean(np.abs(mpitof.solver.phasors(raw) - mpitof.solver.phasors(mean)) ** 2))
    assert float(np.median(mpitof.solver.estimate_noise_sigma(raw))) == pytest.approx(truth, rel=0.05)
