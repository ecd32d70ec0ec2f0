"""The emulated board's exposures and frame buffer, for one power-on.

:class:`FrameBuffer` numbers the exposures, keeps the one in flight, moves it to the
buffer of completed frames when its time is up (evicting the oldest beyond the
buffer's depth), and renders a stored frame with the sensor the first time the host
reads it.  It knows nothing of packets: :class:`~mpitof.emulator.core.BoardCore`
decides when an exposure may start and what the host is told.

An exposure of N buckets lasts ``N / 4`` integration times (the pixel's two taps
take two buckets per sub-exposure, so 8 buckets need two more sub-exposures than
4), and its phase shift is ``2 pi steps / (8 C)`` of the fundamental.  An
exposure through a readout window (protocol 1.2) renders only the window's
pixels, and its header's size, byte count and chunk count follow the window.
"""

from __future__ import annotations

import zlib
from collections import Counter, OrderedDict
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from mpitof.emulator.pll import PllSetting
from mpitof.protocol import DEFAULT_BUCKETS, FrameHeader, chunk_count, phase_shift_rad, steps_per_period


class Sensor(Protocol):
    """What the board needs from a sensor model (:class:`~mpitof.emulator.sensor.SensorModel`).

    The board passes ``phase_shift_rad`` and ``n_buckets`` only for a shifted or
    non-4-bucket exposure, and ``window`` (x0, x1, y0, y1, half-open) only for a
    frame read out through a window smaller than the sensor (it then returns
    ``(N, y1 - y0, x1 - x0)``), so a sensor that renders 4 unshifted buckets of
    the whole array (a 1.0 board's) need not take them.
    """

    width: int
    height: int

    def render(
        self,
        frequency_hz: float,
        integration_time_us: float,
        *,
        frequency_index: int,
        exposure_number: int = 0,
        time_s: float = 0.0,
        phase_shift_rad: float = 0.0,
        n_buckets: int = DEFAULT_BUCKETS,
        temperature_c: float | None = None,
        window: tuple[int, int, int, int] | None = None,
    ) -> np.ndarray: ...


@dataclass
class Exposure:
    """One triggered exposure: what was programmed when it started, and when it ends."""

    frame_counter: int
    frequency_index: int
    pll: PllSetting
    integration_cycles: int
    start_s: float
    end_s: float
    exposure_number: int
    buckets: int = DEFAULT_BUCKETS
    phase_shift_steps: int = 0
    window: tuple[int, int, int, int] | None = None


@dataclass
class StoredFrame:
    """A completed exposure in the frame buffer.

    The sensor renders it on first access (header or chunk read), not when the
    exposure completes: the host triggers the next exposure first and reads this
    one out meanwhile, so the render runs during the next exposure, as the
    readout of a real sensor does, instead of delaying the next trigger.
    """

    exposure: Exposure
    temperature_mc: int
    header: FrameHeader | None = None
    data: bytes | None = None
    read: bool = False


