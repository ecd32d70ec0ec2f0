"""The emulated board: registers, PLL, exposures on its clock, frame buffer, errors."""

from __future__ import annotations

import zlib

import numpy as np
import pytest

from mpitof.emulator import FaultyLink, make_board
from mpitof.emulator.board import Board
from mpitof.emulator.clock import RealTimeClock, SimulatedClock
from mpitof.emulator.pll import C_RANGE, M_RANGE, VCO_RANGE_HZ, best_setting
from mpitof.errors import ConfigError, SettingError
from mpitof.protocol import (
    BoardFlag,
    BoardState,
    ChunkReply,
    ChunkRequest,
    Control,
    Decoder,
    ErrorCode,
    ErrorReply,
    FrameHeader,
    FrameRequest,
    IdentifyReply,
    Packet,
    PacketType,
    Register,
    RegisterAddress,
    RegisterValue,
    SetFrequencyReply,
    SetFrequencyRequest,
    SetIntegrationReply,
    SetIntegrationRequest,
    StatusFlag,
    StatusReply,
    StatusRequest,
    TriggerReply,
    encode_packet,
)


class TinySensor:
    """A deterministic 4 x 2 sensor that records what it was asked to render."""

    width, height = 4, 2

    def __init__(self):
        self.calls: list[tuple[float, float, int, int]] = []

    def render(self, frequency_hz, integration_time_us, *, frequency_index, exposure_number=0, time_s=0.0,
               temperature_c=None):
        self.calls.append((frequency_hz, integration_time_us, frequency_index, exposure_number))
        q, y, x = np.indices((4, self.height, self.width))
        return (1000 * q + 100 * y + 10 * x + frequency_index + exposure_number).astype(np.uint16)


class Host:
    """Sends raw requests to a board and decodes its replies."""

    def __init__(self, board):
        self.board = board
        self.decoder = Decoder()
        self.seq = 0

    def send(self, ptype, payload=b"", *, seq=None, version=1) -> bytes:
        if seq is None:
            self.seq += 1
            seq = self.seq
        raw = encode_packet(ptype, seq, payload, version=version)
        self.board.write(raw)
        return raw

    def replies(self) -> list[Packet]:
        return [p for p in self.decoder.feed(self.board.read(1 << 22)) if isinstance(p, Packet)]

    def ask(self, ptype, payload=b"", layout=None, **kw):
        self.send(ptype, payload, **kw)
        (reply,) = self.replies()
        if reply.type == PacketType.ERROR:
            return ErrorReply.unpack(reply.payload)
        assert reply.type == ptype | 0x80
        return layout.unpack(reply.payload) if layout else reply

    def status(self, wait_us=0) -> StatusReply:
        return self.ask(PacketType.STATUS, StatusRequest(wait_us).pack(), StatusReply)

    def set_frequency(self, n):
        return self.ask(PacketType.SET_FREQUENCY, SetFrequencyRequest(n).pack(), SetFrequencyReply)

    def trigger(self):
        return self.ask(PacketType.TRIGGER, b"", TriggerReply)

    def header(self, counter):
        return self.ask(PacketType.READ_FRAME_HEADER, FrameRequest(counter).pack(), FrameHeader)

    def chunk(self, counter, index):
        return self.ask(PacketType.READ_CHUNK, ChunkRequest(counter, index).pack(), ChunkReply)

    def read_reg(self, address):
        return self.ask(PacketType.READ_REG, RegisterAddress(address).pack(), RegisterValue)

    def write_reg(self, address, value):
        return self.ask(PacketType.WRITE_REG, RegisterValue(address, value).pack(), RegisterValue)

    def expose(self, n) -> TriggerReply:
        self.set_frequency(n)
        shot = self.trigger()
        self.status(wait_us=2_000_000)
        return shot


@pytest.fixture
def board():
    return Board(TinySensor())


@pytest.fixture
def host(board):
    return Host(board)


def refused(reply, code):
    assert isinstance(reply, ErrorReply), reply
    assert reply.code == code, reply.describe()
    return reply.message


