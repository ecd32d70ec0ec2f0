"""The region of interest read out at the sensor: protocol 1.2's readout window, the
emulator's windowed render, the driver, the sweep file, the CLI and every tool that
reads a windowed file (inspect, solve, plot, and a calibration cropped to the window)."""

from __future__ import annotations

import dataclasses
import io
from contextlib import redirect_stderr, redirect_stdout

import h5py
import numpy as np
import pytest

import mpitof
from mpitof.calibration import prepare
from mpitof.cli.main import main
from mpitof.emulator import make_board
from mpitof.errors import InvalidSweepFile, SettingError
from mpitof.protocol import (
    MINOR_2_REGISTERS,
    BoardFlag,
    Decoder,
    ErrorCode,
    ErrorReply,
    FrameHeader,
    IdentifyReply,
    PacketType,
    Register,
    RegisterAddress,
    RegisterValue,
    encode_packet,
    pack_span,
    unpack_span,
)

SMALL = "width=32&height=24"
URL = f"emulator://paper?seed=3&{SMALL}&model=ideal"
WINDOW = (4, 20, 6, 18)  # x0, x1, y0, y1: 16 x 12 of the 32 x 24 sensor


def ask(board, ptype, payload=b"", seq=1):
    board.write(encode_packet(ptype, seq, payload))
    (packet,) = list(Decoder().feed(board.read(1 << 20)))
    return packet


def crop(array, window=WINDOW):
    x0, x1, y0, y1 = window
    return array[..., y0:y1, x0:x1]


def run_cli(*argv):
    out, err = io.StringIO(), io.StringIO()
    with redirect_stdout(out), redirect_stderr(err):
        code = main(list(argv))
    return code, out.getvalue(), err.getvalue()


# -- the codec ----------------------------------------------------------------------------------


def test_a_windowed_header_carries_the_window_after_the_1_1_layout():
    plain = FrameHeader.unpack(bytes(64))
    assert plain.window is None and len(plain.pack()) == 64
    windowed = dataclasses.replace(plain, width=80, height=60, window=(40, 120, 30, 90))
    packed = windowed.pack()
    assert len(packed) == 72 and packed[:64] == dataclasses.replace(windowed, window=None).pack()
    assert np.frombuffer(packed[64:], "<u2").tolist() == [40, 120, 30, 90]
    assert FrameHeader.unpack(packed) == windowed
    assert unpack_span(pack_span(40, 120)) == (40, 120) and pack_span(1, 3) == 0x0003_0001


# -- the board ----------------------------------------------------------------------------------


def test_a_1_2_board_declares_the_window_and_starts_with_the_whole_sensor():
    board = make_board("flat", {"seed": "1", "width": "32", "height": "24", "firmware": "1.2.0"})
    info = IdentifyReply.unpack(ask(board, PacketType.IDENTIFY).payload)
    assert (info.protocol_minor, info.flags & BoardFlag.WINDOW) == (2, BoardFlag.WINDOW)
    assert board._core.register(Register.WINDOW_X) == pack_span(0, 32)
    assert board._core.register(Register.WINDOW_Y) == pack_span(0, 24)


@pytest.mark.parametrize(
    ("address", "span", "message"),
    [
        (Register.WINDOW_X, (0, 33), "readout window x 0..33 outside the sensor's 0..32 (need x0 < x1 <= 32)"),
        (Register.WINDOW_X, (10, 10), "readout window x 10..10 outside the sensor's 0..32"),
        (Register.WINDOW_Y, (20, 5), "readout window y 20..5 outside the sensor's 0..24 (need y0 < y1 <= 24)"),
    ],
)
def test_the_board_refuses_a_window_outside_the_sensor_naming_the_range(address, span, message):
    board = make_board("flat", {"seed": "1", "width": "32", "height": "24"})
    reply = ask(board, PacketType.WRITE_REG, RegisterValue(address, pack_span(*span)).pack())
    error = ErrorReply.unpack(reply.payload)
    assert reply.type == PacketType.ERROR and error.code == ErrorCode.OUT_OF_RANGE
    assert error.message.startswith(message)
    assert board._core.window() is None  # nothing changed


