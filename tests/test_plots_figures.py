"""The figures' content: layers named by depth, the no-path colour, the title block and PNG metadata."""

from __future__ import annotations

import shutil

import numpy as np
import pytest
from matplotlib import colormaps
from matplotlib.colors import to_rgb
from PIL import Image

from mpitof import plots
from mpitof.plotinfo import FigureInfo, date_text, source_text

SPREAD = [1, 3, *range(5, 78, 4)]


@pytest.fixture(scope="module")
def solved(tmp_path_factory):
    from mpitof.calibration.capture import capture_target
    from mpitof.capture.decompose import decompose_file

    work = tmp_path_factory.mktemp("figures")
    capture_target("emulator://paper?response=none&width=40&height=30&model=ideal&seed=4", SPREAD, 47_000.0,
                   path=work / "paper.h5")
    decompose_file(work / "paper.h5")
    return work / "paper.h5"


def test_fig3_rows_are_the_layers_and_no_path_is_magenta(solved, tmp_path):
    from mpitof.cli.plot import plot_file

    (png,) = plot_file(solved, tmp_path, figures=("fig3",))
    text = Image.open(png).text
    assert text["File"] == "paper.h5" and text["Calibration"] == "uncalibrated"
    assert text["Device"] == "emulator scene paper (EMU-00000001)"
    assert text["Title"] == "Fig. 3: layers across pixels" and text["Amplitude unit"] == "counts"
    assert text["Capture date"].endswith(" UTC") and text["Capture date"] in text["Description"]
    # The left sheet is absent from the right half: its maps show the no-path colour there.
    pixels = np.asarray(Image.open(png).convert("RGB"), dtype=np.float64) / 255
    magenta = np.all(np.abs(pixels - to_rgb(plots.NO_PATH_COLOUR)) < 0.02, axis=-1)
    assert magenta.sum() > 2 * 20 * 30  # two maps of 20 x 30 pixels at least, enlarged


def test_the_no_path_colour_is_in_neither_colour_map():
    bad = np.array(to_rgb(plots.NO_PATH_COLOUR))
    for name in (plots.DEPTH_CMAP, plots.AMPLITUDE_CMAP):
        colours = colormaps[name](np.linspace(0, 1, 256))[:, :3]
        assert np.min(np.linalg.norm(colours - bad, axis=1)) > 0.4
        assert np.allclose(plots.colour_map(name).get_bad()[:3], bad)


def test_calibrated_and_uncalibrated_fig4_have_different_titles(tmp_path):
    mixed = np.linspace(1, 9, 200)
    depths = np.stack([np.full(200, 0.3), np.full(200, 8.07)], axis=-1)
    raw = plots.plot_histogram(mixed, depths, tmp_path / "raw.png", info=FigureInfo(file="a.h5"))
    cal = plots.plot_histogram(mixed, depths, tmp_path / "cal.png", info=FigureInfo(file="a.h5", calibration="calibration 0123abcd"))
    titles = Image.open(raw).text["Title"], Image.open(cal).text["Title"]
    assert titles == ("Fig. 4: depth histogram, uncalibrated", "Fig. 4: depth histogram, calibrated")
    assert Image.open(cal).text["Calibration"] == "calibration 0123abcd"


def test_the_title_block_of_a_calibrated_sweep(solved, tmp_path):
    from mpitof.calibration import calibrate_sweeps, save_calibration
    from mpitof.calibration.capture import capture_target
    from mpitof.capture.decompose import decompose_file
    from mpitof.capture.reader import load_sweep

    flat = capture_target("emulator://flat?distance_m=2&response=none&width=40&height=30&model=ideal", SPREAD, 47_000.0)
    cal = save_calibration(calibrate_sweeps([flat], [2.0])[0], tmp_path / "cal.h5")
    shutil.copyfile(solved, tmp_path / "cal-solved.h5")
    decompose_file(tmp_path / "cal-solved.h5", calibration=cal)
    info = FigureInfo.from_sweep(load_sweep(tmp_path / "cal-solved.h5"))
    assert info.calibrated and info.calibration == f"calibration {cal.calibration_id}"
    assert info.file == "cal-solved.h5" and info.source.startswith("emulator scene paper")


def test_source_and_date_texts():
    board = {"source": "usb", "device": {"serial_number": "SN-0042", "firmware_version": "1.2.0"}}
    assert source_text(board) == "board SN-0042, firmware 1.2.0"
    assert source_text({"source": "emulator", "device": {"url": "emulator://corner?seed=1"}}) == "emulator scene corner"
    assert date_text("2026-12-22T15:04:29.027+01:00") == "2026-12-22 14:04 UTC"
    assert FigureInfo().line() == "uncalibrated"
