"""Bad values from the board: every read-back is checked, whatever the wire carries.

A :class:`LyingBoard` is the emulated board behind a byte-level filter that decodes
each reply it sends, changes one field, and frames it again with a valid CRC: the
driver gets a real, well-formed wire reply whose value is wrong, as from a board
with a broken PLL, timer or sensor.
"""

from __future__ import annotations

import dataclasses
import math
import re

import h5py
import numpy as np
import pytest
from clihelp import mpitof

from mpitof.capture.sweep import load_sweep, run_sweep
from mpitof.driver import Camera
from mpitof.driver.transports.inprocess import InProcessTransport
from mpitof.emulator import make_board
from mpitof.errors import BoardError, ImplausibleReply
from mpitof.printable import printable
from mpitof.protocol import (
    Decoder,
    ErrorReply,
    FrameHeader,
    IdentifyReply,
    PacketType,
    SetFrequencyReply,
    SetIntegrationReply,
    StatusReply,
    encode_packet,
)

ESCAPES = "\x1b]0;pwned\x07\x1b[2J"


class LyingBoard:
    """An emulated board whose replies of one type get one field changed.

    Parameters
    ----------
    reply : PacketType
        The reply type to change (e.g. ``PacketType.SET_FREQUENCY | 0x80``).
    payload_class : type
        Its payload class (``unpack``/``pack``).
    change : callable
        ``change(parsed) -> parsed or None``; None leaves that reply alone.
    """

    def __init__(self, reply, payload_class, change, **options):
        self.board = make_board("paper", {"seed": "1", **options})
        self.clock = self.board.clock
        self._type = int(reply)
        self._cls = payload_class
        self._change = change
        self._decoder = Decoder()
        self._out = bytearray()
        self.lies = 0

    def write(self, data) -> None:
        self.board.write(data)

    def read(self, max_bytes: int) -> bytes:
        for packet in self._decoder.feed(self.board.read(1 << 24)):
            payload = packet.payload
            if packet.type == self._type:
                changed = self._change(self._cls.unpack(payload))
                if changed is not None:
                    payload = changed.pack()
                    self.lies += 1
            self._out += encode_packet(packet.type, packet.seq, payload, version=packet.version)
        out = bytes(self._out[:max_bytes])
        del self._out[:max_bytes]
        return out

    def reset(self) -> None:
        self.board.reset()
        self._out.clear()
        self._decoder.clear()


def reply_of(request: PacketType) -> int:
    return int(request) | 0x80


def camera_on(link) -> Camera:
    return Camera(InProcessTransport(link, url="emulator://lying"), retries=1, timeout_s=0.5)


def only_index(n, **fields):
    """Change ``fields`` of replies (or headers) that concern frequency index ``n``."""

    def change(parsed):
        if parsed.frequency_index != n:
            return None
        return dataclasses.replace(parsed, **fields)

    return change


@pytest.mark.parametrize(
    ("value", "shown"),
    [(math.nan, "nan"), (math.inf, "inf"), (0.0, "0.0"), (3 * 793_700 * 1.01, "2404911")],
    ids=["nan", "inf", "zero", "one-percent-off"],
)
def test_a_bad_read_back_frequency_stops_the_sweep_and_is_never_stored(tmp_path, value, shown):
    link = LyingBoard(reply_of(PacketType.SET_FREQUENCY), SetFrequencyReply, only_index(3, frequency_hz=value))
    path = tmp_path / "run.h5"
    with camera_on(link) as cam, pytest.raises(ImplausibleReply) as caught:
        run_sweep(cam, [1, 2, 3, 4, 5], 1000.0, path=path)
    message = str(caught.value)
    assert "SET_FREQUENCY frequency_hz" in message and shown in message and "index 3" in message
    assert "\n" not in message
    sweep = load_sweep(path)
    assert sweep.status == "aborted" and not sweep.complete
    assert 3 not in sweep.frequency_index.tolist()
    assert np.isfinite(sweep.frequency_hz).all()
    with h5py.File(path, "r") as h5:
        assert h5["entry"].attrs["status"] != "complete"
        stored = h5["entry/sweep/frequency_hz"][...][h5["entry/sweep/captured"][...].astype(bool)]
        assert np.isfinite(stored).all()
    assert link.lies == 1


@pytest.mark.parametrize(
    ("fields", "named"),
    [
        ({"frequency_hz": math.nan}, "frame header frequency_hz = nan"),
        ({"frequency_hz": 3 * 793_700.0}, "frame header frequency_hz = 2381100.0 Hz for index 2"),
        ({"frequency_hz": 2 * 793_700.0}, "header says frequency_hz = 1587400.0 Hz, but the board set"),
        ({"integration_time_us": math.inf}, "frame header integration_time_us = inf"),
        ({"integration_time_us": 999.0}, "frame header integration_time_us = 999.0"),
        ({"temperature_mc": -300_000}, "frame header temperature = -300"),
        ({"temperature_mc": 2_000_000}, "frame header temperature = 2000"),
        ({"timestamp_us": 2**63}, "started at 9223372036854775808 us"),
    ],
    ids=["nan-frequency", "other-index", "not-the-pll", "inf-integration", "wrong-integration", "cold", "hot", "timestamp"],
)
def test_a_bad_frame_header_value_is_refused(tmp_path, fields, named):
    link = LyingBoard(reply_of(PacketType.READ_FRAME_HEADER), FrameHeader, only_index(2, **fields))
    path = tmp_path / "run.h5"
    with camera_on(link) as cam, pytest.raises(ImplausibleReply, match=re.escape(named)):
        run_sweep(cam, [1, 2, 3], 1000.0, path=path)
    sweep = load_sweep(path)
    assert sweep.frequency_index.tolist() == [1] and sweep.status == "aborted"