def test_a_1_1_board_has_no_window_registers():
    board = make_board("flat", {"seed": "1", "firmware": "1.1.0"})
    info = IdentifyReply.unpack(ask(board, PacketType.IDENTIFY).payload)
    assert info.protocol_minor == 1 and not info.flags & BoardFlag.WINDOW
    assert info.flags & BoardFlag.PHASE_SHIFT  # still a 1.1 board
    for seq, address in enumerate(sorted(MINOR_2_REGISTERS), start=2):
        reply = ask(board, PacketType.READ_REG, RegisterAddress(address).pack(), seq)
        assert ErrorReply.unpack(reply.payload).code == ErrorCode.BAD_ADDRESS


def test_a_windowed_frame_has_the_windows_size_bytes_and_chunks():
    board = make_board("paper", {"seed": "1", "chunk_bytes": "1024"})
    core = board._core
    core.write_register(Register.WINDOW_X, pack_span(40, 120))
    core.write_register(Register.WINDOW_Y, pack_span(30, 90))
    core.program_frequency(3)
    exposure = core.start_exposure()
    with pytest.raises(Exception, match="while frame 1 is exposing") as busy:
        core.write_register(Register.WINDOW_X, pack_span(0, 160))
    assert busy.value.code == ErrorCode.BUSY
    board.clock.advance_to(exposure.end_s)
    core.service()
    frame = core.stored_frame(1)
    header = frame.header
    assert (header.width, header.height, header.window) == (80, 60, (40, 120, 30, 90))
    assert header.total_bytes == len(frame.data) == 4 * 80 * 60 * 2 and header.chunk_count == 38
    board.reset()
    assert board._core.window() is None


# -- the emulator's render ------------------------------------------------------------------------


@pytest.mark.parametrize("temperature_c", [None, 34.5])
def test_the_windowed_render_is_the_full_frames_crop(temperature_c):
    """Scene coverage, fixed-pattern maps, ADC: the deterministic parts of every pixel are
    the full frame's at that sensor pixel (the realistic board, with a square correlation)."""
    board = make_board("paper", {"seed": "2", "width": "32", "height": "24"})
    model = board.sensor
    assert not model.fixed_pattern.is_none and model.adc is not None
    for n_buckets in (4, 8):
        full = model.expected_counts(7 * 793_700.0, 20_000, n_buckets=n_buckets, temperature_c=temperature_c)
        part = model.expected_counts(
            7 * 793_700.0, 20_000, n_buckets=n_buckets, temperature_c=temperature_c, window=WINDOW
        )
        assert part.shape == (n_buckets, 12, 16)
        np.testing.assert_array_equal(part, crop(full))


def test_a_windowed_frame_is_the_full_frame_within_its_noise():
    model = make_board("paper", {"seed": "2", "width": "32", "height": "24"}).sensor
    args = (3 * 793_700.0, 47_000.0)
    full = model.render(*args, frequency_index=3).astype(float)
    part = model.render(*args, frequency_index=3, window=WINDOW).astype(float)
    again = model.render(*args, frequency_index=3, window=WINDOW)
    np.testing.assert_array_equal(part, again)  # deterministic, like every frame
    mean = crop(model.expected_counts(*args))
    sigma = np.sqrt(mean / model.settings.gain_e_per_count + model.settings.read_noise_counts**2 + 1)
    assert np.all(np.abs(part - mean) < 6 * sigma) and np.all(np.abs(crop(full) - mean) < 6 * sigma)
    assert not np.array_equal(part, crop(full))  # the noise is drawn afresh
    with pytest.raises(SettingError, match="not inside the 32x24 sensor"):
        model.render(*args, frequency_index=3, window=(0, 33, 0, 24))


# -- the driver ---------------------------------------------------------------------------------


def test_set_roi_reads_out_the_window_and_survives_a_board_reset():
    with mpitof.open_camera(URL) as cam:
        assert cam.roi is None and cam.info.window
        full = cam.capture_frame(5)
        assert cam.set_roi(WINDOW) == WINDOW and cam.roi == WINDOW
        frame = cam.capture_frame(5)
        assert frame.buckets.shape == (4, 12, 16) and frame.roi == WINDOW and full.roi is None
        cam.transport.board.reset()  # the board forgets its window
        again = cam.capture_frame(5)
        assert again.roi == WINDOW and again.buckets.shape == (4, 12, 16)
        assert cam.stats.board_resets == 1
        assert cam.set_roi((0, 32, 0, 24)) is None and cam.capture_frame(5).buckets.shape == (4, 24, 32)


