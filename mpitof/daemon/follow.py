"""``mpitof capture`` through a running daemon: submit the sweep, follow its progress,
print the same summary as a direct capture.

The daemon writes the file (under its data root) exactly as a direct capture would,
and decomposes it in its worker.  This side follows the daemon's event stream
(``GET /v1/events``, :class:`EventWatch`) and reads ``GET /v1/sweeps/{id}`` when
an event concerns its sweep (and once a second regardless); if the stream cannot
be opened or drops, it polls every :data:`POLL_S` instead.
SIGINT/SIGTERM cancel the sweep on the daemon (it finishes the frame in flight and
marks the file ``aborted``) and end with the interrupted exit code.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import threading
import time
import types
from pathlib import Path
from typing import Any

from mpitof.config import Config
from mpitof.console import FrameProgress, print_summary
from mpitof.constants import BASE_FREQUENCY_HZ
from mpitof.daemon.client import DaemonClient
from mpitof.errors import (
    CaptureInterrupted,
    ConfigError,
    DaemonError,
    DeviceError,
    MpitofError,
    SettingError,
    SolverError,
    StorageError,
)

#: Seconds between two polls of the sweep's progress without the event stream.
POLL_S = 0.1
#: Longest wait for an event before the sweep is read anyway, seconds.
EVENT_WAIT_S = 1.0


class EventWatch:
    """Wakes the follower of sweep ``job_id`` when the daemon's event stream mentions it.

    A thread reads ``GET /v1/events`` on the daemon's socket; :meth:`wait` returns
    when an event about the sweep (or the queue) arrived, or after
    :data:`EVENT_WAIT_S`.  Without the stream (an older daemon, or it dropped),
    :meth:`wait` sleeps :data:`POLL_S`, as polling did.

    Parameters
    ----------
    path : Path
        The daemon's socket.
    job_id : int, optional
        The sweep to follow (:meth:`follow` sets it once it is known).
    """

    def __init__(self, path: Path, job_id: int | None = None):
        import httpx

        self.job_id = job_id
        self.alive = False
        self.events = 0
        """Events about the sweep seen so far."""
        self._changed = threading.Event()
        self._ready = threading.Event()
        self._http = httpx.Client(
            transport=httpx.HTTPTransport(uds=str(path)), base_url="http://localhost",
            timeout=httpx.Timeout(5.0, read=None),
        )
        self._thread = threading.Thread(target=self._run, name="mpitof-events", daemon=True)
        self._thread.start()
        self._ready.wait(2.0)

    def _run(self) -> None:
        import httpx

        try:
            with self._http.stream("GET", "/v1/events") as response:
                if response.status_code != 200:
                    return
                kind = None
                for line in response.iter_lines():
                    if line.startswith("event: "):
                        kind = line[7:]
                        if kind == "hello":
                            self.alive = True
                            self._ready.set()
                    elif line.startswith("data: ") and kind in ("sweep", "frame", "decomposition", "queue"):
                        data = json.loads(line[6:])
                        if kind == "queue" or data.get("id", data.get("sweep")) == self.job_id:
                            self.events += 1
                            self._changed.set()
        except (httpx.HTTPError, OSError, ValueError):
            pass
        finally:
            self.alive = False
            self._ready.set()
            self._changed.set()

    def wait(self) -> None:
        """Until the next event about the sweep, at most :data:`EVENT_WAIT_S` (:data:`POLL_S` without the stream)."""
        if not self.alive:
            time.sleep(POLL_S)
            return
        self._changed.wait(EVENT_WAIT_S)
        self._changed.clear()

    def close(self) -> None:
        """Stop reading the stream.  Idempotent."""
        self._http.close()

    def __enter__(self) -> EventWatch:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

_FINAL = ("done", "cancelled", "failed", "interrupted")


def _relative_output(output: str | None, config: Config, data_root: Path) -> str | None:
    """The ``output`` of the plan: ``-o`` (or the configured directory) inside the data root."""
    if output is None:
        directory = Path(config.output.directory).expanduser().resolve()
        if directory == data_root:
            return None
        if directory.is_relative_to(data_root):
            return str(directory.relative_to(data_root)) + "/"
        return None
    path = Path(output).expanduser()
    is_dir = path.is_dir() or str(output).endswith(os.sep)
    resolved = path.resolve()
    if not (resolved == data_root or resolved.is_relative_to(data_root)):
        raise StorageError(
            f"{output}: the capture daemon writes only inside its data root {data_root}; "
            "give -o inside it, or pass --no-daemon"
        )
    relative = "" if resolved == data_root else str(resolved.relative_to(data_root))
    if is_dir:
        return (relative + "/") if relative else None
    return relative


def _plan(args: argparse.Namespace, config: Config, data_root: Path) -> dict[str, Any]:
    plan: dict[str, Any] = {"solve": bool(config.solver.enabled and not args.no_solve)}
    if getattr(args, "calibration", None):
        raise ConfigError(
            "--calibration: the capture daemon applies its own calibration ([solver] calibration in its "
            "config); drop the flag, or pass --no-daemon"
        )
    if args.resume:
        resume = Path(args.resume).expanduser().resolve()
        if not resume.is_relative_to(data_root):
            raise StorageError(
                f"{args.resume}: the capture daemon resumes only files inside its data root {data_root}; "
                "pass --no-daemon to resume it directly"
            )
        plan["resume"] = str(resume.relative_to(data_root))
    else:
        plan["frequencies"] = config.sweep.frequencies
        if config.sweep.auto_exposure:
            plan["auto_exposure"] = True
        else:
            plan["integration_time_us"] = config.sweep.integration_time_us
        output = _relative_output(args.output, config, data_root)
        if output is not None:
            plan["output"] = output
        if config.sweep.roi is not None:
            plan["roi"] = config.sweep.roi
        adaptive = _adaptive_plan(args, config)
        if adaptive is not None:
            plan["adaptive"] = adaptive
    plan["max_components"] = config.solver.max_components
    plan["method"] = config.solver.method
    return plan


def _adaptive_plan(args: argparse.Namespace, config: Config) -> dict[str, Any] | None:
    """The request's ``adaptive`` object for ``--adaptive`` (or ``[adaptive] enabled``), else None."""
    section = getattr(config, "adaptive", None)
    if not (getattr(args, "adaptive", False) or getattr(section, "enabled", False)):
        return None
    fields = {
        "target_depth_std_m": getattr(section, "target_depth_std_m", None),
        "max_frames": getattr(section, "max_frames", None),
        "max_time_s": getattr(section, "max_time_s", None),
    }
    return {key: value for key, value in fields.items() if value is not None}


