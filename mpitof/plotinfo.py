"""What a figure says it shows: the title block of every figure mpitof draws.

:class:`FigureInfo` holds the file, the source (an emulator scene, or a board's
serial number and firmware), the calibration and the capture date, read from a
sweep file's recorded metadata (:meth:`FigureInfo.from_sweep`).  The figures of
:mod:`mpitof.plots` print it under their heading and write the same fields into
the PNG's text chunks (:meth:`FigureInfo.png_metadata`).  Nothing here needs
matplotlib, so a notebook's text summary uses it too.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

#: The amplitude's unit in every figure and summary.  The solver's amplitudes are
#: those of the raw phasors, ADC counts; a calibration divides by a response that is
#: 1 at zero frequency (docs/calibration.md), so calibrated amplitudes are counts
#: too, those of an ideal camera at low frequency.
AMPLITUDE_UNIT = "counts"

#: What the title block says when no calibration was applied.
UNCALIBRATED = "uncalibrated"


@dataclasses.dataclass(frozen=True)
class FigureInfo:
    """The title block of a figure.

    Attributes
    ----------
    file : str
        The sweep file's name ("" for arrays without a file).
    source : str
        ``"emulator scene paper (EMU-00000001)"``, ``"board SN-0042, firmware 1.2.0"``.
    calibration : str
        ``"calibration 5449b1513b294465"`` or ``"uncalibrated"``.
    date : str
        The capture's start, ``"2026-12-22 14:04 UTC"`` ("" when unknown).
    window : str
        The sensor window the maps cover ("" for the whole sensor).
    """

    file: str = ""
    source: str = ""
    calibration: str = UNCALIBRATED
    date: str = ""
    window: str = ""

    @property
    def calibrated(self) -> bool:
        """Whether a calibration was applied."""
        return self.calibration != UNCALIBRATED

    def line(self) -> str:
        """The fields as one line, for under a figure's heading."""
        parts = [self.file, self.source, self.calibration, f"captured {self.date}" if self.date else "", self.window]
        return " | ".join(p for p in parts if p)

    def png_metadata(self, title: str) -> dict[str, str]:
        """The PNG text chunks of a figure titled ``title``.

        ``Title``, ``Source`` (the file and its source), ``Description`` (the title
        block's line) and one chunk per field: ``File``, ``Device``,
        ``Calibration``, ``Capture date``, ``Amplitude unit``.
        """
        from mpitof import __version__

        return {
            "Title": title,
            "Description": self.line(),
            "Source": f"{self.file} ({self.source})" if self.file else self.source,
            "Software": f"mpitof {__version__}",
            "File": self.file,
            "Device": self.source,
            "Calibration": self.calibration,
            "Capture date": self.date,
            "Amplitude unit": AMPLITUDE_UNIT,
        }

    @classmethod
    def from_sweep(cls, sweep: Any) -> FigureInfo:
        """The title block of a :class:`~mpitof.capture.reader.Sweep` (and its decomposition).

        Parameters
        ----------
        sweep : Sweep
            A loaded sweep: its ``metadata``, ``path``, ``decomposition`` and ``roi``.

        Returns
        -------
        FigureInfo
        """
        metadata = dict(getattr(sweep, "metadata", {}) or {})
        path = getattr(sweep, "path", None) or metadata.get("path")
        decomposition = getattr(sweep, "decomposition", None) or {}
        roi = getattr(sweep, "roi", None)
        window = ""
        if roi is not None:
            x0, x1, y0, y1 = roi
            window = f"sensor window x {x0}:{x1}, y {y0}:{y1}"
        return cls(
            file=Path(str(path)).name if path else "",
            source=source_text(metadata),
            calibration=calibration_text(decomposition.get("attrs", {}) if isinstance(decomposition, Mapping) else {}),
            date=date_text(str(metadata.get("start_time", ""))),
            window=window,
        )


def source_text(metadata: Mapping[str, Any]) -> str:
    """The source of a sweep from its recorded ``source`` and ``device``.

    ``"emulator scene paper (EMU-00000001)"`` for the emulator (the scene from the
    device URL), ``"board SN-0042, firmware 1.2.0"`` for a board.
    """
    device = metadata.get("device") or {}
    if not isinstance(device, Mapping):
        device = {}
    source = str(metadata.get("source") or device.get("source") or "")
    serial = str(device.get("serial_number", ""))
    firmware = str(device.get("firmware_version", ""))
    if source == "emulator":
        url = str(device.get("url", ""))
        scene = urlsplit(url).netloc if url.startswith("emulator://") else ""
        text = f"emulator scene {scene}" if scene else "emulator"
        return f"{text} ({serial})" if serial else text
    text = f"board {serial}" if serial else (source or "unknown source")
    return f"{text}, firmware {firmware}" if firmware else text


def calibration_text(attrs: Mapping[str, Any]) -> str:
    """``"calibration ID"`` from a decomposition's attributes, else ``"uncalibrated"``."""
    if not attrs.get("calibration"):
        return UNCALIBRATED
    ident = attrs.get("calibration_id")
    ident = ident.decode() if isinstance(ident, bytes) else ident
    if ident:
        return f"calibration {ident}"
    return f"calibration {Path(str(attrs['calibration'])).name}"


def date_text(iso: str) -> str:
    """``"2026-12-22 14:04 UTC"`` from an ISO 8601 time with offset ("" if empty)."""
    if not iso:
        return ""
    from datetime import UTC, datetime

    try:
        when = datetime.fromisoformat(iso)
    except ValueError:
        return iso
    if when.tzinfo is not None:
        when = when.astimezone(UTC)
    return when.strftime("%Y-%m-%d %H:%M UTC")
