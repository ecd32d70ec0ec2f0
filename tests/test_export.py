"""``mpitof export``: point clouds and depth images of a solved sweep, through the real CLI."""

from __future__ import annotations

import shutil

import numpy as np
import pytest
import tifffile

import mpitof
from mpitof.capture.decompose import decompose_file
from mpitof.cli.main import main
from mpitof.driver.lens import Lens
from mpitof.export import plane_rms, read_ply, read_png16, write_png16

#: An ideal camera (no cable delay: the uncalibrated depths are the ranges) on a small sensor.
URL = "emulator://flat-perspective?seed=1&width=32&height=24&model=ideal&response=none"
FREQUENCIES = list(range(1, 21))
WINDOW = (8, 24, 4, 16)


def _capture(url: str, path, *, roi=None, solve=True):
    with mpitof.open_camera(url) as cam:
        if roi is not None:
            cam.set_roi(roi)
        cam.sweep(frequencies=FREQUENCIES, integration_time_us=47_000, path=path)
    if solve:
        decompose_file(path, max_components=1)
    return path


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    work = tmp_path_factory.mktemp("export")
    _capture(URL, work / "raw.h5", solve=False)
    shutil.copyfile(work / "raw.h5", work / "wall.h5")
    decompose_file(work / "wall.h5", max_components=1)
    return work


def _points(cloud):
    return np.column_stack([cloud["x"], cloud["y"], cloud["z"]]).astype(np.float64)


