"""Frames: exposing, waiting for them, and reading them out intact, chunk by chunk.

:class:`Readout` owns the frame pipeline: TRIGGER (an exposure on the frequency
it needs), STATUS long-polls until the exposure completes, READ_FRAME_HEADER and
one READ_CHUNK per chunk, the reassembly of the chunks and the frame's CRC-32
(a frame that fails it is read out again), and the check of every header field
against the exposure it belongs to (its bucket count and phase shift included:
each shot programs its frequency and phase shift through :mod:`.sampling`).
While frame ``k`` is read out the board already exposes frame ``k + 1``.

A frame the board no longer holds raises :class:`FrameGone`, a board that reset
raises :class:`~mpitof.driver.settings.BoardReset`; :meth:`Readout.stream` then
takes every exposure not yet read again, after the ``recover`` step it is given
(:meth:`mpitof.driver.recovery.Recovery.recover`) has re-programmed the board.
"""

from __future__ import annotations

import math
import time
from collections import deque
from collections.abc import Callable, Iterator
from dataclasses import dataclass

import numpy as np

from mpitof import errors
from mpitof.driver.models import Frame
from mpitof.driver.sampling import Sampling
from mpitof.driver.session import Session
from mpitof.driver.settings import BoardReset, Settings
from mpitof.protocol import (
    DEFAULT_BUCKETS,
    ChunkReply,
    ChunkRequest,
    ErrorCode,
    FrameAssembler,
    FrameHeader,
    FrameRequest,
    PacketType,
    TriggerReply,
    phase_shift_rad,
)


class FrameGone(Exception):
    """The board no longer holds a frame it took, without having reset."""


#: What makes exposures not yet read worth taking again.
Lost = BoardReset | FrameGone


@dataclass(frozen=True)
class Shot:
    """An exposure the board started for us."""

    index: int
    frame_counter: int
    integration_cycles: int
    exposure_us: float
    frequency_hz: float
    start_time_us: int
    buckets: int = DEFAULT_BUCKETS
    phase_shift_steps: int = 0
    steps_per_period: int = 0
    roi: tuple[int, int, int, int] | None = None