# -- identity and registers -----------------------------------------------------------------


def test_identify_reports_an_emulator_and_its_limits(host):
    info = host.ask(PacketType.IDENTIFY, b"", IdentifyReply)
    assert info.flags & BoardFlag.EMULATOR and info.serial_number.startswith("EMU")
    assert (info.sensor_width, info.sensor_height, info.buckets, info.adc_bits) == (4, 2, 4, 16)
    assert (info.min_frequency_index, info.max_frequency_index) == (1, 77)
    assert (info.base_frequency_hz, info.reference_clock_hz) == (793_700, 50_000_000)
    assert (info.min_integration_time_us, info.max_integration_time_us) == (1, 1_000_000)
    assert info.frame_buffer_depth == 2 and info.boot_id == host.board.boot_id != 0


def test_register_map_reads(host):
    assert host.read_reg(Register.FIRMWARE_VERSION).value == 0x010300
    assert host.read_reg(Register.PROTOCOL_VERSION).value == 0x0103
    assert host.read_reg(Register.BOARD_FLAGS).value == (
        BoardFlag.EMULATOR | BoardFlag.PHASE_SHIFT | BoardFlag.BUCKETS | BoardFlag.WINDOW | BoardFlag.LENS
    )
    assert host.read_reg(Register.BOOT_ID).value == host.board.boot_id
    assert host.read_reg(Register.FREQUENCY_INDEX).value == 0
    assert host.read_reg(Register.PLL_M).value == 0
    assert host.read_reg(Register.INTEGRATION_CYCLES).value == 2_350_000
    assert host.read_reg(Register.STATUS).value == BoardState.IDLE | StatusFlag.POWER_ON << 8
    assert host.read_reg(Register.TEMPERATURE_MC).value == 30_000
    assert host.read_reg(Register.CONTROL).value == 0


def test_register_writes_and_refusals(host):
    assert host.write_reg(Register.SCRATCH, 0xCAFEF00D).value == 0xCAFEF00D
    assert host.read_reg(Register.SCRATCH).value == 0xCAFEF00D
    assert "read-only" in refused(host.write_reg(Register.BOOT_ID, 1), ErrorCode.READ_ONLY)
    assert "0x1234" in refused(host.read_reg(0x1234), ErrorCode.BAD_ADDRESS)
    refused(host.write_reg(0x1234, 0), ErrorCode.BAD_ADDRESS)
    assert "undefined" in refused(host.write_reg(Register.CONTROL, 0x100), ErrorCode.OUT_OF_RANGE)
    refused(host.write_reg(Register.INTEGRATION_CYCLES, 10), ErrorCode.OUT_OF_RANGE)
    assert host.write_reg(Register.INTEGRATION_CYCLES, 50).value == 50


def test_frequency_index_register_programs_the_pll(host):
    assert host.write_reg(Register.FREQUENCY_INDEX, 40).value == 40
    reply = host.set_frequency(40)
    assert [host.read_reg(r).value for r in (Register.PLL_M, Register.PLL_N, Register.PLL_C)] == [
        reply.pll_m,
        reply.pll_n,
        reply.pll_c,
    ]
    refused(host.write_reg(Register.FREQUENCY_INDEX, 78), ErrorCode.OUT_OF_RANGE)


# -- PLL ------------------------------------------------------------------------------------


def test_every_index_gets_a_valid_pll_setting_slightly_off_n_f0(host):
    offsets = []
    for n in range(1, 78):
        reply = host.set_frequency(n)
        assert reply.frequency_index == n
        assert reply.frequency_hz == (50_000_000 * reply.pll_m) / (reply.pll_n * reply.pll_c)
        assert M_RANGE[0] <= reply.pll_m <= M_RANGE[1] and C_RANGE[0] <= reply.pll_c <= C_RANGE[1]
        assert VCO_RANGE_HZ[0] <= 50e6 * reply.pll_m / reply.pll_n <= VCO_RANGE_HZ[1]
        assert 50e6 / reply.pll_n >= 5e6
        offsets.append(reply.frequency_hz / (n * 793_700) - 1)
    offsets = np.abs(offsets)
    assert offsets.max() < 65e-6  # within 65 ppm of n * f0 (docs/protocol.md: 62 ppm)
    assert (offsets > 0).sum() > 70  # and almost never exact


