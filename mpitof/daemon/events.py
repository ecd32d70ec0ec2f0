"""The daemon's event stream: sweep state changes, frames and decompositions as
server-sent events (``GET /v1/events``, ``text/event-stream``).

The capture thread, the solver thread and the HTTP threads :meth:`EventHub.publish`
into one :class:`EventHub`.  Publishing never blocks and never waits for a client:
each subscriber has a bounded queue, and a slow one loses its oldest events (its
next event says how many).  A frame event keeps a reference to the frame's buckets
only; its amplitude and phase images are computed and encoded once, by the first
subscriber that sends it, on the event loop, never on the capture thread.

Events (each ``data:`` line is one JSON object; ``id:`` is the hub's sequence number)::

    hello          {"seq", "time_ms"}                              first event of a stream
    sweep          {"id", "state", "run", "path", ...}             a plan or run changed state
    queue          {"paused", "pause_reason"}                      pause, resume
    frame          {"sweep", "run", "sequence", "frequency_index", "frequency_hz",
                    "width", "height", "daemon_ms", "amplitude_max",
                    "amplitude", "phase"}                           one captured frame
    decomposition  {"sweep", "run", "path", "state", "layers_url", "pixel_url"}

``amplitude`` and ``phase`` are base64 of one byte per pixel, row-major:
amplitude = byte / 255 * ``amplitude_max`` (counts), phase = byte / 256 * 2 pi (rad).
"""

from __future__ import annotations

import asyncio
import base64
import collections
import json
import math
import threading
import time
from collections.abc import AsyncIterator, Callable
from typing import Any

import numpy as np

from mpitof.daemon import API_PREFIX

#: Events a subscriber may have waiting before the oldest are dropped.
QUEUE_SIZE = 256
#: Seconds between two keep-alive comments on an idle stream.
KEEPALIVE_S = 15.0


def encode_images(buckets: np.ndarray) -> dict[str, Any]:
    """Amplitude and phase of one frame's buckets, quantised to one byte per pixel.

    Parameters
    ----------
    buckets : (N, H, W) ndarray
        The frame's raw buckets.

    Returns
    -------
    dict
        ``width``, ``height``, ``amplitude_max`` (counts), and ``amplitude`` and
        ``phase`` as base64 text (see the module docstring for the scales).
    """
    m = np.asarray(buckets, dtype=np.float32)
    n = m.shape[0]
    # The first DFT bin over the buckets: (m0 - m2) + 1j (m3 - m1) for N = 4, as the solver's phasors.
    weights = np.exp(-2j * np.pi * np.arange(n) / n).astype(np.complex64)
    z = np.tensordot(weights, m, axes=1)
    amplitude = np.abs(z)
    top = float(np.max(amplitude)) if amplitude.size else 0.0
    scale = 255.0 / top if top > 0 else 0.0
    amp8 = np.clip(np.rint(amplitude * scale), 0, 255).astype(np.uint8)
    phase = np.mod(np.angle(z), 2.0 * math.pi)
    phase8 = (np.floor(phase * (256.0 / (2.0 * math.pi))).astype(np.int64) % 256).astype(np.uint8)
    height, width = amplitude.shape
    return {
        "width": int(width),
        "height": int(height),
        "amplitude_max": round(top, 3),
        "amplitude": base64.b64encode(amp8.tobytes()).decode("ascii"),
        "phase": base64.b64encode(phase8.tobytes()).decode("ascii"),
    }


class Event:
    """One published event; its wire form is built once, on first use."""

    __slots__ = ("seq", "kind", "data", "_late", "_wire")

    def __init__(self, seq: int, kind: str, data: dict[str, Any], late: Callable[[], dict[str, Any]] | None = None):
        self.seq = seq
        self.kind = kind
        self.data = data
        self._late = late
        self._wire: bytes | None = None

    def wire(self) -> bytes:
        """The event as SSE bytes (``id``, ``event``, one ``data`` line)."""
        if self._wire is None:
            data = dict(self.data)
            if self._late is not None:
                data.update(self._late())
                self._late = None
            text = json.dumps(data, separators=(",", ":"))
            self._wire = f"id: {self.seq}\nevent: {self.kind}\ndata: {text}\n\n".encode()
        return self._wire


