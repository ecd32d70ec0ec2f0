"""The camera driver against the in-process emulator: settings, frames, overlap, recovery."""

from __future__ import annotations

import numpy as np
import pytest
from pydantic import ValidationError

import mpitof
from mpitof.driver import Camera, Frame, Stats
from mpitof.driver.transports.inprocess import InProcessTransport
from mpitof.emulator import make_board
from mpitof.errors import (
    BoardError,
    DeviceError,
    DeviceNotFound,
    SettingError,
    TransportError,
)
from mpitof.protocol import Control, Decoder, ErrorCode, Packet, PacketType, Register, SetFrequencyRequest


class Recording:
    """A board-like wrapper that logs every request the host sends."""

    def __init__(self, board):
        self.board = board
        self.clock = board.clock
        self.requests: list[Packet] = []
        self._decoder = Decoder()

    def write(self, data):
        self.requests += [p for p in self._decoder.feed(data) if isinstance(p, Packet)]
        self.board.write(data)

    def read(self, max_bytes):
        return self.board.read(max_bytes)

    def reset(self):
        self.board.reset()

    def types(self) -> list[str]:
        return [PacketType(p.type).name for p in self.requests]


def open_emulator(seed: int = 1, **options):
    board = make_board("paper", {"seed": str(seed), **options})
    link = Recording(board)
    return Camera(InProcessTransport(link, url=f"emulator://paper?seed={seed}")), board, link


@pytest.fixture
def rig():
    camera, board, link = open_emulator()
    yield camera, board, link
    camera.close()


# -- identity ----------------------------------------------------------------------------------


def test_info_and_metadata(rig):
    camera, board, link = rig
    info = camera.info
    assert (info.width, info.height, info.buckets, info.adc_bits) == (160, 120, 4, 16)
    assert (info.min_frequency_index, info.max_frequency_index) == (1, 77)
    assert info.base_frequency_hz == 793_700.0 and info.is_emulator
    assert info.protocol_version == "1.3" and info.firmware_version == "1.3.0"
    meta = camera.device_metadata()
    assert meta["source"] == "emulator" and meta["serial_number"] == "EMU-00000001"
    assert meta["url"] == "emulator://paper?seed=1" and meta["protocol_version"] == "1.3"
    # Opening sends nothing else but the reads of the lens registers (protocol 1.3).
    assert link.types() == ["IDENTIFY"] + ["READ_REG"] * 7 and meta["lens"] == info.lens.to_json()


def test_a_hardware_board_is_recorded_as_hardware():
    board = make_board("paper")
    board.emulator = False
    camera = Camera(InProcessTransport(board))
    assert not camera.info.is_emulator and camera.device_metadata()["source"] == "hardware"


# -- settings -----------------------------------------------------------------------------------


def test_set_frequency_returns_the_synthesized_frequency(rig):
    camera, board, _ = rig
    f = camera.set_frequency(77)
    assert f != 77 * 793_700 and f == pytest.approx(77 * 793_700, rel=1e-4)
    assert camera.read_register(Register.FREQUENCY_INDEX) == 77
    assert camera.set_frequency(np.int64(5)) == pytest.approx(5 * 793_700, rel=1e-4)


def test_set_integration_time_returns_the_applied_value(rig):
    camera, _, _ = rig
    assert camera.set_integration_time(47_000) == 47_000.0
    assert camera.set_integration_time(1000.011) == pytest.approx(1000.02)  # 20 ns timer steps
    assert camera.read_register(Register.INTEGRATION_CYCLES) == 50_001


@pytest.mark.parametrize(
    ("call", "match"),
    [
        (lambda c: c.set_frequency(0), r"frequency index 0 is outside the board's range 1\.\.77"),
        (lambda c: c.set_frequency(78), r"frequency index 78 is outside the board's range 1\.\.77"),
        (lambda c: c.set_frequency(-1), r"frequency index -1 is outside"),
        (lambda c: c.set_frequency(2.5), r"must be an integer, got 2\.5"),
        (lambda c: c.set_frequency(True), r"must be an integer, got True"),
        (lambda c: c.set_integration_time(0), r"integration time 0 us is outside the board's range 1\.\.1e\+06 us"),
        (lambda c: c.set_integration_time(1_000_001), r"integration time 1e\+06 us is outside"),
        (lambda c: c.set_integration_time(-5), r"integration time -5 us"),
        (lambda c: c.set_integration_time(float("inf")), r"integration time inf us"),
        (lambda c: c.set_integration_time("47ms"), r"must be a number of microseconds"),
        (lambda c: c.capture_frame(78), r"frequency index 78"),
        (lambda c: c.capture_frame(3, 0), r"integration time 0 us"),
        (lambda c: c.frames([1, 2, 0]), r"frequency index 0"),
        (lambda c: c.frames([1, 2], 2e6), r"integration time 2e\+06 us"),
        (lambda c: c.read_register(70000), r"register address must be an integer in 0\.\.65535"),
        (lambda c: c.write_register(Register.SCRATCH, -1), r"register value must be an integer"),
    ],
)
def test_bad_settings_are_refused_before_anything_is_sent(rig, call, match):
    camera, board, link = rig
    sent = len(link.requests)
    with pytest.raises(SettingError, match=match):
        call(camera)
    assert len(link.requests) == sent