@pytest.mark.parametrize("n", [0, 78, 65535])
def test_frequency_index_out_of_range(host, n):
    assert "outside 1..77" in refused(host.set_frequency(n), ErrorCode.OUT_OF_RANGE)


def test_pll_refuses_impossible_requests():
    with pytest.raises(SettingError, match="outside 1 Hz..650 MHz"):
        best_setting(0, 50_000_000)
    with pytest.raises(SettingError, match="reference"):
        best_setting(1_000_000, 1000)


# -- integration time ----------------------------------------------------------------------------


def test_integration_time_is_rounded_to_clock_cycles(host):
    reply = host.ask(PacketType.SET_INTEGRATION, SetIntegrationRequest(47_000_010).pack(), SetIntegrationReply)
    assert reply.integration_cycles == 2_350_001  # 47 000.010 us at 50 MHz: half a cycle rounds up
    assert reply.integration_time_us == 2_350_001 / 50
    for ns in (0, 999, 1_000_000_001):
        assert "outside 1000..1000000000 ns" in refused(
            host.ask(PacketType.SET_INTEGRATION, SetIntegrationRequest(ns).pack()), ErrorCode.OUT_OF_RANGE
        )


# -- exposures, buffer, long poll ------------------------------------------------------------------


def test_trigger_needs_a_frequency(host):
    assert "SET_FREQUENCY first" in refused(host.trigger(), ErrorCode.NOT_CONFIGURED)


def test_exposure_runs_on_the_clock_and_settings_are_busy_meanwhile(host, board):
    host.set_frequency(5)
    shot = host.trigger()
    assert (shot.frame_counter, shot.frequency_index, shot.integration_cycles) == (1, 5, 2_350_000)
    status = host.status()
    assert status.state == BoardState.EXPOSING and status.exposing_frame_counter == 1
    assert status.remaining_us == 47_000
    assert "while frame 1 is exposing" in refused(host.set_frequency(6), ErrorCode.BUSY)
    refused(host.trigger(), ErrorCode.BUSY)
    refused(host.ask(PacketType.SET_INTEGRATION, SetIntegrationRequest(10_000).pack()), ErrorCode.BUSY)
    refused(host.write_reg(Register.CONTROL, Control.TRIGGER), ErrorCode.BUSY)
    assert board.clock.now() == 0.0  # nothing waited yet
    board.clock.sleep(0.047)
    status = host.status()
    assert status.state == BoardState.READY and status.last_frame_counter == 1


def test_status_long_poll_jumps_a_simulated_clock_to_the_end_of_the_exposure(host, board):
    host.set_frequency(5)
    host.trigger()
    board.clock.sleep(0.010)
    status = host.status(wait_us=1_000_000)
    assert status.state == BoardState.READY and status.uptime_us == 47_000
    assert board.clock.now() == pytest.approx(0.047)


def test_status_long_poll_ends_at_its_wait(host, board):
    host.set_frequency(5)
    host.trigger()
    status = host.status(wait_us=20_000)
    assert status.state == BoardState.EXPOSING and status.remaining_us == 27_000
    refused(host.status(wait_us=2_000_001), ErrorCode.OUT_OF_RANGE)


def test_a_new_request_releases_a_held_status_at_once(host, board):
    host.set_frequency(5)
    host.trigger()
    host.send(PacketType.STATUS, StatusRequest(1_000_000).pack())
    host.send(PacketType.IDENTIFY)
    first, second = host.replies()
    assert first.type == PacketType.STATUS_REPLY and second.type == PacketType.IDENTIFY_REPLY
    assert StatusReply.unpack(first.payload).state == BoardState.EXPOSING
    assert board.clock.now() == 0.0