class FrameBuffer:
    """The exposure in flight and the completed frames of one power-on.

    Parameters
    ----------
    sensor : Sensor
        Renders the frames.
    depth : int
        Completed frames kept.
    chunk_size_bytes : int
        Frame bytes per READ_CHUNK reply, as the headers state it.
    reference_clock_hz : int
        The integration timer's clock.
    boot_id : int
        Identifier of the power-on, stamped on every header.
    boot_time_s : float
        Clock time of the power-on; header timestamps count from it.
    counters : collections.Counter
        The board's counters; ``frames_rendered`` counts each render.
    """

    def __init__(
        self,
        sensor: Sensor,
        *,
        depth: int,
        chunk_size_bytes: int,
        reference_clock_hz: int,
        boot_id: int,
        boot_time_s: float,
        counters: Counter[str],
    ):
        self.sensor = sensor
        self.depth = depth
        self.chunk_size_bytes = chunk_size_bytes
        self.reference_clock_hz = reference_clock_hz
        self.boot_id = boot_id
        self.boot_time_s = boot_time_s
        self.counters = counters
        #: The exposure in flight, if any.
        self.exposing: Exposure | None = None
        self.next_frame_counter = 1
        self._frames: OrderedDict[int, StoredFrame] = OrderedDict()
        self._exposure_numbers: Counter[tuple[int, int]] = Counter()

    def __bool__(self) -> bool:
        """Whether any completed frame is held."""
        return bool(self._frames)

    def held(self) -> list[int]:
        """Frame counters of the completed frames held, oldest first."""
        return list(self._frames)

    def last_completed(self) -> int:
        """Counter of the newest completed frame held, 0 if none."""
        return next(reversed(self._frames)) if self._frames else 0

    def start(
        self,
        frequency_index: int,
        pll: PllSetting,
        integration_cycles: int,
        now_s: float,
        *,
        buckets: int = DEFAULT_BUCKETS,
        phase_shift_steps: int = 0,
        window: tuple[int, int, int, int] | None = None,
    ) -> Exposure:
        """Start the next exposure at ``now_s`` (the caller checked that none is in flight).

        Its exposure number counts the earlier exposures of the same frequency and
        integration since power-on, so that a re-triggered frame gets fresh noise.
        It lasts ``buckets / 4`` integration times; ``window`` (x0, x1, y0, y1) is
        the part of the sensor it reads out (None: all of it).
        """
        key = (frequency_index, integration_cycles)
        number = self._exposure_numbers[key]
        self._exposure_numbers[key] = number + 1
        exposure = Exposure(
            frame_counter=self.next_frame_counter,
            frequency_index=frequency_index,
            pll=pll,
            integration_cycles=integration_cycles,
            start_s=now_s,
            end_s=now_s + integration_cycles * buckets / (DEFAULT_BUCKETS * self.reference_clock_hz),
            exposure_number=number,
            buckets=buckets,
            phase_shift_steps=phase_shift_steps,
            window=window,
        )
        self.next_frame_counter += 1
        self.exposing = exposure
        return exposure

    def complete(self, now_s: float, temperature_mc: int) -> bool:
        """Move the exposure in flight to the buffer if its time is up.

        Returns True when that evicted a frame the host had not read.
        """
        exposure = self.exposing
        if exposure is None or now_s < exposure.end_s:
            return False
        self.exposing = None
        self._frames[exposure.frame_counter] = StoredFrame(exposure, temperature_mc)
        overwritten = False
        while len(self._frames) > self.depth:
            _, evicted = self._frames.popitem(last=False)
            overwritten = overwritten or not evicted.read
        return overwritten

    def get(self, counter: int) -> StoredFrame | None:
        """The completed frame ``counter``, rendered, or None if it is not held."""
        frame = self._frames.get(counter)
        if frame is not None and frame.data is None:
            self._render(frame)
        return frame

    def integration_us(self, cycles: int) -> float:
        """Integration time of ``cycles`` timer cycles, microseconds."""
        return cycles * 1e6 / self.reference_clock_hz

    def board_time_us(self, t: float) -> int:
        """Microseconds from the power-on to clock time ``t`` (0 before it)."""
        return max(0, int(round((t - self.boot_time_s) * 1e6)))

    def _render(self, stored: StoredFrame) -> None:
        """Render a stored exposure's frame and header (once)."""
        exposure = stored.exposure
        integration_us = self.integration_us(exposure.integration_cycles)
        n = exposure.buckets
        extra: dict[str, float | int] = {}
        if exposure.phase_shift_steps:
            extra["phase_shift_rad"] = phase_shift_rad(exposure.phase_shift_steps, steps_per_period(exposure.pll.c))
        if n != DEFAULT_BUCKETS:
            extra["n_buckets"] = n
        window = exposure.window
        width, height = self.sensor.width, self.sensor.height
        render_extra: dict[str, object] = dict(extra)
        if window is not None:
            render_extra["window"] = window
            width, height = window[1] - window[0], window[3] - window[2]
        buckets = self.sensor.render(
            exposure.pll.frequency_hz,
            integration_us,
            frequency_index=exposure.frequency_index,
            exposure_number=exposure.exposure_number,
            time_s=self.board_time_us(exposure.start_s) * 1e-6 + integration_us * n / DEFAULT_BUCKETS * 0.5e-6,
            temperature_c=stored.temperature_mc / 1000.0,  # as the header reports it
            **render_extra,  # type: ignore[arg-type]
        )
        expected = (n, height, width)
        if buckets.shape != expected or buckets.dtype != np.uint16:
            raise TypeError(
                f"sensor rendered {buckets.dtype} {buckets.shape}, expected uint16 {expected}"
            )
        data = np.ascontiguousarray(buckets, dtype="<u2").tobytes()
        self.counters["frames_rendered"] += 1
        header = FrameHeader(
            frame_counter=exposure.frame_counter,
            boot_id=self.boot_id,
            frequency_index=exposure.frequency_index,
            chunk_count=chunk_count(len(data), self.chunk_size_bytes),
            chunk_size_bytes=self.chunk_size_bytes,
            total_bytes=len(data),
            frame_crc32=zlib.crc32(data),
            frequency_hz=exposure.pll.frequency_hz,
            integration_cycles=exposure.integration_cycles,
            temperature_mc=stored.temperature_mc,
            timestamp_us=self.board_time_us(exposure.start_s),
            integration_time_us=integration_us,
            width=width,
            height=height,
            buckets=n,
            bytes_per_sample=2,
            phase_shift_steps=exposure.phase_shift_steps,
            window=window,
        )
        stored.header, stored.data = header, data
