"""The one owner of the camera: opening it (again and again, with backoff, while the
device is away), closing it, what the status says about it, and the driver's
counters summed over every session.

Only the capture thread opens, uses and closes the camera; the HTTP threads read
:meth:`DeviceOwner.status`, :meth:`DeviceOwner.snapshot` and
:meth:`DeviceOwner.driver_totals`.  The state here is guarded by the service's
lock, which every method takes (it is re-entrant); the camera is never opened or
closed while the lock is held.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from typing import Any

from mpitof.config import DaemonConfig
from mpitof.daemon import metrics
from mpitof.daemon.logs import log_event
from mpitof.daemon.models import DeviceStatus
from mpitof.errors import MpitofError
from mpitof.retry import Backoff, RetryCancelled, retry

CameraFactory = Callable[[], Any]


def reopen_policy(settings: DaemonConfig) -> Backoff:
    """How the daemon waits for its device: ``reopen_backoff_s`` first, doubling each
    time up to ``reopen_max_backoff_s``, and never giving up (only the daemon's stop
    ends the wait)."""
    return Backoff(
        first_s=settings.reopen_backoff_s, factor=2.0, max_s=settings.reopen_max_backoff_s, timeout_s=None
    )


class DeviceOwner:
    """The camera of the daemon, and what is known about it.

    Parameters
    ----------
    lock : threading.RLock
        The service's lock.
    open_camera : callable
        Opens the camera; raises :class:`~mpitof.errors.MpitofError` while it cannot.
    url : str
        The device URL (for the logs and the status).
    policy : Backoff
        How to wait between attempts to open it (:func:`reopen_policy`).
    counters : metrics.Counters
        Counts device errors and re-opens.
    stopping : threading.Event
        The daemon's stop: it ends a wait for the device at once.
    """

    def __init__(
        self,
        lock: threading.RLock,
        *,
        open_camera: CameraFactory,
        url: str,
        policy: Backoff,
        counters: metrics.Counters,
        stopping: threading.Event,
    ):
        self._lock = lock
        self._open_camera = open_camera
        self.url = url
        self.policy = policy
        self.counters = counters
        self._stopping = stopping
        self.camera: Any = None
        """The open camera, or None."""
        self._info: dict[str, Any] = {}
        self.error: str | None = None
        """The last error of the device (kept after it is opened again, for the status)."""
        self._opened_once = False
        self._driver_closed: dict[str, int] = {}
        self._driver_live: dict[str, int] = {}

    @property
    def connected(self) -> bool:
        """Whether the camera is open."""
        return self.camera is not None

    def snapshot(self) -> dict[str, Any]:
        """The board's limits and identity as last opened (for checking plans)."""
        with self._lock:
            return dict(self._info)

    # ------------------------------------------------------------------ the capture thread's side

    def open(self) -> bool:
        """Open the camera, waiting as :attr:`policy` says while it cannot be opened;
        False if the daemon stops first."""
        try:
            camera = retry(
                self._open_camera, self.policy, retry_on=MpitofError, on_retry=self._unavailable, stop=self._stopping
            )
        except RetryCancelled:
            return False
        info = camera.info
        meta = dict(camera.device_metadata()) if hasattr(camera, "device_metadata") else {}
        with self._lock:
            self.camera = camera
            self._info = {
                **meta,
                "max_frequency_index": int(info.max_frequency_index),
                "min_integration_time_us": float(info.min_integration_time_us),
                "max_integration_time_us": float(info.max_integration_time_us),
                "serial_number": info.serial_number,
                "firmware_version": info.firmware_version,
                "width": int(info.width),
                "height": int(info.height),
            }
            self._driver_live = {}
            if self._opened_once:
                self.counters.device_reopens += 1
            self._opened_once = True
            reopens = self.counters.device_reopens
        log_event("device_opened", url=self.url, serial_number=info.serial_number, reopens=reopens)
        return True

    def _unavailable(self, exc: BaseException, delay_s: float) -> None:
        with self._lock:
            self.error = str(exc)
        log_event("device_unavailable", level=30, url=self.url, error=str(exc), retry_in_s=delay_s)

    def failed(self, message: str | None) -> None:
        """The camera failed during a sweep (it is closed next)."""
        with self._lock:
            self.counters.device_errors += 1
            self.error = message

    def note_stats(self, camera: Any) -> None:
        """Take the driver counters of the open session from ``camera``."""
        if camera is None or not hasattr(camera, "stats"):
            return
        stats = camera.stats.model_dump()
        with self._lock:
            self._driver_live = stats

    def close(self) -> None:
        """Close the camera (if open); its session's counters go to the totals."""
        with self._lock:
            camera, self.camera = self.camera, None
            for key, value in self._driver_live.items():
                self._driver_closed[key] = self._driver_closed.get(key, 0) + int(value)
            self._driver_live = {}
        if camera is not None:
            try:
                camera.close()
            except Exception as exc:  # noqa: BLE001 - a dead link may fail to close
                log_event("device_close_failed", level=30, error=str(exc))

    # ------------------------------------------------------------------ status

    def driver_totals(self) -> dict[str, int]:
        """The driver's counters over every session of this daemon."""
        with self._lock:
            keys = dict.fromkeys([*metrics.DRIVER_HELP, *self._driver_closed, *self._driver_live])
            return {k: int(self._driver_closed.get(k, 0)) + int(self._driver_live.get(k, 0)) for k in keys}

    def status(self) -> DeviceStatus:
        """The device's part of the daemon status."""
        with self._lock:
            info = self._info
            return DeviceStatus(
                url=self.url,
                connected=self.camera is not None,
                source=info.get("source"),
                serial_number=info.get("serial_number"),
                firmware_version=info.get("firmware_version"),
                max_frequency_index=info.get("max_frequency_index"),
                min_integration_time_us=info.get("min_integration_time_us"),
                max_integration_time_us=info.get("max_integration_time_us"),
                width=info.get("width"),
                height=info.get("height"),
                error=self.error,
                reopens=self.counters.device_reopens,
            )