def test_real_time_exposure_completes(host):
    board = Board(TinySensor(), clock=RealTimeClock())
    host = Host(board)
    host.set_frequency(5)
    host.ask(PacketType.SET_INTEGRATION, SetIntegrationRequest(2_000_000).pack())  # 2 ms
    host.trigger()
    host.send(PacketType.STATUS, StatusRequest(500_000).pack())
    replies = []
    while not replies:
        replies = host.replies()
        board.clock.sleep(0.0005)
    assert StatusReply.unpack(replies[0].payload).last_frame_counter == 1


def test_overlap_keeps_the_last_two_frames(host, board):
    one = host.expose(3)
    second_frequency = host.set_frequency(4)
    two = host.trigger()  # exposing frame 2 while frame 1 is read out
    assert two.frame_counter == 2
    head = host.header(one.frame_counter)
    assert head.frequency_index == 3 and head.frame_counter == 1
    assert host.chunk(1, 0).frame_counter == 1
    host.status(wait_us=2_000_000)
    host.set_frequency(5)
    host.trigger()
    assert host.header(1).frame_counter == 1  # still there while frame 3 exposes
    host.status(wait_us=2_000_000)
    assert "frames held: 2, 3" in refused(host.header(1), ErrorCode.NO_SUCH_FRAME)
    assert host.header(2).frequency_hz == second_frequency.frequency_hz
    assert not host.status().flags & StatusFlag.FRAME_OVERWRITTEN  # frame 1 had been read


def test_an_unread_frame_pushed_out_sets_frame_overwritten(host):
    for n in (3, 4, 5):
        host.expose(n)
    assert host.status().flags & StatusFlag.FRAME_OVERWRITTEN
    host.write_reg(Register.CONTROL, Control.CLEAR_FLAGS)
    assert host.status().flags == 0


def test_frame_header_and_data_describe_the_exposure(host, board):
    board.clock.sleep(100.0)
    shot = host.expose(7)
    header = host.header(shot.frame_counter)
    assert header.timestamp_us == 100_000_000 and header.temperature_mc > 30_000
    assert (header.width, header.height, header.buckets, header.bytes_per_sample) == (4, 2, 4, 2)
    assert (header.total_bytes, header.chunk_count, header.chunk_size_bytes) == (64, 1, 19_200)
    chunk = host.chunk(shot.frame_counter, 0)
    data = bytes(chunk.data)
    expected = TinySensor().render(0, 0, frequency_index=7)
    assert np.array_equal(np.frombuffer(data, "<u2").reshape(4, 2, 4), expected)
    assert header.frame_crc32 == zlib.crc32(data)
    assert "chunks 0..0, not 1" in refused(host.chunk(shot.frame_counter, 1), ErrorCode.NO_SUCH_CHUNK)
    assert bytes(host.chunk(shot.frame_counter, 0).data) == data  # retransmits are identical


def test_frames_render_on_readout_not_at_completion(host, board):
    host.expose(3)
    assert board.sensor.calls == []  # the next trigger is not delayed by the render
    host.header(1)
    host.chunk(1, 0)
    assert len(board.sensor.calls) == 1  # rendered once, for header and chunks alike


def test_repeated_exposures_get_new_exposure_numbers(host, board):
    host.expose(3)
    host.expose(3)
    assert bytes(host.chunk(1, 0).data) != bytes(host.chunk(2, 0).data)
    host.expose(4)
    host.header(3)  # frames are rendered when first read out
    assert [call[2:] for call in board.sensor.calls] == [(3, 0), (3, 1), (4, 0)]
    assert board.sensor.calls[0][0] == host.set_frequency(3).frequency_hz
    assert board.sensor.calls[0][1] == 47_000.0


def test_a_chunked_160_by_120_frame():
    board = Board(type("Big", (TinySensor,), {"width": 160, "height": 120})())
    host = Host(board)
    shot = host.expose(2)
    header = host.header(shot.frame_counter)
    assert (header.total_bytes, header.chunk_count) == (153_600, 8)
    data = b"".join(bytes(host.chunk(1, i).data) for i in range(8))
    frame = np.frombuffer(data, "<u2").reshape(4, 120, 160)
    assert frame[3, 119, 159] == (3000 + 11900 + 1590 + 2) & 0xFFFF


