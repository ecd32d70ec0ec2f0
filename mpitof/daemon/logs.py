"""Structured logs of the daemon: one JSON object per line on stderr.

Every line has ``time`` (ISO 8601), ``level`` and ``event``; the other keys depend
on the event (``job``, ``run``, ``path``, ``error``...).  Records of other loggers
(uvicorn's, asyncio's, any library's: the root logger has the same handler) become
``{"event": "log", "logger": ..., "message": ...}``, so nothing on stderr is
plain text.
"""

from __future__ import annotations

import datetime as _dt
import json
import logging
import sys
from typing import Any

#: Logger of the daemon's own events.
LOGGER_NAME = "mpitof.daemon"

_log = logging.getLogger(LOGGER_NAME)


class JsonLineFormatter(logging.Formatter):
    """Formats a record as one JSON line (no newline inside, whatever the message)."""

    def format(self, record: logging.LogRecord) -> str:
        fields: dict[str, Any] = getattr(record, "fields", None) or {}
        out: dict[str, Any] = {
            "time": _dt.datetime.fromtimestamp(record.created, _dt.timezone.utc)
            .astimezone()
            .isoformat(timespec="milliseconds"),
            "level": record.levelname.lower(),
        }
        if "event" in fields:
            out.update(fields)
        else:
            out["event"] = "log"
            out["logger"] = record.name
            out["message"] = record.getMessage()
        if record.exc_info:
            out["traceback"] = self.formatException(record.exc_info)
        return json.dumps(out, default=str, ensure_ascii=False)


def setup_logging(*, access_log: bool = False, stream: Any = None) -> None:
    """Send the daemon's and uvicorn's records to ``stream`` (stderr) as JSON lines."""
    handler = logging.StreamHandler(stream or sys.stderr)
    handler.setFormatter(JsonLineFormatter())
    for name in (LOGGER_NAME, "uvicorn", "uvicorn.error", "uvicorn.access"):
        logger = logging.getLogger(name)
        logger.handlers[:] = []
        logger.propagate = False
        logger.setLevel(logging.INFO)
    for name in (LOGGER_NAME, "uvicorn", "py.warnings"):
        logging.getLogger(name).addHandler(handler)
    root = logging.getLogger()
    root.handlers[:] = [handler]  # asyncio and every other library: JSON too, never lastResort's text
    if root.level > logging.WARNING or root.level == logging.NOTSET:
        root.setLevel(logging.WARNING)
    logging.getLogger("py.warnings").propagate = False
    logging.captureWarnings(True)  # a warning is a log line too, never raw text on stderr
    logging.getLogger("uvicorn.error").propagate = True
    access = logging.getLogger("uvicorn.access")
    if access_log:
        access.propagate = True
    else:
        access.disabled = True


def log_event(event: str, *, level: int = logging.INFO, exc_info: Any = None, **fields: Any) -> None:
    """Write one event line: ``{"time", "level", "event": event, **fields}``."""
    _log.log(level, event, extra={"fields": {"event": event, **fields}}, exc_info=exc_info)
