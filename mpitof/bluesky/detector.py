"""The camera as an ophyd-async :class:`~ophyd_async.core.StandardDetector`.

In ophyd-async 0.22 a detector is built from logics:

- :class:`SweepController` (acquire and trigger logic): stage checks the plan
  against the board and fails with the board's one-line reason; each trigger
  captures one sweep into one new HDF5 file on a worker thread and decomposes it;
  unstage, a pause or an abort stops the sweep in flight at the next frame, and
  the file is kept, marked ``aborted``;
- :class:`SweepWriter` (data logic): one StreamResource per file and per array
  (``raw``, ``depth``, ``amplitude``, ``count``, ``depth_std``), each with one
  StreamDatum, so the event's data is read straight from the sweep file;
- :class:`LayerReading` (data logic): the first layer's median depth in the event
  itself (``assign_layers``: the scene's nearest surface across pixels), for a
  live table or plot.

:meth:`TofDetector.read_configuration` returns the settings (frequencies,
integration time, K) and what the board read back (temperature, frequencies,
integration time) and the driver's counters.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import logging
import threading
from collections.abc import AsyncIterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from bluesky.protocols import Reading, StreamAsset
from bluesky.utils import Msg
from event_model import ComposeStreamResource, DataKey
from ophyd_async.core import (
    Array1D,
    AsyncStatus,
    DetectorAcquireLogic,
    DetectorDataLogic,
    DetectorTriggerLogic,
    Device,
    ReadableDataProvider,
    StandardDetector,
    StreamableDataProvider,
    TriggerInfo,
    soft_signal_r_and_setter,
    soft_signal_rw,
)

from mpitof.bluesky.backends import ARRAYS, COUNTERS, SweepBackend, SweepOutcome, SweepSettings, SweepShape
from mpitof.errors import CaptureInterrupted

#: Seconds a sweep may take beyond its frames' exposure before a trigger times out.
SWEEP_MARGIN_S = 600.0

log = logging.getLogger("mpitof.bluesky")


class Counters(Device):
    """The driver's counters (:class:`mpitof.driver.models.Stats`), one signal each."""

    def __init__(self, name: str = ""):
        self._setters = {}
        for counter in COUNTERS:
            signal, setter = soft_signal_r_and_setter(int, 0)
            setattr(self, counter, signal)
            self._setters[counter] = setter
        super().__init__(name=name)

    def update(self, values: dict[str, Any]) -> None:
        """Set every counter that ``values`` holds."""
        for counter, setter in self._setters.items():
            if counter in values:
                setter(int(values[counter]))


class SweepTrigger(DetectorTriggerLogic):
    """Arms the sweeps: the trigger logic of :class:`TofDetector` (internal triggers only)."""

    def __init__(self, controller: SweepController):
        self.controller = controller

    async def prepare_internal(self, num: int, livetime: float, deadtime: float) -> None:
        """Plan ``num`` sweeps; a livetime (seconds) sets the integration time."""
        await self.controller.arm(num, livetime)

    async def default_trigger_info(self) -> TriggerInfo:
        return TriggerInfo()


