"""Where a sweep is taken: the camera in this process, or the capture daemon.

Both back ends do the same three things, blocking (the detector runs them on a
worker thread of its own):

- :meth:`~SweepBackend.check`: the plan against the board's limits, before anything
  is captured (at staging), raising :class:`~mpitof.errors.SettingError` with the
  board's one-line reason;
- :meth:`~SweepBackend.capture`: one sweep into one new HDF5 file, decomposed once
  complete, until it ends or ``stop`` is set (the file is then kept, ``aborted``);
- and with the sweep's :class:`SweepOutcome`, what the board read back (temperature,
  frequencies, integration time) and the driver's counters.
"""

from __future__ import annotations

import dataclasses
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, Protocol

import h5py
import numpy as np

from mpitof.errors import CaptureInterrupted, ConfigError, DaemonError, SettingError, StorageError

#: The driver counters the detector reports (fields of :class:`mpitof.driver.models.Stats`).
COUNTERS = ("frames", "retries", "crc_errors", "timeouts", "reconnects", "board_resets", "retriggers")


@dataclasses.dataclass(frozen=True)
class SweepSettings:
    """What one sweep of the detector captures.

    Attributes
    ----------
    frequencies : str
        Frequency indices n (f = n f0): a count ``"77"``, a range ``"3:40"`` or a list
        ``"1,2,5,9"``.  For an adaptive sweep, its candidates.
    integration_time_us : float or None
        Integration time per frame, microseconds; None: auto-exposure chooses it
        from a short pre-exposure before each sweep.
    max_components : int
        K, the most paths per pixel of the decomposition.
    solve : bool
        Decompose each complete sweep (``/entry/decomposition``).
    calibration : path or None
        A calibration file (``mpitof calibrate``) applied by the decomposition (direct
        back end; the daemon applies its own configured one).
    method : str
        The decomposition method, ``auto`` or ``omp``.
    adaptive : AdaptiveSettings or None
        Capture adaptively (:mod:`mpitof.capture.adaptive`): ``frequencies`` are the
        candidates, ``integration_time_us`` and ``max_components`` as above.
    roi : str or None
        Read out only this window of the sensor, ``x0:x1,y0:y1`` in sensor pixels,
        half-open (protocol 1.2 boards).  None: the camera's window as it is (direct
        back end), or the daemon's ``[sweep] roi`` (daemon back end).
    """

    frequencies: str = "77"
    integration_time_us: float | None = 47_000.0
    max_components: int = 3
    solve: bool = True
    calibration: Path | None = None
    method: str = "auto"
    adaptive: Any = None
    roi: str | None = None


@dataclasses.dataclass(frozen=True)
class SweepShape:
    """The arrays one sweep file holds: F slots of N buckets of H x W pixels, K paths."""

    frequencies: int
    buckets: int
    height: int
    width: int
    components: int


@dataclasses.dataclass(frozen=True)
class SweepOutcome:
    """One sweep the back end took.

    Attributes
    ----------
    path : Path
        Its HDF5 file (``docs/file-format.md``).
    status : str
        ``/entry@status``: ``complete`` or ``aborted``.
    solved : bool
        Whether ``/entry/decomposition`` is in the file.
    readback : dict
        :meth:`SweepBackend.readback` right after the sweep.
    shapes : dict of str to tuple
        The shape of each array of :data:`ARRAYS` in the file, by its short name.
    first_layer_depth_m : float
        The median depth of the nearest layer across pixels
        (:func:`mpitof.solver.layers.assign_layers`), NaN when unsolved.
    """

    path: Path
    status: str
    solved: bool
    readback: dict[str, Any]
    shapes: dict[str, tuple[int, ...]] = dataclasses.field(default_factory=dict)
    first_layer_depth_m: float = float("nan")


Progress = Callable[[int, int], None]


