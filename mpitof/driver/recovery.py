"""Getting back to a working board: re-opening a failed link, and recovering from a reset.

The driver recovers from trouble in this order (the first two steps are the
session's, :mod:`.session`; the others are owned here, by :class:`Recovery`):

1. a reply that times out, fails its CRC or is reported damaged by the board
   (``BAD_CRC``): the request is sent again unchanged, with the same sequence
   number, up to ``retries`` times; the board answers a retransmitted
   state-changing request from its reply cache, so nothing runs twice;
2. a reply with an old sequence number (a late answer to an earlier attempt): dropped;
3. a link that fails (``TransportError``, e.g. a USB unplug): :meth:`Recovery.reopen`
   calls ``transport.reconnect()`` under the :func:`link_reopen_policy` backoff
   (:mod:`mpitof.retry`), the request is sent again, and once its reply is in,
   :meth:`Recovery.verify` sends IDENTIFY to check that the same board answers
   and whether it reset while the link was down;
4. a board that reset (new boot identifier, ``NO_SUCH_FRAME``, ``NOT_CONFIGURED``):
   :meth:`Recovery.recover` identifies it again and re-programs the integration
   time, the bucket count and the readout window (the phase shift follows each frequency); a command is then run again (:meth:`Recovery.run`), and :mod:`.readout`
   takes every exposure not yet read again;
5. nothing works within the budget: a typed error that says what was lost.

:meth:`Recovery.reprogram` identifies the board and re-applies every setting on
request.  Recovery uses the session and the settings (:mod:`.settings`); the
session calls :meth:`~Recovery.reopen` and :meth:`~Recovery.verify` as its
:class:`~mpitof.driver.session.LinkRecovery`.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TypeVar

from mpitof import errors
from mpitof.driver.readout import FrameGone, Lost
from mpitof.driver.sampling import Sampling
from mpitof.driver.session import Session
from mpitof.driver.settings import BoardReset, Settings
from mpitof.retry import Backoff, retry

#: Longest pause between attempts to re-open a failed link, seconds.
MAX_BACKOFF_S = 1.0

_T = TypeVar("_T")


def link_reopen_policy(backoff_s: float, reconnect_timeout_s: float) -> Backoff:
    """How a camera re-opens a link that failed inside a request.

    The first pause is the camera's ``backoff_s``; each later one doubles, up to
    :data:`MAX_BACKOFF_S` (1 s: a re-enumerating USB device or a re-opened port
    is back within a second, and polling faster would only load the bus).  No
    attempt starts after ``reconnect_timeout_s``.
    """
    return Backoff(first_s=backoff_s, factor=2.0, max_s=MAX_BACKOFF_S, timeout_s=reconnect_timeout_s)


class Recovery:
    """Reconnects and board-reset recovery for one camera.

    Parameters
    ----------
    session : Session
        Its transport is re-opened; its counters get ``reconnects`` and ``board_resets``.
    settings : Settings
        What is re-identified and re-programmed.
    sampling : Sampling
        The bucket count and phase shift, re-programmed with the settings.
    policy : Backoff
        How a failed link is re-opened (see :func:`link_reopen_policy`).
    """

    def __init__(self, session: Session, settings: Settings, sampling: Sampling, policy: Backoff):
        self._session = session
        self._settings = settings
        self._sampling = sampling
        self.policy = policy

    @property
    def url(self) -> str:
        """The URL of the transport, for messages."""
        return self._session.url

    # -- the link ----------------------------------------------------------------------

    def reopen(self, cause: errors.TransportError) -> None:
        """Re-open the link after ``cause``, retrying under :attr:`policy`.

        Raises
        ------
        DevicePermissionError
            At once: access is refused, and waiting will not change that.
        TransportError
            If the link could not be re-opened within the policy's timeout.
        """
        try:
            retry(
                self._session.transport.reconnect,
                self.policy,
                retry_on=(errors.DeviceNotFound, errors.TransportError),
                fatal=errors.DevicePermissionError,
            )
        except errors.DevicePermissionError:
            raise
        except (errors.DeviceNotFound, errors.TransportError) as exc:
            raise errors.TransportError(
                f"{self.url}: the link failed ({cause}) and could not be re-opened "
                f"within {self.policy.timeout_s:g} s: {exc}"
            ) from exc
        self._session.counts["reconnects"] += 1

    def verify(self) -> None:
        """After a reconnect: the same board?  Did it reset?

        Raises
        ------
        DeviceError
            If another board answers.
        BoardReset
            If the board reset while the link was down.
        """
        settings = self._settings
        known = settings.info
        info = settings.identify()
        if info.serial_number != known.serial_number:
            raise errors.DeviceError(
                f"{self.url}: after reconnecting, board {info.serial_number} answered "
                f"instead of {known.serial_number}"
            )
        settings.info = info
        if info.boot_id != settings.boot_id:
            raise BoardReset("the board reset while the link was down", info.boot_id)

    # -- the board ---------------------------------------------------------------------

    def run(self, action: Callable[[], _T]) -> _T:
        """Run ``action``; after a board reset, re-program and run it again.

        Raises
        ------
        DeviceError
            If the board reset on each of ``retries + 1`` attempts.
        """
        lost: Lost | None = None
        for _ in range(self._session.retries + 1):
            try:
                if lost is not None:
                    self.recover(lost)
                return action()
            except (BoardReset, FrameGone) as exc:
                lost = exc
        raise errors.DeviceError(f"{self.url}: the board kept resetting ({lost})")

    def recover(self, lost: Lost) -> None:
        """After a reset: identify the board again and re-program the integration time,
        the bucket count and the readout window.

        The frequency is forgotten: each exposure programs its own, and its phase
        shift with it.  A frame that left the buffer without a reset needs nothing here.
        """
        if isinstance(lost, BoardReset):
            settings = self._settings
            self._session.counts["board_resets"] += 1
            settings.frequency_index = None
            settings.steps_per_period = 0
            settings.adopt(settings.identify())
            if settings.integration_us is not None:
                settings.apply_integration(settings.integration_us)
            self._sampling.reapply()

    def reprogram(self) -> None:
        """Identify the board again and re-apply every setting made through the camera.

        Raises
        ------
        DeviceError
            If a different board answers.
        """
        settings = self._settings
        info = settings.identify()
        if info.serial_number != settings.info.serial_number:
            raise errors.DeviceError(
                f"{self.url}: board {info.serial_number} answered instead of {settings.info.serial_number}"
            )
        settings.adopt(info)
        if settings.integration_us is not None:
            settings.apply_integration(settings.integration_us)
        self._sampling.reapply(always=True)
        if settings.frequency_index is not None:
            self._sampling.program_frequency(settings.frequency_index)