class SweepController(DetectorAcquireLogic):
    """Checks, starts and stops sweeps on a back end: the acquire logic of :class:`TofDetector`."""

    def __init__(self, detector: TofDetector):
        self.detector = detector
        self.backend: SweepBackend = detector.backend
        self.outcomes: list[SweepOutcome] = []
        self.shape: SweepShape | None = None
        self.stop_event = threading.Event()
        self.task: asyncio.Task[None] | None = None
        self._sweeps = 1
        #: Why the last sweep stopped in flight (a pause, an abort or unstage): how many
        #: frames it kept and where its file is; None while no sweep was stopped.
        self.interrupted: str | None = None
        #: Frames captured by this detector's sweeps so far (updated by the capture thread).
        self.frames_captured = 0
        self._executor = concurrent.futures.ThreadPoolExecutor(max_workers=1, thread_name_prefix="mpitof-sweep")
        self.sweeps_written, self._set_written = soft_signal_r_and_setter(int, 0)

    async def _run(self, function: Any, *args: Any) -> Any:
        return await asyncio.get_running_loop().run_in_executor(self._executor, function, *args)

    async def arm(self, num: int, livetime: float) -> None:
        """Plan ``num`` sweeps; a livetime (seconds) sets the integration time."""
        if livetime > 0:
            await self.detector.integration_time_us.set(livetime * 1e6)
        self._sweeps = num
        self.shape = await self._run(self.backend.check, await self.detector.settings())

    async def ensure_ready(self) -> None:
        """Stage: connect, stop anything in flight, check the plan against the board."""
        await self.ensure_stopped()
        self.interrupted = None
        await self._run(self.backend.connect)
        self.shape = await self._run(self.backend.check, await self.detector.settings())

    async def start_acquiring(self) -> None:
        self.stop_event.clear()
        settings = await self.detector.settings()
        self.task = asyncio.get_running_loop().create_task(self._sweep_loop(settings, self._sweeps))

    async def _sweep_loop(self, settings: SweepSettings, sweeps: int) -> None:
        loop = asyncio.get_running_loop()
        set_progress = self.detector._set_frames_done

        base = self.frames_captured

        def progress(done: int, total: int) -> None:
            self.frames_captured = base + done
            loop.call_soon_threadsafe(set_progress, done)

        for _ in range(sweeps):
            base = self.frames_captured
            outcome = await self._run(self.backend.capture, settings, self.stop_event, progress)
            self.outcomes.append(outcome)
            self.detector._update_readback(outcome.readback)
            self._set_written(len(self.outcomes))

    async def wait_for_idle(self) -> None:
        if self.task is not None:
            await self.task

    async def ensure_stopped(self) -> None:
        """Stop the sweep in flight at its next frame (its file is kept, ``aborted``)."""
        task, self.task = self.task, None
        if task is None:
            return
        self.stop_event.set()
        try:
            await asyncio.shield(task)
        except CaptureInterrupted as exc:
            # The RunEngine's stop document cannot carry this (its reason is the one
            # RE.abort(reason) was given), so it is logged, and kept here.
            self.interrupted = str(exc)
            log.warning("%s: sweep stopped: %s", self.detector.name, exc)
        except asyncio.CancelledError:
            pass
        except Exception:  # noqa: BLE001 - the trigger that ran it has reported it
            pass


class SweepFiles(StreamableDataProvider):
    """StreamResource and StreamDatum documents of the sweeps' files.

    Each sweep is one file, so each gets one StreamResource per array (its ``uri``
    the file, ``parameters.dataset`` the array's path in it) and one StreamDatum
    covering index 0..1 of it: the event's value is the whole dataset, with a
    leading axis of one collection.
    """

    def __init__(self, name: str, controller: SweepController):
        self.name = name
        self.controller = controller
        self.collections_written_signal = controller.sweeps_written
        self.last_emitted = len(controller.outcomes)

    async def make_datakeys(self, collections_per_event: int) -> dict[str, DataKey]:
        shapes = _shapes(self.controller)
        keys: dict[str, DataKey] = {}
        for suffix, dataset, dtype, units in ARRAYS:
            if suffix != "raw" and not self.controller.detector.solve:
                continue
            keys[f"{self.name}-{suffix}"] = DataKey(
                source=f"mpitof:{dataset}",
                shape=[collections_per_event, *shapes[suffix]],
                dtype="array",
                dtype_numpy=dtype,
                external="STREAM:",
                units=units,
            )
        return keys

    async def make_stream_docs(self, collections_written: int, collections_per_event: int) -> AsyncIterator[StreamAsset]:
        outcomes = self.controller.outcomes[self.last_emitted : collections_written]
        self.last_emitted = max(self.last_emitted, collections_written)
        for outcome in outcomes:
            shapes = outcome.shapes
            for suffix, dataset, _dtype, _units in ARRAYS:
                if suffix != "raw" and not outcome.solved:
                    continue
                bundle = ComposeStreamResource()(
                    mimetype="application/x-hdf5",
                    uri=Path(outcome.path).resolve().as_uri(),
                    data_key=f"{self.name}-{suffix}",
                    parameters={"dataset": dataset, "chunk_shape": [1, *shapes[suffix]]},
                    uid=None,
                    validate=True,
                )
                yield "stream_resource", bundle.stream_resource_doc
                yield "stream_datum", bundle.compose_stream_datum({"start": 0, "stop": 1})


