"""One sweep split into bands of rows on a real LocalCluster: the same file as one process writes."""

from __future__ import annotations

import shutil

import h5py
import numpy as np
import pytest

from mpitof.calibration import calibrate_phase_steps
from mpitof.calibration.capture import capture_calibration, capture_target
from mpitof.capture.reader import load_sweep
from mpitof.cluster.split import WORKER_CONFIG, blocks_for, bytes_per_pixel, solve_split
from mpitof.cluster.task import SolveParams, solve_one, stored_fingerprint
from mpitof.errors import SettingError
from mpitof.solver import estimate_noise_sigma, saturation_mask
from mpitof.solver.phasors import fit_noise, noise_samples

distributed = pytest.importorskip("distributed")

SMALL = "width=16&height=12"
#: 21 indices spread over the band: the paper's resolution at a quarter of the frames.
SPREAD = [1, 3, *range(5, 78, 4)]
T_US = 47_000.0


@pytest.fixture(scope="module")
def client():
    import dask

    with dask.config.set(WORKER_CONFIG), distributed.LocalCluster(
        n_workers=2, threads_per_worker=1, processes=True, dashboard_address=":0"
    ) as cluster, distributed.Client(cluster) as c:
        yield c


@pytest.fixture(scope="module")
def raw_file(tmp_path_factory):
    """The paper's scene on the realistic board: noise, fixed pattern and all."""
    path = tmp_path_factory.mktemp("split") / "raw.h5"
    capture_target(f"emulator://paper?{SMALL}&seed=2", SPREAD, T_US, path=path)
    return path


def decomposition(path):
    with h5py.File(path) as h5:
        group = h5["entry/decomposition"]
        return {name: group[name][...] for name in group}, dict(group.attrs)


def assert_same_decomposition(one, split):
    (a, a_attrs), (b, b_attrs) = decomposition(one), decomposition(split)
    assert sorted(a) == sorted(b)
    for name in a:
        np.testing.assert_array_equal(a[name], b[name], err_msg=name)
    differ = {k for k in a_attrs if str(a_attrs[k]) != str(b_attrs.get(k))}
    assert differ == {"solve_time_s", "solved_time"}  # everything else, the fingerprint too
    assert sorted(a_attrs) == sorted(b_attrs)


def copies(raw_file, tmp_path):
    one, split = tmp_path / "one.h5", tmp_path / "split.h5"
    shutil.copyfile(raw_file, one)
    shutil.copyfile(raw_file, split)
    return one, split


def test_the_noise_fit_pooled_over_bands_is_the_whole_sweeps(raw_file):
    sweep = load_sweep(raw_file)
    mask = saturation_mask(sweep.raw)
    whole = estimate_noise_sigma(sweep.raw, mask=mask)
    bands = [(0, 3), (3, 7), (7, 12)]
    samples = [noise_samples(sweep.raw[:, :, r0:r1], mask=mask[r0:r1]) for r0, r1 in bands]
    fit = fit_noise(samples)
    pooled = np.concatenate([fit.sigma(s) for s in samples], axis=0)
    np.testing.assert_array_equal(pooled, whole)
    # Each band's own estimate is not the whole sweep's: the split must pool.
    alone = np.concatenate([estimate_noise_sigma(sweep.raw[:, :, r0:r1], mask=mask[r0:r1]) for r0, r1 in bands])
    assert not np.array_equal(alone, whole)


def test_a_band_of_rows_reads_as_a_window_of_the_sensor(raw_file):
    whole = load_sweep(raw_file)
    band = load_sweep(raw_file, rows=(4, 9))
    np.testing.assert_array_equal(band.raw, whole.raw[:, :, 4:9])
    assert band.roi == (0, 16, 4, 9)
    assert whole.roi is None
    np.testing.assert_array_equal(band.frequency_hz, whole.frequency_hz)


