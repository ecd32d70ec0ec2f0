"""What survives a restart: the journal of sweep plans, and a scan of the data root.

The journal is a JSON-lines file, ``<state_directory>/journal.jsonl``: one line per
change of a plan's state (not per frame), each the plan's whole record, appended
and fsynced.  The last line of each plan wins.  A line torn by a crash is ignored.
At start-up the journal is compacted (rewritten atomically with the last record of
each plan still kept), and again whenever it has grown well past that.

The scan finds sweep files under the data root whose status is not ``complete``, so
that a file the journal does not know of (its plan was forgotten, or another program
wrote it) is still reported.
"""

from __future__ import annotations

import json
import os
import re
import socket
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any

from mpitof.daemon.logs import log_event
from mpitof.daemon.security import SWEEP_SUFFIXES
from mpitof.errors import StorageError

#: Most files the start-up scan opens.
MAX_SCANNED_FILES = 20_000


class Journal:
    """The append-only, crash-safe journal of plan records.

    Parameters
    ----------
    directory : Path
        Created if missing.

    Raises
    ------
    StorageError
        If the directory or the journal cannot be created.
    """

    def __init__(self, directory: Path):
        self.directory = Path(directory)
        self.path = self.directory / "journal.jsonl"
        try:
            self.directory.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise StorageError(f"cannot create state directory {self.directory}: {exc.strerror}") from None
        self._fh: Any = None
        self.lines = 0

    def load(self) -> dict[int, dict[str, Any]]:
        """The last record of each plan, by id (empty for a new journal)."""
        records: dict[int, dict[str, Any]] = {}
        if not self.path.exists():
            return records
        with self.path.open("r", encoding="utf-8", errors="replace") as fh:
            for number, line in enumerate(fh, 1):
                line = line.strip()
                if not line:
                    continue
                try:
                    record = json.loads(line)
                    records[int(record["id"])] = record
                except (ValueError, KeyError, TypeError):
                    log_event("journal_line_skipped", path=str(self.path), line=number)
        return records

    def append(self, record: dict[str, Any]) -> None:
        """Append one record and make it durable.

        Raises
        ------
        StorageError
            If the write fails (the caller keeps running on its memory).
        """
        try:
            if self._fh is None:
                self._fh = self.path.open("a", encoding="utf-8")
            self._fh.write(json.dumps(record, separators=(",", ":"), default=str) + "\n")
            self._fh.flush()
            os.fsync(self._fh.fileno())
        except OSError as exc:
            raise StorageError(f"cannot write journal {self.path}: {exc.strerror}") from None
        self.lines += 1

    def compact(self, records: Iterable[dict[str, Any]]) -> None:
        """Replace the journal by ``records`` (atomically: a crash keeps the old one)."""
        tmp = self.path.with_name(self.path.name + ".tmp")
        items = list(records)
        try:
            with tmp.open("w", encoding="utf-8") as fh:
                for record in items:
                    fh.write(json.dumps(record, separators=(",", ":"), default=str) + "\n")
                fh.flush()
                os.fsync(fh.fileno())
            if self._fh is not None:
                self._fh.close()
                self._fh = None
            os.replace(tmp, self.path)
            dir_fd = os.open(self.directory, os.O_RDONLY)
            try:
                os.fsync(dir_fd)
            finally:
                os.close(dir_fd)
        except OSError as exc:
            tmp.unlink(missing_ok=True)
            raise StorageError(f"cannot compact journal {self.path}: {exc.strerror}") from None
        self.lines = len(items)

    def close(self) -> None:
        """Close the file.  Idempotent."""
        if self._fh is not None:
            self._fh.close()
            self._fh = None


def _sweep_files(root: Path, skip: Path | None) -> Iterator[Path]:
    count = 0
    for dirpath, dirnames, filenames in os.walk(root, followlinks=False):
        here = Path(dirpath)
        dirnames[:] = sorted(d for d in dirnames if not d.startswith(".") and (skip is None or here / d != skip))
        for name in sorted(filenames):
            if name.lower().endswith(SWEEP_SUFFIXES):
                yield here / name
                count += 1
                if count >= MAX_SCANNED_FILES:
                    log_event("scan_truncated", root=str(root), files=count)
                    return


def _writer_alive(pid: int, host: str) -> bool:
    if host != socket.gethostname() or pid <= 0 or pid == os.getpid():
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def scan_incomplete(root: Path, *, skip: Path | None = None) -> list[tuple[Path, str, int]]:
    """Sweep files under ``root`` that are not complete and that no live process writes.

    Returns
    -------
    list of (path, status, missing)
        ``status`` is ``/entry@status``; ``missing`` counts planned frequencies not
        on disk.  Files that are not mpitof sweeps are left out.
    """
    from mpitof.capture.store import STATUS_COMPLETE, open_sweep_file

    found = []
    for path in _sweep_files(Path(root), skip):
        if ".tmp-" in path.name:
            continue
        try:
            with open_sweep_file(path) as h5:
                entry = h5["entry"]
                status = entry.attrs.get("status", "")
                status = status.decode() if isinstance(status, bytes) else str(status)
                if status == STATUS_COMPLETE:
                    continue
                pid = int(entry.attrs.get("writer_pid", 0))
                host = entry.attrs.get("writer_host", "")
                host = host.decode() if isinstance(host, bytes) else str(host)
                captured = h5["entry/sweep/captured"][...]
                missing = int((captured == 0).sum())
        except (StorageError, OSError, KeyError, ValueError):
            continue
        if _writer_alive(pid, host):
            continue
        found.append((path, status, missing))
    return found


_TEMPORARY = re.compile(r"\.tmp-(?:detach-)?(\d+)$")


def remove_stale_temporaries(root: Path, *, skip: Path | None = None) -> list[Path]:
    """Delete the temporary copies (``<sweep>.tmp-<pid>``) that a process killed while
    it rewrote a sweep file left behind, when that process is gone.

    The originals are intact (a rewrite replaces them only by an atomic rename).

    Returns
    -------
    list of Path
        The files removed.
    """
    removed = []
    host = socket.gethostname()
    for dirpath, dirnames, filenames in os.walk(root, followlinks=False):
        here = Path(dirpath)
        dirnames[:] = [d for d in dirnames if not d.startswith(".") and (skip is None or here / d != skip)]
        for name in filenames:
            found = _TEMPORARY.search(name)
            if found is None or not name[: found.start()].lower().endswith(SWEEP_SUFFIXES):
                continue
            pid = int(found.group(1))
            if pid == os.getpid() or _writer_alive(pid, host):
                continue
            try:
                (here / name).unlink()
            except OSError:
                continue
            removed.append(here / name)
    return removed
