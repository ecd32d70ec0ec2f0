"""The emulated board's device state behind its packet interface.

:class:`BoardCore` is what the FPGA's logic holds: the register map, the PLL and
integration settings, the status flags, the integration timer and the frame buffer
(:class:`~mpitof.emulator.frames.FrameBuffer`).  It knows no bytes and no packets:
:class:`~mpitof.emulator.board.Board` decodes a request, calls one method here and
packs the reply.  A request the board refuses raises :class:`Refusal`, which the
board turns into an ERROR reply.

The firmware version decides the protocol minor version the board speaks: 1.0.x
is a protocol 1.0 board (no phase shift, 4 buckets: the 1.1 registers answer
BAD_ADDRESS), 1.1.x speaks 1.1 (no readout window: the 1.2 registers answer
BAD_ADDRESS), 1.2.x speaks 1.2 (no lens registers), 1.3.0 and later speak 1.3.
"""

from __future__ import annotations

import math
from collections import Counter

from mpitof import constants
from mpitof.driver.lens import Lens, default_lens
from mpitof.emulator.clock import Clock
from mpitof.emulator.frames import Exposure, FrameBuffer, Sensor, StoredFrame
from mpitof.emulator.pll import PllSetting, best_setting
from mpitof.errors import SettingError
from mpitof.protocol import (
    DEFAULT_BUCKETS,
    LENS_REGISTERS,
    MINOR_1_REGISTERS,
    MINOR_2_REGISTERS,
    MINOR_3_REGISTERS,
    PROTOCOL_MINOR_VERSION,
    PROTOCOL_VERSION,
    WRITABLE_REGISTERS,
    BoardFlag,
    BoardState,
    ChunkReply,
    Control,
    ErrorCode,
    IdentifyReply,
    Register,
    StatusFlag,
    StatusReply,
    bucket_mask,
    pack_float,
    pack_span,
    steps_per_period,
    unpack_span,
)

#: Temperature above which STATUS sets OVER_TEMPERATURE, milli-degrees C.
OVER_TEMPERATURE_MC = 70_000
#: Default time constant of the board's warm-up from 30 to 36 degrees C, seconds.
WARMUP_TIME_CONSTANT_S = 900.0
#: Bucket counts a protocol 1.1 board samples (8 rejects the 3rd and 5th harmonics).
BUCKET_CHOICES = (4, 8)
#: The :class:`~mpitof.driver.lens.Lens` field each of the LENS_REGISTERS holds.
LENS_FIELDS = ("fx", "fy", "cx", "cy", "k1", "k2", "k3")


class Refusal(Exception):
    """A request the board answers with an ERROR reply (``code``, ``message``)."""

    def __init__(self, code: ErrorCode, message: str):
        super().__init__(message)
        self.code = code
        self.message = message