# -- retransmission, damaged and malformed requests --------------------------------------------


def test_a_retransmitted_trigger_is_answered_from_the_cache(host, board):
    host.set_frequency(3)
    raw = host.send(PacketType.TRIGGER)
    first = host.replies()
    board.write(raw)  # the same bytes again: a retransmission
    again = host.replies()
    assert first == again and board.exposures_started == 1 and board.counters["cache_hits"] == 1
    refused(host.trigger(), ErrorCode.BUSY)  # a new request (new seq) is executed


def test_identify_clears_the_reply_cache(host, board):
    host.set_frequency(3)
    host.set_frequency(4)  # seq 2
    host.ask(PacketType.IDENTIFY)
    host.send(PacketType.SET_FREQUENCY, SetFrequencyRequest(4).pack(), seq=2)
    host.replies()
    assert board.counters["cache_hits"] == 0


def test_a_damaged_request_gets_bad_crc_with_its_seq(host):
    raw = bytearray(encode_packet(PacketType.SET_FREQUENCY, 42, SetFrequencyRequest(3).pack()))
    raw[11] ^= 0x01
    host.board.write(bytes(raw))
    (reply,) = host.replies()
    assert reply.seq == 42
    assert refused(ErrorReply.unpack(reply.payload), ErrorCode.BAD_CRC) == "packet CRC-32 check failed"
    assert host.read_reg(Register.FREQUENCY_INDEX).value == 0


def test_malformed_requests(host):
    assert "must be 4 bytes, got 3" in refused(host.ask(PacketType.STATUS, b"abc"), ErrorCode.BAD_LENGTH)
    refused(host.ask(PacketType.IDENTIFY, b"x"), ErrorCode.BAD_LENGTH)
    refused(host.ask(PacketType.STATUS_REPLY, bytes(32)), ErrorCode.UNKNOWN_COMMAND)
    refused(host.ask(0x55), ErrorCode.UNKNOWN_COMMAND)
    host.send(PacketType.IDENTIFY, version=2)
    (reply,) = host.replies()
    assert reply.version == 1
    assert "speaks 1" in refused(ErrorReply.unpack(reply.payload), ErrorCode.BAD_VERSION)


def test_garbage_between_requests_is_skipped(host, board):
    board.write(b"\xa5\x5a\x00 noise \xff")
    assert host.status().state == BoardState.IDLE


# -- reset ------------------------------------------------------------------------------------------


def test_reset_is_a_power_cycle(host, board):
    old_boot = board.boot_id
    host.ask(PacketType.SET_INTEGRATION, SetIntegrationRequest(10_000).pack())
    host.expose(3)
    host.write_reg(Register.CONTROL, Control.CLEAR_FLAGS)
    host.send(PacketType.IDENTIFY)  # its reply is still queued: a power cycle drops it
    board.reset()
    assert board.read(1 << 20) == b""
    status = host.status()
    assert status.boot_id == board.boot_id != old_boot
    assert (status.state, status.last_frame_counter, status.flags) == (BoardState.IDLE, 0, StatusFlag.POWER_ON)
    assert host.read_reg(Register.INTEGRATION_CYCLES).value == 2_350_000
    refused(host.header(1), ErrorCode.NO_SUCH_FRAME)
    refused(host.trigger(), ErrorCode.NOT_CONFIGURED)
    assert host.expose(3).frame_counter == 1
    host.header(1)
    assert board.sensor.calls[-1][3] == 0  # exposure numbers start again


def test_soft_reset_sends_its_reply_first(host, board):
    old_boot = board.boot_id
    assert host.write_reg(Register.CONTROL, Control.SOFT_RESET).value == 0
    assert board.boot_id != old_boot and board.counters["resets"] == 1


def test_boot_ids_are_reproducible():
    a, b = Board(TinySensor(), seed=3), Board(TinySensor(), seed=3)
    a.reset()
    b.reset()
    assert a.boot_id == b.boot_id != Board(TinySensor(), seed=4).boot_id