class SweepWriter(DetectorDataLogic):
    """The data logic that points the documents at the sweep files."""

    def __init__(self, controller: SweepController):
        self.controller = controller

    async def prepare_unbounded(self, datakey_name: str) -> StreamableDataProvider:
        return SweepFiles(datakey_name, self.controller)


class _LayerProvider(ReadableDataProvider):
    def __init__(self, name: str, controller: SweepController):
        self.key = f"{name}-{LayerReading.suffix}"
        self.controller = controller

    async def make_datakeys(self) -> dict[str, DataKey]:
        return {self.key: DataKey(source="mpitof:assign_layers", shape=[], dtype="number", units="m", precision=4)}

    async def make_readings(self) -> dict[str, Reading[float]]:
        import time

        outcomes = self.controller.outcomes
        value = outcomes[-1].first_layer_depth_m if outcomes else float("nan")
        return {self.key: {"value": value, "timestamp": time.time()}}


class LayerReading(DetectorDataLogic):
    """The median depth of the first layer (the nearest surface across pixels) in each event."""

    suffix = "first_layer_depth_m"

    def __init__(self, controller: SweepController):
        self.controller = controller

    async def prepare_single(self, datakey_name: str) -> ReadableDataProvider:
        return _LayerProvider(datakey_name, self.controller)

    def get_hinted_fields(self, datakey_name: str) -> Sequence[str]:
        return [f"{datakey_name}-{self.suffix}"]


def first_layer_depth(path: str | Path) -> float:
    """The median depth of the nearest layer of a solved sweep file, metres (NaN if none).

    The layers are the scene's surfaces across pixels
    (:func:`mpitof.solver.layers.assign_layers`), not each pixel's nearest path.
    """
    import h5py

    from mpitof.solver.layers import assign_layers

    with h5py.File(path, "r") as h5:
        group = h5["entry/decomposition"]
        layers = assign_layers(group["depth"][()], group["amplitude"][()], group["depth_std"][()])
    return float(layers.centre_m[0]) if layers.count else float("nan")


def _shapes(controller: SweepController) -> dict[str, tuple[int, ...]]:
    """The arrays' shapes: the last sweep's file when there is one, else the plan's."""
    if controller.outcomes:
        shapes = controller.outcomes[-1].shapes
        if len(shapes) == len(ARRAYS) or not controller.detector.solve:
            return shapes
    shape = controller.shape
    if shape is None:
        raise RuntimeError("the detector is not staged")
    k, h, w = shape.components, shape.height, shape.width
    return {
        "raw": (shape.frequencies, shape.buckets, h, w),
        "depth": (k, h, w),
        "amplitude": (k, h, w),
        "count": (h, w),
        "depth_std": (k, h, w),
    }