@pytest.mark.parametrize(
    ("roi", "message"),
    [
        ((0, 40, 0, 10), r"^region of interest 0:40,0:10 is outside the 32x24 sensor \(x in 0:32, y in 0:24\)$"),
        ((5, 5, 0, 10), r"^region of interest 5:5,0:10 is empty along x \(5:5\); give x0 < x1$"),
        ((0, 10, 9, 3), r"empty along y \(9:3\)"),
        ((0, 10, 0), r"must be 4 integers \(x0, x1, y0, y1\)"),
        ((0.0, 10, 0, 5), r"must be 4 integers"),
    ],
)
def test_set_roi_refuses_a_bad_window_before_sending_anything(roi, message):
    with mpitof.open_camera(URL) as cam:
        sent = cam.stats.bytes_sent
        with pytest.raises(SettingError, match=message):
            cam.set_roi(roi)
        assert cam.stats.bytes_sent == sent and cam.roi is None


def test_an_old_firmware_is_refused_in_one_line_naming_it():
    with mpitof.open_camera(f"emulator://paper?seed=3&{SMALL}&firmware=1.1.0") as cam:
        with pytest.raises(SettingError, match=r"^board firmware speaks protocol 1\.1; a region of interest "
                                               r"needs 1\.2 — update the firmware$"):
            cam.set_roi(WINDOW)
        assert cam.set_roi(None) is None and cam.set_roi((0, 32, 0, 24)) is None  # the whole sensor is fine


def test_a_quarter_window_moves_a_quarter_of_the_bytes_over_a_real_transport():
    received = {}
    for roi in (None, (8, 24, 6, 18)):
        with mpitof.open_camera(f"emulator+tcp://paper?seed=3&{SMALL}&model=ideal") as cam:
            cam.set_roi(roi)
            before = cam.stats.bytes_received
            for _ in cam.frames([1, 2, 3]):
                pass
            received[roi] = cam.stats.bytes_received - before
    ratio = received[(8, 24, 6, 18)] / received[None]
    assert 0.25 < ratio < 0.3  # the frame data shrinks to 1/4; the packets around it stay


# -- the sweep file ---------------------------------------------------------------------------


def test_a_windowed_sweep_file_records_its_window(tmp_path):
    with mpitof.open_camera(URL) as cam:
        sweep = cam.sweep(5, 47_000, path=tmp_path / "w.h5", roi=WINDOW)
        assert sweep.raw.shape == (5, 4, 12, 16) and sweep.roi == WINDOW
        cam.set_roi(None)
        full = cam.sweep(5, 47_000, path=tmp_path / "f.h5")
    loaded = mpitof.load_sweep(tmp_path / "w.h5")
    assert loaded.raw.shape == (5, 4, 12, 16) and loaded.roi == WINDOW and loaded.origin == (4, 6)
    assert full.roi is None and mpitof.load_sweep(tmp_path / "f.h5").roi is None
    with h5py.File(tmp_path / "w.h5") as h5:
        entry = h5["entry"]
        assert entry.attrs["roi"].tolist() == list(WINDOW) and entry.attrs["file_format_minor"] == 2
        assert entry["sweep/x"][...].tolist() == list(range(4, 20))
        assert entry["sweep/y"][...].tolist() == list(range(6, 18))
    with h5py.File(tmp_path / "f.h5") as h5:
        assert "roi" not in h5["entry"].attrs


def test_a_window_that_does_not_match_raw_is_refused(tmp_path):
    with mpitof.open_camera(URL) as cam:
        cam.sweep(2, 47_000, path=tmp_path / "w.h5", roi=WINDOW)
    with h5py.File(tmp_path / "w.h5", "r+") as h5:
        h5["entry"].attrs["roi"] = np.array([0, 16, 0, 13], dtype=np.int32)
    with pytest.raises(InvalidSweepFile, match=r"/entry@roi 0:16,0:13 is 16x13 pixels, but raw's frames are 16x12"):
        mpitof.load_sweep(tmp_path / "w.h5")