def test_temperature_drifts_slowly_upwards(board):
    first = board.temperature_mc()
    board.clock.sleep(600)
    later = board.temperature_mc()
    assert 30_000 <= first < later < 37_000


def test_board_parameters_are_checked():
    with pytest.raises(SettingError, match="serial number"):
        Board(TinySensor(), serial_number="")
    with pytest.raises(SettingError, match="chunk size 1000"):
        Board(TinySensor(), chunk_size_bytes=1000)
    with pytest.raises(SettingError, match="firmware version"):
        Board(TinySensor(), firmware_version=(1, 2, 300))


# -- clocks ---------------------------------------------------------------------------------------


def test_simulated_clock():
    clock = SimulatedClock()
    clock.sleep(1.5)
    clock.advance_to(1.0)  # the past is ignored
    assert clock.now() == 1.5
    clock.advance_to(2.0)
    assert clock.now() == 2.0
    with pytest.raises(SettingError, match="must be >= 0"):
        clock.sleep(-1)


def test_real_time_clock_moves_forward():
    clock = RealTimeClock()
    t0 = clock.now()
    clock.sleep(0.001)
    assert clock.now() > t0 and not clock.simulated


# -- make_board ---------------------------------------------------------------------------------------


def test_make_board_defaults_to_the_paper_scene():
    board = make_board()
    assert isinstance(board, Board)
    assert (board.sensor.width, board.sensor.height) == (160, 120)
    assert board.clock.simulated and board.serial_number == "EMU-00000001"


def test_make_board_options():
    board = make_board(
        "paper",
        {"seed": "4", "realtime": "1", "serial": "EMU-LAB", "chunk_bytes": "4096",
         "firmware": "2.3.4", "response": "none", "wall_distance_m": "9.5"},
    )
    assert board.seed == 4 and board.sensor.seed == 4 and not board.clock.simulated
    assert board.serial_number == "EMU-LAB" and board.chunk_size_bytes == 4096
    assert board.firmware_version == (2, 3, 4)
    assert board.sensor.response.cable_offset_m == 0.0
    assert 9.5 in board.sensor.depth_m


def test_make_board_with_faults_wraps_the_board():
    link = make_board("paper", {"faults": "flip:0.1,reset_at:3"})
    assert isinstance(link, FaultyLink) and link.plan.flip == 0.1 and link.plan.reset_at == 3
    assert link.on_disconnect is None and link.clock is link.board.clock


@pytest.mark.parametrize(
    ("options", "message"),
    [
        ({"sed": "1"}, r"unknown emulator option 'sed'; valid options: seed, realtime, faults"),
        ({"seed": "x"}, r"seed='x': expected an integer"),
        ({"seed": "-1"}, r"seed=-1: must be >= 0"),
        ({"realtime": "yes"}, r"realtime='yes': expected one of 0, 1"),
        ({"response": "ideal"}, r"expected one of default, none"),
        ({"firmware": "1.2"}, r"MAJOR.MINOR.PATCH"),
        ({"chunk_bytes": "7"}, r"chunk size 7"),
        ({"serial": "X" * 17}, r"serial number"),
        ({"faults": "flop:0.1"}, r"unknown fault kind 'flop'; valid kinds: flip, drop"),
        ({"faults": "flip:2"}, r"flip: Input should be less than or equal to 1"),
        ({"faults": "disconnect_at:4"}, r"disconnect faults need the emulator\+usb transport"),
        ({"wall_distance_m": "-3"}, r"wall_distance_m"),
    ],
)
def test_make_board_refuses_bad_options(options, message):
    with pytest.raises(ConfigError, match=message):
        make_board("paper", options)


def test_make_board_unknown_scene():
    with pytest.raises(ConfigError, match="unknown scene 'nowhere'"):
        make_board("nowhere")


def test_make_board_allows_disconnects_for_a_capable_transport():
    link = make_board("paper", {"faults": "disconnect_at:4"}, disconnect_capable=True)
    assert link.plan.disconnect_at == 4
