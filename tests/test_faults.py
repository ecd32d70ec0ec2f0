"""Fault injection: every fault kind is recovered with frames bit-identical to a clean run."""

from __future__ import annotations

import numpy as np
import pytest

import mpitof
from mpitof.driver import Camera
from mpitof.driver.transports.inprocess import InProcessTransport
from mpitof.emulator import FaultPlan, FaultyLink, make_board
from mpitof.errors import BoardNotResponding, ConfigError, FrameLostError, ProtocolError, TransportError
from mpitof.protocol import Decoder, Packet, PacketType, encode_packet

PLAN = list(range(1, 11))
INTEGRATION_US = 30_000.0


def capture(spec: str, *, plan=PLAN, seed: int = 1, fault_seed: int = 5, **camera_options):
    # The ideal board: on the real one a fault's extra board time warms the sensor,
    # and a warmer frame is (rightly) not bit-identical to the clean run's.
    options = {"seed": str(seed), "fault_seed": str(fault_seed), "model": "ideal"}
    if spec:
        options["faults"] = spec
    link = make_board("paper", options, disconnect_capable="disconnect" in spec)
    camera = Camera(InProcessTransport(link), backoff_s=0.001, **camera_options)
    frames = list(camera.frames(plan, INTEGRATION_US))
    return frames, camera.stats, link


@pytest.fixture(scope="module")
def clean():
    frames, stats, _ = capture("")
    assert stats.retries == 0 and stats.resyncs == 0
    return frames


def assert_identical(frames, clean, plan=PLAN):
    assert [f.frequency_index for f in frames] == list(plan)
    for got, want in zip(frames, clean, strict=True):
        assert np.array_equal(got.buckets, want.buckets)
        assert (got.frequency_hz, got.integration_time_us) == (want.frequency_hz, want.integration_time_us)


@pytest.mark.parametrize(
    ("spec", "link_counter", "evidence"),
    [
        ("flip:0.15", "flipped", ("crc_errors", "retries")),
        ("drop:0.15", "dropped", ("timeouts", "retries")),
        ("dup:0.15", "duplicated", ("retries",)),
        ("garbage:0.3", "garbage_bytes", ("resyncs", "skipped_bytes")),
        ("stall:0.1", "stalled", ("timeouts", "stale_replies")),
        ("flip_up:0.15", "flipped_up", ("crc_errors", "retries")),
        ("drop_up:0.15", "dropped_up", ("retries",)),
        ("dup_up:0.15", "duplicated_up", ("retries",)),
        ("reset_at:4", "resets", ("board_resets", "retriggers")),
        ("disconnect_at:6,disconnect_s:1.5", "disconnects", ("reconnects",)),
    ],
)
def test_each_fault_is_recovered_bit_identically(clean, spec, link_counter, evidence):
    frames, stats, link = capture(spec)
    assert_identical(frames, clean)
    assert getattr(link.counters, link_counter) > 0
    for name in evidence:
        assert getattr(stats, name) > 0, (name, stats)
    assert stats.frames == len(PLAN)
    assert stats.dropped_frames == 0 and stats.corrupt_frames_passed == 0


def test_everything_at_once(clean):
    spec = "flip:0.05,drop:0.05,dup:0.05,garbage:0.05,stall:0.03,flip_up:0.05,reset_at:3,disconnect_at:7"
    frames, stats, link = capture(spec)
    assert_identical(frames, clean)
    assert stats.board_resets == 1 and stats.reconnects == 1
    assert link.counters.resets == 1 and link.counters.disconnects == 1


@pytest.mark.slow
def test_the_example_url_of_the_issue_over_a_full_sweep():
    spec = "flip:1e-4,drop:1e-4,dup:1e-4,stall:0.01,reset_at:30,disconnect_at:40"
    clean, _, _ = capture("", plan=range(1, 46))
    frames, stats, link = capture(spec, plan=range(1, 46))
    assert_identical(frames, clean, plan=range(1, 46))
    assert stats.board_resets == 1 and stats.reconnects == 1


def test_fault_positions_are_deterministic():
    first = capture("flip:0.1,drop:0.1,stall:0.05", fault_seed=9)
    second = capture("flip:0.1,drop:0.1,stall:0.05", fault_seed=9)
    # The faults land on the same packets; how many bytes a resync skips can differ
    # by one, when a reply's last byte and a timeout race in wall-clock time (and so
    # can the bytes read).
    same = second[1].model_copy(
        update={"skipped_bytes": first[1].skipped_bytes, "bytes_received": first[1].bytes_received}
    )
    assert first[1] == same and first[2].counters == second[2].counters
    assert abs(first[1].skipped_bytes - second[1].skipped_bytes) <= 2
    third = capture("flip:0.1,drop:0.1,stall:0.05", fault_seed=10)
    assert third[2].counters != first[2].counters


# -- where recovery is impossible ------------------------------------------------------------


def _open_then_break(plan: FaultPlan, **camera_options):
    board = make_board("paper", {"seed": "1"})
    link = FaultyLink(board, FaultPlan())
    camera = Camera(InProcessTransport(link), retries=3, **camera_options)
    link.plan = plan  # from now on every packet is hit
    return camera


def test_dense_faults_during_a_sweep_raise_naming_the_lost_frame():
    board = make_board("paper", {"seed": "1"})
    link = FaultyLink(board, FaultPlan())
    camera = Camera(InProcessTransport(link), retries=3)
    stream = camera.frames([4, 9, 12], INTEGRATION_US)
    assert next(stream).frequency_index == 4
    link.plan = FaultPlan(flip=1.0)
    with pytest.raises(FrameLostError, match=r"frame at frequency index 9 was lost after 1 of 3 frames") as lost:
        next(stream)
    assert isinstance(lost.value.__cause__, ProtocolError)
    assert camera.stats.dropped_frames == 0 and camera.stats.corrupt_frames_passed == 0


