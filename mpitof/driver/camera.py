"""The camera driver: settings, exposures and frame readout over any transport.

:class:`Camera` speaks the wire protocol (:mod:`mpitof.protocol`,
``docs/protocol.md``) over a :class:`~mpitof.driver.transports.base.Transport` it is
given and never builds.  It validates every setting against the board's identity
before writing anything, retries what the link damages, resynchronises after
garbage, re-opens a link that failed, notices a board that reset, and re-takes
frames the board lost, so that every frame it hands out is intact and no frame is
silently dropped.

It composes four parts, each in its own module: :mod:`.session` (requests and
replies: sequence numbers, retransmission, resync, refusals), :mod:`.settings` (the
board's identity and settings, and the checks of every value it reads back),
:mod:`.readout` (exposures, chunks, frame CRCs) and :mod:`.recovery` (re-opening a
failed link, recovering from a board reset; its docstring lists the recovery steps
in the order they are tried).  The camera itself only checks arguments and state.
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Generator, Iterable
from typing import TYPE_CHECKING, Any

from mpitof import errors
from mpitof.driver.models import BoardStatus, CameraInfo, Frame, Stats
from mpitof.driver.readout import Readout
from mpitof.driver.recovery import Recovery, link_reopen_policy
from mpitof.driver.session import Session
from mpitof.driver.settings import Settings
from mpitof.driver.transports.base import Transport
from mpitof.protocol import MAX_SEQ, PacketType, RegisterAddress, RegisterValue

if TYPE_CHECKING:
    from mpitof.capture.reader import Sweep

#: Default time to wait for a reply, seconds (a long-polling STATUS adds its wait).
DEFAULT_TIMEOUT_S = 1.0
#: Default number of times a request is sent again before giving up.
DEFAULT_RETRIES = 5
#: Default time allowed to re-open a failed link, seconds.
DEFAULT_RECONNECT_TIMEOUT_S = 10.0
#: Default first pause between reconnection attempts, seconds (it doubles, up to 1 s).
DEFAULT_BACKOFF_S = 0.05


class Camera:
    """A multi-frequency ToF camera (the board or its emulator) behind a transport.

    Parameters
    ----------
    transport : Transport
        An open byte link to the board; the camera owns it from now on and closes it
        in :meth:`close`.
    timeout_s : float, optional
        Time to wait for each reply, seconds, in (0, 60].
    retries : int, optional
        Times a request is sent again after a timeout or a damaged reply, and times a
        lost frame is taken again, 0..100.
    reconnect_timeout_s : float, optional
        Time allowed to re-open a failed link, seconds, in [0, 600].
    backoff_s : float, optional
        First pause between reconnection attempts, seconds, in (0, 10]; it doubles
        up to 1 s (:func:`~mpitof.driver.recovery.link_reopen_policy`).
    first_seq : int, optional
        Sequence number of the first request, 0..65535.

    Notes
    -----
    Opening the camera sends IDENTIFY and nothing else: the board keeps whatever
    settings it has until one is set.  A camera is not thread-safe; use it from one
    thread at a time.

    Raises
    ------
    SettingError
        If a parameter is outside its range.
    IncompatibleFirmware
        If the board speaks another major protocol version.
    BoardNotResponding
        If IDENTIFY gets no valid reply.
    TransportError, ProtocolError
        If the link fails or the replies stay garbled.
    """

    def __init__(
        self,
        transport: Transport,
        *,
        timeout_s: float = DEFAULT_TIMEOUT_S,
        retries: int = DEFAULT_RETRIES,
        reconnect_timeout_s: float = DEFAULT_RECONNECT_TIMEOUT_S,
        backoff_s: float = DEFAULT_BACKOFF_S,
        first_seq: int = 1,
    ) -> None:
        _check_number("timeout_s", timeout_s, 0.0, 60.0, low_open=True)
        _check_number("reconnect_timeout_s", reconnect_timeout_s, 0.0, 600.0)
        _check_number("backoff_s", backoff_s, 0.0, 10.0, low_open=True)
        _check_uint("retries", retries, 100)
        _check_uint("first_seq", first_seq, MAX_SEQ)
        self._closed: bool = False
        session = Session(transport, timeout_s=float(timeout_s), retries=int(retries), first_seq=int(first_seq))
        settings = Settings(session)
        recovery = Recovery(session, settings, link_reopen_policy(float(backoff_s), float(reconnect_timeout_s)))
        session.link_recovery = recovery  # a link that fails inside a request is re-opened through it
        self._session: Session = session
        self._settings: Settings = settings
        self._recovery: Recovery = recovery
        self._readout: Readout = Readout(session, settings)
        settings.adopt(settings.identify())

    # -- identity, counters, life cycle ------------------------------------------------

    @property
    def info(self) -> CameraInfo:
        """The board's identity and limits (from IDENTIFY)."""
        return self._settings.info

    @property
    def stats(self) -> Stats:
        """A snapshot of the session's counters."""
        return self._session.stats()

    @property
    def url(self) -> str:
        """The URL of the transport."""
        return self._session.url

    @property
    def transport(self) -> Transport:
        """The transport the camera talks through."""
        return self._session.transport

    def device_metadata(self) -> dict[str, Any]:
        """What a sweep file records about the device.

        Returns
        -------
        dict
            ``url``, ``serial_number``, ``firmware_version``, ``protocol_version``,
            ``source`` (``"emulator"`` or ``"hardware"``, from IDENTIFY's EMULATOR
            flag), ``base_frequency_hz``, ``reference_clock_hz``, ``boot_id``.
        """
        info = self._settings.info
        return {
            "url": self.url,
            "serial_number": info.serial_number,
            "firmware_version": info.firmware_version,
            "protocol_version": info.protocol_version,
            "source": "emulator" if info.is_emulator else "hardware",
            "base_frequency_hz": info.base_frequency_hz,
            "reference_clock_hz": info.reference_clock_hz,
            "boot_id": self._settings.boot_id,
        }

    def close(self) -> None:
        """Close the transport.  Idempotent."""
        if self._closed:
            return
        self._closed = True
        self._session.close()

    def __enter__(self) -> Camera:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        state = "closed" if self._closed else "open"
        return f"<Camera {self.info.serial_number} at {self.url} ({state})>"

    # -- settings ----------------------------------------------------------------------

    def set_frequency(self, index: int) -> float:
        """Program modulation frequency ``index * f0``.

        Parameters
        ----------
        index : int
            Frequency index n, ``info.min_frequency_index..info.max_frequency_index``.

        Returns
        -------
        float
            The frequency the board synthesized, Hz (slightly off ``n * f0``).

        Raises
        ------
        SettingError
            If ``index`` is not an integer in the board's range (nothing is sent).
        DeviceError
            If the board cannot be reached or refuses.
        """
        self._check_open()
        n = self._check_index(index)
        return self._recovery.run(lambda: self._settings.apply_frequency(n))

    def set_integration_time(self, us: float) -> float:
        """Program the integration time.

        Parameters
        ----------
        us : float
            Microseconds, ``info.min_integration_time_us..info.max_integration_time_us``.

        Returns
        -------
        float
            The integration time applied, microseconds: the request rounded to the
            board's timer (reference-clock cycles).

        Raises
        ------
        SettingError
            If ``us`` is not a number in the board's range (nothing is sent).
        DeviceError
            If the board cannot be reached or refuses.
        """
        self._check_open()
        t = self._check_integration(us)
        return self._recovery.run(lambda: self._settings.apply_integration(t))

    def reprogram(self) -> None:
        """Identify the board again and re-apply the settings made through this camera.

        The driver does this by itself after a reconnect or a board reset; call it
        after anything else may have changed the board (another program, a manual
        power cycle).

        Raises
        ------
        DeviceError
            If a different board answers, or the board cannot be reached.
        """
        self._check_open()
        self._recovery.run(self._recovery.reprogram)

    # -- frames ------------------------------------------------------------------------

    def capture_frame(self, index: int, integration_time_us: float | None = None) -> Frame:
        """Expose and read out one frame.

        Parameters
        ----------
        index : int
            Frequency index n (see :meth:`set_frequency`).
        integration_time_us : float, optional
            Integration time (see :meth:`set_integration_time`); default: the
            current setting.

        Returns
        -------
        Frame

        Raises
        ------
        SettingError
            If a setting is out of range (nothing is sent).
        FrameLostError
            If the frame could not be recovered intact.
        DeviceError
            If the board cannot be reached.
        """
        stream = self.frames([index], integration_time_us)
        try:
            return next(stream)
        finally:
            stream.close()

    def frames(
        self, indices: Iterable[int], integration_time_us: float | None = None
    ) -> Generator[Frame, None, None]:
        """Capture one frame per frequency index, in order.

        While frame ``k`` is read out the board already exposes frame ``k + 1`` (the
        board keeps its last completed frames, so the readout of one overlaps the
        exposure of the next).

        Parameters
        ----------
        indices : iterable of int
            Frequency indices, each in the board's range; checked all at once, before
            anything is sent.
        integration_time_us : float, optional
            Integration time for every frame; default: the current setting.

        Yields
        ------
        Frame
            In the order of ``indices``, each exactly once.

        Raises
        ------
        SettingError
            If an index or the integration time is out of range (nothing is sent).
        FrameLostError
            If a frame could not be recovered intact within the budget (replies stayed
            damaged or absent, the link stayed down, the board kept resetting); the
            message names the frame's index and how many frames came before it, and
            the underlying error is chained as ``__cause__``.
        BoardError
            If the board refuses a request outright.
        """
        self._check_open()
        plan = [self._check_index(n) for n in indices]
        t = None if integration_time_us is None else self._check_integration(integration_time_us)
        return self._frame_stream(plan, t)

    def sweep(self, frequencies: Any = 77, integration_time_us: float | None = None, **kwargs: Any) -> Sweep:
        """Capture a sweep (see :func:`mpitof.capture.sweep.camera_sweep`)."""
        from mpitof.capture.sweep import camera_sweep

        return camera_sweep(self, frequencies, integration_time_us, **kwargs)

    # -- low-level access ----------------------------------------------------------------

    def status(self) -> BoardStatus:
        """Ask the board for its status (at once, without waiting).

        Raises
        ------
        DeviceError
            If the board cannot be reached.
        """
        self._check_open()
        return self._recovery.run(self._settings.board_status)

    def read_register(self, address: int) -> int:
        """Read a 32-bit register (addresses in ``docs/protocol.md``).

        Raises
        ------
        SettingError
            If ``address`` is not in 0..65535.
        BoardError
            If the board has no such register.
        """
        self._check_open()
        _check_uint("register address", address, 0xFFFF)
        payload = RegisterAddress(address).pack()
        reply = self._recovery.run(lambda: self._session.transact(PacketType.READ_REG, payload, RegisterValue))
        return reply.value

    def write_register(self, address: int, value: int) -> int:
        """Write a 32-bit register; return the value read back.

        Settings have their own methods; this is for diagnostics (``SCRATCH``,
        ``CONTROL``).

        Raises
        ------
        SettingError
            If ``address`` is not in 0..65535 or ``value`` not in 0..2**32-1.
        BoardError
            If the register does not exist, is read-only or refuses the value.
        """
        self._check_open()
        _check_uint("register address", address, 0xFFFF)
        _check_uint("register value", value, 0xFFFFFFFF)
        payload = RegisterValue(address, value).pack()
        reply = self._recovery.run(lambda: self._settings.command(PacketType.WRITE_REG, payload, RegisterValue))
        return reply.value

    # -- validation (public side) --------------------------------------------------------

    def _check_open(self) -> None:
        if self._closed:
            raise errors.DeviceError(f"{self.url}: the camera is closed")

    def _check_index(self, index: Any) -> int:
        if isinstance(index, bool) or not isinstance(index, numbers.Integral):
            raise errors.SettingError(f"frequency index must be an integer, got {index!r}")
        lo, hi = self.info.min_frequency_index, self.info.max_frequency_index
        n = int(index)
        if not lo <= n <= hi:
            raise errors.SettingError(f"frequency index {n} is outside the board's range {lo}..{hi}")
        return n

    def _check_integration(self, us: Any) -> float:
        if isinstance(us, bool) or not isinstance(us, numbers.Real):
            raise errors.SettingError(f"integration time must be a number of microseconds, got {us!r}")
        lo, hi = self.info.min_integration_time_us, self.info.max_integration_time_us
        value = float(us)
        if not (math.isfinite(value) and lo <= value <= hi):
            raise errors.SettingError(
                f"integration time {value:g} us is outside the board's range {lo:g}..{hi:g} us"
            )
        return value

    # -- frames (private side) -----------------------------------------------------------

    def _frame_stream(self, plan: list[int], integration_us: float | None) -> Generator[Frame, None, None]:
        """Set the integration time (at the first ``next``), then stream the readout."""
        if integration_us is not None:
            self._recovery.run(lambda: self._settings.apply_integration(integration_us))
        yield from self._readout.stream(plan, self._recovery.recover)


def _check_number(name: str, value: Any, lo: float, hi: float, *, low_open: bool = False) -> None:
    ok = isinstance(value, numbers.Real) and not isinstance(value, bool) and math.isfinite(value)
    if ok:
        ok = (lo < value if low_open else lo <= value) and value <= hi
    if not ok:
        bracket = "(" if low_open else "["
        raise errors.SettingError(f"{name} must be a number in {bracket}{lo:g}, {hi:g}], got {value!r}")


def _check_uint(name: str, value: Any, hi: int) -> None:
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or not 0 <= int(value) <= hi:
        raise errors.SettingError(f"{name} must be an integer in 0..{hi}, got {value!r}")