def test_the_flat_perspective_wall_exports_as_a_flat_cloud(files, tmp_path, capsys):
    assert main(["export", str(files / "wall.h5"), "--format", "ply", "-o", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "lens (board)" in out and "layer 1: 768 points" in out
    cloud = read_ply(tmp_path / "wall-layer1.ply")
    assert set(cloud) == {"x", "y", "z", "range", "amplitude", "depth_std", "u", "v"}
    sigma = float(np.median(cloud["depth_std"]))
    flat = plane_rms(_points(cloud))
    assert flat < 2.0 * sigma
    # The same ranges taken as Z (no lens model) bow towards the corners by far more.
    lens = Lens.model_validate(mpitof.load_sweep(files / "wall.h5").metadata["device"]["lens"])
    x = (cloud["u"] - lens.cx) / lens.fx
    y = (cloud["v"] - lens.cy) / lens.fy
    r = cloud["range"].astype(np.float64)
    assert plane_rms(np.column_stack([r * x, r * y, r])) > 10 * sigma
    # Z along the axis is the wall's distance; amplitude is the path's.
    assert np.median(cloud["z"]) == pytest.approx(2.0, abs=3 * sigma)
    assert np.all(cloud["amplitude"] > 0)


def test_ascii_ply_and_csv_hold_the_same_points(files, tmp_path):
    assert main(["export", str(files / "wall.h5"), "--format", "ply", "--ascii", "--layer", "1",
                 "-o", str(tmp_path / "a.ply")]) == 0
    assert main(["export", str(files / "wall.h5"), "--format", "ply", "-o", str(tmp_path)]) == 0
    assert main(["export", str(files / "wall.h5"), "--format", "csv", "-o", str(tmp_path)]) == 0
    ascii_cloud = read_ply(tmp_path / "a.ply")
    binary = read_ply(tmp_path / "wall-layer1.ply")
    assert (tmp_path / "a.ply").read_bytes().startswith(b"ply\nformat ascii 1.0\n")
    for key in binary:
        np.testing.assert_allclose(ascii_cloud[key], binary[key], rtol=1e-5, atol=1e-6)
    table = np.loadtxt(tmp_path / "wall-layer1.csv", delimiter=",", skiprows=1)
    assert (tmp_path / "wall-layer1.csv").read_text().startswith("x_m,y_m,z_m,range_m,amplitude,depth_std_m,u,v\n")
    np.testing.assert_allclose(table[:, :3], _points(binary), atol=2e-6)


def test_depth_images_hold_z_in_mm_metres_and_npy(files, tmp_path):
    for fmt in ("png16", "tiff", "npy"):
        assert main(["export", str(files / "wall.h5"), "--format", fmt, "-o", str(tmp_path)]) == 0
    z = np.load(tmp_path / "wall-layer1.npy")
    assert z.dtype == np.float32 and z.shape == (24, 32)
    np.testing.assert_array_equal(tifffile.imread(tmp_path / "wall-layer1.tiff"), z)
    mm = read_png16(tmp_path / "wall-layer1.png")
    assert mm.dtype == np.uint16
    np.testing.assert_array_equal(mm, np.rint(z.astype(np.float64) * 1000).astype(np.uint16))
    assert abs(float(np.median(mm)) - 2000) < 20


def test_png16_writes_zero_where_there_is_no_path(tmp_path):
    depth = np.array([[1.2344, np.nan, 70.0], [0.0004, 2.0, np.nan]])
    mm = read_png16(write_png16(tmp_path / "d.png", depth))
    np.testing.assert_array_equal(mm, [[1234, 0, 65535], [1, 2000, 0]])


@pytest.mark.parametrize(
    ("args", "code", "message"),
    [
        (["--format", "ply", "--layer", "0"], 2, "--layer 0: the file has 1 layer (1..1, nearest first)"),
        (["--format", "ply", "--layer", "2"], 2, "--layer 2: the file has 1 layer"),
        (["--format", "ply", "--lens", "1,2"], 2, "--lens '1,2': 2 numbers; give fx,fy,cx,cy"),
        (["--format", "npy", "--layer", "1", "-o", "{file}"], 2, "that is the sweep file itself"),
    ],
)
def test_bad_export_arguments_are_one_line(files, tmp_path, capsys, args, code, message):
    args = [a.replace("{file}", str(files / "wall.h5")) for a in args]
    before = (files / "wall.h5").read_bytes()
    out = [] if "-o" in args else ["-o", str(tmp_path)]
    assert main(["export", str(files / "wall.h5"), *args, *out]) == code
    err = capsys.readouterr().err
    assert message in err and len(err.strip().splitlines()) == 1 and "Traceback" not in err
    assert (files / "wall.h5").read_bytes() == before


def test_a_file_without_a_decomposition_says_to_run_solve_first(files, tmp_path, capsys):
    raw = files / "raw.h5"
    assert main(["export", str(raw), "--format", "ply", "-o", str(tmp_path)]) == 5
    err = capsys.readouterr().err.strip()
    assert err.endswith(f"has no decomposition to export: run mpitof solve {raw} first")
    assert len(err.splitlines()) == 1 and not list(tmp_path.iterdir())


def test_the_lens_given_or_configured_wins_over_the_file_s(files, tmp_path, capsys):
    assert main(["export", str(files / "wall.h5"), "--format", "ply", "--lens", "20,20,15.5,11.5",
                 "-o", str(tmp_path / "given.ply")]) == 0
    assert "lens (--lens): fx 20.00" in capsys.readouterr().out
    config = tmp_path / "c.toml"
    config.write_text("[device]\nlens = { fx = 25.0, fy = 25.0, cx = 15.5, cy = 11.5 }\n")
    assert main(["--config", str(config), "export", str(files / "wall.h5"), "--format", "ply",
                 "-o", str(tmp_path / "configured.ply")]) == 0
    assert "lens (config): fx 25.00" in capsys.readouterr().out
    given, configured = read_ply(tmp_path / "given.ply"), read_ply(tmp_path / "configured.ply")
    # A shorter focal length spreads the same ranges wider.
    assert np.ptp(given["x"]) > np.ptp(configured["x"])


@pytest.mark.slow  # a capture of its own; the depth-image and --lens paths run in the fast tests too
def test_a_file_from_a_board_without_a_lens_exports_depth_images_only(tmp_path, capsys):
    path = _capture(URL + "&firmware=1.2.0", tmp_path / "old.h5")
    assert main(["export", str(path), "--format", "ply"]) == 2
    assert "records no lens intrinsics" in capsys.readouterr().err
    assert main(["export", str(path), "--format", "npy"]) == 0
    assert "hold the range along each ray" in capsys.readouterr().out
    r = np.load(tmp_path / "old-layer1.npy")
    assert r[0, 0] > 1.2 * r[12, 16]  # the range, not Z: it grows towards the corners
    assert main(["export", str(path), "--format", "ply", "--lens", "27.71,27.71,15.5,11.5,-0.12,0.02"]) == 0


def test_a_windowed_file_exports_in_sensor_coordinates(tmp_path, capsys):
    path = _capture(URL, tmp_path / "roi.h5", roi=WINDOW)
    assert main(["export", str(path), "--format", "ply"]) == 0
    cloud = read_ply(tmp_path / "roi-layer1.ply")
    x0, x1, y0, y1 = WINDOW
    assert (cloud["u"].min(), cloud["u"].max(), cloud["v"].min(), cloud["v"].max()) == (x0, x1 - 1, y0, y1 - 1)
    assert plane_rms(_points(cloud)) < 2.0 * float(np.median(cloud["depth_std"]))


def test_a_calibration_s_lens_wins_over_the_file_s(files, tmp_path, capsys):
    from mpitof.calibration import calibrate_sweeps, save_calibration
    from mpitof.calibration.capture import capture_target
    from mpitof.export import set_calibration_lens

    target = capture_target("emulator://flat?seed=5&width=32&height=24&model=ideal", FREQUENCIES, 47_000.0)
    calibration, _ = calibrate_sweeps([target], [2.0])
    path = save_calibration(calibration, tmp_path / "cal.h5").path or tmp_path / "cal.h5"
    args = ["export", str(files / "wall.h5"), "--format", "ply", "--calibration", str(path), "-o", str(tmp_path)]
    assert main(args) == 0
    assert "lens (calibration): fx 27.71" in capsys.readouterr().out  # the calibrated board's own
    set_calibration_lens(path, Lens(fx=22.0, fy=22.0, cx=15.5, cy=11.5))
    assert main(args) == 0
    assert "lens (calibration): fx 22.00" in capsys.readouterr().out


@pytest.mark.parametrize("fmt", ["ply", "png16", "npy"])
def test_an_export_never_overwrites_a_sweep_file(files, tmp_path, capsys, fmt):
    """``-o`` naming another sweep (captured data) is refused, and that file is kept."""
    other = tmp_path / "other.h5"
    shutil.copyfile(files / "raw.h5", other)
    before = other.read_bytes()
    code = main(["export", str(files / "wall.h5"), "--format", fmt, "--layer", "1", "-o", str(other)])
    err = capsys.readouterr().err.strip()
    assert code != 0 and len(err.splitlines()) == 1
    assert "other.h5" in err and "HDF5" in err
    assert other.read_bytes() == before
    assert len(mpitof.load_sweep(other)) == len(FREQUENCIES)


def test_npy_export_is_written_under_the_name_given_and_reported(files, tmp_path, capsys):
    target = tmp_path / "depth.dat"
    assert main(["export", str(files / "wall.h5"), "--format", "npy", "--layer", "1", "-o", str(target)]) == 0
    assert f"-> {target}" in capsys.readouterr().out
    assert sorted(p.name for p in tmp_path.iterdir()) == ["depth.dat"]
    assert np.load(target).shape == (24, 32)


def test_a_calibration_with_a_malformed_lens_is_refused_in_one_line(files, tmp_path, capsys):
    import h5py

    from mpitof.calibration import calibrate_sweeps, save_calibration
    from mpitof.calibration.capture import capture_target

    target = capture_target("emulator://flat?seed=5&width=32&height=24&model=ideal", FREQUENCIES, 47_000.0)
    calibration, _ = calibrate_sweeps([target], [2.0])
    path = save_calibration(calibration, tmp_path / "cal.h5").path or tmp_path / "cal.h5"
    with h5py.File(path, "r+") as h5:
        h5["calibration"].attrs["lens"] = "fx=22"  # not JSON
    args = ["export", str(files / "wall.h5"), "--format", "ply", "--calibration", str(path), "-o", str(tmp_path)]
    assert main(args) != 0
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "/calibration@lens" in err and "Traceback" not in err


def _without_lens(files, tmp_path):
    """A copy of the solved wall whose records hold no lens (a board before protocol 1.3)."""
    import json

    import h5py

    path = tmp_path / "nolens.h5"
    shutil.copyfile(files / "wall.h5", path)
    with h5py.File(path, "r+") as h5:
        device = json.loads(h5["entry"].attrs["device"])
        device.pop("lens", None)
        h5["entry"].attrs["device"] = json.dumps(device)
    return path


def test_depth_images_without_a_lens_say_they_hold_the_range(files, tmp_path, capsys):
    path = _without_lens(files, tmp_path)
    assert main(["export", str(path), "--format", "png16", "-o", str(tmp_path)]) == 0
    assert "hold the range along each ray" in capsys.readouterr().out
    text = (tmp_path / "nolens-layer1.png").read_bytes()
    assert b"range along each pixel's ray" in text and b"optical axis" not in text
    assert main(["export", str(path), "--format", "tiff", "-o", str(tmp_path)]) == 0
    with tifffile.TiffFile(tmp_path / "nolens-layer1.tiff") as tif:
        assert tif.shaped_metadata[0]["quantity"] == "range"
    assert main(["export", str(files / "wall.h5"), "--format", "png16", "-o", str(tmp_path)]) == 0
    assert b"along the optical axis" in (tmp_path / "wall-layer1.png").read_bytes()