class Subscriber:
    """One client's bounded queue of events."""

    def __init__(self, loop: asyncio.AbstractEventLoop, size: int):
        self.loop = loop
        self.events: collections.deque[Event] = collections.deque(maxlen=size)
        self.ready = asyncio.Event()
        self.dropped = 0

    def offer(self, event: Event) -> None:
        """Queue ``event`` (the hub's lock is held); drop the oldest when full."""
        if len(self.events) == self.events.maxlen:
            self.dropped += 1
        self.events.append(event)
        try:
            self.loop.call_soon_threadsafe(self.ready.set)
        except RuntimeError:  # the loop is closed: the stream has ended
            pass


class EventHub:
    """Fan-out of the daemon's events to the streams of its clients.

    Parameters
    ----------
    queue_size : int
        Events a subscriber may have waiting; beyond it, its oldest are dropped.
    """

    def __init__(self, *, queue_size: int = QUEUE_SIZE):
        self.queue_size = int(queue_size)
        self._lock = threading.Lock()
        self._subscribers: list[Subscriber] = []
        self._seq = 0
        self.published = 0

    @property
    def subscribers(self) -> int:
        """Number of open streams."""
        with self._lock:
            return len(self._subscribers)

    def publish(self, kind: str, data: dict[str, Any], late: Callable[[], dict[str, Any]] | None = None) -> None:
        """Send an event to every open stream; never blocks on a client.

        Parameters
        ----------
        kind : str
            The SSE event name.
        data : dict
            Its JSON-able fields.
        late : callable, optional
            Returns more fields; called once, by the first stream that sends the
            event (so that costly encoding stays off the publishing thread).
        """
        with self._lock:
            self._seq += 1
            self.published += 1
            if not self._subscribers:
                return
            event = Event(self._seq, kind, data, late)
            for sub in self._subscribers:
                sub.offer(event)

    def publish_frame(self, sweep_id: int, run: int, sequence: int, frame: Any) -> None:
        """Publish one captured frame (its images are encoded later, off this thread)."""
        if not self._subscribers:  # racy read on purpose: nobody to tell, no work
            return
        buckets = frame.buckets
        data = {
            "sweep": int(sweep_id),
            "run": int(run),
            "sequence": int(sequence),
            "frequency_index": int(frame.frequency_index),
            "frequency_hz": float(frame.frequency_hz),
            "daemon_ms": time.time() * 1000.0,
        }
        self.publish("frame", data, late=lambda: encode_images(buckets))

    def publish_decomposition(self, sweep_id: int, run: int, path: str, state: str) -> None:
        """Publish that a run's decomposition ended (``done`` or ``failed``)."""
        base = f"{API_PREFIX}/sweeps/{int(sweep_id)}/runs/{int(run)}"
        self.publish(
            "decomposition",
            {
                "sweep": int(sweep_id), "run": int(run), "path": path, "state": state,
                "layers_url": f"{base}/layers", "pixel_url": f"{base}/pixel",
            },
        )

    def _subscribe(self) -> Subscriber:
        sub = Subscriber(asyncio.get_running_loop(), self.queue_size)
        with self._lock:
            self._subscribers.append(sub)
        return sub

    def _unsubscribe(self, sub: Subscriber) -> None:
        with self._lock:
            if sub in self._subscribers:
                self._subscribers.remove(sub)

    def _take(self, sub: Subscriber) -> tuple[list[Event], int]:
        with self._lock:
            events = list(sub.events)
            sub.events.clear()
            dropped, sub.dropped = sub.dropped, 0
            sub.ready.clear()
        return events, dropped

    async def stream(
        self, *, stopping: Callable[[], bool], disconnected: Callable[[], Any] | None = None
    ) -> AsyncIterator[bytes]:
        """The SSE bytes of one client's stream, until ``stopping()`` or it leaves.

        Parameters
        ----------
        stopping : callable
            True once the daemon shuts down (checked twice a second).
        disconnected : async callable, optional
            Starlette's ``request.is_disconnected``.
        """
        sub = self._subscribe()
        try:
            hello = {"seq": self._seq, "time_ms": time.time() * 1000.0}
            yield f"retry: 1000\nevent: hello\ndata: {json.dumps(hello)}\n\n".encode()
            idle = 0.0
            while not stopping():
                try:
                    await asyncio.wait_for(sub.ready.wait(), 0.5)
                except TimeoutError:
                    idle += 0.5
                    if disconnected is not None and await disconnected():
                        return
                    if idle >= KEEPALIVE_S:
                        idle = 0.0
                        yield b": keep-alive\n\n"
                    continue
                idle = 0.0
                events, dropped = self._take(sub)
                if dropped:
                    yield f"event: dropped\ndata: {json.dumps({'dropped': dropped})}\n\n".encode()
                for event in events:
                    yield event.wire()
        finally:
            self._unsubscribe(sub)