class SweepBackend(Protocol):
    """What the detector needs from a back end (see the module docstring)."""

    def connect(self) -> None: ...

    def check(self, settings: SweepSettings) -> SweepShape: ...

    def capture(self, settings: SweepSettings, stop: threading.Event, progress: Progress) -> SweepOutcome: ...

    def close(self) -> None: ...


#: The arrays of a sweep file the documents point at: short name, dataset, dtype, units.
ARRAYS = (
    ("raw", "/entry/sweep/raw", "<u2", "counts"),
    ("depth", "/entry/decomposition/depth", "<f4", "m"),
    ("amplitude", "/entry/decomposition/amplitude", "<f4", "counts"),
    ("count", "/entry/decomposition/count", "|u1", ""),
    ("depth_std", "/entry/decomposition/depth_std", "<f4", "m"),
)


def read_outcome(path: Path, counters: dict[str, int]) -> SweepOutcome:
    """What the detector reports of a sweep file, read in one opening: its status,
    the read-back values of its last captured frame, its arrays' shapes and, once
    solved, the first layer's depth."""
    from mpitof.solver.layers import assign_layers

    try:
        with h5py.File(path, "r") as h5:
            status = h5["entry"].attrs.get("status", "")
            sweep = h5["entry/sweep"]
            captured = np.flatnonzero(np.asarray(sweep["captured"][()], dtype=bool))
            last = int(captured[-1]) if captured.size else None

            def at_last(name: str) -> float:
                return float(sweep[name][last]) if last is not None else float("nan")

            readback = {
                "frequency_hz": np.asarray(sweep["frequency_hz"][()], dtype=np.float64),
                "integration_time_us": at_last("integration_time_us"),
                "temperature_c": at_last("temperature_c"),
                **counters,
            }
            shapes = {name: tuple(int(n) for n in h5[dataset].shape) for name, dataset, _, _ in ARRAYS if dataset in h5}
            solved = "entry/decomposition" in h5
            depth = float("nan")
            if solved:
                group = h5["entry/decomposition"]
                layers = assign_layers(group["depth"][()], group["amplitude"][()], group["depth_std"][()])
                depth = float(layers.centre_m[0]) if layers.count else float("nan")
    except (OSError, KeyError) as exc:
        raise StorageError(f"{path}: cannot read the sweep file back: {exc}") from None
    status = status.decode() if isinstance(status, bytes) else str(status)
    return SweepOutcome(Path(path), status, solved, readback, shapes, depth)


def outcome_in_memory(
    path: Path, sweep: Any, decomposition: dict[str, np.ndarray] | None, counters: dict[str, int]
) -> SweepOutcome | None:
    """What :func:`read_outcome` reads from a sweep file, from the complete sweep
    (:class:`mpitof.capture.reader.Sweep`) just captured into it and the arrays its
    decomposition wrote (``decompose_file(record=...)``), without opening the file.

    None when the sweep is not a complete plain one (then read the file back): the
    values are the file's, cast to the dtypes it stores.
    """
    from mpitof.solver.layers import assign_layers

    raw = getattr(sweep, "raw", None)
    if raw is None or not getattr(sweep, "complete", False):
        return None
    frames = int(raw.shape[0])
    if frames == 0 or len(sweep.frequency_hz) != frames:
        return None
    readback = {
        "frequency_hz": np.asarray(sweep.frequency_hz, dtype=np.float64),
        "integration_time_us": float(sweep.integration_time_us[-1]),
        "temperature_c": float(sweep.temperature_c[-1]),
        **counters,
    }
    shapes: dict[str, tuple[int, ...]] = {"raw": tuple(int(n) for n in raw.shape)}
    depth = float("nan")
    solved = decomposition is not None
    if decomposition is not None:
        stored = {name: np.asarray(decomposition[name], dtype=dtype) for name, _, dtype, _ in ARRAYS if name != "raw"}
        shapes.update({name: tuple(int(n) for n in array.shape) for name, array in stored.items()})
        layers = assign_layers(stored["depth"], stored["amplitude"], stored["depth_std"])
        depth = float(layers.centre_m[0]) if layers.count else float("nan")
    return SweepOutcome(Path(path), "complete", solved, readback, shapes, depth)


