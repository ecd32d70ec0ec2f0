"""The board as the driver knows it: its identity, its settings, and checks of what it reports.

:class:`Settings` owns the answer to IDENTIFY (:class:`~mpitof.driver.models.CameraInfo`
and the boot identifier of the board's current power-on), the frequency and
integration time programmed through this camera, and the protocol steps that
change or query them (SET_FREQUENCY, SET_INTEGRATION, STATUS, and waiting out a
BUSY board).  Every value the board reads back is checked here before it is
used (``docs/protocol.md``, section 9): a NaN or far-off frequency, an
integration time that is not the programmed timer cycles or an impossible
temperature raise :class:`~mpitof.errors.ImplausibleReply`.  A boot identifier
that changed raises :class:`BoardReset`, which :mod:`.recovery` handles.
"""

from __future__ import annotations

import logging
import math
import time
from typing import Any, TypeVar

import numpy as np
from pydantic import ValidationError

from mpitof import errors
from mpitof.driver.lens import Lens
from mpitof.driver.models import BoardStatus, CameraInfo
from mpitof.driver.session import Reply, Session
from mpitof.printable import printable
from mpitof.protocol import (
    LENS_REGISTERS,
    MAX_STATUS_WAIT_US,
    PROTOCOL_VERSION,
    BoardFlag,
    BoardState,
    ErrorCode,
    IdentifyReply,
    PacketType,
    RegisterAddress,
    RegisterValue,
    SetFrequencyReply,
    SetFrequencyRequest,
    SetIntegrationReply,
    SetIntegrationRequest,
    StatusFlag,
    StatusReply,
    StatusRequest,
    bucket_counts,
    steps_per_period,
    unpack_float,
)

log = logging.getLogger(__name__)

#: A read-back modulation frequency further than this from n * f0 is refused,
#: parts per million (docs/protocol.md, section 9: the PLL lands within 62 ppm).
PLL_TOLERANCE_PPM = 100.0
#: Sensor temperatures outside this range, degrees Celsius, are not readings.
TEMPERATURE_RANGE_C = (-60.0, 150.0)

_R = TypeVar("_R")


class BoardReset(Exception):
    """The board power-cycled: its boot identifier changed or it forgot its settings."""

    def __init__(self, reason: str, boot_id: int | None = None):
        super().__init__(reason)
        self.boot_id = boot_id


