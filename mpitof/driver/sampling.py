"""How the board samples: its bucket count and phase shift (protocol 1.1) and its
readout window (protocol 1.2).

:class:`Sampling` owns the bucket count, the phase shift and the readout window
set through one camera, the WRITE_REGs that program them (BUCKETS,
PHASE_SHIFT_STEPS, WINDOW_X and WINDOW_Y) and the check of each read-back.  The board forgets the phase shift whenever its
frequency changes (``docs/protocol.md``, section 7), so :meth:`Sampling.program_frequency`
programs a frequency and writes the shift again; and a board reset forgets both,
so recovery (:mod:`.recovery`) calls :meth:`Sampling.reapply` (which writes the
window again too).  On a 1.0 board a 4-bucket, unshifted, full-sensor camera
sends none of these requests.
"""

from __future__ import annotations

import math

from mpitof import errors
from mpitof.driver.checks import phase_reach
from mpitof.driver.settings import Settings
from mpitof.protocol import DEFAULT_BUCKETS, PacketType, Register, RegisterValue, pack_span, phase_shift_rad


class Sampling:
    """The bucket count and phase shift of one camera.

    Parameters
    ----------
    settings : Settings
        The board's identity and settings; its commands carry the writes.

    Attributes
    ----------
    buckets : int
        Buckets per frame the board was set to (4 after power-on).
    phase_shift_steps : int
        The phase shift wanted at every frequency, PLL steps (0: none).
    applied_steps : int
        The phase shift the board holds now (0 after every frequency change).
    roi : (int, int, int, int) or None
        The readout window ``(x0, x1, y0, y1)`` the board was set to; None: the
        whole sensor.
    """

    def __init__(self, settings: Settings):
        self._settings = settings
        self.buckets = DEFAULT_BUCKETS
        self.phase_shift_steps = 0
        self.applied_steps = 0
        self.roi: tuple[int, int, int, int] | None = None

    @property
    def url(self) -> str:
        """The URL of the transport, for messages."""
        return self._settings.url

    @property
    def steps_per_period(self) -> int:
        """Phase steps per modulation period at the current frequency, ``8 C``
        (0 before a frequency is set, or on a board without phase shift)."""
        if self._settings.frequency_index is None or not self._settings.info.phase_shift:
            return 0
        return self._settings.steps_per_period

    def radians(self, steps: int) -> float:
        """``steps`` as a phase of the fundamental at the current frequency, radians."""
        return phase_shift_rad(steps, self.steps_per_period)

    def apply_buckets(self, n: int) -> int:
        """Set ``n`` buckets (already checked); a 1.0 board is sent nothing (it has 4)."""
        if self._settings.info.buckets_settable:
            self._write(Register.BUCKETS, n, "BUCKETS")
        self.buckets = n
        return n

    def apply_roi(self, roi: tuple[int, int, int, int] | None) -> tuple[int, int, int, int] | None:
        """Set the readout window (already checked; None: the whole sensor).  A board
        without the window is sent nothing (it reads out the whole sensor)."""
        if self._settings.info.window:
            self._write_window(roi)
        self.roi = roi
        return roi

    def _write_window(self, roi: tuple[int, int, int, int] | None) -> None:
        info = self._settings.info
        x0, x1, y0, y1 = roi if roi is not None else (0, info.width, 0, info.height)
        self._write(Register.WINDOW_X, pack_span(x0, x1), "WINDOW_X")
        self._write(Register.WINDOW_Y, pack_span(y0, y1), "WINDOW_Y")

    def apply_phase_shift(self, steps: int) -> tuple[int, float]:
        """Want ``steps`` at every frequency (already checked); apply it at the current one.

        A shift beyond the current frequency's reach is refused and changes nothing.
        Returns the steps and their radians at the current frequency (NaN, or 0.0
        for no shift, before a frequency is set).
        """
        if self._settings.frequency_index is None:
            self.phase_shift_steps = steps
            return steps, 0.0 if steps == 0 else math.nan
        self._check_reach(steps)
        self.phase_shift_steps = steps
        self._shift_now()
        return steps, self.radians(steps)

    def program_frequency(self, index: int) -> float:
        """Program frequency ``index``, then the phase shift wanted (the board reset it)."""
        hz = self._settings.apply_frequency(index)
        self.applied_steps = 0
        self._shift_now()
        return hz

    def reapply(self, *, always: bool = False) -> None:
        """Write the bucket count and the readout window again: after a board reset
        (which set them to 4 and the whole sensor) if they are not that, and
        ``always`` when another program may have changed them."""
        self.applied_steps = 0
        if self.buckets != DEFAULT_BUCKETS or (always and self._settings.info.buckets_settable):
            self._write(Register.BUCKETS, self.buckets, "BUCKETS")
        if self.roi is not None or (always and self._settings.info.window):
            self._write_window(self.roi)

    def _shift_now(self) -> None:
        steps = self.phase_shift_steps
        if steps == self.applied_steps:
            return
        self._check_reach(steps)
        self._write(Register.PHASE_SHIFT_STEPS, steps, "PHASE_SHIFT_STEPS")
        self.applied_steps = steps

    def _check_reach(self, steps: int) -> None:
        per = self.steps_per_period
        if steps and steps >= per:
            raise phase_reach(steps, int(self._settings.frequency_index or 0), per)

    def _write(self, address: Register, value: int, name: str) -> None:
        reply = self._settings.command(PacketType.WRITE_REG, RegisterValue(address, value).pack(), RegisterValue)
        if reply.address != address or reply.value != value:
            raise errors.ImplausibleReply(
                f"{self.url}: wrote {name} = {value}, the board reads back {reply.value} "
                f"(register 0x{reply.address:04X})"
            )