class TofDetector(StandardDetector):
    """The multi-frequency time-of-flight camera in Bluesky plans.

    Each trigger captures one sweep into one new HDF5 file (``docs/file-format.md``)
    and decomposes it; the event's ``NAME-raw``, ``NAME-depth``, ``NAME-amplitude``,
    ``NAME-count`` and ``NAME-depth_std`` point into that file (StreamResource and
    StreamDatum documents), ``NAME-first_layer_depth_m`` is a number in the event.

    Parameters
    ----------
    backend : DirectBackend or DaemonBackend
        Where the sweeps are taken (:mod:`mpitof.bluesky.backends`).
    settings : SweepSettings, optional
        The initial settings; ``frequencies``, ``integration_time_us`` and
        ``max_components`` are signals a plan can set (``bps.mv(tof.integration_time_us,
        2000)``), an integration time of 0 meaning auto-exposure.
    name : str
        The device name (the prefix of every data key).
    """

    def __init__(self, backend: SweepBackend, settings: SweepSettings | None = None, *, name: str = "tof"):
        settings = settings or SweepSettings()
        self.backend = backend
        #: Seconds a sweep may take beyond its frames' exposure before its trigger times out.
        self.timeout_margin_s = SWEEP_MARGIN_S
        self.solve = settings.solve
        self._fixed = settings
        self.frequencies = soft_signal_rw(str, settings.frequencies)
        self.integration_time_us = soft_signal_rw(float, settings.integration_time_us or 0.0, units="us")
        self.max_components = soft_signal_rw(int, settings.max_components)
        self.temperature_c, self._set_temperature = soft_signal_r_and_setter(float, float("nan"), units="degC")
        self.frequency_hz, self._set_frequency_hz = soft_signal_r_and_setter(
            Array1D[np.float64], np.zeros(0, dtype=np.float64), units="Hz"
        )
        self.readback_integration_time_us, self._set_readback_time = soft_signal_r_and_setter(
            float, float("nan"), units="us"
        )
        self.frames_done, self._set_frames_done = soft_signal_r_and_setter(int, 0)
        self.counters = Counters()
        self.controller = SweepController(self)
        self.add_detector_logics(
            SweepTrigger(self.controller), self.controller, SweepWriter(self.controller), LayerReading(self.controller))
        self.add_config_signals(
            self.frequencies,
            self.integration_time_us,
            self.max_components,
            self.temperature_c,
            self.frequency_hz,
            self.readback_integration_time_us,
            *(getattr(self.counters, counter) for counter in COUNTERS),
        )
        super().__init__(name=name)

    async def settings(self) -> SweepSettings:
        """The settings the next sweep uses (the signals' values)."""
        time_us = await self.integration_time_us.get_value()
        return SweepSettings(
            frequencies=await self.frequencies.get_value(),
            integration_time_us=float(time_us) if time_us > 0 else None,
            max_components=int(await self.max_components.get_value()),
            solve=self.solve,
            calibration=self._fixed.calibration,
            method=self._fixed.method,
            adaptive=self._fixed.adaptive,
            roi=self._fixed.roi,
        )

    @property
    def outcomes(self) -> list[SweepOutcome]:
        """Every sweep this detector took, oldest first."""
        return self.controller.outcomes

    def _update_readback(self, values: dict[str, Any]) -> None:
        if "temperature_c" in values:
            self._set_temperature(float(values["temperature_c"]))
        if "frequency_hz" in values:
            self._set_frequency_hz(np.asarray(values["frequency_hz"], dtype=np.float64))
        if "integration_time_us" in values:
            self._set_readback_time(float(values["integration_time_us"]))
        self.counters.update(values)

    async def _sweep_timeout_s(self) -> float:
        settings = await self.settings()
        frames = len(_frequency_list(settings.frequencies))
        return frames * (settings.integration_time_us or 1e6) * 1e-6 + self.timeout_margin_s

    @AsyncStatus.wrap
    async def stage(self) -> None:
        """As :meth:`StandardDetector.stage` (which checks the plan against the board),
        then prepared for one sweep per trigger, so that a step plan needs no prepare."""
        await super().stage()
        timeout = await self._sweep_timeout_s()
        # Both timeouts given: TriggerInfo's own defaults need pydantic >= 2.10.
        await self.prepare(TriggerInfo(exposure_timeout=timeout, collection_timeout=timeout))

    @AsyncStatus.wrap
    async def prepare(self, value: TriggerInfo) -> None:
        """As :meth:`StandardDetector.prepare`, with timeouts long enough for a sweep
        (its frames' exposure plus ``timeout_margin_s``) unless the plan gave longer."""
        need = await self._sweep_timeout_s()
        update = {
            key: need for key in ("exposure_timeout", "collection_timeout") if getattr(value, key) < need
        }
        await super().prepare(value.model_copy(update=update) if update else value)

    async def _wait_for_index(self, *args: Any, **kwargs: Any) -> AsyncIterator[Any]:
        # The base class waits for the sweep counter only: a sweep that fails must
        # end the wait at once, with its error, not at the timeout.
        updates = super()._wait_for_index(*args, **kwargs).__aiter__()
        task = self.controller.task
        following: asyncio.Future[Any] | None = None
        while True:
            if following is None:
                following = asyncio.ensure_future(updates.__anext__())
            waits: set[asyncio.Future[Any]] = {following}
            if task is not None and not task.done():
                waits.add(task)
            await asyncio.wait(waits, return_when=asyncio.FIRST_COMPLETED)
            if task is not None and task.done() and not task.cancelled() and task.exception() is not None:
                following.cancel()
                if self.controller.stop_event.is_set() and isinstance(task.exception(), CaptureInterrupted):
                    # Stopped on purpose (the RunEngine paused, aborted or stopped the plan):
                    # the file is kept, aborted; a resumed plan takes the sweep again.
                    return
                raise task.exception()  # type: ignore[misc]
            if following.done():
                done, following = following, None
                try:
                    update = done.result()
                except StopAsyncIteration:
                    return
                yield update

    async def pause(self) -> None:
        """The RunEngine pauses: stop the sweep in flight (its file is kept, ``aborted``);
        on resume the plan takes it again from its last checkpoint."""
        await self.controller.ensure_stopped()

    async def resume(self) -> None:
        """The RunEngine resumes (the next trigger starts a new sweep)."""
        self.controller.stop_event.clear()