class Settings:
    """The board's identity and the settings made through one camera.

    Parameters
    ----------
    session : Session
        Carries the requests.

    Attributes
    ----------
    boot_id : int
        The boot identifier the driver last accepted (0 until :meth:`adopt`).
    integration_us, integration_cycles : float or None, int or None
        The integration time programmed through this camera, and the board's
        timer cycles for it; ``None`` until one is set.
    frequency_index : int or None
        The frequency index last programmed; ``None`` until one is set, and again
        after a board reset.
    frequency_hz : float
        The frequency the board synthesized for it, Hz (NaN until one is set).
    steps_per_period : int
        Phase steps per modulation period at that frequency, ``8 C`` (0 until one is set).
    """

    def __init__(self, session: Session):
        self._session = session
        self._info: CameraInfo | None = None
        self.boot_id = 0
        self.integration_us: float | None = None
        self.integration_cycles: int | None = None
        self.frequency_index: int | None = None
        self.frequency_hz = math.nan
        self.steps_per_period = 0

    @property
    def url(self) -> str:
        """The URL of the transport, for messages."""
        return self._session.url

    @property
    def info(self) -> CameraInfo:
        """The board's identity and limits, as IDENTIFY last reported them."""
        if self._info is None:
            raise errors.DeviceError(f"{self.url}: the board has not been identified")
        return self._info

    @info.setter
    def info(self, info: CameraInfo) -> None:
        self._info = info

    def adopt(self, info: CameraInfo) -> None:
        """Take ``info`` as the board's identity, and its boot identifier as current."""
        self._info = info
        self.boot_id = info.boot_id

    def device_metadata(self) -> dict[str, Any]:
        """What a sweep file records about the device.

        Returns
        -------
        dict
            ``url``, ``serial_number``, ``firmware_version``, ``protocol_version``,
            ``source`` (``"emulator"`` or ``"hardware"``, from IDENTIFY's EMULATOR
            flag), ``base_frequency_hz``, ``reference_clock_hz``, ``boot_id``, and
            ``lens`` (fx, fy, cx, cy, k1, k2, k3) when the board reports one, and
            ``lens_problem`` when its lens registers were unusable.
        """
        info = self.info
        lens: dict[str, Any] = {} if info.lens is None else {"lens": info.lens.to_json()}
        if info.lens_problem is not None:
            lens["lens_problem"] = info.lens_problem
        return {
            "url": self.url,
            "serial_number": info.serial_number,
            "firmware_version": info.firmware_version,
            "protocol_version": info.protocol_version,
            "source": "emulator" if info.is_emulator else "hardware",
            "base_frequency_hz": info.base_frequency_hz,
            "reference_clock_hz": info.reference_clock_hz,
            "boot_id": self.boot_id,
            **lens,
        }

    # -- protocol steps --------------------------------------------------------------

    def identify(self) -> CameraInfo:
        """Send IDENTIFY and check the reply (without adopting it).

        Raises
        ------
        IncompatibleFirmware
            If the board speaks another major protocol version.
        ImplausibleReply
            If a limit in the reply makes no sense.
        """
        reply = self._session.transact(PacketType.IDENTIFY, b"", IdentifyReply)
        if reply.protocol_major != PROTOCOL_VERSION:
            raise errors.IncompatibleFirmware(
                f"{self.url}: the board speaks protocol {reply.protocol_major}."
                f"{reply.protocol_minor}; this driver speaks {PROTOCOL_VERSION}.x"
            )
        fw = reply.firmware_version
        try:
            info = CameraInfo(
                serial_number=printable(reply.serial_number),
                firmware_version=f"{fw >> 16 & 0xFF}.{fw >> 8 & 0xFF}.{fw & 0xFF}",
                protocol_version=f"{reply.protocol_major}.{reply.protocol_minor}",
                is_emulator=bool(reply.flags & BoardFlag.EMULATOR),
                width=reply.sensor_width,
                height=reply.sensor_height,
                buckets=reply.buckets,
                adc_bits=reply.adc_bits,
                base_frequency_hz=float(reply.base_frequency_hz),
                min_frequency_index=reply.min_frequency_index,
                max_frequency_index=reply.max_frequency_index,
                min_integration_time_us=float(reply.min_integration_time_us),
                max_integration_time_us=float(reply.max_integration_time_us),
                reference_clock_hz=float(reply.reference_clock_hz),
                chunk_size_bytes=reply.chunk_size_bytes,
                frame_buffer_depth=reply.frame_buffer_depth,
                boot_id=reply.boot_id,
                phase_shift=bool(reply.flags & BoardFlag.PHASE_SHIFT),
                buckets_settable=bool(reply.flags & BoardFlag.BUCKETS),
                window=bool(reply.flags & BoardFlag.WINDOW),
                bucket_counts=bucket_counts(reply.bucket_counts if reply.flags & BoardFlag.BUCKETS else 0,
                                            reply.buckets),
            )
        except ValidationError as exc:
            raise errors.ImplausibleReply(
                f"{self.url}: IDENTIFY reply makes no sense: {_first_problem(exc)}"
            ) from None
        for low, high in (
            ("min_frequency_index", "max_frequency_index"),
            ("min_integration_time_us", "max_integration_time_us"),
        ):
            if getattr(info, low) > getattr(info, high):
                raise errors.ImplausibleReply(
                    f"{self.url}: IDENTIFY reply makes no sense: {low} {getattr(info, low):g} is above "
                    f"{high} {getattr(info, high):g}"
                )
        if info.min_frequency_index < 1:
            raise errors.ImplausibleReply(
                f"{self.url}: IDENTIFY reply makes no sense: min_frequency_index is 0 (indices start at 1)"
            )
        if reply.flags & BoardFlag.LENS:
            try:
                info = info.model_copy(update={"lens": self.read_lens()})
            except errors.ImplausibleReply as exc:
                # Only exports need the lens: a board with an unprogrammed or garbled one
                # still captures, and the files say why they have no lens.
                log.warning("%s", exc)
                info = info.model_copy(update={"lens_problem": str(exc)})
        return info

    def read_lens(self) -> Lens:
        """Read the lens registers of a protocol 1.3 board (its LENS flag set).

        Raises
        ------
        ImplausibleReply
            If a value is not finite or out of a lens's range.
        """
        values = []
        for address in LENS_REGISTERS:
            reply = self._session.transact(PacketType.READ_REG, RegisterAddress(address).pack(), RegisterValue)
            # The shortest decimal that is the same float32: 0.12, not 0.11999999731779099.
            single = np.float32(unpack_float(reply.value))
            values.append(float(np.format_float_positional(single, unique=True, trim="0")))
        fields = dict(zip(("fx", "fy", "cx", "cy", "k1", "k2", "k3"), values, strict=True))
        try:
            if not all(math.isfinite(v) for v in values):
                raise ValueError("a value is not finite")
            return Lens(**fields)
        except (ValidationError, ValueError) as exc:
            problem = _first_problem(exc) if isinstance(exc, ValidationError) else str(exc)
            raise errors.ImplausibleReply(f"{self.url}: the board's lens {fields} makes no sense: {problem}") from None

    def apply_frequency(self, index: int) -> float:
        """Program frequency index ``index`` (already checked); return the synthesized Hz."""
        reply = self.command(PacketType.SET_FREQUENCY, SetFrequencyRequest(index).pack(), SetFrequencyReply)
        self.check_boot(reply.boot_id)
        if reply.frequency_index != index:
            raise errors.ProtocolError(
                f"{self.url}: asked for frequency index {index}, the board set {reply.frequency_index}"
            )
        self.check_frequency("SET_FREQUENCY frequency_hz", index, reply.frequency_hz)
        ref = int(self.info.reference_clock_hz)
        if not (reply.pll_m and reply.pll_n and reply.pll_c):
            raise errors.ImplausibleReply(
                f"{self.url}: SET_FREQUENCY reply has PLL M/N/C {reply.pll_m}/{reply.pll_n}/{reply.pll_c}; "
                "none may be 0"
            )
        synthesized = (ref * reply.pll_m) / (reply.pll_n * reply.pll_c)
        if not math.isclose(synthesized, reply.frequency_hz, rel_tol=1e-9):
            raise errors.ImplausibleReply(
                f"{self.url}: PLL M/N/C {reply.pll_m}/{reply.pll_n}/{reply.pll_c} give "
                f"{synthesized} Hz but the board reports {reply.frequency_hz} Hz"
            )
        self.frequency_index = index
        self.frequency_hz = reply.frequency_hz
        self.steps_per_period = steps_per_period(reply.pll_c)
        return reply.frequency_hz

    def apply_integration(self, us: float) -> float:
        """Program ``us`` microseconds (already checked); return the time the board applied."""
        ns = round(us * 1000.0)
        reply = self.command(PacketType.SET_INTEGRATION, SetIntegrationRequest(ns).pack(), SetIntegrationReply)
        self.check_boot(reply.boot_id)
        wanted = (ns * int(self.info.reference_clock_hz) + 500_000_000) // 1_000_000_000
        if abs(reply.integration_cycles - wanted) > 1:
            raise errors.ImplausibleReply(
                f"{self.url}: asked for {us:g} us ({wanted} cycles), the board set "
                f"{reply.integration_cycles} cycles"
            )
        self.check_integration_readback(
            "SET_INTEGRATION integration_time_us", reply.integration_cycles, reply.integration_time_us
        )
        self.integration_us = us
        self.integration_cycles = reply.integration_cycles
        return reply.integration_time_us

    def status(self, wait_us: int) -> StatusReply:
        """STATUS, waiting up to ``wait_us`` on the board for the exposure to end."""
        wait_us = max(0, min(int(wait_us), MAX_STATUS_WAIT_US))
        reply = self._session.transact(
            PacketType.STATUS, StatusRequest(wait_us).pack(), StatusReply, wait_s=wait_us * 1e-6
        )
        self.check_boot(reply.boot_id)
        self.check_temperature("STATUS temperature", reply.temperature_mc)
        return reply

    def board_status(self) -> BoardStatus:
        """STATUS at once (without waiting), in host units."""
        reply = self.status(0)
        flags = [f.name for f in StatusFlag if reply.flags & f and f.name]
        try:
            state = BoardState(reply.state).name.lower()
        except ValueError:
            state = f"unknown ({reply.state})"
        return BoardStatus(
            state=state,
            flags=flags,
            last_frame_counter=reply.last_frame_counter,
            exposing_frame_counter=reply.exposing_frame_counter,
            remaining_s=reply.remaining_us * 1e-6,
            temperature_c=reply.temperature_mc / 1000.0,
            uptime_s=reply.uptime_us * 1e-6,
            boot_id=reply.boot_id,
        )

    def wait_idle(self) -> None:
        """Wait until no exposure runs on the board."""
        limit = time.monotonic() + MAX_STATUS_WAIT_US * 1e-6 + 4 * self._session.timeout_s
        while True:
            reply = self.status(MAX_STATUS_WAIT_US)
            if reply.exposing_frame_counter == 0:
                return
            if time.monotonic() > limit:
                raise errors.BoardNotResponding(
                    f"{self.url}: frame {reply.exposing_frame_counter} is still exposing"
                )

    def command(self, ptype: PacketType, payload: bytes, parse: Reply[_R]) -> _R:
        """A state-changing request: while the board is BUSY exposing, wait and repeat."""
        for _ in range(self._session.retries + 1):
            try:
                return self._session.transact(ptype, payload, parse)
            except errors.BoardError as exc:
                if exc.code != ErrorCode.BUSY:
                    raise
                self.wait_idle()
        return self._session.transact(ptype, payload, parse)

    # -- checks of read-back values --------------------------------------------------

    def check_boot(self, boot_id: int) -> None:
        """Raise :class:`BoardReset` if ``boot_id`` is not the current power-on's."""
        if boot_id != self.boot_id:
            raise BoardReset(f"boot id changed from 0x{self.boot_id:08X} to 0x{boot_id:08X}", boot_id)

    def check_frequency(self, field: str, index: int, frequency_hz: float) -> None:
        """A read-back frequency must be finite and within the PLL's tolerance of n * f0."""
        nominal = index * self.info.base_frequency_hz
        off_ppm = abs(frequency_hz - nominal) / nominal * 1e6 if math.isfinite(frequency_hz) else math.inf
        if not off_ppm <= PLL_TOLERANCE_PPM:
            raise errors.ImplausibleReply(
                f"{self.url}: the board reports {field} = {frequency_hz!r} Hz for index {index}; "
                f"n*f0 is {nominal:.1f} Hz and the PLL lands within {PLL_TOLERANCE_PPM:g} ppm of it"
            )

    def check_integration_readback(self, field: str, cycles: int, us: float) -> None:
        """A read-back integration time must be the timer's cycles in microseconds."""
        clock_hz = self.info.reference_clock_hz
        expected = cycles * 1e6 / clock_hz
        if not (math.isfinite(us) and math.isclose(us, expected, rel_tol=1e-9, abs_tol=1e-9)):
            raise errors.ImplausibleReply(
                f"{self.url}: the board reports {field} = {us!r} us, but {cycles} cycles of its "
                f"{clock_hz:g} Hz clock are {expected:g} us"
            )

    def check_temperature(self, field: str, millidegrees: int) -> float:
        """A temperature reading in degrees Celsius, if it is one."""
        celsius = millidegrees / 1000.0
        lo, hi = TEMPERATURE_RANGE_C
        if not lo <= celsius <= hi:
            raise errors.ImplausibleReply(
                f"{self.url}: the board reports {field} = {celsius:g} degrees C; "
                f"a sensor reading lies in {lo:g}..{hi:g}"
            )
        return celsius


def _first_problem(exc: ValidationError) -> str:
    """``field: what is wrong (got value)`` for the first error of a validation."""
    err = exc.errors()[0]
    field = ".".join(str(p) for p in err.get("loc", ())) or "(reply)"
    msg = str(err.get("msg", "invalid")).removeprefix("Value error, ")
    return f"{field}: {msg} (got {printable(repr(err.get('input')))})"
