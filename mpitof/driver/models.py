"""What the driver hands out: the board's identity, its status, counters and frames."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from mpitof.driver.lens import Lens


class CameraInfo(BaseModel):
    """The board's identity and limits, as IDENTIFY reports them."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    serial_number: str
    """Serial number of the board (emulators start with ``EMU``), control characters escaped."""
    firmware_version: str
    """Firmware version, ``MAJOR.MINOR.PATCH``."""
    protocol_version: str
    """Wire protocol version, ``MAJOR.MINOR``."""
    is_emulator: bool
    """True when the board is the software emulator (the EMULATOR flag of IDENTIFY)."""
    width: int = Field(ge=1)
    """Sensor width, pixels per row."""
    height: int = Field(ge=1)
    """Sensor height, rows."""
    buckets: int = Field(ge=1)
    """Correlation buckets per frame."""
    adc_bits: int = Field(ge=1, le=16)
    """ADC resolution, bits."""
    base_frequency_hz: float = Field(gt=0)
    """Base modulation frequency f0, Hz (f_n = n * f0)."""
    min_frequency_index: int = Field(ge=0)
    """Lowest frequency index n."""
    max_frequency_index: int = Field(ge=0)
    """Highest frequency index n."""
    min_integration_time_us: float = Field(gt=0)
    """Shortest integration time, microseconds."""
    max_integration_time_us: float = Field(gt=0)
    """Longest integration time, microseconds."""
    reference_clock_hz: float = Field(gt=0)
    """Reference clock of the PLL and the integration timer, Hz."""
    chunk_size_bytes: int = Field(ge=1)
    """Frame bytes per readout chunk."""
    frame_buffer_depth: int = Field(ge=1)
    """Completed frames the board keeps for readout."""
    boot_id: int = Field(ge=0)
    """Identifier of the board's current power-on."""
    phase_shift: bool = False
    """The board shifts the illumination against the reference (protocol 1.1's PHASE_SHIFT flag)."""
    buckets_settable: bool = False
    """The board has the BUCKETS register (protocol 1.1's BUCKETS flag)."""
    bucket_counts: tuple[int, ...] = (4,)
    """Bucket counts N the board samples (IDENTIFY's ``bucket_counts``; 4 only on a 1.0 board)."""
    window: bool = False
    """The board reads out a window of the sensor (protocol 1.2's WINDOW flag)."""
    lens: Lens | None = None
    """The board's lens intrinsics, in sensor pixels (protocol 1.3's LENS registers); None
    from a board that reports none (firmware before 1.3) or an unusable one."""
    lens_problem: str | None = None
    """Why the lens registers of a board with the LENS flag were not usable (e.g. an
    unprogrammed lens of zeros); None otherwise.  Such a board still captures."""


class BoardStatus(BaseModel):
    """One STATUS reply, in physical units."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    state: str
    """``"idle"``, ``"exposing"`` or ``"ready"``."""
    flags: list[str]
    """Names of the STATUS flags set (e.g. ``POWER_ON``)."""
    last_frame_counter: int = Field(ge=0)
    """Counter of the last completed frame, 0 if none since power-on."""
    exposing_frame_counter: int = Field(ge=0)
    """Counter of the exposure running, 0 if none."""
    remaining_s: float = Field(ge=0)
    """Time until the running exposure completes, seconds."""
    temperature_c: float
    """Sensor temperature, degrees Celsius."""
    uptime_s: float = Field(ge=0)
    """Time since power-on, seconds."""
    boot_id: int = Field(ge=0)
    """Identifier of the board's current power-on."""


class Stats(BaseModel):
    """Counters of one camera session, kept apart so that losses are never confused.

    ``dropped_frames`` and ``corrupt_frames_passed`` stay 0: a frame that cannot be
    recovered intact raises :class:`~mpitof.errors.FrameLostError` instead.
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    frames: int = 0
    """Frames delivered intact."""
    retries: int = 0
    """Requests sent again (after a timeout, a CRC error or a board-side CRC error)."""
    crc_errors: int = 0
    """Packets or frames that failed a CRC, on either side."""
    timeouts: int = 0
    """Replies that did not arrive in time."""
    resyncs: int = 0
    """Times the host's decoder lost the packet boundary and hunted for a sync."""
    skipped_bytes: int = 0
    """Bytes the host's decoder skipped while resyncing."""
    stale_replies: int = 0
    """Late or duplicate replies dropped because their sequence number was old."""
    reconnects: int = 0
    """Times the link was re-opened after it failed."""
    board_resets: int = 0
    """Board resets noticed (new boot identifier) and recovered from."""
    retriggers: int = 0
    """Exposures taken again because their frame was lost on the board."""
    dropped_frames: int = 0
    """Frames lost and not recovered (always 0: the driver raises instead)."""
    corrupt_frames_passed: int = 0
    """Frames passed on although damaged (always 0: every frame is CRC-checked)."""
    bytes_sent: int = 0
    """Bytes of the requests written to the link (retransmissions included)."""
    bytes_received: int = 0
    """Bytes read from the link (replies, and anything the decoder skipped)."""


@dataclass(frozen=True, eq=False)
class Frame:
    """One raw frame: the N correlation buckets at one modulation frequency.

    Attributes
    ----------
    buckets : (N, H, W) uint16 ndarray
        Bucket ``q`` holds the correlation sample at ``omega * tau_q = 2 pi q / N``
        (N = 4 unless the camera was set to 8).
    frequency_index : int
        Frequency index n.
    frequency_hz : float
        Modulation frequency the board synthesized, Hz (read back, close to n * f0).
    integration_time_us : float
        Integration time the board applied, microseconds (read back).
    frame_counter : int
        The board's counter of the frame (since its last power-on).
    timestamp_s : float
        Board time at the start of the exposure, seconds since power-on.
    temperature_c : float
        Sensor temperature at the end of the exposure, degrees Celsius.
    phase_shift_steps : int
        Delay of the illumination against the reference, PLL steps (read back; 0: none).
    phase_shift_rad : float
        The same as a phase of the fundamental, ``2 pi steps / (8 C)``, radians.
    roi : (int, int, int, int) or None
        The readout window ``(x0, x1, y0, y1)`` in sensor pixels, half-open, that
        ``buckets`` covers (read back); None: the whole sensor.
    """

    buckets: np.ndarray
    frequency_index: int
    frequency_hz: float
    integration_time_us: float
    frame_counter: int
    timestamp_s: float
    temperature_c: float
    phase_shift_steps: int = 0
    phase_shift_rad: float = 0.0
    roi: tuple[int, int, int, int] | None = None

    def __repr__(self) -> str:
        return (
            f"Frame(n={self.frequency_index}, {self.frequency_hz:.3f} Hz, "
            f"{self.integration_time_us:g} us, counter {self.frame_counter}, "
            f"shift {self.phase_shift_steps} steps, "
            f"buckets {self.buckets.dtype}{self.buckets.shape})"
        )
