"""Transcript tests: the exact bytes of every command, on both sides of the wire.

A :class:`ScriptedTransport` is a byte-level peer (pymeasure's ``expected_protocol``
idea): it holds (request bytes, reply bytes) pairs, answers a request only if it is
exactly the next one expected, and fails the test if a pair is left unused.  The
driver runs against it; the emulated board is then fed the same requests and must
answer with the same replies; and ``docs/protocol.md`` must show the same bytes.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

from mpitof.driver import Camera
from mpitof.driver.transports.base import Transport
from mpitof.emulator.board import Board
from mpitof.errors import (
    BoardError,
    BoardNotResponding,
    IncompatibleFirmware,
    ProtocolError,
    SettingError,
    TransportTimeout,
)
from mpitof.protocol import ErrorCode, PacketType, Register, encode_packet

DOC = Path(__file__).resolve().parents[1] / "docs" / "protocol.md"


class TinySensor:
    """A deterministic 4 x 2 sensor: count = 1000 q + 100 y + 10 x + n + exposure."""

    width, height = 4, 2

    def render(self, frequency_hz, integration_time_us, *, frequency_index, exposure_number=0, time_s=0.0,
               temperature_c=None):
        q, y, x = np.indices((4, self.height, self.width))
        return (1000 * q + 100 * y + 10 * x + frequency_index + exposure_number).astype(np.uint16)


class ScriptedTransport(Transport):
    """A transport that plays a fixed transcript and checks every byte the host sends.

    Parameters
    ----------
    pairs : list of (bytes, bytes)
        Each request the host must send, in order, and the reply to give it.  A
        reply of ``b""`` gives none (the host then times out).
    """

    def __init__(self, pairs: list[tuple[bytes, bytes]], url: str = "scripted://"):
        self.url = url
        self._pairs = list(pairs)
        self._used = 0
        self._written = bytearray()
        self._reply = bytearray()
        self.errors: list[str] = []
        self.closed = False

    def write(self, data: bytes) -> None:
        self._written += data
        if self._used >= len(self._pairs):
            self.errors.append(f"unexpected request {bytes(self._written).hex(' ')}")
            raise AssertionError(self.errors[-1])
        expected, reply = self._pairs[self._used]
        if not expected.startswith(bytes(self._written)):
            self.errors.append(
                f"request {self._used}: expected {expected.hex(' ')}, got {bytes(self._written).hex(' ')}"
            )
            raise AssertionError(self.errors[-1])
        if len(self._written) == len(expected):
            self._written.clear()
            self._used += 1
            self._reply += reply

    def read_exact(self, n: int, timeout_s: float) -> bytes:
        if len(self._reply) < n:
            self._reply.clear()
            raise TransportTimeout(f"{self.url}: fewer than {n} bytes")
        out = bytes(self._reply[:n])
        del self._reply[:n]
        return out

    def discard_input(self) -> int:
        n = len(self._reply)
        self._reply.clear()
        return n

    def close(self) -> None:
        self.closed = True

    def check_complete(self) -> None:
        """Fail unless every pair was used and nothing unexpected was sent."""
        assert not self.errors, self.errors
        assert self._used == len(self._pairs), f"{len(self._pairs) - self._used} request(s) never sent"
        assert not self._written, f"partial request {bytes(self._written).hex(' ')}"


def h(text: str) -> bytes:
    return bytes.fromhex(text)


# The session of docs/protocol.md, section 13: Camera(...), set_integration_time(47000),
# set_frequency(3), capture_frame(3), write_register(SCRATCH, 0xDEADBEEF),
# read_register(SCRATCH), read_register(0x0999), status(); then seven raw requests (the
# third to fifth: protocol 1.1's BUCKETS and phase-shift registers; the last two:
# protocol 1.2's readout window).
TRANSCRIPT = {
    "identify": (
        "a5 5a 01 01 01 00 00 00 f5 7f d1 c3 77 43",
        "a5 5a 01 81 01 00 40 00 e9 50 01 02 0f 00 00 02 01 00 45 4d 55 2d 30 30 30 30 30 30 30 31 00 00 00 00 04 00 02 00 04 10 01 00 4d 00 88 00 64 1c 0c 00 80 f0 fa 02 01 00 00 00 40 42 0f 00 00 4b 00 00 5a da 7f 89 02 00 00 00 ef 94 57 c2",
    ),
    "set_integration": (
        "a5 5a 01 05 02 00 04 00 eb a1 c0 29 cd 02 0c e9 d8 a2",
        "a5 5a 01 85 02 00 10 00 8c 4c b0 db 23 00 5a da 7f 89 00 00 00 00 00 f3 e6 40 78 e6 9e 78",
    ),
    "set_frequency": (
        "a5 5a 01 04 03 00 04 00 0e 7d 03 00 00 00 33 b1 26 45",
        "a5 5a 01 84 03 00 14 00 ad 5c 03 00 0c 00 01 00 fc 00 31 0c c3 30 4c 2a 42 41 5a da 7f 89 f2 04 37 6e",
    ),
    "set_frequency_again": (
        "a5 5a 01 04 04 00 04 00 23 2c 03 00 00 00 d9 5a bb 19",
        "a5 5a 01 84 04 00 14 00 80 0d 03 00 0c 00 01 00 fc 00 31 0c c3 30 4c 2a 42 41 5a da 7f 89 54 e0 7e ec",
    ),
    "trigger": (
        "a5 5a 01 06 05 00 00 00 d0 d2 fb b0 d5 5d",
        "a5 5a 01 86 05 00 18 00 da 7a 01 00 00 00 03 00 00 00 b0 db 23 00 5a da 7f 89 00 00 00 00 00 00 00 00 37 a0 22 18",
    ),
    "status_wait": (
        "a5 5a 01 07 06 00 04 00 99 2f 80 bb 00 00 02 ae ba 4e",
        "a5 5a 01 87 06 00 20 00 6b c7 02 08 00 00 01 00 00 00 00 00 00 00 00 00 00 00 31 75 00 00 5a da 7f 89 98 b7 00 00 00 00 00 00 a0 3a 07 2b",
    ),
    "read_frame_header": (
        "a5 5a 01 08 07 00 04 00 d4 3c 01 00 00 00 b5 05 e8 3a",
        "a5 5a 01 88 07 00 40 00 0c df 01 00 00 00 5a da 7f 89 03 00 01 00 00 4b 00 00 40 00 00 00 c4 97 c1 93 31 0c c3 30 4c 2a 42 41 b0 db 23 00 31 75 00 00 00 00 00 00 00 00 00 00 00 00 00 00 00 f3 e6 40 04 00 02 00 04 02 00 00 07 80 ac 63",
    ),
    "read_chunk": (
        "a5 5a 01 09 08 00 08 00 06 07 01 00 00 00 00 00 00 00 ed 20 6d 40",
        "a5 5a 01 89 08 00 4c 00 de e4 01 00 00 00 00 00 00 00 00 00 00 00 03 00 0d 00 17 00 21 00 67 00 71 00 7b 00 85 00 eb 03 f5 03 ff 03 09 04 4f 04 59 04 63 04 6d 04 d3 07 dd 07 e7 07 f1 07 37 08 41 08 4b 08 55 08 bb 0b c5 0b cf 0b d9 0b 1f 0c 29 0c 33 0c 3d 0c 11 2f 3b fa",
    ),
    "write_reg": (
        "a5 5a 01 03 09 00 08 00 1c 37 40 00 00 00 ef be ad de 0e 10 f9 7a",
        "a5 5a 01 83 09 00 08 00 cc 15 40 00 00 00 ef be ad de d9 c5 68 c7",
    ),
    "read_reg": (
        "a5 5a 01 02 0a 00 04 00 fc 43 40 00 00 00 9c 19 6c 9e",
        "a5 5a 01 82 0a 00 08 00 41 24 40 00 00 00 ef be ad de ca 6d 43 28",
    ),
    "read_reg_bad": (
        "a5 5a 01 02 0b 00 04 00 48 35 99 09 00 00 32 fb ea d2",
        "a5 5a 01 ff 0b 00 21 00 77 d2 08 02 00 00 6e 6f 20 72 65 67 69 73 74 65 72 20 61 74 20 61 64 64 72 65 73 73 20 30 78 30 39 39 39 59 8a 65 e1",
    ),
    "status": (
        "a5 5a 01 07 0c 00 04 00 32 47 00 00 00 00 a0 44 53 a7",
        "a5 5a 01 87 0c 00 20 00 c0 af 02 08 00 00 01 00 00 00 00 00 00 00 00 00 00 00 31 75 00 00 5a da 7f 89 98 b7 00 00 00 00 00 00 b1 3b 82 a6",
    ),
    "set_frequency_out_of_range": (
        "a5 5a 01 04 0d 00 04 00 54 df 4e 00 00 00 07 e6 63 95",
        "a5 5a 01 ff 0d 00 24 00 1b 0a 04 04 00 00 66 72 65 71 75 65 6e 63 79 20 69 6e 64 65 78 20 37 38 20 6f 75 74 73 69 64 65 20 31 2e 2e 37 37 30 47 66 26",
    ),
    "read_chunk_no_such_frame": (
        "a5 5a 01 09 0e 00 08 00 9f 20 09 00 00 00 00 00 00 00 a7 3c 64 b0",
        "a5 5a 01 ff 0e 00 31 00 41 6d 06 09 00 00 66 72 61 6d 65 20 39 20 69 73 20 6e 6f 74 20 69 6e 20 74 68 65 20 62 75 66 66 65 72 20 28 66 72 61 6d 65 73 20 68 65 6c 64 3a 20 31 29 77 aa a9 52",
    ),
    "write_reg_buckets": (
        "a5 5a 01 03 0f 00 08 00 85 10 31 00 00 00 08 00 00 00 13 11 45 c7",
        "a5 5a 01 83 0f 00 08 00 55 32 31 00 00 00 08 00 00 00 c4 c4 d4 7a",
    ),
    "read_reg_phase_steps": (
        "a5 5a 01 02 10 00 04 00 f0 30 25 00 00 00 e8 55 a8 6b",
        "a5 5a 01 82 10 00 08 00 4d 57 25 00 00 00 e0 07 00 00 c2 d2 f1 3f",
    ),
    "write_reg_phase_shift_out_of_range": (
        "a5 5a 01 03 11 00 08 00 78 a9 24 00 00 00 88 13 00 00 4d 9d 7b ac",
        "a5 5a 01 ff 11 00 57 00 84 03 04 03 00 00 70 68 61 73 65 20 73 68 69 66 74 20 35 30 30 30 20 73 74 65 70 73 20 69 73 20 62 65 79 6f 6e 64 20 74 68 65 20 50 4c 4c 27 73 20 72 65 61 63 68 20 61 74 20 6e 3d 33 20 28 30 2e 2e 32 30 31 35 20 73 74 65 70 73 20 6f 66 20 32 70 69 2f 32 30 31 36 29 91 4c ca 2b",
    ),
    "write_reg_window": (
        "a5 5a 01 03 12 00 08 00 a4 32 32 00 00 00 01 00 03 00 45 84 3f c2",
        "a5 5a 01 83 12 00 08 00 74 10 32 00 00 00 01 00 03 00 92 51 ae 7f",
    ),
    "write_reg_window_out_of_range": (
        "a5 5a 01 03 13 00 08 00 10 44 33 00 00 00 00 00 03 00 d4 93 82 2f",
        "a5 5a 01 ff 13 00 47 00 9f ed 04 03 00 00 72 65 61 64 6f 75 74 20 77 69 6e 64 6f 77 20 79 20 30 2e 2e 33 20 6f 75 74 73 69 64 65 20 74 68 65 20 73 65 6e 73 6f 72 27 73 20 30 2e 2e 32 20 28 6e 65 65 64 20 79 30 20 3c 20 79 31 20 3c 3d 20 32 29 cd b5 8f 3c",
    ),
}
CAMERA_SESSION = list(TRANSCRIPT)[:12]
RAW_REQUESTS = list(TRANSCRIPT)[12:]


def pairs(names) -> list[tuple[bytes, bytes]]:
    return [(h(TRANSCRIPT[n][0]), h(TRANSCRIPT[n][1])) for n in names]


def run_camera_session(camera: Camera):
    camera.set_integration_time(47000)
    camera.set_frequency(3)
    frame = camera.capture_frame(3)
    camera.write_register(Register.SCRATCH, 0xDEADBEEF)
    assert camera.read_register(Register.SCRATCH) == 0xDEADBEEF
    with pytest.raises(BoardError, match="BAD_ADDRESS") as refused:
        camera.read_register(0x0999)
    assert refused.value.code == ErrorCode.BAD_ADDRESS
    status = camera.status()
    return frame, status


# -- the driver's side -------------------------------------------------------------------


def test_camera_sends_exactly_the_documented_bytes():
    peer = ScriptedTransport(pairs(CAMERA_SESSION))
    camera = Camera(peer)
    assert camera.info.serial_number == "EMU-00000001" and camera.info.is_emulator
    assert (camera.info.width, camera.info.height) == (4, 2)
    frame, status = run_camera_session(camera)
    peer.check_complete()
    assert frame.frequency_index == 3
    assert frame.frequency_hz == pytest.approx(50e6 * 12 / 252, rel=1e-15)
    assert frame.integration_time_us == 47000.0
    assert frame.frame_counter == 1
    assert frame.temperature_c == pytest.approx(30.001)
    assert frame.timestamp_s == 0.0
    assert frame.buckets.dtype == np.uint16 and frame.buckets.shape == (4, 2, 4)
    assert frame.buckets[2, 1, 3] == 2000 + 100 + 30 + 3
    assert status.state == "ready" and status.flags == ["POWER_ON"] and status.uptime_s == pytest.approx(0.047)


def test_out_of_range_settings_send_nothing():
    peer = ScriptedTransport(pairs(["identify"]))
    camera = Camera(peer)
    for bad in (0, 78, -1):
        with pytest.raises(SettingError, match=r"outside the board's range 1\.\.77"):
            camera.set_frequency(bad)
    for bad in (0, 1_000_001, float("nan")):
        with pytest.raises(SettingError, match=r"outside the board's range 1\.\.1e\+06 us"):
            camera.set_integration_time(bad)
    with pytest.raises(SettingError, match="frequency index 78"):
        camera.frames([3, 78, 5])
    peer.check_complete()


# -- the board's side ---------------------------------------------------------------------


@pytest.mark.parametrize("name", list(TRANSCRIPT))
def test_board_answers_with_exactly_the_documented_bytes(name):
    board = Board(TinySensor(), firmware_version=(1, 2, 0))  # the documented session is a 1.2 board's
    # Replay the session up to this request, then compare this reply alone.
    for earlier in list(TRANSCRIPT)[: list(TRANSCRIPT).index(name)]:
        board.write(h(TRANSCRIPT[earlier][0]))
        board.read(1 << 20)
    request, reply = TRANSCRIPT[name]
    board.write(h(request))
    assert board.read(1 << 20).hex(" ") == reply


def test_documentation_shows_the_same_bytes():
    text = DOC.read_text(encoding="utf-8")
    documented: dict[str, dict[str, bytes]] = {}
    for block in re.findall(r"```hex\n(.*?)```", text, flags=re.S):
        label = None
        for line in block.splitlines():
            if line.startswith("# "):
                name, kind = line[2:].rsplit(" ", 1)
                label = (name, kind)
                documented.setdefault(name, {})[kind] = b""
            elif line.strip():
                documented[label[0]][label[1]] += h(line)
    assert set(documented) == set(TRANSCRIPT)
    for name, (request, reply) in TRANSCRIPT.items():
        assert documented[name]["request"] == h(request), name
        assert documented[name]["reply"] == h(reply), name


# -- the scripted peer itself ------------------------------------------------------------------


def test_scripted_peer_fails_on_an_unexpected_request():
    peer = ScriptedTransport(pairs(["identify"]))
    with pytest.raises(AssertionError, match="expected a5 5a 01 01"):
        peer.write(encode_packet(PacketType.STATUS, 1, bytes(4)))


def test_scripted_peer_fails_when_a_pair_is_unused():
    peer = ScriptedTransport(pairs(["identify", "status"]))
    Camera(peer)
    with pytest.raises(AssertionError, match="1 request"):
        peer.check_complete()


# -- bad replies: one clear error each ------------------------------------------------------


def _identify_pair(reply: bytes) -> tuple[bytes, bytes]:
    return h(TRANSCRIPT["identify"][0]), reply


def test_a_truncated_reply_means_the_board_is_not_responding():
    truncated = h(TRANSCRIPT["identify"][1])[:-5]
    peer = ScriptedTransport([_identify_pair(truncated)] * 3)
    with pytest.raises(BoardNotResponding, match=r"IDENTIFY \(seq 1\) failed 3 times"):
        Camera(peer, retries=2)
    peer.check_complete()


def test_a_garbled_reply_is_a_protocol_error():
    garbled = bytearray(h(TRANSCRIPT["identify"][1]))
    garbled[30] ^= 0x10
    peer = ScriptedTransport([_identify_pair(bytes(garbled))] * 3)
    with pytest.raises(ProtocolError, match="every reply was damaged"):
        Camera(peer, retries=2)
    peer.check_complete()


def test_a_reply_with_a_good_crc_but_a_bad_layout_is_a_protocol_error():
    short = encode_packet(PacketType.IDENTIFY_REPLY, 1, bytes(10))
    peer = ScriptedTransport([_identify_pair(short)] * 2)
    with pytest.raises(ProtocolError, match="IdentifyReply payload must be 64 bytes"):
        Camera(peer, retries=1)


def test_retransmission_repeats_the_same_bytes_and_recovers():
    garbled = bytearray(h(TRANSCRIPT["identify"][1]))
    garbled[-1] ^= 0xFF
    peer = ScriptedTransport([_identify_pair(bytes(garbled)), pairs(["identify"])[0]])
    camera = Camera(peer)
    peer.check_complete()
    assert camera.stats.retries == 1 and camera.stats.crc_errors == 1


def test_a_stale_reply_is_dropped_by_its_sequence_number():
    stale = encode_packet(PacketType.IDENTIFY_REPLY, 0, bytes(64))  # seq 0: not ours
    peer = ScriptedTransport([_identify_pair(stale + h(TRANSCRIPT["identify"][1]))])
    camera = Camera(peer)
    peer.check_complete()
    assert camera.stats.stale_replies == 1 and camera.stats.retries == 0


def test_garbage_before_a_reply_is_skipped():
    peer = ScriptedTransport([_identify_pair(b"\x00\xa5\xff\xa5\x5a junk" + h(TRANSCRIPT["identify"][1]))])
    camera = Camera(peer)
    assert camera.stats.resyncs == 1 and camera.stats.skipped_bytes == 10


def test_a_board_of_another_protocol_version_is_refused():
    reply = bytearray(encode_packet(PacketType.IDENTIFY_REPLY, 1, h(TRANSCRIPT["identify"][1])[10:-4], version=2))
    peer = ScriptedTransport([_identify_pair(bytes(reply))])
    with pytest.raises(IncompatibleFirmware, match="protocol version 2; this driver speaks version 1"):
        Camera(peer)


def test_a_board_reporting_another_major_version_in_identify_is_refused():
    payload = bytearray(h(TRANSCRIPT["identify"][1])[10:-4])
    payload[0] = 2
    peer = ScriptedTransport([_identify_pair(encode_packet(PacketType.IDENTIFY_REPLY, 1, bytes(payload)))])
    with pytest.raises(IncompatibleFirmware, match="protocol 2.2; this driver speaks 1.x"):
        Camera(peer)


def test_a_board_refusing_our_version_is_incompatible():
    from mpitof.protocol import ErrorReply

    refusal = ErrorReply(ErrorCode.BAD_VERSION, PacketType.IDENTIFY, "this board speaks 2").pack()
    peer = ScriptedTransport([_identify_pair(encode_packet(PacketType.ERROR, 1, refusal, version=2))])
    with pytest.raises(IncompatibleFirmware):
        Camera(peer)
