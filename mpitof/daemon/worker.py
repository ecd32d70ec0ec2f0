"""The solver worker: a separate process that decomposes completed sweep files.

The daemon's capture thread never waits for the solver: each completed sweep is
handed to :class:`SolverWorker`, whose process (started with the ``spawn`` method,
so it shares no threads or locks with the daemon) runs
:func:`mpitof.capture.decompose.decompose_file` on it while the next sweep is
captured.  Jobs and results cross the pipe as JSON text, never as pickles.  A job
that fails, or a worker that dies, fails that sweep's decomposition only: the
worker is started again for the next one.
"""

from __future__ import annotations

import importlib
import json
import multiprocessing
import os
import signal
import sys
import threading
import time
import traceback
import warnings
from collections.abc import Callable
from typing import Any

#: Seconds a stopping worker gets before it is killed.
_STOP_GRACE_S = 1.0


class WorkerInterrupted(Exception):
    """The worker was stopped (daemon shutdown) while it decomposed a sweep."""


def _worker_main(conn: Any) -> None:  # pragma: no cover - runs in the child process
    """Entry point of the worker process: answer one JSON job at a time.

    Whatever stops it, it leaves one JSON log line, never a traceback: the daemon's
    stderr is a stream of JSON events.  (A SIGTERM mid-solve can surface as another
    exception than SystemExit, e.g. from a thread pool or an HDF5 clean-up.)
    """
    try:
        _serve(conn)
    except SystemExit:
        raise
    except BaseException as exc:  # noqa: BLE001 - report, then leave with a status
        record = {"level": "warning", "event": "solver_worker_stopped", "error": f"{type(exc).__name__}: {exc}"}
        print(json.dumps(record), file=sys.stderr, flush=True)
        sys.exit(1)


#: The sweep file the worker is decomposing, if any (for :func:`_stop_now`).
_current_path: str | None = None


def _stop_now(_signum: int, _frame: Any) -> None:  # pragma: no cover - runs in the child process
    """SIGTERM: remove this process's temporary copy of the file being rewritten,
    then leave at once with status 143.

    Raising SystemExit here instead could land inside a weakref callback or an
    atexit hook, where Python prints "Exception ignored ..." in plain text on the
    daemon's JSON stderr.  Leaving at once is as safe as a kill -9: the sweep file
    is only ever replaced by an atomic rename, and its lock dies with the process.
    """
    path = _current_path
    if path is not None:
        tmp = f"{path}.tmp-{os.getpid()}"
        try:
            os.unlink(tmp)
        except OSError:
            pass
    os._exit(143)


def _serve(conn: Any) -> None:  # pragma: no cover - runs in the child process
    global _current_path
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C goes to the daemon, which stops us
    signal.signal(signal.SIGTERM, _stop_now)
    from mpitof.capture.decompose import decompose_file
    from mpitof.errors import MpitofError

    importlib.import_module("mpitof.solver")  # the heavy part, before the first job

    while True:
        try:
            text = conn.recv_bytes()
        except (EOFError, OSError):
            return
        job = json.loads(text)
        if job.get("op") == "exit":
            return
        start = time.perf_counter()
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            _current_path = str(job["path"])
            try:
                summary = decompose_file(
                    job["path"],
                    max_components=int(job["max_components"]),
                    method=str(job["method"]),
                    noise_sigma=job.get("noise_sigma"),
                    calibration=job.get("calibration"),
                    harmonics=str(job.get("harmonics", "auto")),
                    amplitudes=str(job.get("amplitudes", "auto")),
                )
                reply: dict[str, Any] = {
                    "ok": True,
                    "summary": summary.lines(),
                    "solve_time_s": summary.solve_time_s,
                }
            except MpitofError as exc:
                reply = {"ok": False, "error": f"{type(exc).__name__}: {exc}"}
            except Exception as exc:  # noqa: BLE001 - a solver bug fails this sweep only
                reply = {
                    "ok": False,
                    "error": f"internal error: {type(exc).__name__}: {exc}",
                    "traceback": traceback.format_exc(),
                }
            _current_path = None
        reply["wall_time_s"] = time.perf_counter() - start
        reply["warnings"] = sorted({f"{w.category.__name__}: {w.message}" for w in caught})[:10]
        conn.send_bytes(json.dumps(reply).encode())