def _frequency_list(spec: str) -> list[int]:
    from mpitof.config import parse_frequencies
    from mpitof.constants import MAX_FREQUENCY_INDEX

    try:
        return [int(n) for n in parse_frequencies(str(spec), max_index=MAX_FREQUENCY_INDEX)]
    except Exception:  # noqa: BLE001 - check() reports a bad specification at staging
        return [0]


def abort_reason_wrapper(plan: Any, detectors: Sequence[TofDetector]) -> Any:
    """Run ``plan`` so that an aborted run's stop document says what became of the sweeps.

    When a plan is aborted (``RE.abort()``), bluesky closes its run with an empty
    ``reason``.  Wrapped, the close first stops the detectors' sweeps in flight
    (the RunEngine would do so only later, at unstage) and its ``reason`` becomes,
    for each detector that stopped one, ``"NAME: sweep stopped: capture interrupted
    after 2 of 9 frames; resume with: mpitof capture --resume FILE"``: the file is
    kept, marked ``aborted``.  A reason the plan gave itself is left alone.

    Parameters
    ----------
    plan : generator
        A Bluesky plan (``bp.count([tof], num=3)``).
    detectors : sequence of TofDetector
        The detectors whose sweeps the reason reports.

    Returns
    -------
    generator
        The plan, wrapped (``RE(abort_reason_wrapper(bp.count([tof]), [tof]))``).
    """
    from bluesky.preprocessors import plan_mutator

    def stop_then_close(msg: Msg) -> Any:
        yield Msg("wait_for", None, [detector.controller.ensure_stopped for detector in detectors])
        stopped = [f"{d.name}: sweep stopped: {d.controller.interrupted}" for d in detectors if d.controller.interrupted]
        return (yield msg._replace(kwargs={**msg.kwargs, "reason": "; ".join(stopped)}))

    def mutate(msg: Msg) -> tuple[Any, Any]:
        if msg.command == "close_run" and msg.kwargs.get("exit_status") == "abort" and not msg.kwargs.get("reason"):
            return stop_then_close(msg), None
        return None, None

    return (yield from plan_mutator(plan, mutate))