def test_a_board_whose_replies_never_arrive_is_not_responding():
    camera = _open_then_break(FaultPlan(drop=1.0))
    with pytest.raises(BoardNotResponding, match=r"SET_FREQUENCY \(seq \d+\) failed 4 times"):
        camera.set_frequency(5)
    assert camera.stats.timeouts == 4


class ResetAfterTrigger:
    """A board-like link that power-cycles the board after every exposure starts."""

    def __init__(self, board):
        self.board = board
        self.clock = board.clock

    def write(self, data):
        before = self.board.exposures_started
        self.board.write(data)
        if self.board.exposures_started != before:
            pending = self.board.read(1 << 20)
            self.board.reset()
            self._held = pending
        else:
            self._held = b""

    def read(self, max_bytes):
        held, self._held = getattr(self, "_held", b""), b""
        return held + self.board.read(max_bytes)

    def reset(self):
        self.board.reset()


def test_a_board_that_resets_at_every_trigger_loses_the_frame_with_a_clear_error():
    camera = Camera(InProcessTransport(ResetAfterTrigger(make_board("paper"))), retries=2)
    with pytest.raises(FrameLostError, match="frequency index 3 was lost 3 times"):
        camera.capture_frame(3, INTEGRATION_US)


def test_a_link_that_stays_down_is_a_transport_error():
    link = make_board("paper", {"faults": "disconnect_at:1,disconnect_s:60"}, disconnect_capable=True)
    camera = Camera(InProcessTransport(link), backoff_s=0.001, reconnect_timeout_s=0.05)
    with pytest.raises(FrameLostError, match="frequency index 2 was lost after 0 of 1 frames") as lost:
        camera.capture_frame(2)
    assert isinstance(lost.value.__cause__, TransportError)
    assert "could not be re-opened within 0.05 s" in str(lost.value)


# -- the fault plan and the link themselves --------------------------------------------------------


def test_fault_plan_parsing():
    plan = FaultPlan.parse(" flip:1e-4, drop:0.5 ,reset_at:30,disconnect_at:40,disconnect_s:2.5,")
    assert (plan.flip, plan.drop, plan.reset_at, plan.disconnect_at, plan.disconnect_s) == (1e-4, 0.5, 30, 40, 2.5)
    assert FaultPlan.parse("") == FaultPlan() and not FaultPlan().any_packet_faults
    for spec, match in [
        ("flip", "needs a value"),
        ("flip:x", "flip: Input should be a valid number"),
        ("flip:0.1,flip:0.2", "given twice"),
        ("reset_at:0", "reset_at: Input should be greater than or equal to 1"),
        ("wobble:1", "unknown fault kind 'wobble'; valid kinds: flip, drop, dup, garbage, stall"),
    ]:
        with pytest.raises(ConfigError, match=match):
            FaultPlan.parse(spec)


def test_a_disconnect_plan_needs_a_capable_transport():
    board = make_board("paper")
    with pytest.raises(ConfigError, match=r"disconnect faults need the emulator\+usb transport"):
        FaultyLink(board, FaultPlan(disconnect_at=3))


def test_a_stalled_reply_arrives_after_the_next_request():
    board = make_board("paper")
    link = FaultyLink(board, FaultPlan(stall=1.0))
    link.write(encode_packet(PacketType.IDENTIFY, 1))
    assert link.read(1 << 20) == b""
    link.plan = FaultPlan()
    link.write(encode_packet(PacketType.IDENTIFY, 2))
    replies = [p for p in Decoder().feed(link.read(1 << 20)) if isinstance(p, Packet)]
    assert [p.seq for p in replies] == [1, 2]


def test_link_reset_drops_bytes_in_flight():
    board = make_board("paper")
    link = FaultyLink(board, FaultPlan(flip=0.5))
    link.write(encode_packet(PacketType.IDENTIFY, 1))
    link.reset()
    assert link.read(1 << 20) == b"" and board.boot_count == 2


# -- through real transports -----------------------------------------------------------------------


@pytest.mark.parametrize("scheme", ["emulator+pty", pytest.param("emulator+tcp", marks=pytest.mark.slow)])
def test_faults_over_a_real_serial_path(clean, scheme):
    url = f"{scheme}://paper?seed=1&model=ideal&fault_seed=3&faults=flip:0.05,garbage:0.1,dup:0.03,reset_at:4"
    with mpitof.open_camera(url, timeout_s=0.2, backoff_s=0.001) as camera:
        frames = list(camera.frames(PLAN[:6], INTEGRATION_US))
        stats = camera.stats
    assert_identical(frames, clean[:6], plan=PLAN[:6])
    assert stats.board_resets == 1 and stats.retries > 0 and stats.resyncs > 0


def test_disconnect_over_the_usb_path(clean):
    url = "emulator+usb://paper?seed=1&model=ideal&faults=disconnect_at:3,disconnect_s:0.2,flip:0.05"
    try:
        camera = mpitof.open_camera(url, timeout_s=0.2, backoff_s=0.02)
    except ConfigError as exc:  # the USB path must pass disconnect_capable=True to make_board
        pytest.fail(f"emulator+usb refuses disconnect faults: {exc}")
    with camera:
        frames = list(camera.frames(PLAN[:5], INTEGRATION_US))
        stats = camera.stats
    assert_identical(frames, clean[:5], plan=PLAN[:5])
    assert stats.reconnects == 1
