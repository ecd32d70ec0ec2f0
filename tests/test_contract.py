"""The contract every device path must keep, whatever carries the bytes.

Each test runs once per transport path to the emulator (in-process, a pty through
pyserial, TCP through pyserial's ``socket://``, the pyusb backend through
``usb.core.find``) and, with ``--device-url URL``, against the real board.
"""

from __future__ import annotations

import numpy as np
import pytest
from conftest import EMULATED_URLS

import mpitof
from mpitof.errors import SettingError
from mpitof.protocol import Register

INDICES = (1, 2, 38, 77)


@pytest.fixture(scope="module")
def camera(contract_url):
    with mpitof.open_camera(contract_url) as cam:
        yield cam


def _emulated(url: str) -> bool:
    return url.startswith("emulator")


def test_identifies_the_board(camera, contract_url):
    info = camera.info
    assert (info.width, info.height, info.buckets, info.adc_bits) == (160, 120, 4, 16)
    assert info.base_frequency_hz == pytest.approx(0.7937e6, rel=1e-4)
    assert info.min_frequency_index == 1 and info.max_frequency_index == 77
    assert 0 < info.min_integration_time_us < 47_000 < info.max_integration_time_us
    assert info.serial_number
    assert info.protocol_version.startswith("1.")
    assert info.is_emulator == _emulated(contract_url)


def test_frequency_is_set_and_read_back(camera):
    f0 = camera.info.base_frequency_hz
    for n in INDICES:
        synthesized = camera.set_frequency(n)
        assert synthesized == pytest.approx(n * f0, rel=1e-3)
        assert camera.read_register(Register.FREQUENCY_INDEX) == n


def test_integration_time_is_set_and_read_back(camera):
    info = camera.info
    tick_us = 1e6 / info.reference_clock_hz
    for requested in (info.min_integration_time_us, 47_000.0, 123.456, info.max_integration_time_us):
        applied = camera.set_integration_time(requested)
        assert abs(applied - requested) <= tick_us
        cycles = camera.read_register(Register.INTEGRATION_CYCLES)
        assert cycles * tick_us == pytest.approx(applied, abs=1e-9 * max(applied, 1.0))


def test_scratch_register_round_trip(camera):
    for value in (0, 0xDEADBEEF, 0xFFFFFFFF):
        assert camera.write_register(Register.SCRATCH, value) == value
        assert camera.read_register(Register.SCRATCH) == value


@pytest.mark.parametrize(
    "setting, value",
    [("frequency", 0), ("frequency", 78), ("frequency", -1), ("integration", 0.0),
     ("integration", 1_000_001.0)],
)
def test_out_of_range_settings_are_refused_before_sending(camera, setting, value):
    before = camera.stats
    camera.set_frequency(5)
    sent_before = camera.read_register(Register.FREQUENCY_INDEX)
    with pytest.raises(SettingError, match="range"):
        if setting == "frequency":
            camera.set_frequency(value)
        else:
            camera.set_integration_time(value)
    assert camera.read_register(Register.FREQUENCY_INDEX) == sent_before
    assert camera.stats.retries == before.retries


def test_frames_at_several_indices_have_the_right_shape_and_header(camera):
    integration = camera.set_integration_time(47_000.0)
    expected_hz = {n: camera.set_frequency(n) for n in INDICES}
    frames = list(camera.frames(INDICES, integration_time_us=47_000.0))
    assert [f.frequency_index for f in frames] == list(INDICES)
    for frame in frames:
        assert frame.buckets.shape == (4, 120, 160)
        assert frame.buckets.dtype == np.uint16
        assert frame.frequency_hz == expected_hz[frame.frequency_index]
        assert frame.integration_time_us == integration
        assert -40.0 <= frame.temperature_c <= 125.0
        assert frame.buckets.any()
    counters = [f.frame_counter for f in frames]
    stamps = [f.timestamp_s for f in frames]
    assert counters == sorted(set(counters))
    assert stamps == sorted(stamps)
    single = camera.capture_frame(20)
    assert single.frequency_index == 20 and single.frame_counter > counters[-1]
    stats = camera.stats
    assert stats.frames >= len(INDICES) + 1
    assert stats.dropped_frames == 0 and stats.corrupt_frames_passed == 0


def test_status_reports_a_board_at_rest(camera):
    status = camera.status()
    assert status.state in ("idle", "ready")  # ready: a completed frame is buffered
    assert status.boot_id == camera.info.boot_id
    assert status.uptime_s >= 0.0


def test_frames_are_identical_across_transports():
    """Same scene, seed and requests: the same bits over every path."""
    captured = {}
    for name, url in EMULATED_URLS.items():
        with mpitof.open_camera(url) as cam:
            captured[name] = list(cam.frames([3, 50], integration_time_us=47_000.0))
    reference = captured.pop("inprocess")
    for name, frames in captured.items():
        for ours, theirs in zip(frames, reference, strict=True):
            np.testing.assert_array_equal(ours.buckets, theirs.buckets, err_msg=name)
            assert (ours.frequency_hz, ours.integration_time_us, ours.frame_counter) == (
                theirs.frequency_hz, theirs.integration_time_us, theirs.frame_counter
            ), name