def test_a_resumed_windowed_sweep_keeps_its_window(tmp_path):
    from mpitof.capture.fileformat import STATUS_ABORTED
    from mpitof.capture.sweep import open_sweep_writer, resume_sweep

    path = tmp_path / "w.h5"
    with mpitof.open_camera(URL) as cam:
        cam.set_roi(WINDOW)
        writer = open_sweep_writer(cam, [1, 2, 3, 4], 47_000.0, path)
        for frame in cam.frames([1, 2]):
            writer.write_frame(frame)
        writer.finish(STATUS_ABORTED)
    with mpitof.open_camera(URL) as cam:  # a fresh camera: the whole sensor until the file says otherwise
        sweep = resume_sweep(cam, path)
        assert cam.roi == WINDOW
    assert sweep.complete and sweep.raw.shape == (4, 4, 12, 16) and sweep.roi == WINDOW


# -- the CLI ------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("roi", "device", "message"),
    [
        ("4-20,6-18", URL, "region of interest: cannot read '4-20,6-18'; write x0:x1,y0:y1 in sensor pixels"),
        ("", URL, "region of interest: cannot read an empty value; write x0:x1,y0:y1"),
        ("20:4,6:18", URL, "region of interest 20:4,6:18 is empty along x (20:4); give x0 < x1"),
        ("0:33,0:24", URL, "region of interest 0:33,0:24 is outside the 32x24 sensor (x in 0:32, y in 0:24)"),
        ("4:20,6:18", f"emulator://paper?{SMALL}&firmware=1.1.0",
         "board firmware speaks protocol 1.1; a region of interest needs 1.2 — update the firmware"),
    ],
)
def test_capture_refuses_a_bad_roi_in_one_line_and_writes_nothing(tmp_path, roi, device, message):
    code, _, err = run_cli("capture", "-f", "3", "--roi", roi, "--device", device, "--no-solve", "-q",
                           "--no-daemon", "-o", str(tmp_path / "x.h5"))
    lines = err.strip().splitlines()
    assert code == 2 and message in lines[-1] and len(lines) == 1 and "Traceback" not in err
    assert not (tmp_path / "x.h5").exists()


def test_the_config_file_takes_the_roi_and_refuses_a_bad_one(tmp_path):
    from mpitof.config import load_config
    from mpitof.errors import ConfigError

    good = tmp_path / "good.toml"
    good.write_text('[sweep]\nroi = "40:120,30:90"\n')
    assert load_config(good).sweep.roi_window == (40, 120, 30, 90)
    bad = tmp_path / "bad.toml"
    bad.write_text('[sweep]\nroi = "40:120"\n')
    with pytest.raises(ConfigError, match=r"sweep\.roi: region of interest: cannot read '40:120'"):
        load_config(bad)


def test_capture_inspect_solve_and_plot_a_windowed_sweep(tmp_path):
    pytest.importorskip("matplotlib")
    path = tmp_path / "w.h5"
    code, out, err = run_cli("capture", "-f", "7", "--roi", "4:20,6:18", "--device", URL, "-q",
                             "--no-daemon", "--no-solve", "-o", str(path))
    assert code == 0, err
    code, out, _ = run_cli("inspect", str(path))
    assert code == 0 and "window:      x 4:20, y 6:18 of the sensor (16 x 12 pixels" in out
    assert "raw (7, 4, 12, 16)" in out
    code, out, _ = run_cli("solve", str(path), "-k", "1")
    assert code == 0 and "over 192 pixels" in out
    solved = mpitof.load_sweep(path).decomposition
    assert solved is not None and solved["depth"].shape == (12, 16, 1)
    code, out, err = run_cli("plot", str(path), "--figures", "fig3", "-o", str(tmp_path / "figures"))
    assert code == 0, err
    assert [p.name for p in (tmp_path / "figures").iterdir()] == ["w-fig3.png"]


# -- the calibration, cropped to the window ----------------------------------------------------------


BOARD = f"seed=5&{SMALL}&model=real&correlation=sine"
PLAN = "1,2,3,5,8,13,21,34,55,77"


@pytest.fixture(scope="module")
def calibration_file(tmp_path_factory):
    """A phase-step calibration of the realistic emulated board (its full 32 x 24 sensor)."""
    path = tmp_path_factory.mktemp("calibration") / "cal.h5"
    code, _, err = run_cli("calibrate", "-d", "2.0", "--device", f"emulator://flat?distance_m=2.0&{BOARD}",
                           "-f", PLAN, "--phase-steps", "16", "-q", "-o", str(path))
    assert code == 0, err
    return path


