"""What survives a restart: the journal of sweep plans, and a scan of the data root.

The journal is a JSON-lines file, ``<state_directory>/journal.jsonl``: one line per
change of a plan's state (not per frame), each the plan's whole record, appended
and fsynced (by a writer thread that commits every line queued meanwhile with one
fsync).  The last line of each plan wins.  A line torn by a crash is ignored.  A
line ``{"kind": "queue", ...}`` records whether the queue is paused, and why, so
that a pause survives a restart (the last one wins too).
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
import threading
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any

from mpitof.capture.files import replace_synced
from mpitof.daemon.logs import log_event
from mpitof.daemon.security import SWEEP_SUFFIXES
from mpitof.errors import StorageError

#: Most files the start-up scan opens.
MAX_SCANNED_FILES = 20_000
#: ``kind`` of the journal line that records the queue's pause state.
QUEUE_RECORD = "queue"
#: Failed write batches remembered, to answer :meth:`Journal.wait`.
_FAILURES_KEPT = 64


class _Compaction:
    """A queued request to replace the journal by these lines."""

    def __init__(self, lines: list[str]):
        self.lines = lines


class Journal:
    """The append-only, crash-safe journal of plan records.

    Once :meth:`start` ran, appends are written by a thread of their own: a caller
    only queues the line (cheap, so it may hold its own lock), and the thread writes
    every line queued meanwhile with one ``fsync`` (group commit).
    :meth:`wait` blocks until a given append is on disk, for the answers that
    promise durability (an accepted plan).  Before :meth:`start` (and after
    :meth:`close`) appends are written at once.

    Parameters
    ----------
    directory : Path
        Created if missing.

    Raises
    ------
    StorageError
        If the directory cannot be created.
    """

    def __init__(self, directory: Path):
        self.directory = Path(directory)
        self.path = self.directory / "journal.jsonl"
        try:
            self.directory.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise StorageError(f"cannot create state directory {self.directory}: {exc.strerror}") from None
        self._fd: int | None = None
        self._cond = threading.Condition()
        self._pending: list[tuple[int, str | _Compaction]] = []
        self._queued = 0
        self._written = 0
        self._thread: threading.Thread | None = None
        self._stop = False
        self._failures: list[tuple[int, int, str]] = []
        self.lines = 0
        """Lines in the journal (written or queued)."""
        self.queue_record: dict[str, Any] | None = None
        """The last queue record :meth:`load` found (``paused``, ``reason``), or None."""

    def load(self) -> dict[int, dict[str, Any]]:
        """The last record of each plan, by id (empty for a new journal)."""
        records: dict[int, dict[str, Any]] = {}
        self.queue_record = None
        if not self.path.exists():
            return records
        with self.path.open("r", encoding="utf-8", errors="replace") as fh:
            for number, line in enumerate(fh, 1):
                line = line.strip()
                if not line:
                    continue
                try:
                    record = json.loads(line)
                    if record.get("kind") == QUEUE_RECORD:
                        self.queue_record = {"paused": bool(record["paused"]), "reason": record.get("reason")}
                    else:
                        records[int(record["id"])] = record
                except (ValueError, KeyError, TypeError, AttributeError):
                    log_event("journal_line_skipped", path=str(self.path), line=number)
        return records

    def start(self) -> None:
        """Write from now on in a thread of its own."""
        if self._thread is None:
            self._stop = False
            self._thread = threading.Thread(target=self._writer, name="mpitof-journal", daemon=True)
            self._thread.start()

    def append(self, record: dict[str, Any]) -> int:
        """Queue one record (or write it at once without the thread); return its ticket.

        Raises
        ------
        StorageError
            Only without the thread, if the write fails.  The thread logs its
            failures instead (``journal_write_failed``) and carries on.
        """
        line = json.dumps(record, separators=(",", ":"), default=str)
        return self._enqueue(line)

    def compact(self, records: Iterable[dict[str, Any]]) -> int:
        """Replace the journal by ``records``, after everything queued before (atomically:
        a crash keeps the old file); return its ticket."""
        lines = [json.dumps(r, separators=(",", ":"), default=str) for r in records]
        return self._enqueue(_Compaction(lines))

    def wait(self, ticket: int, timeout_s: float = 10.0) -> None:
        """Wait until the append or compaction ``ticket`` is on disk.

        Raises
        ------
        StorageError
            If it could not be written (full disk...), or was not written within
            ``timeout_s`` (a hung file system).
        """
        with self._cond:
            if not self._cond.wait_for(lambda: self._written >= ticket, timeout_s):
                raise StorageError(f"the journal {self.path} was not written within {timeout_s:g} s")
            for first, last, message in self._failures:
                if first <= ticket <= last:
                    raise StorageError(message)

    def close(self) -> None:
        """Write what is queued, stop the thread, close the file.  Idempotent."""
        thread = self._thread
        if thread is not None:
            with self._cond:
                self._stop = True
                self._cond.notify_all()
            thread.join()
            self._thread = None
        self._close_fd()

    # -- writing ---------------------------------------------------------------------

    def _enqueue(self, item: str | _Compaction) -> int:
        with self._cond:
            self._queued += 1
            ticket = self._queued
            self.lines = len(item.lines) if isinstance(item, _Compaction) else self.lines + 1
            if self._thread is None:
                try:
                    self._write([(ticket, item)])
                except StorageError as exc:
                    self._failed(ticket, ticket, str(exc))
                    raise
                finally:
                    self._written = ticket
                return ticket
            self._pending.append((ticket, item))
            self._cond.notify_all()
            return ticket

    def _writer(self) -> None:
        while True:
            with self._cond:
                self._cond.wait_for(lambda: self._pending or self._stop)
                batch, self._pending = self._pending, []
                if not batch and self._stop:
                    return
            failure = None
            try:
                self._write(batch)
            except StorageError as exc:
                failure = str(exc)
                log_event("journal_write_failed", level=40, error=failure, lines=len(batch))
            with self._cond:
                if failure is not None:
                    self._failed(batch[0][0], batch[-1][0], failure)
                self._written = batch[-1][0]
                self._cond.notify_all()

    def _failed(self, first: int, last: int, message: str) -> None:
        """Remember that tickets ``first..last`` were not written (lock held)."""
        self._failures.append((first, last, message))
        del self._failures[:-_FAILURES_KEPT]

    def _write(self, batch: list[tuple[int, str | _Compaction]]) -> None:
        """Write appends (one fsync per run of them) and compactions, in order."""
        lines: list[str] = []
        for _, item in batch:
            if isinstance(item, _Compaction):
                self._append_lines(lines)
                lines = []
                self._replace(item.lines)
            else:
                lines.append(item)
        self._append_lines(lines)

    def _append_lines(self, lines: list[str]) -> None:
        if not lines:
            return
        data = memoryview("".join(line + "\n" for line in lines).encode("utf-8"))
        start = None
        try:
            if self._fd is None:
                self._fd = os.open(self.path, os.O_WRONLY | os.O_APPEND | os.O_CREAT | os.O_CLOEXEC, 0o640)
            start = os.lseek(self._fd, 0, os.SEEK_END)
            while data:
                data = data[os.write(self._fd, data):]
            os.fsync(self._fd)
        except OSError as exc:
            # Cut what part of the batch reached the file: a line answered as lost
            # must not come back at the next start.
            if start is not None and self._fd is not None:
                try:
                    os.ftruncate(self._fd, start)
                except OSError:
                    pass
            raise StorageError(f"cannot write journal {self.path}: {exc.strerror}") from None

    def _close_fd(self) -> None:
        fd, self._fd = self._fd, None
        if fd is not None:
            try:
                os.close(fd)
            except OSError:
                pass

    def _replace(self, lines: list[str]) -> None:
        tmp = self.path.with_name(self.path.name + ".tmp")
        try:
            with tmp.open("w", encoding="utf-8") as fh:
                fh.write("".join(line + "\n" for line in lines))
            self._close_fd()
            replace_synced(tmp, self.path)
        except OSError as exc:
            tmp.unlink(missing_ok=True)
            raise StorageError(f"cannot compact journal {self.path}: {exc.strerror}") from None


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
    from mpitof.capture.lock import pid_alive

    return host == socket.gethostname() and pid != os.getpid() and pid_alive(pid)


def scan_incomplete(root: Path, *, skip: Path | None = None) -> list[tuple[Path, str, int]]:
    """Sweep files under ``root`` that are not complete and that no live process writes.

    Returns
    -------
    list of (path, status, missing)
        ``status`` is ``/entry@status``; ``missing`` counts planned frequencies not
        on disk.  Files that are not mpitof sweeps are left out.
    """
    from mpitof.capture.fileformat import STATUS_COMPLETE
    from mpitof.capture.layout import open_sweep_file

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
        except (StorageError, OSError, KeyError, ValueError) as exc:
            log_event("sweep_file_unreadable", level=30, path=str(path), error=str(exc))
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
