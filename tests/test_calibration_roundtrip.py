"""Phase-step calibrations in files: round trips of the harmonics, the pixel maps and the
temperature coefficient, old files without them, and what :func:`prepare` refuses."""

from __future__ import annotations

import dataclasses

import h5py
import numpy as np
import pytest
from calibration_emulation import SERIAL, fixed_pattern, phase_step_frames, sensor

from mpitof.calibration import calibrate_phase_steps, load_calibration, prepare, save_calibration
from mpitof.cli.calibrate import phase_step_report_lines
from mpitof.constants import BASE_FREQUENCY_HZ
from mpitof.errors import CalibrationError

WIDTH, HEIGHT = 20, 16
INDICES = [1, 20, 77]
US = 47_000.0


@pytest.fixture(scope="module")
def calibrated():
    pattern = fixed_pattern(WIDTH, HEIGHT, seed=6, alpha_m_per_c=0.0015)
    model = sensor(WIDTH, HEIGHT, 2.0, pattern)
    count = len(INDICES) * 33
    frames = phase_step_frames(model, INDICES, US, pattern, temperature=lambda k: 30.0 + 2.0 * k / count)
    return calibrate_phase_steps(frames, 2.0)


def legacy(calibration):
    """The same calibration as one made without phase steps."""
    return dataclasses.replace(
        calibration, harmonics=None, pixel_maps=None, thermal_measured=False,
        thermal_coefficient_m_per_c=0.0, phase_steps=0,
    )


def sweep(raw=None, temperature=30.0, serial=SERIAL):
    f = np.array(INDICES) * BASE_FREQUENCY_HZ
    if raw is None:
        raw = np.full((len(INDICES), 4, HEIGHT, WIDTH), 2000, dtype=np.uint16)
    return {
        "raw": raw,
        "frequency_index": np.array(INDICES),
        "frequency_hz": f,
        "temperature_c": np.full(len(INDICES), temperature),
        "metadata": {"device": {"serial_number": serial}},
    }


def test_round_trip_keeps_harmonics_maps_and_alpha(calibrated, tmp_path):
    calibration, _ = calibrated
    path = tmp_path / "cal.h5"
    save_calibration(calibration, path)
    loaded = load_calibration(path)
    assert loaded.calibration_id == calibration.calibration_id
    np.testing.assert_array_equal(loaded.harmonics.orders, calibration.harmonics.orders)
    np.testing.assert_array_equal(loaded.harmonics.coefficients, calibration.harmonics.coefficients)
    for name in ("delay_m", "gain", "offset_counts", "dark_phasor", "leak_coefficient", "measured"):
        np.testing.assert_array_equal(getattr(loaded.pixel_maps, name), getattr(calibration.pixel_maps, name))
    for name in ("thermal_coefficient_m_per_c", "thermal_coefficient_std_m_per_c", "thermal_measured",
                 "temperature_span_c", "phase_steps", "n_buckets", "temperature_c"):
        assert getattr(loaded, name) == getattr(calibration, name)
    assert loaded.thermal_measured and loaded.phase_steps == 32
    with h5py.File(path) as h5:  # readable without mpitof, with units
        group = h5["calibration"]
        assert group.attrs["format_version"] == 2
        assert group["harmonic_coefficients"].shape == (len(INDICES), 7)
        assert group["pixel_maps/delay_m"].attrs["units"] == "m"


def test_the_fingerprint_covers_the_new_data(calibrated, tmp_path):
    calibration, _ = calibrated
    assert legacy(calibration).calibration_id != calibration.calibration_id
    path = tmp_path / "cal.h5"
    save_calibration(calibration, path)
    for dataset in ("harmonic_coefficients", "pixel_maps/delay_m"):
        copy = tmp_path / f"altered-{dataset.replace('/', '-')}.h5"
        copy.write_bytes(path.read_bytes())
        with h5py.File(copy, "r+") as h5:
            h5["calibration"][dataset][0, 0] *= 1.01
        with pytest.raises(CalibrationError, match="altered"):
            load_calibration(copy)


def test_a_calibration_without_phase_steps_is_written_and_read_as_format_1(calibrated, tmp_path):
    old = legacy(calibrated[0])
    path = tmp_path / "old.h5"
    save_calibration(old, path)
    with h5py.File(path) as h5:
        group = h5["calibration"]
        assert group.attrs["format_version"] == 1
        assert "harmonic_coefficients" not in group and "pixel_maps" not in group
    loaded = load_calibration(path)
    assert loaded.harmonics is None and loaded.pixel_maps is None and not loaded.thermal_measured
    assert loaded.calibration_id == old.calibration_id
    # It still applies to a sweep, without the new corrections.
    prepared = prepare(sweep(), loaded)
    assert prepared.harmonics is None and not prepared.attributes["calibration_harmonics"]
    np.testing.assert_array_equal(prepared.depth_offset_m, 0.0)


def test_an_unknown_format_is_refused(calibrated, tmp_path):
    path = tmp_path / "future.h5"
    save_calibration(calibrated[0], path)
    with h5py.File(path, "r+") as h5:
        h5["calibration"].attrs["format_version"] = 3
    with pytest.raises(CalibrationError, match="format 3 is not supported"):
        load_calibration(path)


def test_harmonic_correction_without_harmonic_data_is_refused_in_one_line(calibrated, tmp_path):
    path = tmp_path / "old.h5"
    old = save_calibration(legacy(calibrated[0]), path)
    with pytest.raises(CalibrationError) as info:
        prepare(sweep(), old, harmonics=True)
    message = str(info.value)
    assert "\n" not in message and str(path) in message
    assert "no harmonic coefficients" in message and "mpitof calibrate" in message and "phase" in message
    with pytest.raises(CalibrationError, match="no pixel maps"):
        prepare(sweep(), old, pixel_maps=True)


