"""Calibrations from captured sweeps: what the file records, and matching a
calibration to a sweep (same board serial number, same frequencies)."""

from __future__ import annotations

import dataclasses

import h5py
import numpy as np
import pytest

from mpitof.calibration import (
    calibrate_sweeps,
    check_plan,
    load_calibration,
    response_for_sweep,
    save_calibration,
)
from mpitof.calibration.capture import capture_target, emulator_target_url
from mpitof.errors import CalibrationError, StorageError

ALL = list(range(1, 78))


@pytest.fixture(scope="module")
def flat_sweep():
    # The plain flat-target procedure needs a sinusoidal board (docs/calibration.md).
    return capture_target("emulator://flat?distance_m=2&seed=5&model=ideal", ALL, 47_000.0)


@pytest.fixture(scope="module")
def calibration(flat_sweep):
    cal, _ = calibrate_sweeps([flat_sweep], [2.0])
    return cal


def test_calibration_records_board_firmware_temperature_and_date(calibration, flat_sweep):
    device = flat_sweep.metadata["device"]
    assert calibration.serial_number == device["serial_number"] == "EMU-00000001"
    assert calibration.firmware_version == device["firmware_version"]
    assert calibration.source == "emulator"
    assert np.isfinite(calibration.temperature_c)
    assert calibration.temperature_c == pytest.approx(float(np.median(flat_sweep.temperature_c)))
    assert calibration.created[:4].isdigit() and "T" in calibration.created
    assert calibration.distances_m == (2.0,)
    np.testing.assert_array_equal(calibration.frequency_index, ALL)
    np.testing.assert_array_equal(calibration.frequency_hz, flat_sweep.frequency_hz)


def test_file_round_trip(calibration, tmp_path):
    path = tmp_path / "cal.h5"
    saved = save_calibration(calibration, path)
    assert saved.path == path
    loaded = load_calibration(path)
    assert loaded.calibration_id == calibration.calibration_id
    np.testing.assert_array_equal(loaded.response, calibration.response)
    np.testing.assert_array_equal(loaded.residual_phase_rad, calibration.residual_phase_rad)
    for field in ("serial_number", "firmware_version", "temperature_c", "created", "distances_m", "delay_m"):
        assert getattr(loaded, field) == getattr(calibration, field)
    with h5py.File(path) as h5:  # readable without mpitof, with units
        group = h5["calibration"]
        assert group.attrs["serial_number"] == "EMU-00000001"
        assert group["phase_rad"].attrs["units"] == "rad"
        assert h5.attrs["default"] == "calibration"


def test_existing_file_is_not_overwritten(calibration, tmp_path):
    path = tmp_path / "cal.h5"
    save_calibration(calibration, path)
    with pytest.raises(StorageError, match="exists"):
        save_calibration(calibration, path)
    save_calibration(calibration, path, overwrite=True)


def test_not_a_calibration_file(tmp_path, flat_sweep):
    with pytest.raises(CalibrationError, match="not found"):
        load_calibration(tmp_path / "missing.h5")
    junk = tmp_path / "junk.h5"
    junk.write_bytes(b"not hdf5")
    with pytest.raises(CalibrationError, match="not a readable HDF5 file"):
        load_calibration(junk)
    other = tmp_path / "other.h5"
    with h5py.File(other, "w") as h5:
        h5.create_group("entry/sweep")
    with pytest.raises(CalibrationError, match="sweep file, not a calibration"):
        load_calibration(other)


def test_altered_file_is_refused(calibration, tmp_path):
    path = tmp_path / "cal.h5"
    save_calibration(calibration, path)
    with h5py.File(path, "r+") as h5:
        h5["calibration/response"][3] *= 1j
    with pytest.raises(CalibrationError, match="altered"):
        load_calibration(path)


def test_matching_sweep_gets_its_response_in_sweep_order(calibration, flat_sweep):
    order = np.array([5, 1, 77, 30])
    h = response_for_sweep(
        calibration,
        frequency_index=order,
        frequency_hz=calibration.frequency_hz[order - 1],
        metadata=flat_sweep.metadata,
    )
    np.testing.assert_array_equal(h, calibration.response[order - 1])


def test_other_serial_number_is_refused(calibration, flat_sweep):
    metadata = {**flat_sweep.metadata, "device": {**flat_sweep.metadata["device"], "serial_number": "EMU-00000002"}}
    with pytest.raises(CalibrationError, match="taken on board EMU-00000001.*from board EMU-00000002"):
        response_for_sweep(
            calibration,
            frequency_index=flat_sweep.frequency_index,
            frequency_hz=flat_sweep.frequency_hz,
            metadata=metadata,
        )
    with pytest.raises(CalibrationError, match="taken on board EMU-00000001"):
        check_plan(calibration, serial_number="BOARD-7", frequency_index=np.arange(1, 78))


def test_sweep_without_serial_number_is_refused(calibration, flat_sweep):
    with pytest.raises(CalibrationError, match="does not record its board's serial number"):
        response_for_sweep(
            calibration,
            frequency_index=flat_sweep.frequency_index,
            frequency_hz=flat_sweep.frequency_hz,
            metadata={"device": {}},
        )


def test_other_frequency_set_is_refused(calibration, flat_sweep):
    partial = dataclasses.replace(
        calibration,
        frequency_index=calibration.frequency_index[:40],
        frequency_hz=calibration.frequency_hz[:40],
        response=calibration.response[:40],
    )
    with pytest.raises(CalibrationError, match="does not cover the sweep's frequency set.*n=41.*n=1..40"):
        response_for_sweep(
            partial,
            frequency_index=flat_sweep.frequency_index,
            frequency_hz=flat_sweep.frequency_hz,
            metadata=flat_sweep.metadata,
        )
    shifted = flat_sweep.frequency_hz.copy()
    shifted[10] += 50.0
    with pytest.raises(CalibrationError, match="at n=11 the sweep ran at"):
        response_for_sweep(
            calibration,
            frequency_index=flat_sweep.frequency_index,
            frequency_hz=shifted,
            metadata=flat_sweep.metadata,
        )


def test_calibrating_sweeps_from_two_boards_is_refused(flat_sweep):
    other = dataclasses.replace(
        flat_sweep,
        metadata={**flat_sweep.metadata, "device": {**flat_sweep.metadata["device"], "serial_number": "EMU-9"}},
    )
    with pytest.raises(CalibrationError, match="from board EMU-9.*calibrate one board at a time"):
        calibrate_sweeps([flat_sweep, other], [2.0, 3.0])


def test_incomplete_sweep_is_refused(flat_sweep):
    partial = dataclasses.replace(flat_sweep, metadata={**flat_sweep.metadata, "missing_indices": [77]})
    with pytest.raises(CalibrationError, match="incomplete"):
        calibrate_sweeps([partial], [2.0])


@pytest.mark.parametrize(
    ("url", "expected"),
    [
        (None, "emulator://flat?distance_m=2.5"),
        ("emulator://flat?seed=3", "emulator://flat?seed=3&distance_m=2.5"),
        ("emulator+pty://flat?distance_m=9&seed=1", "emulator+pty://flat?seed=1&distance_m=2.5"),
        ("emulator://paper", None),
        ("usb://1209:0001", None),
    ],
)
def test_emulator_target_url(url, expected):
    assert emulator_target_url(url, 2.5) == expected
