"""The single error tree of mpitof.

Every error the package raises on purpose derives from :class:`MpitofError`, so a
script can catch one class, and the CLI turns any of them into one line on stderr
with a distinct exit code.  The tree::

    MpitofError
    ├── DeviceError
    │   ├── DeviceNotFound
    │   ├── DevicePermissionError
    │   ├── TransportError
    │   │   └── TransportTimeout
    │   │       └── BoardNotResponding
    │   ├── ProtocolError
    │   │   ├── IncompatibleFirmware
    │   │   ├── ImplausibleReply
    │   │   └── BoardError
    │   └── FrameLostError
    ├── SettingError
    ├── ConfigError
    ├── StorageError
    │   ├── SweepLockedError
    │   ├── OtherBoardError
    │   ├── InvalidSweepFile
    │   └── DamagedSweepFile
    ├── SolverError
    ├── CalibrationError
    ├── CaptureInterrupted
    ├── DaemonError
    │   └── DaemonRefused
    └── MissingExtra (in mpitof.extras; also an ImportError)
"""

from __future__ import annotations


class MpitofError(Exception):
    """Base of every error mpitof raises on purpose."""


class DeviceError(MpitofError):
    """Raised when the camera (board or emulator) cannot be reached or used."""


class DeviceNotFound(DeviceError):
    """Raised when no device answers at the URL: no such port, USB ID or scheme."""


class DevicePermissionError(DeviceError):
    """Raised when the device exists but the operating system refuses access to it.

    On Linux this usually means the udev rule from ``configs/`` is not installed.
    """


class TransportError(DeviceError):
    """Raised when the byte link fails: the port vanished, a USB transfer failed.

    Attributes
    ----------
    backend_error_code : int or None
        The error code of the layer below (errno, libusb code), when there is one.
    """

    def __init__(self, message: str, *, backend_error_code: int | None = None):
        super().__init__(message)
        self.backend_error_code = backend_error_code


class TransportTimeout(TransportError):
    """Raised when fewer bytes than required arrived before the timeout.

    A short read is never passed on as data: it becomes this error.
    """


class BoardNotResponding(TransportTimeout):
    """Raised when the board gave no valid reply after every retry."""


class ProtocolError(DeviceError):
    """Raised when bytes arrived but do not form a valid reply (bad CRC, bad framing,
    unexpected packet type or sequence number) and retries could not mend it."""


class IncompatibleFirmware(ProtocolError):
    """Raised when the board speaks a protocol version this driver does not support."""


class ImplausibleReply(ProtocolError):
    """Raised when a reply is well-formed but a value in it cannot be right: a NaN or
    infinite read-back, a frequency far from n*f0, an integration time that is not
    the one programmed, a temperature no sensor reaches, an IDENTIFY whose limits
    contradict each other.  The message names the field and the value.  Nothing
    with such a value is stored."""


class BoardError(ProtocolError):
    """Raised when the board answers a command with an error code.

    Attributes
    ----------
    code : int
        The protocol's error code (see ``docs/protocol.md``).
    """

    def __init__(self, message: str, *, code: int):
        super().__init__(message)
        self.code = code


class FrameLostError(DeviceError):
    """Raised when a frame could not be recovered intact; the message says which."""


class SettingError(MpitofError, ValueError):
    """Raised when a setting is outside what the board allows; names the allowed range.

    Nothing is ever clamped silently: an out-of-range value is this error.
    """


class TargetUnreachable(SettingError):
    """Raised when an adaptive sweep's depth target is below what every candidate
    frequency together can reach in the scene; names the best reachable."""


class ConfigError(MpitofError):
    """Raised for a bad configuration file, environment variable or flag.

    The message names the file, the field and what is wrong.
    """


class StorageError(MpitofError):
    """Raised when a sweep file cannot be written or read (full disk, bad path,
    not an mpitof file).  Frames already written stay readable."""


class SweepLockedError(StorageError):
    """Raised when a sweep file is being written by another process (or another
    writer in this one): a second writer is refused.  The message names the holder
    (pid, host and command)."""


class OtherBoardError(StorageError):
    """Raised when a sweep would be resumed on another board (another serial number)
    than the one that captured it, which would mix two boards in one file; resuming
    anyway must be asked for explicitly."""


class InvalidSweepFile(StorageError):
    """Raised when a file is HDF5 but not a sweep file this version can read: a
    dataset missing or of the wrong shape or type, sizes beyond the sensor, an
    unknown ``@file_format``, a link out of the file.  The message says
    ``not a valid sweep file: <path>: <what>``."""


class DamagedSweepFile(StorageError):
    """Raised when a sweep file is truncated or its HDF5 structures are damaged, so
    that HDF5 cannot read it.  The message says ``truncated or damaged file:``."""


class SolverError(MpitofError, ValueError):
    """Raised for solver input that cannot be decomposed (too few frequencies for the
    requested components, frequencies off the n*f0 grid, bad dtype or shape)."""


class CalibrationError(MpitofError):
    """Raised when a calibration cannot be made or used: the target is too dark or
    not a single flat surface, or the calibration file belongs to another board
    serial number or another frequency set.  The message says which and why."""


class CaptureInterrupted(MpitofError):
    """Raised when a capture stops on SIGINT/SIGTERM; the file is marked ``aborted``."""


class DaemonError(MpitofError):
    """Raised when the capture daemon cannot start (another daemon owns the device or
    the socket, the socket directory is unusable) or refuses a client's request (queue
    full, bad plan, not allowed, unreachable); the message says which.

    Attributes
    ----------
    status_code : int or None
        The HTTP status of the refusal, when the daemon answered.
    code : str or None
        The error code of the daemon's JSON answer (e.g. ``queue_full``).
    """

    def __init__(self, message: str, *, status_code: int | None = None, code: str | None = None):
        super().__init__(message)
        self.status_code = status_code
        self.code = code


class DaemonRefused(DaemonError):
    """Raised when the capture daemon answered and refused a request (an HTTP error
    status: no such sweep, a bad plan, the queue full, a caller not allowed...).

    ``status_code`` and ``code`` are those of its JSON answer; the CLI exits with
    its own code for it, apart from a daemon that cannot be reached.
    """
