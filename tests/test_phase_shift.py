"""The PLL phase shift end to end: register, read-back, frames, and what it does to z.

A step is ``2 pi / (8 C)`` of the modulation; the board resets the shift with every
frequency and the driver writes it again.  On the emulator the phase of z moves by
``2 pi k / (8 C)``, and harmonic m of a square correlation by m times that.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

import mpitof
from mpitof.capture.sweep import run_sweep
from mpitof.emulator import make_board
from mpitof.emulator.waveform import CorrelationWaveform
from mpitof.errors import BoardError, SettingError
from mpitof.protocol import ErrorCode, Register
from mpitof.solver import phasors

URL = "emulator://flat?seed=11&model=ideal"


def test_steps_per_period_is_eight_times_c_at_every_frequency():
    with mpitof.open_camera(URL) as cam:
        assert cam.phase_steps_per_period == 0  # no frequency yet
        assert cam.read_register(Register.PHASE_STEPS_PER_PERIOD) == 0
        for n in (1, 3, 40, 77):
            cam.set_frequency(n)
            c = cam.read_register(Register.PLL_C)
            assert cam.phase_steps_per_period == 8 * c == cam.read_register(Register.PHASE_STEPS_PER_PERIOD)


def test_the_shift_is_read_back_and_written_again_after_each_frequency():
    with mpitof.open_camera(URL) as cam:
        cam.set_frequency(40)
        per = cam.phase_steps_per_period
        steps, rad = cam.set_phase_shift(per // 4)
        assert steps == per // 4 and rad == pytest.approx(math.pi / 2)
        assert cam.read_register(Register.PHASE_SHIFT_STEPS) == per // 4
        cam.set_frequency(41)  # the board resets it; the driver writes it again
        assert cam.read_register(Register.PHASE_SHIFT_STEPS) == per // 4
        cam.write_register(Register.FREQUENCY_INDEX, 41)  # behind the driver's back: reset to 0
        assert cam.read_register(Register.PHASE_SHIFT_STEPS) == 0
        cam.set_phase_shift(0)
        assert cam.read_register(Register.PHASE_SHIFT_STEPS) == 0


def test_a_shift_beyond_the_pll_is_refused_by_the_driver_and_the_board():
    message = "phase shift 5000 steps is beyond the PLL's reach at n=40 (0..167 steps of 2pi/168)"
    with mpitof.open_camera(URL) as cam:
        cam.set_frequency(40)
        with pytest.raises(SettingError) as refused:
            cam.set_phase_shift(5000)
        assert str(refused.value) == message
        assert cam.phase_shift_steps == 0  # refused: nothing changed
        with pytest.raises(BoardError) as board:
            cam.write_register(Register.PHASE_SHIFT_STEPS, 5000)
        assert board.value.code == ErrorCode.OUT_OF_RANGE and str(board.value).endswith(message)
        for bad in (-1, 1.5, True, "3"):
            with pytest.raises(SettingError, match="integer number of PLL steps"):
                cam.set_phase_shift(bad)


def test_a_sweep_refuses_a_shift_one_of_its_frequencies_cannot_reach(tmp_path):
    path = tmp_path / "s.h5"
    with mpitof.open_camera(URL) as cam:
        with pytest.raises(SettingError, match=r"beyond the PLL's reach at n=77 \(0\.\.143 steps"):
            run_sweep(cam, [3, 77], 1000.0, path=path, phase_shift_steps=500)
        assert cam.transport.board.exposures_started == 0 and cam.phase_shift_steps == 0
    assert not path.exists()


def test_the_board_refuses_a_shift_while_exposing_and_forgets_it_at_reset():
    board = make_board("flat", {"seed": "1"})
    core = board._core
    core.program_frequency(10)
    core.write_register(Register.PHASE_SHIFT_STEPS, 7)
    core.start_exposure()
    with pytest.raises(Exception, match="while frame 1 is exposing") as busy:
        core.write_register(Register.PHASE_SHIFT_STEPS, 8)
    assert busy.value.code == ErrorCode.BUSY
    board.reset()
    assert board._core.register(Register.PHASE_SHIFT_STEPS) == 0


def _mean_phasor(frame) -> complex:
    return complex(phasors(frame.buckets[None])[..., 0].mean())


@pytest.mark.parametrize("n", [5, 40, 77])
def test_the_phase_of_z_moves_by_the_steps(n):
    with mpitof.open_camera(URL) as cam:
        cam.set_frequency(n)
        per = cam.phase_steps_per_period
        z0 = _mean_phasor(cam.capture_frame(n, 20_000))
        for k in (1, per // 8, per // 3, per - 1):
            cam.set_phase_shift(k)
            frame = cam.capture_frame(n, 20_000)
            assert frame.phase_shift_steps == k
            assert frame.phase_shift_rad == pytest.approx(2 * math.pi * k / per, rel=1e-12)
            moved = np.angle(_mean_phasor(frame) / z0)
            wanted = math.remainder(2 * math.pi * k / per, 2 * math.pi)
            assert moved == pytest.approx(wanted, abs=2e-3)
            cam.set_phase_shift(0)


def test_harmonic_m_moves_m_times():
    """A phase-step sweep at one frequency: z(delta) = sum_m b_m exp(j s_m m delta).

    With 4 buckets the 3rd harmonic aliases as exp(-3j psi) and the 5th as exp(+5j psi),
    so a shift delta turns them by -3 delta and +5 delta; their amplitudes, relative
    to the fundamental's, are the board's |c_3| and |c_5|.
    """
    serial = "EMU-00000001"
    n = 6
    with mpitof.open_camera(f"emulator://flat?seed=3&model=ideal&correlation=square&serial={serial}") as cam:
        cam.set_frequency(n)
        per = cam.phase_steps_per_period
        frames = []
        for i in range(24):
            cam.set_phase_shift(round(i * per / 24))
            frames.append(cam.capture_frame(n, 47_000))
        f_hz = frames[0].frequency_hz
    delta = np.array([f.phase_shift_rad for f in frames])
    z = np.array([_mean_phasor(f) for f in frames])
    orders = np.array([1, -3, 5, -7, 9, -11])
    design = np.exp(1j * np.outer(delta, orders))
    b, *_ = np.linalg.lstsq(design, z, rcond=None)
    c = np.abs(CorrelationWaveform.for_board(serial, "square").coefficients(f_hz))
    ratio = np.abs(b / b[0])
    assert ratio[1] == pytest.approx(c[1], abs=0.003)  # |c_3| ~ 0.11
    assert ratio[2] == pytest.approx(c[2], abs=0.003)  # |c_5| ~ 0.04
    residual = z - design @ b
    assert np.abs(residual).max() < 0.002 * abs(b[0])