def _solved(path: Path) -> bool:
    with h5py.File(path, "r") as h5:
        return "entry/decomposition" in h5


class DirectBackend:
    """The camera itself: the emulator or a board on this machine.

    Parameters
    ----------
    url : str
        The device URL (``emulator://small-sheet?width=32&height=24``, ``usb://1209:0001``;
        ``docs/urls.md``).
    directory : path-like
        Where the sweep files go, ``PREFIX-NNNN.h5`` numbered on from the highest there.
    prefix : str
        The files' name before the number.
    """

    def __init__(self, url: str, directory: str | Path, *, prefix: str = "sweep"):
        self.url = url
        self.directory = Path(directory)
        self.prefix = prefix
        self.camera: Any = None
        self._calibration: tuple[Path, Any] | None = None

    def connect(self) -> None:
        """Open the camera (once)."""
        import mpitof

        if self.camera is None:
            self.camera = mpitof.open_camera(self.url)

    def close(self) -> None:
        """Close the camera."""
        if self.camera is not None:
            self.camera.close()
            self.camera = None

    @property
    def board(self) -> Any:
        """The emulated board behind an in-process ``emulator://`` camera.

        Raises
        ------
        ConfigError
            If the camera is another device (a real board, or an emulator behind a
            port): its scene cannot be changed from here.
        """
        self.connect()
        link = getattr(self.camera.transport, "board", None)
        board = getattr(link, "board", link)
        if board is None or not hasattr(board, "set_scene_parameter"):
            raise ConfigError(
                f"{self.url}: only an in-process emulator (emulator://SCENE) has a scene to move; "
                "open the camera with an emulator:// URL"
            )
        return board

    def check(self, settings: SweepSettings) -> SweepShape:
        """The plan against the board's limits (:func:`mpitof.capture.sweep.check_plan`).

        Raises
        ------
        SettingError
            The board's one-line reason.
        ConfigError
            A malformed frequency specification.
        """
        from mpitof.capture.sweep import check_plan

        self.connect()
        info = self.camera.info
        indices = _indices(settings.frequencies, int(info.max_frequency_index))
        if settings.integration_time_us is not None:
            check_plan(self.camera, indices, settings.integration_time_us)
        else:
            check_plan(self.camera, indices, float(info.min_integration_time_us))
        roi = _window(settings.roi) if settings.roi is not None else self.camera.roi
        height, width = (info.height, info.width) if roi is None else (roi[3] - roi[2], roi[1] - roi[0])
        return SweepShape(len(indices), int(self.camera.buckets), int(height), int(width), settings.max_components)

    def next_path(self) -> Path:
        """The next free ``PREFIX-NNNN.h5`` in the directory."""
        self.directory.mkdir(parents=True, exist_ok=True)
        numbers = [0]
        for path in self.directory.glob(f"{self.prefix}-*.h5"):
            tail = path.stem[len(self.prefix) + 1 :]
            if tail.isdigit():
                numbers.append(int(tail))
        return self.directory / f"{self.prefix}-{max(numbers) + 1:04d}.h5"

    def capture(self, settings: SweepSettings, stop: threading.Event, progress: Progress) -> SweepOutcome:
        """One sweep into a new file, decomposed once complete.

        Raises
        ------
        CaptureInterrupted
            When ``stop`` was set: the file keeps its frames and is ``aborted``.
        DeviceError, SettingError, StorageError, SolverError
            As the capture and the decomposition raise them.
        """
        from mpitof.capture.decompose import decompose_file
        from mpitof.capture.sweep import run_sweep

        self.connect()
        path = self.next_path()

        def report(state: Any) -> None:
            progress(int(state.done), int(state.total))

        calibration = self._load_calibration(settings.calibration)
        indices = _indices(settings.frequencies, int(self.camera.info.max_frequency_index))
        if settings.roi is not None and self.camera.roi != _window(settings.roi):
            self.camera.set_roi(_window(settings.roi))
        sweep: Any = None
        if settings.adaptive is not None:
            adaptive = dataclasses.replace(
                settings.adaptive,
                candidates=tuple(indices),
                max_components=settings.max_components,
                integration_time_us=settings.integration_time_us,
                auto_exposure=settings.integration_time_us is None,
            )
            self.camera.adaptive_sweep(adaptive, path=path, stop=stop, progress=report, calibration=calibration)
        elif settings.integration_time_us is None:
            sweep = self.camera.sweep(indices, "auto", path=path, stop=stop, progress=report)
        else:
            sweep = run_sweep(self.camera, indices, settings.integration_time_us, path=path, stop=stop, progress=report)
        record: dict[str, np.ndarray] | None = None
        if settings.solve and not (settings.adaptive is not None and _solved(path)):
            record = {}
            decompose_file(
                path, max_components=settings.max_components, method=settings.method, calibration=calibration,
                record=record,
            )
        # A plain sweep's values are in memory: the file is read back only for an adaptive one.
        outcome = None if sweep is None else outcome_in_memory(path, sweep, record, self._counters())
        return outcome if outcome is not None else read_outcome(path, self._counters())

    def _counters(self) -> dict[str, int]:
        stats = self.camera.stats
        return {name: int(getattr(stats, name)) for name in COUNTERS}

    def _load_calibration(self, path: Path | None) -> Any:
        if path is None:
            return None
        if self._calibration is None or self._calibration[0] != Path(path):
            from mpitof.calibration import load_calibration

            self._calibration = (Path(path), load_calibration(path))
        return self._calibration[1]