def capture_through_daemon(args: argparse.Namespace, config: Config, client: DaemonClient) -> int:
    """Run ``mpitof capture`` on the daemon behind ``client``; return the exit code.

    Raises
    ------
    DaemonError
        If the daemon refuses the plan (queue full, bad plan, path outside its data
        root).
    CaptureInterrupted
        On SIGINT/SIGTERM (the sweep is cancelled on the daemon, its file kept
        ``aborted``), or if the daemon stopped during the sweep.
    MpitofError, StorageError, SolverError
        If the sweep or its decomposition failed on the daemon.
    """
    from mpitof.interrupts import stop_on_signals

    with client:
        ping = client.ping()
        data_root = Path(ping["data_root"])
        plan = _plan(args, config, data_root)
        before = client.status()["driver"]
        watch = EventWatch(client.path)
        try:
            job = client.submit(plan)
        except BaseException:
            watch.close()
            raise
        job_id = int(job["id"])
        watch.job_id = job_id
        on_disk = job["runs"][0]["frames_done"] if job["runs"] else 0
        total = len(job["plan"]["frequency_index"]) - on_disk
        print(
            f"mpitof: sweep {job_id} queued on the capture daemon (pid {ping['pid']}, {client.path})",
            file=sys.stderr,
        )
        desc = "resume" if args.resume else "capture"
        with watch:
            with FrameProgress(total, quiet=args.quiet, desc=desc) as progress, stop_on_signals() as stop:
                job, run = _follow(client, job_id, on_disk, progress, stop, watch)
            if run is None or run["state"] != "complete":
                _raise_for(job, run)
            while run["solve"]["state"] in ("pending", "running"):
                watch.wait()
                run = _poll(client, job_id, run)["runs"][-1]
        after = client.status()["driver"]
    from mpitof.capture.reader import load_sweep
    from mpitof.driver.models import Stats

    stats = Stats(**{key: int(after.get(key, 0)) - int(before.get(key, 0)) for key in Stats.model_fields})
    path = Path(run["path"])
    shown = path.relative_to(Path.cwd()) if path.is_relative_to(Path.cwd()) else path
    print_summary(shown, load_sweep(path), run["frames_captured"], float(run["capture_time_s"] or 0.0), stats)
    if run.get("finished_reason"):
        print(f"adaptive: {run['stages']} stages, {run['frames_total']} frames; {run['finished_reason']}")
    solve = run["solve"]
    if solve["state"] == "failed":
        raise SolverError(f"decomposition failed on the daemon: {solve['error']}")
    if solve["state"] == "done":
        if config.solver.calibration is not None:
            print(f"calibration: {config.solver.calibration}")
        for line in solve["summary"]:
            print(line)
    return 0


