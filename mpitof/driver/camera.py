"""The camera driver: settings, exposures and frame readout over any transport.

:class:`Camera` speaks the wire protocol (:mod:`mpitof.protocol`,
``docs/protocol.md``) over a :class:`~mpitof.driver.transports.base.Transport` it is
given and never builds.  It validates every setting against the board's identity
before writing anything, retries what the link damages, resynchronises after
garbage, re-opens a link that failed, notices a board that reset, and re-takes
frames the board lost, so that every frame it hands out is intact and no frame is
silently dropped.

It composes five parts, each in its own module: :mod:`.session` (requests and
replies: sequence numbers, retransmission, resync, refusals), :mod:`.settings` (the
board's identity and settings, and the checks of every value it reads back),
:mod:`.sampling` (bucket count and phase shift, protocol 1.1),
:mod:`.readout` (exposures, chunks, frame CRCs) and :mod:`.recovery` (re-opening a
failed link, recovering from a board reset; its docstring lists the recovery steps
in the order they are tried).  The camera itself only checks arguments
(:mod:`.checks`) and state.
"""

from __future__ import annotations

from collections.abc import Generator, Iterable
from typing import TYPE_CHECKING, Any

from mpitof import errors
from mpitof.driver import checks
from mpitof.driver.models import BoardStatus, CameraInfo, Frame, Stats
from mpitof.driver.readout import Readout
from mpitof.driver.recovery import Recovery, link_reopen_policy
from mpitof.driver.sampling import Sampling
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
        checks.check_number("timeout_s", timeout_s, 0.0, 60.0, low_open=True)
        checks.check_number("reconnect_timeout_s", reconnect_timeout_s, 0.0, 600.0)
        checks.check_number("backoff_s", backoff_s, 0.0, 10.0, low_open=True)
        checks.check_uint("retries", retries, 100)
        checks.check_uint("first_seq", first_seq, MAX_SEQ)
        self._closed: bool = False
        session = Session(transport, timeout_s=float(timeout_s), retries=int(retries), first_seq=int(first_seq))
        settings = Settings(session)
        sampling = Sampling(settings)
        policy = link_reopen_policy(float(backoff_s), float(reconnect_timeout_s))
        recovery = Recovery(session, settings, sampling, policy)
        session.link_recovery = recovery  # a link that fails inside a request is re-opened through it
        self._session: Session = session
        self._settings: Settings = settings
        self._sampling: Sampling = sampling
        self._recovery: Recovery = recovery
        self._readout: Readout = Readout(session, settings, sampling)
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
        """What a sweep file records about the device (the keys:
        :meth:`~mpitof.driver.settings.Settings.device_metadata`)."""
        return self._settings.device_metadata()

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
            The frequency the board synthesized, Hz (slightly off ``n * f0``).  The
            board resets its phase shift with each frequency; a shift set through
            :meth:`set_phase_shift` is written again.

        Raises
        ------
        SettingError
            If ``index`` is not an integer in the board's range (nothing is sent).
        DeviceError
            If the board cannot be reached or refuses.
        """
        self._check_open()
        n = checks.check_index(self.info, index)
        return self._recovery.run(lambda: self._sampling.program_frequency(n))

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
        t = checks.check_integration(self.info, us)
        return self._recovery.run(lambda: self._settings.apply_integration(t))

    def set_buckets(self, n: int) -> int:
        """Sample ``n`` buckets per frame: 4 (power-on) or, on a 1.1 board, 8.

        Eight reject the correlation's 3rd and 5th harmonics at twice the exposure
        time (a frame takes ``n / 4`` integration times).

        Raises
        ------
        SettingError
            If the board does not sample ``n`` buckets (the message lists what it
            does, or says that its firmware speaks protocol 1.0).
        DeviceError
            If the board cannot be reached or refuses.
        """
        self._check_open()
        count = checks.check_buckets(self.info, n)
        return self._recovery.run(lambda: self._sampling.apply_buckets(count))

    @property
    def buckets(self) -> int:
        """Buckets per frame the board samples now."""
        return self._sampling.buckets

    def set_phase_shift(self, steps: int) -> tuple[int, float]:
        """Delay the illumination against the reference by ``steps`` PLL steps.

        A step is ``2 pi / (8 C)`` of the period (:attr:`phase_steps_per_period` a
        period at the current frequency).  The shift holds for every frequency
        programmed from now on; ``set_phase_shift(0)`` ends it.

        Returns
        -------
        (int, float)
            The steps, and the phase of the fundamental they shift at the current
            frequency, radians (NaN while none is set; each frame carries its own).

        Raises
        ------
        SettingError
            If ``steps`` is not an integer >= 0, is beyond the PLL's reach at the
            current frequency (0..8C-1), or the firmware speaks protocol 1.0.
        DeviceError
            If the board cannot be reached or refuses.
        """
        self._check_open()
        k = checks.check_phase_steps(self.info, steps)
        return self._recovery.run(lambda: self._sampling.apply_phase_shift(k))

    def set_roi(self, roi: tuple[int, int, int, int] | None) -> tuple[int, int, int, int] | None:
        """Read out only a window of the sensor (protocol 1.2), or all of it.

        Parameters
        ----------
        roi : (int, int, int, int) or None
            ``(x0, x1, y0, y1)`` in sensor pixels, half-open: columns ``x0..x1-1``
            and rows ``y0..y1-1``.  None, or the whole sensor, reads out every
            pixel.  Frames are then ``(N, y1 - y0, x1 - x0)``, and the board sends
            only their bytes.  The window holds until changed, and is programmed
            again after a board reset.

        Returns
        -------
        (int, int, int, int) or None
            The window set (None: the whole sensor).

        Raises
        ------
        SettingError
            If the window is not 4 integers, is empty, reaches outside the sensor
            (the message names its size), or the board's firmware has no readout
            window (protocol 1.1 or older); nothing is sent.
        DeviceError
            If the board cannot be reached or refuses.
        """
        self._check_open()
        window = checks.check_roi(self.info, roi)
        return self._recovery.run(lambda: self._sampling.apply_roi(window))

    @property
    def roi(self) -> tuple[int, int, int, int] | None:
        """The readout window set through :meth:`set_roi`, ``(x0, x1, y0, y1)``; None: the whole sensor."""
        return self._sampling.roi

    @property
    def phase_shift_steps(self) -> int:
        """The phase shift set through :meth:`set_phase_shift`, PLL steps."""
        return self._sampling.phase_shift_steps

    @property
    def phase_steps_per_period(self) -> int:
        """PLL phase steps per modulation period at the current frequency, ``8 C``
        (0 before a frequency is set, or on a board without phase shift)."""
        return self._sampling.steps_per_period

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
        plan = [checks.check_index(self.info, n) for n in indices]
        t = None if integration_time_us is None else checks.check_integration(self.info, integration_time_us)
        return self._frame_stream(plan, t)

    def sweep(self, frequencies: Any = 77, integration_time_us: float | str | None = None, **kwargs: Any) -> Sweep:
        """Capture a sweep (see :func:`mpitof.capture.sweep.camera_sweep`); ``integration_time_us="auto"``
        chooses the time from a short pre-exposure (:func:`mpitof.capture.exposure.auto_exposure`), and
        ``roi=(x0, x1, y0, y1)`` reads out only that window of the sensor."""
        from mpitof.capture.sweep import camera_sweep

        return camera_sweep(self, frequencies, integration_time_us, **kwargs)

    def adaptive_sweep(self, settings: Any = None, **kwargs: Any) -> Any:
        """Capture an adaptive sweep (see :func:`mpitof.capture.adaptive.adaptive_sweep`).

        ``settings`` is an :class:`~mpitof.capture.adaptive.AdaptiveSettings`
        (default: its defaults, a 1 cm target over every index); the keyword
        arguments (``path``, ``progress``, ``stop``, ``calibration``...) are
        passed on.  Returns an :class:`~mpitof.capture.adaptive.AdaptiveResult`.
        """
        from mpitof.capture.adaptive import AdaptiveSettings, adaptive_sweep

        return adaptive_sweep(self, settings if settings is not None else AdaptiveSettings(), **kwargs)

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
        checks.check_uint("register address", address, 0xFFFF)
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
        checks.check_uint("register address", address, 0xFFFF)
        checks.check_uint("register value", value, 0xFFFFFFFF)
        payload = RegisterValue(address, value).pack()
        reply = self._recovery.run(lambda: self._settings.command(PacketType.WRITE_REG, payload, RegisterValue))
        return reply.value

    def _check_open(self) -> None:
        if self._closed:
            raise errors.DeviceError(f"{self.url}: the camera is closed")

    # -- frames (private side) -----------------------------------------------------------

    def _frame_stream(self, plan: list[int], integration_us: float | None) -> Generator[Frame, None, None]:
        """Set the integration time (at the first ``next``), then stream the readout."""
        if integration_us is not None:
            self._recovery.run(lambda: self._settings.apply_integration(integration_us))
        yield from self._readout.stream(plan, self._recovery.recover)