class _Limits:
    """The board's limits as the daemon reports them, in the shape check_plan reads."""

    def __init__(self, device: dict[str, Any]):
        self.info = self
        self.max_frequency_index = int(device.get("max_frequency_index") or 77)
        self.min_integration_time_us = float(device.get("min_integration_time_us") or 1.0)
        self.max_integration_time_us = float(device.get("max_integration_time_us") or 1e9)


#: Plan states after which a daemon sweep will not change any more.
_FINISHED = ("done", "cancelled", "failed", "interrupted")
#: Decomposition states after which the file will not change any more.
_SOLVED = ("off", "skipped", "done", "failed", "interrupted")


class DaemonBackend:
    """The capture daemon over its Unix socket: the daemon owns the board, writes the
    file and decomposes it; this is one more client of its queue.

    Parameters
    ----------
    socket : path-like
        The daemon's socket (``mpitof status`` says where).
    output : str
        Directory for the sweep files, relative to the daemon's data root, ending in
        ``/`` (auto-numbered files there).
    poll_s : float
        Seconds between two looks at the sweep's state.
    timeout_s : float
        Timeout of one request to the daemon.
    """

    def __init__(self, socket: str | Path, *, output: str = "bluesky/", poll_s: float = 0.02, timeout_s: float = 10.0):
        self.socket = Path(socket)
        self.output = output if output.endswith("/") else output + "/"
        self.poll_s = poll_s
        self.timeout_s = timeout_s
        self.client: Any = None

    def connect(self) -> None:
        """Open the client and check that the daemon answers."""
        from mpitof.daemon.client import DaemonClient

        if self.client is None:
            self.client = DaemonClient(self.socket, timeout_s=self.timeout_s)
            self.client.ping()

    def close(self) -> None:
        """Close the client."""
        if self.client is not None:
            self.client.close()
            self.client = None

    def check(self, settings: SweepSettings) -> SweepShape:
        """The plan against the limits of the board the daemon owns.

        Raises
        ------
        SettingError
            The board's one-line reason.
        DaemonError
            If the daemon cannot be reached or has no board open.
        """
        from mpitof.capture.sweep import check_plan

        if settings.adaptive is not None:
            raise SettingError("the daemon back end takes plain sweeps; use the direct back end for adaptive ones")
        self.connect()
        status = self.client.status()
        device = status.get("device") or {}
        if not device.get("connected"):
            raise DaemonError(f"the daemon has no board open: {device.get('error') or 'not connected'}")
        limits = _Limits(device)
        indices = _indices(settings.frequencies, limits.max_frequency_index)
        check_plan(limits, indices, settings.integration_time_us or limits.min_integration_time_us)
        width = int(device.get("width") or 0)
        height = int(device.get("height") or 0)
        # The plan's window, else the one the daemon gives a plan without its own ([sweep] roi).
        roi = _window(settings.roi) if settings.roi is not None else device.get("roi")
        if roi is not None:
            x0, x1, y0, y1 = (int(n) for n in roi)
            if width and height and not (x1 <= width and y1 <= height):
                raise SettingError(
                    f"roi {settings.roi or roi} is outside the {width}x{height} sensor; x1 <= {width}, y1 <= {height}"
                )
            width, height = x1 - x0, y1 - y0
        return SweepShape(len(indices), 4, height, width, settings.max_components)

    def capture(self, settings: SweepSettings, stop: threading.Event, progress: Progress) -> SweepOutcome:
        """Queue one sweep, wait for its file and its decomposition.

        Raises
        ------
        CaptureInterrupted
            When ``stop`` was set: the plan is cancelled, its file kept (``aborted``).
        DaemonError
            If the daemon refuses the plan, or the sweep fails.
        """
        self.connect()
        plan: dict[str, Any] = {
            "frequencies": settings.frequencies,
            "output": self.output,
            "solve": settings.solve,
            "max_components": settings.max_components,
            "method": settings.method,
            "label": "bluesky",
        }
        if settings.integration_time_us is None:
            plan["auto_exposure"] = True
        else:
            plan["integration_time_us"] = float(settings.integration_time_us)
        if settings.roi is not None:
            plan["roi"] = settings.roi
        sweep_id = int(self.client.submit(plan)["id"])
        cancelled = False
        while True:
            info = self.client.sweep(sweep_id)
            runs = info.get("runs") or []
            run = runs[0] if runs else None
            if run is not None:
                progress(int(run["frames_done"]), int(run["frames_total"]))
            if stop.is_set() and not cancelled and info["state"] not in _FINISHED:
                self.client.cancel(sweep_id)
                cancelled = True
            if info["state"] in _FINISHED and (run is None or run["solve"]["state"] in _SOLVED):
                break
            time.sleep(self.poll_s)
        if run is None:
            if cancelled:
                raise CaptureInterrupted(f"daemon sweep {sweep_id} cancelled before it started")
            raise DaemonError(f"daemon sweep {sweep_id} {info['state']} without a file: {info.get('error')}")
        path = Path(run["path"])
        if info["state"] != "done" or run["state"] != "complete":
            if cancelled or info["state"] == "cancelled":
                raise CaptureInterrupted(
                    f"daemon sweep {sweep_id} cancelled after {run['frames_done']} of {run['frames_total']} "
                    f"frames; its file {path} is kept"
                )
            raise DaemonError(f"daemon sweep {sweep_id} {info['state']}: {info.get('error') or run.get('error')}")
        if run["solve"]["state"] == "failed":
            raise DaemonError(f"daemon sweep {sweep_id}: the decomposition failed: {run['solve'].get('error')}")
        # The driver's counters are the daemon's, summed over its camera sessions (mpitof status).
        driver = dict(self.client.status().get("driver") or {})
        return read_outcome(path, {name: int(driver.get(name, 0)) for name in COUNTERS})


def _window(spec: str) -> tuple[int, int, int, int]:
    from mpitof.config import parse_roi

    return parse_roi(str(spec))


def _indices(spec: str, top: int) -> list[int]:
    from mpitof.config import parse_frequencies

    return [int(n) for n in parse_frequencies(str(spec), max_index=top)]