def test_camera_parameters_are_checked():
    board = make_board("paper")
    for kwargs, match in [
        ({"timeout_s": 0}, r"timeout_s must be a number in \(0, 60\]"),
        ({"retries": -1}, r"retries must be an integer in 0\.\.100"),
        ({"backoff_s": 0}, "backoff_s"),
        ({"first_seq": 70000}, "first_seq"),
    ]:
        with pytest.raises(SettingError, match=match):
            Camera(InProcessTransport(board), **kwargs)


# -- frames ---------------------------------------------------------------------------------------


def test_capture_frame(rig):
    camera, board, _ = rig
    f3 = camera.set_frequency(3)
    frame = camera.capture_frame(3, integration_time_us=20_000)
    assert isinstance(frame, Frame)
    assert frame.buckets.shape == (4, 120, 160) and frame.buckets.dtype == np.uint16
    assert frame.frequency_index == 3 and frame.frequency_hz == f3
    assert frame.integration_time_us == 20_000.0
    assert frame.frame_counter == 1 and frame.timestamp_s == 0.0
    assert 29.0 < frame.temperature_c < 40.0
    expected = board.sensor.render(f3, 20_000.0, frequency_index=3, exposure_number=0)
    assert np.array_equal(frame.buckets, expected)
    assert camera.stats.frames == 1


def test_frames_come_in_order_one_per_index(rig):
    camera, board, _ = rig
    plan = [5, 1, 77, 5, 30]
    frames = list(camera.frames(plan, 47_000))
    assert [f.frequency_index for f in frames] == plan
    assert [f.frame_counter for f in frames] == [1, 2, 3, 4, 5]
    assert all(f.integration_time_us == 47_000.0 for f in frames)
    times = [f.timestamp_s for f in frames]
    assert times == sorted(times) and times[1] - times[0] >= 0.047
    # The repeated index got a new exposure, so new noise.
    assert not np.array_equal(frames[0].buckets, frames[3].buckets)
    assert camera.stats.frames == 5 and list(camera.frames([])) == []


def test_readout_of_one_frame_overlaps_the_exposure_of_the_next(rig):
    camera, board, link = rig
    list(camera.frames([3, 4, 5], 47_000))
    types = link.types()
    trigger_2 = [i for i, t in enumerate(types) if t == "TRIGGER"][1]
    header_1 = types.index("READ_FRAME_HEADER")
    assert trigger_2 < header_1  # frame 2 exposes while frame 1 is read
    chunks = [p for p in link.requests if p.type == PacketType.READ_CHUNK]
    assert len(chunks) == 3 * 8


def test_frames_are_deterministic_per_seed():
    runs = []
    for seed in (7, 7, 8):
        camera, _, _ = open_emulator(seed)
        runs.append([f.buckets for f in camera.frames([2, 40], 47_000)])
    assert all(np.array_equal(a, b) for a, b in zip(runs[0], runs[1], strict=True))
    assert not np.array_equal(runs[0][0], runs[2][0])


def test_an_abandoned_stream_leaves_the_camera_usable(rig):
    camera, board, _ = rig
    stream = camera.frames([3, 4, 5], 47_000)
    next(stream)
    stream.close()  # frame 2 is still exposing on the board
    frame = camera.capture_frame(6)
    assert frame.frequency_index == 6


def test_a_board_reset_between_captures_is_recovered(rig):
    camera, board, _ = rig
    camera.set_integration_time(10_000)
    camera.capture_frame(3)
    assert camera.write_register(Register.CONTROL, Control.SOFT_RESET) == 0
    frame = camera.capture_frame(4)
    assert frame.integration_time_us == 10_000.0  # re-programmed after the reset
    assert frame.frame_counter == 1  # the board's counters started again
    assert camera.stats.board_resets == 1
    assert camera.info.boot_id == board.boot_id


