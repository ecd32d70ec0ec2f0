"""N-bucket sampling end to end: the board, the frames, the phasor, the noise, the file.

With 8 buckets harmonic m reaches z only when m = +-1 mod 8: on a square
correlation the -3x and +5x ghosts of 4-bucket sampling vanish, at twice the
exposure time, and the phasor's noise falls by sqrt(2).
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
import threading

import h5py
import numpy as np
import pytest

import mpitof
from mpitof.capture.sweep import resume_sweep, run_sweep
from mpitof.constants import BASE_FREQUENCY_HZ
from mpitof.emulator import make_board
from mpitof.emulator.scene import Scene
from mpitof.emulator.sensor import SensorModel
from mpitof.emulator.waveform import CorrelationWaveform, bucket_phasor
from mpitof.errors import CaptureInterrupted, SettingError, SolverError
from mpitof.protocol import ErrorCode, Register
from mpitof.solver import estimate_noise_sigma, phasors, saturation_mask

SQUARE = "emulator://flat?seed=21&model=ideal&correlation=square"


# -- the solver's side ------------------------------------------------------------------------


def _model_sweep(n_buckets: int, seed: int = 5, indices=range(1, 31)) -> tuple[np.ndarray, np.ndarray]:
    model = SensorModel(Scene.load("flat"), seed=seed)
    raw = np.stack([model.render(n * BASE_FREQUENCY_HZ, 47_000, frequency_index=n, n_buckets=n_buckets) for n in indices])
    mean = np.stack([model.expected_counts(n * BASE_FREQUENCY_HZ, 47_000, n_buckets=n_buckets) for n in indices])
    return raw, mean


@pytest.mark.parametrize("n_buckets", [4, 6, 8, 16])
def test_phasors_are_the_bucket_dft(n_buckets):
    raw = np.random.default_rng(n_buckets).integers(0, 65536, size=(5, n_buckets, 3, 4), dtype=np.uint16)
    z = phasors(raw)
    reference = np.moveaxis(np.stack([bucket_phasor(r) for r in raw]), 0, -1)
    assert z.shape == (3, 4, 5) and np.allclose(z, reference, rtol=0, atol=1e-9)
    z64 = phasors(raw, dtype=np.complex64)
    assert z64.dtype == np.complex64 and np.allclose(z64, reference, rtol=1e-6, atol=1e-2)


def test_four_buckets_stay_bit_identical_to_eq_4():
    raw = np.random.default_rng(0).integers(0, 65536, size=(7, 4, 5, 6), dtype=np.uint16)
    m = raw.astype(np.float64)
    z = phasors(raw)
    assert np.array_equal(z.real, np.moveaxis(m[:, 0] - m[:, 2], 0, -1))
    assert np.array_equal(z.imag, np.moveaxis(m[:, 3] - m[:, 1], 0, -1))


def test_saturation_mask_sees_every_bucket():
    raw = np.zeros((2, 8, 1, 3), dtype=np.uint16)
    raw[1, 6, 0, 2] = 65535
    assert saturation_mask(raw).tolist() == [[[False, False], [False, False], [False, True]]]


@pytest.mark.parametrize("seed", [1, pytest.param(2, marks=pytest.mark.slow)])
def test_the_noise_estimate_follows_the_bucket_count(seed):
    """E|n_z|^2 = 16 sigma_b^2 / N: the 8-bucket phasor is sqrt(2) quieter, and the
    estimator (from the even DFT bins) finds it from the counts alone."""
    found = {}
    for n_buckets in (4, 8):
        raw, mean = _model_sweep(n_buckets, seed)
        truth = np.sqrt(np.mean(np.abs(phasors(raw) - phasors(mean)) ** 2))
        sigma = estimate_noise_sigma(raw)
        assert sigma.shape == (120, 160)
        assert float(np.median(sigma)) == pytest.approx(truth, rel=0.03)
        found[n_buckets] = float(np.median(sigma))
    assert found[8] / found[4] == pytest.approx(1 / math.sqrt(2), rel=0.03)


def test_the_noise_estimate_needs_an_even_bucket_count():
    with pytest.raises(SolverError, match="even bucket count"):
        estimate_noise_sigma(np.ones((3, 5, 2, 2), dtype=np.uint16))


# -- the board's side ------------------------------------------------------------------------------


def test_an_8_bucket_exposure_lasts_twice_and_fills_16_chunks():
    board = make_board("flat", {"seed": "1"})
    core = board._core
    core.program_frequency(10)
    core.write_register(Register.BUCKETS, 8)
    exposure = core.start_exposure()
    assert core.status_reply().remaining_us == 2 * 47_000
    assert exposure.end_s - exposure.start_s == pytest.approx(2 * 0.047)
    with pytest.raises(Exception, match="while frame 1 is exposing") as busy:
        core.write_register(Register.BUCKETS, 4)
    assert busy.value.code == ErrorCode.BUSY
    board.clock.advance_to(exposure.end_s)
    core.service()
    header = core.stored_frame(1).header
    assert (header.buckets, header.total_bytes, header.chunk_count) == (8, 307_200, 16)
    assert header.integration_time_us == 47_000.0 and header.phase_shift_steps == 0
    board.reset()
    assert board._core.register(Register.BUCKETS) == 4


def test_the_board_names_the_bucket_counts_it_takes():
    board = make_board("flat", {"seed": "1"})
    for bad in (0, 3, 6, 16):
        with pytest.raises(Exception, match=r"buckets not allowed \(allowed: 4, 8\)") as refused:
            board._core.write_register(Register.BUCKETS, bad)
        assert refused.value.code == ErrorCode.OUT_OF_RANGE


def test_the_driver_refuses_what_the_board_does_not_sample():
    with mpitof.open_camera("emulator://flat?seed=1") as cam:
        for bad in (6, 2, 16):
            with pytest.raises(SettingError, match=rf"^{bad} buckets not allowed \(allowed: 4, 8\)$"):
                cam.set_buckets(bad)
        with pytest.raises(SettingError, match="bucket count must be an integer"):
            cam.set_buckets(8.0)
        assert cam.buckets == 4 and cam.transport.board.counters["WRITE_REG"] == 0


# -- frames and sweeps -----------------------------------------------------------------------------


def _aliased(ideal: np.ndarray, f_hz: np.ndarray, n_buckets: int, orders: set[int]) -> np.ndarray:
    """What the aliasing rule adds to z through the harmonics ``orders``.

    With ``2 W exp(j psi)`` the fundamental (``ideal``), harmonic m lands on z as
    ``2 W c_m exp(+j m psi)`` when m = 1 mod N and ``2 W conj(c_m) exp(-j m psi)``
    when m = -1 mod N (``mpitof.emulator.waveform``).
    """
    waveform = CorrelationWaveform.for_board("EMU-00000001", "square")
    c = waveform.coefficients(f_hz)
    unit, size = ideal / np.abs(ideal), np.abs(ideal)
    out = np.zeros_like(ideal)
    for j, m in enumerate(waveform.harmonics()):
        if m not in orders:
            continue
        if m % n_buckets == 1:
            out += size * c[:, j] * unit**m
        elif m % n_buckets == n_buckets - 1:
            out += size * np.conj(c[:, j]) * unit ** (-m)
    return out


def test_eight_buckets_have_no_3rd_or_5th_harmonic_ghost():
    """On the square correlation, z is the fundamental plus exactly the harmonics the
    rule lets through; the 3rd and 5th (the -3x and +5x ghosts) only with 4 buckets."""
    indices = list(range(1, 25, 2))
    content = {}
    for n_buckets in (4, 8):
        with mpitof.open_camera(SQUARE) as cam:
            sweep = run_sweep(cam, indices, 47_000.0, buckets=n_buckets)
            ideal = cam.transport.board.sensor.ideal_phasors(sweep.frequency_hz, 47_000.0)
        assert sweep.raw.shape == (len(indices), n_buckets, 120, 160)
        ghost = sweep.phasors() - ideal
        others = _aliased(ideal, sweep.frequency_hz, n_buckets, set(range(7, 64, 2)))
        low = _aliased(ideal, sweep.frequency_hz, n_buckets, {3, 5})
        scale = np.abs(ideal).mean(axis=(0, 1))
        rule = np.abs((ghost - others - low).mean(axis=(0, 1))) / scale
        assert rule.max() < 5e-4  # the rule, end to end (the pixel mean averages the noise)
        content[n_buckets] = np.abs((ghost - others).mean(axis=(0, 1))) / scale
    assert content[4].min() > 0.05  # |c_3| ~ 0.11, |c_5| ~ 0.04 at the low frequencies
    assert content[8].max() < 5e-4


def test_the_driver_reprograms_the_buckets_after_a_board_reset():
    with mpitof.open_camera("emulator://flat?seed=2&faults=reset_at:2") as cam:
        cam.set_buckets(8)
        cam.set_phase_shift(3)
        frames = list(cam.frames([3, 5, 7], 1000))
        assert [f.buckets.shape[0] for f in frames] == [8, 8, 8]
        assert [f.phase_shift_steps for f in frames] == [3, 3, 3]
        assert cam.stats.board_resets >= 1


@pytest.mark.parametrize("scheme", ["emulator+usb", "emulator+pty"])
def test_the_transports_carry_8_bucket_frames(scheme):
    got = {}
    for url in (f"{scheme}://flat?seed=8", "emulator://flat?seed=8"):
        with mpitof.open_camera(url) as cam:
            cam.set_buckets(8)
            got[url] = list(cam.frames([4, 9], 1000))
    ours, reference = got.values()
    for a, b in zip(ours, reference, strict=True):
        assert a.buckets.shape == (8, 120, 160) and np.array_equal(a.buckets, b.buckets)


def _mpitof(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "mpitof", *args], capture_output=True, text=True, timeout=300, check=False
    )


@pytest.mark.slow
def test_an_8_bucket_file_round_trips_capture_solve_inspect(tmp_path):
    path = tmp_path / "eight.h5"
    done = _mpitof("capture", "--device", SQUARE, "--buckets", "8", "--phase-shift", "2", "-f", "1:9", "-t", "2ms",
                   "--max-components", "1", "--no-daemon", "-q", "-o", str(path))
    assert done.returncode == 0, done.stderr
    sweep = mpitof.load_sweep(path)
    assert sweep.buckets == 8 and sweep.raw.shape == (9, 8, 120, 160)
    assert sweep.metadata["buckets"] == 8 and sweep.metadata["file_format_minor"] == 2
    assert sweep.phase_shift_steps.tolist() == [2] * 9 and np.all(sweep.phase_shift_rad > 0)
    assert sweep.decomposition is not None and int(sweep.decomposition["count"].max()) == 1
    again = _mpitof("solve", str(path), "--max-components", "1")
    assert again.returncode == 0, again.stderr
    shown = _mpitof("inspect", "--json", str(path))
    assert shown.returncode == 0, shown.stderr
    info = json.loads(shown.stdout)
    assert (info["buckets"], info["shape"], info["phase_shift_steps"]) == (8, [9, 8, 120, 160], [2])
    assert info["file_format"] == "1.2" and "decomposition" in info
    text = _mpitof("inspect", str(path)).stdout
    assert "buckets:     8 per frame (file format 1.2)" in text and "phase shift: 2 PLL steps" in text


def _interrupted(path, url, **kwargs):
    stop = threading.Event()
    with mpitof.open_camera(url) as cam:
        with pytest.raises(CaptureInterrupted):
            run_sweep(cam, [3, 5, 7], 1000.0, path=path, stop=stop, progress=lambda p: stop.set(), **kwargs)


def test_resume_samples_as_the_file_did(tmp_path):
    path = tmp_path / "r.h5"
    _interrupted(path, "emulator://flat?seed=3", buckets=8, phase_shift_steps=4)
    with mpitof.open_camera("emulator://flat?seed=3&firmware=1.0.0") as old:
        with pytest.raises(SettingError, match="protocol 1.0; 8-bucket sampling needs 1.1"):
            resume_sweep(old, path)
    assert mpitof.load_sweep(path).status == "aborted"
    with mpitof.open_camera("emulator://flat?seed=3") as cam:  # starts at 4 buckets, unshifted
        sweep = resume_sweep(cam, path)
        assert cam.buckets == 8 and cam.phase_shift_steps == 4
    assert sweep.complete and sweep.raw.shape == (3, 8, 120, 160)
    assert sweep.phase_shift_steps.tolist() == [4, 4, 4]


def test_a_format_1_0_file_loads_as_4_buckets_unshifted_and_resumes(tmp_path):
    path = tmp_path / "old.h5"
    _interrupted(path, "emulator://flat?seed=3")
    with h5py.File(path, "r+") as h5:  # what mpitof wrote before format 1.1
        for name in ("phase_shift_steps", "phase_shift_rad"):
            del h5["entry/sweep"][name]
        for name in ("file_format_minor", "buckets", "planned_phase_shift_steps"):
            del h5["entry"].attrs[name]
    old = mpitof.load_sweep(path)
    assert old.buckets == 4 and old.phase_shift_steps.tolist() == [0]
    assert old.phase_shift_rad.tolist() == [0.0]
    with mpitof.open_camera("emulator://flat?seed=3") as cam:
        cam.set_buckets(8)  # the file decides: it holds 4-bucket frames
        sweep = resume_sweep(cam, path)
    assert sweep.complete and sweep.raw.shape[1] == 4 and sweep.phase_shift_steps.tolist() == [0, 0, 0]