class BoardCore:
    """Registers, PLL, integration timer, status flags and frame buffer of the board.

    Parameters
    ----------
    sensor : Sensor
        Renders the frames.
    clock : Clock
        Times the exposures.
    firmware_version : tuple of int
        (major, minor, patch), each 0..255.
    emulator : bool
        Whether BOARD_FLAGS has the EMULATOR bit.
    reference_clock_hz : int
        PLL and integration-timer reference, 5 MHz..1 GHz.
    chunk_size_bytes : int
        Frame bytes per READ_CHUNK reply, even, 1024..61428.
    frame_buffer_depth : int
        Completed frames kept, 1..16.
    counters : collections.Counter
        The board's counters (the frame buffer adds ``frames_rendered``).
    warmup_time_constant_s : float, optional
        Time constant of the warm-up (:meth:`temperature_mc`), seconds, > 0.

    Raises
    ------
    SettingError
        If a parameter is outside its range, or the sensor is larger than the
        PMD19k-2 (a sweep file holds no larger frames).

    Notes
    -----
    :meth:`power_on` starts a power-on: every setting back to its default and an
    empty frame buffer.  ``exposures_started`` counts across power-ons.
    """

    def __init__(
        self,
        sensor: Sensor,
        clock: Clock,
        *,
        firmware_version: tuple[int, int, int],
        emulator: bool,
        reference_clock_hz: int,
        chunk_size_bytes: int,
        frame_buffer_depth: int,
        counters: Counter[str],
        warmup_time_constant_s: float = WARMUP_TIME_CONSTANT_S,
    ):
        if not (math.isfinite(warmup_time_constant_s) and warmup_time_constant_s > 0.0):
            raise SettingError(f"warm-up time constant {warmup_time_constant_s!r} s must be > 0")
        self.warmup_time_constant_s = float(warmup_time_constant_s)
        if len(firmware_version) != 3 or not all(0 <= v <= 255 for v in firmware_version):
            raise SettingError(f"firmware version {firmware_version} must be 3 numbers in 0..255")
        if not 5_000_000 <= reference_clock_hz <= 1_000_000_000:
            raise SettingError(f"reference clock {reference_clock_hz} Hz outside 5 MHz..1 GHz")
        if not (1024 <= chunk_size_bytes <= ChunkReply.MAX_DATA_BYTES and chunk_size_bytes % 2 == 0):
            raise SettingError(
                f"chunk size {chunk_size_bytes} must be even and in 1024..{ChunkReply.MAX_DATA_BYTES}"
            )
        if not 1 <= frame_buffer_depth <= 16:
            raise SettingError(f"frame buffer depth {frame_buffer_depth} outside 1..16")
        if not (1 <= sensor.width <= constants.SENSOR_WIDTH and 1 <= sensor.height <= constants.SENSOR_HEIGHT):
            raise SettingError(
                f"sensor size {sensor.width}x{sensor.height} outside 1..{constants.SENSOR_WIDTH}"
                f"x1..{constants.SENSOR_HEIGHT} (the PMD19k-2's)"
            )
        self.sensor = sensor
        self.clock = clock
        self.firmware_version = tuple(firmware_version)
        self.emulator = bool(emulator)
        self.reference_clock_hz = int(reference_clock_hz)
        self.chunk_size_bytes = int(chunk_size_bytes)
        self.frame_buffer_depth = int(frame_buffer_depth)
        self.counters = counters
        self.base_frequency_hz = round(constants.BASE_FREQUENCY_HZ)
        self.min_frequency_index = 1
        self.max_frequency_index = constants.MAX_FREQUENCY_INDEX
        self.min_integration_time_us = round(constants.MIN_INTEGRATION_TIME_US)
        self.max_integration_time_us = round(constants.MAX_INTEGRATION_TIME_US)
        self.default_integration_cycles = self.cycles_for_ns(round(constants.DEFAULT_INTEGRATION_TIME_US * 1000))
        #: Exposures started since the board was built, across power-ons.
        self.exposures_started = 0
        #: Protocol minor version: 0 for firmware 1.0.x, 1 for 1.1.x, else 2.
        release = self.firmware_version[:2]
        self.protocol_minor = (
            PROTOCOL_MINOR_VERSION if release >= (1, 3) else 2 if release >= (1, 2) else 1 if release >= (1, 1) else 0
        )
        self.bucket_choices = BUCKET_CHOICES if self.protocol_minor >= 1 else (DEFAULT_BUCKETS,)

    def power_on(self, boot_id: int) -> None:
        """Start power-on ``boot_id``: settings to defaults, frame buffer emptied."""
        self.boot_id = boot_id
        self.boot_time_s = self.clock.now()
        #: Set by a CONTROL write with SOFT_RESET; the board then powers on again.
        self.reset_requested = False
        self.frequency_index = 0
        self.pll: PllSetting | None = None
        self.integration_cycles = self.default_integration_cycles
        self.scratch = 0
        self.phase_shift_steps = 0
        self.buckets = DEFAULT_BUCKETS
        #: The readout window, (x0, x1) and (y0, y1), half-open: the whole sensor after power-on.
        self.window_x = (0, self.sensor.width)
        self.window_y = (0, self.sensor.height)
        self.flags = StatusFlag.POWER_ON
        self.frames = FrameBuffer(
            self.sensor,
            depth=self.frame_buffer_depth,
            chunk_size_bytes=self.chunk_size_bytes,
            reference_clock_hz=self.reference_clock_hz,
            boot_id=boot_id,
            boot_time_s=self.boot_time_s,
            counters=self.counters,
        )

    @property
    def exposing(self) -> Exposure | None:
        """The exposure in flight, if any."""
        return self.frames.exposing

    def uptime_s(self) -> float:
        """Seconds since power-on."""
        return self.clock.now() - self.boot_time_s

    def temperature_mc(self) -> int:
        """Current sensor temperature, milli-degrees Celsius.

        It drifts slowly as the board warms up: ``30 + 6 (1 - exp(-u / w))``
        degrees after ``u`` seconds of uptime (``w = warmup_time_constant_s``,
        900 s by default), plus a 0.1 degree ripple.
        """
        u = max(0.0, self.uptime_s())
        warm = 6.0 * (1.0 - math.exp(-u / self.warmup_time_constant_s))
        celsius = 30.0 + warm + 0.1 * math.sin(2 * math.pi * u / 37.0)
        return round(celsius * 1000.0)

    # -- registers ---------------------------------------------------------------------

    def register(self, address: int) -> int:
        """The value of the register at ``address`` (BAD_ADDRESS if there is none)."""
        pll = self.pll
        if (address in MINOR_1_REGISTERS and self.protocol_minor < 1) or (
            address in MINOR_2_REGISTERS and self.protocol_minor < 2
        ) or (address in MINOR_3_REGISTERS and self.protocol_minor < 3):
            raise Refusal(ErrorCode.BAD_ADDRESS, f"no register at address 0x{address:04X}")
        if address == Register.FIRMWARE_VERSION:
            major, minor, patch = self.firmware_version
            return (major << 16) | (minor << 8) | patch
        if address == Register.PROTOCOL_VERSION:
            return (PROTOCOL_VERSION << 8) | self.protocol_minor
        if address == Register.BOARD_FLAGS:
            return self.board_flags()
        if address == Register.BOOT_ID:
            return self.boot_id
        if address == Register.CONTROL:
            return 0
        if address == Register.STATUS:
            status = self.status_reply()
            return status.state | (status.flags << 8)
        if address == Register.LAST_FRAME_COUNTER:
            return self.frames.last_completed()
        if address == Register.TEMPERATURE_MC:
            return self.temperature_mc() & 0xFFFFFFFF
        if address == Register.UPTIME_MS:
            return int(self.uptime_s() * 1000) & 0xFFFFFFFF
        if address == Register.FREQUENCY_INDEX:
            return self.frequency_index
        if address == Register.PLL_M:
            return pll.m if pll else 0
        if address == Register.PLL_N:
            return pll.n if pll else 0
        if address == Register.PLL_C:
            return pll.c if pll else 0
        if address == Register.PHASE_SHIFT_STEPS:
            return self.phase_shift_steps
        if address == Register.PHASE_STEPS_PER_PERIOD:
            return steps_per_period(pll.c) if pll else 0
        if address == Register.INTEGRATION_CYCLES:
            return self.integration_cycles
        if address == Register.BUCKETS:
            return self.buckets
        if address == Register.WINDOW_X:
            return pack_span(*self.window_x)
        if address == Register.WINDOW_Y:
            return pack_span(*self.window_y)
        if address == Register.SCRATCH:
            return self.scratch
        if address in MINOR_3_REGISTERS:
            return pack_float(getattr(self.lens(), LENS_FIELDS[LENS_REGISTERS.index(Register(address))]))
        raise Refusal(ErrorCode.BAD_ADDRESS, f"no register at address 0x{address:04X}")

    def write_register(self, address: int, value: int) -> None:
        """Write ``value`` to the register at ``address``, with the register's effect."""
        self.register(address)  # BAD_ADDRESS for an unknown one
        if address not in WRITABLE_REGISTERS:
            raise Refusal(ErrorCode.READ_ONLY, f"register 0x{address:04X} is read-only")
        if address == Register.CONTROL:
            self._write_control(value)
        elif address == Register.FREQUENCY_INDEX:
            self.program_frequency(value)
        elif address == Register.PHASE_SHIFT_STEPS:
            self._set_phase_shift(value)
        elif address == Register.BUCKETS:
            self._check_idle("change the bucket count")
            if value not in self.bucket_choices:
                allowed = ", ".join(str(n) for n in self.bucket_choices)
                raise Refusal(ErrorCode.OUT_OF_RANGE, f"{value} buckets not allowed (allowed: {allowed})")
            self.buckets = value
        elif address in (Register.WINDOW_X, Register.WINDOW_Y):
            self._set_window(Register(address), value)
        elif address == Register.INTEGRATION_CYCLES:
            self._check_idle("write INTEGRATION_CYCLES")
            lo = self.cycles_for_ns(self.min_integration_time_us * 1000)
            hi = self.cycles_for_ns(self.max_integration_time_us * 1000)
            if not lo <= value <= hi:
                raise Refusal(ErrorCode.OUT_OF_RANGE, f"integration cycles {value} outside {lo}..{hi}")
            self.integration_cycles = value
        else:
            self.scratch = value

    def _set_phase_shift(self, steps: int) -> None:
        self._check_idle("change the phase shift")
        per = steps_per_period(self.pll.c) if self.pll else 0
        if steps and not steps < per:
            if self.pll is None:
                raise Refusal(ErrorCode.OUT_OF_RANGE, f"phase shift {steps} steps: no frequency set (0 only)")
            raise Refusal(
                ErrorCode.OUT_OF_RANGE,
                f"phase shift {steps} steps is beyond the PLL's reach at n={self.frequency_index} "
                f"(0..{per - 1} steps of 2pi/{per})",
            )
        self.phase_shift_steps = steps

    def _set_window(self, address: Register, value: int) -> None:
        self._check_idle("change the readout window")
        start, stop = unpack_span(value)
        axis, size = ("x", self.sensor.width) if address == Register.WINDOW_X else ("y", self.sensor.height)
        if not start < stop <= size:
            raise Refusal(
                ErrorCode.OUT_OF_RANGE,
                f"readout window {axis} {start}..{stop} outside the sensor's 0..{size} "
                f"(need {axis}0 < {axis}1 <= {size})",
            )
        if address == Register.WINDOW_X:
            self.window_x = (start, stop)
        else:
            self.window_y = (start, stop)

    def window(self) -> tuple[int, int, int, int] | None:
        """The readout window ``(x0, x1, y0, y1)``, or None when it is the whole sensor."""
        x0, x1 = self.window_x
        y0, y1 = self.window_y
        if (x0, x1, y0, y1) == (0, self.sensor.width, 0, self.sensor.height):
            return None
        return (x0, x1, y0, y1)

    def _write_control(self, value: int) -> None:
        known = int(Control.TRIGGER | Control.CLEAR_FLAGS | Control.SOFT_RESET)
        if value & ~known:
            raise Refusal(
                ErrorCode.OUT_OF_RANGE,
                f"CONTROL bits 0x{value & ~known:08X} undefined (defined: 0x{known:08X})",
            )
        if value & Control.CLEAR_FLAGS:
            self.flags = StatusFlag(0)
        if value & Control.TRIGGER:
            self.start_exposure()
        if value & Control.SOFT_RESET:
            self.reset_requested = True

    # -- actions -----------------------------------------------------------------------

    def _check_idle(self, what: str) -> None:
        exposure = self.frames.exposing
        if exposure is not None:
            raise Refusal(ErrorCode.BUSY, f"cannot {what} while frame {exposure.frame_counter} is exposing")

    def program_frequency(self, index: int) -> PllSetting:
        """Program the PLL for frequency index ``index`` (BUSY while exposing)."""
        self._check_idle("change the frequency")
        if not self.min_frequency_index <= index <= self.max_frequency_index:
            raise Refusal(
                ErrorCode.OUT_OF_RANGE,
                f"frequency index {index} outside {self.min_frequency_index}..{self.max_frequency_index}",
            )
        pll = best_setting(index * self.base_frequency_hz, self.reference_clock_hz)
        self.frequency_index = index
        self.pll = pll
        self.phase_shift_steps = 0  # its range is the new C's; the host writes it again
        return pll

    def set_integration_ns(self, ns: int) -> int:
        """Set the integration time nearest ``ns`` nanoseconds; return its cycles."""
        self._check_idle("SET_INTEGRATION")
        lo, hi = self.min_integration_time_us * 1000, self.max_integration_time_us * 1000
        if not lo <= ns <= hi:
            raise Refusal(
                ErrorCode.OUT_OF_RANGE,
                f"integration time {ns} ns outside {lo}..{hi} ns "
                f"({self.min_integration_time_us}..{self.max_integration_time_us} us)",
            )
        self.integration_cycles = self.cycles_for_ns(ns)
        return self.integration_cycles

    def start_exposure(self) -> Exposure:
        """Trigger an exposure with the programmed frequency and integration time."""
        self._check_idle("TRIGGER")
        if self.pll is None:
            raise Refusal(ErrorCode.NOT_CONFIGURED, "no frequency set since power-on; send SET_FREQUENCY first")
        exposure = self.frames.start(
            self.frequency_index, self.pll, self.integration_cycles, self.clock.now(),
            buckets=self.buckets, phase_shift_steps=self.phase_shift_steps, window=self.window(),
        )
        self.exposures_started += 1
        return exposure

    def service(self) -> None:
        """Complete the running exposure if its time is up."""
        exposing, now = self.frames.exposing, self.clock.now()
        if exposing is None or now < exposing.end_s:
            return
        if self.frames.complete(now, self.temperature_mc()):
            self.flags |= StatusFlag.FRAME_OVERWRITTEN

    def stored_frame(self, counter: int) -> StoredFrame:
        """The completed frame ``counter``, rendered (NO_SUCH_FRAME if not held)."""
        frame = self.frames.get(counter)
        if frame is None:
            held = ", ".join(str(c) for c in self.frames.held()) or "none"
            exposing = self.frames.exposing
            more = f"; exposing: {exposing.frame_counter}" if exposing else ""
            raise Refusal(ErrorCode.NO_SUCH_FRAME, f"frame {counter} is not in the buffer (frames held: {held}{more})")
        return frame

    # -- replies that report the state -------------------------------------------------

    def board_flags(self) -> int:
        """IDENTIFY's flags: EMULATOR, and the 1.1, 1.2 and 1.3 features of a board that speaks them."""
        flags = BoardFlag.EMULATOR if self.emulator else BoardFlag(0)
        if self.protocol_minor >= 1:
            flags |= BoardFlag.PHASE_SHIFT | BoardFlag.BUCKETS
        if self.protocol_minor >= 2:
            flags |= BoardFlag.WINDOW
        if self.protocol_minor >= 3:
            flags |= BoardFlag.LENS
        return int(flags)

    def lens(self) -> Lens:
        """The lens the board reports (protocol 1.3): the sensor's, else the default for its size."""
        lens = getattr(self.sensor, "lens", None)
        return lens if isinstance(lens, Lens) else default_lens(self.sensor.width, self.sensor.height)

    def identify(self, serial_number: str) -> IdentifyReply:
        """The IDENTIFY reply of a board with this serial number."""
        major, minor, patch = self.firmware_version
        return IdentifyReply(
            protocol_major=PROTOCOL_VERSION,
            protocol_minor=self.protocol_minor,
            flags=self.board_flags(),
            firmware_version=(major << 16) | (minor << 8) | patch,
            serial_number=serial_number,
            sensor_width=self.sensor.width,
            sensor_height=self.sensor.height,
            buckets=constants.BUCKETS,
            adc_bits=constants.ADC_BITS,
            min_frequency_index=self.min_frequency_index,
            max_frequency_index=self.max_frequency_index,
            bucket_counts=bucket_mask(self.bucket_choices) if self.protocol_minor >= 1 else 0,
            base_frequency_hz=self.base_frequency_hz,
            reference_clock_hz=self.reference_clock_hz,
            min_integration_time_us=self.min_integration_time_us,
            max_integration_time_us=self.max_integration_time_us,
            chunk_size_bytes=self.chunk_size_bytes,
            boot_id=self.boot_id,
            frame_buffer_depth=self.frame_buffer_depth,
        )

    def status_reply(self) -> StatusReply:
        """The STATUS reply as of now (sets OVER_TEMPERATURE when it is too hot)."""
        exposure = self.frames.exposing
        now = self.clock.now()
        temperature = self.temperature_mc()
        if temperature > OVER_TEMPERATURE_MC:
            self.flags |= StatusFlag.OVER_TEMPERATURE
        if exposure is not None:
            state = BoardState.EXPOSING
            remaining = max(0, math.ceil((exposure.end_s - now) * 1e6))
        else:
            state = BoardState.READY if self.frames else BoardState.IDLE
            remaining = 0
        return StatusReply(
            state=int(state),
            flags=int(self.flags),
            last_frame_counter=self.frames.last_completed(),
            exposing_frame_counter=exposure.frame_counter if exposure else 0,
            remaining_us=remaining,
            temperature_mc=temperature,
            boot_id=self.boot_id,
            uptime_us=self.frames.board_time_us(now),
        )

    # -- units -------------------------------------------------------------------------

    def cycles_for_ns(self, ns: int) -> int:
        """Reference-clock cycles nearest to ``ns`` nanoseconds (halves round up)."""
        return (ns * self.reference_clock_hz + 500_000_000) // 1_000_000_000