def test_split_into_4_blocks_equals_one_process(client, raw_file, tmp_path):
    one, split = copies(raw_file, tmp_path)
    params = SolveParams(max_components=3)
    assert solve_one(one, params).status == "done"
    result = solve_split(client, split, params, blocks=4)
    assert (result.status, result.reason, result.pixels) == ("done", "", 16 * 12)
    assert_same_decomposition(one, split)


@pytest.mark.slow
def test_split_with_a_phase_step_calibration_equals_one_process(client, raw_file, tmp_path):
    frames = capture_calibration(f"emulator://flat?distance_m=2&seed=1&{SMALL}", SPREAD, T_US, phase_steps=32)
    cal, _ = calibrate_phase_steps(frames, 2.0)
    assert cal.pixel_maps is not None and cal.harmonics is not None
    one, split = copies(raw_file, tmp_path)
    params = SolveParams(max_components=3)
    assert solve_one(one, params, calibration=cal).status == "done"
    assert solve_split(client, split, params, blocks=4, calibration=cal).status == "done"
    assert_same_decomposition(one, split)
    with h5py.File(split) as h5:
        attrs = h5["entry/decomposition"].attrs
        assert attrs["calibration_pixel_maps"] and attrs["harmonics"]


@pytest.mark.slow
def test_a_decomposed_file_is_skipped_unless_forced(client, raw_file, tmp_path):
    path = tmp_path / "sweep.h5"
    shutil.copyfile(raw_file, path)
    params = SolveParams(max_components=2)
    assert solve_split(client, path, params, blocks=3).status == "done"
    digest = stored_fingerprint(path)
    before = decomposition(path)[1]["solved_time"]
    skipped = solve_split(client, path, params, blocks=3)
    assert (skipped.status, skipped.pixels) == ("skipped", 0)
    assert "same parameters" in skipped.reason
    assert decomposition(path)[1]["solved_time"] == before
    forced = solve_split(client, path, params, blocks=2, force=True)
    assert forced.status == "done"
    assert decomposition(path)[1]["solved_time"] != before
    assert stored_fingerprint(path) == digest
    # Other parameters are another fingerprint: decomposed again.
    assert solve_split(client, path, SolveParams(max_components=3), blocks=3).status == "done"
    assert stored_fingerprint(path) != digest


def test_a_corrupt_file_fails_with_its_reason(client, raw_file, tmp_path):
    path = tmp_path / "cut.h5"
    data = raw_file.read_bytes()
    path.write_bytes(data[: len(data) // 3])
    result = solve_split(client, path, SolveParams(), blocks=4)
    assert result.status == "failed"
    assert str(path) in result.reason and "\n" not in result.reason
    assert path.read_bytes() == data[: len(data) // 3]  # left as it was


def test_more_blocks_than_rows_fail_in_one_line(client, raw_file, tmp_path):
    path = tmp_path / "sweep.h5"
    shutil.copyfile(raw_file, path)
    result = solve_split(client, path, SolveParams(), blocks=13)
    assert result.status == "failed"
    assert result.reason == f"{path} has 12 rows of pixels and cannot be split into 13 blocks; give at most 12"
    assert stored_fingerprint(path) is None


def test_blocks_for_a_worker_share(raw_file):
    need = 16 * 12 * bytes_per_pixel(len(SPREAD), 4)
    assert blocks_for(raw_file, 2, 10 * need) == 1
    assert blocks_for(raw_file, 2, need) == 2  # half a worker's limit: two bands, one per worker
    assert blocks_for(raw_file, 2, need // 2) == 4
    assert blocks_for(raw_file, 3, need // 2) == 6  # a multiple of the workers
    assert blocks_for(raw_file, 2, 1000) == 12  # never more than the rows
    with pytest.raises(SettingError, match="workers must be an integer >= 1"):
        blocks_for(raw_file, 0, need)
    with pytest.raises(SettingError, match="memory_limit_bytes must be a positive integer"):
        blocks_for(raw_file, 2, 0)