class Readout:
    """Exposures and frame readout through a session.

    Parameters
    ----------
    session : Session
        Carries the requests; its ``retries`` is also the budget of frame
        re-reads and of losses in a row, and its counters get ``frames``,
        ``crc_errors``, ``retries`` and ``retriggers``.
    settings : Settings
        The board's identity and settings.
    sampling : Sampling
        Its bucket count and phase shift (each shot programs its frequency and
        phase shift through it).
    """

    def __init__(self, session: Session, settings: Settings, sampling: Sampling):
        self._session = session
        self._settings = settings
        self._sampling = sampling

    @property
    def url(self) -> str:
        """The URL of the transport, for messages."""
        return self._session.url

    def stream(self, plan: list[int], recover: Callable[[Lost], None]) -> Iterator[Frame]:
        """One frame per frequency index of ``plan``, in order, each exactly once.

        ``recover(lost)`` runs before the lost exposures are taken again.

        Raises
        ------
        FrameLostError
            If a frame was lost more than ``retries`` times in a row, or a request
            failed for good (the cause is chained).
        BoardError, IncompatibleFirmware, ImplausibleReply
            As they come.  A BoardError refusing the next exposure while a frame is
            complete is raised after that frame is delivered, so it is kept.
        """
        counts = self._session.counts
        queue: deque[int] = deque(plan)
        inflight: deque[Shot] = deque()
        lost: Lost | None = None
        losses = 0
        delivered_before = counts["frames"]
        while queue or inflight:
            refused: errors.BoardError | None = None
            try:
                if lost is not None:
                    recover(lost)
                    lost = None
                if not inflight:
                    inflight.append(self.shoot(queue[0]))
                    queue.popleft()
                head = inflight[0]
                self.wait_complete(head)
                if queue and len(inflight) == 1:
                    try:
                        inflight.append(self.shoot(queue[0]))
                        queue.popleft()
                    except errors.BoardError as exc:
                        # The board refused the next exposure: the one it holds is
                        # still read out and delivered before the refusal is raised.
                        refused = exc
                frame = self.read_frame(head)
            except (errors.BoardError, errors.IncompatibleFirmware, errors.ImplausibleReply):
                raise
            except (errors.TransportError, errors.ProtocolError) as exc:
                index = inflight[0].index if inflight else queue[0]
                raise errors.FrameLostError(
                    f"{self.url}: the frame at frequency index {index} was lost after "
                    f"{counts['frames'] - delivered_before} of {len(plan)} frames: {exc}"
                ) from exc
            except (BoardReset, FrameGone) as exc:
                losses += 1
                index = inflight[0].index if inflight else queue[0]
                if losses > self._session.retries:
                    raise errors.FrameLostError(
                        f"{self.url}: the frame at frequency index {index} was lost "
                        f"{losses} times ({exc}); giving up"
                    ) from None
                counts["retriggers"] += len(inflight)
                queue.extendleft(shot.index for shot in reversed(inflight))
                inflight.clear()
                lost = exc
                continue
            inflight.popleft()
            losses = 0
            counts["frames"] += 1
            yield frame
            if refused is not None:
                raise refused

    def shoot(self, index: int) -> Shot:
        """Program frequency ``index`` (and the phase shift) and start an exposure."""
        settings = self._settings
        sampling = self._sampling
        sampling.program_frequency(index)
        try:
            reply = settings.command(PacketType.TRIGGER, b"", TriggerReply)
        except errors.BoardError as exc:
            if exc.code == ErrorCode.NOT_CONFIGURED:
                raise BoardReset("the board forgot its frequency (NOT_CONFIGURED)") from exc
            raise
        settings.check_boot(reply.boot_id)
        if reply.frequency_index != index:
            raise errors.ProtocolError(
                f"{self.url}: triggered at frequency index {index}, the board exposes "
                f"{reply.frequency_index}"
            )
        if settings.integration_cycles is not None and reply.integration_cycles != settings.integration_cycles:
            raise errors.ProtocolError(
                f"{self.url}: the board exposes {reply.integration_cycles} cycles, "
                f"the driver set {settings.integration_cycles}"
            )
        # N buckets take N / 4 integration times (docs/protocol.md, section 8).
        exposure_us = reply.integration_cycles * 1e6 / settings.info.reference_clock_hz
        exposure_us *= sampling.buckets / DEFAULT_BUCKETS
        return Shot(
            index, reply.frame_counter, reply.integration_cycles, exposure_us, settings.frequency_hz,
            reply.start_time_us, sampling.buckets, sampling.applied_steps, sampling.steps_per_period,
            sampling.roi,
        )

    def wait_complete(self, shot: Shot) -> None:
        """Long-poll STATUS until the exposure of ``shot`` is done."""
        budget_s = shot.exposure_us * 1e-6 + 4 * self._session.timeout_s + 1.0
        limit = time.monotonic() + budget_s
        wait_us = math.ceil(shot.exposure_us) + 1000
        while True:
            reply = self._settings.status(wait_us)
            if reply.exposing_frame_counter == shot.frame_counter:
                if time.monotonic() > limit:
                    raise errors.BoardNotResponding(
                        f"{self.url}: frame {shot.frame_counter} (index {shot.index}) did not "
                        f"complete within {budget_s:.3g} s"
                    )
                wait_us = reply.remaining_us + 1000
                continue
            if reply.last_frame_counter >= shot.frame_counter:
                return
            raise FrameGone(
                f"the board neither exposes nor holds frame {shot.frame_counter} "
                f"(last completed {reply.last_frame_counter})"
            )

    def _explain_missing(self, shot: Shot, exc: errors.BoardError) -> FrameGone:
        self._settings.status(0)  # raises BoardReset if the boot id changed
        return FrameGone(f"frame {shot.frame_counter} left the board's buffer: {exc}")

    def read_frame(self, shot: Shot) -> Frame:
        """Read out the frame of ``shot``, again while its frame CRC fails."""
        fc = shot.frame_counter
        try:
            header = self._session.transact(PacketType.READ_FRAME_HEADER, FrameRequest(fc).pack(), FrameHeader)
        except errors.BoardError as exc:
            if exc.code != ErrorCode.NO_SUCH_FRAME:
                raise
            raise self._explain_missing(shot, exc) from exc
        if header.boot_id != self._settings.boot_id:
            raise BoardReset(f"frame {fc} comes from another power-on", header.boot_id)
        self._check_header(shot, header)
        retries = self._session.retries
        counts = self._session.counts
        data = None
        for _ in range(retries + 1):
            assembler = FrameAssembler(header)
            for index in range(header.chunk_count):
                assembler.add(self._read_chunk(shot, index))
            try:
                data = assembler.result()
                break
            except errors.ProtocolError:
                counts["crc_errors"] += 1
                counts["retries"] += 1
        if data is None:
            raise errors.FrameLostError(
                f"{self.url}: frame {fc} (frequency index {shot.index}) failed its frame CRC "
                f"on {retries + 1} readouts"
            )
        buckets = np.frombuffer(data, dtype="<u2").astype(np.uint16, copy=False)
        return Frame(
            buckets=buckets.reshape(header.buckets, header.height, header.width),
            frequency_index=header.frequency_index,
            frequency_hz=header.frequency_hz,
            integration_time_us=header.integration_time_us,
            frame_counter=fc,
            timestamp_s=header.timestamp_us * 1e-6,
            temperature_c=header.temperature_mc / 1000.0,  # checked with the header
            phase_shift_steps=header.phase_shift_steps,
            phase_shift_rad=phase_shift_rad(header.phase_shift_steps, shot.steps_per_period),
            roi=header.window,
        )

    def _check_header(self, shot: Shot, header: FrameHeader) -> None:
        settings = self._settings
        info = settings.info
        width, height = info.width, info.height
        if shot.roi is not None:
            width, height = shot.roi[1] - shot.roi[0], shot.roi[3] - shot.roi[2]
        expected = (
            shot.frame_counter, shot.index, shot.integration_cycles, width, height, shot.buckets, 2,
            shot.phase_shift_steps, shot.roi,
        )
        got = (
            header.frame_counter,
            header.frequency_index,
            header.integration_cycles,
            header.width,
            header.height,
            header.buckets,
            header.bytes_per_sample,
            header.phase_shift_steps,
            header.window,
        )
        if got != expected:
            raise errors.ProtocolError(
                f"{self.url}: frame header (counter, index, cycles, width, height, buckets, "
                f"bytes/sample, phase steps, window) = {got}, expected {expected}"
            )
        # The values stored with the frame: each must be the one the board reported
        # when the exposure was set up.
        settings.check_frequency("frame header frequency_hz", shot.index, header.frequency_hz)
        if header.frequency_hz != shot.frequency_hz:
            raise errors.ImplausibleReply(
                f"{self.url}: frame {shot.frame_counter} header says frequency_hz = {header.frequency_hz!r} Hz, "
                f"but the board set {shot.frequency_hz!r} Hz for it"
            )
        settings.check_integration_readback(
            "frame header integration_time_us", header.integration_cycles, header.integration_time_us
        )
        if header.timestamp_us != shot.start_time_us:
            raise errors.ImplausibleReply(
                f"{self.url}: frame {shot.frame_counter} header says it started at {header.timestamp_us} us, "
                f"but the board started it at {shot.start_time_us} us"
            )
        settings.check_temperature("frame header temperature", header.temperature_mc)

    def _read_chunk(self, shot: Shot, index: int) -> ChunkReply:
        try:
            chunk = self._session.transact(
                PacketType.READ_CHUNK, ChunkRequest(shot.frame_counter, index).pack(), ChunkReply
            )
        except errors.BoardError as exc:
            if exc.code != ErrorCode.NO_SUCH_FRAME:
                raise
            raise self._explain_missing(shot, exc) from exc
        if chunk.frame_counter != shot.frame_counter or chunk.chunk_index != index:
            raise errors.ProtocolError(
                f"{self.url}: asked for chunk {index} of frame {shot.frame_counter}, got chunk "
                f"{chunk.chunk_index} of frame {chunk.frame_counter}"
            )
        return chunk