def test_maps_of_another_frame_size_are_refused(calibrated):
    raw = np.full((len(INDICES), 4, HEIGHT, WIDTH + 1), 2000, dtype=np.uint16)
    with pytest.raises(CalibrationError, match="pixel maps of 20x16 pixels but the sweep's frames are 21x16"):
        prepare(sweep(raw), calibrated[0])
    # Without the maps the response and harmonics still apply.
    prepared = prepare(sweep(raw), calibrated[0], pixel_maps=False)
    assert prepared.harmonics is not None and prepared.z.shape == (HEIGHT, WIDTH + 1, len(INDICES))


def test_another_board_or_bucket_count_is_refused(calibrated):
    with pytest.raises(CalibrationError, match="was taken on board"):
        prepare(sweep(serial="EMU-00000002"), calibrated[0])
    raw = np.full((len(INDICES), 8, HEIGHT, WIDTH), 2000, dtype=np.uint16)
    with pytest.raises(CalibrationError, match="4 buckets but the sweep has 8"):
        prepare(sweep(raw), calibrated[0])
    # With 8 buckets only 7, 9 and 15 fold, and a 4-bucket calibration measured them.
    prepared = prepare(sweep(raw), calibrated[0], pixel_maps=False)
    np.testing.assert_array_equal(prepared.harmonics.orders, [-7, 9, -15])


def test_prepare_reports_the_depth_offset_with_the_thermal_drift(calibrated):
    calibration, _ = calibrated
    warm = calibration.temperature_c + 4.0
    prepared = prepare(sweep(temperature=warm), calibration)
    expected = calibration.thermal_coefficient_m_per_c * 4.0
    assert prepared.thermal_offset_m == pytest.approx(expected)
    assert expected == pytest.approx(0.006, rel=0.1)  # 1.5 mm per C over 4 C
    np.testing.assert_allclose(prepared.depth_offset_m, calibration.pixel_maps.delay_m + expected)
    assert prepared.attributes["calibration_thermal_offset_m"] == pytest.approx(expected)
    assert prepared.attributes["calibration_id"] == calibration.calibration_id
    # Rows of the harmonics follow the sweep's frame order.
    order = [2, 0, 1]
    shuffled = {k: (v[order] if isinstance(v, np.ndarray) else v) for k, v in sweep().items()}
    again = prepare(shuffled, calibration)
    np.testing.assert_array_equal(again.harmonics.coefficients, calibration.harmonics.coefficients[order])
    np.testing.assert_array_equal(again.response, calibration.response[order])


def test_report_prints_the_harmonic_table_and_the_map_statistics(calibrated, tmp_path):
    calibration, estimate = calibrated
    saved = save_calibration(calibration, tmp_path / "cal.h5")
    lines = phase_step_report_lines(saved, estimate)
    text = "\n".join(lines)
    assert "32 phase steps" in lines[1]
    assert "delay map:" in text and "mm rms" in text and "tap leak" in text
    thermal = next(line for line in lines if line.startswith("temperature coefficient:"))
    assert float(thermal.split()[2]) == pytest.approx(1.5, abs=0.1) and "mm per C" in thermal
    header = next(line for line in lines if "|b-3|" in line)
    assert "|b+5|" in header and "|b-15|" in header
    rows = lines[lines.index(header) + 1:]
    assert [int(r.split()[0]) for r in rows] == INDICES
    assert float(rows[0].split()[3]) == pytest.approx(1 / 9, abs=0.002)  # |b_-3| at 0.79 MHz


@pytest.mark.slow
def test_phase_step_sweep_file_round_trip_and_calibration_from_it(tmp_path):
    from clihelp import mpitof

    from mpitof.calibration import load_phase_steps, save_phase_steps
    from mpitof.errors import StorageError

    pattern = fixed_pattern(WIDTH, HEIGHT, seed=7)
    frames = phase_step_frames(sensor(WIDTH, HEIGHT, 2.0, pattern), INDICES, US, pattern)
    path = save_phase_steps(frames, tmp_path / "steps.h5")
    with pytest.raises(StorageError, match="exists"):
        save_phase_steps(frames, path)
    loaded = load_phase_steps(path)
    for name in ("raw", "frequency_index", "frequency_hz", "phase_shift_rad", "temperature_c", "dark"):
        np.testing.assert_array_equal(getattr(loaded, name), getattr(frames, name))
    assert loaded.metadata["device"] == frames.metadata["device"]
    junk = tmp_path / "junk.h5"
    junk.write_bytes(b"not HDF5")
    with pytest.raises(CalibrationError, match="not an mpitof phase-step sweep"):
        load_phase_steps(junk)
    # mpitof calibrate makes the same calibration from the file, without a device.
    result = mpitof("calibrate", "-d", "2", "--sweep", "steps.h5", "-o", "cal.h5", cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    assert "32 phase steps" in result.stdout and "|b-3|" in result.stdout
    cal = load_calibration(tmp_path / "cal.h5")
    direct, _ = calibrate_phase_steps(loaded, 2.0)
    np.testing.assert_allclose(cal.harmonics.coefficients, direct.harmonics.coefficients)
    assert cal.sweeps[0].endswith("steps.h5")
    twice = mpitof("calibrate", "-d", "2", "-d", "3", "--sweep", "steps.h5", "--sweep", "steps.h5", "-o", "two.h5",
                   cwd=tmp_path)
    assert twice.returncode == 2 and "give it alone" in twice.stderr