def test_the_same_frames_from_an_honest_board_pass(tmp_path):
    link = LyingBoard(reply_of(PacketType.READ_FRAME_HEADER), FrameHeader, lambda parsed: None)
    with camera_on(link) as cam:
        sweep = run_sweep(cam, [1, 2, 3], 1000.0, path=tmp_path / "ok.h5")
    assert sweep.complete and np.isfinite(sweep.frequency_hz).all()
    for n, f in zip(sweep.frequency_index, sweep.frequency_hz, strict=True):
        assert abs(f - n * 793_700) / (n * 793_700) < 100e-6


@pytest.mark.parametrize(
    ("fields", "named"),
    [
        ({"integration_time_us": math.nan}, "SET_INTEGRATION integration_time_us = nan"),
        ({"integration_time_us": 1.0}, "SET_INTEGRATION integration_time_us = 1.0"),
        ({"integration_cycles": 7}, "the board set 7 cycles"),
    ],
    ids=["nan", "other-time", "other-cycles"],
)
def test_a_bad_integration_read_back_is_refused(fields, named):
    link = LyingBoard(
        reply_of(PacketType.SET_INTEGRATION), SetIntegrationReply, lambda p: dataclasses.replace(p, **fields)
    )
    with camera_on(link) as cam, pytest.raises(ImplausibleReply, match=re.escape(named)):
        cam.set_integration_time(2000.0)


def test_a_status_temperature_no_sensor_reaches_is_refused():
    link = LyingBoard(reply_of(PacketType.STATUS), StatusReply, lambda p: dataclasses.replace(p, temperature_mc=-2**31))
    with camera_on(link) as cam, pytest.raises(ImplausibleReply, match="STATUS temperature = -2.14748e\\+06"):
        cam.status()


@pytest.mark.parametrize(
    ("fields", "named"),
    [
        ({"sensor_width": 0}, "IDENTIFY reply makes no sense: width: Input should be greater than or equal to 1 (got 0)"),
        ({"adc_bits": 40}, "adc_bits: Input should be less than or equal to 16 (got 40)"),
        ({"base_frequency_hz": 0}, "base_frequency_hz: Input should be greater than 0"),
        ({"min_frequency_index": 9, "max_frequency_index": 3}, "min_frequency_index 9 is above max_frequency_index 3"),
        ({"min_frequency_index": 0}, "min_frequency_index is 0"),
        ({"min_integration_time_us": 10, "max_integration_time_us": 5}, "min_integration_time_us 10 is above"),
    ],
    ids=["width", "adc-bits", "f0", "index-range", "index-zero", "integration-range"],
)
def test_an_identify_that_makes_no_sense_is_one_line_naming_the_field(fields, named):
    link = LyingBoard(reply_of(PacketType.IDENTIFY), IdentifyReply, lambda p: dataclasses.replace(p, **fields))
    with pytest.raises(ImplausibleReply) as caught:
        camera_on(link)
    message = str(caught.value)
    assert named in message
    assert "\n" not in message and "pydantic" not in message and "errors.pydantic.dev" not in message


def test_board_error_text_is_escaped():
    def poison(reply):
        return dataclasses.replace(reply, message=reply.message + ESCAPES)

    link = LyingBoard(PacketType.ERROR, ErrorReply, poison)
    with camera_on(link) as cam, pytest.raises(BoardError) as caught:
        cam.read_register(0x0999)
    message = str(caught.value)
    assert "\x1b" not in message and "\x07" not in message
    assert "\\x1b]0;pwned\\x07" in message
    assert link.lies == 1


def test_printable_escapes_controls_and_keeps_text():
    assert printable("EMU-00000001") == "EMU-00000001"
    assert printable("Zürich µs") == "Zürich µs"
    assert printable("a\nb\x1b[31m\u202ec\x00") == "a\\x0ab\\x1b[31m\\u202ec\\x00"
    assert printable("\x9b") == "\\x9b"  # the C1 control sequence introducer


@pytest.mark.slow
def test_a_serial_number_with_escape_sequences_never_reaches_the_terminal(tmp_path):
    # The emulator accepts any ASCII serial number, so the real IDENTIFY carries it.
    serial = "%1B%5D0%3Bpwned%07X"  # ESC ] 0 ; pwned BEL X
    url = f"emulator://paper?seed=1&serial={serial}"
    proc = mpitof("info", "--device", url, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert "\x1b" not in proc.stdout + proc.stderr and "\x07" not in proc.stdout
    assert "serial_number           : \\x1b]0;pwned\\x07X" in proc.stdout
    proc = mpitof("capture", "--no-daemon", "-f", "3", "-t", "1ms", "--no-solve", "-q", "--device", url, "-o", "s.h5", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert load_sweep(tmp_path / "s.h5").metadata["device"]["serial_number"] == "\\x1b]0;pwned\\x07X"
    proc = mpitof("inspect", "s.h5", cwd=tmp_path)
    assert "\x1b" not in proc.stdout + proc.stderr