def test_a_windowed_sweep_gets_the_calibrations_maps_of_its_own_pixels(calibration_file, tmp_path):
    from mpitof.calibration import load_calibration
    from mpitof.errors import CalibrationError

    cal = load_calibration(calibration_file)
    assert cal.pixel_maps is not None and cal.pixel_maps.shape == (24, 32)
    with mpitof.open_camera(f"emulator://edges?{BOARD}") as cam:
        full = cam.sweep(PLAN, 47_000)
    part = dataclasses.replace(full, raw=np.ascontiguousarray(crop(full.raw)), roi=WINDOW)
    whole, windowed = prepare(full, cal), prepare(part, cal)
    assert windowed.attributes["calibration_pixel_maps"] and windowed.z.shape == (12, 16, 10)
    np.testing.assert_array_equal(windowed.z, whole.z[6:18, 4:20])
    np.testing.assert_array_equal(windowed.depth_offset_m, whole.depth_offset_m[6:18, 4:20])
    np.testing.assert_array_equal(windowed.gain, whole.gain[6:18, 4:20])
    outside = dataclasses.replace(part, raw=np.zeros((10, 4, 20, 16), np.uint16), roi=(4, 20, 6, 26))
    with pytest.raises(CalibrationError, match=r"do not contain the sweep's window x 4:20, y 6:26; calibrate at the "
                                               r"full sensor size"):
        prepare(outside, cal)


@pytest.mark.slow  # solves two calibrated sweeps, full and windowed, of the realistic board
def test_a_calibrated_windowed_sweep_has_the_full_sweeps_depths(calibration_file, tmp_path):
    from mpitof.capture.decompose import decompose_file

    solved = {}
    for name, roi in (("full", None), ("window", WINDOW)):
        with mpitof.open_camera(f"emulator://edges?{BOARD}") as cam:
            cam.sweep(PLAN, 47_000, path=tmp_path / f"{name}.h5", roi=roi)
        decompose_file(tmp_path / f"{name}.h5", max_components=2, calibration=calibration_file)
        decomposition = mpitof.load_sweep(tmp_path / f"{name}.h5").decomposition
        assert decomposition is not None and decomposition["attrs"]["calibration_pixel_maps"]
        solved[name] = decomposition
    full, part = solved["full"], solved["window"]
    # The window's frames have their own noise: the mixed pixels on the box's outline
    # may be counted differently, every other pixel has the full sweep's depths.
    same = part["count"] == crop(full["count"])
    assert same.mean() > 0.95
    first = crop(np.moveaxis(full["depth"], -1, 0))[0][same]
    difference = np.abs(np.moveaxis(part["depth"], -1, 0)[0][same] - first)
    sigma = np.moveaxis(part["depth_std"], -1, 0)[0][same]
    assert np.median(difference / sigma) < 1.5 and np.max(difference / sigma) < 6
    assert np.median(difference) < 0.01  # metres: both are calibrated (no 18.5 m cable delay)


# -- every link, and the real board (--device-url) ------------------------------------------------


def test_contract_a_window_is_read_out_through_every_link(contract_url):
    with mpitof.open_camera(contract_url) as cam:
        if not cam.info.window:
            pytest.skip(f"{contract_url}: the board's firmware {cam.info.firmware_version} has no readout window")
        width, height = cam.info.width, cam.info.height
        window = (width // 4, width // 4 + width // 2, height // 4, height // 4 + height // 2)
        cam.set_roi(window)
        frame = cam.capture_frame(3)
        assert frame.roi == window and frame.buckets.shape == (4, height // 2, width // 2)
        cam.set_roi(None)
        assert cam.capture_frame(3).buckets.shape == (4, height, width)


def test_an_adaptive_sweep_through_a_window_decides_for_the_window_only(tmp_path):
    from mpitof.capture.adaptive import AdaptiveSettings, adaptive_sweep

    path = tmp_path / "adaptive-roi.h5"
    with mpitof.open_camera("emulator://flat?width=32&height=24&model=ideal&seed=2") as cam:
        result = adaptive_sweep(cam, AdaptiveSettings(max_frames=9, max_components=1), path=path, roi=(8, 24, 4, 12))
    sweep = mpitof.load_sweep(path)
    assert sweep.complete and sweep.raw.shape[2:] == (8, 16) and sweep.roi == (8, 24, 4, 12)
    assert np.asarray(result.decomposition.count).shape == (8, 16)
    stages = sweep.metadata["adaptive"]["stages"]
    assert all(s["pixels_done"] + s["pixels_pending"] <= 8 * 16 for s in stages[1:]) and len(stages) >= 2