def _poll(client: DaemonClient, job_id: int, run: dict[str, Any] | None) -> dict[str, Any]:
    try:
        return client.sweep(job_id)
    except DaemonError as exc:
        if exc.status_code is not None:
            raise
        done = f" after {run['frames_done']} of {run['frames_total']} frames" if run else ""
        where = f" ({run['path']})" if run else ""
        raise CaptureInterrupted(
            f"the capture daemon stopped during sweep {job_id}{done}{where}; it resumes or reports the "
            "sweep when it starts again"
        ) from None


def _follow(
    client: DaemonClient, job_id: int, on_disk: int, progress: Any, stop: Any, watch: EventWatch | None = None
) -> tuple[dict[str, Any], dict[str, Any] | None]:
    """Read the sweep at each of its events (or every :data:`POLL_S` without them) until
    it ends, feeding the progress bar; cancel it on a signal."""
    shown = 0
    cancelled = False
    said: set[str] = set()
    run: dict[str, Any] | None = None
    last_status = 0.0
    while True:
        if stop.is_set() and not cancelled:
            cancelled = True
            try:
                client.cancel(job_id)
            except DaemonError as exc:
                if exc.status_code != 409:  # 409: it ended meanwhile
                    raise
        job = _poll(client, job_id, run)
        run = job["runs"][-1] if job["runs"] else None
        if run is not None:
            # An adaptive plan's candidates are not its capture order: show the latest frame.
            plan = [] if job["plan"].get("adaptive") else job["plan"]["frequency_index"]
            while shown < run["frames_done"] - on_disk:
                shown += 1
                progress(types.SimpleNamespace(done=shown, frame=_frame_seen(run, plan, on_disk, shown)))
        if job["state"] in _FINAL:
            return job, run
        if job["state"] in ("queued", "waiting"):
            if run is not None and run.get("error") and run["error"] not in said:  # a device or storage problem
                said.add(run["error"])
                print(f"mpitof: the daemon retries sweep {job_id}: {run['error']}", file=sys.stderr)
            if time.monotonic() - last_status > 2.0:
                last_status = time.monotonic()
                queue = client.status()["queue"]
                if queue["paused"] and queue["pause_reason"] not in said:
                    said.add(queue["pause_reason"])
                    print(
                        f"mpitof: the daemon's queue is paused ({queue['pause_reason']}); waiting for "
                        "mpitof queue --resume (Ctrl-C cancels)",
                        file=sys.stderr,
                    )
        if watch is None:
            time.sleep(POLL_S)
        else:
            watch.wait()


def _frame_seen(run: dict[str, Any], plan: list[int], on_disk: int, done: int) -> Any:
    """What the progress bar shows for the ``done``-th frame of this run: its index from
    the plan (a new sweep captures in plan order), its frequency as read back for the
    latest frame, else nominal."""
    latest = done == run["frames_done"] - on_disk
    if latest or on_disk or done > len(plan):
        return types.SimpleNamespace(frequency_index=run["frequency_index"], frequency_hz=run["frequency_hz"] or 0.0)
    n = plan[done - 1]
    return types.SimpleNamespace(frequency_index=n, frequency_hz=n * BASE_FREQUENCY_HZ)


def _raise_for(job: dict[str, Any], run: dict[str, Any] | None) -> None:
    """Turn a sweep that did not complete into the error a direct capture raises."""
    where = f"; resume with: mpitof capture --resume {run['path']}" if run is not None else ""
    done = f" after {run['frames_done']} of {run['frames_total']} frames" if run is not None else ""
    error = job.get("error") or (run or {}).get("error") or job["state"]
    if job["state"] == "cancelled":
        raise CaptureInterrupted(f"capture interrupted{done}{where}")
    kind = {"device": DeviceError, "plan": SettingError}.get(job.get("failure") or "", MpitofError)
    raise kind(f"capture failed on the daemon{done}: {error}{where}")
