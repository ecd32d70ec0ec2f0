"""Fault injection over the real transport paths: pty, TCP ``socket://`` and pyusb.

Each fault the emulator can inject (flipped, dropped, duplicated and garbage bytes,
stalls, damage on the way up, a board reset in the middle of a sweep, a USB
unplug and re-plug) is run through a real transport.  The frames the camera hands
out must be bit-identical to a fault-free run, none dropped, duplicated or passed
on corrupt, and the counters on both sides must show what happened.
"""

from __future__ import annotations

import numpy as np
import pytest

import mpitof
from mpitof.driver import Camera
from mpitof.driver.transports.serial_port import SerialTransport
from mpitof.driver.transports.usb_bulk import UsbTransport
from mpitof.emulator import FaultyLink, make_board
from mpitof.emulator.serve import PtyServer, TcpServer
from mpitof.emulator.usb_backend import EmulatedUsbBackend
from mpitof.errors import BoardNotResponding, DeviceError, FrameLostError, ProtocolError, TransportError

#: The ideal board: on the real one a fault's extra board time warms the sensor, so
#: recovered frames would (rightly) differ from the clean run's.
SCENE_OPTIONS = {"seed": "1", "model": "ideal"}
INDICES = [2, 9, 33, 61, 77]
INTEGRATION_US = 47_000.0
#: TCP goes through the same SerialTransport as the pty, and pyserial sleeps 0.3 s in
#: each socket:// close: its cases are slow (test_contract.py keeps TCP in the fast subset).
PATHS = ["pty", pytest.param("tcp", marks=pytest.mark.slow), "usb"]
#: Short reply timeout: a stalled reply costs one timeout of real time.
TIMEOUT_S = 0.25
#: Seed of the fault positions (the suite also passes with seeds 1, 2 and 3).
FAULT_SEED = 5


def _open(path: str, faults: str, fault_seed: int = FAULT_SEED, **camera_options):
    """A camera on a faulty emulated board, over a real transport; also the link."""
    options = dict(SCENE_OPTIONS, faults=faults, fault_seed=str(fault_seed))
    link = make_board("paper", options, disconnect_capable=path == "usb")
    assert isinstance(link, FaultyLink)
    if path == "usb":
        backend = EmulatedUsbBackend(link, serial_number=link.serial_number)
        transport = UsbTransport(0x1209, 0x0001, backend=backend, url="emulator+usb://paper")
    else:
        server = PtyServer(link) if path == "pty" else TcpServer(link)
        port = server.path if path == "pty" else server.url
        transport = SerialTransport(port, url=f"emulator+{path}://paper", on_close=[server.close])
    camera_options.setdefault("timeout_s", TIMEOUT_S)
    try:
        return Camera(transport, **camera_options), link
    except BaseException:
        transport.close()
        raise


@pytest.fixture(scope="module")
def reference():
    """The fault-free frames, captured in-process."""
    with mpitof.open_camera("emulator://paper?seed=1&model=ideal") as camera:
        return list(camera.frames(INDICES, integration_time_us=INTEGRATION_US))


def _capture(camera: Camera):
    return list(camera.frames(INDICES, integration_time_us=INTEGRATION_US))


def _assert_same_frames(frames, reference):
    assert [f.frequency_index for f in frames] == INDICES  # none dropped or duplicated
    for ours, clean in zip(frames, reference, strict=True):
        np.testing.assert_array_equal(ours.buckets, clean.buckets)
        assert ours.frequency_hz == clean.frequency_hz
        assert ours.integration_time_us == clean.integration_time_us


def _assert_nothing_lost(camera: Camera):
    stats = camera.stats
    assert stats.frames == len(INDICES)
    assert stats.dropped_frames == 0
    assert stats.corrupt_frames_passed == 0


#: fault spec -> (FaultyLink counter that must be > 0, check of the camera's Stats)
PACKET_FAULTS = {
    "flip:0.1": ("flipped", lambda s: s.retries > 0 and s.crc_errors + s.resyncs > 0),
    "drop:0.1": ("dropped", lambda s: s.retries > 0 and s.crc_errors + s.resyncs + s.timeouts > 0),
    "dup:0.1": ("duplicated", lambda s: s.retries > 0 and s.crc_errors + s.resyncs > 0),
    "garbage:0.2": ("garbage_bytes", lambda s: s.resyncs > 0 and s.skipped_bytes > 0),
    "stall:0.05": ("stalled", lambda s: s.timeouts > 0 and s.retries > 0),
    "flip_up:0.1": ("flipped_up", lambda s: s.retries > 0),
    "drop_up:0.1": ("dropped_up", lambda s: s.retries > 0),
}


#: Faults that wait out the reply timeout on every hit; tests/test_faults.py has each
#: of them in process, and the fast subset keeps the others on every path.
WAITING_FAULTS = ("drop:0.1", "stall:0.05", "drop_up:0.1")


@pytest.mark.parametrize("path", PATHS)
@pytest.mark.parametrize(
    "faults", [pytest.param(f, marks=pytest.mark.slow) if f in WAITING_FAULTS else f for f in PACKET_FAULTS]
)
def test_packet_faults_are_recovered_bit_identically(path, faults, reference):
    injected, camera_saw = PACKET_FAULTS[faults]
    camera, link = _open(path, faults)
    with camera:
        frames = _capture(camera)
        stats = camera.stats
    assert getattr(link.counters, injected) > 0, link.counters
    assert camera_saw(stats), stats
    _assert_same_frames(frames, reference)
    _assert_nothing_lost(camera)


@pytest.mark.parametrize("path", PATHS)
def test_board_reset_mid_sweep_is_recovered(path, reference):
    camera, link = _open(path, "reset_at:3")
    with camera:
        frames = _capture(camera)
        stats = camera.stats
    assert link.counters.resets == 1
    assert stats.board_resets == 1
    assert stats.retriggers >= 1
    _assert_same_frames(frames, reference)
    _assert_nothing_lost(camera)


def test_usb_disconnect_and_reconnect_is_recovered(reference):
    camera, link = _open("usb", "disconnect_at:3,disconnect_s:0.3")
    with camera:
        frames = _capture(camera)
        stats = camera.stats
    assert link.counters.disconnects == 1
    assert stats.reconnects >= 1
    _assert_same_frames(frames, reference)
    _assert_nothing_lost(camera)


def test_usb_disconnect_longer_than_the_reconnect_window_raises():
    camera, link = _open("usb", "disconnect_at:2,disconnect_s:30", reconnect_timeout_s=0.3)
    with camera, pytest.raises(FrameLostError, match="could not be re-opened") as raised:
        _capture(camera)
    assert "0.3 s" in str(raised.value)
    assert "frequency index 2" in str(raised.value)
    assert isinstance(raised.value.__cause__, TransportError)
    assert link.counters.disconnects == 1


@pytest.mark.parametrize("path", PATHS)
def test_every_reply_garbled_is_a_protocol_error(path):
    with pytest.raises(ProtocolError, match="damaged"):
        _open(path, "flip:1.0", retries=2)


# Each retry waits out the reply timeout: the USB path is the fast subset's case.
@pytest.mark.parametrize("path", [pytest.param(p, marks=pytest.mark.slow) for p in ("pty", "tcp")] + ["usb"])
def test_every_reply_truncated_is_one_clear_error(path):
    with pytest.raises((ProtocolError, BoardNotResponding)) as raised:
        _open(path, "drop:1.0", retries=2)
    assert isinstance(raised.value, DeviceError)
    assert "IDENTIFY" in str(raised.value)