def test_a_reset_during_a_sweep_loses_nothing():
    # The ideal board: a retaken frame on the real one is taken warmer, so it differs.
    reference, _, _ = open_emulator(model="ideal")
    expected = [f.buckets for f in reference.frames(range(1, 9), 30_000)]
    camera, board, _ = open_emulator(model="ideal")
    got = []
    for frame in camera.frames(range(1, 9), 30_000):
        got.append(frame)
        if frame.frequency_index == 4:
            board.reset()  # frame 5 is exposing and is lost with the reset
    assert [f.frequency_index for f in got] == list(range(1, 9))
    assert all(np.array_equal(a, f.buckets) for a, f in zip(expected, got, strict=True))
    assert camera.stats.board_resets == 1 and camera.stats.retriggers == 1
    assert camera.stats.dropped_frames == 0 and camera.stats.corrupt_frames_passed == 0


def test_reprogram_restores_the_settings(rig):
    camera, board, _ = rig
    camera.set_integration_time(1234)
    camera.set_frequency(9)
    board.reset()
    camera.reprogram()
    assert camera.read_register(Register.INTEGRATION_CYCLES) == 1234 * 50
    assert camera.read_register(Register.FREQUENCY_INDEX) == 9
    assert camera.info.boot_id == board.boot_id


def test_status_and_registers(rig):
    camera, board, _ = rig
    status = camera.status()
    assert status.state == "idle" and status.flags == ["POWER_ON"] and status.boot_id == board.boot_id
    camera.capture_frame(2)
    status = camera.status()
    assert status.state == "ready" and status.last_frame_counter == 1 and status.uptime_s >= 0.047
    assert camera.write_register(Register.SCRATCH, 77) == 77 and camera.read_register(Register.SCRATCH) == 77
    with pytest.raises(BoardError, match="read-only") as refused:
        camera.write_register(Register.BOOT_ID, 5)
    assert refused.value.code == ErrorCode.READ_ONLY


def test_the_boards_own_range_check_is_reported_as_a_board_error(rig):
    camera, board, _ = rig
    # Bypass the camera's own check to see what the board says.
    with pytest.raises(BoardError, match=r"OUT_OF_RANGE \(0x04\) to SET_FREQUENCY: frequency index 78 outside 1\.\.77"):
        camera._session.transact(PacketType.SET_FREQUENCY, SetFrequencyRequest(78).pack())


def test_stats_is_a_frozen_snapshot(rig):
    camera, _, _ = rig
    stats = camera.stats
    assert isinstance(stats, Stats) and stats.frames == 0
    camera.capture_frame(1)
    assert stats.frames == 0 and camera.stats.frames == 1
    with pytest.raises(ValidationError, match="frozen"):
        stats.frames = 3
    assert set(Stats.model_fields) >= {
        "frames", "retries", "crc_errors", "timeouts", "resyncs", "reconnects",
        "dropped_frames", "corrupt_frames_passed",
    }


# -- life cycle ----------------------------------------------------------------------------------


def test_close_is_idempotent_and_final(rig):
    camera, _, _ = rig
    with camera:
        pass
    camera.close()
    with pytest.raises(DeviceError, match="the camera is closed"):
        camera.capture_frame(3)


def test_open_camera_from_a_url():
    assert mpitof.open_camera is mpitof.driver.open_camera and mpitof.Camera is Camera
    with mpitof.open_camera("emulator://paper?seed=2&response=none", timeout_s=0.5) as camera:
        frame = camera.capture_frame(10, 47_000)
        assert frame.buckets.shape == (4, 120, 160)
        transport = camera.transport
    with pytest.raises(TransportError, match="closed"):  # the camera closed its transport
        transport.write(b"x")


def test_open_camera_refuses_bad_urls_and_options():
    with pytest.raises(DeviceNotFound, match="unknown URL scheme"):
        mpitof.open_camera("bogus://x")
    with pytest.raises(SettingError, match="retries"):
        mpitof.open_camera("emulator://paper", retries=-3)


def test_real_time_capture():
    camera, board, _ = open_emulator(realtime="1")
    frame = camera.capture_frame(3, integration_time_us=5_000)
    assert frame.integration_time_us == 5_000.0 and not board.clock.simulated
    assert camera.stats.timeouts == 0