class SolverWorker:
    """One solver process, started on demand and again after it dies.

    Not thread-safe: one thread (the daemon's solver thread) uses it.
    """

    def __init__(self) -> None:
        self._ctx = multiprocessing.get_context("spawn")
        self._proc: Any = None
        self._conn: Any = None

    @property
    def pid(self) -> int | None:
        """Pid of the worker process, if it runs."""
        proc = self._proc  # read once: the solver thread may replace it meanwhile
        try:
            return proc.pid if proc is not None and proc.is_alive() else None
        except ValueError:  # closed by the solver thread just now
            return None

    def start(self) -> None:
        """Start the process if it is not running (it imports the solver at once)."""
        if self._proc is not None and self._proc.is_alive():
            return
        self._discard()
        parent, child = self._ctx.Pipe(duplex=True)
        proc = self._ctx.Process(target=_worker_main, args=(child,), name="mpitof-solver", daemon=True)
        proc.start()
        child.close()
        self._proc, self._conn = proc, parent

    def solve(
        self, job: dict[str, Any], stop: threading.Event, on_sent: Callable[[], None] | None = None
    ) -> dict[str, Any]:
        """Decompose one file and return the worker's reply.

        Parameters
        ----------
        job : dict
            ``path``, ``max_components``, ``method``, ``noise_sigma``, ``calibration``
            (JSON-able values only).
        stop : threading.Event
            When set, the worker is stopped and :class:`WorkerInterrupted` raised.
        on_sent : callable, optional
            Called once the job is in the worker's pipe: from then on the job is
            the worker's (:attr:`pid` is the process that has it).

        Returns
        -------
        dict
            ``ok``; with ``summary`` and ``solve_time_s``, or ``error``; and
            ``wall_time_s`` and ``warnings``.  A worker that died is reported as
            ``ok=False`` with its exit code, and its pid as ``dead_pid``.
        """
        self.start()
        try:
            self._conn.send_bytes(json.dumps(job).encode())
        except OSError as exc:
            self._discard()
            return {"ok": False, "error": f"the solver worker is gone ({exc})", "wall_time_s": 0.0}
        if on_sent is not None:
            on_sent()
        start = time.perf_counter()
        while True:
            if stop.is_set():
                self.stop()
                raise WorkerInterrupted(job["path"])
            try:
                if self._conn.poll(0.1):
                    return json.loads(self._conn.recv_bytes())
            except (EOFError, OSError):
                pass
            if not self._proc.is_alive():
                code, pid = self._proc.exitcode, self._proc.pid
                self._discard()
                return {
                    "ok": False,
                    "error": f"the solver worker died (exit code {code})",
                    "dead_pid": pid,
                    "wall_time_s": time.perf_counter() - start,
                }

    def stop(self) -> None:
        """Stop the process: ask it, then terminate, then kill.  Idempotent."""
        proc = self._proc
        if proc is None:
            return
        if proc.is_alive():
            try:
                self._conn.send_bytes(b'{"op": "exit"}')
            except OSError:
                pass
            proc.join(0.05)
        if proc.is_alive():
            proc.terminate()
            proc.join(_STOP_GRACE_S)
        if proc.is_alive():
            os.kill(proc.pid, signal.SIGKILL)
            proc.join(_STOP_GRACE_S)
        self._discard()

    def _discard(self) -> None:
        if self._conn is not None:
            try:
                self._conn.close()
            except OSError:
                pass
        if self._proc is not None and not self._proc.is_alive():
            self._proc.close()
        self._proc = self._conn = None
